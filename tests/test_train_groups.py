"""The optimiser's parameter groups (σ, α and c at their own rates), the dynamic mask μ over every source
frame, and the mask's statistics in the training log (chapter 09, appendix F)."""

from __future__ import annotations

import functools
import json
import math

import pytest
import torch
from train_helpers import tiny_overrides

from syndist.checkpoint import regroup_optimizer_state
from syndist.config import load_config
from syndist.masking import DYNAMIC_CLASSES, MovingObjectMasking
from syndist.mtl import optimal_sigma
from syndist.objective import SynDistObjective
from syndist.train import Trainer, build_optimizer, learning_rate, parameter_groups

MTL = ["model.use_semantic_head=true", "loss.robust=adaptive", "loss.learn_scale=true"]


def _groups(config):
    objective = SynDistObjective(config)
    return objective, {g["name"]: g for g in parameter_groups(objective, config.optim)}


def test_sigma_alpha_and_c_have_their_own_groups_and_rates(tmp_path):
    config = load_config(None, tiny_overrides(tmp_path, *MTL, "optim.weighting_lr=0.02", "optim.robust_lr=0.03"))
    objective, groups = _groups(config)
    assert set(groups) == {"network", "weighting", "robust"}
    assert groups["weighting"]["params"] == [objective.weighting.log_variance]
    robust = objective.photometric.adaptive
    assert {id(p) for p in groups["robust"]["params"]} == {id(robust.alpha_logit), id(robust.scale_logit)}
    assert groups["weighting"]["base_lr"] == 0.02 and groups["robust"]["base_lr"] == 0.03
    assert groups["network"]["base_lr"] == config.optim.lr
    # every trainable parameter in exactly one group
    grouped = [id(p) for g in groups.values() for p in g["params"]]
    assert sorted(grouped) == sorted(id(p) for p in objective.parameters() if p.requires_grad)
    assert len(set(grouped)) == len(grouped)


def test_none_gives_the_network_rate_the_papers_single_rate(tmp_path):
    config = load_config(None, tiny_overrides(tmp_path, *MTL, "optim.weighting_lr=null", "optim.robust_lr=null"))
    _, groups = _groups(config)
    assert {g["base_lr"] for g in groups.values()} == {config.optim.lr}


def test_every_group_follows_the_schedules_decay(tmp_path):
    config = load_config(None, tiny_overrides(tmp_path, *MTL, "schedule.decay_epochs=[1]", "schedule.decay_factor=0.1",
                                              "optim.weighting_lr=0.02"))
    assert learning_rate(config, 0, 10, 0.02) == pytest.approx(0.02)
    assert learning_rate(config, 10, 10, 0.02) == pytest.approx(0.002)
    assert learning_rate(config, 10, 10) == pytest.approx(config.optim.lr * 0.1)


def test_a_non_positive_group_rate_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"optim.weighting_lr: expected > 0, got 0.0"):
        load_config(None, tiny_overrides(tmp_path, *MTL, "optim.weighting_lr=0.0"))
    with pytest.raises(ValueError, match=r"optim.robust_lr: expected > 0, got -1.0"):
        load_config(None, tiny_overrides(tmp_path, *MTL, "optim.robust_lr=-1.0"))


