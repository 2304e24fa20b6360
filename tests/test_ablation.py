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
    _flat_numbers,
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
from syndist.config import load_config
from syndist.pipeline import to_device
from syndist.train import Trainer
from syndist.writers import generate_dataset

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

@pytest.mark.train
def test_ablate_writes_well_formed_results(ablated):
    out, _, argv = ablated
    results = json.loads((out / "results.json").read_text())
    assert {"runs", "summary", "baselines", "rows", "meta", "dynamics", "steps", "provenance"} <= set(results)
    assert set(results) - {"runs", "summary", "baselines", "rows", "meta", "dynamics", "steps", "provenance"} \
        <= {"baselines_lead"}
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
    for name in ROWS:  # each run's command and commit, and what its log says
        for seed in SEEDS:
            assert results["provenance"][name][str(seed)] == {"command": meta["command"], "commit": head}
            assert results["dynamics"][name][str(seed)]["trajectory"]["step"][-1] == 4
    assert results["steps"]["alpha_1"]["verdict"] == "not run"  # a row this ablation left out

    with (out / "results.csv").open(newline="") as f:
        table = list(csv.reader(f))
    assert table[0] == ["row", "seed", "metric", "value"]
    from_csv = {(r, s, m): float(v) for r, s, m, v in table[1:]}
    from_json = {(r, s, m): v for r, seeds in results["runs"].items() for s, ms in seeds.items()
                 for m, v in _flat_numbers(ms)}  # a section such as "lead" as dotted keys
    assert from_csv == from_json and len(table) - 1 == len(from_json)  # the exact floats, each once

    markdown = (out / "results.md").read_text()
    s = results["summary"]["rl"]["rmse"]
    assert f"{s['mean']:.3f} ± {s['std']:.3f}" in markdown
    assert ABLATION_ROWS["segmentation_only"].label in markdown and "baseline: row median" in markdown
    for name in ROWS:
        for seed in SEEDS:
            panel = cv2.imread(str(out / "panels" / f"{name}_seed{seed}.png"))
            assert panel is not None and panel.shape[0] > 100 and panel.std() > 1


@pytest.mark.train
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
    kept = (run / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in kept if "loss" in line] == [1, 2, 3, 4]
    untouched = run_folder(resumed, "segmentation_only", 0) / "metrics.json"
    before = untouched.stat().st_mtime_ns
    results = run_ablation(AblationConfig(config=str(BASE), out=str(resumed), rows=ROWS, seeds=SEEDS,
                                          overrides=settings, panels=0))
    # It went on from step 2 (a restart would log steps 1 to 4 again), the log cut back to the checkpoint
    # first so that the replayed steps 3 and 4 are logged once, and skipped the finished runs.
    lines = (run / "log.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines if "loss" in line] == [1, 2, 3, 4]
    assert lines[:2] == kept[:2] and lines != kept  # steps 1 and 2 kept as they were, 3 and 4 written again
    assert untouched.stat().st_mtime_ns == before
    # The same weights, optimiser moments and metrics as the uninterrupted run.
    straight = torch.load(run_folder(out, "rl", 0) / "checkpoints" / "step_0000004.pt", weights_only=False)
    again = torch.load(run / "checkpoints" / "step_0000004.pt", weights_only=False)
    assert straight["objective"].keys() == again["objective"].keys()
    for key, value in straight["objective"].items():
        assert torch.equal(value, again["objective"][key]), key
    assert metrics_only(results["runs"]["rl"]["0"]) == metrics_only(json.loads((run_folder(out, "rl", 0) /
                                                                               "metrics.json").read_text()))


@pytest.mark.train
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


@pytest.mark.train
def test_ablate_tabulates_rows_it_was_given(bench, tmp_path):
    # A row that is not one of the paper's, passed to run_ablation: it is trained and described in the tables.
    row = AblationRow("fixed α = 1.5", "distance_only", {"loss.robust": "fixed", "loss.alpha": 1.5,
                                                          "masking.use_masking": False}, ("robust",))
    settings = tiny_settings(bench[0], "schedule.max_steps=1")
    results = run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "a"), rows=("alpha_15",),
                                          seeds=(0,), overrides=settings, panels=0), rows={"alpha_15": row})
    assert results["rows"]["alpha_15"]["label"] == "fixed α = 1.5"
    assert "| fixed α = 1.5 |" in (tmp_path / "a" / "results.md").read_text()


