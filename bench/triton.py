"""mmitf beside NVIDIA Triton on the same graph and tensors, over HTTP and gRPC, interleaved.

    python -m bench triton [--rounds 3] [--seconds 4] [--triton-python .venv-triton/bin/python]
                           [--out bench/results/triton.json]

Two servers, each pinned to core 0, the load from core 1 by C load generators that are not the
bottleneck (``wrk`` for HTTP, ``h2load`` for gRPC): ``mmitf serve`` (its Open Inference
Protocol model ``{default}``, the served default's ONNX graph behind the service's batching
queue) and the Triton peer, ``../shared/peers/srv_f_pytriton.py`` (the tritonserver build inside
``nvidia-pytriton`` 0.7.0: its C++ HTTP and gRPC front ends and dynamic batcher, 32 / 2 ms,
serving the same ONNX graph through ONNX Runtime with the same session options, as model
``mmitf``), run by ``--triton-python``: a venv of Debian's ``/usr/bin/python3`` (its docstring:
``/usr/bin/python3 -m venv .venv-triton && .venv-triton/bin/pip install nvidia-pytriton==0.7.0
onnxruntime==1.32.0 pydantic``). The request is the same tensors for both
(``../shared/peers/make_v2_bodies.py``): the V2 JSON body for ``/v2/models/NAME/infer`` and the
raw-tensor ``ModelInferRequest`` for ``ModelInfer``, each checked once with tritonclient before
it is loaded (h2load counts HTTP statuses only). Per round, in turn (the side that goes first
alternating): HTTP at 1 and 32 connections, gRPC at 1 and 32 calls in flight on one connection,
for ``--seconds`` each: requests a second and p50. The table gives each cell's medians and the
ratio mmitf / Triton of requests a second, the median of the rounds' (min–max).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench import load, write_results
from bench.peers import wrk

PEERS = load.ROOT.parent / "shared" / "peers"
TRITON_PYTHON = load.ROOT / ".venv-triton" / "bin" / "python"
INFER = "/inference.GRPCInferenceService/ModelInfer"
CELLS = (("http", 1), ("http", 32), ("grpc", 1), ("grpc", 32))


def bodies(model: str, folder: Path) -> tuple[Path, bytes, bytes]:
    """The V2 JSON body (a file, for wrk) and the ModelInferRequest for mmitf's ``model`` and for
    Triton's ``mmitf``: the same tensors."""
    subprocess.run([sys.executable, str(PEERS / "make_v2_bodies.py"), model, str(folder)],
                   env={**os.environ, "MMITF_ROOT": str(load.ROOT)}, check=True,
                   capture_output=True)  # fmt: skip
    from tritonclient.grpc import service_pb2

    ours = (folder / f"grpc_{model}.bin").read_bytes()[5:]  # without the wire's 5-byte prefix
    theirs = service_pb2.ModelInferRequest.FromString(ours)
    theirs.model_name = "mmitf"
    return folder / f"v2_{model}.json", ours, theirs.SerializeToString()


def check(http_port: int, grpc_port: int, name: str, body: Path, message: bytes) -> None:
    """One call of each, with tritonclient: answered, with scores (not a gRPC error in 200)."""
    import numpy as np
    import tritonclient.grpc as tgrpc
    from tritonclient.grpc import service_pb2

    status = load.http_request(f"/v2/models/{name}/infer", body.read_bytes(), "application/json")
    import asyncio

    reply = asyncio.run(load.closed_loop(http_port, status, 1, 0.2))
    assert reply["requests"] and not reply.get("errors"), (name, reply)
    client = tgrpc.InferenceServerClient(url=f"127.0.0.1:{grpc_port}")
    request = service_pb2.ModelInferRequest.FromString(message)
    inputs = []
    for t, raw in zip(request.inputs, request.raw_input_contents, strict=True):
        dtype = bool if t.datatype == "BOOL" else np.float32
        i = tgrpc.InferInput(t.name, list(t.shape), t.datatype)
        i.set_data_from_numpy(np.frombuffer(raw, dtype=dtype).reshape(list(t.shape)))
        inputs.append(i)
    scores = client.infer(name, inputs).as_numpy("scores")
    assert scores is not None and scores.size, name


def measure(side: dict[str, Any], seconds: float) -> dict[str, dict[str, Any]]:
    out = {}
    for transport, n in CELLS:
        if transport == "http":
            r = wrk(side["http"], f"/v2/models/{side['name']}/infer", side["body"], seconds,
                    connections=n)  # fmt: skip
            assert not r["err_status"], r
            out[f"{transport}_{n}"] = {"rps": round(r["rps"], 1), "p50_ms": r["p50_us"] / 1e3}
        else:
            r = load.h2load(f"http://127.0.0.1:{side['grpc']}{INFER}", side["message"], n, seconds)
            assert r["http_statuses"] == ["200"], r
            out[f"{transport}_{n}"] = {"rps": r["rps"], "p50_ms": r["p50_ms"]}
    return out


