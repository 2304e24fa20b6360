# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # F · The training machinery
#
# Chapter 09 writes the training step and runs it. Around that step, a tool needs the parts this appendix
# holds: configuration files with overrides that fail loudly, processes and threads that share the machine
# without fighting over it, a data order that does not depend on the number of processes, checkpoints that
# resume *exactly*, the loop with its logs and its policy for a non-finite loss, and the evaluation,
# baselines and prediction behind `syndist evaluate` and `syndist predict`. They are exported into
# `syndist.config` and `syndist.train` after the chapter's cells, and into two modules of their own,
# `syndist.pipeline` (the data as the trainer reads it) and `syndist.checkpoint`.

# %%
#| hide
import contextlib
import dataclasses
import json
import math
import os
import random
import sys
import tempfile
import time
import types
import typing
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn

from syndist.grading import check, compare
from syndist.metrics import FISHEYE_CAP, KITTI_CAP, MIN_DISTANCE, ConfusionAccumulator, DistanceAccumulator
from syndist.models.syndistnet import SynDistNet
from syndist.masking import MovingObjectMasking
from syndist.config import FRAME_KEYS, DataConfig, OptimConfig, TrainConfig
from syndist.objective import SynDistObjective
from syndist.woodscape import CLASS_COLOURS
from syndist.train import build_optimizer, learning_rate, parameter_groups, scheduled_steps
from syndist.optim import Ranger
from syndist.validation import check_positive, check_shape, value_checks
from syndist.metrics import _measures  # chapter 09

# %% [markdown]
# ## 1 · The configuration: its dataclasses, files and overrides
#
# Chapter 09 describes a run by one frozen `TrainConfig`. Its sections are dataclasses whose fields each
# carry a `help` in their metadata, which the command line and the configuration files' errors print; the
# defaults are the paper's.

# %%
#| export config
"""The configuration of a training run (chapter 09 and appendix F): its frozen dataclasses, with a ``help``
in each field's metadata, the YAML or JSON files that hold them and the ``--set`` overrides.
"""

import dataclasses
import json
import math
import types
import typing
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from syndist.losses import LossConfig
from syndist.masking import MaskingConfig
from syndist.models.syndistnet import SynDistNetConfig

FRAME_KEYS = ("image_prev", "image", "image_next")
"""The frames of a sample in temporal order (``image_next`` only when the source has it)."""


@dataclass(frozen=True)
class DataConfig:
    """Where the frames come from and how they are batched."""

    source: Literal["synthetic", "woodscape", "kitti"] = field(default="synthetic", metadata={
        "help": "'synthetic' (rendered on the fly, or a `syndist generate` folder given as root), "
                "'woodscape' or 'kitti' (a dataset folder, the readers of chapter 02)"})
    root: str | None = field(default=None, metadata={
        "help": "dataset folder (WoodScape or KITTI layout); for 'synthetic', None renders pairs on the fly"})
    depth_root: str | None = field(default=None, metadata={
        "help": "KITTI: the folder data_depth_annotated.zip was unpacked to, holding train/ and val/ (None: "
                "root/data_depth_annotated, then root; a drive's own proj_depth/ comes first)"})
    train_split: str = field(default="train", metadata={
        "help": "split of the training samples: a name (root/NAME.txt) or the path of a split file anywhere "
                "(WoodScape's are beside the authors' code: omnidet/data/train.txt)"})
    val_split: str = field(default="val", metadata={
        "help": "split of the validation samples, a name or a path like train_split (omnidet/data/val.txt)"})
    width: int = field(default=512, metadata={"help": "network input width (pixels, divisible by 32)"})
    height: int = field(default=256, metadata={"help": "network input height (pixels, divisible by 32)"})
    batch_size: int = field(default=20, metadata={
        "help": "global batch: images per update, summed over processes and accumulation steps"})
    micro_batch_size: int | None = field(default=None, metadata={
        "help": "images per forward pass and process (None: the global batch over the process count); "
                "the rest is gradient accumulation"})
    workers: int | None = field(default=None, metadata={
        "help": "DataLoader worker processes (None: chosen so that threads and workers fit the cores)"})
    cameras: tuple[str, ...] = field(default=("FV", "MVL", "MVR", "RV"), metadata={
        "help": "WoodScape cameras to train on"})
    crop: bool | dict[str, tuple[int, int, int, int]] = field(default=True, metadata={
        "help": "crop the ego vehicle's body before resizing: true for WoodScape's boxes by frame id (the first "
                "car's below frame 6054, the second car's from it, as the authors' loader; a `syndist "
                "generate` folder: the first car's), false for none, or boxes {CAM: [left, top, right, "
                "bottom]} on the 1280×966 originals, a key CAM@N for frames from id N on (RV@6054)"})
    min_speed_kmh: float = field(default=1.0, metadata={
        "help": "WoodScape layout: leave out of training and validation the pairs whose mean ego speed is "
                "below this (km/h), recorded standing still, with no parallax (0: keep every pair, the "
                "authors' loader); the count is reported"})
    synthetic_pairs: int = field(default=2000, metadata={
        "help": "on-the-fly synthetic source: distinct seeded samples per epoch"})
    synthetic_val_pairs: int = field(default=32, metadata={"help": "on-the-fly synthetic source: validation samples"})
    synthetic_seed: int = field(default=0, metadata={"help": "seed of the first on-the-fly synthetic world"})
    use_next_frame: bool = field(default=True, metadata={
        "help": "use frame t+1 as a second source when the data has it (KITTI, on-the-fly synthetic)"})
    color_augmentation: bool = field(default=True, metadata={
        "help": "jitter brightness, contrast, saturation and hue of the network's inputs (losses see the originals)"})
    augmentation_strength: float = field(default=0.2, metadata={
        "help": "jitter range: factors in [1 − s, 1 + s], hue shifts in [−s/4, s/4] turns"})
    max_distance: float | None = field(default=None, metadata={
        "help": "evaluation cap, metres (None: 40 fisheye, 80 KITTI, as in the paper)"})


@dataclass(frozen=True)
class MTLConfig:
    """How distance and semantic losses are weighted (chapter 08, ``syndist.mtl``)."""

    form: Literal["paper", "omnidet", "kendall", "fixed"] = field(default="paper", metadata={
        "help": "uncertainty weighting's form (paper Eq. 8), or fixed weights"})
    init_sigma: float = field(default=1.0, metadata={"help": "initial σ of each task"})
    semantic_weight: float = field(default=1.0, metadata={"help": "weight of the semantic loss for form='fixed'"})


@dataclass(frozen=True)
class OptimConfig:
    """The optimiser: Ranger by default (paper, implementation details)."""

    name: Literal["ranger", "adam", "radam"] = field(default="ranger", metadata={
        "help": "'ranger' (RAdam inside Lookahead, the paper's), 'radam' or 'adam'"})
    lr: float = field(default=1e-4, metadata={"help": "initial learning rate (paper: 1e-4)"})
    betas: tuple[float, float] = field(default=(0.95, 0.999), metadata={"help": "(β₁, β₂); Ranger's 0.95, 0.999"})
    eps: float = field(default=1e-5, metadata={"help": "ε of the second moment"})
    weight_decay: float = field(default=0.0, metadata={"help": "L2 weight decay"})
    lookahead_k: int = field(default=6, metadata={"help": "Lookahead: fast steps per synchronisation"})
    lookahead_alpha: float = field(default=0.5, metadata={"help": "Lookahead: slow step size α"})
    grad_clip_norm: float | None = field(default=None, metadata={
        "help": "clip the gradients' global norm to this (None: no clipping, the paper's)"})
    weighting_lr: float | None = field(default=1e-2, metadata={
        "help": "learning rate of the task weights' log σ² (their own parameter group; decays with the "
                "schedule; None: optim.lr, one rate for everything, as the paper trains). Adam moves a "
                "parameter by at most about its rate per step, and σ must travel about 2 in log σ²"})
    robust_lr: float | None = field(default=1e-2, metadata={
        "help": "learning rate of the adaptive robust loss's α (and a learnt c), their own group like "
                "weighting_lr (None: optim.lr)"})


@dataclass(frozen=True)
class ScheduleConfig:
    """How long, and the learning rate over time."""

    epochs: int = field(default=17, metadata={"help": "epochs (paper: 17)"})
    decay_epochs: tuple[int, ...] = field(default=(12,), metadata={
        "help": "epochs after which the learning rate is multiplied by decay_factor (paper: 12)"})
    decay_factor: float = field(default=0.1, metadata={"help": "the factor (paper: 1e-4 → 1e-5)"})
    warmup_steps: int = field(default=0, metadata={"help": "linear warm-up steps (RAdam needs none)"})
    max_steps: int | None = field(default=None, metadata={"help": "stop after this many updates"})
    max_minutes: float | None = field(default=None, metadata={"help": "stop after this much wall-clock time"})


