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
# # J · The ablation's machinery: tables, the runner, panels
#
# Chapter 10 decides the paper's claims from `results/ablation/results.json`; this appendix holds what
# writes that file and runs the rows. It exports into `syndist.ablation`, after chapter 10's cells:
#
# 1. the **tables**: each finished run's metrics gathered into a summary, Markdown tables of Tables 1–3
#    with every row's change beside the paper's, and a CSV with one number a line;
# 2. the **runner** behind `syndist ablate`: its configuration, the rows' complete training
#    configurations for `syndist train` and `torchrun`, the runs trained elsewhere evaluated by
#    `--report`, several runs at once as processes, and the commands and commits that made a results
#    folder;
# 3. the **panels**: a few fixed test frames through each row's network, as the paper's Fig. 4 shows them;
# 4. a **miniature ablation**, run live: two rows on a tiny benchmark, then one interrupted and resumed
#    to the same metrics.

# %%
#| hide
import csv
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch

from syndist.ablation import (  # chapter 10
    ABLATION_ROWS,
    METRICS,
    TABLE_REFERENCES,
    TABLES,
    AblationError,
    AblationRow,
    _write_json,
    benchmark_config,
    evaluate_run,
    fit_baselines,
    lead_split,
    row_config,
    run_dynamics,
    run_one,
    select_rows,
    step_results,
)
from syndist.grading import check, compare
from syndist.literate import find_root
from syndist.models.syndistnet import SynDistNet
from syndist.writers import generate_dataset

torch.manual_seed(0)
ROOT = find_root()


def _tiny(out, sequences: int = 6, frames: int = 2):
    """A miniature benchmark: the front camera at 128×96, one val and one test drive."""
    config = dataclasses.replace(benchmark_config(out), sequences=sequences, val_sequences=1, test_sequences=1,
                                 frames=frames, width=128, height=96, cameras=("FV",))
    return generate_dataset(config), config


# %% [markdown]
# ## 1 · Tables from the finished runs
#
# The tables: for every metric the mean ± standard deviation over seeds, and for every row the relative
# change against the row the paper measures it against, ours beside the paper's. In Table 2 that is the
# row above, so each row shows what its one added contribution changed; in Table 1 the single-task
# baselines (distance only for RMSE, segmentation only for mIoU, with the paper's mIoU beside ours); in
# Table 3 the adaptive α, the paper's best row, which each fixed α is set against. The paper's absolute
# numbers are on another dataset at another resolution after 17 epochs; what can be compared is the
# direction and the size of each change.

# %%
#| export ablation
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
    lead_path = out / "baselines_lead.json"
    results = {"runs": runs, "summary": summary, "baselines": baselines, "rows": described,
               "dynamics": {n: {s: run_dynamics(out / "runs" / n / f"seed_{s}") for s in seeds}
                            for n, seeds in runs.items()},
               "steps": step_results(runs, rows)}
    if lead_path.is_file():
        results["baselines_lead"] = json.loads(lead_path.read_text())
    return results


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


def table_reference(table: str, key: str, names: Sequence[str], name: str) -> str | None:
    """The row that ``name``'s change in ``key`` is measured against in ``table`` (``TABLE_REFERENCES``),
    among the rows ``names`` of the table, in order; ``None`` for the reference itself, the first row under
    ``"previous"``, or a reference row that is not in the table."""
    rule = TABLE_REFERENCES.get(table, {}).get(key)
    if rule is None:
        return None
    if rule == "previous":
        i = list(names).index(name)
        return names[i - 1] if i > 0 else None
    return rule if rule in names and rule != name else None


def _change(values: Mapping, reference: Mapping, key: str) -> str:
    if key not in values or key not in reference:
        return "–"
    return f"{relative_change(values[key], reference[key], key):+.1f} %"


