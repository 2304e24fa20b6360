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
# It exports `syndist.ablation`.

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
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from syndist.scenes import GenerateConfig, generate_dataset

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
from syndist.scenes import drive_kind  # noqa: E402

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

from syndist.scenes import generate_dataset  # noqa: E402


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
        "+ RL + Self-Attn + SEM", "syndistnet", {"loss.robust": "adaptive", **_NO_MASK},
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


# %% [markdown]
# A row becomes a configuration by taking the base (the laptop or the GPU file), the network switches of
# its row of `ablation_configs()`, its settings and a seed. Contradictions are caught before any
# training starts: a mask needs predicted semantics, and semantic guidance needs a semantic head (the
# network's configuration already refuses that one).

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
    from syndist.models.syndistnet import ablation_configs
    from syndist.train import ConfigError, TrainConfig, apply_overrides, config_from_dict, config_to_dict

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
from syndist.train import TrainConfig, load_config  # noqa: E402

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
# evaluated on the same pixels.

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


def evaluate_run(checkpoint: str | Path, config, split: str = "test") -> dict:
    """Metrics of a checkpoint on ``split`` of the run's dataset: distance measures (40 m cap fisheye, 80 m
    pinhole), Abs Rel on moving-object pixels and mIoU, as ``syndist evaluate`` computes them."""
    from syndist.train import evaluate_checkpoint

    layout = "kitti" if config.data.source == "kitti" else "synthetic"
    return evaluate_checkpoint(checkpoint, data=config.data.root, layout=layout, split=split)["model"]


def fit_baselines(config, split: str = "test") -> dict[str, dict]:
    """The constant and per-row-median baselines, fitted on the training split, evaluated on ``split``."""
    from syndist.train import build_dataset, evaluate_baselines, evaluation_cap, make_loader

    loader = make_loader(build_dataset(config.data, split), batch_size=4)
    return evaluate_baselines(build_dataset(config.data, config.data.train_split), loader, evaluation_cap(config))


def run_one(base, name: str, row: AblationRow, seed: int, out: str | Path, split: str = "test") -> dict:
    """Train (or resume, or skip) one row and seed, evaluate it, write its ``metrics.json``; returns it."""
    from syndist.train import latest_checkpoint, train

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
# The tables: for every metric the mean ± standard deviation over seeds, and for every row the relative
# change against the first row of its table, ours beside the paper's. The paper's absolute numbers are on
# another dataset at another resolution after 17 epochs; what can be compared is the direction and the
# size of each change.

# %%
#| export
LOWER_IS_BETTER = {"abs_rel": True, "sq_rel": True, "rmse": True, "rmse_log": True, "a1": False, "a2": False,
                   "a3": False, "moving_abs_rel": True, "miou": False}
COLUMN_NAMES = {"abs_rel": "Abs Rel", "sq_rel": "Sq Rel", "rmse": "RMSE", "rmse_log": "RMSE log", "a1": "δ<1.25",
                "a2": "δ<1.25²", "a3": "δ<1.25³", "moving_abs_rel": "Abs Rel moving", "miou": "mIoU"}


def collect_results(out: str | Path, rows: Mapping[str, AblationRow] | None = None) -> dict:
    """Every finished run of the ablation folder ``out``, and their summary.

    Returns:
        ``{"runs": {row: {seed: metrics}}, "summary": {row: {metric: {"mean", "std", "n"}}},
        "baselines": {name: metrics}, "rows": {row: {"label", "tables", "paper"}}}``; rows without a
        finished run are left out of ``runs`` and ``summary``.
    """
    out = Path(out)
    rows = ABLATION_ROWS if rows is None else rows
    runs: dict[str, dict[str, dict]] = {}
    for path in sorted(out.glob("runs/*/seed_*/metrics.json")):
        runs.setdefault(path.parent.parent.name, {})[path.parent.name.split("_")[1]] = json.loads(path.read_text())
    summary = {}
    for name, seeds in runs.items():
        keys = sorted({k for m in seeds.values() for k in m if k in LOWER_IS_BETTER})
        summary[name] = {}
        for key in keys:
            values = np.array([m[key] for m in seeds.values() if key in m], dtype=np.float64)
            summary[name][key] = {"mean": float(values.mean()), "n": int(values.size),
                                  "std": float(values.std(ddof=1)) if values.size > 1 else 0.0}
    baselines_path = out / "baselines.json"
    baselines = json.loads(baselines_path.read_text()) if baselines_path.is_file() else {}
    described = {n: {"label": r.label, "tables": list(r.tables), "paper": dict(r.paper)} for n, r in rows.items()
                 if n in runs}
    return {"runs": runs, "summary": summary, "baselines": baselines, "rows": described}


