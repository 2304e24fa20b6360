"""Tests of syndist.scenes, syndist.world, syndist.woodscape and syndist.writers (chapter 02, appendices A and B):
the ray caster against brute force, the ground truth through independent geometry (camera.project / unproject
and rays cast from the other camera), towards frame t−1 and t+1, on straights and in turns, the motion against
the route (a turn's rotation against the speed × the curvature of the driven positions × Δt), and the dataset
writer's determinism."""

import filecmp
import json
import math
import re

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from syndist import scenes, woodscape, writers
from syndist.camera import FisheyeCamera, PinholeCamera
from syndist.world import city, raycast, renderer, rig, textures

SMALL = (96, 72)


@pytest.fixture(scope="module")
def world() -> renderer.World:
    return renderer.World.generate(seed=5, duration=3.0, focus_time=1.5)


# -- intersections -------------------------------------------------------------------------------------------
def _march(q: torch.Tensor, d: torch.Tensor, inside, t_max: float = 40.0, steps: int = 40001) -> torch.Tensor:
    """First t on a fine grid where ``inside(q + t·d)`` holds (a brute-force reference), MISS if never."""
    t = torch.linspace(0, t_max, steps, dtype=torch.float64)
    points = q[:, None, :] + t[None, :, None] * d[:, None, :]  # R×S×3
    hit = inside(points)
    first = torch.where(hit.any(1), hit.float().argmax(1), -1)
    return torch.where(first >= 0, t[first.clamp_min(0)], torch.tensor(raycast.MISS, dtype=torch.float64))


def test_box_hits_match_ray_marching():
    g = torch.Generator().manual_seed(0)
    half = torch.tensor([[1.0, 0.5, 2.0]])
    q = (torch.rand(300, 3, generator=g, dtype=torch.float64) - 0.5) * 12
    q = q[(q.abs() > half.double()).any(1)]  # origins outside the box
    d = -q + 2.5 * torch.randn(q.shape[0], 3, generator=g, dtype=torch.float64)  # roughly towards the box
    t = raycast.box_hits(q.float(), tuple(d.float()[:, None, k] for k in range(3)), half.expand(q.shape[0], 3))[:, 0]
    reference = _march(q, d, lambda p: (p.abs() <= half.double()).all(-1), t_max=30.0)
    hit = reference < 1e6
    assert hit.sum() > 30 and (~hit).sum() > 30
    assert torch.equal(t < 1e6, hit)
    assert (t[hit].double() - reference[hit]).abs().max() < 2e-3


def test_cylinder_hits_match_ray_marching():
    g = torch.Generator().manual_seed(1)
    radius, half_length = 0.8, 1.5
    q = (torch.rand(400, 3, generator=g, dtype=torch.float64) - 0.5) * 10
    outside = (q[:, :2].norm(dim=1) > radius) | (q[:, 2].abs() > half_length)
    q = q[outside]
    d = -q + 2.5 * torch.randn(q.shape[0], 3, generator=g, dtype=torch.float64)
    P = q.shape[0]
    t = raycast.cylinder_hits(q.float(), tuple(d.float()[:, None, k] for k in range(3)),
                              torch.full((P,), radius), torch.full((P,), half_length))[:, 0]
    reference = _march(q, d, lambda p: (p[..., :2].norm(dim=-1) <= radius) & (p[..., 2].abs() <= half_length))
    hit = reference < 1e6
    assert hit.sum() > 30 and (~hit).sum() > 30
    assert torch.equal(t < 1e6, hit)
    assert (t[hit].double() - reference[hit]).abs().max() < 2e-3


