"""The pose network's motion read in the vehicle frame (``pose_frame``, chapter 09): the conjugation
``T^c = C⁻¹·T^v·C`` against the synthetic world's own camera motion, the poses the training step warps with
for a front and a rear camera, the planar prior on the vehicle's motion (``pose_prior``) against the same
trajectory, and the configuration keys."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from syndist import objective as objective_module
from syndist.camera import FisheyeCamera
from syndist.config import ConfigError, load_config
from syndist.geometry import pose_from_axis_angle
from syndist.objective import SynDistObjective, camera_pose_from_vehicle, planar_vehicle_motion
from syndist.pipeline import synthetic_camera
from syndist.scenes import relative_pose
from syndist.woodscape import woodscape_camera
from syndist.world.renderer import World
from tests.train_helpers import TINY

pytestmark = pytest.mark.usefixtures("one_thread")
_VIEW_SYNTHESIS = objective_module.view_synthesis


# -- the conjugation against the world's trajectory ------------------------------------------------------
def _planar_pose(x: float, y: float, psi: float) -> np.ndarray:
    """4×4 vehicle → world from the rear axle's (x, y, heading ψ) on the ground, written out in numpy."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=np.float64)


@pytest.fixture(scope="module")
def turning_world() -> World:
    # 30 km/h, the turn's arc beginning 15 m (1.8 s) into the drive: instants 2.2 to 2.8 s are in the turn.
    return World.generate(seed=3, duration=4.0, first_turn=15.0, agents=0)


@pytest.mark.parametrize("name", ["FV", "RV"])
@pytest.mark.parametrize("time, other", [(2.5, 2.2), (2.5, 2.8)])
def test_vehicle_motion_conjugated_is_the_cameras_motion(turning_world, name, time, other):
    # The vehicle's motion from its route's (x, y, ψ) at the two instants, conjugated with the camera's
    # extrinsic, equals the camera's motion the world renders with (relative_pose), in a turn.
    world, camera = turning_world, woodscape_camera(name)
    x0, y0, psi0 = (float(v) for v in world.route.pose(world.arc_length(time)))
    x1, y1, psi1 = (float(v) for v in world.route.pose(world.arc_length(other)))
    assert abs(psi1 - psi0) > 0.05  # the car turns between the two instants: a rotation to get right
    T_vehicle = np.linalg.inv(_planar_pose(x1, y1, psi1)) @ _planar_pose(x0, y0, psi0)  # vehicle t → vehicle s
    got = camera_pose_from_vehicle(torch.from_numpy(T_vehicle)[None], camera.extrinsic.double())
    expected = relative_pose(world, camera, time, other)
    assert torch.allclose(got, expected, atol=1e-5, rtol=0)


def test_conjugation_validates_shapes():
    with pytest.raises(ValueError, match="extrinsic: expected"):
        camera_pose_from_vehicle(torch.eye(4).expand(3, 4, 4), torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="T_vehicle: expected"):
        camera_pose_from_vehicle(torch.eye(4), torch.eye(4)[None])


# -- the training step -----------------------------------------------------------------------------------
def _warp_poses(pose_frame: str, camera, monkeypatch, translation=(-2.0, 0.0, 0.0), displacement=0.3,
                prior: str = "free", axis_angle=(0.0, 0.0, 0.0)):
    """The ``T`` of every ``view_synthesis`` call of one training step whose pose network is stubbed to
    predict ``translation`` and ``axis_angle`` for every image (frame t−1 → t): one B×4×4 per call."""
    torch.manual_seed(0)
    config = load_config(None, [*TINY, f"pose_frame={pose_frame}", f"pose_prior={prior}", "backward_sequence=true"])
    objective = SynDistObjective(config)
    B = camera.extrinsic.shape[0]
    monkeypatch.setattr(objective.pose, "motion", lambda earlier, later: (
        torch.tensor(axis_angle).expand(B, 3).clone(), torch.tensor(translation).expand(B, 3).clone()))
    seen = []
    monkeypatch.setattr(objective_module, "view_synthesis", lambda source, range_map, T, cam: (
        seen.append(T.detach().clone()) or _VIEW_SYNTHESIS(source, range_map, T, cam)))
    batch = {"image_prev": torch.rand(B, 3, 32, 64), "image": torch.rand(B, 3, 32, 64), "camera": camera,
             "displacement": torch.full((B,), displacement)}
    objective(batch)
    return seen


def _expected(extrinsic: torch.Tensor, translation, displacement: float) -> np.ndarray:
    """T^c_t→t−1 written out: the stub's T_{t−1→t} (no rotation) rescaled to ``displacement``, inverted
    (T_t→t−1 = its negated translation), conjugated with C = ``extrinsic`` (camera → vehicle)."""
    t = np.asarray(translation, dtype=np.float64)
    T_vehicle = np.eye(4)
    T_vehicle[:3, 3] = -t / np.linalg.norm(t) * displacement
    C = extrinsic.double().numpy()
    return np.stack([np.linalg.inv(c) @ T_vehicle @ c for c in C])


