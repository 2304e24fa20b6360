"""What a person watches and what ends a run: TensorBoard's image panels, out of GPU memory, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from syndist import cli, train
from syndist.config import ConfigError, load_config
from syndist.pipeline import GlobalBatchSampler
from syndist.predict import SEMANTIC_COLOURS, colourise
from syndist.train import NonFiniteLossError, Trainer, TrainingOutOfMemoryError
from tests.train_helpers import tiny_overrides

pytestmark = pytest.mark.usefixtures("one_thread")


def _trainer(out, *extra):
    return Trainer(load_config(None, tiny_overrides(out, *extra)))


# -- TensorBoard: scalars and image panels --------------------------------------------------------------
def _panels(folder) -> dict[str, list[tuple[int, np.ndarray]]]:
    """Every image of the event files in ``folder``: tag → [(step, H×W×3 RGB uint8)], read by TensorBoard."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(folder), size_guidance={"images": 0, "scalars": 0})
    events.Reload()
    out = {}
    for tag in events.Tags()["images"]:
        out[tag] = []
        for event in events.Images(tag):
            bgr = cv2.imdecode(np.frombuffer(event.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)
            assert bgr.shape == (event.height, event.width, 3)
            out[tag].append((event.step, bgr[..., ::-1]))
    return out, events.Tags()["scalars"]


@pytest.mark.train
def test_tensorboard_writes_scalars_and_image_panels(tmp_path):
    # Two steps, panels at each; every pixel predicted "vehicles" and every image selected as moving: the
    # semantics panel is the vehicles' colour everywhere and μ removes every pixel.
    trainer = _trainer(tmp_path, "schedule.max_steps=2", "run.tensorboard=true", "run.image_every=1",
                       "model.use_semantic_head=true", "masking.use_masking=true", "masking.start_epoch=0")
    with torch.no_grad():
        head = trainer.objective.network.semantic_decoder.classifier
        head.bias.fill_(-100.0)
        head.bias[6] = 100.0
    trainer.masking.threshold = 2.0  # active from epoch 0; every finite IoU is below 2
    trainer.fit()
    panels, scalars = _panels(tmp_path / "tensorboard")
    assert {"train/loss", "train/images_per_s"} <= set(scalars)
    assert set(panels) == {"images/input", "images/distance", "images/semantic", "images/dynamic_mask"}
    H, W, B = 32, 64, 2  # two images of the micro-batch, side by side
    for tag, written in panels.items():
        assert [step for step, _ in written] == [1, 2], tag
        assert all(image.shape == (H, B * W, 3) for _, image in written), tag
    # the input panel is frame t of the first micro-batch, read from the dataset
    first = next(iter(GlobalBatchSampler(8, 2, 2, seed=0)))
    expected = np.concatenate([(trainer.train_set.dataset[i]["image"].permute(1, 2, 0).numpy() * 255).round()
                               for i in first], axis=1).astype(np.uint8)
    np.testing.assert_array_equal(panels["images/input"][0][1], expected)
    assert (panels["images/semantic"][0][1] == SEMANTIC_COLOURS[6]).all()
    assert (panels["images/dynamic_mask"][0][1] == 0).all()
    distance = panels["images/distance"][0][1].reshape(-1, 3).astype(float)
    palette = (colourise(np.linspace(0, 40, 4096)).astype(float))  # 0 to the evaluation cap, 40 m
    nearest = np.abs(distance[:, None, :] - palette[None, ::8, :]).sum(-1).min(1)
    assert nearest.max() <= 12  # every pixel is a colour of the distance map's scale


@pytest.mark.train
def test_image_panels_follow_the_evaluations_by_default(tmp_path):
    # run.image_every unset: at step 1 and at each evaluation (run.eval_every); no μ without masking.
    trainer = _trainer(tmp_path, "schedule.max_steps=3", "run.tensorboard=true", "run.eval_every=2")
    trainer.fit()
    panels, scalars = _panels(tmp_path / "tensorboard")
    assert set(panels) == {"images/input", "images/distance"}  # a distance-only network, no masking
    assert [step for step, _ in panels["images/distance"]] == [1, 2]
    assert "val/abs_rel" in scalars
    lines = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines if "eval" in r] == [2, 3]


def test_no_tensorboard_no_hooks(tmp_path):
    trainer = _trainer(tmp_path)
    assert trainer.tensorboard is None and trainer.panels is None
    assert not trainer.objective._forward_pre_hooks and not trainer.objective.network._forward_hooks


def test_tensorboard_missing_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # what an absent package gives: ImportError
    with pytest.raises(RuntimeError, match=r"run.tensorboard: the tensorboard package is not installed"):
        _trainer(tmp_path, "run.tensorboard=true")


def test_image_every_must_be_positive():
    with pytest.raises(ConfigError, match="run.image_every: expected ≥ 1, got 0"):
        load_config(None, ["run.image_every=0"])


