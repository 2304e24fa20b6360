"""syndist.ablation (chapter 10): the benchmark, the rows, `syndist ablate` (results, resume, jobs), the tables.

One tiny benchmark (six drives of the front camera at 128×96, two samples each) and one tiny ablation through
the command line (two rows, two seeds, four updates at 64×32) are made once for the module; the tests read
them, or copy them and run on.
"""

from __future__ import annotations

import csv
import dataclasses
import filecmp
import json
import math
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from syndist import ablation
from syndist.ablation import (
    ABLATION_ROWS,
    AblationConfig,
    AblationError,
    AblationRow,
    benchmark_config,
    collect_results,
    markdown_tables,
    relative_change,
    row_config,
    run_ablation,
    run_folder,
    write_csv,
)
from syndist.cli import main
from syndist.scenes import generate_dataset
from syndist.train import Trainer, load_config, to_device

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "configs" / "ablation_laptop.yaml"
TINY_BENCHMARK = dict(sequences=6, val_sequences=2, test_sequences=1, frames=2, width=128, height=96,
                      cameras=("FV",))
"""Six drives (with seed 0: turn, straight, turn, straight, turn, lead), 3 train, 2 val, 1 test."""
ROWS = ("rl", "segmentation_only")
SEEDS = (0, 1)


def tiny_settings(root: Path, *extra: str) -> tuple[str, ...]:
    """Overrides of the laptop base: 64×32, batch 2, 4 updates, a checkpoint every 2 (both kept), 1 thread."""
    return (f"data.root={root}", "data.width=64", "data.height=32", "data.batch_size=2", "data.cameras=[FV]",
            "schedule.max_steps=4", "run.checkpoint_every=2", "run.keep_checkpoints=2", "run.log_every=1",
            "masking.start_epoch=0", "run.threads=1", "data.workers=0", *extra)


def files_of(folder: Path) -> list[Path]:
    return sorted(p.relative_to(folder) for p in folder.rglob("*") if p.is_file())


def metrics_only(run: dict) -> dict:
    """A run's metrics without its wall-clock seconds."""
    return {k: v for k, v in run.items() if k != "seconds"}


@pytest.fixture(scope="module", autouse=True)
def _one_thread(one_thread):
    yield


@pytest.fixture(scope="module")
def bench(module_tmp) -> tuple[Path, object]:
    out = module_tmp / "benchmark" / "bench"
    config = dataclasses.replace(benchmark_config(out), **TINY_BENCHMARK)
    return generate_dataset(config), config


@pytest.fixture(scope="module")
def ablated(module_tmp, bench) -> tuple[Path, tuple[str, ...], list[str]]:
    """``syndist ablate`` through ``syndist.cli.main``: the ablation folder, its overrides and its argv."""
    out = module_tmp / "ablation" / "ablation"
    settings = tiny_settings(bench[0])
    argv = ["ablate", "--config", str(BASE), "--rows", *ROWS, "--seeds", *map(str, SEEDS), "--set", *settings,
            "--out", str(out), "--panels", "2"]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(sys, "argv", ["syndist", *argv])  # what a shell would give: recorded in meta.command
        assert main(argv) == 0
    return out, settings, argv


# -- the benchmark -------------------------------------------------------------------------------------------

def test_benchmark_command_writes_the_same_bytes_as_its_config(bench, tmp_path, monkeypatch, capsys):
    root, _ = bench
    # The laptop preset at a tiny size: `syndist benchmark` renders benchmark_config(out, "laptop") again, in
    # another folder; every file must be the same bytes as the fixture's own rendering.
    monkeypatch.setitem(ablation.BENCHMARK_PRESETS, "laptop", dict(TINY_BENCHMARK, supersample=1))
    assert main(["benchmark", "--out", str(tmp_path / "again")]) == 0
    assert "wrote" in capsys.readouterr().out
    files = files_of(root)
    assert files == files_of(tmp_path / "again") and len(files) > 50
    _, mismatch, errors = filecmp.cmpfiles(root, tmp_path / "again", [str(f) for f in files], shallow=False)
    assert not mismatch and not errors


