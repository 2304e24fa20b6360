"""The ``syndist`` command line (hand-written): parses arguments and calls functions the chapters export.

Commands::

    syndist export [--check]          write syndist/ and exercises/ from the chapters (literate.py)
    syndist generate --out DIR ...    render a synthetic fisheye dataset (syndist.writers, appendix B)
    syndist train --config FILE [--set K=V ...] --out RUN   train (syndist.train, chapter 09)
    syndist evaluate --checkpoint CKPT --data ROOT --layout woodscape|kitti|synthetic [--split S]
    syndist predict --checkpoint CKPT --input IMAGE|DIR|VIDEO --out DIR [--point-clouds]
    syndist import / export-onnx      a recording as a dataset, the network as ONNX (syndist.recording,
                                      syndist.onnx_export: chapter 11, appendix I)
    syndist benchmark --out DIR / ablate --config FILE --out DIR   the paper's ablations (syndist.ablation, ch. 10)
        [--minutes M] [--write-configs DIR] [--report]

Options of a command that takes a configuration are built from that configuration's dataclass, so the
command line and the code never disagree: each field is an option, its metadata ``help`` the help text.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import types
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
            if origin is typing.Union or origin is types.UnionType:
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
    """The ``generate`` command; its options come from ``syndist.writers.GenerateConfig``.

    The writers module is imported only when ``generate`` is the command, so ``syndist export`` works even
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
    config_type = _optional("syndist.writers", "appendix B").GenerateConfig
    add_dataclass_arguments(parser, config_type)
    parser.set_defaults(func=_cmd_generate, config_type=config_type)


def _cmd_generate(args: argparse.Namespace) -> int:
    from syndist.writers import generate_dataset

    try:
        config = dataclass_from_args(args.config_type, args)
        config.validate()
    except ValueError as error:  # a bad option value: say which, as argparse would, without a traceback
        print(f"syndist generate: {error}", file=sys.stderr)
        return 2
    out = generate_dataset(config)
    print(f"syndist generate: wrote {out}")
    return 0


def _in_config_file(message: str, config: str | None, overrides: Sequence[str]) -> str:
    """A configuration error's message, prefixed with the configuration file where the key it names came
    from there (not from a --set override, and not already naming the file)."""
    key = message.partition(":")[0]
    set_here = any(key == o.partition("=")[0] or key.startswith(o.partition("=")[0] + ".") for o in overrides)
    if config is None or set_here or message.startswith((str(config), "--set")):
        return message
    return f"{config}: {message}"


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
    from syndist.checkpoint import CheckpointError
    from syndist.config import ConfigError, load_config
    from syndist.evaluation import format_table
    overrides = list(args.overrides) + ([f"run.out={args.out}"] if args.out else [])
    try:
        config = load_config(args.config, overrides)
    except ConfigError as error:
        print(f"syndist train: {_in_config_file(str(error), args.config, overrides)}", file=sys.stderr)
        return 2
    try:
        result = train.train(config, resume=args.resume)
    except (CheckpointError, train.NonFiniteLossError, train.TrainingOutOfMemoryError, ValueError,
            FileNotFoundError) as error:
        print(f"syndist train: {error}", file=sys.stderr)
        return 1
    if result.get("eval"):
        print(format_table({"validation": result["eval"]}))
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
    parser.add_argument("--split", default="val", help="split name (root/NAME.txt); 'all' for every sample; "
                        "KITTI also takes eigen_benchmark, the 652 Eigen test frames with annotated depth")
    parser.add_argument("--baselines", default=None, metavar="SPLIT",
                        help="also evaluate a constant and a per-row median distance fitted on this split")
    parser.add_argument("--baselines-data", default=None, metavar="ROOT",
                        help="the folder whose --baselines split fits the baselines (default: --data)")
    parser.add_argument("--max-distance", type=float, default=None, help="cap, metres (default: 40 fisheye, 80 KITTI)")
    parser.add_argument("--median-scaling", action=argparse.BooleanOptionalAction, default=None,
                        help="scale each prediction by median(ground truth) / median(prediction) of its image "
                        "(for a network trained without a metric scale; default: on for a `syndist import` "
                        "folder made without --speed or --gps, off otherwise)")
    parser.add_argument("--protocol", choices=["monodepth2", "resized"], default=None,
                        help="monodepth2: each prediction upsampled to its frame's full-resolution ground truth, "
                        "Garg's crop, 1e-3 < depth < cap (KITTI's protocol, frames without annotated depth "
                        "skipped and counted); resized: at the network's resolution (default: monodepth2 for "
                        "--layout kitti, resized otherwise)")
    parser.add_argument("--depth-root", default=None, metavar="DIR",
                        help="KITTI: where data_depth_annotated.zip was unpacked, holding train/ and val/ "
                        "(default: DATA/data_depth_annotated, then DATA)")
    parser.add_argument("--batch-size", type=int, default=4, help="images per forward pass")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    parser.add_argument("--out", default=None, help="write the metrics as JSON to this file")
    parser.set_defaults(func=_cmd_evaluate)


