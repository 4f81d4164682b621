"""The argument checks (torchdnn.validation) and the RMS figures (torchdnn.metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchdnn.metrics import rms, rms_after
from torchdnn.validation import integer, nonnegative, positive, real


class _OwnError(ValueError):
    pass


def test_real_accepts_numbers_and_one_element_tensors():
    assert real("a", 2) == 2.0 and isinstance(real("a", 2), float)
    assert real("a", torch.tensor([1.5])) == 1.5
    assert real("a", np.float64(-3.0)) == -3.0
    assert nonnegative("a", 0) == 0.0 and positive("a", 1e-300) == 1e-300


@pytest.mark.parametrize(("check", "value", "message"), [
    (real, True, "a: expected a finite real number, got True (bool)"),
    (real, "1.0", "a: expected a finite real number, got '1.0' (str)"),
    (real, math.inf, "a: expected a finite number, got inf"),
    (positive, 0.0, "a: expected > 0, got 0.0"),
    (nonnegative, -1, "a: expected >= 0, got -1.0"),
])
def test_number_checks_name_the_parameter(check, value, message):
    with pytest.raises(ValueError) as err:
        check("a", value)
    assert str(err.value) == message


def test_integer_and_own_error_class():
    assert integer("n", 3, 1) == 3 and integer("n", -1, 1, allow=(-1,)) == -1
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=r"^n: expected an integer >= 1"):
            integer("n", bad, 1)
    with pytest.raises(_OwnError, match="^k: expected > 0"):
        real("k", -2.0, positive=True, error=_OwnError)


def test_rms_against_numpy():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    v = torch.randn(11, 3, 2, generator=g, dtype=torch.float64)
    a = v.numpy()
    np.testing.assert_allclose(rms(v, 0).numpy(), np.sqrt((a**2).mean(0)), rtol=1e-15)
    late = a[t.numpy() >= 0.5]
    assert rms_after(t, v, 0.5) == pytest.approx(np.sqrt((late**2).mean()), rel=1e-15)
    assert rms_after(t, v, 0.5, norm=True) == pytest.approx(
        np.sqrt((late**2).sum(-1).mean()), rel=1e-15)
    assert math.isnan(rms_after(t, v, 2.0))  # nothing recorded after t0