def test_benchmark_presets_and_bad_arguments(tmp_path):
    laptop = benchmark_config(tmp_path)
    assert (laptop.layout, laptop.seed, laptop.moving_objects) == ("woodscape", 0, True)
    assert laptop.cameras == ("FV", "MVL", "MVR", "RV") and (laptop.turn_share, laptop.lead_share) == (0.25, 0.2)
    assert laptop.sequences > laptop.val_sequences + laptop.test_sequences
    gpu = benchmark_config(tmp_path, "gpu")
    assert (gpu.width, gpu.height) == (1280, 966)  # WoodScape's image size
    kitti = benchmark_config(tmp_path, "gpu", "kitti")
    assert (kitti.layout, kitti.width, kitti.height) == ("kitti", 1242, 375)  # KITTI raw's image size
    for config in (laptop, gpu, kitti, benchmark_config(tmp_path, "laptop", "kitti")):
        config.validate()
    with pytest.raises(ValueError, match="preset: expected one of laptop, gpu, got 'phone'"):
        benchmark_config(tmp_path, "phone")
    with pytest.raises(ValueError, match="layout: expected 'woodscape' or 'kitti', got 'nuscenes'"):
        benchmark_config(tmp_path, layout="nuscenes")


def test_splits_hold_the_promised_numbers_of_drives(bench):
    root, config = bench
    drives = {}
    for split in ("train", "val", "test"):
        lines = (root / f"{split}.txt").read_text().split()
        drives[split] = sorted({int(line[:5]) // config.frames for line in lines})
        assert len(lines) == len(drives[split]) * config.frames  # every sample of the drive, the one camera
    assert len(drives["val"]) == config.val_sequences == 2 and len(drives["test"]) == config.test_sequences == 1
    assert drives["train"] + drives["val"] + drives["test"] == list(range(config.sequences))  # disjoint, test last


def _rotation_degrees(root: Path, stem: str) -> float:
    T = np.array(json.loads((root / "pose_gt" / f"{stem}.json").read_text())["T_prev_from_current"])
    return math.degrees(math.acos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1, 1)))


def test_drive_kinds_keep_their_promises(bench):
    root, config = bench
    kinds = json.loads((root / "synthetic.json").read_text())["drives"]
    assert set(kinds) == {"turn", "straight", "lead"}, kinds
    for drive, kind in enumerate(kinds):
        stems = [f"{drive * config.frames + k:05d}_FV" for k in range(config.frames)]
        rotations = [_rotation_degrees(root, s) for s in stems]
        if kind == "turn":
            assert min(rotations) > 1.0, (drive, rotations)
        else:
            assert max(rotations) < 0.2, (drive, kind, rotations)
        if kind == "lead":  # the car at the ego speed: its moving pixels stay where they are, ahead
            masks = [cv2.imread(str(root / "motion_annotations" / "gtLabels" / f"{s}.png"), -1) > 0 for s in stems]
            for before, after in zip(masks, masks[1:]):
                assert before.sum() > 20
                assert (before & after).sum() / (before | after).sum() > 0.9
            columns = np.nonzero(masks[0])[1]
            assert abs(columns.mean() - config.width / 2) < config.width / 8


# -- syndist ablate ------------------------------------------------------------------------------------------

