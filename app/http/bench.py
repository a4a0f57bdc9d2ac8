"""Routes for the load benchmark only (``MMITF_BENCH_ROUTES=1``; never in the OpenAPI spec).

- ``POST /_bench/features``: parse and validate the keypoints body and compute the features, no
  model: the ceiling any /predict can approach;
- ``POST /_bench/direct``: what ``POST /predict`` does for that body (the same model choice,
  observation, ranking and response), with the model run per request in the handler itself, no queue
  and no thread: what the batching queue is measured against.
"""

from __future__ import annotations

import time

import orjson
from fastapi import APIRouter, Request, Response

from app.http.deps import state_of
from app.http.requests import loads
from app.inference.batches import Job, batch_features, batch_function
from app.observation import Observation, keypoints_observation, new_timings, response
from app.schemas.requests import PredictRequest
from app.state import ServiceState

router = APIRouter(include_in_schema=False)


async def _observation(request: Request, state: ServiceState) -> tuple[PredictRequest, Observation]:
    req = PredictRequest.model_validate(loads(await request.body(), "the body"))
    return req, keypoints_observation(req, state.settings)


@router.post("/_bench/features")
async def features(request: Request) -> Response:
    state = state_of(request)
    state.serving()  # as /predict does
    _, observation = await _observation(request, state)
    batch = batch_features(
        [Job(observation)]
    )  # the model's inputs, as the batch function makes them
    return Response(b'{"hands": %d}' % len(batch.pose), media_type="application/json")


@router.post("/_bench/direct")
async def direct(request: Request) -> Response:
    # the model runs right here, on the event loop: no queue, no thread hop
    start = time.perf_counter()
    state = state_of(request)
    pipeline = state.serving()
    req, observation = await _observation(request, state)
    model = pipeline.predictor.model(req.model)
    ((scores, took),) = batch_function(model)([Job(observation)])
    out = response(observation, model, scores, req.top_k, start, new_timings(inference=took * 1e3))
    return Response(orjson.dumps(out), media_type="application/json")
