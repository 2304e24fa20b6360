"""syndist.metrics against brute-force numpy loops over pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from syndist.metrics import (
    DISTANCE_METRICS,
    ConfusionAccumulator,
    DistanceAccumulator,
    distance_metrics,
    mean_iou,
)
from tests.kitti_release import kitti_reference


def brute_force_image(p, d, cap, median_scaling=False):
    """Eigen et al.'s seven measures of one image, from lists of numbers, in the order of DISTANCE_METRICS."""
    pairs = [(float(a), float(b)) for a, b in zip(p, d) if 1e-3 < b <= cap]
    if not pairs:
        return None
    if median_scaling:
        ps, ds = np.array([a for a, _ in pairs]), np.array([b for _, b in pairs])
        # torch's median is the lower middle value for an even count
        lower = lambda x: np.sort(x)[(len(x) - 1) // 2]
        pairs = [(a * lower(ds) / lower(ps), b) for a, b in pairs]
    pairs = [(min(max(a, 1e-3), cap), b) for a, b in pairs]
    n = len(pairs)
    abs_rel = sum(abs(a - b) / b for a, b in pairs) / n
    sq_rel = sum((a - b) ** 2 / b for a, b in pairs) / n
    rmse = (sum((a - b) ** 2 for a, b in pairs) / n) ** 0.5
    rmse_log = (sum((np.log(a) - np.log(b)) ** 2 for a, b in pairs) / n) ** 0.5
    deltas = [sum(max(a / b, b / a) < 1.25**k for a, b in pairs) / n for k in (1, 2, 3)]
    return [abs_rel, sq_rel, rmse, rmse_log, *deltas]


def _batch(seed, B=3, H=6, W=7):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(B, 1, H, W, generator=g) * 60
    gt[gt < 5] = 0  # holes: no ground truth
    pred = gt.clamp_min(1) * (0.5 + torch.rand(B, 1, H, W, generator=g))
    pred = pred + 50 * (torch.rand(B, 1, H, W, generator=g) > 0.9)  # a few far off
    return pred, gt


@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("cap", [40.0, 80.0])
@pytest.mark.parametrize("median_scaling", [False, True])
def test_distance_metrics_against_loops(seed, cap, median_scaling):
    pred, gt = _batch(seed)
    rows = [brute_force_image(pred[b].flatten(), gt[b].flatten(), cap, median_scaling) for b in range(3)]
    expected = np.mean([r for r in rows if r is not None], axis=0)
    got = distance_metrics(pred, gt, cap, median_scaling=median_scaling)
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], expected, atol=1e-9, rtol=1e-9)
    assert got["images"] == 3


def test_mask_and_empty_images():
    pred, gt = _batch(2)
    mask = torch.zeros_like(gt, dtype=torch.bool)
    mask[0, :, :3] = True  # image 0: top rows only; images 1 and 2: nothing
    got = distance_metrics(pred, gt, 40.0, mask=mask)
    m = mask[0].flatten()
    expected = brute_force_image(pred[0].flatten()[m], gt[0].flatten()[m], 40.0)
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], expected, atol=1e-9, rtol=1e-9)
    assert got["images"] == 1
    nothing = distance_metrics(pred, torch.zeros_like(gt), 40.0)
    assert nothing["images"] == 0 and np.isnan(nothing["abs_rel"])


def test_accumulator_is_mean_over_images_of_a_dataset():
    batches = [_batch(s, B=b) for s, b in ((3, 2), (4, 3))]
    acc = DistanceAccumulator(40.0)
    rows = []
    for pred, gt in batches:
        acc.update(pred, gt)
        rows += [brute_force_image(pred[b].flatten(), gt[b].flatten(), 40.0) for b in range(len(gt))]
    got = acc.compute()
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], np.mean(rows, axis=0), atol=1e-9, rtol=1e-9)
    assert got["images"] == 5


def brute_force_iou(pred, gt, num_classes, ignore_index=None):
    ious = []
    for c in range(num_classes):
        tp = fp = fn = 0
        for p, g in zip(pred.flatten().tolist(), gt.flatten().tolist()):
            if g == ignore_index:
                continue
            tp += p == c and g == c
            fp += p == c and g != c
            fn += p != c and g == c
        ious.append(tp / (tp + fp + fn) if tp + fp + fn else float("nan"))
    return ious


