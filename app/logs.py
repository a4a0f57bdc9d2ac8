"""The service's log records: each carries the running request's id (``request_id``, ``-``
outside a request), as text or as one JSON object a line (``MMITF_LOG_FORMAT=json``)."""

from __future__ import annotations

import logging
import time
from typing import Any

import orjson

from app.errors import request_id

TEXT_FORMAT = "%(levelprefix)s [%(request_id)s] %(message)s"
ACCESS_FORMAT = (
    '%(levelprefix)s [%(request_id)s] %(client_addr)s - "%(request_line)s" %(status_code)s'
)


class RequestIdFilter(logging.Filter):
    """Puts the running request's id (or ``-``) on every record as ``request_id``."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = request_id.get() or "-"
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``time`` (UTC, ISO 8601), ``level``, ``logger``, ``message``,
    ``request_id``, and ``exc`` with the traceback when there is one; uvicorn's access lines
    add ``client``, ``request`` and ``status``."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": request_id.get(),
        }
        if (
            record.name == "uvicorn.access"
            and isinstance(record.args, tuple)
            and len(record.args) == 5
        ):
            client, method, path, version, status = record.args
            out.update(client=client, request=f"{method} {path} HTTP/{version}", status=status)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return orjson.dumps(out).decode()
