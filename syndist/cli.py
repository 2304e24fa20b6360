"""The ``syndist`` command line (hand-written): parses arguments and calls functions the chapters export.

Commands::

    syndist export [--check]          write syndist/ and exercises/ from the chapters (literate.py)
    syndist generate --out DIR ...    render a synthetic fisheye dataset (syndist.scenes, chapter 02)
    syndist train --config FILE [--set K=V ...] --out RUN   train (syndist.train, chapter 09)
    syndist evaluate --checkpoint CKPT --data ROOT --layout woodscape|kitti|synthetic [--split S]
    syndist predict --checkpoint CKPT --input IMAGE|DIR --out DIR
    syndist import / export-onnx      a recording as a dataset, the network as ONNX (syndist.deploy, chapter 11)

Options of a command that takes a configuration are built from that configuration's dataclass, so the
command line and the code never disagree: each field is an option, its metadata ``help`` the help text.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
from collections.abc import Sequence
from pathlib import Path

from syndist import literate


def add_dataclass_arguments(parser: argparse.ArgumentParser, config_type: type) -> None:
    """Add one ``--option`` per field of a dataclass (``snake_case`` becomes ``--kebab-case``).

    Booleans get ``--name/--no-name``; a field's ``metadata`` may hold ``help`` and ``choices``; a field
    without a default is required.
    """
    hints = typing.get_type_hints(config_type)
    for f in dataclasses.fields(config_type):
        if not f.init:
            continue
        flag = "--" + f.name.replace("_", "-")
        kind = hints[f.name]
        kwargs: dict = {"dest": f.name, "help": f.metadata.get("help", "")}
        has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        if has_default:
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            kwargs["default"] = default
            kwargs["help"] += f" (default: {default})"
        else:
            kwargs["required"] = True
        if kind is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        else:
            origin = typing.get_origin(kind)
            if origin is typing.Union or origin is getattr(__import__("types"), "UnionType", None):
                kind = next(a for a in typing.get_args(kind) if a is not type(None))
            if typing.get_origin(kind) is tuple:
                item = typing.get_args(kind)[0]
                kwargs.update(type=item, nargs="+")
            elif typing.get_origin(kind) is typing.Literal:
                kwargs.update(choices=list(typing.get_args(kind)))
            else:
                kwargs["type"] = kind
            if "choices" in f.metadata:
                kwargs["choices"] = f.metadata["choices"]
        parser.add_argument(flag, **kwargs)


def dataclass_from_args(config_type: type, args: argparse.Namespace):
    """Build a configuration dataclass from parsed arguments (tuples stay tuples)."""
    values = {}
    for f in dataclasses.fields(config_type):
        if f.init and hasattr(args, f.name):
            value = getattr(args, f.name)
            values[f.name] = tuple(value) if isinstance(value, list) else value
    return config_type(**values)


def _cmd_export(args: argparse.Namespace) -> int:
    root = literate.find_root(Path(args.root) if args.root else None)
    try:
        found = literate.export(root, check=args.check)
    except literate.ExportError as error:
        print(f"syndist export: {error}", file=sys.stderr)
        return 2
    if args.check:
        if not found:
            print("syndist export --check: the package and the exercises match the chapters")
            return 0
        for item in found:
            print(f"{item.path.relative_to(root)}: {item.reason}", file=sys.stderr)
            if item.diff:
                print(item.diff[:4000], file=sys.stderr)
        print("Run `syndist export`, review, commit.", file=sys.stderr)
        return 1
    for item in found:
        print(f"{item.path.relative_to(root)}: {'removed' if item.reason.startswith('stale') else 'written'}")
    if not found:
        print("syndist export: nothing to do, everything matches the chapters")
    return 0


def _optional(module: str, chapter: str):
    """Import a module exported by a later chapter, or explain that it does not exist yet."""
    import importlib

    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        if error.name == module:
            raise SystemExit(f"syndist: {module} is not built yet (it is exported by {chapter})") from None
        raise


def _generate_parser(sub: argparse._SubParsersAction, with_options: bool) -> None:
    """The ``generate`` command; its options come from ``syndist.scenes.GenerateConfig``.

    The scenes module is imported only when ``generate`` is the command, so ``syndist export`` works even
    while a chapter (and so its module) is half-written.
    """
    parser = sub.add_parser(
        "generate",
        help="render a synthetic fisheye (WoodScape layout) or pinhole (KITTI layout) dataset",
        description="Render synthetic street sequences with exact distance, semantics and poses. "
        "The same arguments always write the same bytes.",
    )
    if not with_options:
        return
    config_type = _optional("syndist.scenes", "chapter 02").GenerateConfig
    add_dataclass_arguments(parser, config_type)
    parser.set_defaults(func=_cmd_generate, config_type=config_type)


def _cmd_generate(args: argparse.Namespace) -> int:
    from syndist.scenes import generate_dataset

    try:
        config = dataclass_from_args(args.config_type, args)
        config.validate()
    except ValueError as error:  # a bad option value: say which, as argparse would, without a traceback
        print(f"syndist generate: {error}", file=sys.stderr)
        return 2
    out = generate_dataset(config)
    print(f"syndist generate: wrote {out}")
    return 0


def _train_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "train", help="train SynDistNet on WoodScape, KITTI or the synthetic world",
        description="Train SynDistNet (syndist.train, chapter 09). The configuration is a YAML or JSON file of "
        "TrainConfig's sections (configs/ has the paper's and a laptop's), changed by --set overrides. Several "
        "processes: torchrun --standalone --nproc_per_node N -m syndist.cli train ...",
    )
    parser.add_argument("--config", default=None, help="YAML or JSON configuration (default: TrainConfig's defaults)")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                        help="override a field, e.g. --set optim.lr=3e-4 data.batch_size=8")
    parser.add_argument("--out", default=None, help="run folder (run.out): config, log, checkpoints")
    parser.add_argument("--resume", default=None, metavar="PATH|auto",
                        help="continue a checkpoint, or 'auto': the newest in the run folder")
    parser.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    train = _optional("syndist.train", "chapter 09")
    overrides = list(args.overrides) + ([f"run.out={args.out}"] if args.out else [])
    try:
        config = train.load_config(args.config, overrides)
    except train.ConfigError as error:
        print(f"syndist train: {error}", file=sys.stderr)
        return 2
    try:
        result = train.train(config, resume=args.resume)
    except (train.CheckpointError, train.NonFiniteLossError, train.TrainingOutOfMemoryError, ValueError) as error:
        print(f"syndist train: {error}", file=sys.stderr)
        return 1
    if result.get("eval"):
        print(train.format_table({"validation": result["eval"]}))
    return 0


def _evaluate_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "evaluate", help="evaluate a checkpoint: distance metrics and mIoU",
        description="Distance measures of Eigen et al. (Abs Rel, Sq Rel, RMSE, RMSE log, δ < 1.25ⁿ; capped at "
        "40 m fisheye, 80 m KITTI) and mIoU of a checkpoint on a dataset (syndist.train, chapter 09).",
    )
    parser.add_argument("--checkpoint", required=True, help="a checkpoint written by syndist train")
    parser.add_argument("--data", default=None, help="dataset folder (omit for the on-the-fly synthetic worlds)")
    parser.add_argument("--layout", choices=["woodscape", "kitti", "synthetic"], default="synthetic",
                        help="the folder's layout; 'synthetic' is a `syndist generate` folder (WoodScape layout)")
    parser.add_argument("--split", default="val", help="split name (root/NAME.txt); 'all' for every sample")
    parser.add_argument("--baselines", default=None, metavar="SPLIT",
                        help="also evaluate a constant and a per-row median distance fitted on this split")
    parser.add_argument("--baselines-data", default=None, metavar="ROOT",
                        help="the folder whose --baselines split fits the baselines (default: --data)")
    parser.add_argument("--max-distance", type=float, default=None, help="cap, metres (default: 40 fisheye, 80 KITTI)")
    parser.add_argument("--batch-size", type=int, default=4, help="images per forward pass")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--out", default=None, help="write the metrics as JSON to this file")
    parser.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    train = _optional("syndist.train", "chapter 09")
    try:
        results = train.evaluate_checkpoint(args.checkpoint, args.data, args.layout,
                                            None if args.split == "all" else args.split, args.baselines,
                                            args.batch_size, args.max_distance, args.device, args.baselines_data)
    except (train.CheckpointError, ValueError) as error:
        print(f"syndist evaluate: {error}", file=sys.stderr)
        return 1
    print(train.format_table(results))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        print(f"syndist evaluate: wrote {args.out}")
    return 0


def _predict_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "predict", help="predict distance and semantics for images",
        description="Colourised distance and segmentation PNGs, and the raw distance as a 16-bit PNG (metres × "
        "256, the datasets' encoding), for one image or every PNG of a folder (syndist.train, chapter 09).",
    )
    parser.add_argument("--checkpoint", required=True, help="a checkpoint written by syndist train")
    parser.add_argument("--input", required=True, help="a PNG image or a folder of them")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--max-distance", type=float, default=40.0, help="top of the colour scale, metres")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.set_defaults(func=_cmd_predict)


def _cmd_predict(args: argparse.Namespace) -> int:
    train = _optional("syndist.train", "chapter 09")
    source = Path(args.input)
    inputs = sorted(source.glob("*.png")) if source.is_dir() else [source]
    if not inputs or not all(p.is_file() for p in inputs):
        print(f"syndist predict: {source}: no such image, or a folder without PNG images", file=sys.stderr)
        return 1
    try:
        written = train.predict_images(args.checkpoint, inputs, args.out, args.device, args.max_distance)
    except (train.CheckpointError, ValueError) as error:
        print(f"syndist predict: {error}", file=sys.stderr)
        return 1
    print(f"syndist predict: wrote {len(written)} files to {args.out}")
    return 0


def _import_parser(sub: argparse._SubParsersAction) -> None:
    """The ``import`` command: a recording to a WoodScape-layout dataset (syndist.deploy, chapter 11)."""
    parser = sub.add_parser(
        "import",
        help="import a fisheye video (or frames), an OpenCV calibration and a speed log as a WoodScape dataset",
        description="Write a recording as a WoodScape-layout folder that WoodScapeDataset (and syndist train) "
        "reads: images, previous images, calibration JSON per frame, vehicle data (timestamps in µs, speed in "
        "km/h). Without --speed the scale is unknown: a warning, a nominal speed, evaluate with median scaling.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", type=Path, help="a video file, decoded by OpenCV's VideoCapture")
    source.add_argument("--frames", type=Path, help="a folder of images (read in name order; needs --fps)")
    parser.add_argument("--calibration", type=Path, required=True,
                        help="OpenCV fisheye calibration (cv2.FileStorage YAML, XML or JSON with K and D)")
    parser.add_argument("--speed", type=Path, default=None,
                        help="CSV with a header time_s,speed_kmh (or speed_mps); seconds from the first frame")
    parser.add_argument("--every", type=int, default=1, help="keep every N-th frame as a sample (default: 1)")
    parser.add_argument("--fps", type=float, default=None, help="frame rate (default: the video's own)")
    parser.add_argument("--camera-name", default="FV", choices=["FV", "MVL", "MVR", "RV"],
                        help="WoodScape camera name of the samples (default: FV)")
    parser.add_argument("--min-speed-kmh", type=float, default=1.0,
                        help="skip pairs slower than this: the car stands still (default: 1.0)")
    parser.add_argument("--max-error", type=float, default=1.0,
                        help="largest reprojection difference (px) accepted for the lens fit (default: 1.0)")
    parser.add_argument("--out", type=Path, required=True, help="output folder (created)")
    parser.set_defaults(func=_cmd_import)


def _cmd_import(args: argparse.Namespace) -> int:
    from syndist.deploy import RecordingError, import_recording

    try:
        summary = import_recording(args.out, args.calibration, video=args.video, frames=args.frames,
                                   speed=args.speed, every=args.every, fps=args.fps, camera_name=args.camera_name,
                                   min_speed_kmh=args.min_speed_kmh, max_error=args.max_error)
    except (RecordingError, ValueError, FileNotFoundError) as error:
        print(f"syndist import: {error}", file=sys.stderr)
        return 2
    print(f"syndist import: wrote {summary.samples} samples from {summary.frames} frames to {summary.out} "
          f"({summary.standing} standing pairs skipped; lens fit within {summary.fit_error:.3f} px"
          f"{'' if summary.metric_scale else '; no speed: scale-ambiguous'})")
    return 0


def _export_onnx_parser(sub: argparse._SubParsersAction, with_options: bool) -> None:
    """The ``export-onnx`` command (syndist.deploy, chapter 11); the network's options come from
    ``SynDistNetConfig``, loaded only when this is the command."""
    parser = sub.add_parser(
        "export-onnx",
        help="export the inference network (distance and semantics) to ONNX",
        description="Export SynDistNet's inference network to ONNX for one input size, the attention and "
        "pixel-adaptive layers in standard operators. --checkpoint takes a file saved with "
        "torch.save(model.state_dict(), path) (or a dict holding it under 'model'); the network options must "
        "match the ones it was trained with. Without --checkpoint the weights are random (a test of the "
        "export).",
    )
    parser.add_argument("--checkpoint", type=Path, default=None, help="state_dict file of the trained network")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    parser.add_argument("--size", default="512x256", help="input WIDTHxHEIGHT, multiples of 32 (default: 512x256)")
    parser.add_argument("--opset", type=int, default=18, help="ONNX operator set (default: 18)")
    if not with_options:
        return
    config_type = _optional("syndist.models.syndistnet", "chapter 06").SynDistNetConfig
    group = parser.add_argument_group("network (SynDistNetConfig)")
    add_dataclass_arguments(group, config_type)
    parser.set_defaults(func=_cmd_export_onnx, config_type=config_type)


def _cmd_export_onnx(args: argparse.Namespace) -> int:
    import torch

    from syndist.deploy import export_onnx, load_state_dict_file
    from syndist.models.syndistnet import SynDistNet

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        print(f"syndist export-onnx: --size: expected WIDTHxHEIGHT like 512x256, got {args.size!r}", file=sys.stderr)
        return 2
    try:
        config = dataclass_from_args(args.config_type, args)
        if args.checkpoint is None:
            torch.manual_seed(0)
            model = SynDistNet(config)
        else:
            model = load_state_dict_file(args.checkpoint, config)
        path = export_onnx(model, args.out, width, height, args.opset)
    except (ValueError, FileNotFoundError, ImportError) as error:
        print(f"syndist export-onnx: {error}", file=sys.stderr)
        return 2
    print(f"syndist export-onnx: wrote {path} ({width}×{height}"
          f"{'' if args.checkpoint else ', random weights: no --checkpoint'})")
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; ``command`` (the first argument) says which command's options to load."""
    parser = argparse.ArgumentParser(
        prog="syndist",
        description="SynDistNet rebuilt: self-supervised fisheye distance estimation guided by semantics.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    export = sub.add_parser(
        "export",
        help="write syndist/ and exercises/ from the chapters in book/",
        description="Write every generated module from the chapters, and every exercise template from its "
        "solution. With --check, write nothing and fail when anything differs.",
    )
    export.add_argument("--check", action="store_true", help="compare only; exit 1 naming what differs")
    export.add_argument("--root", default=None, help="repository root (default: found above the current folder)")
    export.set_defaults(func=_cmd_export)
    _generate_parser(sub, with_options=command == "generate")
    _train_parser(sub)
    _evaluate_parser(sub)
    _predict_parser(sub)
    _import_parser(sub)
    _export_onnx_parser(sub, with_options=command == "export-onnx")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
