"""``Client`` and ``AsyncClient``: ``POST /predict`` with keypoints or a frame, retried on 503."""

from __future__ import annotations

import asyncio
import json
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

from mmitf_client.bodies import keypoints_body
from mmitf_client.errors import ConnectionFailed, MmitfError, Unavailable, from_response
from mmitf_client.results import Prediction
from mmitf_client.space import Camera, camera_json
from mmitf_client.stream import Stream

Point = Sequence[float]


@dataclass(frozen=True)
class Retry:
    """Retries of a request answered 503 (``Unavailable``: starting, draining, overloaded) or
    not answered at all: at most ``attempts`` in all, waiting ``Retry-After`` when the service
    says it, else ``base_s`` doubling (with jitter) up to ``max_s``; never past the request's
    deadline. A 4xx (a 429 included) or a 504 is never retried."""

    attempts: int = 3
    base_s: float = 0.05
    max_s: float = 2.0

    def wait_s(self, attempt: int, err: MmitfError) -> float:
        backoff = min(self.max_s, self.base_s * 2.0**attempt) * (0.5 + random.random() / 2)
        told = min(self.max_s, float(err.retry_after_s or 0.0))
        return max(backoff, told)


Depth = bytes | str | Path  # a 16-bit PNG (``depth_png`` makes one), or its file


def _read(data: bytes | str | Path) -> bytes:
    return Path(data).read_bytes() if isinstance(data, str | Path) else bytes(data)


