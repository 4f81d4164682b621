"""MatchedDNNPlant, a plant in the class of a DNN model."""

import torch

from torchdnn.plants.matched import MatchedDNNPlant


def test_matched_plant_is_A_x_plus_W_tanh_x_plus_saturated_u():
    A, W = [[-3.0, 1.0], [-1.0, -3.0]], [[1.0, 0.5], [-0.75, 1.0]]
    plant = MatchedDNNPlant(A, W, umax=2.0)
    x = torch.tensor([[0.3, -1.2], [2.0, 0.1]], dtype=torch.float64)
    u = torch.tensor([[5.0, -0.5], [-3.0, 1.0]], dtype=torch.float64)
    ref = (x @ torch.tensor(A, dtype=torch.float64).T
           + torch.tanh(x) @ torch.tensor(W, dtype=torch.float64).T + u.clamp(-2.0, 2.0))
    torch.testing.assert_close(plant.equations(torch.tensor(0.0), x, u), ref, rtol=1e-14,
                               atol=1e-14)
