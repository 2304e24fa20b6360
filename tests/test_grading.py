"""Tests of syndist.grading (chapter 00): the verdicts of ``compare`` and ``check``, every branch.

The references are written out by hand: what ``|got − expected| ≤ atol + rtol·|expected|`` says for
chosen numbers, and the messages the learner must see.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from syndist.grading import check, compare


def test_exact_values_are_reported_exact(capsys):
    assert compare("exact tensor", torch.tensor([1.0, 2.0]), np.array([1.0, 2.0]), atol=0, rtol=0) is True
    line = capsys.readouterr().out
    assert line.startswith("✓ exact tensor") and " exact " in line and "max |diff| = 0" in line


def test_close_values_within_atol_plus_rtol_times_expected(capsys):
    # |diff| = 0.015 ≤ atol + rtol·|expected| = 0.01 + 0.01·1 = 0.02: close.
    assert compare("close", 1.015, 1.0, atol=0.01, rtol=0.01)
    line = capsys.readouterr().out
    assert " close " in line and "max |diff| = 0.015" in line
    # 0.025 > 0.02: wrong, and the message gives the difference and both tolerances.
    with pytest.raises(AssertionError, match=r"^✗ far: max \|diff\| = 0\.025 exceeds atol=0\.01, rtol=0\.01$"):
        compare("far", 1.025, 1.0, atol=0.01, rtol=0.01)
    assert "WRONG" in capsys.readouterr().out


def test_rtol_scales_with_the_reference_not_with_the_answer():
    # expected 100, got 100.5: |diff| 0.5 ≤ 0 + 0.01·100 passes; with the roles swapped at 1, it would not.
    assert compare("relative", 100.5, 100.0, atol=0.0, rtol=0.01)
    with pytest.raises(AssertionError, match="exceeds atol=0, rtol=0.01"):
        compare("relative, small reference", 1.5, 1.0, atol=0.0, rtol=0.01)


def test_a_wrong_shape_is_reported_as_such():
    with pytest.raises(AssertionError, match=r"^✗ shape: wrong shape, expected \(2, 3\), got \(3, 2\)$"):
        compare("shape", torch.zeros(3, 2), torch.zeros(2, 3), atol=1e-6, rtol=0)
    with pytest.raises(AssertionError, match=r"wrong shape, expected \(\), got \(1,\)"):
        compare("scalar against a vector", torch.zeros(1), 0.0, atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    "got, expected",
    [([1.0, math.nan], [1.0, 2.0]), ([1.0, 2.0], [1.0, math.nan]), ([math.nan, math.nan], [1.0, 2.0])],
    ids=["nan in the answer", "nan in the reference", "all nan"],
)
def test_nan_on_one_side_only_is_wrong(got, expected):
    message = "^✗ nan: NaN where the reference has a number \\(or the other way round\\)$"
    with pytest.raises(AssertionError, match=message):
        compare("nan", torch.tensor(got), torch.tensor(expected), atol=1.0, rtol=1.0)


def test_nan_in_the_same_places_is_equal(capsys):
    values = torch.tensor([math.nan, 1.0, math.nan])
    assert compare("nan both", values, values.clone(), atol=0, rtol=0)
    assert " exact " in capsys.readouterr().out
    all_nan = torch.full((2,), math.nan)
    assert compare("all nan both", all_nan, all_nan.clone(), atol=0, rtol=0)


@pytest.mark.filterwarnings("ignore:invalid value encountered in subtract:RuntimeWarning")  # inf − inf in numpy
def test_infinities_compare_equal_only_with_the_same_sign():
    assert compare("inf", torch.tensor([math.inf, 1.0]), torch.tensor([math.inf, 1.0]), atol=0, rtol=0)
    with pytest.raises(AssertionError):
        compare("inf sign", torch.tensor([-math.inf]), torch.tensor([math.inf]), atol=1.0, rtol=1.0)


def test_tensors_requiring_grad_and_in_other_dtypes_are_compared_as_float64():
    got = torch.tensor([0.1, 0.2], dtype=torch.float32, requires_grad=True)
    assert compare("float32 vs float64", got, np.array([0.1, 0.2]), atol=1e-7, rtol=0)
    assert compare("int vs float", torch.tensor([1, 2]), [1.0, 2.0], atol=0, rtol=0)


def test_check_prints_or_raises(capsys):
    check(True, "a true condition")
    assert capsys.readouterr().out == "✓ a true condition\n"
    check(torch.tensor(True), "a true tensor")
    with pytest.raises(AssertionError, match="^✗ a false condition$"):
        check(False, "a false condition")
    with pytest.raises(AssertionError, match="^✗ a false tensor$"):
        check(torch.tensor(False), "a false tensor")
