"""The serving side of the ``mmitf`` command line: ``serve``, ``predict`` and ``detector``.

Nothing here imports torch or ``model_export``: a machine that only serves installs neither."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from app.inference.engine import MODEL_NAMES

if TYPE_CHECKING:
    from app.settings import Settings


def register(sub: Any) -> None:
    """Add the serving commands to the ``mmitf`` parser's subcommands."""
    p = sub.add_parser("serve", help="run the service on the shipped weights")
    p.add_argument("--host", help="default 0.0.0.0 ($MMITF_HOST)")
    p.add_argument("--port", type=int, help="default 8000 ($MMITF_PORT)")
    p.add_argument("--grpc-port", type=int, help="default 8001, 0 off ($MMITF_GRPC_PORT)")
    p.add_argument("--weights", type=Path, help="weights folder ($MMITF_WEIGHTS_DIR)")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("predict", help="run the image pipeline on one frame, print the JSON")
    p.add_argument("image", type=Path, help="a JPEG or PNG frame")
    p.add_argument("--objects", type=Path, help="JSON list of {label, centroid | box}")
    p.add_argument("--model", choices=MODEL_NAMES)
    p.add_argument("--top-k", type=int, dest="top_k")
    p.add_argument("--weights", type=Path, help="weights folder ($MMITF_WEIGHTS_DIR)")
    p.add_argument("--queries", nargs="+", help="without --objects: what the detector looks for")
    p.add_argument("--out", type=Path, help="also write the frame with the answer drawn (JPEG)")
    p.set_defaults(func=cmd_predict)

    p = sub.add_parser("detector", help="the object detector: export, fetch, or a tiny stand-in")
    p.add_argument("action", choices=["export", "fetch", "tiny"],
                   help="export: a local checkpoint (folder or cached model id) to ONNX; "
                   "fetch: download it (needs internet), then export; tiny: write a tiny random "
                   "OWLv2 checkpoint, to try the plumbing offline")  # fmt: skip
    p.add_argument("--model", help="checkpoint (default $MMITF_DETECTOR_MODEL)")
    p.add_argument("--out", type=Path, help="default $MMITF_DETECTOR_DIR (weights/detector)")
    p.add_argument("--queries", nargs="+", help="the default queries to embed")
    p.add_argument("--int8", action="store_true", help="also write the int8 image graph")
    p.add_argument("--check-images", nargs="+", type=Path, metavar="IMAGE",
                   help="with --int8: photos (or folders of them) on which to compare int8's "
                   "detections with fp32's; the figures go to detector.json")  # fmt: skip
    p.set_defaults(func=cmd_detector)

    p = sub.add_parser("hands", help="MediaPipe's hand models: export them to ONNX")
    p.add_argument("action", choices=["export"],
                   help="export: convert the palm detector and landmark model of the mediapipe "
                   "0.10.21 wheel to ONNX, check them against TFLite, write the manifest "
                   "(needs the hands-export extra, in an environment of its own)")  # fmt: skip
    p.add_argument("--wheel", type=Path,
                   help="the mediapipe 0.10.21 wheel (pip download mediapipe==0.10.21 "
                   "--no-deps); "
                   "default: the installed mediapipe's files")  # fmt: skip
    p.add_argument("--out", type=Path, help="default weights/hands")
    p.add_argument("--sets", nargs="+", choices=["full", "lite"], default=["full", "lite"])
    p.set_defaults(func=cmd_hands)


def cmd_hands(args: argparse.Namespace) -> int:
    from app.settings.inference import DEFAULT_WEIGHTS

    try:
        from model_export.hand_models import ExportError, export
    except ImportError as exc:  # pragma: no cover - the extra is missing
        print(f"mmitf hands: {exc}; install the hands-export extra", file=sys.stderr)
        return 2
    out = args.out or DEFAULT_WEIGHTS / "hands"
    try:
        manifest = export(out, args.wheel, tuple(args.sets))
    except (ExportError, ImportError) as exc:
        print(f"mmitf hands export: {exc}", file=sys.stderr)
        return 2
    for name, entry in manifest["files"].items():
        worst = max(entry["checks"]["max_abs_diff"].values())
        print(f"{out / name}: {entry['bytes']:,} bytes, within {worst:.1e} of TFLite")
    return 0


def _settings(args: argparse.Namespace) -> Settings:
    from app.settings import Settings

    overrides = {
        k: v
        for k, v in {
            "host": getattr(args, "host", None),
            "port": getattr(args, "port", None),
            "grpc_port": getattr(args, "grpc_port", None),
            "weights_dir": getattr(args, "weights", None),
        }.items()
        if v is not None
    }
    return Settings(**overrides)