def test_culled_trace_equals_brute_force(world):
    """The tile culling may only skip pairs that cannot hit: same result as testing every primitive."""
    camera = woodscape.woodscape_camera("FV", 64, 48)
    pose = world.world_from_camera(camera, 1.5).float()
    directions = torch.einsum("bij,bjhw->bihw", pose[:, :3, :3], camera.rays())
    prims = world.primitives_at(1.5)
    near = (prims.centre - pose[0, :3, 3]).norm(dim=1).argsort()[:250]  # a brute force over 250 is quick
    prims = prims.select(near.sort().values)
    t, index = raycast.trace(prims, pose[:, :3, 3], directions, tile=8)
    # brute force: every primitive against every ray, one kind at a time
    d = tuple(directions[0, k].reshape(1, -1) for k in range(3))
    best = torch.full((directions[0, 0].numel(),), raycast.MISS)
    best_index = torch.full_like(best, raycast.SKY, dtype=torch.long)
    for i in range(len(prims)):
        q = (pose[0, :3, 3] - prims.centre[i])[None]
        hit = raycast.primitive_hits(int(prims.kind[i]), q, d, prims, torch.tensor([i]))[0]
        closer = hit < best
        best, best_index = torch.where(closer, hit, best), torch.where(closer, i, best_index)
    dz = d[2][0]
    ground = torch.where(dz < 0, -pose[0, 2, 3] / dz, torch.tensor(raycast.MISS))
    closer = ground < best
    best, best_index = torch.where(closer, ground, best), torch.where(closer, raycast.GROUND, best_index)
    best_index = torch.where(best >= 1e6, raycast.SKY, best_index)
    assert torch.equal(index.reshape(-1), best_index)
    finite = best < 1e6
    assert torch.allclose(t.reshape(-1)[finite], best[finite], rtol=1e-5)


# -- ground truth consistency -----------------------------------------------------------------------------
def _warp_check(pair: scenes.FramePair, world: renderer.World, source: str = "prev") -> tuple[float, float, float]:
    """Mean colour error, mean relative range error and the fraction judged, on static unoccluded pixels,
    of frame t−1 (``source="prev"``) or t+1 (``"next"``) warped into frame t.

    Independent of the renderer's own bookkeeping: points from ``camera.unproject`` × range, moved by
    T_prev_from_current (T_next_from_current), projected with ``camera.project``; a point is unoccluded
    when a ray cast from the other camera towards it (``raycast.trace``) first hits it.
    """
    camera = pair.camera
    H, W = camera.height, camera.width
    if source == "prev":
        image_s, range_s, T, when = pair.image_prev, pair.range_prev, pair.T_prev_from_current[0], -1
    else:
        image_s, range_s, T, when = pair.image_next, pair.range_next, pair.T_next_from_current[0], 1
    when = pair.time + when * rig.FRAME_INTERVAL
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    pixels = torch.stack([u.reshape(-1), v.reshape(-1)])[None]
    points = camera.unproject(pixels) * pair.range_map.reshape(1, 1, -1)
    moved = T[:3, :3] @ points[0] + T[:3, 3:]
    projected, valid = camera.project(moved[None])
    inside = (projected[0, 0] >= 0) & (projected[0, 0] <= W - 1) & (projected[0, 1] >= 0) & (projected[0, 1] <= H - 1)
    own_range = moved.norm(dim=0) if camera.range_kind == "distance" else moved[2]
    # visibility: cast from the other frame's camera towards the point, in world coordinates
    pose_other = world.world_from_camera(camera, when).float()[0]
    direction = pose_other[:3, :3] @ (moved / own_range.clamp_min(1e-6))
    t, _ = raycast.trace(world.primitives_at(when), pose_other[None, :3, 3], direction.reshape(1, 3, H, W))
    unoccluded = (t.reshape(-1) - own_range).abs() < 1e-3 * own_range + 1e-3
    static = ~pair.moving.reshape(-1) & (pair.range_map.reshape(-1) > 0)
    judged = static & valid[0] & inside & unoccluded
    grid = torch.stack([2 * projected[0, 0] / (W - 1) - 1, 2 * projected[0, 1] / (H - 1) - 1], -1).reshape(1, H, W, 2)
    colour = F.grid_sample(image_s, grid, align_corners=True)[0].reshape(3, -1)
    colour_error = (colour - pair.image[0].reshape(3, -1)).abs().mean(0)[judged].mean()
    # range: bilinear sampling, away from depth edges (the 3×3 neighbourhood agrees within 5 %)
    largest = F.max_pool2d(range_s, 3, 1, 1)
    smallest = -F.max_pool2d(-range_s, 3, 1, 1)
    spread = largest / smallest.clamp_min(1e-6)
    ui, vi = projected[0, 0].round().long().clamp(0, W - 1), projected[0, 1].round().long().clamp(0, H - 1)
    smooth = spread[0, 0][vi, ui] < 1.05
    near = F.grid_sample(range_s, grid, align_corners=True)[0, 0].reshape(-1)
    flat = judged & smooth
    range_error = ((near - own_range).abs() / own_range)[flat].mean()
    return float(colour_error), float(range_error), float(judged.float().mean())


