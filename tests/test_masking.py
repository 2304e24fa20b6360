"""Tests of syndist.masking (chapter 07) against independent references.

References: a per-pixel Python loop over the paper's Eq. 7 for ``μ``; hand counts for the IoU; the camera's
own projection rounded to the nearest pixel for the label warp; the renderer's ground-truth labels of the
target frame; ``numpy.quantile`` for the threshold; two real processes (``gloo``) for the merged log.
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from syndist.geometry import reproject, visible_in_source
from syndist.masking import (
    DYNAMIC_CLASSES,
    MaskingConfig,
    MovingObjectMasking,
    dynamic_mask,
    moving_iou,
    moving_object_mask,
    segmentation_labels,
    warp_labels,
)
from syndist.scenes import render_pair, sample_pair, with_lead_vehicle
from syndist.woodscape import CLASS_NAMES, woodscape_camera
from syndist.woodscape import DYNAMIC_CLASSES as SCENE_DYNAMIC_CLASSES
from syndist.world.renderer import World
from syndist.world.rig import kitti_camera

pytestmark = pytest.mark.usefixtures("one_thread")


def random_labels(generator: torch.Generator, B: int = 2, H: int = 7, W: int = 9) -> torch.Tensor:
    return torch.randint(0, 10, (B, H, W), generator=generator)


def test_dynamic_classes_are_woodscapes_movers():
    assert DYNAMIC_CLASSES is SCENE_DYNAMIC_CLASSES  # one table of the classes, chapter 02's
    assert [CLASS_NAMES[c] for c in DYNAMIC_CLASSES] == ["person", "rider", "vehicles", "bicycle", "motorcycle"]


# -- μ, the paper's Eq. 7 -------------------------------------------------------------------------------------
def eq8_by_loops(target, warped, valid, classes) -> torch.Tensor:
    """μ_t,ij = 1 iff M_t,ij ∉ S_DC and M_t'→t,ij ∉ S_DC for every (valid) warped source: pixel by pixel."""
    B, H, W = target.shape
    mu = torch.zeros(B, 1, H, W, dtype=torch.bool)
    for b in range(B):
        for i in range(H):
            for j in range(W):
                keep = int(target[b, i, j]) not in classes
                for s, labels in enumerate(warped):
                    seen = valid is None or bool(valid[s][b, 0, i, j])
                    if seen and int(labels[b, i, j]) in classes:
                        keep = False
                mu[b, 0, i, j] = keep
    return mu


@pytest.mark.parametrize("sources", [1, 2, 3])
@pytest.mark.parametrize("with_valid", [False, True])
def test_dynamic_mask_is_eq7_pixel_by_pixel(sources, with_valid):
    g = torch.Generator().manual_seed(10 * sources + with_valid)
    target = random_labels(g)
    warped = [random_labels(g) for _ in range(sources)]
    valid = [torch.rand(2, 1, 7, 9, generator=g) > 0.3 for _ in range(sources)] if with_valid else None
    for classes in (DYNAMIC_CLASSES, (6,), (0, 9)):
        expected = eq8_by_loops(target, warped, valid, set(classes))
        assert torch.equal(dynamic_mask(target, warped, valid, classes), expected)
    if sources == 1:  # one tensor instead of a list of one
        one_valid = None if valid is None else valid[0]
        assert torch.equal(dynamic_mask(target, warped[0], one_valid), eq8_by_loops(target, warped, valid,
                                                                                    set(DYNAMIC_CLASSES)))


def test_dynamic_mask_of_a_hand_example():
    target = torch.tensor([[[6, 1, 1]]])  # a car, road, road
    warped = torch.tensor([[[1, 4, 1]]])  # road, a pedestrian warped onto the road, road
    assert dynamic_mask(target, warped).tolist() == [[[[False, False, True]]]]


# -- warping labels ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("camera", [woodscape_camera("FV", 64, 48), kitti_camera(80, 32)], ids=["fisheye", "pinhole"])
def test_warp_labels_with_the_identity_is_exact_for_any_range(camera):
    g = torch.Generator().manual_seed(1)
    labels = torch.randint(0, 10, (3, camera.height, camera.width), generator=g)
    range_map = 0.5 + 80 * torch.rand(3, 1, camera.height, camera.width, generator=g)
    warped, valid = warp_labels(labels, range_map, torch.eye(4).expand(3, 4, 4), camera)
    assert warped.dtype == torch.int64 and valid.dtype == torch.bool and valid.shape == (3, 1, camera.height,
                                                                                         camera.width)
    assert torch.equal(warped[valid[:, 0]], labels[valid[:, 0]])
    # Valid but where rounding puts an edge pixel a hair outside the image (pinhole), or a corner lies beyond
    # the lens's field of view (fisheye).
    assert valid.float().mean() > 0.9
    if camera.range_kind == "depth":
        assert bool(valid[..., 1:-1, 1:-1].all())