def markdown_tables(results: Mapping, columns: Sequence[str] = (*METRICS, "moving_abs_rel", "miou")) -> str:
    """The tables (paper Tables 2, 1, 3, and the loss crossed with the scales) as Markdown: mean ± std over
    seeds and, for each metric that ``TABLE_REFERENCES`` names for the table, the paper's figure and the
    relative change (%, positive when better) against the reference row, ours (of the means) beside the
    paper's (of its figures): Table 2 against the row above, Table 1 against the single-task baselines,
    Table 3 against the adaptive α."""
    summary, described = results["summary"], results["rows"]
    order = [n for n in ABLATION_ROWS if n in described] + [n for n in described if n not in ABLATION_ROWS]
    lines = []
    for table, title in TABLES.items():  # rows in the paper's order (a results file's keys are sorted)
        names = [n for n in order if table in described[n]["tables"] and n in summary]
        if not names:
            continue
        shown = [c for c in columns if any(c in summary[n] for n in names)]
        changes = [k for k in TABLE_REFERENCES.get(table, {}) if any(k in summary[n] for n in names)]
        rules = [(k, TABLE_REFERENCES[table][k]) for k in changes]
        against = "; ".join(f"{COLUMN_NAMES[k]} against " + ("the row above" if rule == "previous" else
                            described[rule]["label"] if rule in described else rule) for k, rule in rules)
        header = [COLUMN_NAMES[c] for c in shown]
        for k in changes:
            name = COLUMN_NAMES[k]
            header += [f"{name}: paper", f"{name} change: ours", f"{name} change: paper"]
        lines += [f"### {title}", "", f"Change: {against} (positive: better).", "",
                  "| row | " + " | ".join(header) + " |", "|" + "---|" * (len(header) + 1)]
        means = {n: {m: v["mean"] for m, v in summary[n].items()} for n in names}
        for n in names:
            cells = [_cell(summary[n], c) for c in shown]
            paper = described[n]["paper"]
            for k in changes:
                ref = table_reference(table, k, names, n)
                cells.append("–" if k not in paper else f"{paper[k]:.3f}" if k == "rmse" else f"{paper[k]:.1f}")
                cells += ["–", "–"] if ref is None else [_change(means[n], means[ref], k),
                                                         _change(paper, described[ref]["paper"], k)]
            lines.append(f"| {described[n]['label']} | " + " | ".join(cells) + " |")
        for b, metrics in results.get("baselines", {}).items():
            stats = {k: {"mean": v, "std": 0.0, "n": 1} for k, v in metrics.items() if k in LOWER_IS_BETTER}
            lines.append(f"| baseline: {b.replace('_', ' ')} | " + " | ".join(_cell(stats, c) for c in shown) +
                         " |" + " |" * (3 * len(changes)))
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
                for key, value in _flat_numbers(metrics):
                    writer.writerow([name, seed, key, repr(float(value))])
    return path


def _flat_numbers(metrics: Mapping, prefix: str = "") -> Iterator[tuple[str, float]]:
    """``(key, number)`` of a run's metrics, nested sections as dotted keys (``lead.abs_rel``)."""
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            yield from _flat_numbers(value, f"{prefix}{key}.")
        elif isinstance(value, (int, float)) and not isinstance(value, bool):
            yield f"{prefix}{key}", value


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
# ## 2 · Rows that start from the same weights
#
# Two rows trained with the same seed should differ only in what the row switches. Their networks differ
# (one has attention, the other not; one a semantic head), so a seed alone would draw different initial
# weights wherever the construction order differs. `shared_initialisation` builds the fullest network of
# the kind from the seed and copies every tensor whose name and shape a row's network shares;
# `SynDistObjective` (chapter 09) calls it for every network it builds without ImageNet weights.

# %%
#| export models.syndistnet
import dataclasses