@pytest.mark.parametrize("moving", [False, True])
def test_fisheye_pair_is_photometrically_and_geometrically_consistent(moving):
    camera = woodscape.woodscape_camera("FV", *SMALL)
    pair = scenes.sample_pair(camera, seed=2, moving_objects=moving)
    world = renderer.World.generate(2, duration=3.0, moving_objects=moving, focus_time=pair.time)
    assert torch.equal(renderer.render(world, camera, pair.time).image, pair.image)  # the same world
    colour_error, range_error, judged = _warp_check(pair, world)
    assert judged > 0.5
    assert colour_error < 0.03
    assert range_error < 0.01


def test_pinhole_pair_is_consistent_and_range_is_depth():
    camera = PinholeCamera(48.0, 48.0, 47.5, 35.5, *SMALL)
    pair = scenes.sample_pair(camera, seed=4)
    world = renderer.World.generate(4, duration=3.0, focus_time=pair.time)
    colour_error, range_error, judged = _warp_check(pair, world)
    assert judged > 0.5 and colour_error < 0.03 and range_error < 0.01
    # range is depth: the same surface points seen by a fisheye camera on the same mount have that z
    fisheye = FisheyeCamera.from_woodscape(woodscape.WOODSCAPE_CALIBRATIONS["FV"]).resize(*SMALL)
    fisheye = FisheyeCamera(fisheye.k, fisheye.cx, fisheye.cy, fisheye.aspect_ratio, *SMALL,
                            extrinsic=rig.vehicle_from_camera(camera).float())
    seen = renderer.render(world, fisheye, pair.time, supersample=1)
    points = fisheye.rays().reshape(1, 3, -1) * seen.range_map.reshape(1, 1, -1)
    pixels, valid = camera.project(points)
    u, v = pixels[:, 0], pixels[:, 1]
    inside = valid & (u > 1) & (u < SMALL[0] - 2) & (v > 1) & (v < SMALL[1] - 2)
    inside &= seen.range_map.reshape(1, -1) > 0
    grid = torch.stack([2 * pixels[:, 0] / (SMALL[0] - 1) - 1, 2 * pixels[:, 1] / (SMALL[1] - 1) - 1], -1)[:, None]
    depth = F.grid_sample(pair.range_map, grid, mode="nearest", align_corners=True)[0, 0, 0]
    relative = ((depth - points[0, 2]).abs() / points[0, 2])[inside[0]]
    assert inside.sum() > 500
    assert relative.median() < 0.01