def test_warp_labels_is_nearest_sampling_at_the_projected_pixel():
    """Independent of grid_sample: the label of the source pixel nearest to the reprojected point."""
    camera = woodscape_camera("FV", 96, 64)
    g = torch.Generator().manual_seed(2)
    labels = torch.randint(0, 10, (2, 64, 96), generator=g)
    range_map = 3.0 + 20 * torch.rand(2, 1, 64, 96, generator=g)
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor([[0.1, 0.02, -0.4], [-0.2, 0.0, 0.3]])
    warped, valid = warp_labels(labels, range_map, T, camera)
    pixels, valid_reference = reproject(range_map, T, camera)
    assert torch.equal(valid, valid_reference)
    u = pixels[:, 0].round().long().clamp(0, 95)
    v = pixels[:, 1].round().long().clamp(0, 63)
    expected = torch.stack([labels[b][v[b], u[b]] for b in range(2)])
    agree = (warped == expected)[valid[:, 0]].float().mean()
    assert agree > 0.999  # an exact half-pixel tie may round either way


def test_warp_labels_reproduces_the_target_on_static_visible_pixels():
    """With the true distance and pose, the warped t−1 labels are frame t's own ground truth."""
    camera = woodscape_camera("FV", 160, 120)
    pair = sample_pair(camera, seed=4)
    warped, valid = warp_labels(pair.semantic_prev, pair.range_map, pair.T_prev_from_current, pair.camera)
    static = ~pair.moving.unsqueeze(1) & (pair.range_map > 0)
    seen = valid & static & visible_in_source(pair.range_map, pair.range_prev, pair.T_prev_from_current,
                                              pair.camera)
    agree = (warped == pair.semantic)[seen[:, 0]].float().mean()
    assert seen.sum() > 0.5 * static.sum() and agree >= 0.99, float(agree)


def test_warp_labels_has_no_gradient_and_leaves_the_range_alone():
    camera = woodscape_camera("FV", 32, 24)
    labels = torch.zeros(1, 24, 32, dtype=torch.long)
    range_map = torch.full((1, 1, 24, 32), 5.0, requires_grad=True)
    warped, valid = warp_labels(labels, range_map, torch.eye(4)[None], camera)
    assert not warped.requires_grad and not valid.requires_grad and range_map.grad is None


# -- the IoU -------------------------------------------------------------------------------------------------
def test_moving_iou_by_hand():
    target = torch.zeros(3, 4, 10, dtype=torch.long)
    warped = torch.zeros(3, 4, 10, dtype=torch.long)
    target[0, 1, 0:10] = 6  # a 10-pixel car
    warped[0, 1, 5:10] = 6  # the same car, 5 pixels of it where the warp puts it ...
    warped[0, 2, 0:5] = 6  # ... and 5 beside: |A ∩ B| = 5, |A ∪ B| = 15
    target[1, 0, 0:4] = 4  # a pedestrian seen where expected: IoU 1
    warped[1, 0, 0:4] = 4
    ious = moving_iou(target, warped)  # image 2: nothing dynamic anywhere
    assert ious[0].item() == pytest.approx(1 / 3) and ious[1].item() == 1.0 and math.isnan(ious[2].item())
    # Two sources: the counts add before the division: (5 + 10) / (15 + 10).
    ious = moving_iou(target, [warped, target])
    assert ious[0].item() == pytest.approx(15 / 25)
    # Invalid pixels of a warp are not counted: hide the car's five stray pixels.
    valid = torch.ones(3, 1, 4, 10, dtype=torch.bool)
    valid[0, 0, 2] = False
    assert moving_iou(target, warped, valid)[0].item() == pytest.approx(5 / 10)
    # Other classes count as dynamic only when asked for.
    assert math.isnan(moving_iou(target, warped, classes=(9,))[0].item())