def test_ablate_writes_well_formed_results(ablated):
    out, _, argv = ablated
    results = json.loads((out / "results.json").read_text())
    assert set(results) == {"runs", "summary", "baselines", "rows", "meta"}
    assert {name: sorted(seeds) for name, seeds in results["runs"].items()} == {n: ["0", "1"] for n in ROWS}
    for name in ROWS:
        for seed in SEEDS:
            on_disk = json.loads((run_folder(out, name, seed) / "metrics.json").read_text())
            assert results["runs"][name][str(seed)] == on_disk and on_disk["step"] == 4
    rl = [results["runs"]["rl"][str(s)]["rmse"] for s in SEEDS]
    assert results["summary"]["rl"]["rmse"] == pytest.approx(
        {"mean": statistics.mean(rl), "std": statistics.stdev(rl), "n": 2}, rel=1e-12)
    assert rl[0] != rl[1]  # two seeds, two results
    assert "rmse" not in results["summary"]["segmentation_only"]  # no distance head
    assert 0 <= results["summary"]["segmentation_only"]["miou"]["mean"] <= 1
    assert set(results["baselines"]) == {"constant", "row_median"}
    assert all(math.isfinite(m["rmse"]) for m in results["baselines"].values())
    assert results["rows"]["rl"]["label"] == ABLATION_ROWS["rl"].label
    assert results["rows"]["rl"]["paper"]["rmse"] == 2.316  # Table 2, "+ RL"
    assert len(results["meta"]["invocations"]) == 1  # one call of syndist ablate on this folder
    meta = results["meta"]["invocations"][0]
    head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=ROOT).stdout.strip()
    assert meta["commit"] == head and len(head) == 40
    assert meta["command"] == " ".join(["syndist", *argv])
    assert meta["ablation"]["rows"] == list(ROWS) and meta["ablation"]["seeds"] == list(SEEDS)
    assert meta["base"]["data"]["width"] == 64  # the base after the overrides

    with (out / "results.csv").open(newline="") as f:
        table = list(csv.reader(f))
    assert table[0] == ["row", "seed", "metric", "value"]
    from_csv = {(r, s, m): float(v) for r, s, m, v in table[1:]}
    from_json = {(r, s, m): v for r, seeds in results["runs"].items() for s, ms in seeds.items() for m, v in ms.items()}
    assert from_csv == from_json and len(table) - 1 == len(from_json)  # the exact floats, each once

    markdown = (out / "results.md").read_text()
    s = results["summary"]["rl"]["rmse"]
    assert f"{s['mean']:.3f} ± {s['std']:.3f}" in markdown
    assert ABLATION_ROWS["segmentation_only"].label in markdown and "baseline: row median" in markdown
    for name in ROWS:
        for seed in SEEDS:
            panel = cv2.imread(str(out / "panels" / f"{name}_seed{seed}.png"))
            assert panel is not None and panel.shape[0] > 100 and panel.std() > 1


def test_ablate_resumes_after_an_interruption(ablated, tmp_path):
    out, settings, _ = ablated
    # A kill during the last two updates of rl, seed 0: its step-4 checkpoint and metrics never written.
    resumed = tmp_path / "resumed"
    interrupted = run_folder(out, "rl", 0) / "checkpoints"
    # the finished runs are skipped by their metrics.json: their checkpoints (~300 MB each) are not copied
    shutil.copytree(out, resumed, ignore=lambda folder, names: [] if Path(folder) == interrupted else
                    [n for n in names if n.endswith(".pt")])
    run = run_folder(resumed, "rl", 0)
    (run / "checkpoints" / "step_0000004.pt").unlink()
    (run / "metrics.json").unlink()
    logged = len((run / "log.jsonl").read_text().splitlines())
    untouched = run_folder(resumed, "segmentation_only", 0) / "metrics.json"
    before = untouched.stat().st_mtime_ns
    results = run_ablation(AblationConfig(config=str(BASE), out=str(resumed), rows=ROWS, seeds=SEEDS,
                                          overrides=settings, panels=0))
    # It went on from step 2 (a restart would log steps 1 to 4 again) and skipped the finished runs.
    new_lines = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()[logged:]]
    assert [r["step"] for r in new_lines if "loss" in r] == [3, 4]
    assert untouched.stat().st_mtime_ns == before
    # The same weights, optimiser moments and metrics as the uninterrupted run.
    straight = torch.load(run_folder(out, "rl", 0) / "checkpoints" / "step_0000004.pt", weights_only=False)
    again = torch.load(run / "checkpoints" / "step_0000004.pt", weights_only=False)
    assert straight["objective"].keys() == again["objective"].keys()
    for key, value in straight["objective"].items():
        assert torch.equal(value, again["objective"][key]), key
    assert metrics_only(results["runs"]["rl"]["0"]) == metrics_only(json.loads((run_folder(out, "rl", 0) /
                                                                               "metrics.json").read_text()))


