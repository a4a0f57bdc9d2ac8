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


def _image_request(
    image: bytes | str | Path, objects: Sequence[dict[str, Any]] | None
) -> dict[str, Any]:
    data = Path(image).read_bytes() if isinstance(image, str | Path) else bytes(image)
    if data[:3] == b"\xff\xd8\xff":
        kind = "image/jpeg"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        kind = "image/png"
    else:
        raise ValueError("the image is neither a JPEG nor a PNG")
    if objects is None:
        return {"content": data, "headers": {"content-type": kind}}
    return {
        "files": {"image": ("frame", data, kind)},
        "data": {"objects": json.dumps(list(objects))},
    }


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
    ) -> Prediction:
        body = keypoints_body(width, height, hands, objects, top_k)  # top_k in the body
        return self._post({"json": body}, None, model, deadline_ms)

    def predict_image(
        self,
        image: bytes | str | Path,
        objects: Sequence[dict[str, Any]] | None = None,
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
    ) -> Prediction:
        return self._post(_image_request(image, objects), top_k, model, deadline_ms)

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
    ) -> Prediction:
        body = keypoints_body(width, height, hands, objects, top_k)  # top_k in the body
        return await self._post({"json": body}, None, model, deadline_ms)

    async def predict_image(
        self,
        image: bytes | str | Path,
        objects: Sequence[dict[str, Any]] | None = None,
        *,
        top_k: int | None = None,
        model: str | None = None,
        deadline_ms: float | None = None,
    ) -> Prediction:
        return await self._post(_image_request(image, objects), top_k, model, deadline_ms)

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