def test_moving_objects_carry_their_texture():
    """A moving object's pixel, moved back by the object's own motion, has the same colour before; the
    static-world warp (ego motion only) does not explain it. Seed 9 has an oncoming car in front."""
    camera = woodscape.woodscape_camera("FV", 128, 96)
    H, W = 96, 128
    pair = scenes.sample_pair(camera, seed=9, supersample=2)
    world = renderer.World.generate(9, duration=3.0, focus_time=pair.time)
    now = renderer.render(world, camera, pair.time)
    pose_now = world.world_from_camera(camera, pair.time).float()[0]
    pose_prev = world.world_from_camera(camera, pair.time - rig.FRAME_INTERVAL).float()[0]
    points = camera.rays().reshape(3, -1) * pair.range_map.reshape(1, -1)
    world_points = pose_now[:3, :3] @ points + pose_now[:3, 3:]
    agent = now.instance.reshape(-1)
    velocity = world.agents.velocity[agent.clamp_min(0)].T  # 3×N

    def warp(earlier: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Colour error, pixels and validity of world points ``earlier`` seen by the previous camera."""
        in_prev = pose_prev[:3, :3].T @ (earlier - pose_prev[:3, 3:])
        pixels, valid = camera.project(in_prev[None])
        grid = torch.stack([2 * pixels[0, 0] / (W - 1) - 1, 2 * pixels[0, 1] / (H - 1) - 1], -1).reshape(1, H, W, 2)
        colour = F.grid_sample(pair.image_prev, grid, align_corners=True)[0].reshape(3, -1)
        return (colour - pair.image[0].reshape(3, -1)).abs().mean(0), pixels[0], valid[0]

    error_moved, pixels_moved, valid = warp(world_points - velocity * rig.FRAME_INTERVAL)
    error_static, pixels_static, _ = warp(world_points)
    # interior pixels of moving objects only: all four neighbours on the same agent
    same = torch.ones(H, W, dtype=torch.bool)
    inst = now.instance[0]
    same[1:-1, 1:-1] = ((inst[1:-1, 1:-1] == inst[:-2, 1:-1]) & (inst[1:-1, 1:-1] == inst[2:, 1:-1])
                        & (inst[1:-1, 1:-1] == inst[1:-1, :-2]) & (inst[1:-1, 1:-1] == inst[1:-1, 2:]))
    judged = pair.moving.reshape(-1) & valid & same.reshape(-1)
    assert judged.sum() > 100
    assert (pixels_moved - pixels_static).norm(dim=0)[judged].median() > 1.0  # it moves in the image
    assert error_moved[judged].median() < 0.02
    assert error_moved[judged].mean() < 0.5 * error_static[judged].mean()


# -- motion ------------------------------------------------------------------------------------------------
def test_displacement_equals_pose_translation_on_straight_driving(world):
    route = world.route
    times = np.arange(0.1, 2.9, 0.2)
    s = world.arc_length(times)
    straight = route.kappa[route.piece(s)] == 0
    straight &= route.kappa[route.piece(world.arc_length(times - rig.FRAME_INTERVAL))] == 0
    assert straight.sum() >= 3
    camera = woodscape.woodscape_camera("FV", *SMALL)
    for t in times[straight]:
        pose = scenes.relative_pose(world, camera, float(t), float(t) - rig.FRAME_INTERVAL)[0]
        travelled = float(world.arc_length(t) - world.arc_length(t - rig.FRAME_INTERVAL))
        assert math.isclose(float(pose[:3, 3].norm()), travelled, rel_tol=1e-6)  # float32 mounts
        assert torch.allclose(pose[:3, :3], torch.eye(3, dtype=torch.float64), atol=1e-9)


def _signed_curvature(x: np.ndarray, y: np.ndarray) -> float:
    """Curvature (1/m, positive to the left) of the circle through three points: 4·area / (product of the
    sides), the sign from the turn's direction (the circumscribed circle, not the route's own κ)."""
    (ax, bx, cx), (ay, by, cy) = x, y
    cross = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)  # twice the signed area
    sides = math.hypot(bx - ax, by - ay) * math.hypot(cx - bx, cy - by) * math.hypot(cx - ax, cy - ay)
    return 2 * cross / sides


@pytest.mark.parametrize("seed", [0, 1])  # seed 0 turns right, seed 1 left
def test_curve_pair_rotates_by_the_yaw_rate_times_the_frame_interval(seed):
    """The rotation of T_prev_from_current (OpenCV's Rodrigues) is Δψ = v·κ·Δt about the car's vertical
    axis, with v the requested speed and κ the curvature of the circle through three positions of the
    drive; the turn is one of the layout's two radii."""
    camera = woodscape.woodscape_camera("FV", 48, 36)
    speed_kmh = 30.0
    pair = scenes.sample_pair(camera, seed=seed, speed_kmh=speed_kmh, supersample=1, curve=True)
    rotation_vector, _ = cv2.Rodrigues(pair.T_prev_from_current[0, :3, :3].double().numpy())
    times = pair.time + rig.FRAME_INTERVAL * np.array([-1.0, 0.0, 1.0])
    x, y, _ = pair.world.route.pose(pair.world.arc_length(times))
    kappa = _signed_curvature(x, y)
    layout = city.StreetLayout()
    assert min(abs(abs(kappa) - 1 / layout.left_turn_radius), abs(abs(kappa) - 1 / layout.right_turn_radius)) < 1e-6
    yaw_step = speed_kmh / 3.6 * kappa * rig.FRAME_INTERVAL
    up = camera.extrinsic[0, 2, :3].double().numpy()  # the vehicle's z axis in camera coordinates
    assert abs(yaw_step) > 0.025  # more than 1.4° a frame
    assert np.allclose(rotation_vector[:, 0], yaw_step * up, atol=2e-6)
    # the default pair of the same seed is a straight drive: no rotation at all
    straight = scenes.sample_pair(camera, seed=seed, speed_kmh=speed_kmh, supersample=1)
    assert torch.allclose(straight.T_prev_from_current[0, :3, :3], torch.eye(3), atol=1e-6)


def test_curve_pair_with_next_frame_is_consistent():
    """In a turn, frames t−1 and t+1 both warp into frame t (colour < 0.03, range < 1 %), and on an arc at
    constant speed the motion to t+1 undoes the motion to t−1."""
    camera = woodscape.woodscape_camera("FV", *SMALL)
    pair = scenes.sample_pair(camera, seed=3, curve=True, with_next=True)
    assert float(torch.linalg.matrix_norm(pair.T_prev_from_current[0, :3, :3] - torch.eye(3))) > 0.03
    for source in ("prev", "next"):
        colour_error, range_error, judged = _warp_check(pair, pair.world, source)
        assert judged > 0.5, source
        assert colour_error < 0.03, source
        assert range_error < 0.01, source
    closure = pair.T_next_from_current[0].double() @ pair.T_prev_from_current[0].double()
    assert torch.allclose(closure, torch.eye(4, dtype=torch.float64), atol=1e-5)
    assert torch.allclose(pair.displacement_next, pair.displacement, rtol=1e-6)


def test_with_next_and_time_keep_the_pair_and_add_frame_t_plus_1():
    camera = woodscape.woodscape_camera("FV", 48, 36)
    pair = scenes.sample_pair(camera, seed=2, supersample=1)
    assert pair.image_next is None and pair.T_next_from_current is None and pair.displacement_next is None
    extended = scenes.sample_pair(camera, seed=2, supersample=1, with_next=True)
    again = scenes.sample_pair(camera, seed=2, supersample=1, time=pair.time)
    for name in ("image", "image_prev", "range_map", "range_prev", "semantic", "semantic_prev", "moving",
                 "moving_prev", "T_prev_from_current", "displacement"):
        assert torch.equal(getattr(extended, name), getattr(pair, name)), name
        assert torch.equal(getattr(again, name), getattr(pair, name)), name
    assert extended.image_next.shape == pair.image.shape and extended.range_next.shape == pair.range_map.shape
    assert extended.semantic_next.dtype == torch.int64 and extended.moving_next.dtype == torch.bool
    assert not torch.equal(extended.image_next, pair.image)
    # straight at a constant 30 km/h: 30/3.6 × Δt metres forward, and back again
    step = 30.0 / 3.6 * rig.FRAME_INTERVAL
    assert math.isclose(float(extended.T_next_from_current[0, :3, 3].norm()), step, rel_tol=1e-5)
    assert math.isclose(float(extended.displacement_next[0]), step, rel_tol=1e-6)
    closure = extended.T_next_from_current[0].double() @ pair.T_prev_from_current[0].double()
    assert torch.allclose(closure, torch.eye(4, dtype=torch.float64), atol=1e-5)
    # a later instant than the default window: the world covers it
    late = scenes.sample_pair(camera, seed=2, supersample=1, time=4.0, moving_objects=False)
    assert late.time == 4.0 and math.isclose(float(late.displacement[0]), step, rel_tol=1e-6)
    for bad in (0.0, float("nan"), "1.0", True):
        with pytest.raises(ValueError, match=rf"^time: expected a number of seconds ≥ 0.033333 \(frame t−1 at ≥ 0\), "
                                             rf"got {re.escape(repr(bad))}$"):
            scenes.sample_pair(camera, seed=2, time=bad)


def test_first_turn_puts_the_arc_where_asked():
    """With first_turn the heading (from positions alone) is constant before that arc length and turns
    right after it."""
    world = renderer.World.generate(seed=4, duration=3.0, agents=0, first_turn=12.0)
    s = np.array([11.0, 11.9, 12.1, 13.0])
    x, y, _ = world.route.pose(s[:, None] + np.array([[-1e-3, 1e-3]]))
    heading = np.arctan2(y[:, 1] - y[:, 0], x[:, 1] - x[:, 0])
    assert np.allclose(heading[:2], heading[0], atol=1e-6)
    kappa = abs(heading[3] - heading[2]) / 0.9
    assert kappa in (pytest.approx(1 / 7, rel=1e-3), pytest.approx(1 / 9, rel=1e-3))
    for bad in (5.0, 40.0):
        with pytest.raises(ValueError, match=f"^first_turn: expected 10 ≤ metres ≤ 30, got {bad}$"):
            renderer.World.generate(seed=4, first_turn=bad)


def test_route_is_continuous_with_straights_and_turns(world):
    route = world.route
    s = np.linspace(0, route.start[-1] + 5, 4000)
    x, y, psi = route.pose(s)
    steps = np.hypot(np.diff(x), np.diff(y))
    assert np.allclose(steps, np.diff(s), rtol=1e-6, atol=1e-6)  # arc length is distance travelled
    assert np.abs(np.angle(np.exp(1j * np.diff(psi)))).max() < 0.02  # no jump in heading
    assert (route.kappa == 0).any()
    # a world built for a longer drive turns at least once (seeded, but this one is checked)
    long = renderer.World.generate(seed=1, duration=30.0, speed_kmh=40.0, agents=0)
    assert (long.route.kappa != 0).any()


def test_speed_profile_integrates_to_arc_length():
    world = renderer.World.generate(seed=0, duration=2.0, speed_kmh=36.0, speed_variation=0.2, agents=0)
    t = np.linspace(0, 2, 2001)
    numeric = np.concatenate([[0], np.cumsum(0.5 * (world.ego_speed(t[1:]) + world.ego_speed(t[:-1])) * np.diff(t))])
    assert np.allclose(world.arc_length(t), numeric, atol=1e-5)


# -- appearance ---------------------------------------------------------------------------------------------
def test_textures_have_high_frequency_content():
    """Asphalt, brick and paving carry real detail at ≤ 10 cm wavelengths, not only smooth shading."""
    rng = np.random.default_rng(0)
    for material in (textures.ASPHALT, textures.BRICK, textures.PAVING):
        texture = textures.material_albedo(material, 256, rng).mean(-1)
        spectrum = np.abs(np.fft.fft2(texture - texture.mean())) ** 2
        f = np.fft.fftfreq(256) * 256 / textures.TILE_METRES[material]  # cycles per metre
        radius = np.hypot(*np.meshgrid(f, f))
        high = spectrum[radius >= 10.0].sum() / spectrum.sum()
        assert high > 0.05, (textures.MATERIALS[material], high)
        assert texture.std() > 0.02


def test_labels_cover_the_street_classes(world):
    camera = FisheyeCamera.cat([woodscape.woodscape_camera(n, 128, 96) for n in woodscape.WOODSCAPE_CAMERAS])
    seen = renderer.render(world, camera, 1.5, supersample=1)
    present = set(seen.semantic.unique().tolist())
    assert {woodscape.ROAD, woodscape.LANEMARKS, woodscape.CURB, woodscape.VEHICLES, woodscape.VOID} <= present
    # road and lane paint lie on the ground: their points have z ≈ 0 in the world
    pose = world.world_from_camera(camera, 1.5).float()
    local = camera.rays().reshape(4, 3, -1) * seen.range_map.reshape(4, 1, -1)
    points = torch.einsum("bij,bjn->bin", pose[:, :3, :3], local)
    z = points[:, 2] + pose[:, 2, 3:]
    on_road = (seen.semantic.reshape(4, -1) == woodscape.ROAD) | (seen.semantic.reshape(4, -1) == woodscape.LANEMARKS)
    assert z[on_road].abs().max() < 1e-3
    assert seen.image.std() > 0.1


# -- the dataset writer --------------------------------------------------------------------------------------
def test_generate_is_deterministic(tmp_path):
    config = dict(sequences=1, frames=1, width=48, height=32, cameras=("FV", "RV"), supersample=1, seed=3)
    first = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "a", **config))
    second = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "b", **config))
    files = sorted(p.relative_to(first) for p in first.rglob("*") if p.is_file())
    assert len(files) == 2 * 9 + 2  # nine files per sample and camera, the split and the summary
    _assert_same_files(first, second, [str(f) for f in files])
    kitti = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "k", layout="kitti", **config))
    again = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "k2", layout="kitti", **config))
    files = sorted(str(p.relative_to(kitti)) for p in kitti.rglob("*") if p.is_file())
    assert files  # a comparison of no files would pass whatever was written
    _assert_same_files(kitti, again, files)


