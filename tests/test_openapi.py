from __future__ import annotations

import json

from app.main import openapi_spec

from .helpers import ROOT


def test_the_committed_spec_is_the_apps() -> None:
    committed = json.loads((ROOT / "openapi" / "openapi.json").read_text())
    assert committed == json.loads(json.dumps(openapi_spec(), sort_keys=True)), (
        "openapi/openapi.json is stale: run `python scripts/dump_openapi.py`"
    )


def test_operation_ids_are_stable_names() -> None:
    spec = openapi_spec()
    ids = {op["operationId"] for path in spec["paths"].values() for op in path.values()}
    assert {"predict", "healthz", "readyz", "info", "metrics"} <= ids
    body = spec["paths"]["/predict"]["post"]["requestBody"]["content"]
    assert set(body) == {"application/json", "multipart/form-data", "image/jpeg", "image/png"}


def test_info_describes_the_settings_a_client_meets() -> None:
    """``GET /info`` is typed, so the spec names its sections and their fields (it was a bare
    object, which no change to the route could make stale)."""
    spec = openapi_spec()
    ref = spec["paths"]["/info"]["get"]["responses"]["200"]["content"]["application/json"]
    assert ref["schema"]["$ref"].endswith("/InfoResponse")
    schemas = spec["components"]["schemas"]
    assert set(schemas["InfoResponse"]["properties"]) == {
        "status", "default_model", "models", "hands", "objects", "limits", "batching", "stream",
        "space", "execution_providers",
    }  # fmt: skip
    assert set(schemas["SpaceInfo"]["properties"]) == {
        "lines", "default_line", "depth_range_m", "focal_share", "ray_error_deg"
    }  # fmt: skip
    assert set(schemas["ProvidersInfo"]["properties"]) == {"requested", "available"}
    assert set(schemas["StreamInfo"]["properties"]) == {
        "max_streams", "tracking", "backlog", "palm_every"
    }  # fmt: skip
    assert "max_image_queue" in schemas["BatchingInfo"]["properties"]