def start_triton(python: Path) -> tuple[subprocess.Popen[bytes], int, int]:
    http_port, grpc_port = load.free_port(), load.free_port()
    proc = subprocess.Popen(
        ["taskset", "-c", str(load.SERVER_CORE), str(python), str(PEERS / "srv_f_pytriton.py"),
         str(http_port), str(grpc_port)],
        env={**os.environ, "MMITF_ROOT": str(load.ROOT)}, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL, start_new_session=True,
    )  # fmt: skip
    import urllib.request

    until = time.monotonic() + 120
    while True:
        try:
            url = f"http://127.0.0.1:{http_port}/v2/models/mmitf/ready"
            with urllib.request.urlopen(url, timeout=1) as r:
                if r.status == 200:
                    return proc, http_port, grpc_port
        except OSError:
            pass
        if proc.poll() is not None or time.monotonic() > until:
            stop(proc)
            raise RuntimeError("the Triton peer did not start")
        time.sleep(0.5)


def stop(proc: subprocess.Popen[bytes]) -> None:
    """The peer and the tritonserver it started (its own process group)."""
    import signal

    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        os.killpg(proc.pid, signal.SIGKILL)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--triton-python", type=Path, default=TRITON_PYTHON)
    parser.add_argument("--out", type=Path, default=load.ROOT / "bench/results/triton.json")
    args = parser.parse_args()
    if not args.triton_python.exists():
        raise SystemExit(f"no {args.triton_python}: make the Triton peer's venv first "
                         "(this module's docstring)")  # fmt: skip
    os.sched_setaffinity(0, {load.CLIENT_CORE})
    grpc_port = load.free_port()
    mmitf = load.Server({**load.BATCHING_ON, "MMITF_GRPC_PORT": str(grpc_port)})
    triton, t_http, t_grpc = start_triton(args.triton_python)
    rounds: list[dict[str, Any]] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            import urllib.request

            info = f"http://127.0.0.1:{mmitf.port}/info"
            with urllib.request.urlopen(info, timeout=10) as r:
                model = json.loads(r.read())["default_model"]
            body, ours, theirs = bodies(model, Path(tmp))
            sides = {
                "mmitf": {"http": mmitf.port, "grpc": grpc_port, "name": model, "body": body,
                          "message": ours},
                "triton": {"http": t_http, "grpc": t_grpc, "name": "mmitf", "body": body,
                           "message": theirs},
            }  # fmt: skip
            # Triton's V2 JSON body names its model in the path only: the same file serves both
            for side in sides.values():
                check(side["http"], side["grpc"], side["name"], side["body"], side["message"])
                measure(side, 1.0)  # warm
            for i in range(args.rounds):
                order = ("mmitf", "triton") if i % 2 == 0 else ("triton", "mmitf")
                r = {name: measure(sides[name], args.seconds) for name in order}
                rounds.append(r)
                print(f"round {i + 1}: " + "; ".join(
                    f"{cell} mmitf {r['mmitf'][cell]['rps']} / Triton {r['triton'][cell]['rps']}"
                    for cell in r["mmitf"]), flush=True)  # fmt: skip
    finally:
        mmitf.stop()
        stop(triton)
    table: dict[str, Any] = {}
    print(f"\n{'median of ' + str(args.rounds) + ' rounds':28} {'mmitf':>10} {'Triton':>10}  ratio "
          "(min-max)   p50 ms mmitf / Triton")  # fmt: skip
    for transport, n in CELLS:
        cell = f"{transport}_{n}"
        ratios = [r["mmitf"][cell]["rps"] / r["triton"][cell]["rps"] for r in rounds]
        row = {
            "mmitf_rps": statistics.median(r["mmitf"][cell]["rps"] for r in rounds),
            "triton_rps": statistics.median(r["triton"][cell]["rps"] for r in rounds),
            "mmitf_p50_ms": statistics.median(r["mmitf"][cell]["p50_ms"] for r in rounds),
            "triton_p50_ms": statistics.median(r["triton"][cell]["p50_ms"] for r in rounds),
            "ratio": round(statistics.median(ratios), 3),
            "ratio_min": round(min(ratios), 3),
            "ratio_max": round(max(ratios), 3),
        }
        table[cell] = row
        print(
            f"{transport} at {n:<2} in flight{'':8} {row['mmitf_rps']:10.1f} "
            f"{row['triton_rps']:10.1f}  {row['ratio']:.2f} ({row['ratio_min']:.2f}-"
            f"{row['ratio_max']:.2f})   {row['mmitf_p50_ms']:.3f} / {row['triton_p50_ms']:.3f}"
        )
    write_results(args.out, {"rounds": rounds, "summary": table, "model": model,
                             "seconds": args.seconds})  # fmt: skip


if __name__ == "__main__":
    main()