# -- one row's complete configuration, for syndist train (a GPU, torchrun) ---------------------------------

# The switches of the paper's Table 2 (RL, Self-Attn, SEM, Mask; FisheyeDistanceNet's four scales, L1), by hand.
PAPER_SWITCHES = {
    "fisheyedistancenet": dict(use_attention=False, use_semantic_head=False, use_semantic_guidance=False,
                               use_distance_head=True, num_scales=4, robust="l1", mask=False),
    "rl_mask": dict(use_attention=False, use_semantic_head=True, use_semantic_guidance=False, use_distance_head=True,
                    num_scales=1, robust="adaptive", mask=True),
    "syndistnet": dict(use_attention=True, use_semantic_head=True, use_semantic_guidance=True, use_distance_head=True,
                       num_scales=1, robust="adaptive", mask=True),
}


def test_written_configs_hold_each_row_s_switches(bench, tmp_path, capsys):
    out, folder = tmp_path / "ablation", tmp_path / "configs"
    argv = ["ablate", "--config", str(BASE), "--rows", *PAPER_SWITCHES, "--seeds", "0", "3", "--set",
            *tiny_settings(bench[0]), "--out", str(out), "--minutes", "2.5", "--write-configs", str(folder)]
    assert main(argv) == 0
    assert sorted(p.name for p in folder.iterdir()) == sorted(f"{n}_seed{s}.yaml" for n in PAPER_SWITCHES
                                                              for s in (0, 3))
    assert "wrote" in capsys.readouterr().out and not out.exists()  # nothing trained
    for name, switches in PAPER_SWITCHES.items():
        for seed in (0, 3):
            config = load_config(folder / f"{name}_seed{seed}.yaml")
            got = {k: getattr(config.model, k) for k in switches if k not in ("robust", "mask")}
            got.update(robust=config.loss.robust, mask=config.masking.use_masking)
            assert got == switches, name
            assert (config.run.seed, config.run.out) == (seed, str(out / "runs" / name / f"seed_{seed}"))
            assert (config.data.width, config.schedule.max_steps, config.schedule.max_minutes) == (64, 4, 2.5)


