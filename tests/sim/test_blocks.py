"""Blocks that moved out of the experiments: StateTap, MatchedDNNPlant, loop_step_factor."""

import pytest
import torch

from torchdnn.observers import StiffStepError
from torchdnn.plants.base import Plant
from torchdnn.plants.chaotic import Duffing
from torchdnn.plants.matched import MatchedDNNPlant
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.blocks import StateTap
from torchdnn.sim.integrators import loop_step_factor
from torchdnn.sim.signals import SumOfSines


class _Decay(Plant):
    """x' = -a x (1/s): one mode at -a."""

    n, m = 1, 0
    x0_default = (1.0,)

    def __init__(self, a: float):
        super().__init__()
        self.a = a

    def equations(self, t, x, u):
        return -self.a * x


def test_state_tap_equals_the_tapped_plant_states():
    plant = Duffing()
    loop = ClosedLoop({"plant": plant, "u": SumOfSines([[0.5]], [[0.3]]),
                       "tap": StateTap(plant, (1,))},
                      {"plant.u": "u.value", "tap.x": "plant.x", "tap.u": "u.value"})
    tr = simulate(loop, (0.0, 2.0), 0.01, method="rk4", compile=False, progress=False)
    torch.testing.assert_close(tr["tap.z"], tr["plant.x"][..., 1:], rtol=0.0, atol=1e-12)


def test_matched_plant_is_A_x_plus_W_tanh_x_plus_saturated_u():
    A, W = [[-3.0, 1.0], [-1.0, -3.0]], [[1.0, 0.5], [-0.75, 1.0]]
    plant = MatchedDNNPlant(A, W, umax=2.0)
    x = torch.tensor([[0.3, -1.2], [2.0, 0.1]], dtype=torch.float64)
    u = torch.tensor([[5.0, -0.5], [-3.0, 1.0]], dtype=torch.float64)
    ref = (x @ torch.tensor(A, dtype=torch.float64).T
           + torch.tanh(x) @ torch.tensor(W, dtype=torch.float64).T + u.clamp(-2.0, 2.0))
    torch.testing.assert_close(plant.equations(torch.tensor(0.0), x, u), ref, rtol=1e-14,
                               atol=1e-14)


def test_loop_step_factor_is_the_rk4_polynomial_at_the_loop_eigenvalue():
    loop = ClosedLoop({"plant": _Decay(100.0)}, {})
    z = -100.0 * 0.02  # dt lambda = -2: inside RK4's interval (-2.785, 0)
    factor, fastest = loop_step_factor(loop, 0.02, "rk4")
    assert fastest == pytest.approx(-100.0, rel=1e-12)
    assert factor == pytest.approx(abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rel=1e-12)
    with pytest.raises(StiffStepError, match="dt = 0.03 s"):  # dt lambda = -3
        loop_step_factor(loop, 0.03, "rk4")
    assert loop_step_factor(loop, 0.03, "dopri5")[0] == 0.0  # adaptive: not checked