@pytest.mark.parametrize("name", ["ranger", "adam"])
def test_one_group_state_is_regrouped_exactly(tmp_path, name):
    """A state saved with every parameter in one group (older checkpoints) loads into the three groups:
    each parameter keeps its own moments (and Lookahead's slow weight)."""
    config = load_config(None, tiny_overrides(tmp_path, *MTL, f"optim.name={name}"))
    objective = SynDistObjective(config)
    params = [p for p in objective.parameters() if p.requires_grad]
    old = build_optimizer(config.optim, params)
    for p in params:
        p.grad = torch.randn_like(p)
    old.step()
    saved = old.state_dict()
    new = build_optimizer(config.optim, parameter_groups(objective, config.optim))
    new.load_state_dict(regroup_optimizer_state(saved, new, objective))
    inner_old = old.optimizer if name == "ranger" else old
    inner_new = new.optimizer if name == "ranger" else new
    for p in params:
        for key, value in inner_old.state[p].items():
            assert torch.equal(torch.as_tensor(inner_new.state[p][key]), torch.as_tensor(value)), key
    assert [g["name"] for g in new.param_groups] == ["network", "weighting", "robust"]
    if name == "ranger":
        slow_old = {id(p): phi for p, phi in zip(params, old.slow[0])}
        for group, slow in zip(new.param_groups, new.slow):
            for p, phi in zip(group["params"], slow):
                assert torch.equal(phi, slow_old[id(p)])


@pytest.mark.train
def test_resume_keeps_the_groups_and_their_rates(tmp_path):
    overrides = tiny_overrides(tmp_path / "run", *MTL, "schedule.max_steps=2", "optim.weighting_lr=0.05",
                               "run.checkpoint_every=1")
    trainer = Trainer(load_config(None, overrides))
    trainer.fit()
    state = trainer.state_dict()
    again = Trainer(load_config(None, overrides))
    again.load_state_dict(state)
    assert [(g["name"], g["base_lr"]) for g in again.optimizer.param_groups] == \
        [(g["name"], g["base_lr"]) for g in trainer.optimizer.param_groups]
    assert dict(again.optimizer.param_groups[1])["base_lr"] == 0.05


# -- σ learns with its own rate, and not with the network's ---------------------------------------------------
FIXED_LOSSES = {"distance": 0.1, "semantic": 3.0}  # optima σ ≈ 0.54 and 2.1, both far from the initial 1


@functools.lru_cache(maxsize=1)
def _cached_items(root: str) -> tuple:
    from syndist.config import DataConfig
    from syndist.pipeline import build_dataset

    dataset = build_dataset(DataConfig(source="synthetic", root=root, width=64, height=32, cameras=("FV",)), "train")
    return tuple(dataset[i] for i in range(len(dataset)))


def _cached_samples(config) -> list:
    """The tiny training split read once: the σ test measures the optimiser, not PNG decoding."""
    return list(_cached_items(config.data.root))


def _train_sigma_alone(tmp_path, weighting_lr, steps: int) -> dict[str, float]:
    """The real Trainer, whose objective returns the uncertainty weighting of two constant losses: only σ
    has a gradient."""
    config = load_config(None, tiny_overrides(tmp_path, *MTL, f"schedule.max_steps={steps}", "schedule.epochs=1000",
                                              "schedule.decay_epochs=[]", "optim.name=adam", "optim.lr=1e-4",
                                              f"optim.weighting_lr={json.dumps(weighting_lr)}", "run.log_every=1000",
                                              "run.checkpoint_every=100000"))
    trainer = Trainer(config, train_dataset=_cached_samples(config), val_dataset=[])
    weighting = trainer.objective.weighting

    def forward(batch, masking=None, generator=None):
        losses = {k: torch.tensor(v) for k, v in FIXED_LOSSES.items()}
        loss = weighting(losses)
        return loss, {"loss": loss.detach()}

    trainer.objective.forward = forward
    trainer.fit()
    return {k: float(v) for k, v in weighting.sigmas().items()}


@pytest.mark.train
def test_sigma_reaches_its_optimum_with_its_own_rate_and_not_with_the_networks(tmp_path):
    optimum = {k: float(optimal_sigma(torch.tensor(v), "paper")) for k, v in FIXED_LOSSES.items()}
    own = _train_sigma_alone(tmp_path / "own", 1e-2, 300)  # the default optim.weighting_lr
    shared = _train_sigma_alone(tmp_path / "shared", None, 300)
    for task, best in optimum.items():
        assert abs(own[task] - best) / best < 0.2, (task, own[task], best)
        assert abs(shared[task] - best) / best > 0.2, (task, shared[task], best)
        assert abs(math.log(shared[task] ** 2)) <= 300 * 1e-4 * 1.01  # Adam's bound: |Δ log σ²| ≲ lr per step