def test_vehicle_frame_turns_one_motion_into_forward_front_and_backward_rear(monkeypatch):
    # One vehicle motion, "the car drove 0.3 m forward" (a T_{t−1→t} of −x), gives the front camera a
    # camera-frame translation opposite to the rear camera's: frame t−1's front camera is behind (points
    # farther along its optical axis, +z), the rear camera's is ahead of it (nearer, −z).
    camera = FisheyeCamera.cat([synthetic_camera(64, 32, "FV"), synthetic_camera(64, 32, "RV")])
    poses = _warp_poses("vehicle", camera, monkeypatch)
    assert len(poses) == 2  # target t from t−1, target t−1 from t (backward sequence)
    T = poses[0].double()
    expected = _expected(camera.extrinsic, (-2.0, 0.0, 0.0), 0.3)
    np.testing.assert_allclose(T.numpy(), expected, atol=1e-5, rtol=0)
    front, rear = T[0, :3, 3], T[1, :3, 3]
    assert front[2] > 0.25 and rear[2] < -0.25  # along +z, then −z, of a 0.3 m travel
    assert torch.allclose(front.norm(), torch.tensor(0.3, dtype=torch.float64), atol=1e-5, rtol=0)
    assert float(torch.nn.functional.cosine_similarity(front, rear, dim=0)) < -0.95
    # the backward sequence reconstructs t−1 from t with the inverse of the same camera-frame pose
    np.testing.assert_allclose(poses[1].double().numpy(), np.linalg.inv(expected), atol=1e-5, rtol=0)
    # read as each camera's motion, the same prediction moves both cameras the same way
    same = _warp_poses("camera", camera, monkeypatch)[0]
    assert torch.equal(same[0], same[1])


def test_vehicle_frame_is_the_camera_frame_without_an_extrinsic(monkeypatch):
    fv = synthetic_camera(64, 32, "FV")
    bare = FisheyeCamera(fv.k, fv.cx, fv.cy, fv.aspect_ratio, fv.width, fv.height)  # identity extrinsic
    assert torch.equal(bare.extrinsic, torch.eye(4)[None])
    vehicle = _warp_poses("vehicle", bare, monkeypatch, translation=(0.3, -0.1, 1.5))
    camera = _warp_poses("camera", bare, monkeypatch, translation=(0.3, -0.1, 1.5))
    for a, b in zip(vehicle, camera, strict=True):
        assert torch.allclose(a, b, atol=1e-6, rtol=0)


# -- the planar prior -------------------------------------------------------------------------------------
def _world_motion(world: World, t0: float, t1: float) -> tuple[float, float]:
    """The vehicle's yaw ``θ`` of ``T_t0→t1`` (−Δψ) and the arc length driven from t0 to t1, from the route."""
    psi0 = float(world.route.pose(world.arc_length(t0))[2])
    psi1 = float(world.route.pose(world.arc_length(t1))[2])
    return psi0 - psi1, float(world.arc_length(t1) - world.arc_length(t0))


@pytest.mark.parametrize("name", ["FV", "RV", "MVL"])
@pytest.mark.parametrize("t0, t1", [(2.5, 2.6), (2.2, 2.8), (0.4, 0.5)])
def test_planar_prior_is_the_worlds_motion_in_an_arc_whatever_the_translation(turning_world, name, t0, t1):
    # Fed the route's yaw (and rotation and translation noise the prior must drop), the prior's motion,
    # conjugated into the camera, is the motion the world renders with: in the arc (a 41° turn over 0.6 s
    # included) and on the straight before it.
    theta, driven = _world_motion(turning_world, t0, t1)
    camera = woodscape_camera(name)
    axis_angle = torch.tensor([[0.03, -0.02, theta]], dtype=torch.float64)
    for wrong in ([0.3, -0.2, 0.1], [-5.0, 2.0, 0.0], [0.0, 0.0, 0.0]):
        aa, tr = planar_vehicle_motion(axis_angle, torch.tensor([wrong], dtype=torch.float64),
                                       torch.tensor([driven], dtype=torch.float64))
        got = camera_pose_from_vehicle(pose_from_axis_angle(aa, tr), camera.extrinsic.double())
        assert torch.allclose(got, relative_pose(turning_world, camera, t0, t1), atol=1e-6, rtol=0)