def _assert_same_files(first, second, files: list[str]) -> None:
    """Every file of ``files`` exists under both folders with the same bytes: ``filecmp.cmpfiles`` puts a
    file missing from either side (or unreadable) in ``errors``, not in ``mismatch``, so both are checked."""
    match, mismatch, errors = filecmp.cmpfiles(first, second, files, shallow=False)
    assert not mismatch, f"different bytes: {mismatch}"
    assert not errors, f"missing or unreadable in one of the two folders: {errors}"
    assert sorted(match) == sorted(files)


def test_file_comparison_reports_a_missing_file(tmp_path):
    """The helper above fails when the second folder lacks a file (which cmpfiles reports as an error)."""
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    (tmp_path / "a" / "x.txt").write_text("x")
    with pytest.raises(AssertionError, match="missing or unreadable"):
        _assert_same_files(tmp_path / "a", tmp_path / "b", ["x.txt"])


@pytest.mark.parametrize("values, message", [
    ({"sequences": 0}, "sequences: expected an integer ≥ 1, got 0"),
    ({"frames": -1}, "frames: expected an integer ≥ 1, got -1"),
    ({"supersample": 0}, "supersample: expected an integer ≥ 1, got 0"),
    ({"width": 8}, r"width: expected an integer ≥ 16 \(pixels\), got 8"),
    ({"cameras": ("XV",)}, r"cameras: expected some of FV, MVL, MVR, RV, got \['XV'\]"),
    ({"speed_kmh": 0.0}, "speed_kmh: expected > 0, got 0.0"),
    ({"layout": "nuscenes"}, "layout: expected 'woodscape' or 'kitti', got 'nuscenes'"),
    ({"speed_variation": 1.0}, "speed_variation: expected 0 ≤ value < 1, got 1.0"),
    ({"start_time": 0.0}, "start_time: expected > 0 seconds, got 0.0"),
    ({"first_turn": 5.0}, "first_turn: expected 10 ≤ metres ≤ 30 or None, got 5.0"),
    ({"lead_share": 1.5}, r"lead_share: expected a fraction in \[0, 1\], got 1.5"),
    ({"turn_share": 0.6, "lead_share": 0.5}, "turn_share \\+ lead_share: expected at most 1, got 1.1"),
    ({"test_sequences": -1}, "test_sequences: expected an integer ≥ 0, got -1"),
])
def test_generate_config_rejects_bad_values(tmp_path, values, message):
    with pytest.raises(ValueError, match=f"^{message}$"):
        writers.GenerateConfig(out=tmp_path, **values).validate()


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="^speed_kmh: expected > 0, got -1.0$"):
        renderer.World.generate(speed_kmh=-1.0)
    with pytest.raises(ValueError, match="^duration: expected > 0 seconds, got 0$"):
        renderer.World.generate(duration=0)
    with pytest.raises(ValueError, match="^first_turn: expected 10 ≤ metres ≤ 30, got 5.0$"):
        renderer.World.generate(first_turn=5.0)
    with pytest.raises(ValueError, match="^supersample: expected an integer ≥ 1, got 0$"):
        renderer.View.of(woodscape.woodscape_camera("FV", 32, 24), supersample=0)
    with pytest.raises(ValueError, match="^camera: expected a FisheyeCamera or PinholeCamera, got str$"):
        renderer.View.of("FV")
    with pytest.raises(ValueError, match="^name: expected one of FV, MVL, MVR, RV, got 'XV'$"):
        woodscape.woodscape_camera("XV")
    camera = woodscape.woodscape_camera("FV", 32, 24)
    with pytest.raises(ValueError, match="^speed_kmh: expected > 0, got 0$"):
        scenes.sample_pair(camera, speed_kmh=0)
    with pytest.raises(ValueError, match=r"^time: expected a number of seconds ≥ 0.033333 \(frame t−1 at ≥ 0\), "
                                         r"got 0.01$"):
        scenes.sample_pair(camera, time=0.01)
    # the turn's arc is 11 m: at 1000 km/h three frames do not fit on it
    with pytest.raises(ValueError, match=r"^speed_kmh: expected at most \d+ for curve=True \(three frames on a "
                                         r"\d+\.\d m arc\), got 1000$"):
        scenes.sample_pair(camera, speed_kmh=1000, curve=True)
    world = renderer.World.generate(seed=0, duration=1.0)
    with pytest.raises(ValueError, match="^ahead: expected ≥ 6 metres, got 5.0$"):
        scenes.with_lead_vehicle(world, 0.5, ahead=5.0)
    with pytest.raises(ValueError, match="^speed_ratio: expected ≥ 0, got -1.0$"):
        scenes.with_lead_vehicle(world, 0.5, speed_ratio=-1.0)
    with pytest.raises(ValueError, match=r"^time: expected ≥ 0.033333 seconds \(frame t−1 at ≥ 0\), got 0.0$"):
        scenes.render_pair(world, camera, 0.0)
    for material in (-1, len(textures.MATERIALS)):  # -1 would index the last material, 16 past it
        with pytest.raises(ValueError, match=rf"^material: expected an id in \[0, 16\), got {material}$"):
            textures.material_albedo(material, 8, np.random.default_rng(0))
    grid = np.array([0.0, 60.0])  # one block: no crossing ahead after the first
    with pytest.raises(ValueError, match="^route: the street grid is too small for the requested length$"):
        city.plan_route(np.random.default_rng(0), grid, grid, 1e4, city.StreetLayout(), (0, 0))