# -- μ over every source frame ------------------------------------------------------------------------------
def test_static_pixels_mask_objects_warped_from_both_sources(tmp_path, monkeypatch):
    """The training step's μ against a brute-force loop over pixels and sources: a pixel is kept when it is
    dynamic in the target and in no valid warped source (t−1 and t+1)."""
    import syndist.objective as objective_module

    config = load_config(None, tiny_overrides(tmp_path, *MTL))
    objective = SynDistObjective(config)
    B, H, W = 2, 4, 5
    g = torch.Generator().manual_seed(0)
    labels = {k: torch.randint(0, 10, (B, H, W), generator=g) for k in ("t", "prev", "next")}
    valid = {k: torch.rand(B, 1, H, W, generator=g) > 0.3 for k in ("prev", "next")}
    calls = []

    def fake_warp(source, distance, T, camera):
        key = "prev" if float(T[0, 0, 0]) == 1.0 else "next"  # poses[0] is the identity, poses[2] twice it
        calls.append(key)
        return labels[key], valid[key]

    monkeypatch.setattr(objective_module, "warp_labels", fake_warp)
    monkeypatch.setattr(objective_module, "segmentation_labels", lambda logits: logits)
    poses = {0: torch.eye(4).expand(B, 4, 4).clone(), 2: 2 * torch.eye(4).expand(B, 4, 4)}
    masking = MovingObjectMasking(epsilon=1.0, start_epoch=0)
    masking.threshold = 2.0  # every image with a dynamic pixel is selected
    objective.network.forward = lambda x: {"semantic": labels["next"]}  # frame t+1's segmentation
    keep = objective._static_pixels(masking, torch.cat([labels["t"], labels["prev"]]), {}, [None] * 3,
                                    torch.ones(B, 1, H, W), poses, None, 1, B)
    assert calls == ["prev", "next"]
    dynamic = set(DYNAMIC_CLASSES)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                moving = int(labels["t"][b, i, j]) in dynamic
                for key in ("prev", "next"):
                    moving |= bool(valid[key][b, 0, i, j]) and int(labels[key][b, i, j]) in dynamic
                assert bool(keep[b, 0, i, j]) == (not moving), (b, i, j)


@pytest.mark.train
def test_the_log_says_what_the_mask_removed_each_epoch(tmp_path):
    overrides = tiny_overrides(tmp_path, *MTL, "masking.use_masking=true", "masking.start_epoch=1",
                               "masking.epsilon=1.0", "masking.ground_truth_labels=true", "schedule.max_steps=10",
                               "run.checkpoint_every=100000")
    trainer = Trainer(load_config(None, overrides))
    trainer.fit()
    records = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    epochs = [r["mask"] for r in records if "mask" in r]
    per_epoch = trainer.sampler.batches_per_epoch
    assert len(epochs) == math.ceil(10 / per_epoch)
    assert not epochs[0]["active"] and epochs[0]["pixels"] == 0.0  # epoch 0 only collects the IoUs
    # an epoch's shares are the means of its steps' shares (log_every = 1: every step is in the log)
    for e, summary in enumerate(epochs):
        mine = [r for r in steps if r["epoch"] == e]
        assert summary["updates"] == len(mine)
        assert summary["pixels"] == pytest.approx(sum(r.get("mask_pixels", 0.0) for r in mine) / len(mine))
        assert summary["images"] == pytest.approx(sum(r.get("mask_images", 0.0) for r in mine) / len(mine))
    assert epochs[-1]["partial"] == (10 % per_epoch != 0)
    for r in steps:
        if "mask_pixels" in r:
            assert 0.0 <= r["mask_pixels"] <= r["mask_images"] <= 1.0
