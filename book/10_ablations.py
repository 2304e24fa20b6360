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
# # 10 · The paper's ablations, re-run
#
# The paper's claims are its tables. Table 2 starts from FisheyeDistanceNet and adds one contribution at
# a time: the robust loss (RL), the dynamic-object mask (Mask), the self-attention encoder (Self-Attn)
# and the semantically guided decoder (SEM); RMSE falls from 2.723 m to 1.714 m. Table 1 sets the
# multi-task network against single-task ones, and Table 3 the adaptive robust loss against fixed shapes
# α ∈ {0, 1, 2}. They were measured on WoodScape, whose distance ground truth is not public, so no reader
# can check them.
#
# This chapter makes them checkable. It builds
#
# 1. a **benchmark** with exact ground truth: one command renders train, validation and test drives of the
#    synthetic world (four cameras, straight drives, turns, and drives behind a car at the ego speed);
# 2. the **rows** of the three tables as configurations: each row is a handful of switches of chapter 09's
#    `TrainConfig`, never a copy of the code;
# 3. `syndist ablate`, which trains every row under one budget and several seeds, evaluates each on the
#    test drives beside the two baselines of `make demo`, resumes when interrupted, and writes
#    `results.json`, a CSV and Markdown tables;
#
# and reads the results of a run on a laptop CPU that is committed with the book.
#
# It exports `syndist.ablation`, with appendix J, which holds the machinery that writes the tables and runs
# the rows.

# %%
#| hide
import json
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.grading import check, compare
from syndist.literate import find_root

torch.manual_seed(0)
ROOT = find_root()
RESULTS = ROOT / "results" / "ablation"

# %% [markdown]
# ## 1 · A benchmark with exact ground truth
#
# The benchmark is a folder in WoodScape's layout (appendix B) rendered by `syndist generate` from fixed
# seeds, with its own train, validation and test drives: each drive is its own world, so no street of a
# test drive was ever seen in training. Each drive turns at its first crossing with probability a quarter
# (the pose network must learn rotation too), or drives behind a car that keeps the ego speed with
# probability a fifth: the case of chapter 07, where the photometric loss is best explained by an infinite
# distance and only the mask helps. The kind is drawn from the drive's seed, so the same seed is the same
# kind of drive in any run.
#
# Two presets: `laptop` (the drives rendered at 256×192, trained at 128×64) and `gpu` (rendered at
# 1280×966, WoodScape's size, trained at the paper's 512×256). A pinhole variant in KITTI's layout is the
# same command with `--layout kitti`.

# %%
#| default_exp ablation
#| export
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from syndist.writers import GenerateConfig, generate_dataset

BENCHMARK_PRESETS: dict[str, dict] = {
    "laptop": dict(sequences=40, val_sequences=2, test_sequences=8, frames=6, width=256, height=192,
                   supersample=1),
    "gpu": dict(sequences=240, val_sequences=10, test_sequences=30, frames=10, width=1280, height=966,
                supersample=2),
}
"""Sizes of the benchmark: drives (train = the rest), samples per drive and camera, rendered image size."""

KITTI_PRESETS: dict[str, dict] = {
    "laptop": dict(width=416, height=128), "gpu": dict(width=1242, height=375),
}
"""Rendered sizes of the pinhole (KITTI-layout) variant."""


def benchmark_config(out: str | Path, preset: str = "laptop", layout: str = "woodscape") -> GenerateConfig:
    """The ``GenerateConfig`` of the ablation benchmark: fixed seed 0, each drive in a turn with probability
    1/4 or behind a car at the ego speed with probability 1/5, moving agents, four cameras (or KITTI's one
    pinhole camera).

    Args:
        out: the folder to write. preset: ``"laptop"`` or ``"gpu"`` (``BENCHMARK_PRESETS``).
        layout: ``"woodscape"`` (fisheye) or ``"kitti"`` (pinhole).
    """
    if preset not in BENCHMARK_PRESETS:
        raise ValueError(f"preset: expected one of {', '.join(BENCHMARK_PRESETS)}, got {preset!r}")
    if layout not in ("woodscape", "kitti"):
        raise ValueError(f"layout: expected 'woodscape' or 'kitti', got {layout!r}")
    sizes = dict(BENCHMARK_PRESETS[preset])
    if layout == "kitti":
        sizes.update(KITTI_PRESETS[preset])
    return GenerateConfig(out=Path(out), layout=layout, seed=0, turn_share=0.25, lead_share=0.2,
                          moving_objects=True, **sizes)


def generate_benchmark(out: str | Path, preset: str = "laptop", layout: str = "woodscape") -> Path:
    """Render the benchmark into ``out`` (the same bytes on every run); returns ``out``."""
    return generate_dataset(benchmark_config(out, preset, layout))


# %%
#| hide
from syndist.ablation import benchmark_config, generate_benchmark  # noqa: E402
from syndist.writers import drive_kind  # noqa: E402

laptop = benchmark_config("data/benchmark")
kinds = [drive_kind(laptop, s) for s in range(laptop.sequences)]
print({k: kinds.count(k) for k in ("straight", "turn", "lead")}, "drives of", laptop.sequences)

# %% [markdown]
# The kinds of the 40 laptop drives are printed above. The check below renders a miniature benchmark
# twice and compares the bytes, then checks what each kind of drive promises, on the rendered ground truth
# itself: a turning drive's frames rotate, and a lead car at the ego speed keeps its pixels from frame
# to frame.

# %%
#| hide
import dataclasses  # noqa: E402
import filecmp  # noqa: E402

import cv2  # noqa: E402

from syndist.writers import generate_dataset  # noqa: E402


def _tiny(out, sequences: int = 6, frames: int = 2):
    """A miniature benchmark: the front camera at 128×96, one val and one test drive."""
    config = dataclasses.replace(benchmark_config(out), sequences=sequences, val_sequences=1, test_sequences=1,
                                 frames=frames, width=128, height=96, cameras=("FV",))
    return generate_dataset(config), config


with tempfile.TemporaryDirectory() as tmp:
    a, tiny = _tiny(Path(tmp) / "a")
    b, _ = _tiny(Path(tmp) / "b")
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    same = all(filecmp.cmp(a / f, b / f, shallow=False) for f in files)
    kinds_tiny = json.loads((a / "synthetic.json").read_text())["drives"]
    rotations, kept = {}, {}
    for s, kind in enumerate(kinds_tiny):
        stem = f"{s * tiny.frames + 1:05d}_FV"
        T = np.array(json.loads((a / "pose_gt" / f"{stem}.json").read_text())["T_prev_from_current"])
        rotations.setdefault(kind, []).append(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1))))
        if kind == "lead":
            m0 = cv2.imread(str(a / "motion_annotations/gtLabels" / f"{s * tiny.frames:05d}_FV.png"), -1) > 0
            m1 = cv2.imread(str(a / "motion_annotations/gtLabels" / f"{stem}.png"), -1) > 0
            kept[s] = (m0 & m1).sum() / max((m0 | m1).sum(), 1)
print(len(files), "files, identical on the second run:", same, "| kinds:", kinds_tiny)
print({s: round(float(v), 3) for s, v in kept.items()}, "share of the lead car's pixels kept from frame to frame")
print({k: np.round(v, 2).tolist() for k, v in rotations.items()}, "degrees between frames")
check(same, "the benchmark must be the same bytes on every run")
check(min(rotations.get("turn", [0])) > 1.0 and max(rotations.get("straight", [0]) + rotations.get("lead", [0])) < 0.2,
      "turning drives rotate by more than a degree a frame, straight ones by almost nothing")
check(len(kept) > 0 and min(kept.values()) > 0.9, "a car at the ego speed stays where it is in the image")

# %% [markdown]
# ## 2 · Rows are configurations
#
# Each row of the paper's tables is a name, the network of chapter 06's `ablation_configs()` and a few
# switches of the training configuration: the robust loss (`loss.robust`: `l1`, `fixed` at a given α,
# or `adaptive`), the mask (`masking.use_masking`) and the scales (the network's `num_scales`). The
# paper's own figures travel with each row, so every table can show them beside ours.
#
# The FisheyeDistanceNet row is chapter 06's distance-only network with four output scales and the L1 loss,
# without the deformable convolutions that FisheyeDistanceNet uses and SynDistNet drops (supplementary
# Sec. 2): the paper's figures for that row come from a network that has them, ours from one that does not.