@dataclass(frozen=True)
class RunConfig:
    """Where the run writes, on what it runs, and how often it reports."""

    out: str = field(default="runs/syndist", metadata={"help": "run folder: config, log, checkpoints, figures"})
    device: Literal["auto", "cpu", "cuda"] = field(default="auto", metadata={"help": "'auto': CUDA when present"})
    precision: Literal["fp32", "bf16", "fp16"] = field(default="fp32", metadata={
        "help": "autocast precision on the GPU (fp16 with a gradient scaler)"})
    channels_last: bool = field(default=False, metadata={"help": "channels-last memory format (faster on GPUs)"})
    compile: bool = field(default=False, metadata={"help": "torch.compile the networks"})
    seed: int = field(default=0, metadata={"help": "seed of everything (each process adds its rank)"})
    threads: int | None = field(default=None, metadata={
        "help": "intra-op threads per process (None: the cores left over by the DataLoader workers)"})
    log_every: int = field(default=10, metadata={"help": "steps between log lines"})
    eval_every: int | None = field(default=None, metadata={"help": "steps between evaluations (None: each epoch)"})
    checkpoint_every: int | None = field(default=None, metadata={
        "help": "steps between checkpoints (None: each epoch)"})
    keep_checkpoints: int = field(default=2, metadata={"help": "checkpoints kept in the run folder, newest first"})
    nan_policy: Literal["stop", "skip"] = field(default="stop", metadata={
        "help": "a non-finite loss: 'stop' (error naming the step, raised when the step's numbers are read back: "
                "at the next log line, checkpoint or evaluation, or at once with debug_checks; the last "
                "checkpoint stays) or 'skip' the update (which reads a flag back after every forward pass)"})
    max_skipped: int = field(default=10, metadata={"help": "'skip': stop after this many skipped updates in a row"})
    debug_checks: bool = field(default=False, metadata={
        "help": "check values inside the training step: every input validation of the functions it calls "
                "(finite, positive, class ids in range: each a read back from the device, a GPU "
                "synchronisation) and the loss's finiteness after every forward pass; off, the step reads "
                "nothing back but on log steps (run.log_every)"})
    tensorboard: bool = field(default=False, metadata={
        "help": "also write TensorBoard scalars and image panels to run.out/tensorboard (needs tensorboard)"})
    image_every: int | None = field(default=None, metadata={
        "help": "steps between TensorBoard image panels (None: every evaluation, run.eval_every; and step 1)"})

    def __post_init__(self) -> None:
        for name in ("log_every", "eval_every", "checkpoint_every", "keep_checkpoints", "image_every"):
            value = getattr(self, name)
            if value is not None and value < 1:
                raise ValueError(f"run.{name}: expected ≥ 1, got {value}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; saved in the run folder and in every checkpoint, never mutated.

    Every switch of the paper's ablations is a field: the robust loss (``loss.robust``), attention
    (``model.use_attention``), semantic guidance (``model.use_semantic_guidance``), masking
    (``masking.use_masking``), the MTL form (``mtl.form``), single or multi-scale (``model.num_scales``).
    """

    data: DataConfig = field(default_factory=DataConfig)
    model: SynDistNetConfig = field(default_factory=SynDistNetConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    mtl: MTLConfig = field(default_factory=MTLConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    run: RunConfig = field(default_factory=RunConfig)
    init_distance: float | None = field(default=None, metadata={
        "help": "start every pixel's prediction at this distance (metres) through the last layers' bias "
                "(None: PyTorch's initialisation, σ ≈ 0.5, about 50 m)"})
    backward_sequence: bool = field(default=True, metadata={
        "help": "also reconstruct frame t−1 from frame t (FisheyeDistanceNet's backward-sequence training)"})
    pose_frame: Literal["camera", "vehicle"] = field(default="camera", metadata={
        "help": "the frame the pose network's motion is read in: 'camera' (each camera's own motion, the "
                "paper's) or 'vehicle' (the car's motion, turned into each camera's by its extrinsic, "
                "T_cam = C⁻¹·T_veh·C; one motion for every camera of a rig; a camera without an extrinsic "
                "is its own vehicle frame, so 'vehicle' there is 'camera')"})
    pose_prior: Literal["free", "planar"] = field(default="free", metadata={
        "help": "'free': the pose network's six numbers as they are; 'planar' (with pose_frame 'vehicle'): "
                "a car driving forward on a flat road without side-slip, so only the yaw θ is learnt and the "
                "translation runs along the chord of the arc, at θ/2 from the heading (planar_vehicle_motion)"})

    def __post_init__(self) -> None:
        d = self.data
        for name in ("width", "height"):
            if getattr(d, name) % 32 or getattr(d, name) < 32:
                raise ValueError(f"data.{name}: expected a multiple of 32, got {getattr(d, name)}")
        if d.batch_size < 1:
            raise ValueError(f"data.batch_size: expected ≥ 1, got {d.batch_size}")
        if d.micro_batch_size is not None and not 1 <= d.micro_batch_size <= d.batch_size:
            raise ValueError(f"data.micro_batch_size: expected 1 to data.batch_size = {d.batch_size}, "
                             f"got {d.micro_batch_size}")
        if d.source in ("woodscape", "kitti") and d.root is None:
            raise ValueError(f"data.root: expected the dataset folder for data.source = {d.source!r}, got None")
        from syndist.data import crop_boxes

        crop_boxes(d.crop, what="data.crop")  # each box's key and place, checked before anything is read
        if not (math.isfinite(d.min_speed_kmh) and d.min_speed_kmh >= 0):
            raise ValueError(f"data.min_speed_kmh: expected a number ≥ 0, got {d.min_speed_kmh}")
        for name in ("lr", "weighting_lr", "robust_lr"):
            value = getattr(self.optim, name)
            if value is not None and not value > 0:
                raise ValueError(f"optim.{name}: expected > 0, got {value}")
        if self.schedule.epochs < 1:
            raise ValueError(f"schedule.epochs: expected ≥ 1, got {self.schedule.epochs}")
        if self.init_distance is not None and not self.model.min_range < self.init_distance < self.model.max_range:
            raise ValueError(f"init_distance: expected between model.min_range and model.max_range "
                             f"({self.model.min_range}, {self.model.max_range}), got {self.init_distance}")
        if self.pose_prior == "planar" and self.pose_frame != "vehicle":
            raise ValueError(f"pose_prior: 'planar' constrains the vehicle's motion; expected pose_frame = "
                             f"'vehicle', got {self.pose_frame!r}")
        if self.pose_prior == "planar" and d.source == "kitti":
            raise ValueError("pose_prior: 'planar' needs each camera's extrinsic (camera → vehicle), which the "
                             "KITTI reader does not give; expected pose_prior = 'free' with data.source = 'kitti'")


# %%
#| hide
# From here on the package's classes, which the package's own functions build and compare against.
from syndist.config import (DataConfig, FRAME_KEYS, MTLConfig, OptimConfig, RunConfig, ScheduleConfig, TrainConfig)  # noqa: E402

# %% [markdown]
# A run's `TrainConfig` (chapter 09) is read from YAML or JSON, whose sections are its fields, and changed
# by `--set section.key=value` overrides whose values are read as YAML (`1e-4`, `true`, `[FV, RV]`). Every
# value is checked against the field's type before the dataclass sees it, so that a typo is an error that
# names the key, not a silently ignored setting.

# %%
#| default_exp train
#| export config
class ConfigError(ValueError):
    """A configuration file or override that does not fit ``TrainConfig``; the message names the key."""


def _type_name(kind) -> str:
    return getattr(kind, "__name__", None) or str(kind).replace("typing.", "")


def _convert(key: str, kind, value):
    """``value`` (from YAML, JSON or ``--set``) as the field type ``kind``, or a ``ConfigError`` naming ``key``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(key, option, value)
            except ConfigError as error:
                errors.append(str(error))
                if isinstance(value, Mapping) and typing.get_origin(option) is dict:
                    errors.insert(0, errors.pop())  # a mapping's own error says more than "expected true"
        raise ConfigError(errors[0])
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{key}: expected one of {', '.join(map(repr, args))}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(f"{key}[{i}]", args[0], v) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected a list of {len(args)}, got {value!r}")
        return tuple(_convert(f"{key}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value)))
    if origin is dict:  # dict[str, V]: a mapping whose keys are strings, each value read as V
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return {_convert(f"{key} key {k!r}", args[0], k): _convert(f"{key}.{k}", args[1], v) for k, v in value.items()}
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of {kind.__name__}'s fields, got {value!r}")
        return config_from_dict(kind, value, prefix=f"{key}.")
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{key}: cannot read a value of type {_type_name(kind)}")


def _renamed_keys(config_type: type, data: Mapping, prefix: str) -> Mapping:
    """``data`` with the old keys of ``config_type.RENAMED_FIELDS`` (``{old: new}``) read as the new ones,
    each with a ``DeprecationWarning``; both names at once are a :class:`ConfigError`."""
    for old, new in getattr(config_type, "RENAMED_FIELDS", {}).items():
        if old in data:
            if new in data:
                raise ConfigError(f"{prefix}{old}: the old name of {prefix}{new}, given beside it; keep {prefix}{new}")
            warnings.warn(f"{prefix}{old} is now {prefix}{new}; the old key is read for one release",
                          DeprecationWarning, stacklevel=3)
            data = {(new if key == old else key): value for key, value in data.items()}
    return data


def config_from_dict(config_type: type = None, data: Mapping | None = None, prefix: str = ""):
    """Build a (nested) configuration dataclass from a mapping; missing keys keep their defaults.

    Raises:
        ConfigError: an unknown key, a value of the wrong type, or a value the dataclass rejects, the
            message beginning with the dotted key (``optim.lr: expected a number, got 'fast'``).
    """
    config_type = config_type or TrainConfig
    data = _renamed_keys(config_type, data or {}, prefix)
    hints = typing.get_type_hints(config_type)
    names = [f.name for f in dataclasses.fields(config_type) if f.init]
    unknown = [k for k in data if k not in names]
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown key (expected one of {', '.join(names)})")
    values = {name: _convert(prefix + name, hints[name], data[name]) for name in names if name in data}
    try:
        return config_type(**values)
    except ConfigError:
        raise
    except (ValueError, TypeError) as error:
        message = str(error)
        if prefix and not message.startswith(prefix):
            message = prefix + message
        raise ConfigError(message) from None


def config_to_dict(config) -> dict:
    """The configuration as plain dicts, lists, numbers and strings (for YAML, JSON and checkpoints)."""
    def plain(value):
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, (tuple, list)):
            return [plain(v) for v in value]
        if isinstance(value, Mapping):
            return {k: plain(v) for k, v in value.items()}
        return value
    return plain(config)


def _parse_value(text: str):
    """A ``--set`` value: YAML's reading of it (``1e-4``, ``true``, ``null``, ``[1, 2]``), else the string."""
    import yaml

    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if isinstance(value, str):
        try:
            return float(value)  # YAML 1.1 reads "1e-4" as a string
        except ValueError:
            return value
    return value


def apply_overrides(data: dict, overrides: Sequence[str]) -> dict:
    """Apply ``key.sub=value`` overrides to a nested dict (a copy); the value is read as YAML."""
    data = json.loads(json.dumps(data))
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. optim.lr=3e-4")
        *parents, last = key.split(".")
        node = data
        for i, part in enumerate(parents):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{'.'.join(parents[:i + 1])}: not a section, cannot set {key}")
        node[last] = _parse_value(text)
    return data


def load_config(path: str | Path | None = None, overrides: Sequence[str] = ()) -> TrainConfig:
    """Read a ``TrainConfig`` from a YAML or JSON file (or the defaults), then apply ``--set`` overrides.

    Args:
        path: a ``.yaml``/``.yml`` or ``.json`` file whose sections are ``TrainConfig``'s fields, or ``None``.
        overrides: ``"section.key=value"`` strings, e.g. ``"optim.lr=3e-4"``.

    Raises:
        ConfigError: an unreadable file, an unknown key or a wrong type, naming the key.
    """
    data = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: no such configuration file")
        text = path.read_text(encoding="utf-8")
        try:
            if path.suffix == ".json":
                data = json.loads(text)
            else:
                import yaml

                data = yaml.safe_load(text) or {}
        except Exception as error:  # noqa: BLE001 - any parser error becomes one message naming the file
            raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} ({error})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping of sections, got {type(data).__name__}")
    return config_from_dict(TrainConfig, apply_overrides(data, overrides))


# %% [markdown]
# The sections of a `TrainConfig`, and how many settings each holds:

# %%
for section in dataclasses.fields(TrainConfig):
    kind = section.type if isinstance(section.type, str) else getattr(section.type, "__name__", section.type)
    count = len(dataclasses.fields(section.default_factory())) if section.default_factory is not dataclasses.MISSING else 1
    print(f"{section.name:12s} {str(kind):18s} {count:3d} setting{'s' if count > 1 else ''}")
check(all(f.metadata.get("help") for f in dataclasses.fields(DataConfig)), "every data setting says what it is for")


# %% [markdown]
# ## 2 · Processes and threads
#
# **torchrun.** nanoGPT's pattern: a process started by `torchrun` finds `RANK`, `LOCAL_RANK` and
# `WORLD_SIZE` in its environment, joins the process group (NCCL on GPUs, gloo on CPUs), drives GPU
# `LOCAL_RANK`, and only rank 0 writes files. The networks are built from the same seed in every process
# (and `DistributedDataParallel` broadcasts rank 0's anyway); each process then seeds its own generators with
# `seed + rank`.
#
# **Threads.** A process computes on `threads` intra-op threads and each DataLoader worker on one; the
# processes of a machine share its cores. `choose_threads` keeps the sum within the cores, and counts cores
# that other programs keep busy (the system load, `os.getloadavg()`, at the start) as taken: a second thread that waits for a
# busy core makes every small operator wait for it.

# %%
#| export
@dataclass(frozen=True)
class Distributed:
    """This process's place in a ``torchrun`` job (or a job of one).

    Attributes:
        rank, local_rank, world_size: from ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE`` (0, 0, 1 without torchrun).
        local_world_size: processes on this node (``LOCAL_WORLD_SIZE``), which share its cores.
        device: this process's device.
    """

    rank: int = 0
    local_rank: int = 0
    world_size: int = 1
    local_world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes files, logs and prints."""
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def setup_distributed(device: str = "auto") -> Distributed:
    """Detect ``torchrun`` and join its process group (NCCL on GPUs, gloo on CPUs); pick the device.

    nanoGPT's way: a process started by ``torchrun`` has ``RANK`` in its environment; each process drives
    the GPU ``LOCAL_RANK`` of its machine.
    """
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    if device == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("run.device: 'cuda' asked for, but torch.cuda.is_available() is False")
    if "RANK" not in os.environ:
        return Distributed(device=torch.device("cuda" if use_cuda else "cpu"))
    rank, local_rank = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"])
    world_size = int(os.environ["WORLD_SIZE"])
    local_world_size = int(os.environ.get("LOCAL_WORLD_SIZE", world_size))
    if use_cuda:
        torch.cuda.set_device(local_rank)
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return Distributed(rank, local_rank, world_size, local_world_size,
                       torch.device(f"cuda:{local_rank}" if use_cuda else "cpu"))


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity, which containers and ``taskset`` restrict)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def choose_threads(threads: int | None = None, workers: int | None = None, local_processes: int = 1,
                   cores: int | None = None, cuda: bool = False, load: float | None = None) -> tuple[int, int]:
    """Intra-op threads and DataLoader workers per process such that they never oversubscribe the cores.

    Each DataLoader worker runs on one thread (``worker_init``), so a process uses ``threads + workers``
    cores; the processes of one machine share its cores equally. Unless given:

    - on a GPU, the CPU only prepares data: ``workers = cores − 1`` (at most 8), ``threads = 1``;
    - on a CPU, the network is the work: workers only when there are cores to spare,
      ``workers = (share − 2) // 4`` (none on 2 to 5 cores), ``threads = share − workers``.

    An explicit ``threads`` or ``workers`` is kept; ``OMP_NUM_THREADS`` in the environment counts as an
    explicit ``threads``. With ``load`` (the one-minute system load, ``os.getloadavg()[0]``, read once
    at the start), cores that other programs keep busy are not counted. Two threads that share a busy core
    with another program can make a training step about ten times slower than one thread (``syndist train
    --config configs/laptop.yaml --set schedule.max_steps=8 run.threads=2`` against ``run.threads=1`` on two
    cores that another training job also uses), which is why the sum is capped.

    Returns:
        ``(threads, workers)``.
    """
    share = max(1, (cores or available_cores()) // max(1, local_processes))
    if threads is None and os.environ.get("OMP_NUM_THREADS", "").isdigit():
        threads = max(1, int(os.environ["OMP_NUM_THREADS"]))
    if load is not None and threads is None and not cuda:
        # cores other programs keep busy are not ours: a second thread on a busy core waits for it
        share = max(1, min(share, round((cores or available_cores()) - load)))
    if workers is None:
        if cuda:
            workers = min(8, max(0, share - 1))
        else:
            spare = share - (threads if threads is not None else 2)
            workers = max(0, spare // 4) if threads is None else max(0, spare)
            workers = min(workers, 8)
    if threads is None:
        threads = 1 if cuda else max(1, share - workers)
    return threads, workers


# %% [markdown]
# ## 3 · Data: sources, augmentation, and an order independent of the process count
#
# Three sources share one item format (chapter 02's WoodScape reader's): a WoodScape or KITTI folder, a
# `syndist generate` folder, or seeded worlds rendered on demand. Colour augmentation changes the network's
# inputs only, the same way for every frame of a sample, and is seeded by (seed, epoch, sample): the same
# in any worker, any process and after a resume.
#
# `DistributedSampler` deals sample `i` of a shuffled epoch to process `i mod N`. The *global* batch is then
# the same for any `N`, but not its split into the per-process batches over which batch norm computes its
# statistics, so two processes and one do not compute the same update. `GlobalBatchSampler` cuts each global
# batch into contiguous micro-batches instead, and one process accumulating two micro-batches sees exactly
# what two processes see: the test suite checks that `torchrun --nproc_per_node 2` and one process with
# the doubled batch end with the same weights (to 1e-5).
#
# The training DataLoader is built once per run. Its workers start once and persist from epoch to epoch
# (`persistent_workers`); a persistent worker keeps the copy of the dataset it started with, so the epoch,
# which seeds the jitter, travels with each index (`EpochIndices`). For a GPU, batches are put in
# page-locked memory (`pin_memory`), whose copies to the device do not wait for the GPU. The loader also
# solves each batch camera's inverse table ([appendix C](c_fast_camera.py)) on the CPU, once per set of
# distinct lenses (`BatchCollator`), so that the training step has none to solve.

# %%
#| export pipeline
"""The data as the trainer reads it (appendix F): synthetic frame triples rendered on demand, the datasets of
a run, colour jitter, the samples of an epoch, the global-batch sampler and the loader.
"""

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
import torch

from syndist.config import FRAME_KEYS, DataConfig


def synthetic_camera(width: int, height: int, name: str = "FV", crop: bool | Mapping = True):
    """A WoodScape camera of the synthetic world at the network's size, cropped like the WoodScape reader
    crops a ``syndist generate`` folder (``crop``: ``data.crop``; ``True`` is the first car's box)."""
    from syndist.data import image_crop
    from syndist.woodscape import woodscape_camera

    camera = woodscape_camera(name)
    box = image_crop(name, camera.width, camera.height, crop, "synthetic")
    if box is not None:
        camera = camera.crop(*box)
    return camera.resize(width, height)


class SyntheticPairs(torch.utils.data.Dataset):
    """Seeded frame triples of the synthetic world, rendered on demand: sample ``i`` is world
    ``seed + i`` (``scenes.sample_pair``), so any process or worker renders the same sample for the same ``i``.

    Items are dicts like the WoodScape reader's (``image``, ``image_prev``, ``semantic``, ``camera``,
    ``displacement``, ``distance_gt``, ``moving``), plus ``image_next`` and ``displacement_next`` with
    ``with_next=True``.
    """

    def __init__(self, count: int, width: int, height: int, seed: int = 0, with_next: bool = True,
                 crop: bool | Mapping = True) -> None:
        if count < 1:
            raise ValueError(f"count: expected ≥ 1 samples, got {count}")
        self.count, self.seed, self.with_next = count, seed, with_next
        self.camera = synthetic_camera(width, height, crop=crop)

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> dict:
        from syndist.scenes import sample_pair

        pair = sample_pair(self.camera, seed=self.seed + index, with_next=self.with_next, supersample=1)
        item = {"image": pair.image[0], "image_prev": pair.image_prev[0], "semantic": pair.semantic[0],
                "semantic_prev": pair.semantic_prev[0],
                "camera": pair.camera, "displacement": pair.displacement[0].float(),
                "distance_gt": pair.range_map[0], "moving": pair.moving[0], "name": f"synthetic_{self.seed + index}"}
        if self.with_next:
            item.update(image_next=pair.image_next[0], displacement_next=pair.displacement_next[0].float())
        return item


def build_dataset(config: DataConfig, split: str, kind: str = "fisheye", neighbours: bool = True):
    """The dataset of ``split`` (a split name, or ``"val"`` for the on-the-fly source's validation seeds).
    ``neighbours=False`` reads KITTI's frame t alone, what evaluation needs (the other sources ignore it)."""
    from syndist.data import KittiRawDataset, WoodScapeDataset

    size = (config.width, config.height)
    if config.source == "kitti":
        return KittiRawDataset(config.root, split, size=size, depth_root=config.depth_root, neighbours=neighbours)
    if config.source == "woodscape" or config.root is not None:
        return WoodScapeDataset(config.root, split, cameras=config.cameras, size=size, crop=config.crop,
                                min_speed_kmh=config.min_speed_kmh)
    train = split == config.train_split
    count = config.synthetic_pairs if train else config.synthetic_val_pairs
    seed = config.synthetic_seed + (0 if train else 1_000_000)  # validation worlds are never trained on
    return SyntheticPairs(count, config.width, config.height, seed, config.use_next_frame, config.crop)


def color_jitter(images: Sequence[torch.Tensor], strength: float, generator: torch.Generator) -> list[torch.Tensor]:
    """The same random brightness, contrast, saturation and hue change applied to every frame of a sample.

    Factors are drawn uniformly in ``[1 − s, 1 + s]`` and the hue shift in ``[−s/4, s/4]`` of a turn, from
    ``generator``; kornia's ``adjust_*`` functions apply them. One draw for all frames: the photometric loss
    compares the frames, and a change between them would be an error no distance explains.

    Args:
        images: ``3×H×W`` frames in [0, 1]. strength: ``s``. generator: a seeded CPU generator.
    """
    import kornia.enhance as K

    u = torch.rand(4, generator=generator, dtype=torch.float64)
    brightness, contrast, saturation = (1 - strength + 2 * strength * u[:3]).tolist()
    hue = float((u[3] - 0.5) * strength / 2 * 2 * math.pi)  # radians
    out = []
    for image in images:
        x = K.adjust_brightness(image, brightness - 1, clip_output=True)  # additive shift in kornia
        x = K.adjust_contrast(x, contrast, clip_output=True)
        x = K.adjust_saturation(x, saturation)
        x = K.adjust_hue(x, hue).clamp(0, 1)
        out.append(x)
    return out


class TrainingSamples(torch.utils.data.Dataset):
    """A dataset's samples as the training step wants them: only the frames the step uses, and the
    network's inputs ``input_*`` colour-jittered (the losses see the originals).

    The jitter of sample ``i`` in epoch ``e`` is seeded by ``(seed, e, i)``: the same in any worker, any
    process and after a resume. An index is ``i`` (of the epoch ``self.epoch``) or the pair ``(e, i)``, as
    :class:`EpochIndices` gives it: a persistent DataLoader worker keeps the copy of this object it started
    with, and learns the epoch from the index.
    """

    def __init__(self, dataset, config: DataConfig, seed: int, train: bool) -> None:
        self.dataset, self.config, self.seed, self.train = dataset, config, seed, train
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int | tuple[int, int]) -> dict:
        epoch, index = index if isinstance(index, tuple) else (self.epoch, index)
        item = dict(self.dataset[index])
        item.pop("depth_gt_full", None)  # the truth at full resolution is for evaluation only
        if not self.config.use_next_frame:
            item.pop("image_next", None)
            item.pop("displacement_next", None)
        frames = [k for k in FRAME_KEYS if k in item]
        if self.train and self.config.color_augmentation:
            seed = int(np.random.SeedSequence([self.seed, epoch, index]).generate_state(1)[0])
            generator = torch.Generator().manual_seed(seed)
            jittered = color_jitter([item[k] for k in frames], self.config.augmentation_strength, generator)
        else:
            jittered = [item[k] for k in frames]
        item.update({f"input_{k}": x for k, x in zip(frames, jittered)})
        return item


class GlobalBatchSampler(torch.utils.data.Sampler):
    """Micro-batches of a seeded shuffle, so that the global batch does not depend on the process count.

    Epoch ``e``'s order is a permutation seeded by ``(seed, e)``; each global batch of ``batch_size``
    indices is cut into ``world_size × accumulation`` micro-batches, and process ``rank`` takes its
    ``accumulation`` consecutive ones. One process with ``accumulation = 2`` therefore sees exactly the
    micro-batches that two processes see with ``accumulation = 1`` (what ``DistributedSampler`` cannot
    promise, and what makes batch norm's statistics, and so the update, the same). The last partial batch
    is dropped; ``start`` skips the batches of an epoch already trained (resuming).
    """

    def __init__(self, size: int, batch_size: int, micro_batch_size: int, rank: int = 0, world_size: int = 1,
                 seed: int = 0, shuffle: bool = True) -> None:
        if batch_size % (micro_batch_size * world_size):
            raise ValueError(f"data.batch_size: expected a multiple of micro_batch_size × processes = "
                             f"{micro_batch_size} × {world_size}, got {batch_size}")
        if size < batch_size:
            raise ValueError(f"data.batch_size: expected at most the {size} samples of the split, got {batch_size}")
        self.size, self.batch_size, self.micro = size, batch_size, micro_batch_size
        self.rank, self.world_size, self.seed, self.shuffle = rank, world_size, seed, shuffle
        self.accumulation = batch_size // (micro_batch_size * world_size)
        self.epoch, self.start = 0, 0

    @property
    def batches_per_epoch(self) -> int:
        return self.size // self.batch_size

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = epoch, start

    def __len__(self) -> int:
        return (self.batches_per_epoch - self.start) * self.accumulation

    def __iter__(self) -> Iterator[list[int]]:
        if self.shuffle:
            generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
            order = torch.randperm(self.size, generator=generator)
        else:
            order = torch.arange(self.size)
        for b in range(self.start, self.batches_per_epoch):
            batch = order[b * self.batch_size:(b + 1) * self.batch_size]
            mine = batch.view(self.world_size, self.accumulation, self.micro)[self.rank]  # accumulation×micro
            yield from (m.tolist() for m in mine)


class EpochIndices(torch.utils.data.Sampler):
    """The micro-batches of a :class:`GlobalBatchSampler`, each index paired with the sampler's epoch:
    ``[(e, i), …]``, for :class:`TrainingSamples` in persistent workers (which never see ``set_epoch``)."""

    def __init__(self, sampler: GlobalBatchSampler) -> None:
        self.sampler = sampler

    def __len__(self) -> int:
        return len(self.sampler)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch = self.sampler.epoch
        for micro_batch in self.sampler:
            yield [(epoch, i) for i in micro_batch]


def worker_init(worker_id: int) -> None:
    """Each DataLoader worker computes on one thread (``choose_threads`` counts one core per worker)."""
    torch.set_num_threads(1)


class BatchCollator:
    """``syndist.data.collate`` (cameras are joined, not stacked), then the batch camera's inverse table
    (appendix C) solved here, in the DataLoader's worker on the CPU, once per set of distinct lenses: the
    camera takes it to the device (``FisheyeCamera.to``), and the training step has nothing to solve and
    nothing to read back. Each worker keeps its own cache of tables."""

    def __init__(self) -> None:
        self.tables: dict = {}

    def __call__(self, items: Sequence[Mapping]) -> dict:
        from syndist.camera import FisheyeCamera
        from syndist.data import collate

        batch = collate(items)
        if isinstance(batch.get("camera"), FisheyeCamera):
            batch["camera"].inverse_table(self.tables)
        return batch


def loader_options(workers: int = 0, device: torch.device | str | None = None) -> dict:
    """The DataLoader's settings for ``workers`` worker processes feeding ``device``.

    - ``pin_memory`` on a CUDA device: batches in page-locked memory, so that ``to_device``'s copies
      (``non_blocking=True``) overlap the GPU's work instead of waiting for it;
    - ``persistent_workers`` with workers: started once, kept from one epoch to the next (a loader that
      lives as long as the run, as the trainer's does, pays the start-up once);
    - one thread per worker (:func:`worker_init`) and :class:`BatchCollator`.
    """
    cuda = device is not None and torch.device(device).type == "cuda"
    return dict(num_workers=workers, collate_fn=BatchCollator(), worker_init_fn=worker_init if workers else None,
                persistent_workers=workers > 0, pin_memory=cuda)


def make_loader(dataset, batch_sampler=None, batch_size: int = 1, workers: int = 0,
                device: torch.device | str | None = None) -> torch.utils.data.DataLoader:
    """A DataLoader over ``dataset`` with :func:`loader_options` (``device``: where its batches go)."""
    kwargs = loader_options(workers, device)
    if batch_sampler is not None:
        return torch.utils.data.DataLoader(dataset, batch_sampler=batch_sampler, **kwargs)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, **kwargs)