def test_an_image_that_cannot_be_written_is_named(tmp_path):
    blocked = tmp_path / "ws" / "rgb_images" / "00000_FV.png"
    blocked.mkdir(parents=True)  # a folder where the first frame goes
    with pytest.raises(OSError, match=f"^{re.escape(str(blocked))}: could not write the image$"):
        writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "ws", sequences=1, frames=1, width=32,
                                                        height=24, cameras=("FV",), supersample=1))


def test_generate_first_turn_writes_frames_in_the_turn(tmp_path):
    """With --first-turn the written pose_gt rotates by the drive's yaw rate × Δt; without, it does not."""
    config = dict(sequences=1, frames=1, width=48, height=32, cameras=("FV",), supersample=1, seed=2,
                  start_time=1.3, speed_variation=0.0)
    turning = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "t", first_turn=10.0, **config))
    straight = writers.generate_dataset(writers.GenerateConfig(out=tmp_path / "s", **config))

    def rotation_degrees(root):
        T = np.array(json.loads((root / "pose_gt" / "00000_FV.json").read_text())["T_prev_from_current"])
        return math.degrees(np.linalg.norm(cv2.Rodrigues(T[:3, :3])[0]))

    # The world the writer drove in, rebuilt independently of the files: its yaw rate at frame t.
    world = renderer.World.generate(2, duration=1.3 + rig.FRAME_INTERVAL + 0.5, speed_kmh=30.0,
                                    speed_variation=0.0, agents=18, first_turn=10.0)
    expected = math.degrees(abs(float(world.yaw_rate(1.3 + rig.FRAME_INTERVAL))) * rig.FRAME_INTERVAL)
    assert expected > 1.0
    assert rotation_degrees(turning) == pytest.approx(expected, rel=0.05)
    assert rotation_degrees(straight) < 0.05
    with pytest.raises(ValueError, match=r"^first_turn: expected 10 ≤ metres ≤ 30 or None, got 5.0$"):
        writers.GenerateConfig(out=tmp_path, first_turn=5.0).validate()


