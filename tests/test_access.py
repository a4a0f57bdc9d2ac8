"""Who may call the service (``app/access.py``, one policy for every transport): API keys on every
route but the open ones, the same 401 whatever was wrong, keys compared in constant time, who a
client is (its key, else its address without the port, behind a trusted proxy the one it
forwards), rate limits and streams per client shared by HTTP and gRPC, CORS off until asked for,
request ids in responses, error bodies and log lines."""

from __future__ import annotations

import hashlib
import json
import re
import time
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute, APIWebSocketRoute, iter_route_contexts
from fastapi.testclient import TestClient
from starlette.routing import Route, WebSocketRoute
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocketDisconnect

from app.access import AccessPolicy, KeyRing, KeysError
from app.main import create_app

from .helpers import body, free_port, running_service, settings

KEY = "s3cret-key-of-the-lab"
OPEN = {
    "/healthz",
    "/readyz",
    "/v2/health/live",
    "/v2/health/ready",
    "/metrics",
    "/demo",
    "/demo/demo.js",
    "/demo/demo.css",
}


@pytest.fixture(scope="module")
def keyed():  # type: ignore[no-untyped-def]
    with TestClient(create_app(settings(api_keys=[KEY, "another"]))) as c:
        yield c


def _routes(app):  # type: ignore[no-untyped-def]
    """Every (method, path) of the app, HTTP and websocket, path parameters filled in."""
    out = []
    for rc in iter_route_contexts(app.routes):
        path = re.sub(r"\{[^}]+\}", "x", rc.path)
        if isinstance(rc.route, APIRoute | Route):
            out += [(m, path) for m in sorted(rc.methods or []) if m != "HEAD"]
        elif isinstance(rc.route, APIWebSocketRoute | WebSocketRoute):
            out.append(("WS", path))
        else:
            raise AssertionError(f"a route of a kind the walk does not know: {rc.route!r}")
    return out


def test_with_keys_every_route_but_the_open_ones_needs_one(keyed) -> None:  # type: ignore[no-untyped-def]
    """The walk covers the app's routes as they are, so a route added later is walked too."""
    routes = _routes(keyed.app)
    assert ("POST", "/predict") in routes and ("WS", "/stream") in routes
    assert ("GET", "/docs") in routes and ("GET", "/openapi.json") in routes
    for method, path in [*routes, ("GET", "/no/such/path")]:
        if method == "WS":
            with keyed.websocket_connect(path) as ws:  # no header: an auth message is asked for
                ws.send_text(json.dumps(body()))
                with pytest.raises(WebSocketDisconnect) as closed:
                    ws.receive_json()
                assert closed.value.code == 1008
            with (  # a wrong header: refused
                pytest.raises(WebSocketDenialResponse) as denied,
                keyed.websocket_connect(path, headers={"X-API-Key": "wrong"}),
            ):
                pass
            assert denied.value.status_code == 401
            for headers in ({"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"}):
                with keyed.websocket_connect(path, headers=headers) as ws:
                    ws.send_text(json.dumps(body()))
                    assert ws.receive_json()["type"] == "prediction"
            continue
        r = keyed.request(method, path)
        if path in OPEN:
            assert r.status_code != 401, (method, path)
            continue
        assert r.status_code == 401, (method, path, r.status_code)
        assert r.headers["www-authenticate"] == 'Bearer realm="mmitf"'
        assert r.json()["error"]["code"] == "unauthorized"
        for headers in ({"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"},
                        {"authorization": "bearer another"}):  # fmt: skip
            assert keyed.request(method, path, headers=headers).status_code != 401, (method, path)


def test_the_open_paths_can_be_closed_too() -> None:
    with TestClient(create_app(settings(api_keys=[KEY], open_probes=False,
                                        open_metrics=False, demo=False))) as c:  # fmt: skip
        for path in OPEN:
            assert c.get(path).status_code == 401, path
            assert c.get(path, headers={"X-API-Key": KEY}).status_code != 401, path
        # the demo page turned off is not there, for a caller with a key too
        r = c.get("/demo/demo.js", headers={"X-API-Key": KEY})
        assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"


def test_a_missing_malformed_or_wrong_key_gets_the_same_answer(keyed) -> None:  # type: ignore[no-untyped-def]
    answers = []
    for headers in ({}, {"Authorization": "Basic dXNlcjpwYXNz"}, {"Authorization": "Bearer"},
                    {"Authorization": f"Bearer {KEY}x"}, {"X-API-Key": KEY[:-1]},
                    {"X-API-Key": ""}):  # fmt: skip
        r = keyed.post("/predict", json=body(), headers=headers)
        error = r.json()["error"]
        answers.append((r.status_code, r.headers["www-authenticate"], error["code"],
                        error["message"], len(r.content) - len(error["request_id"])))  # fmt: skip
    assert len(set(answers)) == 1, answers