def _cmd_evaluate(args: argparse.Namespace) -> int:
    import json

    evaluation = _optional("syndist.evaluation", "appendix F")
    from syndist.checkpoint import CheckpointError
    try:
        scaling = evaluation.use_median_scaling(args.data, args.median_scaling)
        if scaling and args.median_scaling is None:
            print(f"syndist evaluate: {Path(args.data) / 'import.json'} says the recording has no metric "
                  "scale: every prediction is median-scaled (--no-median-scaling to turn it off)")
        results = evaluation.evaluate_checkpoint(args.checkpoint, args.data, args.layout,
                                            None if args.split == "all" else args.split, args.baselines,
                                            args.batch_size, args.max_distance, args.device, args.baselines_data,
                                            median_scaling=scaling, protocol=args.protocol,
                                            depth_root=args.depth_root)
    except (CheckpointError, ValueError) as error:
        print(f"syndist evaluate: {error}", file=sys.stderr)
        return 1
    print(("median-scaled\n" if scaling else "") + evaluation.format_table(results))
    for note in evaluation.evaluation_notes(results):
        print(f"syndist evaluate: {note}")
    skipped = results["model"].get("skipped")
    if skipped is not None:  # the monodepth2 protocol
        print(f"syndist evaluate: monodepth2's protocol (full resolution, Garg's crop); {results['model']['images']} "
              f"frames measured, {skipped} without annotated depth skipped")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
        print(f"syndist evaluate: wrote {args.out}")
    return 0


def _video_suffixes() -> tuple[str, ...]:
    """The suffixes that ``predict`` reads as a video, ``syndist.predict.VIDEO_SUFFIXES`` (appendix I), imported
    only when ``predict`` is the command; none while appendix I's module is not built."""
    try:
        from syndist.predict import VIDEO_SUFFIXES
    except ModuleNotFoundError as error:
        if error.name != "syndist.predict":
            raise
        return ()
    return VIDEO_SUFFIXES


def _predict_parser(sub: argparse._SubParsersAction, with_videos: bool) -> None:
    """The ``predict`` command; with ``with_videos`` (``predict`` is the command), its help lists the video
    suffixes, which ``syndist.predict`` holds (imported only then: it imports torch)."""
    videos = _video_suffixes() if with_videos else ()
    parser = sub.add_parser(
        "predict", help="predict distance and semantics for images or a video; point clouds",
        description="Colourised distance and segmentation PNGs, and the raw distance as a 16-bit PNG (metres × "
        "256, the datasets' encoding), for one image or every PNG or JPEG of a folder (syndist.train, chapter 09). "
        "For a video (decoded by OpenCV's VideoCapture): a video of the predictions, the network's input, "
        "its distance and segmentation side by side (NAME_predictions.mp4, mp4v). With --point-clouds: a "
        "coloured PLY per image or frame, rays × predicted distance through the camera model, in the camera "
        "or the vehicle frame (syndist.predict, chapter 11 and appendix I).",
    )
    parser.add_argument("--checkpoint", required=True, help="a checkpoint written by syndist train")
    parser.add_argument("--input", required=True, help="a PNG or JPEG image, a folder of them, or a video file" +
                        (f" ({', '.join(videos)})" if videos else ""))
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--max-distance", type=float, default=40.0, help="top of the colour scale, metres")
    parser.add_argument("--device", default="cpu", help="cpu or cuda")
    clouds = parser.add_argument_group("point clouds and video (chapter 11)")
    clouds.add_argument("--point-clouds", action="store_true",
                        help="also write NAME.ply per image (NAME_00012.ply per frame of a video): the points "
                        "inside the lens's field of view, coloured by the input")
    clouds.add_argument("--calibration", type=Path, default=None,
                        help="the camera of the inputs, at their size: an OpenCV fisheye calibration "
                        "(cv2.FileStorage YAML, XML or JSON) or a WoodScape calibration JSON (default for images "
                        "in a WoodScape folder's rgb_images: each image's calibration_data/calibration/NAME.json)")
    clouds.add_argument("--frame", choices=["camera", "vehicle"], default="camera",
                        help="the point clouds' frame: camera (OpenCV axes: x right, y down, z forward) or "
                        "vehicle (ISO 8855 through the calibration's extrinsic) (default: camera)")
    clouds.add_argument("--prediction-video", action=argparse.BooleanOptionalAction, default=True,
                        help="for a video input, write the video of the predictions (default: yes)")
    clouds.add_argument("--video-out", type=Path, default=None,
                        help="where to write it (default: OUT/NAME_predictions.mp4)")
    parser.set_defaults(func=_cmd_predict)