# %%
#| export
MODEL_SWITCHES = ("use_attention", "use_semantic_head", "use_semantic_guidance", "use_distance_head", "num_scales")
"""The fields of ``SynDistNetConfig`` that a row sets (the rest, e.g. the depth, come from the base)."""

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


@dataclass(frozen=True)
class AblationRow:
    """One row of the paper's ablation tables.

    Attributes:
        label: the row's name in a table. network: a key of ``ablation_configs()`` (chapter 06).
        settings: dotted ``TrainConfig`` keys and values (``{"loss.robust": "l1"}``) set on top of the base.
        tables: the tables it belongs to: ``"contributions"`` (paper Table 2), ``"mtl"`` (Table 1),
            ``"robust"`` (Table 3). paper: the paper's figures for it (RMSE in metres, mIoU in %, …).
    """

    label: str
    network: str
    settings: Mapping[str, object] = field(default_factory=dict)
    tables: tuple[str, ...] = ()
    paper: Mapping[str, float] = field(default_factory=dict)


def _paper(abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, **extra) -> dict[str, float]:
    return dict(abs_rel=abs_rel, sq_rel=sq_rel, rmse=rmse, rmse_log=rmse_log, a1=a1, a2=a2, a3=a3, **extra)


_NO_MASK = {"masking.use_masking": False}
_MASK = {"masking.use_masking": True}
ABLATION_ROWS: dict[str, AblationRow] = {
    "fisheyedistancenet": AblationRow(
        "FisheyeDistanceNet (L1, 4 scales)", "fisheyedistancenet", {"loss.robust": "l1", **_NO_MASK},
        ("contributions", "robust", "scales"), _paper(0.152, 0.768, 2.723, 0.210, 0.812, 0.954, 0.974)),
    "rl": AblationRow(
        "+ RL (distance only)", "distance_only", {"loss.robust": "adaptive", **_NO_MASK},
        ("contributions", "mtl", "robust", "scales"), _paper(0.142, 0.537, 2.316, 0.179, 0.878, 0.971, 0.985)),
    "rl_mask": AblationRow(
        "+ RL + Mask", "distance_with_semantic_head", {"loss.robust": "adaptive", **_MASK},
        ("contributions",), _paper(0.133, 0.491, 2.264, 0.168, 0.868, 0.976, 0.988)),
    "rl_attn_mask": AblationRow(
        "+ RL + Self-Attn + Mask (MTL baseline)", "mtl_baseline", {"loss.robust": "adaptive", **_MASK},
        ("contributions", "mtl"), _paper(0.121, 0.429, 2.128, 0.155, 0.875, 0.980, 0.990, miou=78.3)),
    "rl_attn_sem": AblationRow(
        "+ RL + Self-Attn + SEM, no Mask", "syndistnet", {"loss.robust": "adaptive", **_NO_MASK},
        ("contributions",), _paper(0.105, 0.396, 1.976, 0.143, 0.878, 0.982, 0.992)),
    "syndistnet": AblationRow(
        "SynDistNet (all)", "syndistnet", {"loss.robust": "adaptive", **_MASK},
        ("contributions", "mtl"), _paper(0.076, 0.368, 1.714, 0.127, 0.891, 0.988, 0.994, miou=81.5)),
    "segmentation_only": AblationRow(
        "Segmentation only", "segmentation_only", _NO_MASK, ("mtl",), {"miou": 76.8}),
    "alpha_0": AblationRow(
        "fixed α = 0", "distance_only", {"loss.robust": "fixed", "loss.alpha": 0.0, **_NO_MASK},
        ("robust",), _paper(0.151, 0.638, 2.601, 0.205, 0.822, 0.962, 0.981)),
    "alpha_1": AblationRow(
        "fixed α = 1", "distance_only", {"loss.robust": "fixed", "loss.alpha": 1.0, **_NO_MASK},
        ("robust",), _paper(0.148, 0.642, 2.615, 0.203, 0.824, 0.960, 0.978)),
    "alpha_2": AblationRow(
        "fixed α = 2", "distance_only", {"loss.robust": "fixed", "loss.alpha": 2.0, **_NO_MASK},
        ("robust",), _paper(0.154, 0.631, 2.532, 0.198, 0.832, 0.965, 0.981)),
    "l1_one_scale": AblationRow(
        "L1, one scale", "distance_only", {"loss.robust": "l1", **_NO_MASK}, ("scales",)),
    "rl_four_scales": AblationRow(
        "RL, four scales", "fisheyedistancenet", {"loss.robust": "adaptive", **_NO_MASK}, ("scales",)),
}
"""The rows of the paper's Tables 1–3 (ResNet-18, WoodScape, 512×256, 40 m cap), by name. Table 1's
"distance only" is Table 2's "+ RL" and Table 3's adaptive row; Table 1's MTL baseline is Table 2's
"+ RL + Self-Attn + Mask" (their RMSEs are the same figures in the paper). Two rows of the course's own,
``l1_one_scale`` and ``rl_four_scales``, cross the loss with the number of scales: the "+ RL" step of Table 2
changes both."""

TABLES = {"contributions": "Table 2: one contribution at a time", "mtl": "Table 1: multi-task learning",
          "robust": "Table 3: the robust loss's shape",
          "scales": "Beyond the paper: the loss and the number of scales, crossed"}

TABLE_REFERENCES: dict[str, dict[str, str]] = {
    "contributions": {"rmse": "previous"},
    "mtl": {"rmse": "rl", "miou": "segmentation_only"},
    "robust": {"rmse": "rl"},
    "scales": {"rmse": "fisheyedistancenet"},
}
"""What each table's relative changes are measured against, per metric: ``"previous"`` (the row above, so
each row of Table 2 shows what its one added contribution changed, the paper's incremental reading) or a
row's name: Table 1's single-task baselines (distance only for RMSE, segmentation only for mIoU), Table 3's
adaptive α (the paper's best row, which each fixed α is set against), the crossed rows' first row."""


# %% [markdown]
# A row becomes a configuration by taking the base (the laptop or the GPU file), the network switches of
# its row of `ablation_configs()`, its settings and a seed. Contradictions are caught before any
# training starts: a mask needs predicted semantics, and semantic guidance needs a semantic head (the
# network's configuration already refuses that one). On the pinhole variant (`data.source = kitti`) a row
# with a semantic head is refused too, since the KITTI layout has no semantic labels to train it on, and
# the network must predict depth (`model.range_kind = depth`), as chapter 01's pinhole rays expect.

# %%
#| export
class AblationError(ValueError):
    """A row that cannot be built or run; the message names the row."""


def row_config(base, name: str, row: AblationRow, seed: int, out: str | Path):
    """The ``TrainConfig`` of ``row`` (named ``name``) with ``seed``, writing to the run folder ``out``.

    Args:
        base: the base ``TrainConfig`` (everything the rows share: data, budget, optimiser).
        name: the row's name (for messages). row: the ``AblationRow``. seed: ``run.seed``.
        out: the run folder.

    Raises:
        AblationError: an unknown network, a setting that is not a configuration key, or switches that
            contradict each other.
    """
    from syndist.config import ConfigError, TrainConfig, apply_overrides, config_from_dict, config_to_dict
    from syndist.models.syndistnet import ablation_configs

    networks = ablation_configs()
    if row.network not in networks:
        raise AblationError(f"row {name!r}: network {row.network!r} is not one of {', '.join(networks)}")
    data = config_to_dict(base)
    for key in MODEL_SWITCHES:
        data["model"][key] = getattr(networks[row.network], key)
    settings = [f"{k}={json.dumps(v)}" for k, v in row.settings.items()]
    settings += [f"run.seed={seed}", f"run.out={json.dumps(str(out))}"]
    try:
        config = config_from_dict(TrainConfig, apply_overrides(data, settings))
    except (ConfigError, ValueError) as error:
        raise AblationError(f"row {name!r}: {error}") from error
    if config.masking.use_masking and not (config.model.use_semantic_head and config.model.use_distance_head):
        raise AblationError(f"row {name!r}: masking.use_masking needs a network with a semantic and a distance "
                            f"head (network {row.network!r} has use_semantic_head={config.model.use_semantic_head}, "
                            f"use_distance_head={config.model.use_distance_head})")
    if config.data.source == "kitti":
        if config.model.use_semantic_head or config.masking.use_masking:
            distance_only = [n for n, r in ABLATION_ROWS.items() if not networks[r.network].use_semantic_head
                             and not r.settings.get("masking.use_masking")]
            raise AblationError(f"row {name!r}: network {row.network!r} has a semantic head (and the mask needs "
                                f"one), but data.source = 'kitti' has no semantic labels: the KITTI layout "
                                f"writes none, nor motion labels. On KITTI, run the distance-only rows: "
                                f"{', '.join(distance_only)}")
        if config.model.range_kind != "depth":
            raise AblationError(f"row {name!r}: model.range_kind: a pinhole network predicts depth; expected "
                                f"'depth' with data.source = 'kitti', got {config.model.range_kind!r}")
    return config


