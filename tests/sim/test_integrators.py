"""Integrator facts: the loop step check against the stability polynomials, the torchdiffeq
method names."""

import math

import pytest
import torch

from torchdnn.observers import StiffStepError
from torchdnn.plants.base import Plant
from torchdnn.sim import ClosedLoop
from torchdnn.sim.integrators import TORCHDIFFEQ_METHODS, loop_step_factor


class _Decay(Plant):
    """x' = -a x (1/s): one mode at -a."""

    n, m = 1, 0
    x0_default = (1.0,)

    def __init__(self, a: float):
        super().__init__()
        self.a = a

    def equations(self, t, x, u):
        return -self.a * x


def test_loop_step_factor_is_the_rk4_polynomial_at_the_loop_eigenvalue():
    loop = ClosedLoop({"plant": _Decay(100.0)}, {})
    z = -100.0 * 0.02  # dt lambda = -2: inside RK4's interval (-2.785, 0)
    factor, fastest = loop_step_factor(loop, 0.02, "rk4")
    assert fastest == pytest.approx(-100.0, rel=1e-12)
    assert factor == pytest.approx(abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rel=1e-12)
    with pytest.raises(StiffStepError, match="dt = 0.03 s"):  # dt lambda = -3
        loop_step_factor(loop, 0.03, "rk4")
    assert loop_step_factor(loop, 0.03, "dopri5")[0] == 0.0  # adaptive: not checked


@pytest.mark.parametrize("method", [m for m in TORCHDIFFEQ_METHODS if m != "scipy_solver"])
def test_every_listed_torchdiffeq_method_integrates_a_decay(method):
    """Each name of TORCHDIFFEQ_METHODS is a method torchdiffeq.odeint accepts: x' = -x
    from 1 over [0, 0.5] ends near exp(-0.5) (the least accurate fixed-step methods,
    euler with step 0.05, within 2e-2)."""
    from torchdiffeq import odeint

    t = torch.tensor([0.0, 0.5], dtype=torch.float64)
    fixed = method in ("euler", "midpoint", "heun2", "heun3", "rk4", "explicit_adams",
                       "implicit_adams")
    opts = {"step_size": 0.05} if fixed else None
    x = odeint(lambda t, x: -x, torch.ones(1, dtype=torch.float64), t, method=method,
               options=opts)
    assert float(x[-1]) == pytest.approx(math.exp(-0.5), abs=2e-2)


def test_an_unknown_method_name_is_refused_by_torchdiffeq():
    """The list is what the argument checks accept; a name outside it is refused there."""
    from torchdiffeq import odeint

    with pytest.raises(ValueError):
        odeint(lambda t, x: -x, torch.ones(1), torch.tensor([0.0, 1.0]), method="no-such")