@pytest.mark.train
def test_a_written_config_trains_the_run_the_ablation_trains(ablated, tmp_path, capsys):
    # `syndist train` on the written configuration of rl, seed 0, then `syndist ablate --report`: the same
    # configuration as the ablation's own run wrote (its config.yaml), the same metrics, and a run short of
    # its schedule's end is left alone.
    import yaml

    fixture, settings, _ = ablated
    out, folder = tmp_path / "ablation", tmp_path / "configs"
    assert main(["ablate", "--config", str(BASE), "--rows", "rl", "--seeds", "0", "--set", *settings,
                 "--out", str(out), "--write-configs", str(folder)]) == 0
    written = yaml.safe_load((folder / "rl_seed0.yaml").read_text())
    trained = yaml.safe_load((run_folder(fixture, "rl", 0) / "config.yaml").read_text())
    trained["run"]["out"] = str(run_folder(out, "rl", 0))  # the one difference: where it writes
    assert written == trained
    assert main(["train", "--config", str(folder / "rl_seed0.yaml")]) == 0
    run = run_folder(out, "rl", 0)
    unfinished = run_folder(out, "rl", 1)  # as if killed after its step-2 checkpoint
    shutil.copytree(run, unfinished)
    (unfinished / "checkpoints" / "step_0000004.pt").unlink()
    capsys.readouterr()
    assert main(["ablate", "--report", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"{run}: evaluated at step 4" in err and f"{unfinished}: not finished (step 2 of 4)" in err
    assert not (unfinished / "metrics.json").exists()
    results = json.loads((out / "results.json").read_text())
    expected = json.loads((fixture / "results.json").read_text())
    assert list(results["runs"]) == ["rl"] and list(results["runs"]["rl"]) == ["0"]
    got, want = metrics_only(results["runs"]["rl"]["0"]), metrics_only(expected["runs"]["rl"]["0"])
    assert got.keys() == want.keys()
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
    assert results["baselines"] == expected["baselines"]
    assert ABLATION_ROWS["rl"].label in (out / "results.md").read_text()


@pytest.mark.train
def test_minutes_budget_reaches_the_trainer(bench, tmp_path):
    # A budget of 60 µs is over before the first update: the run stops at step 0 (max_steps would allow 4).
    results = run_ablation(_ablation(bench, tmp_path / "a", rows=("rl",), seeds=(0,), panels=0, minutes=1e-6))
    assert results["runs"]["rl"]["0"]["step"] == 0
    assert results["meta"]["invocations"][0]["base"]["schedule"]["max_minutes"] == 1e-6
    with pytest.raises(AblationError, match="minutes: expected > 0, got -1"):
        run_ablation(_ablation(bench, tmp_path / "b", rows=("rl",), minutes=-1))
    assert not (tmp_path / "b").exists()


def test_ablate_help_names_the_budget_and_the_configs(capsys):
    with pytest.raises(SystemExit):
        main(["ablate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--minutes M" in text and "schedule.max_minutes" in text
    assert "--write-configs DIR" in text and "torchrun --standalone --nproc_per_node N -m syndist.cli train" in text


# -- the pinhole (KITTI-layout) variant ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def kitti_bench(module_tmp) -> Path:
    config = dataclasses.replace(benchmark_config(module_tmp / "kitti" / "bench", layout="kitti"), sequences=4,
                                 val_sequences=1, test_sequences=1, frames=2, width=128, height=64)
    return generate_dataset(config)


def kitti_settings(root: Path, *extra: str) -> tuple[str, ...]:
    # KITTI's reader gives no camera → vehicle extrinsic, so the base's planar prior is switched off, as
    # chapter 10's pinhole command does
    return tiny_settings(root, "data.source=kitti", "model.range_kind=depth", "pose_prior=free",
                         "schedule.max_steps=2", *extra)


@pytest.mark.train
def test_kitti_layout_ablates_a_distance_only_row(kitti_bench, tmp_path):
    assert not list(kitti_bench.rglob("semantic*")) and not list(kitti_bench.rglob("motion*"))  # no such labels
    results = run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "a"), rows=("rl",), seeds=(0,),
                                          overrides=kitti_settings(kitti_bench), panels=2))
    metrics = results["runs"]["rl"]["0"]
    assert metrics["step"] == 2 and metrics["images"] == 2  # the test drive's two samples
    assert all(math.isfinite(metrics[k]) for k in ("abs_rel", "rmse", "a1"))
    assert "miou" not in metrics and "moving_abs_rel" not in metrics  # no semantic or motion labels
    assert set(results["baselines"]) == {"constant", "row_median"}
    base = results["meta"]["invocations"][0]["base"]
    assert (base["data"]["source"], base["model"]["range_kind"]) == ("kitti", "depth")
    assert not (tmp_path / "a" / "panels").exists()  # the panels are the fisheye benchmark's
    assert ABLATION_ROWS["rl"].label in (tmp_path / "a" / "results.md").read_text()


@pytest.mark.parametrize("row", ["syndistnet", "rl_mask", "segmentation_only"])
def test_kitti_layout_refuses_rows_that_need_semantic_labels(kitti_bench, tmp_path, row):
    with pytest.raises(AblationError, match=rf"row '{row}': .*data.source = 'kitti' has no semantic labels.*"
                                            r"distance-only rows: fisheyedistancenet, rl, alpha_0"):
        run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "a"), rows=("rl", row), seeds=(0,),
                                    overrides=kitti_settings(kitti_bench)))
    assert not (tmp_path / "a").exists()


def test_kitti_layout_refuses_a_distance_network(kitti_bench, tmp_path):
    with pytest.raises(AblationError, match="model.range_kind: a pinhole network predicts depth; expected 'depth'"):
        run_ablation(AblationConfig(config=str(BASE), out=str(tmp_path / "a"), rows=("rl",), seeds=(0,),
                                    overrides=kitti_settings(kitti_bench, "model.range_kind=distance")))
    assert not (tmp_path / "a").exists()