# %% [markdown]
# ## 4 · Checkpoints
#
# A checkpoint holds everything the next step depends on: the networks and the learnt loss parameters
# (α, σ) in one `state_dict`, the optimiser with Lookahead's slow weights, the gradient scaler, the masking
# state, the step, epoch and position in the epoch, the wall-clock time trained so far (so that a resumed
# run's `schedule.max_minutes` counts the time before the interruption too), every random state, the
# configuration and a format version. It is written to a temporary file and renamed over the old one (a crash mid-write leaves the
# previous checkpoint intact), and it is read with `torch.load(weights_only=True)`: tensors and plain values
# only, no code runs while loading a file someone sent you.
#
# A run that starts from ImageNet weights (`model.pretrained`, the path of torchvision's file) keeps that
# path in its configuration, as the record of where it started; its checkpoints hold the trained weights.
# Loading one (`load_model`: `syndist predict`, `evaluate`, `export-onnx`), or resuming from it, builds the
# networks without the file and never reads it: a checkpoint travels without it.

# %%
#| export checkpoint
"""Checkpoints (appendix F): a run's state saved and loaded, its random states, its optimiser's state
regrouped, the log truncated for an exact resume, the latest checkpoint found and stale ones removed, and
the trained network (and objective) of a checkpoint loaded back.
"""

import dataclasses
import json
import os
import random
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from syndist.config import ConfigError, TrainConfig, config_from_dict
from syndist.models.syndistnet import SynDistNet
from syndist.objective import SynDistObjective
from syndist.validation import weights_mismatch

CHECKPOINT_FORMAT = "syndist-checkpoint"
CHECKPOINT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint file that is missing, truncated, foreign or of another version; the message names it."""


def random_states() -> dict:
    """Python's, numpy's and torch's (CPU and CUDA) random states, as tensors and numbers only."""
    kind, keys, position, has_gauss, cached = np.random.get_state()
    states = {"python": random.getstate(), "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)),
                                                    "position": position, "has_gauss": has_gauss, "cached": cached},
              "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        states["cuda"] = torch.cuda.get_rng_state_all()
    return states


def set_random_states(states: Mapping) -> None:
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
    n = states["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["position"], n["has_gauss"], n["cached"]))
    torch.set_rng_state(states["torch"])
    if "cuda" in states and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])