_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")  # a folder's images: PNG, or JPEG (KITTI's monodepth2 copies)


def _cmd_predict(args: argparse.Namespace) -> int:
    predict = _optional("syndist.predict", "appendix F")
    from syndist.checkpoint import CheckpointError
    source = Path(args.input)
    is_video = source.suffix.lower() in _video_suffixes()
    inputs = [source] if is_video else sorted(p for p in source.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES) \
        if source.is_dir() else [source]
    if not inputs or not all(p.is_file() for p in inputs):
        print(f"syndist predict: {source}: no such image or video, or a folder without PNG or JPEG images",
              file=sys.stderr)
        return 1
    try:
        if is_video or args.point_clouds:
            from syndist.predict import predict_recording
            from syndist.recording import RecordingError

            try:
                summary = predict_recording(args.checkpoint, args.out, images=None if is_video else inputs,
                                            video=source if is_video else None, calibration=args.calibration,
                                            point_clouds=args.point_clouds, frame=args.frame,
                                            video_out=args.video_out, write_video=args.prediction_video,
                                            max_distance=args.max_distance, device=args.device)
            except (RecordingError, FileNotFoundError, OSError) as error:
                raise ValueError(str(error)) from None
            written = summary.files
        else:
            written = predict.predict_images(args.checkpoint, inputs, args.out, args.device, args.max_distance)
    except (CheckpointError, ValueError) as error:
        print(f"syndist predict: {error}", file=sys.stderr)
        return 1
    print(f"syndist predict: wrote {len(written)} files to {args.out}")
    return 0


def _import_parser(sub: argparse._SubParsersAction) -> None:
    """The ``import`` command: a recording to a WoodScape-layout dataset (syndist.recording, chapter 11)."""
    parser = sub.add_parser(
        "import",
        help="import a fisheye video (or frames), an OpenCV calibration and a speed log as a WoodScape dataset",
        description="Write a recording as a WoodScape-layout folder that WoodScapeDataset (and syndist train) "
        "reads: images, previous images, calibration JSON per frame, vehicle data (timestamps in µs, speed in "
        "km/h). Without --speed or --gps the scale is unknown: a warning, a nominal speed, evaluate with median "
        "scaling.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--video", type=Path, help="a video file, decoded by OpenCV's VideoCapture")
    source.add_argument("--frames", type=Path, help="a folder of images (read in name order; needs --fps)")
    parser.add_argument("--calibration", type=Path, required=True,
                        help="OpenCV fisheye calibration (cv2.FileStorage YAML, XML or JSON with K and D)")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=Path, default=None,
                       help="CSV with a header time_s,speed_kmh (or speed_mps); seconds from the first frame")
    speed.add_argument("--gps", type=Path, default=None,
                       help="a GPS track instead: CSV with a header time_s,latitude,longitude (seconds from the "
                       "first frame, degrees), or a GPX file (its first point at the first frame); speed = "
                       "haversine distance between consecutive fixes / their time step")
    parser.add_argument("--gps-max-gap", type=float, default=2.0,
                        help="the longest time between two GPS fixes accepted, seconds (default: 2.0)")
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
    from syndist.recording import RecordingError, import_recording

    try:
        summary = import_recording(args.out, args.calibration, video=args.video, frames=args.frames,
                                   speed=args.speed, every=args.every, fps=args.fps, camera_name=args.camera_name,
                                   min_speed_kmh=args.min_speed_kmh, max_error=args.max_error, gps=args.gps,
                                   gps_max_gap=args.gps_max_gap)
    except (RecordingError, ValueError, FileNotFoundError) as error:
        print(f"syndist import: {error}", file=sys.stderr)
        return 2
    print(f"syndist import: wrote {summary.samples} samples from {summary.frames} frames to {summary.out} "
          f"({summary.standing} standing pairs skipped; lens fit within {summary.fit_error:.3f} px"
          f"{'' if summary.metric_scale else '; no speed: scale-ambiguous'})")
    return 0