def select_rows(names: Sequence[str] | None, rows: Mapping[str, AblationRow] | None = None) -> dict[str, AblationRow]:
    """The rows named (all of ``rows``, default ``ABLATION_ROWS``, when ``names`` is None or empty)."""
    rows = ABLATION_ROWS if rows is None else rows
    if not names:
        return dict(rows)
    unknown = [n for n in names if n not in rows]
    if unknown:
        raise AblationError(f"rows: {', '.join(map(repr, unknown))} not known; expected some of {', '.join(rows)}")
    return {n: rows[n] for n in names}


# %%
#| hide
from syndist.ablation import ABLATION_ROWS, AblationError, row_config, select_rows  # noqa: E402
from syndist.config import TrainConfig, load_config

base = load_config(ROOT / "configs" / "ablation_laptop.yaml")
for name, row in ABLATION_ROWS.items():
    c = row_config(base, name, row, seed=0, out="runs/x")
    print(f"{name:20s} attention={c.model.use_attention!s:5} semantic={c.model.use_semantic_head!s:5} "
          f"guidance={c.model.use_semantic_guidance!s:5} distance={c.model.use_distance_head!s:5} "
          f"scales={c.model.num_scales} robust={c.loss.robust:8s} mask={c.masking.use_masking}")
wrong = dataclasses.replace(ABLATION_ROWS["rl"], settings={"masking.use_masking": True})
try:
    row_config(base, "rl_with_mask", wrong, 0, "runs/x")
    refused = False
except AblationError as error:
    refused = True
    print("refused:", error)
check(refused, "a mask without a semantic head must be refused before training")

# %% [markdown]
# ## 3 · `syndist ablate`
#
# `run_ablation` trains each (row, seed) in its own run folder `OUT/runs/ROW/seed_K` with chapter 09's
# trainer, evaluates the last checkpoint on the test drives, and writes `metrics.json` there. A run
# folder with `metrics.json` is done and skipped; one with checkpoints is resumed exactly where it
# stopped (appendix F): a killed ablation continues. After each run the tables are rewritten from what is
# on disk, so they are never ahead of the runs. The two baselines (a constant, the median training
# distance, and a per-row median, a ground-plane prior) are fitted once on the training drives and
# evaluated on the same pixels. Appendix J holds the rest of the machinery (the tables written from the
# runs, the runner with its parallel jobs and the commands and commits it records, the panels) and runs a
# miniature ablation live, interrupting and resuming it.

# %%
#| export
def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def run_folder(out: str | Path, name: str, seed: int) -> Path:
    """The run folder of row ``name`` and ``seed`` in the ablation folder ``out``."""
    return Path(out) / "runs" / name / f"seed_{seed}"