@pytest.mark.slow  # tens of seconds: two spawned processes each import torch before they train
def test_ablate_with_two_jobs_gives_the_same_metrics(ablated, tmp_path):
    # Two worker processes train the two seeds of rl at once; each must match the serial run of the fixture.
    out, settings, _ = ablated
    parallel = run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "parallel"), rows=("rl",),
                                           seeds=SEEDS, overrides=(*settings, "run.keep_checkpoints=1"), jobs=2,
                                           panels=1))
    serial = json.loads((out / "results.json").read_text())
    assert set(parallel["runs"]) == {"rl"} and (tmp_path / "parallel" / "panels" / "rl_seed1.png").is_file()
    for name, seeds in {"rl": serial["runs"]["rl"]}.items():
        for seed, metrics in seeds.items():
            got = metrics_only(parallel["runs"][name][seed])
            assert got.keys() == metrics_only(metrics).keys()
            for key, value in metrics_only(metrics).items():
                assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), (name, seed, key)


def test_ablate_tabulates_rows_it_was_given(bench, tmp_path):
    # A row that is not one of the paper's, passed to run_ablation: it is trained and described in the tables.
    row = AblationRow("fixed α = 1.5", "distance_only", {"loss.robust": "fixed", "loss.alpha": 1.5,
                                                          "masking.use_masking": False}, ("robust",))
    settings = tiny_settings(bench[0], "schedule.max_steps=1")
    results = run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "a"), rows=("alpha_15",),
                                          seeds=(0,), overrides=settings, panels=0), rows={"alpha_15": row})
    assert results["rows"]["alpha_15"]["label"] == "fixed α = 1.5"
    assert "| fixed α = 1.5 |" in (tmp_path / "a" / "results.md").read_text()


# -- the fixed-α rows ----------------------------------------------------------------------------------------

@pytest.mark.parametrize(("name", "alpha"), [("alpha_0", 0.0), ("alpha_2", 2.0)])
def test_fixed_alpha_rows_train_with_finite_loss_and_gradients(bench, tmp_path, name, alpha):
    # α = 0 (Cauchy's limit, log) and α = 2 (L2) are the special cases of Barron's ρ that need their own formula.
    base = load_config(BASE, tiny_settings(bench[0]))
    config = row_config(base, name, ABLATION_ROWS[name], seed=0, out=tmp_path)
    assert (config.loss.robust, config.loss.alpha) == ("fixed", alpha)
    trainer = Trainer(config)
    (batch,) = next(trainer.batches())
    loss, _ = trainer.objective(to_device(batch, torch.device("cpu")), generator=torch.Generator().manual_seed(0))
    loss.backward()
    grads = [p.grad for p in trainer.objective.depth.parameters() if p.grad is not None]
    assert torch.isfinite(loss) and grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    trainer.optimizer.zero_grad(set_to_none=True)
    record = trainer.train_step([batch])
    assert math.isfinite(record["loss"]) and trainer.step == 1
    assert all(torch.isfinite(p).all() for p in trainer.objective.parameters())


# -- the tables ----------------------------------------------------------------------------------------------

