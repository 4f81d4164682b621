"""High-gain observer of the joint velocities (book 8.12-8.23, Theorem 8.1).

For ``x1' = x2, x2' = H(x, u), y = x1`` (8.10), ``x1, x2`` in R^n:

    x1_hat' = x2_hat + K1 (x1 - x1_hat) / eps,    x2_hat' = K2 (x1 - x1_hat) / eps^2   (8.12)

with ``[[-K1, I], [-K2, 0]]`` Hurwitz. In ``z1 = x1 - x1_hat``, ``z2 = eps (x2 - x2_hat)``
the error obeys ``eps z' = A z + eps^2 B H`` (8.17), ``A = [[-K1, I], [-K2, 0]]``,
``B = [0; I]``: the error eigenvalues are ``lambda(A) / eps``, so the observer is stiff
for small ``eps`` (book: eps = 0.003).

Scaling of the steady error (what the simulations measure): for slowly varying ``H`` the
quasi-steady error is ``z = -eps^2 A^{-1} B H``, i.e. ``x1 - x1_hat = eps^2 K2^{-1} H`` and
``x2 - x2_hat = eps K1 K2^{-1} H``: the *position* error is O(eps^2) (the bound of
Theorem 8.1 is on z), the *velocity* error only O(eps). Halving eps divides the position
error by 4 and the velocity error by 2.

Step-size check (:meth:`HighGainObserver.check_step`): an explicit Runge-Kutta method with
stability function R is stable on the observer's error modes iff ``|R(dt lambda_i / eps)|
<= 1`` for every eigenvalue of A; too large a step raises :class:`StiffStepError` (or
warns), naming eps, dt, the method and the largest stable step.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence

import torch
from torch import Tensor

from torchdnn.linalg.matrices import as_matrix, cast
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.integrators import STABILITY_POLYNOMIALS, StiffStepError, stability_factor
from torchdnn.sim.shapes import static_shape


class HighGainObserver(Component):
    """High-gain observer (book 8.12) as a loop component.

    ``n``: number of measured positions; ``K1``, ``K2``: (n, n) matrices, vectors
    (diagonal) or scalars (times I), with ``[[-K1, I], [-K2, 0]]`` Hurwitz (checked);
    ``eps > 0`` (dimensionless time-scale factor, book: 0.003). ``y_index``: which entries
    of the input ``y`` are the positions ``x1`` (default: ``y`` is ``x1``, (n,)); for the
    two-link arm wired to ``plant.x = (q, q')`` use ``y_index=(0, 1)``.

    States ``x1_hat``, ``x2_hat`` (n,) (rad, rad/s for the arm), initial values
    ``x1_hat0``/``x2_hat0`` (default 0). Input ``y``. Outputs ``x_hat = (x1_hat, x2_hat)``
    (2n,), ``e = x1 - x1_hat`` (n,) and ``V = z^T P z`` with ``A^T P + P A = -I`` (the
    Lyapunov function of Theorem 8.1's proof, ``z = (x1 - x1_hat, eps (x2 - x2_hat))``;
    it needs x2, so it is evaluated from ``e`` and ``x2_hat`` only when ``y`` carries the
    velocities too, ``y_index`` given and ``y`` has 2n entries ordered ``(x1, x2)``;
    otherwise NaN).

    ``input_matrix`` (2n, m), ours (not in 8.12): a *known* input term ``+ B u`` (input
    ``u``) for plants ``x1' = x2 + B1 u``, ``x2' = H + B2 u``, e.g. the forced Van der Pol of
    ``observer-estimation``; it is no model of ``H``. Without it (the book's form 8.10 has
    ``x1' = x2``) an input in the ``x1`` equation makes ``x2_hat`` estimate ``x1'``.
    """

    K1: Tensor
    K2: Tensor
    A: Tensor
    P: Tensor
    y_index: Tensor | None
    input_matrix: Tensor | None

    output_names = ("x_hat", "e", "V")
    input_names: tuple[str, ...] = ("y",)

    def __init__(self, n: int, *, K1=2.0, K2=1.0, eps: float = 0.003,
                 y_index: Sequence[int] | None = None, x1_hat0=None, x2_hat0=None,
                 input_matrix=None):
        super().__init__()
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"n: expected an int >= 1, got {n!r}")
        if not (isinstance(eps, (int, float)) and math.isfinite(eps) and eps > 0):
            raise ValueError(f"eps: expected a finite number > 0, got {eps!r}")
        self.n, self.eps = n, float(eps)
        K1_, K2_ = as_matrix("K1", K1, n), as_matrix("K2", K2, n)
        A = torch.zeros(2 * n, 2 * n, dtype=torch.float64)
        A[:n, :n], A[:n, n:], A[n:, :n] = -K1_, torch.eye(n, dtype=torch.float64), -K2_
        ev = torch.linalg.eigvals(A)
        if bool((ev.real >= 0).any()):
            raise ValueError("K1, K2: [[-K1, I], [-K2, 0]] must be Hurwitz (book 8.12); "
                             f"eigenvalues {ev.tolist()}")
        self.register_buffer("K1", K1_)
        self.register_buffer("K2", K2_)
        self.register_buffer("A", A)
        self.eigenvalues = ev  # complex: a plain attribute (loop.to(dtype) would cast a buffer)
        from torchdnn.linalg import solve_lyapunov

        self.register_buffer("P", solve_lyapunov(A, torch.eye(2 * n, dtype=torch.float64)))
        if y_index is not None:
            idx = [int(i) for i in y_index]
            if len(idx) != n or any(i < 0 for i in idx):
                raise ValueError(f"y_index: expected {n} non-negative indices, got {y_index}")
            self.register_buffer("y_index", torch.tensor(idx, dtype=torch.long))
            # consecutive entries (e.g. the arm's (0, 1)): a slice, no index_select per call
            self._y_span = (idx[0], idx[0] + n) if idx == list(range(idx[0], idx[0] + n)) \
                else None
        else:
            self.y_index, self._y_span = None, None
        if input_matrix is not None:
            Bu = torch.as_tensor(input_matrix, dtype=torch.float64)
            if Bu.dim() != 2 or Bu.shape[0] != 2 * n or Bu.shape[1] < 1:
                raise ValueError(f"input_matrix: expected shape ({2 * n}, m) (the known "
                                 f"input term of x1_hat, x2_hat), got {tuple(Bu.shape)}")
            self.register_buffer("input_matrix", Bu)
            self.input_names = ("y", "u")
        else:
            self.input_matrix = None
        self.state_shapes = {"x1_hat": (n,), "x2_hat": (n,)}
        self._init = {"x1_hat": x1_hat0, "x2_hat": x2_hat0}

    # ------------------------------------------------------------------ stiffness
    def error_eigenvalues(self) -> Tensor:
        """Eigenvalues ``lambda(A) / eps`` (2n,) complex, 1/s, of the error dynamics."""
        return self.eigenvalues / self.eps

    def max_stable_step(self, method: str = "rk4") -> float:
        """Largest ``dt`` (s) with ``|R(dt lambda_i / eps)| <= 1`` for all error modes,
        by bisection on the first exit from the stability region along each ray."""
        lam = self.error_eigenvalues()
        hi = 1.0
        while bool((stability_factor(hi * lam, method) <= 1 + 1e-12).all()) and hi < 1e6:
            hi *= 2
        lo = 0.0
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            # the stability regions of these methods are star-shaped along these rays
            if bool((stability_factor(mid * lam, method) <= 1 + 1e-12).all()):
                lo = mid
            else:
                hi = mid
        return lo

    def check_step(self, dt: float, method: str = "rk4", *, on_unstable: str = "raise",
                   margin: float = 1.0) -> float:
        """Check that a fixed step ``dt`` (s) of ``method`` is stable on the observer's
        error modes (needs ``dt <= margin * max_stable_step``). Returns the largest
        ``|R(dt lambda_i / eps)|``. ``on_unstable``: ``"raise"`` (:class:`StiffStepError`)
        or ``"warn"`` (``RuntimeWarning``). Adaptive methods (``dopri5``...) control the
        step themselves and are not checked (they pay with many small steps)."""
        if on_unstable not in ("raise", "warn"):
            raise ValueError(f"on_unstable: expected 'raise' or 'warn', got {on_unstable!r}")
        if not dt > 0:
            raise ValueError(f"dt: expected > 0 s, got {dt}")
        if method not in STABILITY_POLYNOMIALS:
            return 0.0
        factor = float(stability_factor(dt * self.error_eigenvalues(), method).max())
        msg = self._unstable(dt, method, margin, factor)
        if msg:
            if on_unstable == "raise":
                raise StiffStepError(msg)
            warnings.warn(msg, RuntimeWarning, stacklevel=2)
        return factor

    def step_check(self, dt: float, method: str) -> str | None:
        """The simulator's hook (:meth:`Component.step_check`): :meth:`check_step`'s
        message for an unstable fixed step, else None (adaptive methods: not checked)."""
        if method not in STABILITY_POLYNOMIALS:
            return None
        factor = float(stability_factor(dt * self.error_eigenvalues(), method).max())
        return self._unstable(dt, method, 1.0, factor)

    def _unstable(self, dt: float, method: str, margin: float, factor: float) -> str | None:
        dt_max = self.max_stable_step(method)
        if dt <= margin * dt_max:
            return None
        return (f"dt = {dt:g} s with method {method!r} is unstable for the high-gain "
                f"observer with eps = {self.eps:g}: error eigenvalues down to "
                f"{float(self.error_eigenvalues().real.min()):.4g} 1/s give |R(dt lambda)| "
                f"= {factor:.3g} > 1; use dt <= {margin * dt_max:.3g} s "
                f"(stability limit {dt_max:.3g} s) or a larger eps")

    # ------------------------------------------------------------------ Component
    def initial_state(self, batch, dtype, device) -> StateDict:
        out = {}
        for k, v in self._init.items():
            v = torch.zeros(self.n) if v is None else torch.as_tensor(v)
            if v.shape not in ((self.n,), (batch, self.n)):
                raise ValueError(f"{k}0: expected shape ({self.n},), got {tuple(v.shape)}")
            out[k] = v.to(dtype=dtype, device=device).expand(batch, self.n).clone()
        return out

    def _x1(self, y: Tensor) -> Tensor:
        if self._y_span is not None and static_shape(y)[-1] >= self._y_span[1]:
            return y[..., self._y_span[0]:self._y_span[1]]
        if self.y_index is not None:
            return y.index_select(-1, self.y_index if self.y_index.device == y.device
                                   else self.y_index.to(y.device))
        if static_shape(y)[-1] != self.n:
            raise ValueError(f"y: expected last dimension n = {self.n} (or give y_index), "
                             f"got {tuple(y.shape)}")
        return y

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        y = inputs["y"]
        x1h, x2h = state["x1_hat"], state["x2_hat"]
        e = self._x1(y) - x1h
        # V is a diagnostic: it needs the measured velocities too (y of width 2n)
        if self.y_index is not None and static_shape(y)[-1] == 2 * self.n:
            z = torch.cat([e, self.eps * (y[..., self.n:] - x2h)], -1)
            V = (z @ cast(self.P, z) * z).sum(-1)
        else:
            V = torch.full_like(e[..., 0], float("nan"))
        return {"x_hat": torch.cat([x1h, x2h], -1), "e": e, "V": V}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = self._x1(inputs["y"]) - state["x1_hat"]
        K1, K2 = cast(self.K1, e), cast(self.K2, e)
        d1, d2 = state["x2_hat"] + (e @ K1.T) / self.eps, (e @ K2.T) / self.eps**2
        if self.input_matrix is not None:
            Bu = inputs["u"] @ cast(self.input_matrix, e).T
            d1, d2 = d1 + Bu[..., : self.n], d2 + Bu[..., self.n:]
        return {"x1_hat": d1, "x2_hat": d2}

    def extra_repr(self) -> str:
        return f"n={self.n}, eps={self.eps:g}"