def _export_onnx_parser(sub: argparse._SubParsersAction, with_options: bool) -> None:
    """The ``export-onnx`` command (syndist.onnx_export, chapter 11 and appendix I); the network's options come
    from ``SynDistNetConfig``, loaded only when this is the command."""
    parser = sub.add_parser(
        "export-onnx",
        help="export the inference network (distance and semantics) to ONNX",
        description="Export SynDistNet's inference network to ONNX for one input size, the attention and "
        "pixel-adaptive layers in standard operators. --checkpoint takes a checkpoint written by syndist train "
        "(RUN/checkpoints/step_*.pt: the network is built from the run's configuration, and the network "
        "options below are not used), or a file saved with torch.save(model.state_dict(), path) (or a dict "
        "holding it under 'model'), for which the network options must match the ones it was trained with. "
        "Without --checkpoint the weights are random (a test of the export).",
    )
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="a syndist train checkpoint, or a state_dict file of the network")
    parser.add_argument("--out", type=Path, required=True, help="the .onnx file to write")
    parser.add_argument("--size", default=None, help="input WIDTHxHEIGHT, multiples of 32 (default: the run's "
                        "training size for a syndist train checkpoint, else 512x256)")
    parser.add_argument("--opset", type=int, default=18, help="ONNX operator set (default: 18)")
    if not with_options:
        return
    config_type = _optional("syndist.models.syndistnet", "chapter 06").SynDistNetConfig
    group = parser.add_argument_group("network (SynDistNetConfig; for a state_dict file or random weights)")
    add_dataclass_arguments(group, config_type)
    parser.set_defaults(func=_cmd_export_onnx, config_type=config_type)


def _cmd_export_onnx(args: argparse.Namespace) -> int:
    import torch

    from syndist.models.syndistnet import SynDistNet
    from syndist.onnx_export import export_onnx, load_network

    try:
        config = dataclass_from_args(args.config_type, args)
        run = None
        if args.checkpoint is None:
            torch.manual_seed(0)
            model = SynDistNet(config)
        else:
            model, run = load_network(args.checkpoint, config)
        if run is not None and config != args.config_type():
            given = [f.name for f in dataclasses.fields(config) if getattr(config, f.name) != getattr(
                args.config_type(), f.name) and getattr(config, f.name) != getattr(run.model, f.name)]
            if given:
                print(f"syndist export-onnx: {args.checkpoint} is a syndist train checkpoint: its network "
                      f"configuration is used, not --{', --'.join(g.replace('_', '-') for g in given)}",
                      file=sys.stderr)
        size = args.size or (f"{run.data.width}x{run.data.height}" if run is not None else "512x256")
        try:
            width, height = (int(v) for v in size.lower().split("x"))
        except ValueError:
            print(f"syndist export-onnx: --size: expected WIDTHxHEIGHT like 512x256, got {size!r}", file=sys.stderr)
            return 2
        path = export_onnx(model, args.out, width, height, args.opset)
    except (ValueError, FileNotFoundError, ImportError, RuntimeError) as error:
        print(f"syndist export-onnx: {error}", file=sys.stderr)
        return 2
    print(f"syndist export-onnx: wrote {path} ({width}×{height}"
          f"{'' if args.checkpoint else ', random weights: no --checkpoint'})")
    return 0


def _benchmark_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "benchmark", help="render the fixed synthetic benchmark of the ablations (chapter 10)",
        description="Render the ablation benchmark (syndist.ablation.benchmark_config): fixed seeds, train, val "
        "and test drives, four fisheye cameras (or KITTI's pinhole camera), straight drives, turns and drives "
        "behind a car at the ego speed. The same arguments always write the same bytes.",
    )
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--preset", default="laptop", choices=("laptop", "gpu"),
                        help="laptop: 40 drives at 256×192; gpu: 240 drives at 1280×966 (default: laptop)")
    parser.add_argument("--layout", default="woodscape", choices=("woodscape", "kitti"),
                        help="fisheye (WoodScape layout) or pinhole (KITTI layout) (default: woodscape)")
    parser.set_defaults(func=_cmd_benchmark)


def _cmd_benchmark(args: argparse.Namespace) -> int:
    ablation = _optional("syndist.ablation", "chapter 10")
    out = ablation.generate_benchmark(args.out, args.preset, args.layout)
    print(f"syndist benchmark: wrote {out}")
    return 0


