"""Chapter 10's statistics: Student's t, the paired change and its verdict, and what a run's log says."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from syndist.ablation import (
    ABLATION_ROWS,
    ABLATION_STEPS,
    collect_results,
    decide,
    paired_change,
    run_dynamics,
    step_results,
    t_quantile,
)
from syndist.mtl import optimal_sigma

# 97.5 % quantiles of Student's t, from a printed table (Fisher and Yates's, three decimals)
T_TABLE = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 8: 2.306, 10: 2.228, 20: 2.086, 30: 2.042}


@pytest.mark.parametrize("df", sorted(T_TABLE))
def test_t_quantile_matches_the_printed_table(df):
    assert t_quantile(0.975, df) == pytest.approx(T_TABLE[df], abs=6e-4)


def test_t_quantile_tends_to_the_normal_and_refuses_nonsense():
    normal = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(0.975, dtype=torch.float64)))
    assert t_quantile(0.975, 2000) == pytest.approx(normal, abs=2e-3)
    with pytest.raises(ValueError, match=r"t_quantile: expected 0.5 < p < 1 and df ≥ 1, got p = 0.3, df = 3"):
        t_quantile(0.3, 3)
    with pytest.raises(ValueError, match=r"got p = 0.9, df = 0"):
        t_quantile(0.9, 0)


def _runs(reference, row, key="rmse"):
    return {"a": {str(s): {key: v} for s, v in enumerate(reference)},
            "b": {str(s): {key: v} for s, v in enumerate(row)}}


def test_paired_change_is_the_t_interval_of_the_per_seed_differences():
    reference, row = [5.0, 5.4, 4.9, 5.1], [4.6, 5.2, 4.8, 4.5]
    change = paired_change(_runs(reference, row), "a", "b", "rmse")
    d = np.array(row) - np.array(reference)
    half = 3.182 * d.std(ddof=1) / 2  # t(0.975, 3) · s / √4
    assert change["n"] == 4 and change["mean"] == pytest.approx(d.mean())
    assert change["half_width"] == pytest.approx(half, rel=2e-4)
    assert change["low"] == pytest.approx(d.mean() - half, rel=2e-4)
    assert change["per_seed"] == {str(k): pytest.approx(v) for k, v in enumerate(d)}


def test_paired_change_uses_only_the_seeds_both_rows_have():
    runs = {"a": {"0": {"rmse": 1.0}, "1": {"rmse": 2.0}}, "b": {"1": {"rmse": 1.5}, "2": {"rmse": 9.0}}}
    change = paired_change(runs, "a", "b", "rmse")
    assert change["n"] == 1 and change["mean"] == pytest.approx(-0.5) and math.isinf(change["half_width"])
    assert paired_change(runs, "a", "missing", "rmse") is None


@pytest.mark.parametrize("row, paper, verdict", [
    ([4.0, 4.1, 4.0], -0.3, "confirms"),       # clearly lower, and the paper lowered it too
    ([4.0, 4.1, 4.0], +0.3, "refutes"),
    ([4.0, 4.1, 4.0], None, "better"),          # a step the paper did not measure
    ([5.4, 5.5, 5.4], None, "worse"),
    ([5.01, 4.99, 5.0], -0.3, "negligible"),    # includes zero, narrower than ±3 %
    ([6.0, 4.0, 5.1], -0.3, "undecided"),
])
def test_decide(row, paper, verdict):
    reference = [5.0, 5.0, 5.0]
    change = paired_change(_runs(reference, row), "a", "b", "rmse")
    decided = decide(change, float(np.mean(row)), paper)
    assert decided["verdict"] == verdict
    if verdict == "undecided":  # the fewest seeds whose interval, at today's mean and spread, decides it
        target = 0.03 * float(np.mean(row))
        differences = np.subtract(row, reference)
        spread, goal = differences.std(ddof=1), max(target, abs(differences.mean()))
        m = decided["seeds_needed"]

        def half_width(k):
            return t_quantile(0.975, k - 1) * spread / math.sqrt(k)  # checked against T_TABLE above

        assert half_width(m) <= goal < half_width(m - 1), (m, half_width(m), goal)


def test_every_step_names_rows_that_exist():
    for step in ABLATION_STEPS.values():
        assert step.reference in ABLATION_ROWS and step.row in ABLATION_ROWS


def test_step_results_read_the_papers_direction_from_its_rows():
    runs = {"rl_attn_sem": {str(s): {"rmse": 3.0} for s in range(3)},
            "syndistnet": {str(s): {"rmse": 2.5 + 0.01 * s} for s in range(3)}}
    mask = step_results(runs)["mask"]
    assert mask["paper_rmse_change"] == pytest.approx(1.714 - 1.976)
    assert mask["verdict"] == "confirms"
    assert step_results(runs)["attention"]["verdict"] == "not run"


def _write_run(folder, steps, losses, mask_epochs):
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text("mtl:\n  form: paper\n")
    lines = []
    for k, step in enumerate(steps):
        lines.append({"step": step, "epoch": 0, "loss": 1.0, "distance": losses[k][0], "semantic": losses[k][1],
                      "sigma_distance": 1.0 - 0.01 * k, "sigma_semantic": 1.0 + 0.01 * k, "alpha": 1.0 - 0.02 * k,
                      "scale": 0.01})
    lines += [{"step": steps[-1], "epoch": e, "mask": m} for e, m in enumerate(mask_epochs)]
    (folder / "log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))


def test_run_dynamics_reads_the_final_parameters_their_optima_and_the_mask(tmp_path):
    steps = list(range(10, 210, 10))  # 20 logged steps: the last tenth is the last two
    losses = [(0.1 + 0.01 * k, 2.0 + 0.1 * k) for k in range(20)]
    masks = [{"pixels": 0.0, "images": 0.0, "active": False}, {"pixels": 0.02, "images": 0.1, "active": True},
             {"pixels": 0.04, "images": 0.3, "active": True}]
    _write_run(tmp_path / "run", steps, losses, masks)
    dyn = run_dynamics(tmp_path / "run")
    assert dyn["sigma"] == {"distance": pytest.approx(0.81), "semantic": pytest.approx(1.19)}
    expected = float(optimal_sigma(torch.tensor((losses[18][0] + losses[19][0]) / 2), "paper"))
    assert dyn["sigma_optimum"]["distance"] == pytest.approx(expected)
    assert dyn["alpha"] == pytest.approx(0.62) and dyn["scale"] == 0.01
    assert dyn["mask_pixels"] == pytest.approx(0.03) and dyn["mask_images"] == pytest.approx(0.2)
    assert [e["epoch"] for e in dyn["mask_epochs"]] == [0, 1, 2]
    assert dyn["trajectory"]["step"] == steps and len(dyn["trajectory"]["alpha"]) == 20
    assert run_dynamics(tmp_path / "nothing") == {}


def test_collect_results_carries_dynamics_and_steps(tmp_path):
    for name, rmse in (("rl_attn_sem", 3.0), ("syndistnet", 2.0)):
        for seed in range(2):
            run = tmp_path / "runs" / name / f"seed_{seed}"
            _write_run(run, [10, 20], [(0.1, 2.0), (0.1, 2.0)], [])
            (run / "metrics.json").write_text(json.dumps({"rmse": rmse + 0.1 * seed}))
    results = collect_results(tmp_path)
    assert set(results["dynamics"]["syndistnet"]) == {"0", "1"}
    assert results["steps"]["mask"]["changes"]["rmse"]["mean"] == pytest.approx(-1.0)