@pytest.mark.train
def test_kitti_config_trains_validates_and_evaluates_through_the_cli(kitti_bench, tmp_path, capsys):
    """configs/kitti.yaml on a KITTI-layout folder: the reader gives the depth as distance_gt, and both the
    trainer's validation and `syndist evaluate --layout kitti` measure the depth against it (80 m cap)."""
    from syndist import cli

    run = tmp_path / "run"
    assert cli.main(["train", "--config", str(BASE.parent / "kitti.yaml"), "--set", f"data.root={kitti_bench}",
                     "data.width=64", "data.height=32", "data.batch_size=2", "schedule.max_steps=1",
                     "run.eval_every=1", "run.device=cpu", "run.threads=1", "data.workers=0",
                     "model.use_attention=false", "--out", str(run)]) == 0
    logged = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert any(math.isfinite(r["eval"]["abs_rel"]) for r in logged if "eval" in r)
    out = tmp_path / "metrics.json"
    assert cli.main(["evaluate", "--checkpoint", str(run / "checkpoints" / "step_0000001.pt"), "--data",
                     str(kitti_bench), "--layout", "kitti", "--split", "test", "--baselines", "train",
                     "--out", str(out)]) == 0
    table = json.loads(out.read_text())
    assert table["model"]["images"] == table["constant"]["images"] == 2
    assert all(math.isfinite(table[m]["rmse"]) for m in ("model", "constant", "row_median"))

    def evaluate(split: str, *cap: str) -> dict:
        assert cli.main(["evaluate", "--checkpoint", str(run / "checkpoints" / "step_0000001.pt"), "--data",
                         str(kitti_bench), "--layout", "kitti", "--split", split, "--baselines", "train", *cap,
                         "--out", str(out)]) == 0
        return json.loads(out.read_text())

    # the cap is 80 m: the default gives what --max-distance 80 gives, and 40 m or 160 m give something else
    # (the drives hold depths between 40 and 80 m and beyond 80 m, which those caps count differently)
    depths = np.concatenate([cv2.imread(str(p), cv2.IMREAD_UNCHANGED).ravel() / 256.0
                             for p in kitti_bench.rglob("*.png") if "depth" in str(p.relative_to(kitti_bench))])
    assert ((depths > 40) & (depths <= 80)).any() and (depths > 80).any()
    assert evaluate("test", "--max-distance", "80") == table
    for other in ("40", "160"):
        assert evaluate("test", "--max-distance", other)["constant"]["abs_rel"] != \
            pytest.approx(table["constant"]["abs_rel"], rel=1e-6)
    # the trainer's validation after step 1 measured the step-1 checkpoint on the val split at 80 m too
    validated = next(r["eval"] for r in logged if "eval" in r and r["step"] == 1)
    at_80, at_40 = evaluate("val", "--max-distance", "80")["model"], evaluate("val", "--max-distance", "40")["model"]
    assert validated["abs_rel"] == pytest.approx(at_80["abs_rel"], rel=1e-5)
    assert validated["abs_rel"] != pytest.approx(at_40["abs_rel"], rel=1e-5)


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
    grads = [p.grad for p in trainer.objective.network.parameters() if p.grad is not None]
    assert torch.isfinite(loss) and grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)
    trainer.optimizer.zero_grad(set_to_none=True)
    record = trainer.train_step([batch])
    assert math.isfinite(record["loss"]) and trainer.step == 1
    assert all(torch.isfinite(p).all() for p in trainer.objective.parameters())


# -- the tables ----------------------------------------------------------------------------------------------

def _hand_made(folder: Path) -> dict:
    """A results folder by hand: 3 seeds of the first row, 2 of "+ RL", 1 each of the MTL baseline, segmentation
    only and fixed α = 1, and the baselines."""
    runs = {("fisheyedistancenet", 0): {"rmse": 2.0, "a1": 0.8}, ("fisheyedistancenet", 1): {"rmse": 4.0, "a1": 0.7},
            ("fisheyedistancenet", 2): {"rmse": 3.5, "a1": 0.9}, ("rl", 0): {"rmse": 2.5, "a1": 0.85},
            ("rl", 1): {"rmse": 3.0, "a1": 0.95}, ("segmentation_only", 0): {"miou": 0.5},
            ("rl_attn_mask", 0): {"rmse": 2.2, "a1": 0.9, "miou": 0.6}, ("alpha_1", 0): {"rmse": 3.3, "a1": 0.8}}
    for (name, seed), metrics in runs.items():
        path = folder / "runs" / name / f"seed_{seed}" / "metrics.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps(metrics))
    (folder / "baselines.json").write_text(json.dumps({"constant": {"rmse": 9.0, "a1": 0.1}}))
    return runs