def _depth_part(depth: Depth) -> tuple[str, bytes, str]:
    png = _read(depth)
    if png[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("the depth must be a 16-bit PNG (mmitf_client.depth_png makes one)")
    return ("depth.png", png, "image/png")


def _image_request(
    image: bytes | str | Path,
    objects: Sequence[dict[str, Any]] | None,
    camera: dict[str, Any] | None = None,
    depth: Depth | None = None,
) -> dict[str, Any]:
    data = _read(image)
    if data[:3] == b"\xff\xd8\xff":
        kind = "image/jpeg"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        kind = "image/png"
    else:
        raise ValueError("the image is neither a JPEG nor a PNG")
    if depth is not None and camera is None:
        raise ValueError("a depth frame needs its camera (camera=Camera(fx, fy, cx, cy))")
    if objects is None and camera is None:
        return {"content": data, "headers": {"content-type": kind}}
    files: dict[str, Any] = {"image": ("frame", data, kind)}
    if objects is not None:
        files["objects"] = ("objects.json", json.dumps(list(objects)), "application/json")
    if camera is not None:
        files["camera"] = ("camera.json", json.dumps(camera), "application/json")
    if depth is not None:
        files["depth"] = _depth_part(depth)
    return {"files": files}


def _keypoints_request(body: dict[str, Any], depth: Depth | None) -> dict[str, Any]:
    if depth is None:
        return {"json": body}
    if "camera" not in body:
        raise ValueError("a depth frame needs its camera (camera=Camera(fx, fy, cx, cy))")
    keypoints = ("keypoints.json", json.dumps(body), "application/json")
    return {"files": {"keypoints": keypoints, "depth": _depth_part(depth)}}


class _Base:
    timeout_s: float

    def __init__(
        self, base_url: str, *, api_key: str | None, deadline_ms: float, retry: Retry | None
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self.deadline_ms = deadline_ms
        self.retry = retry or Retry()

    def _params(self, top_k: int | None, model: str | None) -> dict[str, Any]:
        return {k: v for k, v in {"top_k": top_k, "model": model}.items() if v is not None}

    def _outcome(self, r: httpx.Response) -> Prediction:
        if r.status_code == 200:
            try:
                return Prediction.of(r.json())
            except (ValueError, KeyError, TypeError) as exc:
                raise MmitfError(
                    f"the answer is not a prediction: {exc!r}", status=200, code="bad_answer"
                ) from exc
        try:
            payload = r.json()
        except ValueError:
            payload = None
        raise from_response(r.status_code, payload, r.headers)

    def _request(
        self, content: dict[str, Any], top_k: int | None, model: str | None, until: float
    ) -> dict[str, Any]:
        """One attempt's ``POST /predict`` arguments: the deadline left, as the header and as
        the attempt's timeout."""
        left_ms = max(1.0, (until - time.monotonic()) * 1000.0)
        headers = {**content.get("headers", {}), "X-Request-Deadline-Ms": f"{left_ms:.0f}"}
        return {
            **content,
            "params": self._params(top_k, model),
            "timeout": min(self.timeout_s, left_ms / 1000.0 + 1.0),
            "headers": headers,
        }

    def _failed(self, exc: Exception) -> MmitfError:
        if isinstance(exc, MmitfError):
            return exc
        return ConnectionFailed(f"no answer from {self.base_url}: {exc!r}")

    def _retryable(self, err: MmitfError, attempt: int, until: float) -> float | None:
        """The wait before the next attempt, or None: give up."""
        if not isinstance(err, Unavailable | ConnectionFailed):
            return None
        if attempt + 1 >= self.retry.attempts:
            return None
        wait = self.retry.wait_s(attempt, err)
        return wait if time.monotonic() + wait < until else None


class Client(_Base):
    """A blocking client: ``with Client(url) as c: c.predict_keypoints(...)``."""

    def __init__(
        self,
        base_url: str = "http://localhost:8000",
        *,
        api_key: str | None = None,
        deadline_ms: float = 2000.0,
        retry: Retry | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        super().__init__(base_url, api_key=api_key, deadline_ms=deadline_ms, retry=retry)
        self.timeout_s = timeout_s
        self._http = httpx.Client(base_url=self.base_url, headers=self.headers, timeout=timeout_s)

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def predict_keypoints(
        self,
        width: int,
        height: int,
        hands: Sequence[Any],
        objects: Sequence[dict[str, Any]],
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
        camera: Camera | dict[str, Any] | None = None,
        depth: Depth | None = None,
    ) -> Prediction:
        """A controller's keypoints; with ``camera`` (and ``depth``) the answer in metres."""
        body = keypoints_body(width, height, hands, objects, top_k, camera_json(camera))
        return self._post(_keypoints_request(body, depth), None, model, deadline_ms)

    def predict_image(
        self,
        image: bytes | str | Path,
        objects: Sequence[dict[str, Any]] | None = None,
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
        camera: Camera | dict[str, Any] | None = None,
        depth: Depth | None = None,
    ) -> Prediction:
        """A JPEG or PNG frame; with ``camera`` (and ``depth``, aligned) the answer in metres."""
        content = _image_request(image, objects, camera_json(camera), depth)
        return self._post(content, top_k, model, deadline_ms)

    def _post(
        self,
        content: dict[str, Any],
        top_k: int | None,
        model: str | None,
        deadline_ms: float | None,
    ) -> Prediction:
        until = time.monotonic() + (deadline_ms or self.deadline_ms) / 1000.0
        attempt = 0
        while True:
            try:
                return self._outcome(
                    self._http.post("/predict", **self._request(content, top_k, model, until))
                )
            except (httpx.HTTPError, MmitfError) as exc:
                err = self._failed(exc)
            wait = self._retryable(err, attempt, until)
            if wait is None:
                raise err
            time.sleep(wait)
            attempt += 1


class AsyncClient(_Base):
    """The same for asyncio: ``async with AsyncClient(url) as c: await c.predict_keypoints(...)``;
    ``c.stream(...)`` opens a stream (``mmitf_client.stream``)."""

    def __init__(
        self,
        base_url: str = "http://localhost:8000",
        *,
        api_key: str | None = None,
        deadline_ms: float = 2000.0,
        retry: Retry | None = None,
        timeout_s: float = 30.0,
    ) -> None:
        super().__init__(base_url, api_key=api_key, deadline_ms=deadline_ms, retry=retry)
        self.api_key = api_key
        self.timeout_s = timeout_s
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self.headers, timeout=timeout_s
        )

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def predict_keypoints(
        self,
        width: int,
        height: int,
        hands: Sequence[Any],
        objects: Sequence[dict[str, Any]],
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
        camera: Camera | dict[str, Any] | None = None,
        depth: Depth | None = None,
    ) -> Prediction:
        """A controller's keypoints; with ``camera`` (and ``depth``) the answer in metres."""
        body = keypoints_body(width, height, hands, objects, top_k, camera_json(camera))
        return await self._post(_keypoints_request(body, depth), None, model, deadline_ms)

    async def predict_image(
        self,
        image: bytes | str | Path,
        objects: Sequence[dict[str, Any]] | None = None,
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
        camera: Camera | dict[str, Any] | None = None,
        depth: Depth | None = None,
    ) -> Prediction:
        """A JPEG or PNG frame; with ``camera`` (and ``depth``, aligned) the answer in metres."""
        content = _image_request(image, objects, camera_json(camera), depth)
        return await self._post(content, top_k, model, deadline_ms)

    async def _post(
        self,
        content: dict[str, Any],
        top_k: int | None,
        model: str | None,
        deadline_ms: float | None,
    ) -> Prediction:
        until = time.monotonic() + (deadline_ms or self.deadline_ms) / 1000.0
        attempt = 0
        while True:
            try:
                return self._outcome(
                    await self._http.post("/predict", **self._request(content, top_k, model, until))
                )
            except (httpx.HTTPError, MmitfError) as exc:
                err = self._failed(exc)
            wait = self._retryable(err, attempt, until)
            if wait is None:
                raise err
            await asyncio.sleep(wait)
            attempt += 1

    def stream(
        self,
        objects: Sequence[dict[str, Any]] | None = None,
        config: dict[str, Any] | None = None,
        **options: Any,
    ) -> Stream:
        return Stream(
            self.base_url, objects=objects, config=config, api_key=self.api_key, **options
        )
