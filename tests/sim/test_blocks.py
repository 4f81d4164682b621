"""Loop blocks: StateTap."""

import torch

from torchdnn.plants.chaotic import Duffing
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.blocks import StateTap
from torchdnn.sim.signals import SumOfSines


def test_state_tap_equals_the_tapped_plant_states():
    plant = Duffing()
    loop = ClosedLoop({"plant": plant, "u": SumOfSines([[0.5]], [[0.3]]),
                       "tap": StateTap(plant, (1,))},
                      {"plant.u": "u.value", "tap.x": "plant.x", "tap.u": "u.value"})
    tr = simulate(loop, (0.0, 2.0), 0.01, method="rk4", compile=False, progress=False)
    torch.testing.assert_close(tr["tap.z"], tr["plant.x"][..., 1:], rtol=0.0, atol=1e-12)
