"""A plant in the class of a DNN model (book 6.2.5 experiments)."""

from __future__ import annotations

import torch

from torchdnn.plants.base import Plant


class MatchedDNNPlant(Plant):
    """``x' = A x + W* sigma(x) + sat(u)`` (n = m = 2), ``sigma = 2/(1+exp(-2x)) - 1``,
    inputs saturated at ``|u_i| <= umax`` (input units): a plant in the class of a DNN
    observer or identifier with the same ``A`` (2, 2) (1/s) and input term, ``W*`` (2, 2)
    (1/s) unknown to it. ``sigma`` is the identifiers' ``Sigmoid(2, 2, 1)`` written out
    (the same operations; plants do not import the identifiers' layer)."""

    A: torch.Tensor
    W: torch.Tensor

    n, m = 2, 2
    x0_default = (0.5, 0.5)

    def __init__(self, A, W, *, umax: float = 5.0, x0=None):
        super().__init__(x0)
        self.register_buffer("A", torch.as_tensor(A, dtype=torch.float64))
        self.register_buffer("W", torch.as_tensor(W, dtype=torch.float64))
        self.umax = float(umax)

    def equations(self, t, x, u):
        us = u.clamp(-self.umax, self.umax)
        sigma = 2.0 * torch.sigmoid(2.0 * x) - 1.0
        return x @ self.A.to(x.dtype).T + sigma @ self.W.to(x.dtype).T + us


__all__ = ["MatchedDNNPlant"]