def save_checkpoint(path: str | Path, state: Mapping) -> Path:
    """Write ``state`` atomically: to a temporary file beside ``path``, flushed, then renamed over it.

    A crash while writing leaves the previous file (and any other checkpoint) as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as file:
            torch.save({"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, **state}, file)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint with ``torch.load(weights_only=True)`` (tensors and plain values only: no code runs).

    Raises:
        CheckpointError: the file is missing, truncated or unreadable, not a syndist checkpoint, or of an
            unknown format version.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # noqa: BLE001 - a truncated zip, a pickle, a text file: one clear message
        raise CheckpointError(f"{path}: not a readable checkpoint (truncated, or not written by torch.save): "
                              f"{type(error).__name__}: {str(error)[:200]}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a syndist checkpoint (no format '{CHECKPOINT_FORMAT}')")
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {state.get('version')}, this syndist reads "
                              f"version {CHECKPOINT_VERSION}")
    if isinstance(state.get("objective"), Mapping):
        state["objective"] = renamed_weights(state["objective"])
    return state


RENAMED_PREFIXES = (("depth.", "network."),)
"""Prefixes of the objective's weights that an earlier version of syndist wrote under another name, as
``(old, new)``: ``SynDistObjective.depth`` is ``SynDistObjective.network`` (it predicts distance and
semantics)."""


def renamed_weights(weights: Mapping) -> dict:
    """The objective's weights with the prefixes of :data:`RENAMED_PREFIXES` renamed, so that a checkpoint
    of an earlier version loads; a key under neither name is kept as it is."""
    out = {}
    for key, value in weights.items():
        for before, after in RENAMED_PREFIXES:
            if key.startswith(before):
                key = after + key[len(before):]
                break
        out[key] = value
    return out


def regroup_optimizer_state(saved: Mapping, optimizer, objective: nn.Module) -> dict:
    """An optimiser state saved with all parameters in one group, cut into ``optimizer``'s groups.

    Checkpoints written before the task weights and the robust loss had their own groups
    (:func:`parameter_groups`) keep every parameter's state in one group, in the order of
    ``objective.parameters()``. The state of each parameter moves to its group; the groups' settings are
    ``optimizer``'s own. Works for a torch optimiser's ``state_dict`` and for Lookahead's (``inner``, ``slow``).
    """
    order = {id(p): i for i, p in enumerate(p for p in objective.parameters() if p.requires_grad)}
    positions = [[order[id(p)] for p in group["params"]] for group in optimizer.param_groups]
    inner = saved.get("inner", saved)
    (old,) = inner["param_groups"]
    ids = old["params"]
    current = optimizer.state_dict()
    groups = []
    for group, taken in zip(current.get("inner", current)["param_groups"], positions):
        groups.append({**group, "params": [ids[i] for i in taken]})
    regrouped = {"state": inner["state"], "param_groups": groups}
    if "inner" not in saved:
        return regrouped
    (slow,) = saved["slow"]
    return {**saved, "inner": regrouped, "slow": [[slow[i] for i in taken] for taken in positions]}


def remove_stale_checkpoints(run: str | Path) -> list[Path]:
    """Delete the temporary files of checkpoints whose writer was killed mid-write (``.step_N.pt.PID.tmp``:
    a whole checkpoint's size each); the finished checkpoints stay. Returns the files removed."""
    stale = sorted((Path(run) / "checkpoints").glob(".step_*.pt.*.tmp"))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def truncate_log(path: str | Path, step: int) -> int:
    """Keep the records of ``log.jsonl`` up to ``step`` (the checkpoint a run resumes from), so that the
    steps a killed run logged after its last checkpoint, which the resumed run trains again, are logged once.
    A torn last line (a kill mid-write) goes too. Returns the number of records dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    kept, dropped = [], 0
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            dropped += 1
            continue
        if isinstance(record, dict) and int(record.get("step", 0)) <= step:
            kept.append(line)
        else:
            dropped += 1
    if dropped:
        temporary = path.with_name(path.name + ".tmp")
        temporary.write_text("".join(line + "\n" for line in kept), encoding="utf-8")
        os.replace(temporary, path)
    return dropped


def latest_checkpoint(run: str | Path) -> Path | None:
    """The newest ``checkpoints/step_*.pt`` of a run folder (by step), or ``None``."""
    found = sorted((Path(run) / "checkpoints").glob("step_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    return found[-1] if found else None


# %% [markdown]
# ## 5 · The loop
#
# `Trainer` puts the parts together. What a person watches: a tqdm bar (step, loss, images/s, the time
# left), `log.jsonl` in the run folder (one JSON object per logged step, one per evaluation: what
# `scripts/learning_curve.py` plots), and checkpoints every `run.checkpoint_every` steps.
#
# **TensorBoard.** With `run.tensorboard=true` the same numbers go to `run.out/tensorboard`, and image panels
# every `run.image_every` steps (by default at each evaluation, and at step 1): the input frame $t$, the
# predicted distance (colourised from 0 m to the evaluation cap), the predicted semantics in the class
# colours, and, once masking is active, the mask $\mu$ that the photometric loss applied (black: removed).
# They show what the step itself computed: hooks on the objective, the network and the photometric loss keep
# the first micro-batch's tensors of that step, so no forward pass is added.
#
# **Out of GPU memory.** An out-of-memory error in a step or an evaluation ends the run with a message that
# names the step, the micro-batch size and what to change: a smaller `data.micro_batch_size` (the same global
# batch, accumulated over more micro-batches: the same update but for BatchNorm, whose statistics then come
# from smaller batches), `run.precision=bf16`, `run.channels_last=true`.
# Nothing is saved after it, so the newest checkpoint is the last good state and `--resume auto` goes on
# from it.
#
# **Validation.** Every `run.eval_every` steps the validation split is measured: Eigen's distance measures
# where the data has ground truth, mIoU with a semantic head, and the objective's own photometric term
# (`photometric_validation`: the training loss's reconstruction error on the validation pairs, without
# gradient, the networks in eval mode, no dynamic mask). The public WoodScape release has no distance ground
# truth, so there the photometric term and mIoU are what validation can measure; the log says which images
# had none (`images_without_distance_gt`). A missing split file means no validation, said once; a split file
# with a line naming a missing image stops the run before it writes anything.
#
# **Nothing read back inside a step.** A GPU runs the kernels that the host queues while the host goes on
# queueing. Any read of a tensor's value on the host (`float(loss)`, `if mask.any():`, `.item()`,
# `.tolist()`) makes the host wait until the GPU has finished everything queued so far, and the GPU then
# idles while the host queues the next kernels. So the step reads nothing: the value checks of the
# functions it calls are off inside it (`syndist.validation.value_checks`, [appendix C](c_fast_camera.py));
# the loss's terms stay on the device until a log step (`run.log_every`) reads them, with those of every
# step since the last read, in one transfer; and the camera's inverse table comes solved from the
# DataLoader. `run.debug_checks=true` turns the checks back on, for a run that goes wrong: every input
# validated, the loss's finiteness read after each forward pass. What is left are the reads of torch's own
# optimiser: RAdam reads each parameter's step counter, a CPU tensor (on a GPU as well, unless
# `capturable`), which makes the GPU wait for nothing. The last check of section 7 counts them. Around the
# step, the loop reads only for its log lines, checkpoints, evaluations and TensorBoard's image panels.
#
# **A non-finite loss.** The default policy is to *stop*: the error names the step and the loss's terms. The
# loss is checked when the step's numbers are read back anyway: on a log step, and before every checkpoint
# and evaluation, so the run may train a few steps past the bad one before it stops, naming the first
# bad one. Since a checkpoint is only written once the steps before it are read back and found finite, the
# newest checkpoint on disk is the last good state. `run.nan_policy=skip` instead drops the update (no
# backward, no step, the same decision in every process through one all-reduce of a flag): it needs the
# flag before the backward pass, so it reads one after every forward pass, and stops after
# `run.max_skipped` skipped updates in a row.

# %%
#| export
class NonFiniteLossError(FloatingPointError):
    """The loss was NaN or infinite; the message names the step and the terms."""


class TrainingOutOfMemoryError(RuntimeError):
    """A training step or an evaluation ran out of device memory; the message names the step, the
    micro-batch size and what to change."""


# %%
#| export pipeline
def to_device(batch: Mapping, device: torch.device, channels_last: bool = False) -> dict:
    """Tensors and cameras of a batch on ``device`` (images channels-last when asked)."""
    out = {}
    for key, value in batch.items():
        if isinstance(value, torch.Tensor):
            value = value.to(device, non_blocking=True)
            if channels_last and value.dim() == 4 and value.shape[1] == 3:
                value = value.contiguous(memory_format=torch.channels_last)
        elif hasattr(value, "to") and hasattr(value, "rays"):  # a camera, with its inverse table (BatchCollator)
            value = value.to(device, non_blocking=True)
        out[key] = value
    return out


# %% [markdown]
# The validation's measures (the paragraph above) make a module of their own, `syndist.evaluation`, with
# the evaluation of a checkpoint and the baselines of section 6.

# %%
#| export evaluation
"""Measuring a network (appendix F): Eigen's distance measures and mIoU over a loader, the objective's
photometric term on validation pairs, the evaluation of a checkpoint against the row-median and constant
baselines, on one process or several.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from syndist.checkpoint import load_model, trained_objective
from syndist.config import TrainConfig
from syndist.metrics import FISHEYE_CAP, KITTI_CAP, MIN_DISTANCE, ConfusionAccumulator, DistanceAccumulator, _all_reduce
from syndist.models.syndistnet import SynDistNet
from syndist.objective import SynDistObjective
from syndist.pipeline import build_dataset, make_loader, to_device
from syndist.validation import check_shape


def evaluation_cap(config: TrainConfig) -> float:
    """The distance cap of the evaluation: the configuration's, else the paper's (40 m fisheye, 80 m KITTI)."""
    if config.data.max_distance is not None:
        return config.data.max_distance
    return KITTI_CAP if config.data.source == "kitti" else FISHEYE_CAP


@torch.no_grad()
def median_scale(pred: torch.Tensor, gt: torch.Tensor, max_distance: float) -> torch.Tensor:
    """``pred`` times ``median(gt) / median(pred)`` of each image, over its valid pixels (``gt`` in
    ``(1e-3, max_distance]``): the usual evaluation of a network whose scale is unknown.

    One factor per image, computed in the prediction's dtype and applied to the whole map, so that every
    measure taken afterwards (the moving pixels' Abs Rel too) sees one scaled prediction. That is what
    :func:`evaluate_model` needs; ``syndist.metrics.distance_metrics(median_scaling=True)`` instead scales
    the pixels it measures by their own medians (of the ``mask``'s pixels when it has one), in float64.

    Args:
        pred, gt: ``B×1×H×W`` metres. An image without a valid pixel keeps its prediction.

    Returns:
        ``B×1×H×W``.
    """
    check_shape("pred", pred, "B×1×H×W")
    check_shape("gt", gt, "B×1×H×W", {"B": pred.shape[0], "H": pred.shape[2], "W": pred.shape[3]})
    valid = (gt > MIN_DISTANCE) & (gt <= max_distance)
    factors = [gt[b][valid[b]].median() / pred[b][valid[b]].median() if valid[b].any() else pred.new_ones(())
               for b in range(len(pred))]
    return pred * torch.stack(factors).to(pred.dtype).view(-1, 1, 1, 1)


def evaluate_model(model: SynDistNet, loader, max_distance: float, device: torch.device | str = "cpu",
                   predict=None, median_scaling: bool = False, protocol: str | None = None) -> dict:
    """Distance measures (and mIoU, and Abs Rel on moving pixels when the data has them) over ``loader``.

    Args:
        model: a ``SynDistNet`` (put in eval mode here, and back).
        loader: batches with ``image``, ``distance_gt`` (the range ground truth: on KITTI, whose pinhole
            network's range is depth, the reader's depth) and optionally ``semantic`` and ``moving``. A
            batch without ground truth (the public WoodScape release has none) is measured for mIoU only,
            and counted in ``images_without_distance_gt``.
        max_distance: the cap, metres.
        predict: instead of the model, a function ``batch → B×1×H×W`` distance (a baseline).
        median_scaling: scale each image's prediction by ``median_scale`` first (every measure, the
            moving pixels' included, then sees the same scaled prediction).
        protocol: how the prediction meets the ground truth (``syndist.metrics.PROTOCOLS``).
            ``"monodepth2"``, KITTI's: each prediction upsampled to its frame's ``depth_gt_full`` (the ground
            truth at its own resolution, a list with ``None`` for a frame without one), Garg's crop,
            ``1e-3 < gt < max_distance``, the median scaling at that resolution; frames without ground truth
            are skipped and counted in ``skipped``. ``"resized"``: at the network's resolution. ``None``:
            ``"monodepth2"`` for batches that carry ``depth_gt_full`` (the KITTI reader's), else ``"resized"``.

    Returns:
        A flat dict: ``abs_rel … a3``, ``images``, ``miou`` (with a semantic head), ``moving_abs_rel``; a
        network without a distance head gets ``images`` and ``miou`` only, and so does a loader without any
        ground truth, with ``images_without_distance_gt`` (also given when only some batches lack it; the
        distance measures are then those of the others).
    """
    was_training = model.training if model is not None else False
    if model is not None:
        model.eval()
    distance = DistanceAccumulator(max_distance)
    moving = DistanceAccumulator(max_distance)
    full = DistanceAccumulator(max_distance, median_scaling, protocol="monodepth2")  # KITTI's protocol
    confusion = ConfusionAccumulator(model.config.num_classes) if model is not None and \
        model.config.use_semantic_head else None
    images = without_truth = 0
    for batch in loader:
        batch = to_device(batch, torch.device(device))
        truth = batch.get("distance_gt")
        full_resolution = protocol == "monodepth2" or (protocol is None and "depth_gt_full" in batch)
        if full_resolution:
            truth = batch.get("depth_gt_full")
            if truth is None:
                raise ValueError("protocol 'monodepth2': expected batches with depth_gt_full, each frame's ground "
                                 "truth at its own resolution (the KITTI reader's)")
        if predict is None:
            out = model(batch["image"])
            pred = out.get("distance")
            if confusion is not None and "semantic" in batch:
                confusion.update(out["semantic"].argmax(1), batch["semantic"])
        else:
            pred = predict(batch) if truth is not None else None
        images += len(batch["image"])
        if truth is None:  # no ground truth (the public WoodScape release): mIoU only
            without_truth += len(batch["image"]) if (pred is not None or predict is not None) else 0
            continue
        if pred is None:  # segmentation only
            continue
        if full_resolution:
            full.update(pred, truth)
            continue
        if median_scaling:
            pred = median_scale(pred, truth, max_distance)
        distance.update(pred, truth)
        if "moving" in batch:
            moving.update(pred, truth, batch["moving"].unsqueeze(1))
    result = distance.compute() if distance.images else {"images": images}
    if full.images or full.skipped:
        result = full.compute()
    if confusion is not None:
        result["miou"] = confusion.compute().miou
    if moving.images:
        result["moving_abs_rel"] = moving.compute()["abs_rel"]
    if without_truth:
        result["images"] = images
        result["images_without_distance_gt"] = without_truth
    if model is not None:
        model.train(was_training)
    return result


@torch.no_grad()
def photometric_validation(objective: SynDistObjective, loader, device: torch.device | str = "cpu",
                           seed: int = 0) -> dict:
    """The training objective's photometric term over ``loader``, without gradients and with the networks in
    eval mode: what validation measures where no distance ground truth exists (the public WoodScape
    release). No dynamic mask (it depends on the training epoch); the auto-mask's tie-break noise is seeded
    by ``seed`` and the batch, and the global random state is left as it was.

    Args:
        objective: a ``SynDistObjective`` (put in eval mode here, and back).
        loader: batches with the frames, ``camera`` and ``displacement`` (the WoodScape reader's items).

    Returns:
        ``{"photometric": mean over images}`` (summed over the processes of a distributed run), or ``{}``
        for a network without a distance head or batches without a previous frame.
    """

    if not objective.config.model.use_distance_head:
        return {}
    was_training = objective.training
    objective.eval()
    total = torch.zeros(2, dtype=torch.float64)
    device = torch.device(device)
    try:
        with torch.random.fork_rng(devices=[]):  # a DataLoader draws its seed from the global generator
            for index, batch in enumerate(loader):
                if not all(key in batch for key in ("image_prev", "camera", "displacement")):
                    return {}
                if not objective.config.data.use_next_frame:
                    batch = {k: v for k, v in batch.items() if k not in ("image_next", "displacement_next")}
                batch = to_device(batch, device)
                generator = torch.Generator(device).manual_seed(seed * 1_000_003 + index)
                _, terms = objective(batch, masking=None, generator=generator)
                count = len(batch["image"])
                total += torch.tensor([float(terms["photometric"]) * count, count], dtype=torch.float64)
    finally:
        objective.train(was_training)
    total = _all_reduce(total)
    return {"photometric": float(total[0] / total[1])} if total[1] else {}


# %% [markdown]
# TensorBoard's panels (the paragraph on TensorBoard above) come from hooks on the step's own modules.

# %%
#| export
class TrainingPanels:
    """What TensorBoard's image panels show of one training step, kept while the step runs.

    Hooks on the objective, its network and its photometric loss keep, for the first micro-batch of an
    *armed* step, its first ``count`` images: frame t (``image``), the network's distance and semantic logits
    of frame t (the training step puts frame t first in the network's batch), and the mask ``μ`` the
    photometric loss receives first (target t at the finest scale; ``None`` without masking). Nothing is
    kept on other steps, and no forward pass is added.

    Args:
        objective: the ``SynDistObjective`` whose step is shown.
        count: images per panel (at most the micro-batch).
    """

    def __init__(self, objective: SynDistObjective, count: int = 4) -> None:
        self.count, self.armed, self.captured = count, False, {}
        self.hooks = [objective.register_forward_pre_hook(self._batch, with_kwargs=True),
                      objective.network.register_forward_hook(self._network),
                      objective.photometric.register_forward_pre_hook(self._loss, with_kwargs=True)]

    def arm(self) -> None:
        """Keep the tensors of the next step."""
        self.armed, self.captured = True, {}

    def _batch(self, module, args, kwargs) -> None:
        if self.armed and "image" not in self.captured:
            batch = args[0] if args else kwargs["batch"]
            self.captured["image"] = batch["image"][: self.count].detach()

    def _network(self, module, args, output) -> None:
        if self.armed and "image" in self.captured and "network" not in self.captured:
            n = len(self.captured["image"])
            self.captured["network"] = {k: output[k][:n].detach() for k in ("distance", "semantic") if k in output}

    def _loss(self, module, args, kwargs) -> None:
        if self.armed and "image" in self.captured and "mask" not in self.captured:
            mask = kwargs.get("mask")
            self.captured["mask"] = None if mask is None else mask[: len(self.captured["image"])].detach()

    def write(self, writer, step: int, max_distance: float, show_mask: bool = True) -> list[str]:
        """Add the kept step's panels to a ``SummaryWriter`` (one image per tag, the panel's images side by
        side), then disarm.

        Tags: ``images/input`` (frame t), ``images/distance`` (0 to ``max_distance`` metres, ``colourise``),
        ``images/semantic`` (:data:`SEMANTIC_COLOURS`), ``images/dynamic_mask`` (``μ``: white kept, black
        removed; with ``show_mask`` and a mask).

        Returns:
            The tags written.
        """
        kept, self.armed, self.captured = self.captured, False, {}
        panels = {}
        if "image" in kept:
            panels["images/input"] = (kept["image"].float().clamp(0, 1).cpu().numpy() * 255).round().astype(
                np.uint8).transpose(0, 2, 3, 1)
        network = kept.get("network", {})
        if "distance" in network:
            panels["images/distance"] = np.stack([colourise(d[0], vmax=max_distance)
                                                  for d in network["distance"].float().cpu().numpy()])
        if "semantic" in network:
            labels = network["semantic"].argmax(1).cpu().numpy()
            panels["images/semantic"] = SEMANTIC_COLOURS[labels % len(SEMANTIC_COLOURS)]
        if show_mask and kept.get("mask") is not None:
            mask = kept["mask"][:, 0].cpu().numpy().astype(np.uint8) * 255
            panels["images/dynamic_mask"] = np.repeat(mask[..., None], 3, axis=-1)
        for tag, images in panels.items():
            writer.add_images(tag, images, step, dataformats="NHWC")
        return list(panels)


# %% [markdown]
# A run's state (section 4's checkpoints, from the trainer's side): `state_dict` holds everything that
# continues a run exactly, `save` writes it after reading back the steps not yet checked, and `resume`
# restores it, cutting the log back to the checkpoint's step.

# %%
#| export
class _Checkpointing:
    """The part of :class:`Trainer` that saves and restores a run: its complete state, written atomically
    and read back so that a resumed run continues exactly."""

    def state_dict(self) -> dict:
        """Everything to continue exactly: weights (unwrapped), α and σ, optimiser with Lookahead's slow
        weights, scaler, masking, counters, random states and the configuration (the mask's sums count the
        steps read back: :meth:`save` calls :meth:`read_back` first)."""
        return {"config": config_to_dict(self.config), "objective": self.objective.state_dict(),
                "optimizer": self.optimizer.state_dict(), "scaler": self.scaler.state_dict(),
                "masking": self.masking.state_dict() if self.masking is not None else None,
                "step": self.step, "epoch": self.epoch, "batch_in_epoch": self.batch_in_epoch,
                "mask_sums": dict(self.mask_sums),
                "seconds": self.seconds(), "random": random_states(), "world_size": self.dist.world_size}

    def seconds(self) -> float:
        """Wall-clock seconds of training so far, over every run that led to this state (a resumed run
        carries its checkpoint's time on, so ``schedule.max_minutes`` budgets the whole training)."""
        running = 0.0 if self._segment_start is None else time.perf_counter() - self._segment_start
        return self.seconds_before + running

    def load_state_dict(self, state: Mapping) -> None:
        self.objective.load_state_dict(state["objective"])
        optimizer = state["optimizer"]
        if len(optimizer.get("inner", optimizer)["param_groups"]) < len(self.optimizer.param_groups):
            optimizer = regroup_optimizer_state(optimizer, self.optimizer, self.objective)  # one group, older
        self.optimizer.load_state_dict(optimizer)
        self.scaler.load_state_dict(state["scaler"])
        if self.masking is not None and state.get("masking") is not None:
            self.masking.load_state_dict(state["masking"])
        self.step, self.epoch = int(state["step"]), int(state["epoch"])
        self.batch_in_epoch = int(state["batch_in_epoch"])
        self.unread = []
        self.mask_sums = dict(state.get("mask_sums", self.mask_sums))  # checkpoints older than the field: zeros
        self.seconds_before = float(state.get("seconds", 0.0))  # checkpoints older than the field: 0
        set_random_states(state["random"])

    def resume(self, path: str | Path) -> None:
        """Continue from a checkpoint file, or ``"auto"``: the newest in the run folder (none: start afresh)."""
        if str(path) == "auto":
            path = latest_checkpoint(self.out)
            if path is None:
                return
        self.load_state_dict(load_checkpoint(path))
        self._print(f"resumed from {path} at step {self.step} (epoch {self.epoch})")

    def save(self) -> Path | None:
        """Write a checkpoint of this step (rank 0), keeping the newest ``run.keep_checkpoints``; first the
        steps not read yet are read back (every process: :meth:`read_back`), so that a checkpoint is only
        written after good updates."""
        self.read_back()
        if not self.dist.is_main:
            return None
        path = save_checkpoint(self.out / "checkpoints" / f"step_{self.step:07d}.pt", self.state_dict())
        found = sorted((self.out / "checkpoints").glob("step_*.pt"))
        for old in found[:-self.config.run.keep_checkpoints]:
            old.unlink()
        return path


# %% [markdown]
# What a run says: `read_back` fetches the numbers of every step since the last read in one transfer, on
# log steps; the log lines, the mask's shares per epoch, and the errors that stop a run with a message
# naming the step (a non-finite loss, running out of memory) are written from them.

# %%
#| export
class _Logging:
    """The part of :class:`Trainer` that tells what happens: the steps' numbers read back from the device on
    log steps, the log file and the progress line, the dynamic mask's shares, and the errors that stop a run."""

    def _print(self, text: str) -> None:
        if self.dist.is_main:
            print(f"syndist train: {text}", file=sys.stderr, flush=True)

    def _log(self, record: dict) -> None:
        self.history.append(record)
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            with open(self.out / "log.jsonl", "a", encoding="utf-8") as file:
                file.write(json.dumps(record) + "\n")
            if self.tensorboard is not None:
                section = "eval" if "eval" in record else "mask" if "mask" in record else None
                values = record[section] if section else record
                prefix = {"eval": "val/", "mask": "mask/", None: "train/"}[section]
                for key, value in values.items():
                    if isinstance(value, (int, float)) and key not in ("step", "epoch"):
                        self.tensorboard.add_scalar(prefix + key, value, record["step"])

    def read_back(self) -> list[dict]:
        """Read the numbers of the steps not read yet back from the device, all in one transfer (a
        synchronisation), and return their records, oldest first: ``lr`` and the loss and its terms
        averaged over the micro-batches.

        Each step's share of pixels and images that μ removed joins the epoch's sums. A step whose loss was
        not finite (in any process: one all-reduce) stops the run (:meth:`_non_finite`), named, with the
        steps before it counted; its update was made, so the weights in memory are not good, but no
        checkpoint was written after it. Every process must call it at the same steps (the loop does).
        """
        unread, self.unread = self.unread, []
        if not unread:
            return []
        losses = [terms["loss"] for record in unread for terms in record["terms"]]
        finite = torch.stack([torch.isfinite(loss).all() for loss in losses]).float()
        if self.dist.enabled:
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        values = [v.detach().reshape(()).double() for record in unread for terms in record["terms"]
                  for v in terms.values()]
        numbers = torch.cat([finite.double(), torch.stack(values)]).tolist()  # the one read
        flags, numbers = iter(numbers[:len(losses)]), iter(numbers[len(losses):])
        records = []
        for step in unread:
            totals: dict[str, float] = {}
            for terms in step["terms"]:
                if not next(flags):
                    self._non_finite({k: v for k, v in terms.items() if k != "loss"}, step["step"])
                for key in terms:
                    totals[key] = totals.get(key, 0.0) + next(numbers) / len(step["terms"])
            record = {"lr": step["lr"], **totals}
            self._count_mask(record)
            records.append(record)
        return records

    def _non_finite(self, terms: Mapping, step: int | None = None) -> dict:
        """The NaN policy: 'stop' raises (the last checkpoint on disk is the last good state); 'skip'
        drops this update, counts it, and stops after ``run.max_skipped`` in a row. ``step``: the step of a
        loss read back later (:meth:`read_back`; that update was made, so only 'stop' applies)."""
        self.optimizer.zero_grad(set_to_none=True)
        described = ", ".join(f"{k} = {float(v):.4g}" for k, v in terms.items())
        message = f"step {self.step if step is None else step}: the loss is not finite ({described})"
        self.skipped += 1
        if self.config.run.nan_policy == "stop" or step is not None or self.skipped > self.config.run.max_skipped:
            last = latest_checkpoint(self.out)
            raise NonFiniteLossError(f"{message}; the last checkpoint is {last or 'none (none written yet)'}")
        self._print(f"{message}: update skipped ({self.skipped} in a row)")
        self.step += 1
        return {"skipped": 1.0}

    def _out_of_memory(self, during: str, images: int, error: BaseException) -> TrainingOutOfMemoryError:
        """The error for running out of device memory ``during`` a step or an evaluation of ``images``
        per batch: it names the step and says what to change. The gradients are freed; nothing is saved,
        so the newest checkpoint stays the last good state."""
        self.optimizer.zero_grad(set_to_none=True)
        if self.dist.device.type == "cuda":
            torch.cuda.empty_cache()
        c, d = self.config, self.dist
        batch, processes = c.data.batch_size, d.world_size
        remedies = []
        smaller = [m for m in range(self.sampler.micro - 1, 0, -1) if batch % (m * processes) == 0]
        if smaller:
            each = " per process" if d.enabled else ""
            remedies.append(f"data.micro_batch_size={smaller[0]} (the same global batch of {batch}, in "
                            f"{batch // (smaller[0] * processes)} accumulated micro-batches{each}: the same update "
                            f"but for BatchNorm's statistics, taken over smaller batches)")
        if c.run.precision == "fp32":
            remedies.append("run.precision=bf16 (activations in half the memory)")
        if not c.run.channels_last:
            remedies.append("run.channels_last=true")
        remedies.append("smaller images (data.width, data.height) or a smaller encoder (model.encoder_depth)")
        last = latest_checkpoint(self.out)
        kept = f"the last checkpoint, {last}, is kept" if last is not None else "no checkpoint was written yet"
        reason = str(error).strip().splitlines()[0][:160] if str(error).strip() else type(error).__name__
        spread = f" in each of {processes} processes" if d.enabled else ""
        return TrainingOutOfMemoryError(
            f"step {self.step}: out of memory on {d.device} in {during}, with {images} image(s) of "
            f"{c.data.width}×{c.data.height} per micro-batch (data.micro_batch_size; global batch "
            f"data.batch_size={batch}: {self.accumulation} micro-batch(es) per update{spread}); {kept} and "
            f"nothing was saved after it. Set (--set) {'; or '.join(remedies)}; then continue with "
            f"--resume auto. ({reason})")

    def _count_mask(self, record: Mapping) -> None:
        """Add one update's share of pixels and images that μ removed to the running epoch's sums."""
        if self.masking is None or "skipped" in record:
            return
        self.mask_sums["pixels"] += record.get("mask_pixels", 0.0)
        self.mask_sums["images"] += record.get("mask_images", 0.0)
        self.mask_sums["steps"] += 1

    def _log_mask_epoch(self, partial: bool = False) -> None:
        """Log what μ removed in the epoch that ends (``partial``: the part of it trained when the run
        stops): the mean shares of pixels and of images per update (of this process's images), and the IoU
        threshold that selected them. The steps not read yet are read back first."""
        self.read_back()
        steps = max(1, self.mask_sums["steps"])
        self._log({"step": self.step, "epoch": self.epoch, "mask": {
            "pixels": self.mask_sums["pixels"] / steps, "images": self.mask_sums["images"] / steps,
            "active": self.masking.active, "threshold": self.masking.threshold,
            "updates": self.mask_sums["steps"], "partial": partial}})
        self.mask_sums = {"pixels": 0.0, "images": 0.0, "steps": 0}


# %% [markdown]
# The data side of the loop: `batches` cuts the seeded global order into each update's micro-batches,
# epoch after epoch; the validation loader is built once, before anything is written, so that a broken
# split stops the run at its start.

# %%
#| export
class _Data:
    """The part of :class:`Trainer` that feeds it: the micro-batches of each update in the global order,
    the validation loader and the evaluation of the validation split."""

    def batches(self) -> Iterator[list[dict]]:
        """This process's micro-batches of each update, epoch after epoch, from the current position, from
        the one loader of the run (``train_loader``: the sampler is set to each epoch in turn)."""
        while self.epoch < self.config.schedule.epochs:
            self.sampler.set_epoch(self.epoch, self.batch_in_epoch)
            self.train_set.epoch = self.epoch
            group = []
            for batch in self.train_loader:
                group.append(batch)
                if len(group) == self.accumulation:
                    yield group
                    group = []
            if self.masking is not None:
                self._log_mask_epoch()
                self.masking.gather()  # every process's IoUs, so that all agree on the next threshold
                self.masking.end_epoch()
            self.epoch, self.batch_in_epoch = self.epoch + 1, 0

    def validation_loader(self):
        """This process's share of the validation split (every ``world_size``-th sample; the metrics'
        accumulators sum the shares), or ``None`` when the data has no such split file, or no sample in it.
        Any other problem with the split (a line naming a missing image) is an error."""
        from syndist.data import DatasetError

        data = self.config.data
        dataset = self.val_dataset
        try:
            dataset = dataset if dataset is not None else build_dataset(data, data.val_split)
        except DatasetError as error:
            if not (str(error).endswith("no such split file") or ": no samples (" in str(error)):
                raise
            self._print(f"no validation ({error}; data.val_split names the split)")
            return None
        self._report_stationary(dataset, "validation")
        share = torch.utils.data.Subset(dataset, range(self.dist.rank, len(dataset), self.dist.world_size))
        return make_loader(share, batch_size=max(1, data.micro_batch_size or data.batch_size), workers=self.workers,
                           device=self.dist.device)

    def _report_stationary(self, dataset, split: str) -> None:
        """Say how many pairs of a WoodScape-layout split were left out as recorded standing still."""
        stationary = getattr(dataset, "stationary", None)
        if stationary:
            total = len(stationary) + len(dataset)
            self._print(f"{split}: left out {len(stationary)} of {total} pairs slower than "
                        f"{dataset.min_speed_kmh:g} km/h, standing still (data.min_speed_kmh)")

    def _evaluate(self, loader) -> dict:
        """``evaluate_model`` on the validation loader (the distance measures where the data has ground
        truth, mIoU) and ``photometric_validation`` (the objective's photometric term, ``photometric``), with
        the out-of-memory message of a step. The steps not read yet are read back first."""
        self.read_back()
        try:
            result = evaluate_model(self.objective.network, loader, evaluation_cap(self.config), self.dist.device)
            result.update(photometric_validation(self.objective, loader, self.dist.device, self.config.run.seed))
            return result
        except torch.cuda.OutOfMemoryError as error:
            raise self._out_of_memory("the evaluation", loader.batch_size, error) from error


# %% [markdown]
# The `Trainer` itself: it builds the run (data, networks, optimiser, masking) and holds the step and the
# loop; the three parts above give it its state, its log and its data.

# %%
#| export
class Trainer(_Checkpointing, _Logging, _Data):
    """A training run: the objective, optimiser, data and state, on one process of a ``torchrun`` job.

    ``Trainer(config).fit()`` trains until the schedule, ``schedule.max_steps`` or ``schedule.max_minutes``
    ends it; ``resume(path)`` first continues a checkpoint exactly. ``train_dataset`` and ``val_dataset``
    replace the datasets that ``config.data`` describes (any dataset with the WoodScape reader's items).
    ``pretrained=False`` builds the networks without ``model.pretrained``'s ImageNet weights, for a
    checkpoint's to replace (``train`` resuming: the file is then not read).
    The run folder ``run.out`` receives ``config.yaml``, ``log.jsonl`` (one JSON object per log line and
    per evaluation) and ``checkpoints/step_NNNNNNN.pt``; only rank 0 writes.
    """

    def __init__(self, config: TrainConfig, distributed: Distributed | None = None, train_dataset=None,
                 val_dataset=None, pretrained: bool = True) -> None:
        self.config = c = config
        self.dist = d = distributed if distributed is not None else setup_distributed(c.run.device)
        load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
        self.threads, self.workers = choose_threads(c.run.threads, c.data.workers, d.local_world_size,
                                                    cuda=d.device.type == "cuda", load=load)
        torch.set_num_threads(self.threads)
        self.out = Path(c.run.out)
        # The data: a seeded global order, micro-batches of it per process.
        micro = c.data.micro_batch_size or c.data.batch_size // d.world_size
        if train_dataset is None:
            train_dataset = build_dataset(c.data, c.data.train_split)
        self._report_stationary(train_dataset, "training")
        self.val_dataset = val_dataset
        self.train_set = TrainingSamples(train_dataset, c.data, c.run.seed, train=True)
        self.sampler = GlobalBatchSampler(len(self.train_set), c.data.batch_size, micro, d.rank, d.world_size,
                                          seed=c.run.seed)
        self.accumulation = self.sampler.accumulation
        # One loader for the whole run (its workers persist; each epoch only re-seeds the sampler).
        self.train_loader = make_loader(self.train_set, EpochIndices(self.sampler), workers=self.workers,
                                        device=d.device)
        # The networks and every learnt loss parameter, in one module.
        torch.manual_seed(c.run.seed)  # the same initial weights in every process
        # model.pretrained initialises a new run; a resumed one takes every weight from its checkpoint
        built = c if pretrained else dataclasses.replace(c, model=dataclasses.replace(c.model, pretrained=None))
        self.objective = SynDistObjective(built).to(d.device)
        torch.manual_seed(c.run.seed + d.rank)  # then a seed per process (nanoGPT's seed offset)
        random.seed(c.run.seed + d.rank)
        np.random.seed(c.run.seed + d.rank)
        if c.run.channels_last:
            self.objective = self.objective.to(memory_format=torch.channels_last)
        self.model = self.objective
        if d.enabled:
            self.model = nn.parallel.DistributedDataParallel(self.objective)
        if c.run.compile:
            self.model = torch.compile(self.model)
        self.optimizer = build_optimizer(c.optim, parameter_groups(self.objective, c.optim))
        self.scaler = torch.amp.GradScaler(d.device.type, enabled=c.run.precision == "fp16")
        self.masking = None
        if c.masking.use_masking and c.model.use_semantic_head:
            self.masking = MovingObjectMasking(epsilon=c.masking.epsilon, start_epoch=c.masking.start_epoch)
        self.step, self.epoch, self.batch_in_epoch, self.skipped = 0, 0, 0, 0
        self.unread: list[dict] = []  # the steps whose numbers are still on the device (read_back)
        self.mask_sums = {"pixels": 0.0, "images": 0.0, "steps": 0}  # the running epoch's μ, summed per step
        self.seconds_before, self._segment_start = 0.0, None  # training time of earlier runs; this run's start
        self.history: list[dict] = []
        self.tensorboard = None
        if c.run.tensorboard and d.is_main:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                raise RuntimeError("run.tensorboard: the tensorboard package is not installed "
                                   "(pip install 'syndist[tensorboard]'), or set run.tensorboard=false") from None
            self.tensorboard = SummaryWriter(str(self.out / "tensorboard"))
        self.panels = TrainingPanels(self.objective) if self.tensorboard is not None else None
        self.val_loader = self.validation_loader()  # before anything is written: a broken split stops here

    def _autocast(self):
        precision = self.config.run.precision
        dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(precision)
        return torch.autocast(self.dist.device.type, dtype=dtype, enabled=dtype is not None)

    def _all_finite(self, loss: torch.Tensor) -> bool:
        """Whether the loss is finite in every process (one tiny all-reduce: a sync point)."""
        flag = torch.isfinite(loss.detach()).float().reshape(1)
        if self.dist.enabled:
            dist.all_reduce(flag, op=dist.ReduceOp.MIN)
        return bool(flag.item())

    def train_step(self, micro_batches: Sequence[Mapping], read: bool = True) -> dict:
        """One update from this process's micro-batches: forward, backward (gradients averaged over
        micro-batches and processes), clipping, the optimiser step at the scheduled learning rate.

        Nothing is read back from the device, so that a GPU never waits for the host: the value checks of
        the functions the step calls are off (``syndist.validation.value_checks``; ``run.debug_checks``
        turns them on) and the loss's terms stay on the device until a step with ``read`` (the loop's log
        steps) or :meth:`read_back` reads them, with those of every step before it, in one go. With
        ``run.debug_checks`` or ``run.nan_policy=skip`` the loss's finiteness is read after each forward pass,
        before its backward.

        Returns:
            ``lr`` and, with ``read``, the loss and its terms averaged over the micro-batches (floats);
            ``{"skipped": 1.0}`` for an update the NaN policy skipped.
        """
        c = self.config
        per_epoch = self.sampler.batches_per_epoch
        lr = learning_rate(c, self.step, per_epoch)
        for group in self.optimizer.param_groups:  # each group's own rate, on the one schedule
            group["lr"] = learning_rate(c, self.step, per_epoch, group.get("base_lr"))
        self.objective.train()
        check = c.run.debug_checks or c.run.nan_policy == "skip"
        terms_of: list[dict[str, torch.Tensor]] = []  # each micro-batch's loss and terms, on the device
        with value_checks(c.run.debug_checks):
            for i, batch in enumerate(micro_batches):
                batch = to_device(batch, self.dist.device, c.run.channels_last)
                # The auto-mask's tie-break noise, seeded by (seed, step, micro-batch of the global batch).
                index = self.dist.rank * self.accumulation + i
                seed = c.run.seed * 1_000_003 + self.step * 1009 + index
                generator = torch.Generator(self.dist.device).manual_seed(seed)
                last = i == len(micro_batches) - 1
                sync = self.model.no_sync() if (self.dist.enabled and not last) else contextlib.nullcontext()
                with sync:
                    with self._autocast():
                        loss, terms = self.model(batch, masking=self.masking, generator=generator)
                    if check and not self._all_finite(loss):
                        return self._non_finite(terms)
                    self.scaler.scale(loss / len(micro_batches)).backward()
                terms_of.append({"loss": loss.detach(), **terms})
            if c.optim.grad_clip_norm is not None:
                self.scaler.unscale_(self.optimizer)
                nn.utils.clip_grad_norm_(self.objective.parameters(), c.optim.grad_clip_norm)
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.optimizer.zero_grad(set_to_none=True)
        self.unread.append({"step": self.step, "lr": lr, "terms": terms_of})
        self.step += 1
        self.skipped = 0
        return self.read_back()[-1] if read else {"lr": lr}

    def fit(self) -> dict:
        """Train until the schedule or the budget ends; checkpoint and evaluate on the way and at the end.

        Raises:
            NonFiniteLossError: a non-finite loss (``run.nan_policy``). TrainingOutOfMemoryError: a step or an
                evaluation ran out of device memory. Either way the newest checkpoint is the last good state.
        """
        try:
            return self._fit()
        finally:
            if self.tensorboard is not None:
                self.tensorboard.flush()

    def _fit(self) -> dict:
        from tqdm import tqdm

        c = self.config
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
            remove_stale_checkpoints(self.out)
            truncate_log(self.out / "log.jsonl", self.step)  # a killed run's steps after its checkpoint: once
            import yaml

            (self.out / "config.yaml").write_text(yaml.safe_dump(config_to_dict(c), sort_keys=False), encoding="utf-8")
        per_epoch = self.sampler.batches_per_epoch
        total = scheduled_steps(c.schedule, per_epoch)
        budget = None if c.schedule.max_minutes is None else 60 * c.schedule.max_minutes
        eval_every = c.run.eval_every or per_epoch
        checkpoint_every = c.run.checkpoint_every or per_epoch
        image_every = c.run.image_every or eval_every
        val_loader = self.val_loader
        start, images, first, shown = time.perf_counter(), 0, self.step, float("nan")
        self._segment_start = start
        bar = tqdm(total=total if budget is None or c.schedule.max_steps is not None else None,
                   initial=self.step, desc="syndist train", unit="step", disable=not self.dist.is_main)
        with bar:
            for micro_batches in self.batches():
                if self.step >= total:
                    break
                if budget is not None and self.seconds() > budget:
                    self._print(f"wall-clock budget of {c.schedule.max_minutes} min reached at step {self.step}")
                    break
                panels = self.panels is not None and (self.step == 0 or (self.step + 1) % image_every == 0)
                if panels:
                    self.panels.arm()
                logged = (self.step + 1) % c.run.log_every == 0 or self.step + 1 == 1
                try:
                    record = self.train_step(micro_batches, read=logged)  # floats on log steps only
                except torch.cuda.OutOfMemoryError as error:
                    raise self._out_of_memory("the training step", self.sampler.micro, error) from error
                if panels:
                    self.panels.write(self.tensorboard, self.step, evaluation_cap(c),
                                      show_mask=self.masking is not None and self.masking.active)
                self.batch_in_epoch += 1
                images += c.data.batch_size
                elapsed = time.perf_counter() - start
                rate, spent = images / elapsed, self.seconds()
                bar.update(1)
                if "loss" in record or "skipped" in record:  # read back: the bar shows the last loss read
                    shown = record.get("loss", float("nan"))
                postfix = {"loss": f"{shown:.4f}", "img_s": f"{rate:.1f}"}
                if budget is not None:  # the time left: the budget's, or the remaining steps' if sooner
                    left = budget - spent
                    if bar.total is not None:
                        left = min(left, (bar.total - self.step) * elapsed / (self.step - first))
                    postfix["eta"] = tqdm.format_interval(max(0.0, left))
                bar.set_postfix(postfix)
                if logged:
                    self._log({"step": self.step, "epoch": self.epoch, "images_per_s": rate,
                               "seconds": spent, **record})
                if self.step % checkpoint_every == 0:
                    self.save()
                if val_loader is not None and self.step % eval_every == 0:
                    self._log({"step": self.step, "eval": self._evaluate(val_loader)})
        self.read_back()  # the steps since the last read (a budget's end)
        if self.masking is not None and self.mask_sums["steps"]:
            self._log_mask_epoch(partial=True)
        self.save()
        result = {"step": self.step, "seconds": self.seconds()}
        if val_loader is not None:
            result["eval"] = self._evaluate(val_loader)
            self._log({"step": self.step, "eval": result["eval"]})
        return result


def train(config: TrainConfig, resume: str | Path | None = None) -> dict:
    """Train with ``config`` (see :class:`Trainer`); ``resume`` a checkpoint path or ``"auto"``.

    Returns:
        ``{"step", "seconds", "eval"}`` on rank 0.
    """
    start = latest_checkpoint(config.run.out) if str(resume) == "auto" else resume
    trainer = Trainer(config, pretrained=start is None)  # a checkpoint replaces the ImageNet weights
    if resume is not None:
        trainer.resume(resume)
    try:
        return trainer.fit()
    finally:
        if trainer.dist.enabled and dist.is_initialized():
            dist.destroy_process_group()


# %% [markdown]
# ## 6 · Evaluation, baselines and prediction
#
# `syndist evaluate` measures a checkpoint with chapter 09's metrics, and with `--baselines SPLIT` also two
# predictions that need no network, on the same pixels: the median training distance everywhere, and the
# median of each image row over the training images (in a street, a pixel's distance depends mostly on its
# height in the image). A model that does not beat the row median has not learnt more than the ground
# plane. On a split without distance ground truth (the public WoodScape release) `syndist evaluate` reports
# mIoU and the photometric term instead, and says which measures it could not give. `syndist predict` writes colourised distance and segmentation PNGs and the raw distance in the
# datasets' 16-bit encoding.
#
# On KITTI (`--layout kitti`) the measures follow monodepth2's protocol (below):
# the reader gives each frame's annotated depth at its own resolution as well, `evaluate_model` upsamples
# the prediction to it, and a frame without annotated depth is skipped and counted rather than stopping the
# run; `--split eigen_benchmark` is the 652-frame test split, and `--protocol resized` measures at the
# network's resolution instead.

# %% [markdown]
# ### KITTI: monodepth2's protocol
#
# The numbers of Table 4 can be set beside other methods' only when they are measured as theirs are, and on
# KITTI that is the protocol of monodepth2 (Godard et al. 2019), on the 652 frames of Eigen et al.'s test
# split that have the improved annotated depth of Uhrig et al. (2017) (`eigen_benchmark`):
#
# - the prediction is **upsampled to the ground truth's own resolution** (1242×375 on most drives), never
#   the ground truth downsampled to the network's: bilinearly, in inverse depth (monodepth2 resizes the
#   network's disparity, then inverts it);
# - only pixels inside **Garg et al.'s crop** count: the rows from $\lfloor 0.40810811\,H \rfloor$ to
#   $\lfloor 0.99189189\,H \rfloor$ (exclusive) and the columns from $\lfloor 0.03594771\,W \rfloor$ to
#   $\lfloor 0.96405229\,W \rfloor$, which remove the sky, where the laser sees nothing, and the image's borders;
# - valid pixels have $10^{-3} < d < 80$ m (strictly), and the prediction, median-scaled first when asked
#   (with the median of an even count taken as the mean of its two middle values), is clamped to
#   $[10^{-3}, 80]$;
# - the seven measures are computed per image and averaged over the images; a frame without annotated depth
#   is skipped and counted.
#
# monodepth2's own script applies the crop and the range to its `eigen` split (the raw laser points as
# truth) and counts every annotated pixel of `eigen_benchmark`; here both apply to either split, and
# `crop=False` drops the crop.

# %%
#| export metrics
PROTOCOLS = ("resized", "monodepth2")
"""How the measures meet the ground truth. ``"resized"``: at the network's resolution, against ground truth
resized to it, valid ``(1e-3, cap]`` (WoodScape, the synthetic world). ``"monodepth2"``: KITTI's protocol,
the prediction upsampled to each ground truth's own resolution, Garg's crop, valid ``(1e-3, cap)``
(:func:`per_image_monodepth2_metrics`)."""
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
"""Garg et al.'s (ECCV 2016) evaluation crop of KITTI as fractions of the ground truth's height (top, bottom)
and width (left, right), each bound truncated to a whole pixel as monodepth2's ``evaluate_depth.py`` does:
rows 153 to 370 and columns 44 to 1196 of a 1242×375 image."""


def garg_crop_mask(height: int, width: int, device: torch.device | str | None = None) -> torch.Tensor:
    """``H×W`` bool: True inside :data:`GARG_CROP`, rows ``⌊0.40810811·H⌋ ≤ v < ⌊0.99189189·H⌋`` and columns
    ``⌊0.03594771·W⌋ ≤ u < ⌊0.96405229·W⌋``."""
    top, bottom, left, right = (int(f * n) for f, n in zip(GARG_CROP, (height, height, width, width)))
    mask = torch.zeros(height, width, dtype=torch.bool, device=device)
    mask[top:bottom, left:right] = True
    return mask


def upsample_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``B×1×h×w`` depth (metres) → ``B×1×H×W`` for ``size = (H, W)``, bilinear in inverse depth:
    ``1 / resize(1 / depth)``.

    The resize is OpenCV's ``INTER_LINEAR`` (pixel centres at half-integers, ``align_corners=False``), which
    monodepth2 applies to the network's disparity before inverting it; a network predicting
    ``D = 1/(a·σ + b)`` has disparity ``a·σ + b``, so this is the same operation. Depth is clamped to at least
    ``1e-3`` m before it is inverted (an epsilon against a zero). Computed in float64.
    """
    check_shape("depth", depth, "B×1×H×W")
    inverse = 1.0 / depth.double().clamp_min(MIN_DISTANCE)
    if tuple(inverse.shape[-2:]) != tuple(size):
        inverse = torch.nn.functional.interpolate(inverse, size=tuple(size), mode="bilinear", align_corners=False)
    return 1.0 / inverse


def _median(x: torch.Tensor) -> torch.Tensor:
    """numpy's median of a 1-D tensor: the mean of the two middle values of an even count (``torch.median``
    would return the lower one)."""
    s = x.sort().values
    return 0.5 * (s[(s.numel() - 1) // 2] + s[s.numel() // 2])


def per_image_monodepth2_metrics(pred: torch.Tensor, gts: Sequence[torch.Tensor | None], max_depth: float = KITTI_CAP,
                                 median_scaling: bool = False, crop: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigen et al.'s seven measures of each image by monodepth2's KITTI protocol (:data:`PROTOCOLS`).

    Each prediction is upsampled to its ground truth's resolution (:func:`upsample_depth`); the valid pixels
    are ``1e-3 < gt < max_depth`` inside Garg's crop (:func:`garg_crop_mask`); the prediction is multiplied by
    ``median(gt) / median(pred)`` over them when asked, then clamped to ``[1e-3, max_depth]``.

    Args:
        pred: ``B×1×h×w`` predicted depth, metres, at the network's resolution.
        gts: ``B`` ground truths at their own resolution, each ``1×Hᵢ×Wᵢ`` metres (0 = no value), or ``None``
            for a frame without annotated depth.
        max_depth: the cap, metres (80 on KITTI).
        median_scaling: per-image median scaling (for a network without a metric scale).
        crop: restrict the measures to Garg's crop. (monodepth2's ``evaluate_depth.py`` applies the crop and
            the range to its ``eigen`` split only, and on ``eigen_benchmark`` counts every pixel with
            ``gt > 0``; here both apply to either split, and ``crop=False`` drops the crop alone.)

    Returns:
        ``(values, counted)``: ``B×7`` float64 measures in :data:`DISTANCE_METRICS` order (NaN for a frame
        without ground truth or without a valid pixel) and ``B`` bool, the frames that had one.

    Example:
        >>> gt = torch.full((1, 375, 1242), 10.0)
        >>> per_image_monodepth2_metrics(torch.full((1, 1, 192, 640), 11.0), [gt])[0][0, 0]  # 10 % too far
        tensor(0.1000, dtype=torch.float64)
    """
    check_shape("pred", pred, "B×1×H×W")
    check_positive("max_depth", max_depth)
    if len(gts) != len(pred):
        raise ValueError(f"gts: expected one ground truth (or None) per prediction, {len(pred)}, got {len(gts)}")
    rows = []
    for b, gt in enumerate(gts):
        if gt is None:
            rows.append(torch.full((7,), float("nan"), dtype=torch.float64))
            continue
        check_shape(f"gts[{b}]", gt, "1×H×W")
        gt = gt[0].double()
        valid = (gt > MIN_DISTANCE) & (gt < max_depth)
        if crop:
            valid &= garg_crop_mask(*gt.shape, device=gt.device)
        d = gt[valid]
        if d.numel() == 0:
            rows.append(torch.full((7,), float("nan"), dtype=torch.float64))
            continue
        p = upsample_depth(pred[b:b + 1], tuple(gt.shape))[0, 0].to(gt.device)[valid]
        if median_scaling:
            p = p * (_median(d) / _median(p))
        rows.append(_measures(p.clamp(MIN_DISTANCE, max_depth), d))
    values = torch.stack(rows) if rows else torch.zeros(0, 7, dtype=torch.float64)
    return values, ~values[:, 0].isnan()