def test_moving_iou_of_parked_and_driving_objects():
    """A parked car (true distance, true pose) lands on itself; the lead car at the ego speed does not."""
    camera = woodscape_camera("FV", 160, 120)
    world = World.generate(0, duration=3.0, moving_objects=False, focus_time=2.0)
    parked = render_pair(world, camera, 2.0)
    driving = render_pair(with_lead_vehicle(world, 2.0, ahead=9.0), camera, 2.0)
    ious = []
    for pair in (parked, driving):
        warped, valid = warp_labels(pair.semantic_prev, pair.range_map, pair.T_prev_from_current, pair.camera)
        ious.append(moving_iou(pair.semantic, warped, valid).item())
    # small objects at 160×120: nearest sampling and the edges of occlusions cost the parked scene some IoU
    assert ious[0] > 0.8 and ious[1] < ious[0] - 0.2, ious


# -- the lead vehicle ----------------------------------------------------------------------------------------
def test_a_lead_vehicle_at_the_ego_speed_keeps_its_place_and_distance():
    camera = woodscape_camera("FV", 128, 96)
    world = with_lead_vehicle(World.generate(1, duration=3.0, moving_objects=False, focus_time=2.0), 2.0, ahead=10.0)
    pair = render_pair(world, camera, 2.0)
    now, before = pair.moving[0], pair.moving_prev[0]
    assert now.sum() > 50 and world.agents.kind[-1] == "lead"
    overlap = (now & before).sum() / (now | before).sum()
    both = now & before
    change = (pair.range_map[0, 0][both] - pair.range_prev[0, 0][both]).abs().max()
    # while the ego drives 0.28 m, the car keeps its pixels and its distance (up to the supersampled edges)
    assert pair.displacement.item() > 0.25 and overlap > 0.97 and change < 0.01, (overlap, change)
    parked = with_lead_vehicle(world, 2.0, ahead=10.0, speed_ratio=0.0)
    assert not bool(parked.agents.prims.moving[parked.agents.prims.instance == len(parked.agents) - 1].any())


def test_a_lead_vehicle_clears_the_agents_in_its_way():
    """Every agent kept stays more than ``clearance`` from the new car's centre within a second (brute force)."""
    world = World.generate(3, duration=3.0, focus_time=2.0)  # with moving traffic, some of it in our lane
    lead = with_lead_vehicle(world, 2.0, ahead=12.0, clearance=6.0)
    agents = lead.agents
    assert len(agents) < len(world.agents) and agents.kind[-1] == "lead"  # some were in the way
    for time in np.linspace(1.0, 3.0, 81):
        centres = (agents.origin + agents.velocity * float(time))[:, :2].double()
        gaps = (centres[:-1] - centres[-1]).norm(dim=1)
        assert bool((gaps > 6.0 - 1e-3).all()), (time, gaps.min())
    # the primitives still belong to the agents they came with: instance ids 0 … A−1, each agent present
    assert set(agents.prims.instance.tolist()) == set(range(len(agents)))


# -- selecting the images to mask ------------------------------------------------------------------------------
def test_select_against_numpy_quantile():
    g = torch.Generator().manual_seed(3)
    masking = MovingObjectMasking(epsilon=0.1, start_epoch=1)
    logged = []
    for _ in range(7):  # epoch 0: log, mask nothing
        ious = torch.rand(5, generator=g)
        ious[0] = float("nan")  # an image without dynamic pixels
        assert not masking.select(ious).any()
        logged += ious[1:].tolist()
    threshold = masking.end_epoch()
    assert threshold == pytest.approx(float(np.quantile(np.array(logged), 0.1)), abs=1e-12, rel=0)
    ious = torch.tensor([0.0, threshold - 1e-6, threshold, threshold + 1e-6, 1.0, float("nan")])
    assert masking.select(ious).tolist() == [True, True, True, False, False, False]  # at or below
    assert masking.active and masking.epoch == 1


def test_select_waits_for_the_start_epoch_and_for_a_log():
    masking = MovingObjectMasking(epsilon=0.5, start_epoch=2)
    assert not masking.collecting  # epoch 0: the IoUs are not needed yet
    masking.select(torch.tensor([0.1, 0.2]))
    masking.end_epoch()
    assert masking.collecting and not masking.active  # epoch 1 logs for epoch 2
    assert not masking.select(torch.tensor([0.0, 0.3, 0.5])).any()
    masking.end_epoch()
    assert masking.threshold == pytest.approx(0.3) and masking.select(torch.tensor([0.2, 0.4])).tolist() == [True,
                                                                                                           False]
    masking.end_epoch()
    masking.select(torch.tensor([float("nan")]))  # epoch 3 logs no finite IoU: epoch 4 masks nothing
    assert masking.end_epoch() is None and not masking.select(torch.tensor([0.0])).any()


