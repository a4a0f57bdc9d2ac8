"""Ray Serve as a peer of ``bench/peers.py``: the body, features, model run and answer of
``bench/peer_servers.py`` (``weights/mmitf3.onnx``, mmitf's own ``app/features/`` and ONNX
Runtime options) behind Ray Serve's FastAPI ingress, batched by ``@serve.batch`` (up to
``MAX_BS``, 32, or ``WAIT_S``, 0.002 s, after the first), one ``session.run`` a batch in a
worker thread: the same policy as the asyncio batcher peer, in Ray Serve's serving layer.

Ray is not a dependency of the project (it pins other versions of the stack): it runs from a
virtual environment of its own that has ``ray[serve]==2.60.0``, ``onnxruntime==1.32.0``,
``numpy==1.26.4`` and ``orjson``, and imports the project's code from this checkout::

    python3 -m venv ../ray-venv
    ../ray-venv/bin/pip install 'ray[serve]==2.60.0' onnxruntime==1.32.0 numpy==1.26.4 orjson
    taskset -c 0 ../ray-venv/bin/python bench/peer_ray.py --port 8004

``taskset`` on this driver pins every process Ray starts (GCS, raylet, proxy, replica), which
inherit its affinity; Ray is told it has one CPU. ``RAY_SERVE_ENABLE_HA_PROXY=1
RAY_SERVE_THROUGHPUT_OPTIMIZED=1`` in the environment is Ray Serve's high-throughput mode
(HAProxy in front instead of its Python proxy). ``GET /readyz`` answers once the application
runs; SIGTERM shuts Serve and Ray down.
"""

# no `from __future__ import annotations`: Ray Serve's class ingress rebuilds the methods'
# signatures, and FastAPI would then read a string annotation `Body` as a query parameter
import argparse
import asyncio
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
os.environ["PEER"] = "ray"  # bench.peer_servers: its models and functions, no server of its own
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import ray  # type: ignore[import-not-found]  # noqa: E402
from fastapi import FastAPI  # noqa: E402
from ray import serve  # noqa: E402

from app.features import HandFeatures  # noqa: E402
from app.inference.engine import make_session  # noqa: E402
from bench.peer_servers import MAX_BS, MODEL, WAIT_S, Body, features, ranked, run  # noqa: E402

ingress = FastAPI()


@serve.deployment(num_replicas=1, max_ongoing_requests=256, ray_actor_options={"num_cpus": 1})
@serve.ingress(ingress)
class Ranker:
    def __init__(self) -> None:
        self.session = make_session(MODEL)

    @serve.batch(max_batch_size=MAX_BS, batch_wait_timeout_s=WAIT_S)
    async def infer(self, items: list[HandFeatures]) -> list[np.ndarray]:
        return await asyncio.to_thread(run, items, self.session)

    @ingress.post("/rank")
    async def rank(self, body: Body) -> dict[str, Any]:
        return ranked(await self.infer(features(body)), len(body.objects))

    @ingress.get("/readyz")
    async def readyz(self) -> dict[str, str]:
        return {"status": "ready"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--port", type=int, default=8004)
    args = parser.parse_args()
    ray.init(
        num_cpus=1,
        include_dashboard=False,
        log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": str(ROOT), "PEER": "ray"}},
    )
    serve.start(
        http_options={"host": "127.0.0.1", "port": args.port},
        logging_config={"enable_access_log": False},  # as the other servers: no access log
    )
    serve.run(Ranker.bind(), route_prefix="/", blocking=False)
    stop: list[int] = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    while not stop:
        time.sleep(0.2)
    serve.shutdown()
    ray.shutdown()


if __name__ == "__main__":
    main()