def _hand_made(folder: Path) -> dict:
    """A results folder by hand: 3 seeds of the first row, 2 of "+ RL", 1 of segmentation only, baselines."""
    runs = {("fisheyedistancenet", 0): {"rmse": 2.0, "a1": 0.8}, ("fisheyedistancenet", 1): {"rmse": 4.0, "a1": 0.7},
            ("fisheyedistancenet", 2): {"rmse": 3.5, "a1": 0.9}, ("rl", 0): {"rmse": 2.5, "a1": 0.85},
            ("rl", 1): {"rmse": 3.0, "a1": 0.95}, ("segmentation_only", 0): {"miou": 0.5}}
    for (name, seed), metrics in runs.items():
        path = folder / "runs" / name / f"seed_{seed}" / "metrics.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(metrics))
    (folder / "baselines.json").write_text(json.dumps({"constant": {"rmse": 9.0, "a1": 0.1}}))
    return runs


def test_tables_of_a_hand_made_results_folder(tmp_path):
    _hand_made(tmp_path)
    results = collect_results(tmp_path)
    first = results["summary"]["fisheyedistancenet"]
    assert first["rmse"] == pytest.approx({"mean": 19 / 6, "std": statistics.stdev([2.0, 4.0, 3.5]), "n": 3},
                                          rel=1e-12)
    assert first["a1"]["std"] == pytest.approx(0.1, rel=1e-12)  # ddof = 1: sqrt((0.01 + 0.01 + 0) / 2)
    assert results["summary"]["segmentation_only"] == {"miou": {"mean": 0.5, "std": 0.0, "n": 1}}
    assert results["baselines"] == {"constant": {"rmse": 9.0, "a1": 0.1}}
    # The change is positive when better: lower for errors, higher for accuracies.
    assert relative_change(2.7, 3.0, "rmse") == pytest.approx(10.0, rel=1e-12)
    assert relative_change(3.3, 3.0, "rmse") == pytest.approx(-10.0, rel=1e-12)
    assert relative_change(0.88, 0.8, "a1") == pytest.approx(10.0, rel=1e-12)
    assert relative_change(0.72, 0.8, "a1") == pytest.approx(-10.0, rel=1e-12)
    assert relative_change(0.6, 0.5, "miou") > 0
    lines = markdown_tables(results).splitlines()
    table2 = lines[lines.index("### Table 2: one contribution at a time"):]
    rl = next(line for line in table2 if line.startswith("| + RL (distance only) |"))
    ours = 100 * (19 / 6 - 2.75) / (19 / 6)  # 13.2 %
    paper = 100 * (2.723 - 2.316) / 2.723  # the paper's Table 2: 2.723 m → 2.316 m, 14.9 %
    assert rl.endswith(f"| +{ours:.1f} % | +{paper:.1f} % |")
    assert f"| {2.75:.3f} ± {statistics.stdev([2.5, 3.0]):.3f} |" in rl and "| 0.900 ± 0.071 |" in rl
    fdn = next(line for line in table2 if line.startswith("| FisheyeDistanceNet"))
    assert fdn.endswith("| +0.0 % | +0.0 % |") and "| 3.167 ± 1.041 |" in fdn
    assert any(line.startswith("| baseline: constant |") and "| 9.000 |" in line for line in table2)
    table1 = lines[lines.index("### Table 1: multi-task learning"):]
    seg = next(line for line in table1 if line.startswith("| Segmentation only |"))
    assert "| 50.000 |" in seg  # mIoU in percent, one seed: no ±
    assert "### Table 3: the robust loss's shape" in lines


def test_write_csv_one_line_per_row_seed_and_metric(tmp_path):
    results = {"runs": {"rl": {"10": {"rmse": 0.1 + 0.2}, "2": {"rmse": 1 / 3, "a1": 0.5}},
                        "fisheyedistancenet": {"0": {"rmse": 2.0}}}}
    path = write_csv(results, tmp_path / "sub" / "results.csv")
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["row", "seed", "metric", "value"]
    # rows by name, seeds by number (2 before 10), the exact floats
    assert [r[:3] for r in rows[1:]] == [["fisheyedistancenet", "0", "rmse"], ["rl", "2", "rmse"], ["rl", "2", "a1"],
                                         ["rl", "10", "rmse"]]
    assert [float(r[3]) for r in rows[1:]] == [2.0, 1 / 3, 0.5, 0.1 + 0.2]


