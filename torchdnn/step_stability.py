"""Step-size stability of a whole closed loop, linearised (fixed-step explicit methods).

A loop's fastest decaying modes bound the step of an explicit method: a mode ``lambda``
(Re < 0) decays in the step only while ``|R(dt lambda)| <= 1``, ``R`` the method's
stability polynomial (:func:`~torchdnn.observers.high_gain.stability_factor`). The
observers check their own modes (``HighGainObserver.check_step``); this checks the
Jacobian of the loop's whole right-hand side.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchdnn.observers.high_gain import STABILITY_POLYNOMIALS, StiffStepError, stability_factor
from torchdnn.sim import ClosedLoop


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


__all__ = ["loop_step_factor"]
