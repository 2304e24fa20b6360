"""The training step is built from the functions the chapters teach: the neighbour's pose from chapter 03's
``geometry.pose_to_neighbour`` and its scale from chapter 04's ``losses.recover_scale``. Replacing either in
the module the step reads them from changes the pose the step warps with, so the step cannot have a copy of
its own."""

from __future__ import annotations

import pytest
import torch

from syndist import geometry, losses
from syndist import objective as objective_module
from syndist.config import load_config
from syndist.objective import SynDistObjective
from tests.train_helpers import TINY

pytestmark = pytest.mark.usefixtures("one_thread")


def _objective(*extra: str) -> SynDistObjective:
    torch.manual_seed(0)
    return SynDistObjective(load_config(None, [*TINY, "run.out=unused", "pose_frame=camera", *extra]))


def _frames():
    g = torch.Generator().manual_seed(1)
    return torch.rand(2, 3, 32, 64, generator=g), torch.rand(2, 3, 32, 64, generator=g), torch.tensor([0.8, 1.2])


@pytest.mark.parametrize("offset", [-1, 1])
@pytest.mark.parametrize("prior, recovery", [("free", "rescale"), ("free", "velocity")])
def test_the_pose_is_the_taught_functions_composed(offset, prior, recovery):
    objective = _objective(f"pose_prior={prior}", f"loss.scale_recovery={recovery}")
    earlier, later, driven = _frames()
    with torch.no_grad():
        T, velocity = objective.camera_motion(earlier, later, driven, None, offset)
        axis_angle, translation = objective.pose.motion(earlier, later)  # the same network, the same input
        scaled, expected_velocity = losses.recover_scale(translation, driven, objective.config.loss)
        expected = geometry.pose_to_neighbour(axis_angle, scaled, offset)
    assert torch.equal(T, expected)
    assert (velocity is None) == (expected_velocity is None)
    if velocity is not None:
        assert torch.equal(velocity, expected_velocity)


def test_replacing_the_taught_functions_changes_the_step(monkeypatch):
    objective = _objective("pose_prior=free")
    earlier, later, driven = _frames()
    with torch.no_grad():
        before, _ = objective.camera_motion(earlier, later, driven, None, 1)
    calls = []

    def doubled_scale(translation, displacement, config):
        calls.append("recover_scale")
        scaled, velocity = losses.recover_scale(translation, displacement, config)
        return 2 * scaled, velocity

    monkeypatch.setattr(objective_module, "recover_scale", doubled_scale)
    with torch.no_grad():
        doubled, _ = objective.camera_motion(earlier, later, driven, None, 1)
    assert calls == ["recover_scale"]
    assert torch.allclose(doubled[:, :3, 3], 2 * before[:, :3, 3], rtol=1e-6, atol=0)
    assert torch.equal(doubled[:, :3, :3], before[:, :3, :3])

    def mirrored(axis_angle, translation, offset):
        calls.append("pose_to_neighbour")
        return geometry.pose_to_neighbour(axis_angle, translation, -offset)

    monkeypatch.setattr(objective_module, "pose_to_neighbour", mirrored)
    with torch.no_grad():
        other, _ = objective.camera_motion(earlier, later, driven, None, 1)
    assert calls[-1] == "pose_to_neighbour" and not torch.allclose(other, doubled)


def test_a_checkpoint_of_an_earlier_version_loads_under_the_new_name(tmp_path):
    # Checkpoints written while the objective called its network `depth` hold "depth.*" weights.
    from syndist.checkpoint import load_checkpoint, load_model, renamed_weights, save_checkpoint
    from tests.train_helpers import tiny_weights

    config, weights = tiny_weights()
    old = {"depth." + k.removeprefix("network."): v for k, v in weights.items()}
    path = save_checkpoint(tmp_path / "old.pt", {"config": config, "objective": {**old, "pose.scale": torch.ones(1)}})
    state = load_checkpoint(path)
    assert set(state["objective"]) == set(weights) | {"pose.scale"}
    assert all(torch.equal(state["objective"][k], v) for k, v in weights.items())
    model, _ = load_model(path)
    assert all(torch.equal(v, weights["network." + k]) for k, v in model.state_dict().items())
    assert renamed_weights({"network.a": 1, "other": 2}) == {"network.a": 1, "other": 2}
