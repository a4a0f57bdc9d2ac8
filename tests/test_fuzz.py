"""The running service fuzzed from its own contract: schemathesis generates requests from
``openapi/openapi.json`` for every operation, valid and invalid by the schema, and checks every
answer (no 5xx, responses that match their documented schemas, invalid data refused, 405s with
``Allow``); the service must still be healthy afterwards.

``positive_data_acceptance`` is left out: ``annotate=true`` on a keypoints body is refused by
design (there is no image to draw on), a rule across the query and the body that OpenAPI cannot
state, so that check would flag it."""

from __future__ import annotations

import subprocess
import sys

import httpx

from .conftest import ROOT
from .test_serve import running_service

RUN = ("from schemathesis.cli import schemathesis; import sys; "
       "sys.argv[0] = 'schemathesis'; sys.exit(schemathesis())")  # fmt: skip


# a 504 is the documented answer to a deadline that cannot be met (``X-Request-Deadline-Ms:
# 5e-324`` has passed when the request arrives), and a 503 the documented answer to overload:
# answers by design, not server errors
CONFIG = """
[[operations]]
include-name = "POST /predict"
checks.not_a_server_error.expected-statuses = ["2xx", "3xx", "4xx", "503", "504"]
"""


def test_schemathesis_finds_nothing_and_the_service_stays_healthy(tmp_path) -> None:  # type: ignore[no-untyped-def]
    (tmp_path / "schemathesis.toml").write_text(CONFIG)
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (proc, port):
        url = f"http://127.0.0.1:{port}"
        fuzz = subprocess.run(
            [sys.executable, "-c", RUN, "--config-file", str(tmp_path / "schemathesis.toml"),
             "run", str(ROOT / "openapi" / "openapi.json"),
             "--url", url, "--checks", "all", "--exclude-checks", "positive_data_acceptance",
             "--max-examples", "40", "--seed", "1", "--generation-deterministic",
             "--no-color"],
            cwd=tmp_path, capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert fuzz.returncode == 0, fuzz.stdout[-6000:] + fuzz.stderr[-2000:]
        assert " passed" in fuzz.stdout and "generated" in fuzz.stdout
        assert proc.poll() is None, "the service died under the fuzzer"
        assert httpx.get(f"{url}/readyz", timeout=5).status_code == 200
        empty = {"image": {"width": 640, "height": 480}, "hands": [], "objects": []}
        assert httpx.post(f"{url}/predict", json=empty, timeout=10).status_code == 200