# -- bad input: a clear error before any training ------------------------------------------------------------

def _ablation(bench, out: Path, **kwargs) -> AblationConfig:
    kwargs.setdefault("overrides", tiny_settings(bench[0]))
    return AblationConfig(config=str(BASE), out=str(out), **kwargs)


def test_unknown_row_names_the_known_ones(bench, tmp_path):
    with pytest.raises(AblationError, match="'nope' not known") as error:
        run_ablation(_ablation(bench, tmp_path / "a", rows=("rl", "nope")))
    assert all(name in str(error.value) for name in ABLATION_ROWS)
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(("row", "message"), [
    (AblationRow("mask, no semantics", "distance_only", {"masking.use_masking": True}),
     r"row 'bad': masking.use_masking needs a network with a semantic and a distance head"),
    (AblationRow("guidance, no semantics", "syndistnet", {"model.use_semantic_head": False}),
     r"row 'bad': model.use_semantic_guidance: expected both heads"),
    (AblationRow("no such network", "resnet"), r"row 'bad': network 'resnet' is not one of fisheyedistancenet"),
    (AblationRow("no such key", "syndistnet", {"loss.robustness": "l1"}), r"row 'bad': loss.robustness: unknown key"),
], ids=["mask without semantic head", "guidance without semantic head", "unknown network", "unknown setting"])
def test_contradicting_rows_stop_before_any_training(bench, tmp_path, row, message):
    rows = {"rl": ABLATION_ROWS["rl"], "bad": row}  # the good row first: nothing of it may run either
    with pytest.raises(AblationError, match=message):
        run_ablation(_ablation(bench, tmp_path / "a", rows=("rl", "bad")), rows=rows)
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(("overrides", "seeds", "message"), [
    (("data.root=null",), (0,), "data.root: expected the benchmark folder .*got None"),
    (("data.root=no/such/folder",), (0,), "data.root: expected the benchmark folder .*got no/such/folder"),
    (None, (), "seeds: expected at least one seed"),
], ids=["no data.root", "no benchmark there", "no seeds"])
def test_bad_base_or_seeds_stop_before_any_training(bench, tmp_path, overrides, seeds, message):
    kwargs = {} if overrides is None else {"overrides": tiny_settings(bench[0]) + overrides}
    with pytest.raises(AblationError, match=message):
        run_ablation(_ablation(bench, tmp_path / "a", rows=("rl",), seeds=seeds, **kwargs))
    assert not (tmp_path / "a").exists()


@pytest.mark.parametrize(("extra", "message"), [
    (["--rows", "rl", "nope"], "rows: 'nope' not known; expected some of fisheyedistancenet"),
    (["--rows", "rl", "--set", "data.root=null"], "data.root: expected the benchmark folder"),
    (["--rows", "rl", "--set", "data.root=no/such/folder"], "got no/such/folder"),
    (["--rows", "rl", "--set", "data.width=50"], "data.width: expected a multiple of 32, got 50"),
    (["--rows", "rl", "--set", "loss.robustness=l1"], "loss.robustness: unknown key"),
], ids=["unknown row", "no data.root", "no benchmark there", "bad size", "unknown key"])
def test_cli_bad_input_exits_2_with_one_line(bench, tmp_path, capsys, extra, message):
    out = tmp_path / "a"
    argv = ["ablate", "--config", str(BASE), "--set", *tiny_settings(bench[0]), "--out", str(out), *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("syndist ablate: ") and err.count("\n") == 1 and message in err, err
    assert not out.exists()


def test_cli_without_seeds_is_a_usage_error(bench, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["ablate", "--config", str(BASE), "--out", str(tmp_path / "a"), "--seeds"])
    assert exit_.value.code == 2 and "--seeds: expected at least one argument" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
