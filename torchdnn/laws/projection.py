"""Robust gradient law with sigma-modification / projection (Ricalde & Sanchez eqs. 12-13).

Row-wise, with identification error ``e_i = x_hat - x`` and regressor ``z`` (L,):

* ``mode="switching"`` (Ricalde eq. 13): ``w_i' = -gamma e_i z`` if ``|w_i| < w_max``,
  else ``w_i' = -gamma e_i z - sigma gamma w_i``;
* ``mode="continuous"`` (Ioannou's continuous switching-sigma): the leakage
  ``sigma_s(|w_i|) gamma w_i`` with ``sigma_s = 0`` for ``|w_i| <= w_max``,
  ``sigma (|w_i| / w_max - 1)`` up to ``2 w_max`` and ``sigma`` beyond (Lipschitz law);
* ``mode="projection"`` (smooth projection, Pomet & Praly 1992): with ``g = -gamma e_i z``
  and ``c = min(1, (|w_i|^2 - w_max^2) / (((1 + delta) w_max)^2 - w_max^2))``,
  ``w_i' = g - c (w_i^T g / |w_i|^2) w_i`` when ``|w_i| > w_max`` and ``w_i^T g > 0``, else
  ``g``; it keeps ``|w_i| <= (1 + delta) w_max`` for every ``w_i(0)`` in that ball
  (there ``d|w_i|^2/dt = 2 (1 - c) w_i^T g`` vanishes on the outer sphere).

Unmodified law (12) is ``sigma = 0`` in the switching mode. Lyapunov function
``V = |e_i|^2 / 2 + tr(W~^T W~) / (2 gamma)`` (Ricalde eq. 10).

The weight matrix ``W`` (n, L) is the state of this component; the identifier reads it
through its weight input. Works for a :class:`torchdnn.identifiers.rhonn.RHONN` (weight
``"W"``, regressor ``z(x)``) and for the ``W1`` of a
:class:`torchdnn.identifiers.dnn.DNNIdentifier` (regressor ``sigma(z)``): anything with
``features(x_hat, x)`` and a weight parameter.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import Tensor, nn

from torchdnn.laws.base import LearningLaw
from torchdnn.sim.component import Signals, StateDict
from torchdnn.validation import nonnegative, positive

if TYPE_CHECKING:
    from torchdnn.identifiers.dnn import DNNIdentifier
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.identifiers.rhonn import RHONN

MODES = ("switching", "continuous", "projection")


def sigma_modification(W: Tensor, G: Tensor, *, gamma: float, w_max: float, sigma: float,
                       mode: str = "switching", delta: float = 0.1) -> Tensor:
    """Row-wise robust modification of the gradient ``G = -gamma e z^T`` (B, n, L) for
    weights ``W`` (B, n, L); returns ``W'`` (Ricalde eq. 13 and variants, module doc)."""
    norm2 = (W * W).sum(-1, keepdim=True)  # (B, n, 1)
    # sqrt has an infinite derivative at 0 (W(0) = 0 in Ricalde): take it where it is > 0
    norm = torch.where(norm2 > 0, norm2, torch.ones_like(norm2)).sqrt() * (norm2 > 0)
    if mode == "switching":
        return torch.where(norm >= w_max, G - sigma * gamma * W, G)
    if mode == "continuous":
        s = sigma * (norm / w_max - 1).clamp(0.0, 1.0)
        return G - s * gamma * W
    if mode == "projection":
        outer2 = ((1 + delta) * w_max) ** 2
        c = ((norm2 - w_max**2) / (outer2 - w_max**2)).clamp(max=1.0)
        wg = (W * G).sum(-1, keepdim=True)
        active = (norm > w_max) & (wg > 0)
        safe = torch.where(active, norm2, torch.ones_like(norm2))
        return torch.where(active, G - c * wg / safe * W, G)
    raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")


class SigmaModificationLaw(LearningLaw):
    """On-line robust law (Ricalde eq. 13) for the weight ``weight`` of ``identifier``.

    Parameters: ``gamma`` > 0 (Ricalde §V: 25), ``w_max`` > 0 (5), ``sigma`` >= 0 (5),
    ``mode`` (module doc), ``delta`` > 0 (projection margin), ``weight``: name of the
    identifier's weight parameter (default ``"W"`` for a RHONN, ``"W1"`` for a DNN).

    State: the weight (n, L), initialised from the identifier's parameter. Inputs
    ``x_hat`` (identifier state), ``x`` (plant state). Outputs ``V_e = |e_i|^2 / 2`` and,
    when ``W_star`` is given, ``V = V_e + tr(W~^T W~) / (2 gamma)`` (eq. 10).
    """

    identifier: DNNIdentifier | MultilayerDNN | RHONN  # one with features(x_hat, x)

    input_names = ("x_hat", "x")
    feedthrough = ("x_hat", "x")

    def __init__(self, identifier: nn.Module, *, gamma: float = 25.0, w_max: float = 5.0,
                 sigma: float = 5.0, mode: str = "switching", delta: float = 0.1,
                 weight: str | None = None, W_star: Tensor | None = None):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if weight is None:
            weight = "W" if isinstance(getattr(identifier, "W", None), nn.Parameter) else "W1"
        param = getattr(identifier, weight, None)
        if not isinstance(param, nn.Parameter):
            raise ValueError(f"weight: the identifier has no weight parameter {weight!r}")
        if not hasattr(identifier, "features"):
            raise ValueError("identifier: needs a features(x_hat, x) regressor")
        self.declare_weights(identifier, (weight,), reads_u=False)
        self.weight, self.mode = weight, mode
        self.gamma = positive("gamma", gamma)
        self.w_max = positive("w_max", w_max)
        self.sigma = nonnegative("sigma", sigma)
        self.delta = positive("delta", delta)
        self.output_names = ("V_e",) + (("V",) if W_star is not None else ())
        self.W_star = None if W_star is None else torch.as_tensor(W_star, dtype=torch.float64)

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x_hat, x = inputs["x_hat"], inputs["x"]
        e = x_hat - x
        z = self.identifier.features(x_hat, x)
        G = -self.gamma * e.unsqueeze(-1) * z.unsqueeze(-2)
        W = state[self.weight]
        return {self.weight: sigma_modification(W, G, gamma=self.gamma, w_max=self.w_max,
                                                sigma=self.sigma, mode=self.mode,
                                                delta=self.delta)}

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = inputs["x_hat"] - inputs["x"]
        Ve = 0.5 * (e * e).sum(-1)
        out = {"V_e": Ve}
        if self.W_star is not None:
            Wt = state[self.weight] - self.W_star.to(e)
            out["V"] = Ve + (Wt**2).sum((-2, -1)) / (2 * self.gamma)
        return out