def test_the_class_table_is_woodscapes_and_held_once():
    """The ten classes of CONTRIBUTING.md, by id, with one colour each; the readers and the masks use this
    very table (the same objects), not copies of it."""
    from syndist import data, masking

    assert woodscape.CLASS_NAMES == ("void", "road", "lanemarks", "curb", "person", "rider", "vehicles", "bicycle",
                                     "motorcycle", "traffic_sign")
    assert woodscape.NUM_CLASSES == 10 and woodscape.DYNAMIC_CLASSES == (4, 5, 6, 7, 8)
    colours = woodscape.CLASS_COLOURS
    assert colours.shape == (10, 3) and colours.dtype == np.uint8
    assert len({tuple(c) for c in colours}) == 10  # a colour tells its class
    assert masking.DYNAMIC_CLASSES is woodscape.DYNAMIC_CLASSES
    assert masking.NUM_CLASSES is data.NUM_CLASSES is woodscape.NUM_CLASSES
    assert data.WOODSCAPE_CAMERAS is woodscape.WOODSCAPE_CAMERAS


def test_writers_keep_channels_and_bytes(tmp_path):
    """`write_png` writes an RGB array as RGB (OpenCV reads it back as BGR), a BGR one with `bgr=True` as is,
    at the zlib level asked for; `write_json` writes sorted, indented JSON with a final newline, leaving no
    temporary file."""
    rgb = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    writers.write_png(tmp_path / "a" / "rgb.png", rgb)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "a" / "rgb.png"))[..., ::-1], rgb)
    writers.write_png(tmp_path / "bgr.png", rgb, bgr=True, compression=3)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "bgr.png")), rgb)
    ok, expected = cv2.imencode(".png", rgb, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    assert ok and (tmp_path / "bgr.png").read_bytes() == expected.tobytes()
    ok, expected = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 6])
    assert ok and (tmp_path / "a" / "rgb.png").read_bytes() == expected.tobytes()
    depth = np.arange(35, dtype=np.uint16).reshape(5, 7) * 1000
    writers.write_png(tmp_path / "depth.png", depth)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "depth.png"), cv2.IMREAD_UNCHANGED), depth)
    writers.write_json(tmp_path / "b" / "x.json", {"b": [1, 2], "a": "1"})
    written = (tmp_path / "b" / "x.json").read_text(encoding="utf-8")
    assert written == '{\n  "a": "1",\n  "b": [\n    1,\n    2\n  ]\n}\n'
    assert [p.name for p in (tmp_path / "b").iterdir()] == ["x.json"]
