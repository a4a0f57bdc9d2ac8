"""ONNX Runtime's execution providers as a setting (``MMITF_EXECUTION_PROVIDERS``): accelerators
where the installed onnxruntime has them, the CPU otherwise and always last; one asked for that
is missing stops the start with what to install. Here (a CPU build) only the fallback runs."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import onnxruntime as ort
import pytest

from app.inference.engine import WeightsError, resolve_providers

from .helpers import ROOT, free_port, running_service

GPU_BUILD = ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"]
CPU_BUILD = ["CPUExecutionProvider"]


def test_auto_takes_the_accelerators_installed_then_the_cpu() -> None:
    assert resolve_providers(["auto"], GPU_BUILD) == GPU_BUILD
    assert resolve_providers(["auto"], ["CUDAExecutionProvider", "CPUExecutionProvider"]) == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]  # fmt: skip
    assert resolve_providers(["auto"], CPU_BUILD) == CPU_BUILD
    # named, short or in full, in the order given; the CPU last whatever the order
    assert resolve_providers(["cpu", "cuda"], GPU_BUILD) == ["CUDAExecutionProvider", *CPU_BUILD]
    assert resolve_providers(["CUDAExecutionProvider"], GPU_BUILD) == [
        "CUDAExecutionProvider", "CPUExecutionProvider"]  # fmt: skip
    assert resolve_providers(["cpu"], GPU_BUILD) == CPU_BUILD


def test_a_provider_that_is_not_installed_says_what_to_install() -> None:
    with pytest.raises(WeightsError, match="onnxruntime-gpu") as err:
        resolve_providers(["tensorrt"], CPU_BUILD)
    assert "TensorRT" in str(err.value) or "tensorrt" in str(err.value)
    with pytest.raises(WeightsError, match="MMITF_EXECUTION_PROVIDERS=auto"):
        resolve_providers(["OpenVINOExecutionProvider"], CPU_BUILD)


@pytest.mark.system
def test_the_service_falls_back_to_the_cpu_and_says_so(tmp_path: Path) -> None:
    """The default (auto) on this onnxruntime: every session on the CPU, as /info reports."""
    assert "CUDAExecutionProvider" not in ort.get_available_providers()  # a CPU build here
    with running_service(tmp_path, MMITF_LOG_LEVEL="warning") as (_, port):
        info = httpx.get(f"http://127.0.0.1:{port}/info", timeout=10).json()
    assert info["execution_providers"] == {
        "requested": ["auto"], "available": ort.get_available_providers()}  # fmt: skip
    assert info["models"] and all(
        m["providers"] == ["CPUExecutionProvider"] for m in info["models"].values()
    )


@pytest.mark.system
def test_asking_for_cuda_on_a_cpu_build_refuses_to_start() -> None:
    serve = [sys.executable, "-m", "mmitf_cli", "serve", "--host", "127.0.0.1",
             "--port", str(free_port())]  # fmt: skip
    env = {"MMITF_EXECUTION_PROVIDERS": "cuda", "PATH": "/usr/bin:/bin"}
    done = subprocess.run(serve, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    last = done.stderr.strip().splitlines()[-1]  # one line: why, and what to do
    assert "refusing to start" in last and "asks for cuda" in last and "onnxruntime-gpu" in last