def cmd_serve(args: argparse.Namespace) -> int:
    from app.access import KeyRing, KeysError
    from app.grpc.server import GrpcUnavailable, enabled
    from app.hands.models import HandModels, HandModelsError
    from app.inference.engine import WeightsError, load_models, resolve_default
    from app.server import serve
    from app.vision.objects import DetectorError, verify

    settings = _settings(args)
    try:  # the checks the lifespan makes, so a bad weights or detector folder fails with its reason
        models = load_models(settings.weights_dir, providers=settings.execution_providers)
        resolve_default(models, settings.default_model, settings.weights_dir)
        if settings.detector_dir.exists():
            verify(settings.detector_dir)
        KeyRing.load(settings.api_keys, settings.api_keys_file)
        HandModels(
            settings.hands_dir,
            complexity=settings.hand_model_complexity,
            providers=settings.execution_providers,
        )  # they load and match their manifest
        enabled(settings)  # a gRPC port set on purpose needs the grpc extra
    except (WeightsError, DetectorError, KeysError, HandModelsError, GrpcUnavailable) as exc:
        print(f"mmitf serve: refusing to start: {exc}", file=sys.stderr)
        return 2
    serve(settings)
    return 0


def _read_objects(path: Path) -> list[Any]:
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON: {exc}") from exc
    if isinstance(data, dict):
        data = data.get("objects", data)
    if not isinstance(data, list):
        raise ValueError(f'{path}: expected a JSON list of objects, or {{"objects": [...]}}')
    return data


def cmd_predict(args: argparse.Namespace) -> int:
    import asyncio
    import time

    from pydantic import TypeAdapter, ValidationError

    from app.errors import ServiceError, _describe
    from app.hands.batched import Hands
    from app.hands.models import HandModelsError
    from app.inference.engine import load_models
    from app.inference.predictor import Predictor
    from app.main import load_object_finder
    from app.pipeline import ImageRequest, Pipeline
    from app.schemas.requests import ObjectIn
    from app.vision.object_finder import ObjectFinder
    from app.vision.objects import DetectorError

    settings = _settings(args)
    objects = None
    if args.objects:
        try:
            objects = TypeAdapter(list[ObjectIn]).validate_python(_read_objects(args.objects))
        except ValidationError as exc:
            raise ValueError(f"{args.objects}: {_describe(exc.errors())}") from exc
    finder = None
    if objects is None:
        finder = ObjectFinder(*load_object_finder(settings), max_waiting=settings.max_image_queue)
        if not finder.available:
            finder.close()
            raise ValueError(
                f"{finder.status}; or pass the frame's objects with --objects objects.json "
                "(the JSON list of {label, centroid | box})"
            )

    async def run() -> str:
        predictor = Predictor(load_models(settings.weights_dir), settings)
        hands = Hands(settings)
        await predictor.start()
        await hands.start()
        pipeline = Pipeline(predictor, hands, settings, objects=finder)
        try:
            req = ImageRequest(Path(args.image).read_bytes(), objects, args.top_k, args.model,
                               args.queries)  # fmt: skip
            deadline = time.monotonic() + 600  # a command, not a client: it waits
            if args.out is None:
                result = await pipeline.predict_image(req, deadline)
            else:
                result, jpeg = await pipeline.predict_image_annotated(req, deadline)
                Path(args.out).write_bytes(jpeg)
            return json.dumps(result, indent=2)
        finally:
            await predictor.stop(1.0)
            await hands.stop(1.0)
            pipeline.close()
            if finder is not None:
                finder.close()

    try:
        print(asyncio.run(run()))
    except (ServiceError, DetectorError, HandModelsError) as exc:
        print(f"mmitf predict: {getattr(exc, 'message', exc)}", file=sys.stderr)
        return 2
    return 0


def _image_files(paths: list[Path]) -> list[Path]:
    """Files as given, and the JPEG / PNG files of folders, sorted."""
    from app.vision.objects import DetectorError

    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files += sorted(p for p in path.iterdir()
                            if p.suffix.lower() in {".jpg", ".jpeg", ".png"})  # fmt: skip
        elif path.is_file():
            files.append(path)
        else:
            raise DetectorError(f"{path}: no such file or folder")
    return files


def cmd_detector(args: argparse.Namespace) -> int:
    from app.vision.objects import DEFAULT_QUERIES, DetectorError

    settings = _settings(args)
    out = args.out or settings.detector_dir
    try:
        if args.action == "tiny":
            from model_export.detector import build_tiny_checkpoint

            print(build_tiny_checkpoint(args.out or Path("runs/owlv2-tiny")))
            return 0
        from model_export.detector import export, fetch

        model = args.model or settings.detector_model
        queries = args.queries or settings.detector_queries or DEFAULT_QUERIES
        images = _image_files(args.check_images or [])
        if images and not args.int8:
            raise DetectorError("--check-images compares int8 with fp32: add --int8")
        if args.action == "fetch":
            manifest = fetch(model, out, queries=queries, int8=args.int8, check_images=images)
        else:
            manifest = export(model, out, queries=queries, int8=args.int8, check_images=images)
    except DetectorError as exc:
        print(f"mmitf detector {args.action}: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"out": str(out), "parity": manifest["parity"], "int8": manifest["int8"]},
                     indent=1))  # fmt: skip
    return 0