# %% [markdown]
# Over a dataset the measures are summed image by image and divided once at the end, in every process of a
# distributed run alike: the accumulators below keep the sums (and, for mIoU, the confusion matrix), add
# them across the processes, and give the means. `DistanceAccumulator` measures by either protocol.

# %%
#| hide
# chapter 09's measures, which the accumulators sum (in the package they are in the same module)
from syndist.metrics import DISTANCE_METRICS, IoU, confusion_matrix, iou_from_confusion, per_image_distance_metrics

# %%
#| export metrics
def _all_reduce(tensor: torch.Tensor) -> torch.Tensor:
    """Sum a CPU tensor over the processes of a ``torch.distributed`` run (itself when there is none)."""
    if not (dist.is_available() and dist.is_initialized()):
        return tensor
    moved = tensor.to("cuda" if dist.get_backend() == "nccl" else "cpu")
    dist.all_reduce(moved)
    return moved.cpu()


class DistanceAccumulator:
    """Sums per-image distance measures over a dataset; :meth:`compute` gives their means.

    Args:
        max_distance, median_scaling: as for :func:`distance_metrics`.
        protocol: one of :data:`PROTOCOLS`. With ``"resized"``, :meth:`update` takes ``gt`` as ``B×1×H×W`` at
            the prediction's resolution (:func:`per_image_distance_metrics`); with ``"monodepth2"``, a sequence
            of ``B`` full-resolution ground truths, ``1×Hᵢ×Wᵢ`` or ``None`` for a frame without one
            (:func:`per_image_monodepth2_metrics`), and :meth:`compute` also counts those frames.
    """

    def __init__(self, max_distance: float, median_scaling: bool = False, protocol: str = "resized") -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol: expected one of {', '.join(map(repr, PROTOCOLS))}, got {protocol!r}")
        self.max_distance, self.median_scaling, self.protocol = max_distance, median_scaling, protocol
        self.sums = torch.zeros(7, dtype=torch.float64)
        self.images = 0
        self.skipped = 0  # frames without ground truth ("monodepth2" protocol)

    def update(self, pred: torch.Tensor, gt: torch.Tensor | Sequence[torch.Tensor | None],
               mask: torch.Tensor | None = None) -> None:
        if self.protocol == "monodepth2":
            if mask is not None:
                raise ValueError("mask: the 'monodepth2' protocol measures every valid pixel inside the crop; "
                                 "expected None")
            gts = [None if g is None else g.detach().cpu() for g in gt]
            values, counted = per_image_monodepth2_metrics(pred.detach().cpu(), gts, self.max_distance,
                                                           self.median_scaling)
            self.skipped += sum(g is None for g in gts)
        else:
            values, counted = per_image_distance_metrics(pred.detach().cpu(), gt.detach().cpu(), self.max_distance,
                                                         None if mask is None else mask.cpu(), self.median_scaling)
        self.sums += values[counted].sum(dim=0)
        self.images += int(counted.sum())

    def compute(self) -> dict[str, float]:
        """The means over every image seen (in every process of a distributed run); with the ``"monodepth2"``
        protocol also ``skipped``, the frames that had no ground truth."""
        counts = torch.tensor([float(self.images), float(self.skipped)], dtype=torch.float64)
        total = _all_reduce(torch.cat([self.sums, counts]))
        images = int(total[7])
        mean = total[:7] / images if images else torch.full((7,), float("nan"))
        out = {name: float(v) for name, v in zip(DISTANCE_METRICS, mean)}
        out["images"] = images
        if self.protocol == "monodepth2":
            out["skipped"] = int(total[8])
        return out