def _cell(stats: Mapping | None, key: str) -> str:
    if stats is None or key not in stats:
        return "–"
    s = stats[key]
    scale = 100.0 if key == "miou" else 1.0
    return f"{s['mean'] * scale:.3f} ± {s['std'] * scale:.3f}" if s["n"] > 1 else f"{s['mean'] * scale:.3f}"


def relative_change(value: float, reference: float, key: str) -> float:
    """The improvement of ``value`` over ``reference`` in percent, positive when better (lower errors,
    higher accuracies): 100·(reference − value)/reference, or its negative for accuracies."""
    change = 100.0 * (reference - value) / reference
    return change if LOWER_IS_BETTER[key] else -change


def markdown_tables(results: Mapping, columns: Sequence[str] = (*METRICS, "moving_abs_rel", "miou")) -> str:
    """The tables (paper Tables 2, 1, 3, and the loss crossed with the scales) as Markdown: mean ± std over
    seeds, and the RMSE change against each table's first row, ours beside the paper's."""
    summary, described = results["summary"], results["rows"]
    lines = []
    for table, title in TABLES.items():
        names = [n for n, r in described.items() if table in r["tables"] and n in summary]
        if not names:
            continue
        shown = [c for c in columns if any(c in summary[n] for n in names)]
        reference = names[0]
        lines += [f"### {title}", "", "| row | " + " | ".join(COLUMN_NAMES[c] for c in shown) +
                  " | RMSE change: ours | paper |", "|" + "---|" * (len(shown) + 3)]
        for n in names:
            ours = paper = "–"
            if "rmse" in summary[n] and "rmse" in summary.get(reference, {}):
                change = relative_change(summary[n]["rmse"]["mean"], summary[reference]["rmse"]["mean"], "rmse")
                ours = f"{change:+.1f} %"
            p, pr = described[n]["paper"], described[reference]["paper"]
            if "rmse" in p and "rmse" in pr:
                paper = f"{relative_change(p['rmse'], pr['rmse'], 'rmse'):+.1f} %"
            lines.append(f"| {described[n]['label']} | " + " | ".join(_cell(summary[n], c) for c in shown) +
                         f" | {ours} | {paper} |")
        for b, metrics in results.get("baselines", {}).items():
            stats = {k: {"mean": v, "std": 0.0, "n": 1} for k, v in metrics.items() if k in LOWER_IS_BETTER}
            lines.append(f"| baseline: {b.replace('_', ' ')} | " + " | ".join(_cell(stats, c) for c in shown) +
                         " | | |")
        lines.append("")
    return "\n".join(lines)