def _ablate_parser(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "ablate", help="train and evaluate the rows of the paper's ablations (chapter 10)",
        description="Train each named row of the paper's ablation tables (syndist.ablation.ABLATION_ROWS) on "
        "the same data and budget for each seed, evaluate it on the test split beside two baselines, and write "
        "OUT/results.json, results.csv and results.md (mean ± std over seeds) and OUT/panels/. Resumable: "
        "run it again to continue. One row on a GPU or under torchrun: --write-configs DIR writes each row's "
        "complete training configuration (DIR/ROW_seedK.yaml, its run folder in OUT), then `torchrun "
        "--standalone --nproc_per_node N -m syndist.cli train --config DIR/ROW_seedK.yaml` (or `syndist train "
        "--config ...` on one process) trains it and `syndist ablate --report --out OUT` evaluates and tabulates it.",
    )
    parser.add_argument("--config", default=None,
                        help="base training configuration (e.g. configs/ablation_laptop.yaml); needed to train")
    parser.add_argument("--rows", nargs="+", default=[], metavar="ROW", help="rows to run (default: all)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1], metavar="N", help="seeds (default: 0 1)")
    parser.add_argument("--set", dest="overrides", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                        help="override a field of the base configuration for every row")
    parser.add_argument("--out", default=None, help="ablation folder; needed to train and with --report")
    parser.add_argument("--split", default="test", help="split to evaluate on (default: test)")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained at once, as processes (default: 1)")
    parser.add_argument("--panels", type=int, default=5, help="test frames per qualitative panel (default: 5)")
    parser.add_argument("--minutes", type=float, default=None, metavar="M",
                        help="wall-clock budget of each run in minutes (schedule.max_minutes); a step limit of "
                        "the base (schedule.max_steps) still applies, whichever comes first (default: the base's)")
    parser.add_argument("--write-configs", default=None, metavar="DIR",
                        help="write each row and seed's complete training configuration to DIR/ROW_seedK.yaml "
                        "(network switches, seed, run folder OUT/runs/ROW/seed_K) for syndist train, and exit")
    parser.add_argument("--report", action="store_true",
                        help="train nothing: evaluate the runs in OUT/runs that syndist train finished (no "
                        "metrics.json yet), then rewrite the tables from every finished run")
    parser.add_argument("--list", action="store_true", help="print the rows and exit")
    parser.set_defaults(func=_cmd_ablate)


def _cmd_ablate(args: argparse.Namespace) -> int:
    ablation = _optional("syndist.ablation", "chapter 10")
    from syndist.checkpoint import CheckpointError
    from syndist.config import ConfigError
    if args.list:
        for name, row in ablation.ABLATION_ROWS.items():
            print(f"{name:20s} {row.label}  [{', '.join(row.tables)}]")
        return 0
    missing = [f"--{name}" for name in (("out",) if args.report else ("config", "out")) if getattr(args, name) is None]
    if missing:
        print(f"syndist ablate: {' and '.join(missing)} required", file=sys.stderr)
        return 2
    if args.report:
        try:
            for run, done in ablation.evaluate_finished_runs(args.out, args.split).items():
                print(f"syndist ablate: {run}: {done}", file=sys.stderr)
        except (CheckpointError, ValueError) as error:
            print(f"syndist ablate: {error}", file=sys.stderr)
            return 2
        ablation.write_results(args.out)
        print((Path(args.out) / "results.md").read_text(encoding="utf-8"))
        return 0
    config = ablation.AblationConfig(config=args.config, out=args.out, rows=tuple(args.rows), seeds=tuple(args.seeds),
                                     overrides=tuple(args.overrides), split=args.split, jobs=args.jobs,
                                     panels=args.panels, minutes=args.minutes)
    try:
        if args.write_configs is not None:
            for path in ablation.write_row_configs(config, args.write_configs):
                print(f"syndist ablate: wrote {path}")
            return 0
        ablation.run_ablation(config)
    except (ablation.AblationError, ConfigError) as error:
        print(f"syndist ablate: {error}", file=sys.stderr)
        return 2
    print((Path(args.out) / "results.md").read_text(encoding="utf-8"))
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
    _predict_parser(sub, with_videos=command == "predict")
    _import_parser(sub)
    _export_onnx_parser(sub, with_options=command == "export-onnx")
    _benchmark_parser(sub)
    _ablate_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    raise SystemExit(main())