# -- out of GPU memory --------------------------------------------------------------------------------
def _out_of_memory_on_call(monkeypatch, n):
    """``SynDistObjective.forward`` raises CUDA's out-of-memory error on its ``n``-th call (from 1)."""
    calls = {"n": 0}
    forward = train.SynDistObjective.forward

    def forward_or_fail(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == n:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        return forward(self, *args, **kwargs)

    monkeypatch.setattr(train.SynDistObjective, "forward", forward_or_fail)
    return calls


@pytest.mark.train
def test_out_of_memory_names_the_step_and_the_remedies_and_keeps_the_checkpoint(tmp_path, monkeypatch):
    # Batches of 4 in micro-batches of 2: the second micro-batch of step 2 fails after the first's backward.
    trainer = _trainer(tmp_path, "data.batch_size=4", "data.micro_batch_size=2", "schedule.max_steps=3",
                       "run.checkpoint_every=1")
    _out_of_memory_on_call(monkeypatch, 4)
    with pytest.raises(TrainingOutOfMemoryError) as raised:
        trainer.fit()
    message = str(raised.value)
    checkpoint = tmp_path / "checkpoints" / "step_0000001.pt"
    for part in ("step 1: out of memory on cpu in the training step", "2 image(s) of 64×32 per micro-batch",
                 "data.batch_size=4: 2 micro-batch(es) per update", f"the last checkpoint, {checkpoint}, is kept",
                 "data.micro_batch_size=1 (the same global batch of 4, in 4 accumulated micro-batches",
                 "run.precision=bf16", "run.channels_last=true", "--resume auto", "Tried to allocate 2.00 GiB"):
        assert part in message, part
    assert isinstance(raised.value.__cause__, torch.OutOfMemoryError)
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["step_0000001.pt"]
    assert train.load_checkpoint(checkpoint)["step"] == 1
    assert all(p.grad is None for p in trainer.objective.parameters())  # the half-accumulated gradients freed


@pytest.mark.train
def test_out_of_memory_in_the_command_is_a_message_and_exit_status_1(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    overrides = [o for o in tiny_overrides(run, "schedule.max_steps=1", "run.precision=bf16") if "run.out=" not in o]
    _out_of_memory_on_call(monkeypatch, 1)
    assert cli.main(["train", "--set", *overrides, "--out", str(run)]) == 1
    err = capsys.readouterr().err
    assert "syndist train: step 0: out of memory" in err and "no checkpoint was written yet" in err
    assert "run.precision=bf16" not in err and "Traceback" not in err  # already bf16: not suggested
    assert not (run / "checkpoints").exists()


@pytest.mark.train
def test_out_of_memory_in_the_evaluation_is_named(tmp_path, monkeypatch):
    trainer = _trainer(tmp_path, "schedule.max_steps=2", "run.eval_every=1", "run.checkpoint_every=1")

    def evaluate_fails(*args, **kwargs):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory")

    monkeypatch.setattr(train, "evaluate_model", evaluate_fails)
    with pytest.raises(TrainingOutOfMemoryError, match=r"step 1: out of memory on cpu in the evaluation, with 2 "):
        trainer.fit()
    assert train.latest_checkpoint(tmp_path).name == "step_0000001.pt"


# -- the progress bar ------------------------------------------------------------------------------------
@pytest.mark.train
def test_progress_bar_shows_step_loss_images_per_second_and_time_left(tmp_path, capsys):
    # With a wall-clock budget the bar's total is not the whole schedule: the time left is its own field.
    _trainer(tmp_path, "schedule.max_steps=2", "schedule.max_minutes=30").fit()
    bar = capsys.readouterr().err.split("\r")[-2]  # the last update before the bar closed
    assert "2/2" in bar and "loss=" in bar and "img_s=" in bar and "eta=" in bar, bar


# -- bad input: what the other test files leave out -------------------------------------------------------
@pytest.mark.train
def test_nan_skip_counts_and_stops_after_max_skipped_in_a_row(tmp_path, monkeypatch):
    # Non-finite losses at updates 0, 2 and 3 with run.max_skipped=1: 0 is skipped, 1 trains (the count
    # starts again), 2 is skipped, 3 is the second in a row and stops the run naming it.
    trainer = _trainer(tmp_path, "run.nan_policy=skip", "run.max_skipped=1", "schedule.max_steps=6",
                       "run.checkpoint_every=1")
    calls = {"n": 0}
    forward = train.SynDistObjective.forward

    def poisoned(self, *args, **kwargs):
        loss, terms = forward(self, *args, **kwargs)
        calls["n"] += 1
        return (loss * float("nan"), terms) if calls["n"] in (1, 3, 4) else (loss, terms)

    monkeypatch.setattr(train.SynDistObjective, "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match=r"^step 3: the loss is not finite .*step_0000003.pt$"):
        trainer.fit()
    log = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [(r["step"], "skipped" in r, "loss" in r) for r in log] == [(1, True, False), (2, False, True),
                                                                      (3, True, False)]
    assert trainer.skipped == 2 and train.load_checkpoint(train.latest_checkpoint(tmp_path))["step"] == 3


def test_calibration_without_a_field_names_the_file_and_the_key(tmp_path):
    import shutil

    from syndist.data import DatasetError
    from tests.train_helpers import tiny_dataset

    root = tmp_path / "data"
    shutil.copytree(tiny_dataset(), root)
    for path in (root / "calibration_data" / "calibration").glob("*.json"):
        calibration = json.loads(path.read_text())
        del calibration["intrinsic"]["k1"]
        path.write_text(json.dumps(calibration))
    trainer = _trainer(tmp_path / "run", f"data.root={root}", "schedule.max_steps=1")
    with pytest.raises(DatasetError, match=r"calibration/\d+_FV\.json: calibration dict: missing key 'intrinsic.k1'"):
        trainer.fit()


def test_mixed_image_sizes_in_one_batch_name_the_samples(tmp_path):
    from syndist.data import WoodScapeDataset
    from tests.train_helpers import tiny_dataset

    same = WoodScapeDataset(tiny_dataset(), "train", cameras=("FV",), size=(64, 32))
    smaller = WoodScapeDataset(tiny_dataset(), "train", cameras=("FV",), size=(32, 16))
    mixed = [same[i] for i in range(7)] + [smaller[7]]  # one sample of another size
    config = load_config(None, tiny_overrides(tmp_path, "data.batch_size=8", "schedule.max_steps=1"))
    with pytest.raises(ValueError, match=rf"^image: expected one shape .*{smaller.names[7]} is \(3, 16, 32\)"):
        Trainer(config, train_dataset=mixed, val_dataset=[]).fit()