@pytest.mark.parametrize("epsilon, expected", [(0.0, []), (1.0, [True, True, True])])  # ε = 1: every image
def test_select_at_the_ends_of_epsilon(epsilon, expected):
    masking = MovingObjectMasking(epsilon=epsilon, start_epoch=0)
    masking.select(torch.tensor([0.2, 0.5, 0.8]))
    masking.end_epoch()
    selected = masking.select(torch.tensor([0.2, 0.5, 0.8])).tolist()
    assert selected == (expected or [False, False, False])


def test_state_round_trip_through_a_weights_only_checkpoint():
    masking = MovingObjectMasking(epsilon=0.25, start_epoch=1)
    masking.select(torch.tensor([0.3, 0.6, 0.9, 0.1]))
    masking.end_epoch()
    masking.select(torch.tensor([0.7, float("nan"), 0.2]))  # mid-epoch: the log travels too
    buffer = io.BytesIO()
    torch.save({"masking": masking.state_dict()}, buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)["masking"]
    resumed = MovingObjectMasking(epsilon=0.25, start_epoch=1)
    resumed.load_state_dict(state)
    assert (resumed.epoch, resumed.threshold) == (masking.epoch, masking.threshold)
    assert resumed.log == masking.log == pytest.approx([0.7, 0.2])  # the float32 values, exactly
    batch = torch.tensor([0.1, 0.4, 0.5])
    assert torch.equal(resumed.select(batch), masking.select(batch))
    assert resumed.end_epoch() == masking.end_epoch()
    with pytest.raises(ValueError, match=r"state\['epsilon'\]"):
        MovingObjectMasking(epsilon=0.1, start_epoch=1).load_state_dict(state)


def test_merging_the_logs_of_several_processes():
    g = torch.Generator().manual_seed(4)
    everything = torch.rand(40, generator=g)
    single, first, second = (MovingObjectMasking(0.1, 0) for _ in range(3))
    single.select(everything)
    first.select(everything[:15])
    second.select(everything[15:])
    logs = [first.log, second.log]  # what all_gather_object hands every process
    first.merge(logs)
    second.merge(logs)
    assert single.end_epoch() == first.end_epoch() == second.end_epoch()


def _gather_worker(rank: int, world_size: int, init_file: str, values: list[float], results) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank,
                                         world_size=world_size)
    try:
        masking = MovingObjectMasking(epsilon=0.3, start_epoch=0)
        masking.select(torch.tensor(values[rank::world_size]))
        masking.gather()
        results[rank] = masking.end_epoch()
    finally:
        torch.distributed.destroy_process_group()


@pytest.mark.skipif(not torch.distributed.is_available(), reason="torch.distributed is not available")
def test_gather_across_two_processes(tmp_path):
    values = [0.05 * i for i in range(1, 20)]
    with mp.Manager() as manager:
        results = manager.dict()
        mp.spawn(_gather_worker, args=(2, str(tmp_path / "init"), values, results), nprocs=2, join=True)
        thresholds = dict(results)
    expected = float(np.quantile(values, 0.3))
    assert thresholds[0] == pytest.approx(expected) and thresholds[1] == pytest.approx(expected)


def test_moving_object_mask_applies_mu_to_the_selected_images_only():
    mu = torch.tensor([[[[True, False]]], [[[False, True]]]])
    assert moving_object_mask(mu, torch.tensor([True, False])).tolist() == [[[[True, False]]], [[[True, True]]]]


def test_segmentation_labels_are_the_argmax_without_gradient():
    logits = torch.randn(2, 10, 3, 4, generator=torch.Generator().manual_seed(5), requires_grad=True)
    labels = segmentation_labels(logits)
    assert labels.dtype == torch.int64 and not labels.requires_grad
    assert torch.equal(labels, torch.from_numpy(logits.detach().numpy().argmax(axis=1)))