class ConfusionAccumulator:
    """Sums the confusion matrix over a dataset; :meth:`compute` gives the :class:`IoU`."""

    def __init__(self, num_classes: int, ignore_index: int | None = None) -> None:
        self.num_classes, self.ignore_index = num_classes, ignore_index
        self.confusion = torch.zeros(num_classes, num_classes, dtype=torch.int64)

    def update(self, pred: torch.Tensor, gt: torch.Tensor) -> None:
        self.confusion += confusion_matrix(pred.detach(), gt.detach(), self.num_classes, self.ignore_index)

    def compute(self) -> IoU:
        return iou_from_confusion(_all_reduce(self.confusion.clone()))


# %% [markdown]
# On a 1242×375 ground truth, Garg's crop is the box that monodepth2's training script hard-codes for its
# validation (rows 153 to 370, columns 44 to 1196):

# %%
from syndist.metrics import garg_crop_mask

box = garg_crop_mask(375, 1242)
crop_rows, crop_columns = box.any(1).nonzero()[:, 0], box.any(0).nonzero()[:, 0]
check((int(crop_rows[0]), int(crop_rows[-1]), int(crop_columns[0]), int(crop_columns[-1])) == (153, 370, 44, 1196),
      "Garg's crop of 1242×375: rows 153–370, columns 44–1196")