def shared_initialisation(network: SynDistNet, seed: int) -> None:
    """Give ``network`` the initial weights of the fullest network of its kind built from ``seed``.

    The fullest network has every part an ablation row can switch on (self-attention, both heads, semantic
    guidance, four scales). Every parameter and buffer of ``network`` whose name and shape it shares is
    copied from it, so that two rows of an ablation trained with the same seed start from the same weights
    wherever their networks agree, and their paired difference measures the switched part, not two draws
    of the initialisation. Parts only ``network`` has keep their own initialisation.
    """
    fullest = dataclasses.replace(network.config, use_attention=True, use_semantic_head=True,
                                  use_distance_head=True, use_semantic_guidance=True, num_scales=4, pretrained=None)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        reference = SynDistNet(fullest).state_dict()
    with torch.no_grad():
        for name, value in network.state_dict().items():
            if name in reference and reference[name].shape == value.shape:
                value.copy_(reference[name])


# %% [markdown]
# ## 3 · Running the rows
#
# The ablation itself: the benchmark folder is the base configuration's `data.root`; each (row, seed) runs
# in turn, or several at once with `jobs` (processes on a CPU, each with its share of the cores).
# Qualitative panels (image, distance, semantics on a few fixed test frames) are written per row.

# %%
#| export ablation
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
    minutes: float | None = field(default=None, metadata={
        "help": "wall-clock budget of each run, minutes (schedule.max_minutes; None: the base's). A step limit "
                "of the base (schedule.max_steps) still applies: whichever comes first ends the run"})


def load_base(ablation: AblationConfig):
    """The base ``TrainConfig`` of ``ablation``: its file, its overrides, then its ``minutes`` budget."""
    from syndist.config import load_config

    if ablation.minutes is not None and not ablation.minutes > 0:
        raise AblationError(f"minutes: expected > 0, got {ablation.minutes}")
    budget = () if ablation.minutes is None else (f"schedule.max_minutes={float(ablation.minutes)!r}",)
    return load_config(ablation.config, (*ablation.overrides, *budget))


def write_row_configs(ablation: AblationConfig, folder: str | Path,
                      rows: Mapping[str, AblationRow] | None = None) -> list[Path]:
    """Write each (row, seed)'s complete ``TrainConfig`` to ``folder/ROW_seedK.yaml``, network switches,
    seed and run folder (``OUT/runs/ROW/seed_K``) included, for ``syndist train`` (one GPU, or several under
    ``torchrun``) to train exactly that run; ``syndist ablate --report OUT`` then evaluates and tabulates it.
    Every row is checked first, as ``run_ablation`` does; returns the files written."""
    import yaml

    from syndist.config import config_to_dict

    base = load_base(ablation)
    chosen = select_rows(ablation.rows, rows)
    if not ablation.seeds:
        raise AblationError("seeds: expected at least one seed")
    configs = {(name, seed): row_config(base, name, row, seed, run_folder(ablation.out, name, seed))
               for seed in ablation.seeds for name, row in chosen.items()}
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for (name, seed), config in configs.items():
        path = folder / f"{name}_seed{seed}.yaml"
        path.write_text(f"# syndist ablate: row {name!r}, seed {seed}; train it with\n"
                        f"#   syndist train --config {path}\n"
                        + yaml.safe_dump(config_to_dict(config), sort_keys=False), encoding="utf-8")
        written.append(path)
    return written