def write_csv(results: Mapping, path: str | Path) -> Path:
    """One line per row, seed and metric (``row,seed,metric,value``): the raw figures behind the tables."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(["row", "seed", "metric", "value"])
        for name, seeds in sorted(results["runs"].items()):
            for seed, metrics in sorted(seeds.items(), key=lambda kv: int(kv[0])):
                for key, value in metrics.items():
                    writer.writerow([name, seed, key, repr(float(value))])
    return path


# %% [markdown]
# A check of the table writer against a results file written by hand: two seeds of a row with RMSE 2 m
# and 4 m are 3 ± 1.414 m, and a row at 2.7 m against a first row at 3 m is 10 % better.

# %%
#| hide
from syndist.ablation import collect_results, markdown_tables, relative_change  # noqa: E402

with tempfile.TemporaryDirectory() as tmp:
    for name, seed, rmse in [("fisheyedistancenet", 0, 2.0), ("fisheyedistancenet", 1, 4.0), ("rl", 0, 2.7)]:
        path = Path(tmp) / "runs" / name / f"seed_{seed}" / "metrics.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({"rmse": rmse, "abs_rel": rmse / 10}))
    hand = collect_results(tmp)
    table = markdown_tables(hand)
print(table[:600])
compare("mean RMSE", hand["summary"]["fisheyedistancenet"]["rmse"]["mean"], 3.0, atol=1e-12, rtol=0)
compare("std RMSE", hand["summary"]["fisheyedistancenet"]["rmse"]["std"], 2 ** 0.5, atol=1e-12, rtol=0)
compare("change", relative_change(2.7, 3.0, "rmse"), 10.0, atol=1e-9, rtol=0)
check("+10.0 %" in table and "3.000 ± 1.414" in table, "the table shows the mean ± std and the change")

# %% [markdown]
# The ablation itself: the benchmark folder is the base configuration's `data.root`; each (row, seed) runs
# in turn, or several at once with `jobs` (processes on a CPU, each with its share of the cores).
# Qualitative panels (image, distance, semantics on a few fixed test frames) are written per row.

# %%
#| export
@dataclass(frozen=True)
class AblationConfig:
    """What ``syndist ablate`` runs."""

    config: str = field(metadata={"help": "the base training configuration (YAML or JSON): data, budget, optimiser"})
    out: str = field(metadata={"help": "ablation folder: runs/, results.json, results.csv, results.md, panels/"})
    rows: tuple[str, ...] = field(default=(), metadata={"help": "rows to run (default: all of ABLATION_ROWS)"})
    seeds: tuple[int, ...] = field(default=(0, 1), metadata={"help": "seeds of every row"})
    overrides: tuple[str, ...] = field(default=(), metadata={"help": "key=value settings applied to the base"})
    split: str = field(default="test", metadata={"help": "split of the benchmark to evaluate on"})
    jobs: int = field(default=1, metadata={"help": "runs trained at once (processes; the cores are shared)"})
    panels: int = field(default=5, metadata={"help": "test frames in each row's qualitative panel"})


def _provenance(ablation: AblationConfig, base) -> dict:
    from syndist.train import config_to_dict

    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                                cwd=Path(__file__).resolve().parent).stdout.strip()  # the package's repository
    except (OSError, subprocess.CalledProcessError):
        commit = None
    return {"command": " ".join(["syndist", "ablate", *sys.argv[2:]]) if sys.argv[1:2] == ["ablate"] else None,
            "commit": commit, "ablation": dataclasses.asdict(ablation), "base": config_to_dict(base),
            "torch": torch.__version__}


def write_results(out: str | Path, meta: Mapping | None = None, rows: Mapping[str, AblationRow] | None = None) -> dict:
    """Rewrite ``results.json``, ``results.csv`` and ``results.md`` of ``out`` from its finished runs
    (``rows``: their descriptions, default ``ABLATION_ROWS``)."""
    out = Path(out)
    results = collect_results(out, rows)
    meta_path = out / "meta.json"
    invocations = json.loads(meta_path.read_text())["invocations"] if meta_path.is_file() else []
    if meta is not None:  # one more call of run_ablation on this folder: a resume, or more rows or seeds
        invocations.append(dict(meta))
        _write_json(meta_path, {"invocations": invocations})
    results["meta"] = {"invocations": invocations}
    _write_json(out / "results.json", results)
    write_csv(results, out / "results.csv")
    (out / "results.md").write_text(markdown_tables(results), encoding="utf-8")
    return results


def _job(args) -> tuple[str, int, dict]:
    base, name, row, seed, out, split, threads = args
    if threads:
        torch.set_num_threads(threads)
    return name, seed, run_one(base, name, row, seed, out, split)


def run_ablation(ablation: AblationConfig, rows: Mapping[str, AblationRow] | None = None) -> dict:
    """Train, evaluate and tabulate every (row, seed) of ``ablation`` (resuming what a previous call left).

    Every row's configuration is built first, so a contradiction stops the ablation before any training.
    Returns the results (``collect_results`` with ``meta``).
    """
    from syndist.train import available_cores, load_config

    base = load_config(ablation.config, ablation.overrides)
    if base.data.root is None or not Path(base.data.root).is_dir():
        raise AblationError(f"{ablation.config}: data.root: expected the benchmark folder "
                            f"(syndist benchmark --out DIR), got {base.data.root}")
    chosen = select_rows(ablation.rows, rows)
    described = {**ABLATION_ROWS, **chosen}  # rows passed in are tabulated too
    if not ablation.seeds:
        raise AblationError("seeds: expected at least one seed")
    for name, row in chosen.items():  # every contradiction before any training
        row_config(base, name, row, ablation.seeds[0], run_folder(ablation.out, name, ablation.seeds[0]))
    out = Path(ablation.out)
    meta = _provenance(ablation, base)
    write_results(out, meta, described)
    if not (out / "baselines.json").is_file():
        _write_json(out / "baselines.json", fit_baselines(base, ablation.split))
    jobs = [(name, row, seed) for seed in ablation.seeds for name, row in chosen.items()]
    if ablation.jobs <= 1:
        for name, row, seed in jobs:
            run_one(base, name, row, seed, out, ablation.split)
            write_panels(out, name, seed, ablation.split, ablation.panels)
            write_results(out, rows=described)
    else:
        import concurrent.futures
        import multiprocessing

        threads = max(1, (base.run.threads or available_cores()) // ablation.jobs)
        context = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(ablation.jobs, mp_context=context) as pool:
            futures = [pool.submit(_job, (base, n, r, s, out, ablation.split, threads)) for n, r, s in jobs]
            for future in concurrent.futures.as_completed(futures):
                name, seed, _ = future.result()
                write_panels(out, name, seed, ablation.split, ablation.panels)
                write_results(out, rows=described)
    return write_results(out, rows=described)


# %% [markdown]
# The panels: a few fixed test frames (the first of each camera and one behind the ego-speed car), the
# image, the predicted distance on chapter 09's colour scale and the predicted semantics.

# %%
#| export
def panel_frames(root: str | Path, split: str = "test", count: int = 5) -> list[str]:
    """Names of ``count`` fixed frames of ``split``: the middle frame of the first lead-car drive's FV, then
    the first frame of each camera in turn."""
    root = Path(root)
    lines = (root / f"{split}.txt").read_text(encoding="utf-8").splitlines()
    names = [line.strip().removesuffix(".png") for line in lines if line.strip()]
    summary = json.loads((root / "synthetic.json").read_text()) if (root / "synthetic.json").is_file() else {}
    frames = summary.get("config", {}).get("frames", 1)
    chosen = []
    for drive in summary.get("splits", {}).get(split, []):
        if summary["drives"][drive] == "lead":
            name = f"{drive * frames + frames // 2:05d}_FV"
            if name in names:
                chosen.append(name)
            break
    for camera in ("FV", "MVL", "MVR", "RV"):
        chosen += [n for n in names if n.endswith(camera) and n not in chosen][:1]
    return chosen[:count]


def write_panels(out: str | Path, name: str, seed: int, split: str = "test", count: int = 5) -> Path | None:
    """``out/panels/NAME_seedK.png``: image, distance and semantics of the fixed frames, for one run."""
    from matplotlib.figure import Figure  # no pyplot: works in worker processes and leaves notebooks alone

    from syndist.data import WoodScapeDataset
    from syndist.train import colourise, latest_checkpoint, load_model

    run = run_folder(out, name, seed)
    checkpoint = latest_checkpoint(run)
    if checkpoint is None or count < 1:
        return None
    model, config = load_model(checkpoint)
    if config.data.source == "kitti":
        return None
    frames = panel_frames(config.data.root, split, count)
    dataset = WoodScapeDataset(config.data.root, None, cameras=config.data.cameras,
                               size=(config.data.width, config.data.height), crop=config.data.crop)
    index = {n: i for i, n in enumerate(dataset.names)}
    figure = Figure(figsize=(2.4 * len(frames), 4.2))
    axes = figure.subplots(3, len(frames), squeeze=False)
    for j, frame in enumerate(frames):
        item = dataset[index[frame]]
        with torch.no_grad():
            pred = model(item["image"][None])
        axes[0, j].imshow(item["image"].permute(1, 2, 0).numpy())
        axes[0, j].set_title(frame, fontsize=8)
        if "distance" in pred:
            axes[1, j].imshow(colourise(pred["distance"][0, 0].numpy()))
        if "semantic" in pred:
            axes[2, j].imshow(pred["semantic"][0].argmax(0).numpy(), cmap="tab20", vmin=0, vmax=19,
                              interpolation="nearest")
    for ax in axes.flat:
        ax.axis("off")
    figure.suptitle(f"{ABLATION_ROWS[name].label if name in ABLATION_ROWS else name}, seed {seed}", fontsize=9)
    figure.tight_layout()
    path = Path(out) / "panels" / f"{name}_seed{seed}.png"
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=80)
    return path

# %% [markdown]
# ## 4 · The machinery, live
#
# A miniature ablation runs here: two rows, one seed, ten updates each on a tiny benchmark (one drive of
# each split, the front camera, 64×32 images). It shows the folder the real one fills, and that running it
# again after an interruption resumes instead of starting over.

# %%
#| hide
from syndist.ablation import AblationConfig, run_ablation, run_folder  # noqa: E402

with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    _tiny(tmp / "bench", sequences=3, frames=4)
    settings = (f"data.root={tmp / 'bench'}", "data.width=64", "data.height=32", "data.batch_size=2",
                "data.cameras=[FV]", "schedule.max_steps=10", "run.checkpoint_every=5", "run.log_every=5",
                "masking.start_epoch=0", "run.threads=1")
    mini = AblationConfig(config=str(ROOT / "configs" / "ablation_laptop.yaml"), out=str(tmp / "ablation"),
                          rows=("rl", "syndistnet"), seeds=(0,), overrides=settings, panels=2)
    results = run_ablation(mini)
    listing = sorted(str(p.relative_to(tmp / "ablation")) for p in (tmp / "ablation").rglob("*") if p.is_file())
    # an interruption: remove one run's metrics (as if killed during its evaluation) and run again
    (run_folder(mini.out, "syndistnet", 0) / "metrics.json").unlink()
    again = run_ablation(mini)
print("\n".join(listing))
print(f"RMSE after 10 updates: rl {results['summary']['rl']['rmse']['mean']:.2f} m, "
      f"syndistnet {results['summary']['syndistnet']['rmse']['mean']:.2f} m; resumed: "
      f"{again['runs']['syndistnet']['0']['rmse']:.2f} m")
check(set(results["runs"]) == {"rl", "syndistnet"}, "both rows must have a finished run")
compare("resumed RMSE", again["runs"]["syndistnet"]["0"]["rmse"], results["runs"]["syndistnet"]["0"]["rmse"],
        atol=1e-9, rtol=0)

# %% [markdown]
# ## 5 · The tables, measured
#
# The committed run trained every row of the three tables, and the two crossed rows, for 400 updates
# (batch 4, 128×64, the laptop base `configs/ablation_laptop.yaml`) with two seeds, on the laptop
# benchmark, and evaluated each on its 192 test images (8 drives × 6 frames × 4 cameras, 40 m cap, no
# median scaling). Two runs of `syndist ablate` on the same folder made it, the rows of the paper's tables
# and then the crossed rows, two processes of one thread each on a two-core CPU (the time a run took is
# printed below). Their commands, commits and configuration are in `results/ablation/results.json`;
# `scripts/ablation_results.py` copied the small outputs there. The cell below reads them, checks that the
# summary is what the runs say, and shows the tables beside the paper's changes.

# %%
#| hide
from IPython.display import Markdown, display  # noqa: E402

results = json.loads((RESULTS / "results.json").read_text())
runs, summary = results["runs"], results["summary"]
for call in results["meta"]["invocations"]:
    print("command:", call["command"], "\n  at commit", call["commit"])
seeds = {name: sorted(runs[name]) for name in runs}
print({name: len(s) for name, s in seeds.items()}, "seeds per row")
minutes = [m["seconds"] / 60 for r in runs.values() for m in r.values()]
print(f"training time of a run: {min(minutes):.1f} to {max(minutes):.1f} min, median {np.median(minutes):.1f} min")
# the summary again, from the per-seed figures, independently of collect_results
for name, per_seed in runs.items():
    for key in ("rmse", "abs_rel", "miou"):
        values = [m[key] for m in per_seed.values() if key in m]
        if values:
            compare(f"{name} {key} mean", summary[name][key]["mean"], float(np.mean(values)), atol=1e-12, rtol=1e-12)
check(all(m.get("images") == results["baselines"]["constant"]["images"] for r in runs.values() for m in r.values()),
      "every row and the baselines are evaluated on the same test images")
check(min(len(s) for s in seeds.values()) >= 2, "every row has at least two seeds")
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


contributions = [n for n in ABLATION_ROWS if "contributions" in ABLATION_ROWS[n].tables and n in summary]
fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), gridspec_kw=dict(width_ratios=[1.3, 1, 1]))
_bars(axes[0], contributions, "rmse", "RMSE (m), mean ± std over seeds")
axes[0].legend(fontsize=7, loc="lower right")
first = contributions[0]
ours = [relative_change(summary[n]["rmse"]["mean"], summary[first]["rmse"]["mean"], "rmse") for n in contributions]
paper = [relative_change(ABLATION_ROWS[n].paper["rmse"], ABLATION_ROWS[first].paper["rmse"], "rmse")
         for n in contributions]
y = np.arange(len(contributions))
axes[1].barh(y - 0.2, ours, height=0.4, label="ours (synthetic, 400 updates)", color="tab:blue")
axes[1].barh(y + 0.2, paper, height=0.4, label="paper (WoodScape, 17 epochs)", color="tab:orange")
axes[1].axvline(0, color="k", lw=0.8)
axes[1].set_yticks(y, [""] * len(y))
axes[1].invert_yaxis()
axes[1].set_title("RMSE improvement over the first row (%)", fontsize=9)
axes[1].legend(fontsize=7)
_bars(axes[2], contributions, "moving_abs_rel", "Abs Rel on moving-object pixels")
axes[2].set_yticks(y, [""] * len(y))
fig.tight_layout()
plt.show()

# %% [markdown]
# *Left: RMSE of each row of Table 2 on the benchmark's test drives, with the two baselines. Middle: each
# row's improvement over the FisheyeDistanceNet row, ours beside the paper's. Right: Abs Rel on the pixels
# of moving objects, where the mask should help.*

# %%
#| echo: false
fig, axes = plt.subplots(2, 2, figsize=(12, 5))
mtl = [n for n in ABLATION_ROWS if "mtl" in ABLATION_ROWS[n].tables and n in summary]
_bars(axes[0, 0], [n for n in mtl if "miou" in summary[n]], "miou", "mIoU (%), Table 1", scale=100)
_bars(axes[0, 1], [n for n in mtl if "rmse" in summary[n]], "rmse", "RMSE (m), Table 1")
robust = [n for n in ABLATION_ROWS if "robust" in ABLATION_ROWS[n].tables and n in summary]
_bars(axes[1, 0], robust, "rmse", "RMSE (m), Table 3")
crossed = [n for n in ABLATION_ROWS if "scales" in ABLATION_ROWS[n].tables and n in summary]
_bars(axes[1, 1], crossed, "rmse", "RMSE (m), the loss and the scales crossed")
axes[1, 1].legend(fontsize=7, loc="lower right")
fig.tight_layout()
plt.show()

# %% [markdown]
# *Table 1 (multi-task learning), Table 3 (the robust loss's shape) and the crossed rows on the benchmark;
# the dotted line is the constant baseline, the dashed one the per-row median.*
#
# ## 6 · What the networks see
#
# In the spirit of the paper's Fig. 4: the same test frames (the first column behind a car at the ego
# speed, then one frame of each camera) for the FisheyeDistanceNet row and for SynDistNet, and for the
# robust-loss row without and with the mask. Rows are image, predicted distance (0–40 m, dark is near)
# and predicted semantics; the networks without a semantic head leave the last row empty.

# %%
#| echo: false
names = [n for n in ("fisheyedistancenet", "syndistnet", "rl", "rl_mask") if (RESULTS / "panels" / f"{n}_seed0.png").is_file()]
fig, axes = plt.subplots(len(names), 1, figsize=(11, 3.9 * len(names)))
for ax, n in zip(np.atleast_1d(axes), names):
    ax.imshow(plt.imread(RESULTS / "panels" / f"{n}_seed0.png"))
    ax.axis("off")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 7 · What the measurements say
#
# Each contribution is measured by the pair of rows that differ by it alone, compared seed by seed (the
# same seed gives both rows the same data order and the same initial weights of what they share), and
# called clear when the mean change is more than two standard errors of the per-seed changes. With two
# seeds that is a weak test; a run that diverges in one seed shows as a large spread.

# %%
#| echo: false
EFFECTS = [
    ("the robust loss and one scale (Table 2, + RL)", "fisheyedistancenet", "rl"),
    ("the robust loss alone, one scale", "l1_one_scale", "rl"),
    ("the robust loss alone, four scales", "fisheyedistancenet", "rl_four_scales"),
    ("four scales instead of one, L1", "l1_one_scale", "fisheyedistancenet"),
    ("four scales instead of one, RL", "rl", "rl_four_scales"),
    ("a semantic head and the mask (+ Mask)", "rl", "rl_mask"),
    ("self-attention (+ Self-Attn)", "rl_mask", "rl_attn_mask"),
    ("semantic guidance (+ SEM)", "rl_attn_mask", "syndistnet"),
    ("the mask alone, on the full network", "rl_attn_sem", "syndistnet"),
    ("adaptive α against α = 1", "alpha_1", "rl"),
]


def paired(a: str, b: str, key: str = "rmse") -> tuple[float, float, int]:
    """Mean and sample std of b − a over the seeds both rows have, and their count."""
    common = sorted(set(runs.get(a, {})) & set(runs.get(b, {})))
    d = np.array([runs[b][s][key] - runs[a][s][key] for s in common if key in runs[a][s] and key in runs[b][s]])
    return (float(d.mean()), float(d.std(ddof=1)) if d.size > 1 else float("nan"), int(d.size)) if d.size else \
        (float("nan"), float("nan"), 0)


diverged = {(n, seed): m["a1"] < 0.25 for n, r in runs.items() for seed, m in r.items() if "a1" in m}
print("runs whose δ<1.25 fell below 0.25 (the constant baseline's is "
      f"{results['baselines']['constant']['a1']:.2f}):", sorted(f"{n}/seed {s}" for (n, s), d in diverged.items() if d))
verdicts = {}
print(f"{'change':48s} {'Δ RMSE (m)':>16s} {'Δ Abs Rel moving':>18s}  verdict on RMSE")
for label, a, b in EFFECTS:
    mean, std, n = paired(a, b)
    moving, moving_std, _ = paired(a, b, "moving_abs_rel")
    if n == 0:
        continue
    clear = n > 1 and abs(mean) > 2 * std / np.sqrt(n)
    verdicts[label] = "better" if clear and mean < 0 else "worse" if clear else "within the seeds' noise"
    print(f"{label:48s} {mean:+7.2f} ± {std:5.2f}   {moving:+8.3f} ± {moving_std:5.3f}  {verdicts[label]}")
miou_gain = [paired("segmentation_only", b, "miou") for b in ("rl_attn_mask", "syndistnet")]
print("mIoU with distance as a second task, against segmentation alone: " +
      ", ".join(f"{b} {100 * m:+.1f} ± {100 * sd:.1f} points" for b, (m, sd, _) in zip(("MTL baseline", "SynDistNet"),
                                                                                       miou_gain)))

# %% [markdown]
# Read against the paper, three findings hold in both seeds:
#
# - **The robust loss helps**, with one scale and with four: in the crossed rows RMSE is lower with the
#   adaptive loss than with L1 in every seed, the direction of the paper's Table 3, and smaller in size.
#   No fixed α is clearly better or worse than the adaptive one here.
# - **One scale is fragile at this budget.** In seed 0 every distance-only row with one scale diverged: its
#   δ < 1.25 fell below the constant baseline's, and its RMSE ended metres above the other seed's. So did
#   two of the four multi-task rows with one scale; no run with four scales did. The
#   paper's "+ RL" step changes the loss *and* drops three scales; on this benchmark the second dominates
#   Table 2's first step, and only the crossed rows tell the two apart.
# - **Segmentation gains from distance as a second task**: SynDistNet's mIoU is above the
#   segmentation-only network's in both seeds, the direction of Table 1.
#
# What does not show: self-attention, semantic guidance and the mask each change RMSE by less than the
# two seeds differ, and the mask leaves Abs Rel on moving objects where it was. After 400 updates (a little
# over two epochs of the 720 training samples) the networks predict a smooth street, the ground plane
# and the façades, with few edges (the panels above): they beat the per-row median in Abs Rel and
# δ < 1.25 but hardly in RMSE. The contributions the paper measures act on detail the networks have not
# learnt yet: object boundaries, thin structures, cars that move. What this run says is about the early
# phase, where the stability of the optimisation decides more than the architecture; the paper's claims
# about the late phase are what the GPU configuration below tests, on the same benchmark.
#
# ## 8 · The full ablation on a GPU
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
# One row on several GPUs is a training with that row's switches; `syndist ablate --rows syndistnet
# --seeds 0` runs one row, and `syndist train` takes the row's settings with `--set` under `torchrun`
# (appendix F). The pinhole rows are the same with `syndist benchmark --layout kitti` and
# `data.source=kitti`, where the cap is 80 m.
#
# ## Summary
#
# - A benchmark with exact ground truth turns the paper's tables into something a reader can re-run: one
#   command renders it, the same bytes every time, with turns and cars at the ego speed in fixed shares.
# - Each row of Tables 1–3 is a name, a network of `ablation_configs()` and a few configuration switches;
#   contradictions are refused before anything trains.
# - `syndist ablate` trains every row and seed under one budget, resumes what an interruption left, and
#   writes `results.json`, a CSV and Markdown tables with the two baselines and the paper's changes.
# - Compare directions and sizes, not absolute numbers: the paper's are on real fisheye video after 17
#   epochs at 512×256, ours on a synthetic street after 400 updates at 128×64. There, the robust loss
#   helps and multi-task learning helps segmentation, as in the paper; one output scale makes early
#   training fragile, which the paper's "+ RL" row hides; the architectural contributions are within the
#   noise between seeds.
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
