"""Dead-zone (robust) Riccati-type learning laws (book ch. 2 robust version, 8.5.1).

The right-hand sides of :class:`~torchdnn.laws.riccati.RiccatiLaw` are multiplied by a
scalar ``s_t`` that switches adaptation off near ``D = 0``:

* ball of radius ``mu``: ``s_t = [1 - mu / |P^{1/2} D|]_+`` (zero while
  ``D^T P D <= mu^2``);
* switch (book 8.5.1, d0 = 0.1): ``s_t = 1`` if ``|D| > d0`` else ``0``.

With unmodelled dynamics bounded so that ``V' <= -D^T Q0 D + eta_bar`` for the plain
law, ``V' <= 0`` outside the ball ``|P^{1/2} D| <= mu``,
``mu = sqrt(eta_bar / lambda_min(P^{-1/2} Q0 P^{-1/2}))`` (:func:`dead_zone_radius`),
and inside it the weights are frozen: they stay bounded (no parameter drift).
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.linalg.matrices import as_matrix, cast
from torchdnn.validation import finite_tensor


def _sqrtm_spd(P: Tensor, inverse: bool = False) -> Tensor:
    evals, evecs = torch.linalg.eigh(P)
    if bool((evals <= 0).any()):
        raise ValueError("P: expected a symmetric positive definite matrix")
    d = evals.rsqrt() if inverse else evals.sqrt()
    return (evecs * d) @ evecs.T


def dead_zone_radius(P, Q0, eta_bar: float) -> float:
    """``mu = sqrt(eta_bar / lambda_min(P^{-1/2} Q0 P^{-1/2}))``
    (``docs/theory/identification.md``).

    ``P`` (n, n) SPD, ``Q0`` (n, n) SPD (scalar/vector accepted), ``eta_bar >= 0`` the
    bound of the unmodelled-dynamics term in ``V'``.
    """
    P_ = finite_tensor("P", torch.as_tensor(P, dtype=torch.float64))
    n = P_.shape[-1]
    Q_ = as_matrix("Q0", Q0, n)
    if bool((torch.linalg.eigvalsh(Q_) <= 0).any()):
        raise ValueError("Q0: expected a symmetric positive definite matrix")
    if not eta_bar >= 0:
        raise ValueError(f"eta_bar: expected >= 0, got {eta_bar}")
    Pm = _sqrtm_spd(P_, inverse=True)
    lam = float(torch.linalg.eigvalsh(Pm @ Q_ @ Pm).min())
    return (float(eta_bar) / lam) ** 0.5


class DeadZoneRiccatiLaw(RiccatiLaw):
    """:class:`RiccatiLaw` with a dead zone (see module docstring).

    Give exactly one of ``mu`` (ball radius in the ``P``-norm, ``mu >= 0``) or ``d0``
    (switch threshold on the Euclidean ``|D|``, ``d0 >= 0``). Other arguments as for
    :class:`RiccatiLaw`. Extra output ``s`` (B,): the dead-zone factor. With ``W_star``
    the output ``V`` is the dead-zone proof's ``[|P^{1/2} D| - mu]_+^2 + sum tr(W~^T W~)/K``
    (non-increasing for an exactly matched plant), not the Riccati ``D^T P D + ...``.
    """

    P_half: Tensor

    def __init__(self, identifier, *, mu: float | None = None, d0: float | None = None,
                 **kwargs):
        super().__init__(identifier, **kwargs)
        if (mu is None) == (d0 is None):
            raise ValueError("mu, d0: give exactly one (ball radius mu or switch threshold d0)")
        if mu is not None and not mu >= 0:
            raise ValueError(f"mu: expected >= 0, got {mu}")
        if d0 is not None and not d0 >= 0:
            raise ValueError(f"d0: expected >= 0, got {d0}")
        self.mu = None if mu is None else float(mu)
        self.d0 = None if d0 is None else float(d0)
        self.register_buffer("P_half", _sqrtm_spd(self.P))
        self.output_names = (*self.output_names, "s")

    def gain(self, D: Tensor) -> Tensor:
        """``s_t`` (B, 1, 1)."""
        if self.mu is not None:
            norm = (D @ cast(self.P_half, D)).norm(dim=-1, keepdim=True)
            s = (1.0 - self.mu / norm.clamp_min(torch.finfo(D.dtype).tiny)).clamp_min(0.0)
        else:
            s = (D.norm(dim=-1, keepdim=True) > self.d0).to(D.dtype)
        return s.unsqueeze(-1)

    def zone_energy(self, D: Tensor) -> Tensor:
        """State part of the dead-zone Lyapunov function (B,): ``[|P^{1/2} D| - mu]_+^2``
        (ball), ``[|D| - d0]_+^2`` (switch, its Euclidean analogue)."""
        if self.mu is not None:
            norm = (D @ cast(self.P_half, D)).norm(dim=-1)
            return (norm - self.mu).clamp_min(0.0) ** 2
        return (D.norm(dim=-1) - self.d0).clamp_min(0.0) ** 2

    def outputs(self, t, state, inputs):
        out = super().outputs(t, state, inputs)
        D = inputs["x_hat"] - inputs["x"]
        out["s"] = self.gain(D)[:, 0, 0]
        if "V" in out:
            # the Lyapunov function of the dead-zone proof, not the inherited Riccati one:
            # V = [|P^1/2 D| - mu]_+^2 + sum tr(W~^T W~) / K_i. Since
            # d/dt [|P^1/2 D| - mu]_+^2 = 2 s_t D^T P D' (s_t the dead-zone factor), the law
            # s_t K P D sigma^T cancels the weight terms exactly as in the plain law.
            out["V"] = out["V"] - out["V_D"] + self.zone_energy(D)
        return out