# -- bad input -----------------------------------------------------------------------------------------------
def test_bad_input_names_the_argument():
    labels = torch.zeros(2, 6, 8, dtype=torch.long)
    with pytest.raises(ValueError, match="target_labels: expected an integer tensor of class ids, got torch.float32"):
        dynamic_mask(labels.float(), labels)
    with pytest.raises(ValueError, match="warped_labels\\[1\\]: expected class ids in 0…9, got 10"):
        dynamic_mask(labels, [labels, labels + 10])
    with pytest.raises(ValueError, match="target_labels: expected class ids in 0…9, got -1"):
        moving_iou(labels - 1, labels)
    with pytest.raises(ValueError, match="warped_labels\\[0\\]: expected B×H×W with B=2, H=6, W=8, got 2×6×7"):
        moving_iou(labels, labels[..., :7])
    with pytest.raises(ValueError, match="valid: expected 2 masks, one per warped source, got 1"):
        dynamic_mask(labels, [labels, labels], [torch.ones(2, 1, 6, 8, dtype=torch.bool)])
    with pytest.raises(ValueError, match="valid\\[0\\]: expected a bool tensor, got torch.float32"):
        dynamic_mask(labels, labels, torch.ones(2, 1, 6, 8))
    with pytest.raises(ValueError, match="classes: expected class ids in 0…9, got 12"):
        dynamic_mask(labels, labels, classes=(4, 12))
    camera = woodscape_camera("FV", 8, 6)
    with pytest.raises(ValueError, match="labels: expected an integer tensor of class ids, got torch.float32"):
        warp_labels(labels.float(), torch.ones(2, 1, 6, 8), torch.eye(4).expand(2, 4, 4), camera)
    with pytest.raises(ValueError, match="range_map: expected B×1×H×W with B=2, H=6, W=8, got 3×1×6×8"):
        warp_labels(labels, torch.ones(3, 1, 6, 8), torch.eye(4).expand(2, 4, 4), camera)
    for epsilon in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(ValueError, match="epsilon: expected a number in \\[0, 1\\]"):
            MovingObjectMasking(epsilon=epsilon)
        with pytest.raises(ValueError, match="epsilon: expected a number in \\[0, 1\\]"):
            MaskingConfig(epsilon=epsilon)
    with pytest.raises(ValueError, match="start_epoch: expected an integer ≥ 0, got -1"):
        MovingObjectMasking(start_epoch=-1)
    with pytest.raises(ValueError, match="ious: expected B, got 2×3"):
        MovingObjectMasking().select(torch.zeros(2, 3))
    with pytest.raises(ValueError, match="ious: expected a floating-point tensor, got torch.int64"):
        MovingObjectMasking().select(torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match="selected: expected B with B=2, got 3"):
        moving_object_mask(torch.ones(2, 1, 6, 8, dtype=torch.bool), torch.ones(3, dtype=torch.bool))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_the_gpu_everything_stays_on_the_device():
    g = torch.Generator().manual_seed(6)
    target, warped = random_labels(g).cuda(), random_labels(g).cuda()
    valid = torch.ones(2, 1, 7, 9, dtype=torch.bool, device="cuda")
    mu, ious = dynamic_mask(target, warped, valid), moving_iou(target, warped, valid)
    assert mu.is_cuda and ious.is_cuda
    assert torch.equal(mu.cpu(), dynamic_mask(target.cpu(), warped.cpu(), valid.cpu()))
    masking = MovingObjectMasking(epsilon=0.5, start_epoch=0)
    masking.select(ious)
    masking.end_epoch()
    selected = masking.select(ious)
    assert selected.is_cuda and moving_object_mask(mu, selected).is_cuda
    assert isinstance(masking.state_dict()["log"], torch.Tensor) and not masking.state_dict()["log"].is_cuda


def test_bad_arguments_are_named():
    labels = torch.zeros(1, 4, 4, dtype=torch.int64)
    with pytest.raises(ValueError, match="^classes: expected a sequence of class ids, got int$"):
        dynamic_mask(labels, [labels], classes=4)
    with pytest.raises(ValueError, match="^warped_labels: expected a tensor or a non-empty sequence of tensors, "
                                         "got list$"):
        dynamic_mask(labels, [])
    mu = torch.ones(1, 1, 4, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="^mu, selected: expected bool tensors, got torch.bool, torch.float32$"):
        moving_object_mask(mu, torch.ones(1, dtype=torch.float32))
    masking = MovingObjectMasking(epsilon=0.1, start_epoch=2)
    with pytest.raises(ValueError, match=r"^logs: expected a sequence of IoU lists \(one per process\), got float$"):
        masking.merge(0.5)
    other = MovingObjectMasking(epsilon=0.2, start_epoch=2).state_dict()
    with pytest.raises(ValueError, match=r"^state\['epsilon'\]: expected 0.1 \(this object's\), got 0.2$"):
        masking.load_state_dict(other)


def test_ties_at_zero_are_masked():
    """More than ε of the images without any overlap puts the ε-quantile at 0: those images, the most
    moving there can be, are masked, not none of them."""
    masking = MovingObjectMasking(epsilon=0.1, start_epoch=1)
    masking.select(torch.tensor([0.0, 0.0, 0.0, 0.4, 0.7, 0.9]))
    assert masking.end_epoch() == 0.0
    assert masking.select(torch.tensor([0.0, 0.01, 0.5, float("nan")])).tolist() == [True, False, False, False]
