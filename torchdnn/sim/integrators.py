"""What the simulator knows of its integration methods, in one place: the Butcher tableaux
of the fixed-step methods, their stability polynomials, the methods torchdiffeq accepts,
and the step-size stability of a whole closed loop, linearised.

A loop's fastest decaying modes bound the step of an explicit method: a mode ``lambda``
(Re < 0) decays in the step only while ``|R(dt lambda)| <= 1``, ``R`` the method's
stability polynomial (:func:`stability_factor`). The observers check their own modes
(``HighGainObserver.check_step``); :func:`loop_step_factor` checks the Jacobian of the
loop's whole right-hand side.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.sim.loop import ClosedLoop

#: Butcher tableaux (a, b, c) of the fixed-step methods.
TABLEAUX: dict[str, tuple[list[list[float]], list[float], list[float]]] = {
    "euler": ([[]], [1.0], [0.0]),
    "heun": ([[], [1.0]], [0.5, 0.5], [0.0, 1.0]),
    "rk4": ([[], [0.5], [0.0, 0.5], [0.0, 0.0, 1.0]], [1 / 6, 1 / 3, 1 / 3, 1 / 6],
            [0.0, 0.5, 0.5, 1.0]),
}

#: stability polynomials R(z) of the simulator's explicit methods (coefficients of z^k)
STABILITY_POLYNOMIALS: dict[str, tuple[float, ...]] = {
    "euler": (1.0, 1.0),
    "heun": (1.0, 1.0, 0.5),
    "rk4": (1.0, 1.0, 0.5, 1 / 6, 1 / 24),
}

#: the ``method`` names ``torchdiffeq.odeint`` accepts (torchdiffeq 0.2.x), for the
#: argument checks; ``tests/sim/test_integrators.py`` runs each through ``odeint``
TORCHDIFFEQ_METHODS: tuple[str, ...] = (
    "dopri8", "dopri5", "bosh3", "fehlberg2", "adaptive_heun", "euler", "midpoint",
    "heun2", "heun3", "rk4", "explicit_adams", "implicit_adams", "fixed_adams",
    "scipy_solver",
)


class StiffStepError(ValueError):
    """The integration step is outside the stability region of the observer's modes."""


def stability_factor(z: Tensor, method: str) -> Tensor:
    """``|R(z)|`` of an explicit method (``euler``, ``heun``, ``rk4``) at complex ``z``."""
    if method not in STABILITY_POLYNOMIALS:
        raise ValueError(f"method: expected one of {sorted(STABILITY_POLYNOMIALS)} for the "
                         f"step check, got {method!r}")
    z = torch.as_tensor(z, dtype=torch.complex128)
    r = torch.zeros_like(z)
    for k, c in enumerate(STABILITY_POLYNOMIALS[method]):
        r = r + c * z**k
    return r.abs()


def loop_step_factor(loop: ClosedLoop, dt: float, method: str, *, batch: int = 1,
                     x0: Tensor | None = None, tol: float = 1e-4) -> tuple[float, float]:
    """Linearised step check of ``loop``: eigenvalues ``lambda`` (1/s) of the Jacobian of
    its right-hand side at the flat state ``x0`` (B, N) (default: the loop's initial state
    for ``batch`` samples; pass a state where the right-hand side is differentiable, e.g.
    away from a sign friction's kink), at ``t = dt``. Returns ``(max |R(dt lambda)|`` over
    the decaying modes ``Re lambda < 0``, ``min Re lambda)``; ``(0, NaN)`` for a method
    without a stability polynomial (adaptive ones). Raises :class:`StiffStepError` when a
    decaying mode is amplified by the step by more than ``tol`` per step (an unstable
    step, not an unstable loop; the default 1e-4 ignores rounding-level growth of
    near-neutral modes)."""
    if method not in STABILITY_POLYNOMIALS:
        return 0.0, float("nan")
    if x0 is None:
        x0 = loop.initial_state(batch)
    t = torch.tensor(dt, dtype=torch.float64)
    B, N = x0.shape
    J = torch.autograd.functional.jacobian(lambda x: loop.evaluate(t, x)[0], x0)
    J = J.reshape(B * N, B * N)
    ev = torch.linalg.eigvals(J)
    stable = ev[ev.real < -1e-9]  # modes the step must not destabilise
    factor = float(stability_factor(dt * stable, method).max()) if stable.numel() else 0.0
    if factor > 1 + tol:
        raise StiffStepError(
            f"dt = {dt:g} s with method {method!r}: the linearised loop has eigenvalues down "
            f"to {float(ev.real.min()):.4g} 1/s and |R(dt lambda)| = {factor:.3g} > 1; "
            "reduce dt (or the loop's gains)")
    return factor, float(ev.real.min())


__all__ = ["TABLEAUX", "STABILITY_POLYNOMIALS", "TORCHDIFFEQ_METHODS", "StiffStepError",
           "stability_factor", "loop_step_factor"]