@pytest.mark.parametrize("ignore_index", [None, 0])
def test_mean_iou_against_loops(ignore_index):
    g = torch.Generator().manual_seed(5)
    gt = torch.randint(0, 5, (2, 6, 8), generator=g)  # classes 5..6 never occur
    pred = torch.where(torch.rand(2, 6, 8, generator=g) < 0.6, gt, torch.randint(0, 6, (2, 6, 8), generator=g))
    expected = brute_force_iou(pred, gt, 7, ignore_index)
    got = mean_iou(pred, gt, 7, ignore_index=ignore_index)
    np.testing.assert_allclose(got.per_class.numpy(), expected, atol=1e-12, rtol=1e-12, equal_nan=True)
    assert got.miou == pytest.approx(np.nanmean(expected), abs=1e-12, rel=1e-12)
    acc = ConfusionAccumulator(7, ignore_index)
    acc.update(pred[:1], gt[:1])
    acc.update(pred[1:], gt[1:])
    assert acc.compute().miou == pytest.approx(got.miou, abs=1e-12, rel=1e-12)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="^gt: expected B×1×H×W with B=1, H=4, W=4, got 1×4×4$"):
        distance_metrics(torch.ones(1, 1, 4, 4), torch.ones(1, 4, 4), 40.0)
    with pytest.raises(ValueError, match="^max_distance: expected > 0, got 0$"):
        distance_metrics(torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 4), 0.0)


