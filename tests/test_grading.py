"""Tests of syndist.grading (chapter 00): the verdicts of ``compare`` and ``check``, every branch, and the
refusals of ``forbid``.

The references are written out by hand: what ``|got − expected| ≤ atol + rtol·|expected|`` says for
chosen numbers, and the messages the learner must see.
"""

from __future__ import annotations

import functools
import math
import re

import numpy as np
import pytest
import torch

from syndist.grading import check, compare, forbid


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


# forbid: package functions that refuse to be called while a check runs a learner's code.


def _double(x, factor=2):
    return factor * x


def _triple(x):
    return 3 * x


def _refusal(name: str) -> str:
    return f"^{re.escape(f'✗ your answer calls {name}: this exercise asks you to write it yourself')}$"


DOUBLE = f"{__name__}._double"


def test_forbid_refuses_inside_the_block_and_restores_after():
    with forbid(_double):
        with pytest.raises(AssertionError, match=_refusal(DOUBLE)):
            _double(1)
        with pytest.raises(AssertionError, match=_refusal(DOUBLE)):
            _double(x=1, factor=5)  # whatever the arguments
        assert _triple(2) == 6  # only what is named
    assert _double(2) == 4 and _double(2, factor=5) == 10


def test_forbid_restores_when_the_block_raises():
    with pytest.raises(ValueError, match="the learner's own error"), forbid(_double):
        raise ValueError("the learner's own error")
    assert _double(2) == 4
    with pytest.raises(AssertionError, match=_refusal(DOUBLE)), forbid(_double):
        _double(1)  # the refusal itself leaves the block
    assert _double(3) == 6


def test_forbid_by_dotted_name_reaches_names_imported_before():
    from syndist.mtl import optimal_sigma as imported_before

    with forbid("syndist.mtl.optimal_sigma"):
        with pytest.raises(AssertionError, match=_refusal("syndist.mtl.optimal_sigma")):
            imported_before(1.0)
        import syndist.mtl

        with pytest.raises(AssertionError, match=_refusal("syndist.mtl.optimal_sigma")):
            syndist.mtl.optimal_sigma(1.0)
    # σ³ = σ + 1 at L = 1: the plastic number, once the function is itself again.
    compare("optimal σ after the block", imported_before(1.0), 1.324717957244746, atol=1e-12, rtol=0)


def test_forbid_refuses_a_layer_forward_through_the_call_and_a_decorated_method():
    from syndist.models.attention import LocalSelfAttention

    torch.manual_seed(0)
    layer = LocalSelfAttention(4, 8, kernel_size=3, heads=2)
    x = torch.randn(1, 4, 5, 6)
    name = "syndist.models.attention.LocalSelfAttention"
    with forbid(f"{name}.forward", f"{name}.attention_weights"):  # attention_weights is under @torch.no_grad()
        with pytest.raises(AssertionError, match=_refusal(f"{name}.forward")):
            layer(x)
        with pytest.raises(AssertionError, match=_refusal(f"{name}.attention_weights")):
            layer.attention_weights(x)
    assert layer(x).shape == (1, 8, 5, 6)
    # Every pixel's weights sum to 1 over its neighbours: the method works again.
    compare("attention weights after the block", layer.attention_weights(x).sum(dim=(2, 3)), torch.ones(1, 2, 5, 6),
            atol=1e-5, rtol=0)


def test_one_forbid_guards_several_blocks_nested_or_in_turn():
    refuse = forbid(_double, _double, _triple)  # a name given twice counts once
    assert repr(refuse) == f"forbid({DOUBLE}, {__name__}._triple)"
    for _ in range(2):
        with refuse:
            with refuse:
                pass
            with pytest.raises(AssertionError, match=_refusal(DOUBLE)):
                _double(1)  # still refused: the outer block has not ended
        assert _double(1) == 2 and _triple(1) == 3
    with forbid(_triple), forbid(_double):
        with pytest.raises(AssertionError, match=_refusal(f"{__name__}._triple")):
            _triple(1)
    assert _triple(1) == 3


def test_forbid_as_a_decorator():
    @forbid(_double)
    def learners_answer(x):
        return _double(x)

    with pytest.raises(AssertionError, match=_refusal(DOUBLE)):
        learners_answer(1)
    assert _double(1) == 2


def test_forbid_rejects_what_it_cannot_refuse():
    def closure_over(value):
        def inner():
            return value

        return inner

    @functools.lru_cache
    def cached(x):
        return x

    with pytest.raises(TypeError, match="math.hypot is not a plain Python function"):
        forbid("math.hypot")  # a builtin
    with pytest.raises(TypeError, match="not a plain Python function"):
        forbid(torch.nn.Linear)  # a class
    with pytest.raises(TypeError, match="not a plain Python function"):
        forbid(closure_over(1))
    with pytest.raises(TypeError, match=r"^forbid: .*\.cached is cached \(functools\.lru_cache\): a cached call would "
                                        r"not reach it$"):
        forbid(cached)
    with pytest.raises(AttributeError):
        forbid("syndist.masking.no_such_function")
    with pytest.raises(TypeError):
        forbid(_double, "math.hypot")  # nothing is refused when one target is wrong
    assert _double(1) == 2