print(f"{box.float().mean():.1%} of the pixels are inside the crop")

# %%
#| export checkpoint
def load_model(checkpoint: str | Path, device: str | torch.device = "cpu") -> tuple[SynDistNet, TrainConfig]:
    """The trained ``SynDistNet`` of a checkpoint (in eval mode), and the run's configuration.

    The network is built without its ImageNet initialisation: ``model.pretrained`` in the configuration
    records what the run started from, and the checkpoint's own weights replace it, so the file it names is
    never read again, and need not exist where the checkpoint is loaded.

    Raises:
        CheckpointError: naming the file: what :func:`load_checkpoint` rejects, a checkpoint without its
            configuration or its weights, or weights that do not fit its configuration (the missing and
            unexpected keys and the tensors of another shape).
    """
    state = load_checkpoint(checkpoint)
    kept = {"config": "the run's configuration", "objective": "the network's weights"}
    missing = [f"{key!r} ({what})" for key, what in kept.items() if not isinstance(state.get(key), Mapping)]
    if missing:
        raise CheckpointError(f"{checkpoint}: no {' and no '.join(missing)}; not a checkpoint written by syndist "
                              "train")
    try:
        config = config_from_dict(TrainConfig, state["config"])
    except ConfigError as error:
        raise CheckpointError(f"{checkpoint}: its configuration does not load: {error}") from None
    model = SynDistNet(dataclasses.replace(config.model, pretrained=None))
    prefix = "network."
    weights = {k[len(prefix):]: v for k, v in state["objective"].items() if k.startswith(prefix)}
    mismatch = weights_mismatch(model, weights)
    if mismatch:
        raise CheckpointError(f"{checkpoint}: the weights do not fit the checkpoint's configuration: {mismatch}")
    model.load_state_dict(weights)
    return model.to(device).eval(), config


def trained_objective(checkpoint: str | Path, device: str | torch.device = "cpu") -> SynDistObjective | None:
    """The whole training objective of a checkpoint (network, pose network, learnt loss parameters), built
    without its ImageNet initialisation like :func:`load_model`, in eval mode; ``None`` for a checkpoint
    whose weights are the distance network's alone."""
    state = load_checkpoint(checkpoint)
    config = config_from_dict(TrainConfig, state["config"])
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, pretrained=None))
    objective = SynDistObjective(config)
    if weights_mismatch(objective, state["objective"]):
        return None
    objective.load_state_dict(state["objective"])
    return objective.to(device).eval()


# %% [markdown]
# Evaluating a checkpoint, and the baselines any network must beat.

# %%
#| export evaluation
def median_baselines(dataset, max_distance: float) -> dict[str, torch.Tensor]:
    """Two predictions that need no network, fitted on ``dataset``'s ground truth (valid pixels ≤ the cap):

    - ``"constant"``: the median training distance, everywhere;
    - ``"row_median"``: the median of each image row over the training images: a ground-plane prior,
      since in a street the distance of a pixel depends mostly on its height in the image.

    Returns:
        ``{name: 1×1×H×W}`` maps, metres.
    """
    values = []
    for i in range(len(dataset)):
        gt = dataset[i].get("distance_gt")
        if gt is None:
            raise ValueError("dataset: expected samples with distance_gt to fit the baselines")
        values.append(gt[0])
    stack = torch.stack(values)  # N×H×W
    valid = (stack > 1e-3) & (stack <= max_distance)
    constant = stack[valid].median()
    H, W = stack.shape[-2:]
    rows = torch.stack([stack[:, r][valid[:, r]].median() if valid[:, r].any() else constant for r in range(H)])
    return {"constant": torch.full((1, 1, H, W), float(constant)),
            "row_median": rows.view(1, 1, H, 1).expand(1, 1, H, W).contiguous()}


