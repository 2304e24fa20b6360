"""What a person watches and what ends a run: TensorBoard's image panels, out of GPU memory, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from syndist import cli, train
from syndist.train import (
    SEMANTIC_COLOURS,
    GlobalBatchSampler,
    NonFiniteLossError,
    Trainer,
    TrainingOutOfMemoryError,
    load_config,
)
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


def test_tensorboard_writes_scalars_and_image_panels(tmp_path):
    # Two steps, panels at each; every pixel predicted "vehicles" and every image selected as moving: the
    # semantics panel is the vehicles' colour everywhere and μ removes every pixel.
    trainer = _trainer(tmp_path, "schedule.max_steps=2", "run.tensorboard=true", "run.image_every=1",
                       "model.use_semantic_head=true", "masking.use_masking=true", "masking.start_epoch=0")
    with torch.no_grad():
        head = trainer.objective.depth.semantic_decoder.classifier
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
    palette = (train.colourise(np.linspace(0, 40, 4096)).astype(float))  # 0 to the evaluation cap, 40 m
    nearest = np.abs(distance[:, None, :] - palette[None, ::8, :]).sum(-1).min(1)
    assert nearest.max() <= 12  # every pixel is a colour of the distance map's scale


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
    assert not trainer.objective._forward_pre_hooks and not trainer.objective.depth._forward_hooks


def test_image_every_must_be_positive():
    with pytest.raises(train.ConfigError, match="run.image_every: expected ≥ 1, got 0"):
        load_config(None, ["run.image_every=0"])