def _markdown_table(lines: list[str], title: str) -> tuple[list[str], dict[str, dict[str, str]]]:
    """The header and the rows (by label: {column: cell}) of the Markdown table under ``### title``."""
    first = next(i for i in range(lines.index(f"### {title}"), len(lines)) if lines[i].startswith("|"))
    last = next((i for i in range(first, len(lines)) if not lines[i].startswith("|")), len(lines))
    body = lines[first:last]
    cells = [[c.strip() for c in line.strip("|").split("|")] for line in body]
    header = cells[0]
    return header, {row[0]: dict(zip(header, row)) for row in cells[2:]}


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
    fdn, rl, mtl = (ABLATION_ROWS[n].label for n in ("fisheyedistancenet", "rl", "rl_attn_mask"))
    pct = "{:+.1f} %".format

    # Table 2, in the paper's row order, each row against the row above (+ RL + Mask is missing: the MTL
    # baseline is measured against + RL, ours and the paper's alike).
    header, table2 = _markdown_table(lines, "Table 2: one contribution at a time")
    assert header == ["row", "RMSE", "δ<1.25", "mIoU", "RMSE: paper", "RMSE change: ours", "RMSE change: paper"]
    assert list(table2) == [fdn, rl, mtl, "baseline: constant"]
    assert "Change: RMSE against the row above (positive: better)." in lines
    assert table2[fdn]["RMSE"] == "3.167 ± 1.041" and table2[fdn]["RMSE: paper"] == "2.723"
    assert table2[fdn]["RMSE change: ours"] == table2[fdn]["RMSE change: paper"] == "–"  # nothing above it
    assert table2[rl]["RMSE"] == f"{2.75:.3f} ± {statistics.stdev([2.5, 3.0]):.3f}"
    assert table2[rl]["δ<1.25"] == "0.900 ± 0.071"
    assert table2[rl]["RMSE change: ours"] == pct(100 * (19 / 6 - 2.75) / (19 / 6))  # +13.2 %
    assert table2[rl]["RMSE change: paper"] == pct(100 * (2.723 - 2.316) / 2.723)  # Table 2: 2.723 m → 2.316 m, +14.9 %
    assert table2[mtl]["RMSE change: ours"] == pct(100 * (2.75 - 2.2) / 2.75) == "+20.0 %"
    assert table2[mtl]["RMSE change: paper"] == pct(100 * (2.316 - 2.128) / 2.316)  # +8.1 %
    assert table2["baseline: constant"]["RMSE"] == "9.000" and table2["baseline: constant"]["RMSE change: ours"] == ""

    # Table 1: RMSE against distance only, mIoU against segmentation only, the paper's mIoU beside ours.
    header, table1 = _markdown_table(lines, "Table 1: multi-task learning")
    assert header[-6:] == ["RMSE: paper", "RMSE change: ours", "RMSE change: paper", "mIoU: paper",
                           "mIoU change: ours", "mIoU change: paper"]
    assert "Change: RMSE against + RL (distance only); mIoU against Segmentation only (positive: better)." in lines
    seg = table1["Segmentation only"]
    assert seg["mIoU"] == "50.000" and seg["mIoU: paper"] == "76.8" and seg["mIoU change: ours"] == "–"  # one seed
    assert table1[mtl]["mIoU"] == "60.000" and table1[mtl]["mIoU: paper"] == "78.3"
    assert table1[mtl]["mIoU change: ours"] == pct(100 * (0.6 - 0.5) / 0.5) == "+20.0 %"
    assert table1[mtl]["mIoU change: paper"] == pct(100 * (78.3 - 76.8) / 76.8) == "+2.0 %"
    assert table1[mtl]["RMSE change: ours"] == "+20.0 %" and table1[mtl]["RMSE change: paper"] == "+8.1 %"
    assert table1[rl]["RMSE change: ours"] == table1[rl]["mIoU: paper"] == "–"  # the reference; no mIoU

    # Table 3: every row against the adaptive α, as the paper sets its fixed α against it.
    header, table3 = _markdown_table(lines, "Table 3: the robust loss's shape")
    assert list(table3)[:3] == [fdn, rl, "fixed α = 1"]
    alpha1 = table3["fixed α = 1"]
    assert alpha1["RMSE change: ours"] == pct(100 * (2.75 - 3.3) / 2.75) == "-20.0 %"
    assert alpha1["RMSE change: paper"] == pct(100 * (2.316 - 2.615) / 2.316) == "-12.9 %"
    assert table3[fdn]["RMSE change: ours"] == pct(100 * (2.75 - 19 / 6) / 2.75)  # -15.2 %
    assert table3[fdn]["RMSE change: paper"] == pct(100 * (2.316 - 2.723) / 2.316)  # -17.6 %
    assert table3[rl]["RMSE change: ours"] == table3[rl]["RMSE change: paper"] == "–"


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