def test_keys_are_compared_in_constant_time(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """Every stored digest is compared, with hmac.compare_digest, whichever matches: the time
    does not say how many keys there are before the right one, or how much of a key was
    right (its sha256 is compared, never the key)."""
    import app.access as security

    ring = KeyRing.load(["first", "second", "third"], None)
    seen: list[tuple[bytes, bytes]] = []
    real = security.hmac.compare_digest

    def counting(a, b):  # type: ignore[no-untyped-def]
        seen.append((a, b))
        return real(a, b)

    monkeypatch.setattr(security.hmac, "compare_digest", counting)
    for presented, name in ((b"first", "key-"), (b"third", "key-"), (b"nope", None), (None, None)):
        seen.clear()
        found = ring.check(presented)
        assert (found is not None) == (name is not None)
        assert len(seen) == 3 and all(len(a) == len(b) == 32 for a, b in seen)


def test_a_file_of_hashed_keys_with_names(tmp_path) -> None:  # type: ignore[no-untyped-def]
    digest = hashlib.sha256(b"robot-7-key").hexdigest()
    keys = tmp_path / "keys"
    keys.write_text(f"# the lab's robots\nrobot-7:{digest}\n\n{hashlib.sha256(b'x').hexdigest()}\n")
    ring = KeyRing.load([], keys)
    assert ring.check(b"robot-7-key") == "robot-7"
    assert ring.check(b"x") == f"key-{hashlib.sha256(b'x').hexdigest()[:8]}"
    assert ring.check(b"robot-7-kex") is None
    keys.write_text("robot-7:not-hex\n")
    with pytest.raises(KeysError, match=":1: expected `name:sha256-hex`"):
        KeyRing.load([], keys)
    with pytest.raises(KeysError, match="cannot be read"):
        KeyRing.load([], tmp_path / "absent")


def test_serve_refuses_a_bad_keys_file_with_one_line(tmp_path, monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    from mmitf_cli.main import main

    (tmp_path / "keys").write_text("garbage\n")
    monkeypatch.setenv("MMITF_API_KEYS_FILE", str(tmp_path / "keys"))
    assert main(["serve", "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert "refusing to start" in err and "keys:1" in err and len(err.strip().splitlines()) == 1


def test_rate_limits_per_key_answer_429_with_retry_after() -> None:
    app = create_app(settings(api_keys=[KEY, "other"], rate_limit=1, rate_burst=3,
                              streams_per_key=1))  # fmt: skip
    with TestClient(app) as c:
        mine = {"X-API-Key": KEY}
        codes = [c.post("/predict", json=body(), headers=mine).status_code for _ in range(5)]
        assert codes[:3] == [200, 200, 200] and codes[3:] == [429, 429], codes
        r = c.post("/predict", json=body(), headers=mine)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert r.json()["error"]["code"] == "rate_limited" and "MMITF_RATE_LIMIT" in r.text
        # another key has its own bucket; the open paths are not counted
        assert c.post("/predict", json=body(), headers={"X-API-Key": "other"}).status_code == 200
        assert c.get("/healthz").status_code == 200
    with TestClient(create_app(settings(api_keys=[KEY], streams_per_key=1))) as c:
        mine = {"X-API-Key": KEY}
        with c.websocket_connect("/stream", headers=mine) as ws:
            ws.send_text(json.dumps(body()))
            assert ws.receive_json()["type"] == "prediction"
            with (
                c.websocket_connect("/stream", headers=mine) as second,
                pytest.raises(WebSocketDisconnect) as closed,
            ):
                second.receive_json()
            # as a key sent in the first message is: closed with the reason, try again later
            assert closed.value.code == 1013 and "MMITF_STREAMS_PER_KEY" in closed.value.reason
        with c.websocket_connect("/stream", headers=mine) as ws:  # the place came back
            ws.send_text(json.dumps(body()))
            assert ws.receive_json()["type"] == "prediction"


def test_a_browser_stream_authenticates_with_its_first_message(keyed) -> None:  # type: ignore[no-untyped-def]
    with keyed.websocket_connect("/stream") as ws:
        ws.send_text(json.dumps({"type": "auth", "key": KEY}))
        ws.send_text(json.dumps(body()))
        assert ws.receive_json()["type"] == "prediction"
    for first in ({"type": "auth", "key": "wrong"}, {"type": "auth", "key": 7},
                  {"type": "auth", "key": KEY, "extra": 1}, "not json"):  # fmt: skip
        with keyed.websocket_connect("/stream") as ws:
            ws.send_text(first if isinstance(first, str) else json.dumps(first))
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_json()
            assert closed.value.code == 1008


def test_cors_is_off_by_default_and_answers_the_origins_it_is_given() -> None:
    origin = {"Origin": "http://robot.local"}
    with TestClient(create_app(settings())) as c:
        r = c.get("/healthz", headers=origin)
        assert "access-control-allow-origin" not in r.headers
    with TestClient(create_app(settings(api_keys=[KEY],
                                        cors_origins=["http://robot.local"]))) as c:  # fmt: skip
        # a preflight carries no key: it is answered before the keys are asked for
        ask = {
            "Access-Control-Request-Method": "POST",
            "Access-Control-Request-Headers": "x-api-key",
        }
        pre = c.options("/predict", headers={**origin, **ask})
        assert pre.status_code == 200
        assert pre.headers["access-control-allow-origin"] == "http://robot.local"
        r = c.post("/predict", json=body(), headers={**origin, "X-API-Key": KEY})
        assert r.status_code == 200
        assert r.headers["access-control-allow-origin"] == "http://robot.local"
        other = c.options("/predict", headers={"Origin": "http://evil.example", **ask})
        assert "access-control-allow-origin" not in other.headers


def test_request_ids_are_taken_or_made_and_echoed_in_errors(client) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/predict", json={"nope": 1}, headers={"X-Request-ID": "robot-7:frame.42"})
    assert r.headers["x-request-id"] == "robot-7:frame.42"
    assert r.json()["error"]["request_id"] == "robot-7:frame.42"
    for bad in ("has spaces", "x" * 129, "a/b", "<script>"):
        r = client.get("/healthz", headers={"X-Request-ID": bad})
        assert re.fullmatch(r"[0-9a-f]{32}", r.headers["x-request-id"]), bad
    made = {client.get("/healthz").headers["x-request-id"] for _ in range(3)}
    assert len(made) == 3


@pytest.mark.system
def test_json_logs_carry_the_request_id(tmp_path) -> None:  # type: ignore[no-untyped-def]
    faults = tmp_path / "faults.json"
    env = {"MMITF_LOG_FORMAT": "json", "MMITF_LOG_LEVEL": "info", "MMITF_TEST_FAULTS": str(faults)}
    with running_service(tmp_path, **env) as (_, port):
        faults.write_text(json.dumps({"mode": "raise"}))
        r = httpx.post(f"http://127.0.0.1:{port}/predict", json=body(), timeout=10,
                       headers={"X-Request-ID": "trace-abc-123"})  # fmt: skip
        assert r.status_code == 503 and r.json()["error"]["request_id"] == "trace-abc-123"
        faults.write_text("")
    lines = [json.loads(line) for line in (tmp_path / "serve.log").read_text().splitlines()
             if line.startswith("{")]  # fmt: skip
    assert lines and all({"time", "level", "logger", "message"} <= set(x) for x in lines)
    ours = [x for x in lines if x.get("request_id") == "trace-abc-123"]
    assert any(x["logger"] == "uvicorn.access" and x["status"] == 503 for x in ours), ours
    assert any(x["logger"] == "mmitf" and "inference failed" in x["message"] for x in lines)


def test_streams_authenticated_by_message_count_against_their_key() -> None:
    """A browser's streams (the key in the first message) take their key's places too, from
    whatever address they come."""
    with TestClient(create_app(settings(api_keys=[KEY], streams_per_key=1))) as c:
        with c.websocket_connect("/stream") as first:
            first.send_text(json.dumps({"type": "auth", "key": KEY}))
            first.send_text(json.dumps(body()))
            assert first.receive_json()["type"] == "prediction"
            with c.websocket_connect("/stream") as second:
                second.send_text(json.dumps({"type": "auth", "key": KEY}))
                with pytest.raises(WebSocketDisconnect) as closed:
                    second.receive_json()
                assert closed.value.code == 1013 and "MMITF_STREAMS_PER_KEY" in closed.value.reason
        with c.websocket_connect("/stream") as again:  # the place came back
            again.send_text(json.dumps({"type": "auth", "key": KEY}))
            again.send_text(json.dumps(body()))
            assert again.receive_json()["type"] == "prediction"


def test_a_client_is_its_key_else_its_address_without_the_port() -> None:
    """The one identity of every transport: a gRPC peer's ``ipv4:ADDRESS:PORT`` and an HTTP
    client's ``(address, port)`` both come to the address; behind a trusted proxy, the last
    forwarded address that is not a trusted proxy; an untrusted peer's X-Forwarded-For is
    ignored (anyone can send one)."""
    from app.grpc.status import peer_address

    assert peer_address("ipv4:10.1.2.3:55012") == "10.1.2.3"
    assert peer_address("ipv6:[::1]:40000") == "::1"
    assert peer_address("unix:/run/mmitf.sock") == "unix:/run/mmitf.sock"
    policy = AccessPolicy(settings(trusted_proxies=["10.0.0.0/8", "127.0.0.1"]))
    forwarded = [(b"x-forwarded-for", b"203.0.113.9, 10.2.3.4")]
    assert policy.address("10.9.9.9", forwarded) == "203.0.113.9"  # the ingress, then a hop
    assert policy.address("192.0.2.1", forwarded) == "192.0.2.1"  # not a proxy: its own
    assert policy.address("127.0.0.1", []) == "127.0.0.1"
    a = policy.check("/predict", [], "192.0.2.1")
    b = policy.check("/inference.GRPCInferenceService/ModelInfer", [], "192.0.2.1")
    assert a.identity == b.identity == "addr-192.0.2.1"
    with pytest.raises(ValueError, match="not an address or network"):
        settings(trusted_proxies=["ingress"])


@pytest.mark.timeout(120)
@pytest.mark.system
def test_grpc_channels_of_one_client_share_its_rate_and_streams_as_http_connections_do(
    tmp_path,
) -> None:  # type: ignore[no-untyped-def]
    """With ``MMITF_RATE_LIMIT`` and no keys: 20 HTTP requests each on a fresh connection, and 20
    gRPC calls each on a fresh channel, from one address, are each served up to the bucket's
    burst and refused after it (it was 20 of 20 served over gRPC: each channel's port made it a
    client of its own); and one client's streams are counted together, over both transports."""
    import grpc

    from app.grpc import inference_pb2 as pb

    grpc_port = free_port()
    env = {"MMITF_GRPC_PORT": str(grpc_port), "MMITF_RATE_LIMIT": "0.1", "MMITF_RATE_BURST": "5",
           "MMITF_STREAMS_PER_KEY": "1", "MMITF_LOG_LEVEL": "warning"}  # fmt: skip
    with running_service(tmp_path, **env) as (_, port):
        statuses = []
        for _ in range(20):
            with httpx.Client(base_url=f"http://127.0.0.1:{port}") as fresh:
                statuses.append(fresh.get("/info").status_code)
        codes = []
        for _ in range(20):
            with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
                metadata = channel.unary_unary(
                    "/inference.GRPCInferenceService/ServerMetadata",
                    request_serializer=lambda m: m.SerializeToString(),
                    response_deserializer=pb.ServerMetadataResponse.FromString,
                )
                try:
                    metadata(pb.ServerMetadataRequest(), timeout=10)
                    codes.append("OK")
                except grpc.RpcError as err:
                    codes.append(err.code().name)
        # the bucket is the client's, whatever the transport: HTTP took its 5, gRPC gets none
        assert statuses[:5] == [200] * 5 and statuses[5:] == [429] * 15, statuses
        assert codes == ["RESOURCE_EXHAUSTED"] * 20, codes

    env["MMITF_RATE_LIMIT"] = "0"  # the streams alone
    with running_service(tmp_path, **env) as (_, port):
        from websockets.sync.client import connect

        def stream_call(channel: grpc.Channel) -> Any:
            call = channel.stream_stream(
                "/inference.GRPCInferenceService/ModelStreamInfer",
                request_serializer=lambda m: m.SerializeToString(),
                response_deserializer=pb.ModelStreamInferResponse.FromString,
            )
            return call(iter([pb.ModelInferRequest(model_name="mmitf3-keypoints")]), timeout=10)

        with connect(f"ws://127.0.0.1:{port}/stream") as ws:
            ws.send(json.dumps(body()))
            assert json.loads(ws.recv(timeout=30))["type"] == "prediction"
            for _ in range(2):  # a fresh channel each time: still the same client
                with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
                    with pytest.raises(grpc.RpcError) as refused:
                        list(stream_call(channel))
                    assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
                    assert "MMITF_STREAMS_PER_KEY" in (refused.value.details() or "")
        deadline = time.monotonic() + 10  # its place comes back once the websocket's close is in
        while True:
            with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as channel:
                try:
                    (answer,) = list(stream_call(channel))
                    break
                except grpc.RpcError:
                    assert time.monotonic() < deadline, "the stream's place did not come back"
                    time.sleep(0.1)
        assert "no inputs" in answer.error_message  # served: the stream's own answer