def format_table(rows: Mapping[str, Mapping[str, float]]) -> str:
    """A metrics table in the paper's column order, one row per method."""
    columns = ["abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "miou", "moving_abs_rel", "photometric"]
    columns = [c for c in columns if any(c in r for r in rows.values())]
    width = max(len(name) for name in rows) + 2
    lines = [" " * width + "".join(f"{c:>15s}" for c in columns)]
    for name, r in rows.items():
        lines.append(f"{name:<{width}s}" + "".join(f"{r[c]:15.4f}" if c in r else " " * 15 for c in columns))
    return "\n".join(lines)


def evaluate_checkpoint(checkpoint: str | Path, data: str | Path | None = None, layout: str = "synthetic",
                        split: str | None = "val", baselines_split: str | None = None, batch_size: int = 4,
                        max_distance: float | None = None, device: str = "cpu",
                        baselines_data: str | Path | None = None,
                        cameras: Sequence[str] | None = None, median_scaling: bool | None = None,
                        protocol: str | None = None, depth_root: str | Path | None = None) -> dict[str, dict]:
    """Evaluate a checkpoint on a dataset (and, with ``baselines_split``, the two median baselines fitted on
    that split of the same folder, on the same pixels).

    Args:
        checkpoint: a checkpoint file. data: the dataset folder (``None`` with ``layout="synthetic"``: the
            run's on-the-fly validation worlds). layout: ``"woodscape"``, ``"kitti"`` or ``"synthetic"`` (a
            `syndist generate` folder in the WoodScape layout, or on the fly). split: a split name, or
            ``None`` for every sample of the folder.
        max_distance: the cap (default: the run's, 40 m fisheye and 80 m KITTI).
        baselines_data: the folder whose ``baselines_split`` fits the baselines (default: ``data``).
        cameras: evaluate (and fit the baselines on) these cameras only (default: the run's), e.g. ``("RV",)``
            to see one camera of a rig that an average over all of them would hide.
        median_scaling: scale every method's prediction per image by ``median_scale`` (for a network
            trained without a metric scale); ``None``: on where the folder's ``import.json`` (written by
            `syndist import`) says ``"metric_scale": false``, off otherwise.
        protocol: ``"monodepth2"`` or ``"resized"`` (:func:`evaluate_model`); ``None``: ``"monodepth2"`` for
            ``layout="kitti"`` (its reader gives each frame's full-resolution ground truth), ``"resized"``
            otherwise. A KITTI split is read frame by frame (no neighbours): ``split="eigen_benchmark"``.
        depth_root: KITTI: where ``data_depth_annotated.zip`` was unpacked (default: ``data``'s
            ``data_depth_annotated/``, or ``data`` itself; ``KittiRawDataset``).

    Every sample of the split is evaluated, pairs recorded standing still included (``data.min_speed_kmh``
    leaves them out of training only). Where the split has no distance ground truth (the public WoodScape
    release), the model's metrics are mIoU and the training objective's ``photometric`` term on the split
    (:func:`photometric_validation`, for a checkpoint that holds the whole objective), with
    ``images_without_distance_gt``; :func:`evaluation_notes` says what could not be measured.

    Returns:
        ``{method: metrics}``: ``"model"`` and, with baselines, ``"constant"`` and ``"row_median"``.
    """
    model, config = load_model(checkpoint, device)
    source = {"synthetic": "synthetic", "woodscape": "woodscape", "kitti": "kitti"}[layout]
    data_config = dataclasses.replace(config.data, source=source, root=None if data is None else str(data),
                                      min_speed_kmh=0.0)
    if cameras is not None:
        data_config = dataclasses.replace(data_config, cameras=tuple(cameras))
    if source == "kitti":
        data_config = dataclasses.replace(data_config, depth_root=None if depth_root is None else str(depth_root))
    cap = max_distance if max_distance is not None else evaluation_cap(dataclasses.replace(config, data=data_config))
    dataset = build_dataset(data_config, split if split is not None else None, neighbours=source != "kitti")
    loader = make_loader(dataset, batch_size=batch_size)
    median_scaling = use_median_scaling(data, median_scaling)
    results = {"model": evaluate_model(model, loader, cap, device, median_scaling=median_scaling, protocol=protocol)}
    if results["model"].get("images_without_distance_gt") and config.model.use_distance_head:
        objective = trained_objective(checkpoint, device)
        if objective is not None:
            results["model"].update(photometric_validation(objective, loader, device, config.run.seed))
    if baselines_split is not None:
        fit_config = data_config if baselines_data is None else \
            dataclasses.replace(data_config, root=str(baselines_data))
        fit_dataset = build_dataset(fit_config, baselines_split, neighbours=source != "kitti")
        results.update(evaluate_baselines(fit_dataset, loader, cap, device, median_scaling, protocol))
    return results


def evaluation_notes(results: Mapping[str, Mapping[str, float]]) -> list[str]:
    """What an evaluation could not measure, one sentence per method: the images without distance ground
    truth, and which measures stand in for the distance ones."""
    notes = []
    for method, metrics in results.items():
        missing = int(metrics.get("images_without_distance_gt", 0))
        if not missing:
            continue
        images = int(metrics.get("images", missing))
        if "abs_rel" in metrics:
            notes.append(f"{method}: {missing} of {images} images have no distance ground truth (distance_gt); "
                         "the distance measures are those of the others")
            continue
        measured = [name for name, present in (("mIoU", "miou" in metrics),
                                               ("the photometric loss", "photometric" in metrics)) if present]
        notes.append(f"{method}: none of the {images} images has distance ground truth (distance_gt; the public "
                     "WoodScape release has none): no distance measure (Abs Rel, RMSE, δ)"
                     + (f"; measured: {' and '.join(measured)}" if measured else ""))
    return notes


def use_median_scaling(data: str | Path | None, requested: bool | None = None) -> bool:
    """``requested`` when given; otherwise whether ``data`` is a recording without a metric scale
    (:func:`recording_has_metric_scale`), the one case a network's distances must be median-scaled."""
    if requested is not None:
        return requested
    return data is not None and not recording_has_metric_scale(data)


def recording_has_metric_scale(root: str | Path) -> bool:
    """``False`` where ``root/import.json`` (`syndist import`) says the recording had no speed, else ``True``."""
    path = Path(root) / "import.json"
    if not path.is_file():
        return True
    try:
        return bool(json.loads(path.read_text(encoding="utf-8")).get("metric_scale", True))
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not valid JSON ({error})") from None


def evaluate_baselines(fit_dataset, loader, max_distance: float, device: str = "cpu",
                       median_scaling: bool = False, protocol: str | None = None) -> dict[str, dict]:
    """The two ``median_baselines`` fitted on ``fit_dataset``, each evaluated over ``loader`` like a model
    (``protocol`` as for :func:`evaluate_model`: on KITTI the maps are upsampled to each frame's ground truth).

    Returns:
        ``{"constant": metrics, "row_median": metrics}`` (``evaluate_model``'s measures).
    """
    fitted = median_baselines(fit_dataset, max_distance)
    return {name: evaluate_model(None, loader, max_distance, device, median_scaling=median_scaling, protocol=protocol,
                                 predict=lambda b, p=prediction: p.to(b["image"].device).expand(
                                     len(b["image"]), -1, -1, -1))
            for name, prediction in fitted.items()}


# %% [markdown]
# Prediction: distance and segmentation maps of image files, as `syndist predict` writes them.

# %%
#| export predict
"""Prediction with a trained checkpoint (appendices F and I): images, folders and recordings, to the
distance and segmentation files that ``syndist predict`` writes.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from syndist.checkpoint import load_model
from syndist.woodscape import CLASS_COLOURS


def colourise(values: np.ndarray, cmap: str = "magma_r", vmin: float = 0.0, vmax: float = 40.0) -> np.ndarray:
    """``H×W`` numbers → ``H×W×3`` uint8 RGB through a matplotlib colour map."""
    import matplotlib

    normalised = np.clip((values - vmin) / (vmax - vmin), 0, 1)
    return (matplotlib.colormaps[cmap](normalised)[..., :3] * 255).astype(np.uint8)


SEMANTIC_COLOURS = CLASS_COLOURS
"""RGB colours of WoodScape's ten classes (void, road, lanemarks, curb, person, rider, vehicles, bicycle,
motorcycle, traffic sign): ``syndist.woodscape.CLASS_COLOURS`` (chapter 02's table), the same array."""


def _input_crop(name: str, config, width: int, height: int):
    """The crop (left, top, width, height) that ``predict_images`` applies to an image called ``name``, or
    None: the run's, ``syndist.data.image_crop`` of its ``data.crop`` and ``data.source``."""
    from syndist.data import image_crop

    return image_crop(name, width, height, config.data.crop, config.data.source)


def network_input(rgb: np.ndarray, name: str, config) -> torch.Tensor:
    """H×W×3 uint8 RGB → the network's 1×3×h×w input, cropped and resized as ``predict_images`` does."""
    from syndist.data import image_tensor

    box = _input_crop(name, config, rgb.shape[1], rgb.shape[0])
    if box is not None:
        left, top, width, height = box
        rgb = rgb[top:top + height, left:left + width]
    rgb = cv2.resize(rgb, (config.data.width, config.data.height), interpolation=cv2.INTER_AREA)
    return image_tensor(np.ascontiguousarray(rgb)).unsqueeze(0)


def prediction_images(result: dict, max_distance: float) -> dict[str, np.ndarray]:
    """The pictures of one prediction, as ``predict_images`` writes them: ``distance`` (H×W×3 RGB, 0 to
    ``max_distance`` m), ``distance_raw`` (H×W uint16, metres × 256) and ``semantic`` (H×W×3 RGB)."""
    from syndist.writers import encode_range

    pictures = {}
    if "distance" in result:
        distance = result["distance"][0].cpu()
        pictures["distance"] = colourise(distance[0].numpy(), vmax=max_distance)
        pictures["distance_raw"] = encode_range(distance)
    if "semantic" in result:
        pictures["semantic"] = SEMANTIC_COLOURS[result["semantic"][0].argmax(0).cpu().numpy()]
    return pictures


@torch.no_grad()
def predict_images(checkpoint: str | Path, inputs: Sequence[str | Path], out: str | Path, device: str = "cpu",
                   max_distance: float = 40.0) -> list[Path]:
    """Distance and segmentation of image files with a trained checkpoint.

    Each image is resized to the run's network size, after the run's ego-vehicle crop when its name ends
    in a camera (``00012_FV.png``; the box of its frame id, see ``syndist.data.sample_crop``) and the run
    cropped; for ``NAME.png`` (or a JPEG, ``NAME.jpg``) the outputs are
    ``NAME_distance.png`` (colourised, 0 to ``max_distance`` m), ``NAME_semantic.png`` (colours of
    :data:`SEMANTIC_COLOURS`) and ``NAME_distance_raw.png`` (uint16, metres × 256, the datasets' encoding).

    Returns:
        The files written.
    """
    from syndist.data import read_image

    model, config = load_model(checkpoint, device)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in map(Path, inputs):
        rgb = read_image(path, cv2.IMREAD_COLOR)  # a PNG, or a JPEG (KITTI's monodepth2 copies)
        result = model(network_input(rgb, path.stem, config).to(device))
        for suffix, image in prediction_images(result, max_distance).items():
            target = out / f"{path.stem}_{suffix}.png"
            cv2.imwrite(str(target), image[..., ::-1] if image.ndim == 3 else image)
            written.append(target)
    return written


# %% [markdown]
# ## 7 · Checks
#
# The order of the micro-batches: one process accumulating four micro-batches of 2, against two processes
# with two each. The figure shows which sample each micro-batch of the first two updates holds.

# %%
from syndist.pipeline import GlobalBatchSampler
from syndist.train import choose_threads
from syndist.config import config_to_dict
from syndist.config import config_from_dict, load_config

one = list(GlobalBatchSampler(24, batch_size=8, micro_batch_size=2, seed=1))
two = [list(GlobalBatchSampler(24, 8, 2, rank=r, world_size=2, seed=1)) for r in range(2)]
for update in range(3):
    check(one[4 * update:4 * update + 2] == two[0][2 * update:2 * update + 2]
          and one[4 * update + 2:4 * update + 4] == two[1][2 * update:2 * update + 2],
          f"update {update}: process 0 gets the first half of the global batch, process 1 the second")

# %%
#| echo: false
fig, axes = plt.subplots(1, 2, figsize=(9, 2.4))
for ax, (title, rows) in zip(axes, [("one process, 4 micro-batches per update", one[:8]),
                                   ("two processes, 2 micro-batches each", two[0][:4] + two[1][:4])]):
    ax.imshow(np.array(rows).T, cmap="tab20", aspect="auto")
    for (j, i), value in np.ndenumerate(np.array(rows).T):
        ax.text(i, j, str(value), ha="center", va="center", fontsize=8)
    ax.set(title=title, xlabel="micro-batch", yticks=[])
plt.tight_layout()
plt.show()

# %% [markdown]
# A configuration survives the trip to YAML/JSON and back, and the thread choice never oversubscribes:

# %%
import os
from unittest import mock

config = load_config(None, ["optim.lr=3e-4", "data.cameras=[FV, RV]", "model.decoder_channels=[8, 16, 32, 64, 128]"])
check(config_from_dict(TrainConfig, json.loads(json.dumps(config_to_dict(config)))) == config,
      "TrainConfig → JSON → TrainConfig is the identity")
with mock.patch.dict(os.environ):  # the automatic choice: an OMP_NUM_THREADS set outside is an override
    os.environ.pop("OMP_NUM_THREADS", None)
    for cores in (2, 4, 16):
        for processes in (1, 2):
            threads, workers = choose_threads(None, None, processes, cores=cores, load=0.0)
            check((threads + workers) * processes <= cores,
                  f"{cores} cores, {processes} process(es): {threads} threads + {workers} workers each")
print(choose_threads(None, None, 1, cores=2, load=1.5), "on two cores with another program busy")

# %% [markdown]
# What TensorBoard shows of a step: one step of a small SynDistNet on two seeded synthetic frames, with
# masking active from the first step and the ground-truth labels warped (the ablation
# `masking.ground_truth_labels`, so that $\mu$ is meaningful before the network has learnt anything), read
# back from the run's event file as TensorBoard reads it. Every pixel that frame $t$'s ground truth labels
# dynamic must be removed by $\mu$. After one step the distance is still the 8 m it starts at and the
# semantics are noise: over a run, these panels are where one watches them take shape.

# %%
import io

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from syndist.masking import DYNAMIC_CLASSES
from syndist.train import Trainer

scratch = tempfile.TemporaryDirectory(prefix="syndist_f_")  # removed when the kernel stops
run = Path(scratch.name) / "run"
small = load_config(None, ["data.width=128", "data.height=64", "data.batch_size=2", "data.cameras=[FV]",
                           "data.synthetic_pairs=2", "data.synthetic_val_pairs=1", "data.workers=0",
                           "model.use_attention=false", "init_distance=8", "masking.start_epoch=0",
                           "masking.ground_truth_labels=true", "schedule.max_steps=1", "run.device=cpu",
                           "run.threads=1", "run.tensorboard=true", f"run.out={run}"])
trainer = Trainer(small)
trainer.masking.threshold = 2.0  # as if the epoch before had ended: every image with dynamic pixels is selected
trainer.fit()
events = EventAccumulator(str(run / "tensorboard"), size_guidance={"images": 0})
events.Reload()
panels = {tag: plt.imread(io.BytesIO(events.Images(tag)[0].encoded_image_string))
          for tag in events.Tags()["images"]}
check(set(panels) == {"images/input", "images/distance", "images/semantic", "images/dynamic_mask"},
      "four panels: input, distance, semantics, μ")
first = next(iter(GlobalBatchSampler(2, 2, 2, seed=small.run.seed)))  # the step's micro-batch
dynamic = np.concatenate([np.isin(trainer.train_set.dataset[i]["semantic"].numpy(), DYNAMIC_CLASSES)
                          for i in first], axis=1)
check(dynamic.any() and (panels["images/dynamic_mask"][..., 0][dynamic] == 0).all(),
      f"μ removes all {dynamic.sum()} pixels of dynamic objects in frame t")

# %%
#| echo: false
fig, axes = plt.subplots(4, 1, figsize=(7, 7.2))
for ax, (tag, image) in zip(axes, panels.items()):
    ax.imshow(image)
    ax.set(title=tag, xticks=[], yticks=[])
plt.tight_layout()
plt.show()

# %% [markdown]
# What one update reads back to the host, counted by replacing torch's reading methods (`Tensor.item`,
# `tolist`, `__bool__`, `__float__`, `__int__`) with counting ones: one step of a small network that is not
# a log step, then the same step with `run.debug_checks=true`.

# %%
import sys
from collections import Counter

import syndist

PACKAGE = Path(syndist.__file__).resolve().parent


def host_reads(function, *args, **kwargs) -> Counter:
    """Call ``function(*args, **kwargs)`` and count the reads of tensor values by their caller: syndist's
    code or torch's."""
    counts = Counter()
    names = ("item", "tolist", "__bool__", "__float__", "__int__")
    originals = {name: getattr(torch.Tensor, name) for name in names}

    def counting(original):
        def read(tensor, *args):
            caller = Path(sys._getframe(1).f_code.co_filename).resolve()
            counts["syndist" if caller.is_relative_to(PACKAGE) else "torch"] += 1
            return original(tensor, *args)
        return read

    try:
        for name, original in originals.items():
            setattr(torch.Tensor, name, counting(original))
        function(*args, **kwargs)
    finally:
        for name, original in originals.items():
            setattr(torch.Tensor, name, original)
    return counts


reads = {}
for debug in (False, True):
    tiny = load_config(None, ["data.width=64", "data.height=32", "data.batch_size=2", "data.cameras=[FV]",
                              "data.synthetic_pairs=4", "data.synthetic_val_pairs=1", "data.workers=0",
                              "model.use_attention=false", "model.use_semantic_head=false",
                              "model.use_semantic_guidance=false", "masking.use_masking=false",
                              "init_distance=2", "run.device=cpu", "run.threads=1", "run.log_every=10",
                              f"run.debug_checks={str(debug).lower()}", f"run.out={Path(scratch.name) / 'reads'}"])
    stepper = Trainer(tiny)
    updates = stepper.batches()
    stepper.train_step(next(updates))  # step 1, a log step: its numbers are read
    reads[debug] = host_reads(stepper.train_step, next(updates), read=False)  # step 2: not a log step
print(f"one step: {reads[False]['syndist']} reads by syndist, {reads[False]['torch']} by torch's optimiser "
      f"(its CPU step counters); with run.debug_checks: {reads[True]['syndist']} by syndist")
check(reads[False]["syndist"] == 0, "a step that is not a log step reads nothing back")
check(reads[True]["syndist"] > 0, "run.debug_checks reads the checks' values back")

# %% [markdown]
# ## 8 · Names that moved
#
# As the package grew, some of its functions moved into modules of their own (the OpenCV lens fit out of
# `syndist.camera`, the renderer out of `syndist.scenes`, …). Code written against the old place keeps
# working for one release: the old module answers the old name through a module-level `__getattr__`
# ([PEP 562](https://peps.python.org/pep-0562/)) that imports it from its new module and issues a
# `DeprecationWarning` saying where it went. Python calls that function only for a name the module does
# not define, so nothing costs anything until an old name is used.

# %%
#| export moved
"""Old names of syndist that moved to another module, still answered for one release with a warning."""

from __future__ import annotations

import importlib
import warnings
from collections.abc import Callable, Mapping


def moved_names(module: str, names: Mapping[str, str]) -> Callable[[str], object]:
    """A module-level ``__getattr__`` (PEP 562) for names of ``module`` that now live elsewhere.

    Args:
        module: the old module's name, e.g. ``"syndist.camera"``.
        names: ``{old name: new module}``; the name is the same in the new module.

    Returns:
        A function to bind as ``__getattr__`` in the old module: it returns the object from its new
        module with a ``DeprecationWarning`` naming both places, and raises ``AttributeError`` for any
        other name, as a module without it would.
    """
    def __getattr__(name: str) -> object:
        target = names.get(name)
        if target is None:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        warnings.warn(f"{module}.{name} has moved to {target}.{name}; the old name is kept for one release",
                      DeprecationWarning, stacklevel=2)
        return getattr(importlib.import_module(target), name)
    return __getattr__


# %%
import types
import warnings as _warnings

old = types.ModuleType("old_place")
old.__getattr__ = moved_names("old_place", {"sqrt": "math"})
with _warnings.catch_warnings(record=True) as caught:
    _warnings.simplefilter("always")
    root = old.sqrt(16.0)
check(root == 4.0 and caught and "moved to math.sqrt" in str(caught[0].message),
      "an old name answers, with a warning naming its new place")
try:
    old.cosine
    check(False, "an unknown name raises AttributeError")
except AttributeError as error:
    check("has no attribute 'cosine'" in str(error), "an unknown name raises AttributeError")

# %% [markdown]
# The training module held, in earlier versions, the configuration, the objective, the data pipeline,
# the checkpoints, the evaluation and the prediction, and answered for the names it imported from elsewhere;
# each now lives in its own module, and `syndist.train` keeps the schedule, the processes and the `Trainer`.
# The old names still answer there, with a warning naming the new place:

# %%
#| export train
from syndist.moved import moved_names  # noqa: E402 (the old names answer last)

__getattr__ = moved_names("syndist.train", {
    **dict.fromkeys(("CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "CheckpointError", "load_model",
                     "trained_objective"), "syndist.checkpoint"),
    **dict.fromkeys(("ConfigError", "DataConfig", "FRAME_KEYS", "MTLConfig", "RunConfig", "apply_overrides",
                     "config_from_dict", "load_config"), "syndist.config"),
    **dict.fromkeys(("evaluate_baselines", "evaluate_checkpoint", "evaluation_notes", "format_table",
                     "median_baselines", "median_scale", "recording_has_metric_scale", "use_median_scaling"),
                    "syndist.evaluation"),
    **dict.fromkeys(("invert_pose", "pose_from_axis_angle", "view_synthesis"), "syndist.geometry"),
    **dict.fromkeys(("LossConfig", "PhotometricLoss", "distance_consistency_loss", "multiscale_smoothness_loss",
                     "rescale_translation", "total_loss", "velocity_loss"), "syndist.losses"),
    **dict.fromkeys(("MaskingConfig", "dynamic_mask", "moving_iou", "moving_object_mask", "segmentation_labels",
                     "warp_labels"), "syndist.masking"),
    **dict.fromkeys(("ConfusionAccumulator", "DistanceAccumulator", "FISHEYE_CAP", "KITTI_CAP", "MIN_DISTANCE"),
                    "syndist.metrics"),
    **dict.fromkeys(("range_from_sigmoid",), "syndist.models.decoders"),
    **dict.fromkeys(("PoseNet",), "syndist.models.pose"),
    **dict.fromkeys(("SynDistNet", "SynDistNetConfig", "shared_initialisation"), "syndist.models.syndistnet"),
    **dict.fromkeys(("FixedWeighting", "UncertaintyWeighting", "semantic_loss"), "syndist.mtl"),
    **dict.fromkeys(("camera_pose_from_vehicle", "init_output_distance", "planar_vehicle_motion"),
                    "syndist.objective"),
    **dict.fromkeys(("BatchCollator", "SyntheticPairs", "color_jitter", "loader_options", "synthetic_camera",
                     "worker_init"), "syndist.pipeline"),
    **dict.fromkeys(("predict_images",), "syndist.predict"),
    **dict.fromkeys(("check_shape", "weights_mismatch"), "syndist.validation"),
    **dict.fromkeys(("CLASS_COLOURS",), "syndist.woodscape"),
})


# %% [markdown]
# ## Summary
#
# - Configuration: YAML/JSON plus `--set`, each value checked against its field's type, errors naming the key.
# - Threads plus DataLoader workers never exceed the free cores; `run.threads`, `data.workers` or
#   `OMP_NUM_THREADS` override the choice.
# - A seeded global order cut into micro-batches: the update does not depend on the number of processes.
# - Complete, atomic checkpoints read with `weights_only=True`; 2 steps + save + resume + 2 steps equals 4.
# - A non-finite loss stops the run naming the step, the last checkpoint being the last good state.
# - A training step reads nothing back from the device but on log steps; `run.debug_checks` turns the value
#   checks back on. One DataLoader per run, its workers persistent, its batches pinned for a GPU.
# - Running out of GPU memory stops it too, naming the step, the micro-batch size and what to change.
# - Validation measures what the data allows: distance where there is ground truth, and always mIoU and the
#   objective's photometric term, the only distance signal the public WoodScape release offers.
# - ImageNet weights (`model.pretrained`) initialise a run; its checkpoints never need the file again.
# - TensorBoard (`run.tensorboard=true`): the logged numbers, and panels of input, distance, semantics
#   and $\mu$ taken from the step itself every `run.image_every` steps.
#
# References: A. Karpathy, *nanoGPT* (`train.py`: DDP and gradient accumulation); PyTorch documentation,
# *DistributedDataParallel*, *torch.load(weights_only=True)*; Godard et al., *Digging into self-supervised
# monocular depth estimation*, ICCV 2019 (evaluation per image).