def test_evaluate_model_median_scaling_against_loops():
    """``evaluate_model(median_scaling=True)``: every image's prediction scaled by median(gt) / median(pred)
    of its valid pixels, the moving pixels' Abs Rel measured on that same scaled prediction."""
    from syndist.evaluation import evaluate_model

    pred, gt = _batch(3)
    moving = torch.zeros_like(gt, dtype=torch.bool)[:, 0]
    moving[:, 2:5, 1:4] = True
    batches = [{"image": torch.zeros(3, 3, 6, 7), "distance_gt": gt, "moving": moving, "pred": pred}]
    got = evaluate_model(None, batches, 40.0, predict=lambda b: b["pred"], median_scaling=True)
    rows = [brute_force_image(pred[b].flatten(), gt[b].flatten(), 40.0, median_scaling=True) for b in range(3)]
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], np.mean(rows, axis=0), atol=1e-9, rtol=1e-6)
    moving_abs_rel = []
    for b in range(3):
        p, d = pred[b].flatten().double(), gt[b].flatten().double()
        valid = (d > 1e-3) & (d <= 40.0)
        lower = lambda x: np.sort(x.numpy())[(len(x) - 1) // 2]
        scaled = (p * lower(d[valid]) / lower(p[valid])).clamp(1e-3, 40.0)
        inside = valid & moving[b].flatten()
        if inside.any():
            moving_abs_rel.append(float(((scaled - d).abs() / d)[inside].mean()))
    assert got["moving_abs_rel"] == pytest.approx(np.mean(moving_abs_rel), rel=1e-6)
    # a prediction off by a constant factor is scored like the right one
    again = evaluate_model(None, batches, 40.0, predict=lambda b: 7.5 * b["pred"], median_scaling=True)
    assert again == pytest.approx(got, rel=1e-5)
    assert evaluate_model(None, batches, 40.0, predict=lambda b: 7.5 * b["pred"])["abs_rel"] > 2 * got["abs_rel"]


def test_confusion_matrix_needs_one_shape():
    from syndist.metrics import confusion_matrix

    with pytest.raises(ValueError, match=r"^pred: expected the shape of gt \(1, 4, 4\), got \(1, 4, 5\)$"):
        confusion_matrix(torch.zeros(1, 4, 5, dtype=torch.int64), torch.zeros(1, 4, 4, dtype=torch.int64), 3)


# -- KITTI: monodepth2's protocol ----------------------------------------------------------------------------

def kitti_frames(seed: int = 0):
    """Fixed predictions at a network's 48×16 and sparse ground truth at two drives' own sizes (KITTI's
    recording days differ), with values at and beyond 80 m, empty pixels, and one frame without any."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:16, 0:48]
    pred = (4.0 + 90.0 * (u / 47.0) * (1 - v / 30.0) + 2.0 * rng.random((3, 16, 48))).astype(np.float32)
    gts = []
    for height, width in ((75, 248), (74, 247)):
        gt = (1.0 + rng.random((height, width)) * 94.0).astype(np.float32)  # some beyond the 80 m cap
        gt[rng.random((height, width)) < 0.6] = 0.0  # sparse, as the laser's projection
        gt[height // 2, : width // 4] = 80.0  # exactly the cap: not counted (strictly below 80 m)
        gts.append(gt)
    return pred, [gts[0], None, gts[1]]


@pytest.mark.parametrize("median_scaling", [False, True])
def test_monodepth2_protocol_matches_an_independent_implementation(median_scaling):
    from syndist.metrics import per_image_monodepth2_metrics

    pred, gts = kitti_frames()
    values, counted = per_image_monodepth2_metrics(
        torch.from_numpy(pred)[:, None], [None if g is None else torch.from_numpy(g)[None] for g in gts],
        median_scaling=median_scaling)
    assert counted.tolist() == [True, False, True]
    assert values[1].isnan().all()
    for b in (0, 2):
        expected = kitti_reference(pred[b].astype(np.float64), gts[b].astype(np.float64), median_scaling)
        np.testing.assert_allclose(values[b].numpy(), expected, atol=1e-6, rtol=1e-6)
    # the accumulator averages the frames that have ground truth and counts the one that has none
    accumulator = DistanceAccumulator(80.0, median_scaling, protocol="monodepth2")
    accumulator.update(torch.from_numpy(pred)[:, None], [None if g is None else torch.from_numpy(g)[None] for g in gts])
    got = accumulator.compute()
    means = np.mean([kitti_reference(pred[b].astype(np.float64), gts[b].astype(np.float64), median_scaling)
                     for b in (0, 2)], axis=0)
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], means, atol=1e-6, rtol=1e-6)
    assert (got["images"], got["skipped"]) == (2, 1)


def test_monodepth2_upsampling_is_opencvs_bilinear_in_inverse_depth():
    from syndist.metrics import upsample_depth

    pred, _ = kitti_frames(1)
    got = upsample_depth(torch.from_numpy(pred)[:, None], (75, 248))[:, 0].numpy()
    for b in range(len(pred)):
        expected = 1.0 / cv2.resize(1.0 / pred[b].astype(np.float64), (248, 75), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(got[b], expected, atol=1e-6, rtol=1e-6)


def test_garg_crop_of_a_full_kitti_image_is_the_box_monodepth2_hard_codes():
    from syndist.metrics import garg_crop_mask

    expected = torch.zeros(375, 1242, dtype=torch.bool)
    expected[153:371, 44:1197] = True  # monodepth2's trainer crops its validation so, for 1242×375
    assert torch.equal(garg_crop_mask(375, 1242), expected)


def test_monodepth2_protocol_refusals_are_named():
    from syndist.metrics import per_image_monodepth2_metrics

    with pytest.raises(ValueError, match=r"protocol: expected one of 'resized', 'monodepth2', got 'eigen'"):
        DistanceAccumulator(80.0, protocol="eigen")
    accumulator = DistanceAccumulator(80.0, protocol="monodepth2")
    with pytest.raises(ValueError, match=r"mask: the 'monodepth2' protocol measures every valid pixel inside the "
                                         r"crop; expected None"):
        accumulator.update(torch.ones(1, 1, 4, 4), [torch.ones(1, 8, 8)], torch.ones(1, 1, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"gts: expected one ground truth \(or None\) per prediction, 2, got 1"):
        per_image_monodepth2_metrics(torch.ones(2, 1, 4, 4), [torch.ones(1, 8, 8)])
    with pytest.raises(ValueError, match=r"gts\[0\]: expected 1×H×W, got 2×8×8"):
        per_image_monodepth2_metrics(torch.ones(1, 1, 4, 4), [torch.ones(2, 8, 8)])


def test_evaluate_model_uses_the_full_resolution_truth_and_refuses_batches_without_it():
    from syndist.evaluation import evaluate_model

    pred, gts = kitti_frames(2)
    truth = [None if g is None else torch.from_numpy(g)[None] for g in gts]
    batch = {"image": torch.zeros(3, 3, 16, 48), "depth_gt_full": truth}
    fixed = torch.from_numpy(pred)[:, None]
    got = evaluate_model(None, [batch], 80.0, predict=lambda b: fixed)  # the protocol follows from the batch
    means = np.mean([kitti_reference(pred[b].astype(np.float64), gts[b].astype(np.float64), False) for b in (0, 2)],
                    axis=0)
    np.testing.assert_allclose([got[k] for k in DISTANCE_METRICS], means, atol=1e-6, rtol=1e-6)
    assert (got["images"], got["skipped"]) == (2, 1)
    resized = {"image": batch["image"], "distance_gt": torch.full((3, 1, 16, 48), 10.0)}
    assert "skipped" not in evaluate_model(None, [resized], 80.0, predict=lambda b: fixed)
    with pytest.raises(ValueError, match=r"protocol 'monodepth2': expected batches with depth_gt_full, each "
                                         r"frame's ground truth at its own resolution"):
        evaluate_model(None, [resized], 80.0, predict=lambda b: fixed, protocol="monodepth2")
