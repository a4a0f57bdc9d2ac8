"""The running service fuzzed from its own contract: schemathesis generates requests from
``openapi/openapi.json`` for every operation, valid and invalid by the schema, and runs every
check on every answer (``--checks all``: no 5xx, responses that match their documented schemas,
invalid data refused, schema-valid data accepted, 405s with ``Allow``, ...); the service must
still be healthy afterwards.

What the schema cannot say is configured per operation, in schemathesis's own config
(``CONFIG``), each with its reason; everything else the schema states (the deadline header's
range, a V2 request's non-empty ``inputs``)."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import pytest

from .helpers import ROOT, running_service

pytestmark = pytest.mark.system
RUN = ("from schemathesis.cli import schemathesis; import sys; "
       "sys.argv[0] = 'schemathesis'; sys.exit(schemathesis())")  # fmt: skip
POSITIVE = ["2xx", "3xx", "401", "403", "404", "409", "429", "5xx"]  # schemathesis's default

# - a 504 is the documented answer to a deadline that passes while the request is served (a
#   frame takes longer than the header's 1 ms minimum), and a 503 the documented answer to
#   overload: answers by design, not server errors.
# - positive_data_acceptance: a schema-valid POST /predict can still be refused with 422 by
#   design, for what OpenAPI cannot state: `annotate=true` on a keypoints JSON body (a rule
#   across the query and the body: there is no image to draw on), landmarks or objects outside
#   the image the body declares, image bytes that are no decodable JPEG / PNG, or a frame without
#   `objects` where no object detector is installed (a deployment's state).
# - positive_data_acceptance: a V2 infer request is a 400 unless its tensors are the named
#   model's own (names, datatypes, shapes: the model's metadata, not the schema, says them), and
#   a binary one unless its bytes are the JSON header and the tensors it announces; a 422 when
#   the values cannot be used (NaN, a mask that hides every token).
# - the V2 infer routes' path parameters are drawn from the served models (dictionaries) most of
#   the time, so that the requests reach the tensor parser rather than the 404 of a random name.


def config(names: list[str], versions: list[str]) -> str:
    """The schemathesis.toml of the run (see the module for each entry's reason)."""
    by_design = json.dumps(["2xx", "3xx", "4xx", "503", "504"])
    return f"""
[dictionaries.names]
values = {json.dumps(names)}

[dictionaries.versions]
values = {json.dumps(versions)}

[[operations]]
include-name = "POST /predict"
checks.not_a_server_error.expected-statuses = {by_design}
checks.positive_data_acceptance.expected-statuses = {json.dumps([*POSITIVE, "422"])}

[[operations]]
include-path-regex = "^/v2/models/.*/infer$"
checks.not_a_server_error.expected-statuses = {by_design}
checks.positive_data_acceptance.expected-statuses = {json.dumps([*POSITIVE, "400", "422"])}
parameters."path.name" = {{ dictionary = "names", probability = 0.8 }}
parameters."path.version" = {{ dictionary = "versions", probability = 0.8 }}
"""


def test_schemathesis_finds_nothing_and_the_service_stays_healthy(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (proc, port):
        url = f"http://127.0.0.1:{port}"
        models = httpx.get(f"{url}/info", timeout=10).json()["models"]
        names = [n for m in sorted(models) for n in (m, m + "-keypoints")]
        versions = sorted({m["version"] for m in models.values()})
        (tmp_path / "schemathesis.toml").write_text(config(names, versions))
        fuzz = subprocess.run(
            [sys.executable, "-c", RUN, "--config-file", str(tmp_path / "schemathesis.toml"),
             "run", str(ROOT / "openapi" / "openapi.json"),
             "--url", url, "--checks", "all",
             "--max-examples", "40", "--seed", "1", "--generation-deterministic",
             "--no-color"],
            cwd=tmp_path, capture_output=True, text=True, timeout=600,
        )  # fmt: skip
        assert fuzz.returncode == 0, fuzz.stdout[-6000:] + fuzz.stderr[-2000:]
        assert " passed" in fuzz.stdout and "generated" in fuzz.stdout
        assert "unresolvable reference" not in fuzz.stdout.lower(), fuzz.stdout[-6000:]
        assert proc.poll() is None, "the service died under the fuzzer"
        assert httpx.get(f"{url}/readyz", timeout=5).status_code == 200
        empty = {"image": {"width": 640, "height": 480}, "hands": [], "objects": []}
        assert httpx.post(f"{url}/predict", json=empty, timeout=10).status_code == 200
