"""scripts/ablation_far_field.py: the far pixels' ratio by angle from the optical axis (chapter 10, section 6),
against a loop over the pixels, and on a prediction whose error is a known function of the angle."""

from __future__ import annotations

import importlib.util
import math
import statistics
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "ablation_far_field.py"


@pytest.fixture(scope="module")
def far_field():
    spec = importlib.util.spec_from_file_location("ablation_far_field", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def scene(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    truth = torch.rand(2, 1, 16, 24, generator=g) * 50  # 0-50 m: some beyond the 40 m cap
    truth[0, 0, :3] = 0  # unknown
    theta = torch.rand(2, 1, 16, 24, generator=g) * math.radians(100)
    return truth, theta


def test_bands_equal_a_loop_over_the_pixels(far_field):
    truth, theta = scene()
    pred = truth * (0.5 + torch.rand(truth.shape, generator=torch.Generator().manual_seed(1)))
    got = far_field.ratios_by_angle(pred, truth, theta)
    far = [(p, t, math.degrees(a)) for p, t, a in zip(pred.flatten().tolist(), truth.flatten().tolist(),
                                                      theta.flatten().tolist()) if 10 <= t < 40]
    for band, (lo, hi) in zip(got["bands"], zip(far_field.ANGLE_EDGES_DEG, far_field.ANGLE_EDGES_DEG[1:])):
        inside = [p / t for p, t, a in far if lo <= a < hi]
        assert band["pixels"] == pytest.approx(len(inside) / len(far))
        # torch's median of an even count is the lower middle value
        assert band["median_ratio"] == pytest.approx(statistics.median_low(inside), rel=1e-6)
    known = [(min(p, 40.0), t) for p, t in zip(pred.flatten().tolist(), truth.flatten().tolist()) if 0 < t < 40]
    share = sum((p - t) ** 2 for p, t in known if t >= 10) / sum((p - t) ** 2 for p, t in known)
    assert got["far_share_of_squared_error"] == pytest.approx(share, rel=1e-5)


def test_a_prediction_shortened_toward_the_axis_is_read_back_band_by_band(far_field):
    truth, theta = scene(2)
    shortening = 0.3 + 0.7 * theta / math.radians(100)  # 0.3 on the axis, 1 at 100°
    got = far_field.ratios_by_angle(truth * shortening, truth, theta)
    for band in got["bands"]:
        lo, hi = band["deg"]
        assert 0.3 + 0.7 * lo / 100 - 1e-6 <= band["median_ratio"] <= 0.3 + 0.7 * hi / 100 + 1e-6
    assert [b["median_ratio"] for b in got["bands"]] == sorted(b["median_ratio"] for b in got["bands"])


def test_a_band_without_far_pixels_has_no_ratio(far_field):
    truth, theta = scene(3)
    got = far_field.ratios_by_angle(truth, truth, theta.clamp(max=math.radians(50)))
    assert [b["median_ratio"] for b in got["bands"]][3:] == [None, None]
    assert got["bands"][0]["median_ratio"] == 1.0