def lead_split(root: str | Path, split: str = "test") -> str | None:
    """The name of a split file holding the samples of ``split`` from drives behind a car at the ego speed
    (``ROOT/{split}_lead.txt``, written from the benchmark's ``synthetic.json`` if missing), or ``None``
    when the folder has no such drive or no ``synthetic.json``."""
    root = Path(root)
    summary_path = root / "synthetic.json"
    if not summary_path.is_file() or not (root / f"{split}.txt").is_file():
        return None
    summary = json.loads(summary_path.read_text(encoding="utf-8"))
    frames = summary.get("config", {}).get("frames", 1)
    lead = {d for d in summary.get("splits", {}).get(split, []) if summary["drives"][d] == "lead"}
    names = [line.strip() for line in (root / f"{split}.txt").read_text(encoding="utf-8").splitlines()]
    chosen = [n for n in names if n and int(n.split("_")[0]) // frames in lead]
    if not chosen:
        return None
    path = root / f"{split}_lead.txt"
    if not path.is_file():
        path.write_text("".join(n + "\n" for n in chosen), encoding="utf-8")
    return path.stem


def evaluate_run(checkpoint: str | Path, config, split: str = "test", lead: bool = True) -> dict:
    """Metrics of a checkpoint on ``split`` of the run's dataset: distance measures (40 m cap fisheye, 80 m
    pinhole), Abs Rel on moving-object pixels and mIoU, as ``syndist evaluate`` computes them; with ``lead``,
    under ``"lead"`` the same on the split's drives behind a car at the ego speed (:func:`lead_split`),
    where the dynamic-object mask should matter most, when the dataset has such drives."""
    from syndist.evaluation import evaluate_checkpoint

    layout = "kitti" if config.data.source == "kitti" else "synthetic"
    metrics = evaluate_checkpoint(checkpoint, data=config.data.root, layout=layout, split=split)["model"]
    lead_name = lead_split(config.data.root, split) if lead and config.data.root is not None else None
    if lead_name is not None:
        metrics["lead"] = evaluate_run(checkpoint, config, lead_name, lead=False)
    return metrics


def fit_baselines(config, split: str = "test") -> dict[str, dict]:
    """The constant and per-row-median baselines, fitted on the training split, evaluated on ``split``."""
    from syndist.evaluation import evaluate_baselines, evaluation_cap
    from syndist.pipeline import build_dataset, make_loader

    loader = make_loader(build_dataset(config.data, split), batch_size=4)
    return evaluate_baselines(build_dataset(config.data, config.data.train_split), loader, evaluation_cap(config))


def run_one(base, name: str, row: AblationRow, seed: int, out: str | Path, split: str = "test") -> dict:
    """Train (or resume, or skip) one row and seed, evaluate it (:func:`evaluate_run`, with the lead-car
    drives), write its ``metrics.json``; returns it."""
    from syndist.checkpoint import latest_checkpoint
    from syndist.train import train

    run = run_folder(out, name, seed)
    done = run / "metrics.json"
    if done.is_file():
        return json.loads(done.read_text(encoding="utf-8"))
    config = row_config(base, name, row, seed, run)
    resume = "auto" if latest_checkpoint(run) is not None else None
    summary = train(config, resume=resume)
    metrics = evaluate_run(latest_checkpoint(run), config, split)
    metrics.update(step=int(summary["step"]), seconds=float(summary["seconds"]))
    _write_json(done, metrics)
    return metrics


# %% [markdown]
# ### Deciding a contribution against seed noise
#
# Two rows trained with the same seed see the same samples in the same order and start from the same
# weights wherever their networks agree (appendix J's `shared_initialisation`), so most of what differs
# between two seeds of one row is shared by the other row's run of that seed. A contribution is therefore
# measured *paired*: the change $d_k = m_k(\text{row}) - m_k(\text{reference})$ of a metric in each seed $k$,
# and its mean with a 95 % interval from Student's $t$ with $n - 1$ degrees of freedom,
#
# $$ \bar d \pm t_{0.975,\,n-1}\, \frac{s_d}{\sqrt n}, \qquad s_d^2 = \frac{1}{n-1}\sum_k (d_k - \bar d)^2 . $$
#
# A step is *decided* when its RMSE interval either excludes zero (it confirms the paper's direction or
# refutes it) or is narrower than ±3 % of the row's RMSE (the change, whatever its sign, is negligible).
# Otherwise it is undecided, and the width says how many seeds would decide it: the half-width shrinks
# like $1/\sqrt n$. Each step switches one thing; two of the paper's own steps switch two (its "+ RL" row
# also drops three output scales, its "+ Mask" row also adds the semantic head the mask needs), and the
# crossed rows split them. The quantile of $t$ is computed here by integrating its density, since the
# course needs no statistics package for it.

# %%
#| export
@dataclass(frozen=True)
class AblationStep:
    """One paired comparison: ``row`` against ``reference``, which differ by what ``label`` names."""

    label: str
    reference: str
    row: str
    table: str


ABLATION_STEPS: dict[str, AblationStep] = {
    "scales": AblationStep("one output scale instead of four (L1)", "fisheyedistancenet", "l1_one_scale",
                           "contributions"),
    "robust_loss": AblationStep("the adaptive robust loss instead of L1 (one scale)", "l1_one_scale", "rl",
                                "contributions"),
    "paper_rl": AblationStep("the paper's '+ RL' step: the robust loss and one scale", "fisheyedistancenet", "rl",
                             "contributions"),
    "head_and_mask": AblationStep("a semantic head and the mask ('+ Mask')", "rl", "rl_mask", "contributions"),
    "attention": AblationStep("self-attention ('+ Self-Attn')", "rl_mask", "rl_attn_mask", "contributions"),
    "guidance": AblationStep("semantic guidance, with the mask ('+ SEM')", "rl_attn_mask", "syndistnet",
                             "contributions"),
    "mask": AblationStep("the mask, on the full network", "rl_attn_sem", "syndistnet", "contributions"),
    "alpha_0": AblationStep("the adaptive α instead of α = 0", "alpha_0", "rl", "robust"),
    "alpha_1": AblationStep("the adaptive α instead of α = 1", "alpha_1", "rl", "robust"),
    "alpha_2": AblationStep("the adaptive α instead of α = 2", "alpha_2", "rl", "robust"),
    "mtl_baseline": AblationStep("the MTL baseline instead of distance only", "rl", "rl_attn_mask", "mtl"),
    "mtl_syndistnet": AblationStep("SynDistNet instead of distance only", "rl", "syndistnet", "mtl"),
}
"""The comparisons chapter 10 decides, by name: Table 2's steps (each one switch, and the paper's "+ RL" as
it is), Table 3's fixed α against the adaptive one, Table 1's multi-task networks against distance only."""

STEP_METRICS = ("rmse", "abs_rel", "moving_abs_rel")
NEGLIGIBLE = 0.03
"""A step whose RMSE interval is narrower than ±3 % of the row's RMSE is decided as negligible."""


def t_quantile(p: float, df: int) -> float:
    """The ``p``-quantile (``p`` in (0.5, 1)) of Student's t with ``df`` degrees of freedom, by integrating
    its density ``Γ((ν+1)/2) / (√(νπ) Γ(ν/2)) · (1 + x²/ν)^(−(ν+1)/2)`` (trapezoids on a fine grid, in the
    variable ``x = tan u`` so that the heavy tail of ``ν = 1`` is covered) and interpolating."""
    if not 0.5 < p < 1 or df < 1:
        raise ValueError(f"t_quantile: expected 0.5 < p < 1 and df ≥ 1, got p = {p}, df = {df}")
    u = np.linspace(0.0, np.pi / 2 * (1 - 1e-9), 400_001)
    x = np.tan(u)
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    density = np.exp(log_c - (df + 1) / 2 * np.log1p(x * x / df)) / np.cos(u) ** 2  # dx = du / cos² u
    cdf = 0.5 + np.concatenate([[0.0], np.cumsum((density[1:] + density[:-1]) / 2 * np.diff(u))])
    return float(np.interp(p, cdf, x))


def paired_change(runs: Mapping, reference: str, row: str, key: str) -> dict | None:
    """The paired change of ``key`` from ``reference`` to ``row`` over the seeds both have finished.

    Returns:
        ``{"mean", "half_width", "low", "high", "n", "per_seed": {seed: d}}`` (the 95 % interval; its
        half-width is infinite with one seed), or ``None`` without a common seed.
    """
    seeds = sorted(set(runs.get(reference, {})) & set(runs.get(row, {})), key=int)
    d = {s: runs[row][s][key] - runs[reference][s][key] for s in seeds
         if key in runs[row][s] and key in runs[reference][s]}
    if not d:
        return None
    values = np.array(list(d.values()), dtype=np.float64)
    n, mean = values.size, float(values.mean())
    half = t_quantile(0.975, n - 1) * float(values.std(ddof=1)) / math.sqrt(n) if n > 1 else math.inf
    return {"mean": mean, "half_width": half, "low": mean - half, "high": mean + half, "n": n, "per_seed": d}


def decide(change: Mapping | None, row_rmse: float, paper_change: float | None) -> dict:
    """The verdict on a step's RMSE change (:func:`paired_change`).

    ``"confirms"`` or ``"refutes"`` the paper's direction (``paper_change``, the paper's own RMSE change, when
    it measured the step; otherwise ``"better"`` or ``"worse"``) when the interval excludes zero;
    ``"negligible"`` when it includes zero but is narrower than ±3 % of the row's RMSE; else
    ``"undecided"``, with ``seeds_needed``: how many paired seeds would decide it if the mean and the spread
    of the per-seed differences stayed as measured, the interval then narrower than ±3 % of the row's RMSE
    or than the mean change (and so excluding zero); ``None`` beyond a thousand.
    """
    if change is None:
        return {"verdict": "not run"}
    target = NEGLIGIBLE * row_rmse
    if change["low"] > 0 or change["high"] < 0:
        better = change["mean"] < 0
        if paper_change is None or paper_change == 0:
            return {"verdict": "better" if better else "worse"}
        return {"verdict": "confirms" if better == (paper_change < 0) else "refutes"}
    if change["half_width"] <= target:
        return {"verdict": "negligible"}
    n = change["n"]
    if n < 2:
        return {"verdict": "undecided", "seeds_needed": None, "target": target}
    spread = change["half_width"] * math.sqrt(n) / t_quantile(0.975, n - 1)  # the differences' std
    goal = max(target, abs(change["mean"]))
    needed = next((m for m in range(n + 1, 1001) if t_quantile(0.975, m - 1) * spread / math.sqrt(m) <= goal), None)
    return {"verdict": "undecided", "seeds_needed": needed, "target": target}


def step_results(runs: Mapping, rows: Mapping[str, AblationRow] | None = None,
                 steps: Mapping[str, AblationStep] | None = None) -> dict:
    """Every step's paired changes (:data:`STEP_METRICS`, and mIoU for Table 1) and its RMSE verdict."""
    rows = ABLATION_ROWS if rows is None else rows
    steps = ABLATION_STEPS if steps is None else steps
    out = {}
    for name, step in steps.items():
        changes = {key: paired_change(runs, step.reference, step.row, key) for key in (*STEP_METRICS, "miou")}
        changes = {k: v for k, v in changes.items() if v is not None}
        paper = [rows[n].paper.get("rmse") if n in rows else None for n in (step.reference, step.row)]
        paper_change = None if None in paper else paper[1] - paper[0]
        seeds = runs.get(step.row, {})
        row_rmse = float(np.mean([m["rmse"] for m in seeds.values() if "rmse" in m])) if seeds else math.nan
        out[name] = {"label": step.label, "reference": step.reference, "row": step.row, "table": step.table,
                     "changes": changes, "paper_rmse_change": paper_change,
                     **decide(changes.get("rmse"), row_rmse, paper_change)}
    return out


# %% [markdown]
# What learnt, and whether the mask acted, is read from each run's `log.jsonl`: the σ of each task at the
# end and the σ* that the final losses imply (chapter 08's `optimal_sigma`, on the mean of the last tenth
# of the logged losses), the final α and c, and per epoch the shares of pixels and of images the mask
# removed.

# %%
#| export
def run_dynamics(run: str | Path) -> dict:
    """What a run's log says about its learnt loss parameters and its mask (empty without a log).

    Returns:
        ``{"sigma": {task: final σ}, "sigma_optimum": {task: σ*}, "alpha", "scale", "mask_epochs": [...],
        "mask_pixels", "mask_images" (means over the epochs the mask was active), "trajectory": {"step",
        "sigma_distance", "sigma_semantic", "alpha"}}``, the keys a run has.
    """
    from syndist.mtl import FORMS, optimal_sigma

    run = Path(run)
    path = run / "log.jsonl"
    if not path.is_file():
        return {}
    records = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    steps = [r for r in records if "loss" in r]
    out: dict = {}
    if steps:
        tail = steps[-max(1, len(steps) // 10):]
        last = steps[-1]
        sigmas = {k.removeprefix("sigma_"): v for k, v in last.items() if k.startswith("sigma_")}
        if sigmas:
            import yaml

            config = yaml.safe_load((run / "config.yaml").read_text()) if (run / "config.yaml").is_file() else {}
            form = (config.get("mtl") or {}).get("form", "paper")
            out["sigma"] = sigmas
            if form in FORMS:
                out["sigma_optimum"] = {t: float(optimal_sigma(float(np.mean([r[t] for r in tail])), form))
                                        for t in sigmas if all(t in r for r in tail)}
        for key in ("alpha", "scale"):
            if key in last:
                out[key] = last[key]
        trajectory = {"step": [r["step"] for r in steps]}
        for key in ("sigma_distance", "sigma_semantic", "alpha"):
            if key in last:
                trajectory[key] = [r.get(key) for r in steps]
        out["trajectory"] = trajectory
    epochs = [dict(r["mask"], epoch=r["epoch"]) for r in records if "mask" in r]
    if epochs:
        active = [e for e in epochs if e["active"]]
        out["mask_epochs"] = epochs
        out["mask_pixels"] = float(np.mean([e["pixels"] for e in active])) if active else 0.0
        out["mask_images"] = float(np.mean([e["images"] for e in active])) if active else 0.0
    return out


# %% [markdown]
# ## 4 · The tables, measured
#
# The ablation's command (README) trains the rows of the three tables, Table 2's six with the crossed row "L1,
# one scale" and Table 3's three fixed shapes and Table 1's segmentation-only network, on the laptop benchmark
# from `configs/ablation_laptop.yaml`, paired by seed, and evaluates each run on the benchmark's test images
# (40 m cap, no median scaling). The rows that decide the most run first (SynDistNet, the distance-only
# network with the robust loss, SynDistNet without the mask, the fixed α = 1), then the rest. `syndist ablate`
# writes each run's small outputs (`metrics.json`, `config.yaml`, `log.jsonl`) into
# `results/ablation/runs/ROW/seed_K/` as it finishes, and its checkpoints beside them (ignored by git), so an
# interrupted ablation resumes from a fresh clone with the command it printed: the runs already there are
# skipped. The cell below reads `results/ablation/results.json`, prints the commands and commits that made it
# and which runs have finished, checks that the summary is what the runs say, and shows the tables beside the
# paper's changes.
#
# What every row shares is the course's own, not the paper's: it is what lets a 128×64 network learn in
# 900 updates on two CPU cores, and chapter 09 measures each piece. The output starts at 2 m
# (`init_distance`) instead of about 50 m; Adam at $3\cdot10^{-4}$ replaces Ranger at $10^{-4}$, whose
# warm-up would last the whole budget; the pose network reads the car's motion (`pose_frame: vehicle`) on a
# flat road (`pose_prior: planar`), a prior the synthetic world's flat, no-slip drives suit exactly and
# real roads only approximately; the resolution is 128×64 and the budget 900 updates, five epochs of the
# benchmark's 720 training samples, instead of 17 epochs at 512×256; σ and α learn at their own rates
# (chapter 08). What the rows switch is the paper's: the robust loss, the mask, self-attention, semantic
# guidance, the multi-task networks, and the number of output scales.
#
# The committed ablation of an earlier version of this chapter (400 updates, four cameras, the pose's six
# numbers free) could tell none of this: in seed 0 every distance-only row with one scale diverged, the
# rear and side cameras' translations settling in wrong directions with the length fixed to speed × time,
# as chapter 09 found for `make demo`. The planar prior removes that failure.

# %%
#| hide
from IPython.display import Markdown, display  # noqa: E402

from syndist.ablation import ABLATION_STEPS, COLUMN_NAMES, LOWER_IS_BETTER, markdown_tables, paired_change  # noqa: E402

results = json.loads((RESULTS / "results.json").read_text())
runs, summary = results["runs"], results["summary"]
for call in results["meta"]["invocations"]:
    print("command:", call["command"], "\n  at commit", call["commit"])
seeds = {name: sorted(runs[name], key=int) for name in runs}
print("finished runs:", {name: s for name, s in seeds.items()})
used = results["meta"]["invocations"][0]["base"]
steps, batch = used["schedule"]["max_steps"], used["data"]["batch_size"]
train_samples = (laptop.sequences - laptop.val_sequences - laptop.test_sequences) * laptop.frames * len(laptop.cameras)
test_images = laptop.test_sequences * laptop.frames * len(laptop.cameras)
print(f"{steps} updates of batch {batch} at {used['data']['width']}×{used['data']['height']}: "
      f"{steps * batch / train_samples:.2f} epochs of the {train_samples} training samples; "
      f"{test_images} test images ({laptop.test_sequences} drives × {laptop.frames} frames × {len(laptop.cameras)} cameras)")
check(all({k: v for k, v in c["base"][section].items() if k in used[section]} == used[section]
          for c in results["meta"]["invocations"] for section in ("data", "schedule", "optim", "loss")),
      "every invocation trained on the same data, schedule, optimiser and loss settings")
check(used["pose_prior"] == "planar" and used["optim"]["weighting_lr"] == used["optim"]["robust_lr"] == 0.01,
      "the base reads the pose on a flat road, and σ and α learn at 1e-2")
check(all(m["step"] == steps for r in runs.values() for m in r.values()), "every run trained the same updates")
check(results["baselines"]["constant"]["images"] == test_images, "the test images are the benchmark's test split")
check(all(m.get("images") == test_images for r in runs.values() for m in r.values()),
      "every row and the baselines are evaluated on the same test images")
minutes = [m["seconds"] / 60 for r in runs.values() for m in r.values()]
print(f"training time of a run: {min(minutes):.1f} to {max(minutes):.1f} min, median {np.median(minutes):.1f} min "
      "(two runs at once, one thread each, on a two-core CPU)")
for name, per_seed in runs.items():  # the summary again, from the per-seed figures
    for key in ("rmse", "abs_rel", "miou"):
        values = [m[key] for m in per_seed.values() if key in m]
        if values:
            compare(f"{name} {key} mean", summary[name][key]["mean"], float(np.mean(values)), atol=1e-12, rtol=1e-12)
display(Markdown(markdown_tables(results, columns=("abs_rel", "rmse", "rmse_log", "a1", "moving_abs_rel", "miou"))))

# %%
#| echo: false
def _bars(ax, names, key, title, scale=1.0):
    means = [summary[n][key]["mean"] * scale if key in summary.get(n, {}) else np.nan for n in names]
    stds = [summary[n][key]["std"] * scale if key in summary.get(n, {}) else 0 for n in names]
    y = np.arange(len(names))
    ax.barh(y, means, xerr=stds, color="tab:blue", alpha=0.8, capsize=3)
    for b, style in (("constant", ":"), ("row_median", "--")):
        if key in results["baselines"].get(b, {}):
            ax.axvline(results["baselines"][b][key] * scale, color="k", ls=style, lw=1, label=b.replace("_", " "))
    ax.set_yticks(y, [ABLATION_ROWS[n].label for n in names], fontsize=8)
    ax.invert_yaxis()
    ax.set_title(title, fontsize=9)


shown_rows = [n for n in ABLATION_ROWS if n in summary and "rmse" in summary[n]]
fig, axes = plt.subplots(1, 3, figsize=(13, 0.35 * len(shown_rows) + 1.6))
_bars(axes[0], shown_rows, "rmse", "RMSE (m), mean ± std over seeds")
axes[0].legend(fontsize=7, loc="lower right")
_bars(axes[1], shown_rows, "abs_rel", "Abs Rel")
_bars(axes[2], shown_rows, "moving_abs_rel", "Abs Rel on moving-object pixels")
for ax in axes[1:]:
    ax.set_yticks(np.arange(len(shown_rows)), [""] * len(shown_rows))
fig.tight_layout()
plt.show()

# %% [markdown]
# *Each finished row on the benchmark's test drives, mean ± standard deviation over its seeds, with the
# constant baseline (dotted) and the per-row median (dashed); right, Abs Rel on the pixels of moving
# objects, where the mask should help.*
#
# ## 5 · What learns: σ, α and the mask
#
# Chapter 08 showed that at the network's learning rate σ cannot travel to its optimum; here σ and α have
# rates of their own, and every run logs them. The cell below compares each two-task run's final σ with
# the σ* that its final losses imply, prints where α ended in the rows that learn it, and, for the rows with
# the mask, the share of pixels and of images the mask removed in each epoch. The robust loss's scale c is
# logged too; the paper keeps it fixed (c = 0.01 on intensities in [0, 1]), and so does every row here.

# %%
#| hide
dynamics = results["dynamics"]
sigma_ratios = {}
for name in runs:
    for seed, d in dynamics.get(name, {}).items():
        if "sigma_optimum" in d:
            sigma_ratios[(name, seed)] = {t: d["sigma"][t] / d["sigma_optimum"][t] for t in d["sigma_optimum"]}
for (name, seed), ratio in sorted(sigma_ratios.items()):
    d = dynamics[name][seed]
    print(f"{name:14s} seed {seed}: " + ", ".join(f"σ_{t} {d['sigma'][t]:.3f} (σ* {d['sigma_optimum'][t]:.3f}, "
                                                   f"{100 * (r - 1):+.0f} %)" for t, r in ratio.items()))
alphas = {(n, s): d["alpha"] for n in runs for s, d in dynamics.get(n, {}).items() if "alpha" in d
          and ABLATION_ROWS[n].settings.get("loss.robust") == "adaptive"}
print("final α of the adaptive rows (from 1.0):", {f"{n}/{s}": round(a, 3) for (n, s), a in sorted(alphas.items())})
scales = {d["scale"] for n in runs for d in dynamics.get(n, {}).values() if "scale" in d}
print("c of the robust loss in every run that has one:", sorted(round(c, 6) for c in scales),
      "(fixed, as in the paper; loss.learn_scale=true would learn it)")
masked = {(n, s): d for n in runs for s, d in dynamics.get(n, {}).items() if "mask_epochs" in d}
for (n, s), d in sorted(masked.items()):
    epochs = " ".join(f"{100 * e['pixels']:.2f}/{100 * e['images']:.0f}" for e in d["mask_epochs"])
    print(f"mask, {n} seed {s}: % of pixels / % of images removed per epoch: {epochs}")
check(bool(sigma_ratios) and all(abs(r - 1) < 0.2 for ratio in sigma_ratios.values() for r in ratio.values()),
      "every two-task run ends with each σ within 20 % of the optimum its final losses imply")
check(bool(alphas) and all(abs(a - 1.0) > 0.1 for a in alphas.values()),
      "α moved by more than 0.1 from its start in every adaptive run")
check(len(scales) == 1 and not used["loss"].get("learn_scale", False), "c stays where the loss's configuration puts it")
check(bool(masked) and all(d["mask_pixels"] > 0 for d in masked.values()),
      "the mask removed pixels in every run that has it")

# %%
#| echo: false
fig, axes = plt.subplots(1, 2, figsize=(11, 3.2))
for (name, seed) in sorted(sigma_ratios):
    tr = dynamics[name][seed]["trajectory"]
    for task, colour in (("distance", "tab:blue"), ("semantic", "tab:orange")):
        axes[0].plot(tr["step"], tr[f"sigma_{task}"], color=colour, alpha=0.6, lw=1)
        axes[0].axhline(dynamics[name][seed]["sigma_optimum"][task], color=colour, ls=":", lw=0.8)
axes[0].set(xlabel="update", ylabel="σ", yscale="log", title="σ_distance (blue), σ_semantic (orange); σ* dotted")
for (name, seed) in sorted(alphas):
    tr = dynamics[name][seed]["trajectory"]
    axes[1].plot(tr["step"], tr["alpha"], lw=1, label=f"{name}/{seed}")
axes[1].set(xlabel="update", ylabel="α", title="α of the adaptive robust loss")
axes[1].legend(fontsize=6, ncol=2)
for ax in axes:
    ax.title.set_fontsize(9)
fig.tight_layout()
plt.show()

# %% [markdown]
# *Left: each two-task run's σ of the two tasks over training, and the σ* its final losses imply (dotted).
# Right: α in every run of a row with the adaptive loss.*
#
# One frame of a training run as the mask saw it, made by `scripts/ablation_mask_frame.py` (the command and
# commit are printed below) from the final checkpoint of SynDistNet's seed 0, on a frame behind a car at
# the ego speed: the predicted segmentation of frame t, that of t − 1 warped into t, and the photometric
# error with the pixels μ removes in cyan.

# %%
#| hide
frame = json.loads((RESULTS / "mask_frame.json").read_text())
print({k: frame[k] for k in ("frame", "step", "moving_iou", "removed_share", "error_removed", "error_kept")})
print("made by:", frame["command"], "at commit", frame["commit"])
check(frame["removed_share"] > 0, "μ removes pixels in the pictured frame")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(13, 2.4))
ax.imshow(plt.imread(RESULTS / "mask_frame.png"))
ax.axis("off")
plt.show()

# %% [markdown]
# In the spirit of the paper's Fig. 4, the same test frames (the first behind a car at the ego speed, then
# one frame of each camera) through the seed-0 networks of the first row of Table 2 and of SynDistNet, as
# `syndist ablate` draws them: image, predicted distance (0–40 m, dark is near) and predicted semantics
# (empty for a network without a semantic head).

# %%
#| echo: false
pictured = [n for n in ("fisheyedistancenet", "rl", "syndistnet") if (RESULTS / "panels" / f"{n}_seed0.png").is_file()]
fig, axes = plt.subplots(len(pictured), 1, figsize=(11, 4.1 * len(pictured)), squeeze=False)
for ax, n in zip(axes[:, 0], pictured):
    ax.imshow(plt.imread(RESULTS / "panels" / f"{n}_seed0.png"))
    ax.axis("off")
    m = runs[n]["0"]
    ax.set_title(f"seed 0: RMSE {m['rmse']:.2f} m, Abs Rel {m['abs_rel']:.3f}, δ<1.25 {m['a1']:.3f}", fontsize=9)
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 6 · What the measurements say
#
# Each step of section 3 is decided on its RMSE interval; the cell prints every step's paired change of
# RMSE, Abs Rel and Abs Rel on moving objects with its 95 % interval, the number of paired seeds, the
# verdict, and for an undecided step about how many seeds would decide it, with the runs it lacks and
# their cost at the median run's training time (a run trains on one core), then the compute spent so far.

# %%
#| hide
decided = results["steps"]
run_hours, missing = np.median(minutes) / 60, set()  # one run's median training time, on one core
print(f"{'step':56s} {'n':>2s} {'Δ RMSE (m), 95 %':>20s} {'Δ Abs Rel':>17s} {'Δ Abs Rel moving':>17s}  verdict")
for step in decided.values():
    c = step["changes"]
    if "rmse" not in c:
        print(f"{step['label']:56s}  – not run yet")
        continue
    cells = [f"{c[k]['mean']:+.3f} ± {c[k]['half_width']:.3f}" if k in c else "–"
             for k in ("rmse", "abs_rel", "moving_abs_rel")]
    extra = ""
    if step.get("seeds_needed"):  # the runs it lacks: seeds 0 … needed − 1 of both rows
        lacking = {(r, s) for r in (step["reference"], step["row"]) for s in map(str, range(step["seeds_needed"]))
                   if s not in runs.get(r, {})}
        missing |= lacking
        extra = (f" (about {step['seeds_needed']} seeds would decide it: {len(lacking)} more runs, "
                 f"{len(lacking) * run_hours:.1f} core-hours)")
    print(f"{step['label']:56s} {c['rmse']['n']:2d} {cells[0]:>20s} {cells[1]:>17s} {cells[2]:>17s}  "
          f"{step['verdict']}{extra}")
spent = sum(m["seconds"] for r in runs.values() for m in r.values()) / 3600
print(f"compute so far: {sum(map(len, runs.values()))} runs, {spent:.1f} core-hours; every estimate above at once: "
      f"{len(missing)} more runs (a run shared by two steps counted once), {len(missing) * run_hours:.0f} core-hours")
# the intervals again, independently of results.json: Student's t from the per-seed differences
for key, step in decided.items():
    if "rmse" in step["changes"] and step["changes"]["rmse"]["n"] > 1:
        d = np.array([runs[step["row"]][s]["rmse"] - runs[step["reference"]][s]["rmse"]
                      for s in step["changes"]["rmse"]["per_seed"]])
        T_975 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
        # a printed table, by the number n of paired seeds (n − 1 degrees of freedom)
        if d.size in T_975:
            compare(f"{key} half-width", step["changes"]["rmse"]["half_width"],
                    T_975[d.size] * d.std(ddof=1) / np.sqrt(d.size), atol=0, rtol=1e-3)
baseline = results["baselines"]
distance_rows = [n for n in summary if "rmse" in summary[n]]
beaten = {}
for key in ("abs_rel", "rmse", "a1", "moving_abs_rel"):
    lower = LOWER_IS_BETTER[key]
    beat = [n for n in distance_rows if (summary[n][key]["mean"] < baseline["row_median"][key]) == lower]
    beaten[key] = set(beat)
    print(f"{COLUMN_NAMES[key]:15s} rows whose mean beats the per-row median's {baseline['row_median'][key]:.3f}: "
          f"{len(beat)} of {len(distance_rows)}" + (f" (not: {', '.join(sorted(set(distance_rows) - set(beat)))})"
                                                     if len(beat) < len(distance_rows) else ""))
constant = baseline["constant"]
diverged = sorted(f"{n}/{s}" for n in distance_rows for s, m in runs[n].items()
                  if m["a1"] < constant["a1"] or m["rmse"] > constant["rmse"])
print("runs below the constant's δ<1.25 or above its RMSE:", diverged or "none")
check(not diverged, "no run falls below the constant's δ<1.25 or ends above its RMSE: none diverged")
check(beaten["abs_rel"] == beaten["rmse"] == set(distance_rows),
      "every row's mean beats the per-row median on Abs Rel and on RMSE")
ratio = summary["syndistnet"]["rmse"]["mean"] / baseline["row_median"]["rmse"] if "syndistnet" in summary else None
print(f"SynDistNet's mean RMSE ÷ the per-row median's: {ratio:.2f}" if ratio else "SynDistNet not run yet")

# %% [markdown]
# The drives behind a car at the ego speed are where the paper's story says the mask matters most: the car
# stays put in the image, so its pixels look like a surface at infinity, and without the mask the network
# learns a hole there. The test split's lead-car drives are evaluated apart, and the mask's step measured on
# them alone:

# %%
#| hide
lead_runs = {n: {s: m["lead"] for s, m in r.items() if "rmse" in m.get("lead", {})}  # the distance rows
             for n, r in runs.items()}
lead_baseline = results.get("baselines_lead", {})
for key in ("moving_abs_rel", "abs_rel", "rmse"):
    for label, a, b in (("the mask, on the full network", "rl_attn_sem", "syndistnet"),
                        ("a semantic head and the mask", "rl", "rl_mask")):
        c = paired_change(lead_runs, a, b, key)
        if c is not None:
            print(f"lead-car drives, {label:30s} Δ {COLUMN_NAMES[key]:15s} {c['mean']:+.3f} ± "
                  f"{c['half_width']:.3f} (n = {c['n']})")
for name, per_seed in lead_runs.items():
    if per_seed:
        print(f"lead-car drives, {ABLATION_ROWS[name].label:30s} mean over {len(per_seed)} seeds:",
              {k: round(float(np.mean([m[k] for m in per_seed.values()])), 3) for k in ("moving_abs_rel", "abs_rel", "rmse")})
for b in ("constant", "row_median"):
    if b in lead_baseline:
        print(f"lead-car drives, {b.replace('_', ' ')} baseline:",
              {k: round(lead_baseline[b][k], 3) for k in ("moving_abs_rel", "abs_rel", "rmse")})

# %% [markdown]
# Why do seeds disagree so much? RMSE squares the error, and nearly all of it comes from the far pixels:
# facades and the end of the street, 10–40 m away. `scripts/ablation_far_field.py` (its command and commit
# are printed below) runs each run's final checkpoint that was still on disk over the test split. For every
# camera it takes the median of predicted ÷ true distance of those far pixels, in bands of the angle θ
# between a pixel's ray and the optical axis. The front camera looks along the drive. A static point at
# distance $d$, seen at angle $\theta$ from the direction of travel, moves by about
# $t \sin\theta / d$ between two frames ($t$ the distance driven). Near the axis, at the focus of
# expansion, a far point hardly moves, and the photometric loss says little about how far it is.

# %%
#| hide
far_field = json.loads((RESULTS / "far_field.json").read_text())
print("made by:", far_field["command"], "at commit", far_field["commit"])
bands = [f"{lo:.0f}–{hi:.0f}°" for lo, hi in zip(far_field["angle_edges_deg"], far_field["angle_edges_deg"][1:])]
print("front camera, far pixels (10–40 m): their share of the squared error, and their median predicted ÷ true "
      "distance by θ")
print(f"{'run':22s} {'RMSE':>5s} {'far share':>9s} " + " ".join(f"{b:>7s}" for b in bands))
front, rmse = {}, {}  # by run ("row/seed_K"): the front camera's ratios by band, the run's test RMSE
for key, per_camera in far_field["runs"].items():
    name, seed = key.split("/")
    front[key] = [b["median_ratio"] for b in per_camera["FV"]["bands"]]
    rmse[key] = runs[name][seed.removeprefix("seed_")]["rmse"]
    print(f"{key:22s} {rmse[key]:5.2f} {per_camera['FV']['far_share_of_squared_error']:9.2f} "
          + " ".join(f"{r:7.2f}" if r is not None else "      –" for r in front[key]))
near_axis, off_axis = bands.index("20–40°"), bands.index("60–80°")
check(all(r[near_axis] < r[off_axis] for r in front.values()),
      "in every run, the front camera's far pixels 20–40° from the axis are predicted nearer, relative to the "
      "truth, than those 60–80° from it")
spread = {}
for name in ("rl", "syndistnet"):
    near = [r[near_axis] for k, r in front.items() if k.split("/")[0] == name]
    spread[name] = max(near) - min(near)
    print(f"{ABLATION_ROWS[name].label:28s} 20–40° ratio over {len(near)} seeds: {min(near):.2f}–{max(near):.2f}")
check(spread["syndistnet"] > spread["rl"], "the front camera's far field near the axis spreads wider over "
      "SynDistNet's seeds than over rl's")
worst = max(rmse, key=rmse.get)
others = [r[near_axis] for k, r in front.items() if k != worst]
print(f"highest test RMSE among these runs: {worst}; its front camera's 20–40° ratio "
      f"{front[worst][near_axis]:.2f}, the others' {min(others):.2f}–{max(others):.2f}")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(6.5, 3))
centres = [(lo + hi) / 2 for lo, hi in zip(far_field["angle_edges_deg"], far_field["angle_edges_deg"][1:])]
colours = {"syndistnet": "C3", "rl": "C0"}
for key, ratios in front.items():
    name = key.split("/")[0]
    ax.plot(centres, [np.nan if r is None else r for r in ratios], marker="o", ms=3, lw=1,
            color=colours.get(name, "0.6"), alpha=0.9 if name in colours else 0.5,
            label=ABLATION_ROWS[name].label if name in colours and key.endswith(("_2", "_3")) else None)
ax.axhline(1.0, color="k", lw=0.8, ls=":")
ax.set(xlabel="θ, angle of the pixel's ray from the front camera's axis (°)", ylabel="predicted ÷ true",
       title="front camera, true distance 10–40 m: one line per run (grey: the other rows)")
ax.title.set_fontsize(9)
handles, labels = ax.get_legend_handles_labels()
unique = dict(zip(labels, handles))
ax.legend(unique.values(), unique.keys(), fontsize=7)
fig.tight_layout()
plt.show()

# %% [markdown]
# Every network shortens the far field of the front camera toward its axis, relative to its edges, and far
# pixels carry nearly all of the front camera's squared error (the "far share" column). How much the far field
# shortens differs from seed to seed, and SynDistNet's seeds spread much wider there than rl's (printed
# above); why the guided decoder leaves the far field freer these runs do not say. The run with the highest
# test RMSE is the one whose front camera collapsed the far field most. Two things would shrink this spread: a
# resolution at which a far point near the axis moves by more than a pixel between frames, and longer runs;
# both cost more than the laptop recipe's budget (section 7 scales it up). Until then the seeds, not the rows,
# set how small a difference the table can tell.

# %% [markdown]
# How to read these cells. A step whose interval excludes zero in the paper's direction *confirms* it on
# this benchmark and budget; one whose interval excludes zero the other way *refutes* it here, which says
# something about a synthetic street after 900 updates at 128×64, not about WoodScape after 17 epochs; one
# whose interval lies within ±3 % of the row's RMSE is *negligible* here; anything else is *undecided*,
# and the number of seeds printed beside it is what the spread between seeds so far says would decide
# it. Every verdict, every interval and every count of seeds above is computed from the committed runs;
# the ablation's commands continue the missing ones, and the cells reread them. What does not depend on
# the number of seeds is checked rather than read: every run learnt (none below the constant, every row
# beating the per-row median), the σ's ended near the optima their final losses imply, α left 1, and the
# mask removed pixels, so the paper's three learnable parts are seen to act in every run that has them.
#
# The lead-car drives are the paper's strongest case for the mask, and the prediction is a large drop of
# Abs Rel on moving pixels with the mask. Two things stand against a large effect here: after 900 updates
# the network's moving-pixel error is of the order of the constant baseline's on those drives (printed
# above), and the mask removes the selected images' dynamic pixels only, a small share of an epoch's pixels
# (section 5). The printed change with its interval is what the runs show.

# %% [markdown]
# ## 7 · The full ablation on a GPU
#
# The same command runs the paper's setting: the `gpu` benchmark (240 drives rendered at WoodScape's
# 1280×966), trained at 512×256 with batch 20, Ranger at $10^{-4}$ for 12 epochs and $10^{-5}$ for the
# last 5 of 17, the mask from epoch 12 (`configs/ablation_gpu.yaml`):
#
# ```bash
# syndist benchmark --preset gpu --out data/benchmark_gpu
# syndist ablate --config configs/ablation_gpu.yaml --seeds 0 1 2 --out runs/ablation_gpu
# ```
#
# A budget in wall-clock minutes instead of the schedule's epochs is `--minutes M` (each run's
# `schedule.max_minutes`; a step limit of the base still applies, whichever comes first); the runs then
# train as many updates as their speed allows, and `results.json` records each run's `step`.
#
# One row on one GPU, or on several with `torchrun`, is a `syndist train` of that row's complete
# configuration. `--write-configs DIR` writes it, one file per row and seed, with the row's network
# switches, its settings, the seed and the run folder inside the ablation folder; `syndist train` then
# trains exactly that run, and `--report` evaluates every run that reached the end of its schedule and
# tabulates it with the rest:
#
# ```bash
# syndist ablate --config configs/ablation_gpu.yaml --rows syndistnet --seeds 0 \
#     --out runs/ablation_gpu --write-configs runs/ablation_gpu/configs
# torchrun --standalone --nproc_per_node 4 -m syndist.cli train \
#     --config runs/ablation_gpu/configs/syndistnet_seed0.yaml   # or: syndist train --config … on one GPU
# syndist ablate --report --out runs/ablation_gpu
# ```
#
# The global batch stays 20 whatever the number of processes (appendix F). A run that stopped before its
# schedule's end is left for `syndist ablate --config configs/ablation_gpu.yaml --rows syndistnet --seeds 0
# --out runs/ablation_gpu` to resume and evaluate.
#
# **The pinhole variant** renders the same drives through KITTI's camera in KITTI's layout (416×128 for
# the laptop, KITTI's 1242×375 for the GPU) and trains on them as on KITTI: `data.source=kitti`, the
# folder as `data.root`, a network that predicts depth (`model.range_kind=depth`, as `configs/kitti.yaml`
# sets), a size of KITTI's shape (the paper's 640×192 on a GPU, 192×64 on a laptop), distances capped
# at 80 m, and the pose network's six numbers free (`pose_prior=free`: the KITTI layout gives no camera →
# vehicle extrinsic for the planar prior). The KITTI layout holds images, depth, poses and speeds but no semantic or motion labels, so
# only the distance-only rows run there; `syndist ablate` refuses a row with a semantic head, and the
# mask, mIoU and Abs Rel on moving objects have no meaning on it:
#
# ```bash
# syndist benchmark --layout kitti --out data/benchmark_kitti
# syndist ablate --config configs/ablation_laptop.yaml \
#     --rows fisheyedistancenet rl alpha_0 alpha_1 alpha_2 l1_one_scale rl_four_scales \
#     --set data.source=kitti data.root=data/benchmark_kitti model.range_kind=depth pose_prior=free \
#           data.width=192 data.height=64 --out runs/ablation_kitti
# ```
#
# ## Summary
#
# - A benchmark with exact ground truth turns the paper's tables into something a reader can re-run: one
#   command renders it, the same bytes every time, with turns and cars at the ego speed in fixed shares.
# - Each row of Tables 1–3 is a name, a network of `ablation_configs()` and a few configuration switches;
#   contradictions are refused before anything trains.
# - `syndist ablate` trains every row and seed under one budget (updates, or `--minutes`), resumes what an
#   interruption left, and writes `results.json`, a CSV and Markdown tables with the two baselines and
#   each row's change beside the paper's; `--write-configs` gives each row's complete configuration to
#   train it with `syndist train` on a GPU or under `torchrun`, and `--report` tabulates those runs.
# - Each contribution is decided by a paired comparison of two rows that differ by it alone, seed by seed,
#   with a 95 % Student-t interval: it confirms or refutes the paper's direction when the interval excludes
#   zero, is negligible when the interval is narrower than ±3 % of the row's RMSE, and is otherwise
#   undecided, with the number of seeds that would decide it and the core-hours they cost printed beside it.
# - The rows share a base recipe that learns on a laptop: the course's own enablers (the output's start,
#   Adam, the car's motion on a flat road, 128×64, 900 updates) stated apart from the paper's contributions
#   that the rows switch; σ and α learn at their own rates, and the mask's work is logged per epoch.
# - The seeds' spread is the far field's: far pixels carry nearly all of the front camera's squared error,
#   and how much a run shortens them near the axis, where they barely move between frames, varies most
#   from seed to seed (section 6).
# - Compare directions and sizes, not absolute numbers: the paper's are on real fisheye video after 17
#   epochs at 512×256, ours on a synthetic street after 900 updates at 128×64.
#
# ## References
#
# - V. Ravi Kumar, M. Klingner, S. Yogamani, S. Milz, T. Fingscheidt, P. Mäder. *SynDistNet: Self-Supervised
#   Monocular Fisheye Camera Distance Estimation Synergized with Semantic Segmentation for Autonomous
#   Driving.* WACV 2021. Tables 1–3.
# - V. Ravi Kumar et al. *FisheyeDistanceNet: Self-Supervised Scale-Aware Distance Estimation using
#   Monocular Fisheye Camera for Autonomous Driving.* ICRA 2020.
# - J. T. Barron. *A General and Adaptive Robust Loss Function.* CVPR 2019.
# - D. Eigen, C. Puhrsch, R. Fergus. *Depth Map Prediction from a Single Image using a Multi-Scale Deep
#   Network.* NeurIPS 2014 (the metrics).
#
# ## Exercise
#
# `exercises/10_ablations.py`: add a row of your own and decide, from two rows' per-seed figures, whether a
# contribution is bigger than the noise between seeds. Before running your row, write down which way you
# expect it to move RMSE and Abs Rel on moving objects, and why.
