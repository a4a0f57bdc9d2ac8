"""The ``mmitf`` command line.

    mmitf serve                    run the service (uvicorn) on the shipped weights
    mmitf predict IMAGE            the service's image pipeline in-process, printing its JSON
    mmitf detector ACTION          the object detector: export, fetch, or a tiny stand-in
    mmitf hands export             MediaPipe's hand models to ONNX (weights/hands/)
    mmitf data OUT                 write a dataset of simulated base samples and the paper's split
    mmitf synth --preview FILE     draw simulated samples (or, with --real, real frames) to a PNG
    mmitf train --data DIR         train MM-ITF (two or three modalities) or the baseline's MLP
    mmitf export CKPT... --out DIR export checkpoints to ONNX, check parity, write the manifest
    mmitf evaluate --data DIR      the paper's protocol on the shipped weights (and --cv)

This package sits above both sides: the serving commands (``mmitf_cli/serving.py``) import the
service (``app``), the others (``training.py``, ``evaluation.py``, and the exports of
``serving.py``) the training side (``model_export``), each only when its command runs, so a
serving install starts without torch.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from mmitf_cli import evaluation, serving, training


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mmitf", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    serving.register(sub)
    training.register(sub)
    evaluation.register(sub)
    return parser


# the extras (pyproject.toml) whose modules a serving install lacks, by top-level module
TRAIN = ("torch", "onnx", "onnxscript", "tqdm", "matplotlib", "transformers", "safetensors")
EXTRAS = {
    **dict.fromkeys((*TRAIN, "huggingface_hub"), "train"),
    **dict.fromkeys(("tensorflow", "tf2onnx"), "hands-export"),
}


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.invocation = " ".join(["mmitf", *argv])  # recorded in datasets and checkpoints
    try:
        code: int = args.func(args)
    except (OSError, ValueError, KeyError) as exc:  # a file that is missing or bad
        print(f"mmitf {args.command}: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:  # a command of an extra this install does not have
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        if extra is None:
            raise
        print(
            f"mmitf {args.command}: needs {exc.name}, which this install does not have: "
            f"pip install 'mmitf[{extra}]'",
            file=sys.stderr,
        )
        return 2
    return code