def _planned_steps(config) -> int:
    """The updates ``config``'s schedule trains, as the trainer counts them (``GlobalBatchSampler``: whole
    global batches of the training split per epoch)."""
    from syndist.pipeline import build_dataset
    from syndist.train import scheduled_steps

    samples = len(build_dataset(config.data, config.data.train_split))
    return scheduled_steps(config.schedule, samples // config.data.batch_size)


def evaluate_finished_runs(out: str | Path, split: str = "test") -> dict[str, str]:
    """Evaluate the runs of ``out/runs`` trained outside ``syndist ablate`` (``syndist train`` on a
    configuration of ``write_row_configs``, on one process or under ``torchrun``).

    A run folder with checkpoints and no ``metrics.json`` whose newest checkpoint has reached the end of
    its schedule gets its ``metrics.json`` as ``run_one`` writes it (``seconds``: the training time its
    checkpoint carries), and ``out/baselines.json`` is fitted if missing. A run short of its schedule's end
    (interrupted, or stopped by ``schedule.max_minutes``) is left alone: ``syndist ablate`` with its row
    and seed resumes it, then evaluates it.

    Returns:
        ``{run folder: what was done}`` for every run folder without ``metrics.json``.
    """
    from syndist.checkpoint import latest_checkpoint, load_checkpoint
    from syndist.config import TrainConfig, config_from_dict

    out = Path(out)
    done = {}
    for run in sorted(p for p in out.glob("runs/*/seed_*") if p.is_dir()):
        checkpoint = latest_checkpoint(run)
        if (run / "metrics.json").is_file() or checkpoint is None:
            continue
        state = load_checkpoint(checkpoint)
        config, step = config_from_dict(TrainConfig, state["config"]), int(state["step"])
        seconds = state.get("seconds")  # the training's wall-clock time, over every resume
        del state
        planned = _planned_steps(config)
        if step < planned:
            done[str(run)] = f"not finished (step {step} of {planned}): run syndist ablate to resume it"
            continue
        metrics = evaluate_run(checkpoint, config, split)
        metrics.update(step=step, **({} if seconds is None else {"seconds": float(seconds)}))
        _write_json(run / "metrics.json", metrics)
        done[str(run)] = f"evaluated at step {step}"
        if not (out / "baselines.json").is_file():
            _write_json(out / "baselines.json", fit_baselines(config, split))
    return done


def _provenance(ablation: AblationConfig, base) -> dict:
    from syndist.config import config_to_dict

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
    results["provenance"] = run_provenance(results["runs"], invocations)
    _write_json(out / "results.json", results)
    write_csv(results, out / "results.csv")
    (out / "results.md").write_text(markdown_tables(results), encoding="utf-8")
    return results


def run_provenance(runs: Mapping, invocations: Sequence[Mapping]) -> dict:
    """For each finished run, the command and commit of the first ``syndist ablate`` call that asked for it
    (its row and seed; a call without rows asked for every row)."""
    out: dict = {}
    for name, seeds in runs.items():
        for seed in seeds:
            for call in invocations:
                asked = call.get("ablation", {})
                if (not asked.get("rows") or name in asked["rows"]) and int(seed) in asked.get("seeds", ()):
                    out.setdefault(name, {})[seed] = {"command": call.get("command"), "commit": call.get("commit")}
                    break
    return out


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
    from syndist.train import available_cores

    base = load_base(ablation)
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
    lead = lead_split(base.data.root, ablation.split)  # the drives behind a car at the ego speed, apart
    if lead is not None and not (out / "baselines_lead.json").is_file():
        _write_json(out / "baselines_lead.json", fit_baselines(base, lead))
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
# ## 4 · Panels
#
# The panels: a few fixed test frames (the first of each camera and one behind the ego-speed car), the
# image, the predicted distance on chapter 09's colour scale and the predicted semantics.

# %%
#| export ablation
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

    from syndist.checkpoint import latest_checkpoint, load_model
    from syndist.data import WoodScapeDataset
    from syndist.predict import colourise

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
# ## 5 · A miniature ablation, interrupted and resumed
#
# A miniature ablation runs here: two rows, one seed, four updates each on a tiny benchmark (one drive of
# each split, the front camera, 64×32 images). It shows the folder the real one fills. Then an
# interruption: the same SynDistNet row in a second folder is stopped after its second update, with its
# step-2 checkpoint on disk and no metrics, as a killed run leaves it; running the ablation on that folder
# again must continue from step 2, log steps 3 and 4 only, and end with exactly the metrics of the run that
# was never interrupted.

# %%
#| hide
from syndist.ablation import AblationConfig, load_base, run_ablation, run_folder  # noqa: E402
from syndist.train import train  # noqa: E402

with tempfile.TemporaryDirectory() as tmp:
    tmp = Path(tmp)
    _tiny(tmp / "bench", sequences=3, frames=4)
    settings = (f"data.root={tmp / 'bench'}", "data.width=64", "data.height=32", "data.batch_size=2",
                "data.cameras=[FV]", "schedule.max_steps=4", "run.checkpoint_every=2", "run.log_every=1",
                "masking.start_epoch=0", "run.threads=1")
    mini = AblationConfig(config=str(ROOT / "configs" / "ablation_laptop.yaml"), out=str(tmp / "ablation"),
                          rows=("rl", "syndistnet"), seeds=(0,), overrides=settings, panels=2)
    results = run_ablation(mini)
    panel = plt.imread(tmp / "ablation" / "panels" / "syndistnet_seed0.png")  # read before the folder goes
    listing = sorted(str(p.relative_to(tmp / "ablation")) for p in (tmp / "ablation").rglob("*") if p.is_file())
    # the interruption: the same row and seed stopped after two updates (schedule.max_steps = 2)
    cut = dataclasses.replace(mini, out=str(tmp / "interrupted"), rows=("syndistnet",), panels=0)
    run = run_folder(cut.out, "syndistnet", 0)
    short = load_base(dataclasses.replace(cut, overrides=(*settings, "schedule.max_steps=2")))
    train(row_config(short, "syndistnet", ABLATION_ROWS["syndistnet"], 0, run))
    before = sorted(p.name for p in (run / "checkpoints").glob("*.pt"))
    again = run_ablation(cut)
    logged = [r["step"] for r in map(json.loads, (run / "log.jsonl").read_text().splitlines()) if "loss" in r]
print("\n".join(listing))
print(f"RMSE after 4 updates: rl {results['summary']['rl']['rmse']['mean']:.3f} m, "
      f"syndistnet {results['summary']['syndistnet']['rmse']['mean']:.3f} m")
print("interrupted run:", before, "on disk; steps logged after resuming:", logged,
      f"| RMSE {again['runs']['syndistnet']['0']['rmse']:.3f} m at step {again['runs']['syndistnet']['0']['step']}")
check(set(results["runs"]) == {"rl", "syndistnet"}, "both rows must have a finished run")
check(before == ["step_0000002.pt"] and logged == [1, 2, 3, 4],
      "the interrupted run continues from its step-2 checkpoint, with no update trained twice")
straight, resumed = results["runs"]["syndistnet"]["0"], again["runs"]["syndistnet"]["0"]
check(resumed["step"] == 4 and all(resumed[k] == straight[k] for k in straight if k != "seconds"),
      "the resumed run's metrics are exactly those of the run that was never interrupted")

# %%
#| echo: false
fig, ax = plt.subplots(figsize=(11, 3.2))
ax.imshow(panel)
ax.axis("off")
ax.set_title("the miniature ablation's panel of SynDistNet after four updates: image, distance, semantics", fontsize=9)
plt.show()

# %% [markdown]
# *The panels `syndist ablate` writes for each row and seed, here after four updates on the tiny benchmark:
# the fixed frames, their predicted distance and their predicted semantics; chapter 10 shows those of the
# committed ablation.*

# %% [markdown]
# ## Summary
#
# - `collect_results` gathers what is on disk, never more: a run counts once its `metrics.json` exists, and
#   the tables are rewritten from the runs after each one, so they are never ahead of them.
# - The Markdown tables set each row's change against the row the paper sets it against, ours beside the
#   paper's; the CSV holds every number once, nested sections (the lead-car drives) as dotted keys.
# - `run_ablation` checks every row for contradictions before anything trains, runs rows as processes
#   sharing the cores, records the command and the commit of each invocation, and resumes what an
#   interruption left: the resumed run ends with exactly the metrics of one never interrupted.
# - `--write-configs` gives each row's whole configuration to `syndist train` on a GPU or under
#   `torchrun`; `--report` evaluates what those runs finished.