def test_planar_prior_without_odometry_keeps_the_translation_along_the_chord():
    # θ = 0.4: the chord (cos 0.2, sin 0.2, 0); the prediction's component along it, sign included.
    chord = np.array([math.cos(0.2), math.sin(0.2), 0.0])
    for t in ([-1.0, 0.3, 0.7], [0.5, -0.1, 0.0]):
        aa, tr = planar_vehicle_motion(torch.tensor([[0.1, 0.2, 0.4]], dtype=torch.float64),
                                       torch.tensor([t], dtype=torch.float64))
        np.testing.assert_allclose(aa[0].numpy(), [0.0, 0.0, 0.4], atol=1e-12)
        np.testing.assert_allclose(tr[0].numpy(), np.dot(t, chord) * chord, atol=1e-12)


def test_planar_prior_chord_is_differentiable_in_the_yaw():
    # The yaw alone carries the gradient of the translation, −d·sinc(θ/2)·(cos θ/2, sin θ/2, 0): autograd's
    # gradient against finite differences (torch.autograd.gradcheck), and none for the dropped components.
    theta = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, -0.05]], dtype=torch.float64, requires_grad=True)
    translation = torch.randn(2, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    driven = torch.tensor([0.8, 0.3], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a: planar_vehicle_motion(a, translation, driven)[1], (theta,))
    _, tr = planar_vehicle_motion(theta, translation, driven)
    tr.sum().backward()
    assert theta.grad[:, 2].abs().min() > 0 and theta.grad[:, :2].abs().max() == 0


def test_planar_prior_in_the_training_step_moves_each_camera_by_its_extrinsic(monkeypatch):
    # A stub predicting a sideways, upward translation and a pitch: with the prior both cameras move as
    # "the car drove 0.3 m forward and did not turn", the front camera along +z and the rear one along −z.
    camera = FisheyeCamera.cat([synthetic_camera(64, 32, "FV"), synthetic_camera(64, 32, "RV")])
    poses = _warp_poses("vehicle", camera, monkeypatch, translation=(0.1, 2.0, 0.5), prior="planar",
                        axis_angle=(0.2, 0.0, 0.0))
    expected = _expected(camera.extrinsic, (-1.0, 0.0, 0.0), 0.3)
    np.testing.assert_allclose(poses[0].double().numpy(), expected, atol=1e-5, rtol=0)
    free = _warp_poses("vehicle", camera, monkeypatch, translation=(0.1, 2.0, 0.5), axis_angle=(0.2, 0.0, 0.0))
    assert not np.allclose(free[0].double().numpy(), expected, atol=1e-2)


def test_planar_prior_refuses_a_camera_without_an_extrinsic(monkeypatch):
    fv = synthetic_camera(64, 32, "FV")
    bare = FisheyeCamera(fv.k, fv.cx, fv.cy, fv.aspect_ratio, fv.width, fv.height)
    with pytest.raises(ValueError, match="pose_prior: 'planar' needs each camera's extrinsic"):
        _warp_poses("vehicle", bare, monkeypatch, prior="planar")


def test_planar_prior_needs_the_vehicle_frame():
    with pytest.raises(ConfigError, match="pose_prior: 'planar' constrains the vehicle's motion"):
        load_config(None, ["pose_prior=planar", "pose_frame=camera"])
    with pytest.raises(ConfigError, match="pose_prior: expected one of"):
        load_config(None, ["pose_prior=flat", "pose_frame=vehicle"])
    with pytest.raises(ConfigError, match="which the KITTI reader does not give"):
        load_config(None, ["pose_prior=planar", "pose_frame=vehicle", "data.source=kitti", "data.root=/data/kitti"])
    assert load_config(None, ["pose_prior=planar", "pose_frame=vehicle"]).pose_prior == "planar"
    assert load_config(None).pose_prior == "free"


# -- the configuration -----------------------------------------------------------------------------------
def test_pose_frame_from_yaml_and_override(tmp_path):
    path = tmp_path / "run.yaml"
    path.write_text("pose_frame: vehicle\n", encoding="utf-8")
    assert load_config(path).pose_frame == "vehicle"
    assert load_config(None, ["pose_frame=vehicle"]).pose_frame == "vehicle"
    assert load_config(path, ["pose_frame=camera"]).pose_frame == "camera"
    assert load_config(None).pose_frame == "camera"  # the paper's: each camera's own motion


def test_bad_pose_frame_names_the_key(tmp_path):
    with pytest.raises(ConfigError, match="pose_frame: expected one of"):
        load_config(None, ["pose_frame=car"])
    path = tmp_path / "run.yaml"
    path.write_text("pose_frame: 3\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="^pose_frame: expected one of 'camera', 'vehicle', got 3$"):
        load_config(path)


def test_shipped_configs_pose_frames():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "configs"
    assert load_config(root / "laptop.yaml").pose_frame == "vehicle"  # a front and a rear camera, one PoseNet
    assert load_config(root / "laptop.yaml").pose_prior == "planar"
    assert load_config(root / "woodscape.yaml", ["data.root=/data/woodscape"]).pose_frame == "camera"
    assert load_config(root / "kitti.yaml", ["data.root=/data/kitti"]).pose_frame == "camera"
