"""Faults injected into the model runs, for the tests of what the service does when inference
raises or hangs (``tests/test_faults.py``). Off unless the environment names a control file,
``MMITF_TEST_FAULTS=/path/to/faults.json``; no setting, no route and no request can turn it on.

The file is read before every batch (a test rewrites it while the service runs); absent, empty
or unreadable, no fault. Its JSON: ``{"mode": "raise"}`` (every batch raises), or
``{"mode": "hang", "seconds": 5}`` (every batch first sleeps that long), with ``"model": name``
to hit one model only.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

ENV = "MMITF_TEST_FAULTS"
T = TypeVar("T")
R = TypeVar("R")


class InjectedFault(RuntimeError):
    """What a batch raises in ``raise`` mode."""


def _fault(path: Path) -> dict[str, Any] | None:
    try:
        text = path.read_text()
    except OSError:
        return None
    try:
        fault = json.loads(text) if text.strip() else None
    except json.JSONDecodeError:
        return None
    return fault if isinstance(fault, dict) else None


def with_faults(
    model: str, fn: Callable[[list[T]], Sequence[R]]
) -> Callable[[list[T]], Sequence[R]]:
    """``fn`` itself unless ``MMITF_TEST_FAULTS`` is set; else ``fn`` behind the control file."""
    control = os.environ.get(ENV)
    if not control:
        return fn
    path = Path(control)

    def run(items: list[T]) -> Sequence[R]:
        fault = _fault(path)
        if fault is not None and fault.get("model", model) == model:
            if fault.get("mode") == "raise":
                raise InjectedFault(f"injected fault in {model}'s batch ({ENV})")
            if fault.get("mode") == "hang":
                time.sleep(float(fault.get("seconds", 5)))
        return fn(items)

    return run
