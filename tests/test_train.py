"""syndist.train: configuration, data order, checkpoints, exact resume, the NaN policy, threads."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest
import torch

from syndist import train
from syndist.checkpoint import CHECKPOINT_VERSION, CheckpointError, load_checkpoint, load_model, save_checkpoint
from syndist.config import ConfigError, TrainConfig, config_from_dict, load_config
from syndist.evaluation import evaluate_model, median_baselines
from syndist.losses import PhotometricLoss
from syndist.objective import init_output_distance
from syndist.pipeline import GlobalBatchSampler, SyntheticPairs
from syndist.train import NonFiniteLossError, Trainer, choose_threads, learning_rate
from tests.train_helpers import tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")


# -- configuration -----------------------------------------------------------------------------------
def test_defaults_are_the_papers():
    c = TrainConfig()
    assert (c.data.width, c.data.height, c.data.batch_size) == (512, 256, 20)
    assert (c.optim.name, c.optim.lr, c.optim.betas, c.optim.eps) == ("ranger", 1e-4, (0.95, 0.999), 1e-5)
    assert (c.schedule.epochs, c.schedule.decay_epochs, c.schedule.decay_factor) == (17, (12,), 0.1)
    assert c.optim.grad_clip_norm is None and c.init_distance is None


def test_yaml_file_and_overrides(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("optim:\n  lr: 3.0e-4\nmodel:\n  encoder_depth: 50\n  decoder_channels: [8, 16, 32, 64, 128]\n"
                    "data:\n  cameras: [FV, RV]\n", encoding="utf-8")
    c = load_config(path, ["optim.lr=1e-3", "schedule.max_steps=7", "init_distance=2", "run.tensorboard=true"])
    assert c.optim.lr == 1e-3 and c.model.encoder_depth == 50 and c.model.decoder_channels == (8, 16, 32, 64, 128)
    assert c.data.cameras == ("FV", "RV") and c.schedule.max_steps == 7 and c.init_distance == 2.0
    assert c.run.tensorboard is True
    again = config_from_dict(TrainConfig, json.loads(json.dumps(train.config_to_dict(c))))
    assert again == c


def test_json_file(tmp_path):
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"loss": {"robust": "l1"}, "schedule": {"epochs": 3}}), encoding="utf-8")
    c = load_config(path)
    assert c.loss.robust == "l1" and c.schedule.epochs == 3


@pytest.mark.parametrize("overrides, message", [
    (["optim.lrr=1"], "optim.lrr: unknown key (expected one of name, lr, betas, "),
    (["optimiser.lr=1"], "optimiser: unknown key (expected one of data, model, loss, "),
    (["optim.lr=fast"], "optim.lr: expected a number, got 'fast'"),
    (["data.batch_size=2.5"], "data.batch_size: expected an integer, got 2.5"),
    (["model.encoder_depth=true"], "model.encoder_depth: expected an integer, got True"),
    (["model.use_attention=maybe"], "model.use_attention: expected true or false, got 'maybe'"),
    (["data.root=5"], "data.root: expected a string, got 5"),
    (["optim.name=sgd"], "optim.name: expected one of 'ranger', 'adam', 'radam', got 'sgd'"),
    (["model.encoder_depth=34"], "model.encoder_depth: expected 18 or 50, got 34"),
    (["loss.robust=l3"], "loss.robust: expected one of l1, fixed, adaptive, got 'l3'"),
    (["data.width=100"], "data.width: expected a multiple of 32, got 100"),
    (["optim.betas=[0.9]"], "optim.betas: expected a list of 2, got [0.9]"),
    (["data.cameras=FV"], "data.cameras: expected a list, got 'FV'"),
    (["model=3"], "model: expected a mapping of SynDistNetConfig's fields, got 3"),
    (["optim.lr"], "--set 'optim.lr': expected key=value, e.g. optim.lr=3e-4"),
    (["optim.lr=1", "optim.lr.x=2"], "optim.lr: not a section, cannot set optim.lr.x"),
    (["data.batch_size=0"], "data.batch_size: expected ≥ 1, got 0"),
    (["data.batch_size=4", "data.micro_batch_size=5"],
     "data.micro_batch_size: expected 1 to data.batch_size = 4, got 5"),
    (["data.source=woodscape"], "data.root: expected the dataset folder for data.source = 'woodscape', got None"),
    (["schedule.epochs=0"], "schedule.epochs: expected ≥ 1, got 0"),
    (["optim.lr=-1"], "optim.lr: expected > 0, got -1"),
    (["optim.weighting_lr=0"], "optim.weighting_lr: expected > 0, got 0"),
    (["init_distance=500"], "init_distance: expected between model.min_range and model.max_range (0.1, 100.0), "
                            "got 500.0"),
])
def test_bad_configuration_names_the_key(overrides, message):
    with pytest.raises(ConfigError) as error:
        load_config(None, overrides)
    assert str(error.value).startswith(message), str(error.value)


@pytest.mark.parametrize("name, text, message", [
    ("run.yaml", "optim: [lr: 1", "not valid YAML (while parsing a flow sequence"),
    ("run.json", "{\"optim\": ", "not valid JSON (Expecting value: line 1 column 11 (char 10))"),
    ("run.yaml", "- optim\n- model\n", "expected a mapping of sections, got list"),
])
def test_unreadable_configuration_files_are_named(tmp_path, name, text, message):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ConfigError) as error:
        load_config(path)
    assert str(error.value).startswith(f"{path}: {message}"), str(error.value)


def test_a_field_of_a_type_the_reader_does_not_know_is_named():
    @dataclasses.dataclass(frozen=True)
    class Odd:
        value: complex = 0j

    with pytest.raises(ConfigError, match="^odd.value: cannot read a value of type complex$"):
        config_from_dict(Odd, {"value": 1}, prefix="odd.")


def test_cuda_asked_for_without_cuda_is_named(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RuntimeError, match=r"^run.device: 'cuda' asked for, but torch.cuda.is_available\(\) is False$"):
        train.setup_distributed("cuda")


def test_evaluation_inputs_without_ground_truth_are_named():
    batch = {"image": torch.rand(1, 3, 32, 64)}
    # no ground truth (the public WoodScape release): nothing to measure the distance against, and said so
    assert evaluate_model(None, [batch], 40.0, predict=lambda b: torch.ones(1, 1, 32, 64)) == {
        "images": 1, "images_without_distance_gt": 1}
    with pytest.raises(ValueError, match="^dataset: expected samples with distance_gt to fit the baselines$"):
        median_baselines([batch], 40.0)
    with pytest.raises(ValueError, match="^count: expected ≥ 1 samples, got 0$"):
        SyntheticPairs(0, 64, 32)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="no such configuration file"):
        load_config(tmp_path / "nope.yaml")


def test_shipped_configs_load():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    names = sorted(p.name for p in root.glob("*.yaml"))
    assert {"woodscape.yaml", "kitti.yaml", "laptop.yaml"} <= set(names)
    woodscape = load_config(root / "woodscape.yaml", ["data.root=/data/woodscape"])
    assert (woodscape.data.width, woodscape.data.height, woodscape.data.batch_size) == (512, 256, 20)
    assert woodscape.optim == TrainConfig().optim and woodscape.schedule == TrainConfig().schedule
    kitti = load_config(root / "kitti.yaml", ["data.root=/data/kitti"])
    assert (kitti.data.width, kitti.data.height, kitti.model.range_kind) == (640, 192, "depth")
    load_config(root / "laptop.yaml")


# -- schedule, data order, threads -------------------------------------------------------------------
def test_learning_rate_schedule_is_the_papers():
    c = TrainConfig()
    per_epoch = 10
    assert learning_rate(c, 0, per_epoch) == 1e-4
    assert learning_rate(c, 12 * per_epoch - 1, per_epoch) == 1e-4
    assert learning_rate(c, 12 * per_epoch, per_epoch) == pytest.approx(1e-5, rel=1e-12, abs=0)
    warm = dataclasses.replace(c, schedule=dataclasses.replace(c.schedule, warmup_steps=4))
    assert learning_rate(warm, 1, per_epoch) == pytest.approx(0.5e-4, rel=1e-12, abs=0)


def test_global_batch_sampler_does_not_depend_on_processes():
    one = list(GlobalBatchSampler(20, batch_size=8, micro_batch_size=2, seed=3))  # 4 micro-batches per update
    two = [list(GlobalBatchSampler(20, 8, 2, rank=r, world_size=2, seed=3)) for r in range(2)]
    assert len(one) == 2 * 4 and all(len(m) == 2 for m in one)
    for update in range(2):
        mine = one[4 * update: 4 * update + 4]
        assert mine[:2] == two[0][2 * update: 2 * update + 2] and mine[2:] == two[1][2 * update: 2 * update + 2]
    flat = [i for m in one for i in m]
    assert len(set(flat)) == 16  # no repeats in an epoch; 4 samples of the 20 left for the partial batch
    resumed = GlobalBatchSampler(20, 8, 2, seed=3)
    resumed.set_epoch(0, start=1)
    assert list(resumed) == one[4:]


def test_global_batch_sampler_rejects_uneven_split():
    with pytest.raises(ValueError, match=r"^data.batch_size: expected a multiple of micro_batch_size × processes = "
                                         r"2 × 2, got 6$"):
        GlobalBatchSampler(20, batch_size=6, micro_batch_size=2, world_size=2)
    with pytest.raises(ValueError, match="^data.batch_size: expected at most the 3 samples of the split, got 4$"):
        GlobalBatchSampler(3, batch_size=4, micro_batch_size=2)


@pytest.mark.parametrize("cores", [1, 2, 4, 8, 16, 64])
@pytest.mark.parametrize("processes", [1, 2, 4])
@pytest.mark.parametrize("cuda", [False, True])
def test_threads_and_workers_never_oversubscribe(cores, processes, cuda, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    threads, workers = choose_threads(cores=cores, local_processes=processes, cuda=cuda)
    assert threads >= 1 and workers >= 0
    assert (threads + workers) * processes <= max(cores, processes)


def test_threads_explicit_and_environment(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert choose_threads(cores=8) == (3, 5)
    assert choose_threads(threads=2, workers=1, cores=8) == (2, 1)
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert choose_threads(cores=2) == (2, 0)  # a laptop's two cores: no worker steals the network's


def test_threads_leave_the_busy_cores(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    assert choose_threads(cores=2, load=0.2) == (2, 0)
    assert choose_threads(cores=2, load=1.6) == (1, 0)  # another program keeps a core busy
    assert choose_threads(cores=2, load=9.0) == (1, 0)  # never fewer than one
    assert sum(choose_threads(cores=16, load=8.0)) == 8  # threads + workers on the 8 idle cores
    assert choose_threads(threads=2, cores=2, load=9.0)[0] == 2  # an explicit choice is kept


def test_init_output_distance_closed_form():
    from syndist.models.syndistnet import SynDistNet, SynDistNetConfig

    for kind in ("distance", "depth"):
        model = SynDistNet(SynDistNetConfig(use_attention=False, use_semantic_head=False,
                                            use_semantic_guidance=False, range_kind=kind))
        init_output_distance(model, 2.0)
        for head in model.distance_decoder.heads:
            torch.nn.init.zeros_(head.weight)  # only the bias left: D is the closed form's 2 m everywhere
        out = model(torch.rand(1, 3, 64, 64))["distance"]
        torch.testing.assert_close(out, torch.full_like(out, 2.0), atol=1e-5, rtol=1e-5)


# -- checkpoints ------------------------------------------------------------------------------------
def test_checkpoint_round_trip_loads_with_weights_only(tmp_path):
    path = save_checkpoint(tmp_path / "a.pt", {"step": 3, "weights": {"w": torch.arange(4.0)}, "config": {"x": [1]}})
    assert torch.load(path, weights_only=True)["step"] == 3
    state = load_checkpoint(path)
    assert torch.equal(state["weights"]["w"], torch.arange(4.0)) and state["version"] == CHECKPOINT_VERSION
    assert not list(tmp_path.glob(".*tmp"))


def test_truncated_and_foreign_checkpoints_are_clear_errors(tmp_path):
    good = save_checkpoint(tmp_path / "good.pt", {"step": 1})
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.pt: not a readable checkpoint"):
        load_checkpoint(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"model": torch.zeros(1)}, foreign)
    with pytest.raises(CheckpointError, match="not a syndist checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_a_checkpoint_whose_configuration_does_not_load_is_named(tmp_path):
    from tests.train_helpers import tiny_weights

    config, weights = tiny_weights()
    broken = {**config, "model": {**config["model"], "encoder_depth": 34}}
    path = save_checkpoint(tmp_path / "depth34.pt", {"config": broken, "objective": weights})
    with pytest.raises(CheckpointError, match=f"^{re.escape(str(path))}: its configuration does not load: "
                                              "model.encoder_depth: expected 18 or 50, got 34$"):
        load_model(path)
    without_weights = save_checkpoint(tmp_path / "no_weights.pt", {"config": config})
    with pytest.raises(CheckpointError, match=rf"^{re.escape(str(without_weights))}: no 'objective' \(the network's "
                                              r"weights\); not a checkpoint written by syndist train$"):
        load_model(without_weights)


def test_failed_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "ckpt.pt", {"step": 1})
    before = path.read_bytes()

    def broken_save(obj, file, *args, **kwargs):
        file.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"step": 2})
    assert path.read_bytes() == before and not list(tmp_path.glob(".*tmp"))


# -- training: exact resume, the NaN policy ---------------------------------------------------------
def _trainer(out, *extra):
    return Trainer(load_config(None, tiny_overrides(out, *extra)))


@pytest.mark.train
def test_two_steps_save_resume_two_steps_equals_four_steps(tmp_path):
    straight = _trainer(tmp_path / "straight", "schedule.max_steps=4")
    straight.fit()
    first = _trainer(tmp_path / "split", "schedule.max_steps=2")
    first.fit()
    checkpoint = train.latest_checkpoint(tmp_path / "split")
    assert checkpoint is not None and checkpoint.name == "step_0000002.pt"
    second = _trainer(tmp_path / "split", "schedule.max_steps=4")
    second.resume("auto")
    assert second.step == 2 and second.batch_in_epoch == 2  # mid-epoch: 8 samples, batches of 2
    second.fit()
    a, b = straight.objective.state_dict(), second.objective.state_dict()
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    slow_a, slow_b = straight.optimizer.state_dict()["slow"], second.optimizer.state_dict()["slow"]
    assert all(torch.equal(x, y) for ga, gb in zip(slow_a, slow_b) for x, y in zip(ga, gb))
    log = [json.loads(line) for line in (tmp_path / "split" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2, 3, 4]


@pytest.mark.train
def test_wall_clock_budget_counts_the_time_before_a_resume(tmp_path):
    """A resumed run's ``schedule.max_minutes`` is the whole training's: the checkpoint carries its time on."""
    first = _trainer(tmp_path, "schedule.max_steps=2")
    first.fit()
    spent = load_checkpoint(train.latest_checkpoint(tmp_path))["seconds"]
    assert spent > 0
    # a budget of half the time already trained: the resumed run stops before its first step
    second = _trainer(tmp_path, "schedule.max_steps=4", f"schedule.max_minutes={spent / 120}")
    second.resume("auto")
    assert second.fit()["step"] == 2
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "loss" in r] == [1, 2]
    # without a budget it trains on, and its time adds to the first run's
    third = _trainer(tmp_path, "schedule.max_steps=3")
    third.resume("auto")
    result = third.fit()
    assert result["step"] == 3 and result["seconds"] > spent
    assert spent < load_checkpoint(train.latest_checkpoint(tmp_path))["seconds"] <= result["seconds"]


@pytest.mark.train
def test_nan_loss_stops_naming_the_step_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    trainer = _trainer(tmp_path, "schedule.max_steps=3", "run.checkpoint_every=1")
    calls = {"n": 0}
    forward = train.SynDistObjective.forward

    def poisoned(self, *args, **kwargs):
        loss, terms = forward(self, *args, **kwargs)
        calls["n"] += 1
        return (loss * float("nan"), terms) if calls["n"] == 2 else (loss, terms)

    monkeypatch.setattr(train.SynDistObjective, "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"step 1: the loss is not finite .*step_0000001.pt"):
        trainer.fit()
    assert train.latest_checkpoint(tmp_path).name == "step_0000001.pt"
    load_checkpoint(train.latest_checkpoint(tmp_path))


def test_nan_loss_skip_policy_leaves_the_weights(tmp_path, monkeypatch):
    trainer = _trainer(tmp_path, "run.nan_policy=skip")
    batches = next(trainer.batches())
    before = {k: v.detach().clone() for k, v in trainer.objective.named_parameters()}  # not BN's running stats
    forward = train.SynDistObjective.forward
    monkeypatch.setattr(train.SynDistObjective, "forward",
                        lambda self, *a, **k: (forward(self, *a, **k)[0] * float("inf"), {}))
    record = trainer.train_step(batches)
    assert record == {"skipped": 1.0} and trainer.skipped == 1
    after = dict(trainer.objective.named_parameters())
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_missing_dataset_and_empty_split_are_clear(tmp_path):
    from syndist.data import DatasetError

    with pytest.raises(DatasetError, match="no such dataset folder"):
        Trainer(load_config(None, tiny_overrides(tmp_path, f"data.root={tmp_path / 'nowhere'}")))
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(DatasetError, match="no samples"):
        Trainer(load_config(None, tiny_overrides(tmp_path, f"data.train_split={tmp_path / 'empty.txt'}")))


def test_full_model_step_reaches_every_parameter(tmp_path):
    # SynDistNet with attention, both heads, guidance and uncertainty weighting: every parameter gets a
    # gradient (DistributedDataParallel needs it), the loss is finite, and σ and α are among the parameters.
    trainer = _trainer(tmp_path, "model.use_attention=true", "model.use_semantic_head=true",
                       "model.use_semantic_guidance=true")
    batch = next(trainer.batches())[0]
    loss, terms = trainer.objective(batch)
    loss.backward()
    assert torch.isfinite(loss) and {"photometric", "smoothness", "consistency", "semantic"} <= set(terms)
    missing = [name for name, p in trainer.objective.named_parameters() if p.requires_grad and p.grad is None]
    assert missing == []
    names = [name for name, _ in trainer.objective.named_parameters()]
    assert "weighting.log_variance" in names and "photometric.adaptive.alpha_logit" in names


def test_dynamic_mask_reaches_the_photometric_loss(tmp_path, monkeypatch):
    # With every image selected as moving, the photometric loss of target t gets chapter 07's μ: false on
    # the pixels the network labels dynamic (classes 4-8) in frame t; with none selected, all true.
    trainer = _trainer(tmp_path, "model.use_semantic_head=true", "masking.use_masking=true",
                       "masking.start_epoch=1")
    batch = next(trainer.batches())[0]
    masks = []
    forward = PhotometricLoss.forward
    monkeypatch.setattr(PhotometricLoss, "forward",
                        lambda self, *a, **k: masks.append(k.get("mask")) or forward(self, *a, **k))
    with torch.no_grad():
        head = trainer.objective.network.semantic_decoder.classifier
        head.bias.copy_(torch.arange(10.0) * 0 - 100)
        head.bias[6] = 100.0  # every pixel predicted "vehicles"
    masking = trainer.masking
    masking.epoch, masking.threshold = 1, 2.0  # active; every finite IoU is below 2
    trainer.objective(batch, masking=masking)
    assert masks[0] is not None and not masks[0].any()  # all dynamic, all selected: nothing left
    masks.clear()
    masking.threshold = -1.0  # nothing selected
    trainer.objective(batch, masking=masking)
    assert masks[0].all()
    assert len(masking.log) == 2 * len(batch["image"])  # select logged each image's IoU, twice
