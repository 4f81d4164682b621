"""Ozonation: observability of the compounds (book 9.15-9.17), the differential neuro-observer
(book 9.18-9.21, Theorem 9.1) and the regressor of the rate-constant least squares
(book 9.30-9.31).

Units. The observer runs on **scaled** concentrations ``x = c / c_scale`` (the reactor's
``c_scale = 1e-5 mol/l``), fed with the reconstructed total concentration ``y`` (9.11) in the
same units (``OzonationMeasurement.y``). ``A`` and ``K`` are linear, so they mean the same in
any units; the sigmoid does not: in mol/l, ``sigma(x) ~ x/2 ~ 5e-6`` and ``W sigma(x)`` is
~1e-11 mol/(l s) against ``A x ~ 1.5e-5``, so the network would be inert.

What the printed design can and cannot do (``docs/studies/ozonation.md``): ``y = sum_i c_i`` with
``c_1(0) = c_2(0)`` is the same signal for ``(k_1, k_2)`` and ``(k_2, k_1)``, so nothing that
does not know the ``k_i`` can tell which compound is the fast one. In (9.18)-(9.21) the only
asymmetric datum is ``W*``: with ``A = -1.5 I``, ``K = (3, 3)``, ``x(0) = (1, 1)`` and a
symmetric ``W*`` the two estimates are equal for all t (the learning law keeps ``W - W*`` in
the span of ``(1, ..., 1)``), and the printed ``W*`` (entries ~1e-6) breaks the symmetry by
~1e-6. The observer then estimates the total ``sum_i c_i`` but not the individual ``c_i``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchdnn.linalg import solve_riccati
from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.shapes import static_shape
from torchdnn.validation import positive

#: Printed W* = W(0) of book 9.7.1 (scaled units, see the module docstring). The exponent of
#: entry (2, 1) is unreadable ("-1.75 x 10^-?"); we take 1e-6, the order of its neighbours.
BOOK_W_STAR = ((7.25e-7, -1.09e-6), (-1.75e-6, 7.91e-6))
#: Printed Riccati solution of book 9.7.1 (9.20); see ``torchdnn.linalg.riccati`` for why no
#: natural reading of the printed design matrices reproduces it.
BOOK_P = ((0.3614, 0.01), (0.01, 0.3614))


# ------------------------------------------------------------------ observability (9.15-9.17)
class ObservabilityError(ValueError):
    """The compounds cannot be reconstructed from ``y = sum_i c_i`` (book 9.17 fails)."""


@dataclass
class ObservabilityReport:
    """Result of :func:`check_observability`.

    ``det``: (T,) ``det O_t`` (book 9.16) in units of ``(Q k / v_liq)^(N(N-1)/2)``;
    ``rel_det``: (T,) ``|det O_t|`` divided by its value with all ``|k_l - k_i|`` replaced by
    ``max k`` and ``|Q_t|`` by ``max |Q|`` (1 = well conditioned, 0 = rank deficient);
    ``observable``: ``rel_det > rtol`` at every sample; ``reason``: why not ('' if observable).
    """

    det: Tensor
    rel_det: Tensor
    observable: bool
    reason: str


def observability_matrix(k: Tensor | Sequence[float], Q: Tensor, dQ: Tensor | None = None, *,
                         v_liq: float = 1.0) -> Tensor:
    """Observability matrix ``O_t`` of (9.15) (book 9.16), rows ``y, y', y''`` in terms of c:

    ``O_t = [[1, ..., 1], [-kb_i Q_t], [kb_i (kb_i Q_t^2 - Q_t')]]``, ``kb_i = k_i / v_liq``
    (first ``N`` rows, ``N <= 3`` as in the book).

    Args:
        k: (N,) rate constants, l/(mol s).
        Q: (T,) dissolved ozone, mol; ``dQ``: (T,) its time derivative, mol/s (only
            needed for N = 3; default 0).
        v_liq: liquid volume, l.

    Returns:
        (T, N, N). For any ``N`` its determinant is
        :func:`observability_determinant` (``Q'`` drops out).
    """
    k_t = torch.as_tensor(k, dtype=torch.float64).reshape(-1)
    N = k_t.numel()
    if not 1 <= N <= 3:
        raise ValueError(f"k: observability_matrix builds (9.16) for N <= 3 compounds, got N = "
                         f"{N}; use observability_determinant for larger N")
    Q = torch.as_tensor(Q, dtype=torch.float64).reshape(-1)
    dQ = torch.zeros_like(Q) if dQ is None else torch.as_tensor(dQ, dtype=torch.float64)
    if dQ.shape != Q.shape:
        raise ValueError(f"dQ: expected shape {tuple(Q.shape)} like Q, got {tuple(dQ.shape)}")
    kb = k_t / positive("v_liq", v_liq)
    rows = [torch.ones(Q.shape[0], N, dtype=torch.float64),
            -kb * Q[:, None], kb * (kb * Q[:, None] ** 2 - dQ[:, None])]
    return torch.stack(rows[:N], 1)


def observability_determinant(k: Tensor | Sequence[float], Q: Tensor, *,
                              v_liq: float = 1.0) -> Tensor:
    """``det O_t = (-Q_t)^(N(N-1)/2) prod_{i<l} (kb_l - kb_i)``, ``kb = k / v_liq``, (T,).

    Derivation: row ``j`` of ``O_t`` (the coefficients of ``y^(j)`` in the ``c_i``) obeys
    ``a_{j+1,i} = a_{j,i}' - a_{j,i} kb_i Q``, so it equals ``(-Q)^j kb_i^j`` plus a
    combination of the rows above; ``O_t`` is a lower-triangular matrix with diagonal
    ``(-Q)^j`` times the Vandermonde matrix of ``kb``. Hence (9.17): observable iff
    ``Q_t != 0`` and all ``k_i`` are distinct (the book states it for N = 3).
    """
    k_t = torch.as_tensor(k, dtype=torch.float64).reshape(-1)
    Q = torch.as_tensor(Q, dtype=torch.float64).reshape(-1)
    kb = k_t / positive("v_liq", v_liq)
    N = kb.numel()
    vdm = torch.ones((), dtype=torch.float64)
    for i in range(N):
        for m in range(i + 1, N):
            vdm = vdm * (kb[m] - kb[i])
    return (-Q) ** (N * (N - 1) // 2) * vdm


def check_observability(k: Tensor | Sequence[float], Q: Tensor, *, v_liq: float = 1.0,
                        rtol: float = 1e-6, t: Tensor | None = None,
                        require: bool = False) -> ObservabilityReport:
    """Rank condition (9.17) along a trajectory ``Q_t`` (T,) mol, for rate constants ``k`` (N,).

    Not observable when two rate constants agree to ``rtol * max k`` or when ``rel_det <=
    rtol`` somewhere (Q_t ~ 0, or nearly equal constants). ``require=True`` raises
    :class:`ObservabilityError` with the reason (the equal constants, or the first time
    ``t``, when given, else sample index, and Q_t there) instead of returning a report with
    ``observable=False``.
    """
    k_t = torch.as_tensor(k, dtype=torch.float64).reshape(-1)
    if k_t.numel() < 1 or not bool(torch.isfinite(k_t).all()):
        raise ValueError(f"k: expected (N,) finite rate constants, got {tuple(k_t.shape)}")
    Q = torch.as_tensor(Q, dtype=torch.float64).reshape(-1)
    if Q.numel() < 1:
        raise ValueError("Q: expected at least one sample")
    if not rtol > 0:
        raise ValueError(f"rtol: expected > 0, got {rtol}")
    det = observability_determinant(k_t, Q, v_liq=v_liq)
    N = k_t.numel()
    e = N * (N - 1) // 2
    scale = (Q.abs().max() * k_t.abs().max() / v_liq) ** e
    rel = det.abs() / scale if float(scale) > 0 else torch.zeros_like(det)
    reason = ""
    if N > 1:
        i, m = torch.triu_indices(N, N, 1)
        close = (k_t[i] - k_t[m]).abs() <= rtol * k_t.abs().max()
        if bool(close.any()):
            j = int(torch.nonzero(close)[0])
            reason = (f"k_{int(i[j]) + 1} = {float(k_t[i[j]]):g} and k_{int(m[j]) + 1} = "
                      f"{float(k_t[m[j]]):g} are (nearly) equal: compounds with equal rate "
                      "constants are indistinguishable in y = sum c_i (book 9.17)")
    if not reason and bool((rel <= rtol).any()):
        j = int(torch.nonzero(rel <= rtol)[0])
        where = f"t = {float(t.reshape(-1)[j]):g} s" if t is not None else f"sample {j}"
        reason = (f"O_t (9.16) is nearly singular at {where} (relative |det| "
                  f"{float(rel[j]):.3g} <= rtol = {rtol:g}): Q_t = {float(Q[j]):g} mol there; "
                  "(9.17) needs Q_t != 0 and distinct k_i")
    ok = not reason
    if require and not ok:
        raise ObservabilityError(f"not observable: {reason}")
    return ObservabilityReport(det=det, rel_det=rel, observable=ok, reason=reason)


# ------------------------------------------------------------------ neuro-observer (9.18-9.21)
def book_sigmoid(x: Tensor) -> Tensor:
    """``sigma(x) = 1 / (1 + exp(-2 x)) - 1/2 = tanh(x) / 2`` (book 9.7.1), elementwise."""
    return 0.5 * torch.tanh(x)


def _matrix(name: str, value, n: int) -> Tensor:
    M = torch.as_tensor(value, dtype=torch.float64)
    if M.dim() == 0:
        M = M * torch.eye(n, dtype=torch.float64)
    if M.shape != (n, n):
        raise ValueError(f"{name}: expected a scalar or shape ({n}, {n}), got {tuple(M.shape)}")
    if not bool(torch.isfinite(M).all()):
        raise ValueError(f"{name}: expected finite values")
    return M


def _spd(name: str, M: Tensor) -> Tensor:
    if not torch.allclose(M, M.T, rtol=1e-10, atol=1e-12) or \
            not bool((torch.linalg.eigvalsh(0.5 * (M + M.T)) > 0).all()):
        raise ValueError(f"{name}: expected symmetric positive definite, got {M.tolist()}")
    return M


def neuro_observer_riccati(A, K, *, Lambda1_inv=2.0, Lambda_psi_inv=2.0,
                           W_star=BOOK_W_STAR, Lambda_sigma_inv=2.0,
                           D_sigma=((1.0, 0.1), (0.1, 1.0)), Q0=0.0,
                           delta: float = 0.1) -> Tensor:
    """Solution ``P`` of the Riccati equation of A9.2 (book 9.20):

    ``P At + At^T P + P R P + Qr = 0``, ``At = A - K C^T``, ``C = (1, ..., 1)``,
    ``R = Lambda1^{-1} + Lambda_psi^{-1} + W* Lambda_sigma^{-1} W*^T``,
    ``Qr = D_sigma + Q0 + delta I``. Matrices: scalars (times I) or (N, N).

    Raises :class:`torchdnn.linalg.RiccatiError` when no positive definite stabilising
    solution exists -- which is the case for the printed 9.7.1 design (``R ~ 4 I``); the
    experiment then uses the printed ``P`` (:data:`BOOK_P`), positive definite, which is all
    the learning law (9.21) needs.
    """
    K_t = torch.as_tensor(K, dtype=torch.float64).reshape(-1)
    n = K_t.numel()
    if n < 1:
        raise ValueError("K: expected (N,) observer gains, N >= 1")
    A = _matrix("A", A, n)
    W = torch.as_tensor(W_star, dtype=torch.float64)
    if W.shape[0] != n:
        raise ValueError(f"W_star: expected shape ({n}, k), got {tuple(W.shape)}")
    Ls = _matrix("Lambda_sigma_inv", Lambda_sigma_inv, W.shape[1])
    At = A - K_t[:, None] * torch.ones(1, n, dtype=torch.float64)
    R = _matrix("Lambda1_inv", Lambda1_inv, n) + _matrix("Lambda_psi_inv", Lambda_psi_inv, n) \
        + W @ Ls @ W.T
    Qr = _matrix("D_sigma", D_sigma, n) + _matrix("Q0", Q0, n) \
        + positive("delta", delta) * torch.eye(n, dtype=torch.float64)
    return solve_riccati(At, R, Qr)


class OzonationNeuroObserver(Component):
    """Differential neuro-observer of the compound concentrations (book 9.18, 9.21).

    Observer (9.18), ``C = (1, ..., 1)``, sigmoid of 9.7.1 (:func:`book_sigmoid`)::

        x' = A x + W sigma(x) + K e,        e = y - C^T x

    Learning law (9.21), derived from the Lyapunov function (9.24) read as
    ``V = d^T P d + 1/2 tr(Wt^T D^{-1} Wt)`` (``d = x - c`` the error, ``Wt = W - W*``,
    ``D`` the learning gain)::

        W' = D P N^{-1} [2 C+^T e - M N^{-1} P (W - W*) sigma(x)] sigma(x)^T
        N = C C+ + delta I,  M = C+^T Lambda^{-1} C+ + delta I,  C+ = C^T / |C|^2.

    Derivation (proof of Theorem 9.1): the term ``2 d^T P Wt sigma`` of ``V'`` contains the
    unmeasurable ``d``; write ``d^T = d^T N N^{-1}`` and ``d^T C = -(e + xi)`` (``xi`` the
    reconstruction error of y, 9.10), so ``2 d^T P Wt sigma = -2 (e + xi) C+ N^{-1} P Wt sigma
    + 2 delta d^T N^{-1} P Wt sigma``. Bounding the ``xi`` and ``delta`` cross terms by (9.28)
    (``<= xi^2 Lambda + |.|^2_{Lambda^{-1}}`` and ``<= delta |d|^2 + delta |.|^2``) leaves
    the measurable part ``tr(L Wt)``, ``L = sigma [-2 e C+ + sigma^T Wt^T P N^{-1} M] N^{-1}
    P``; ``d/dt 1/2 tr(Wt^T D^{-1} Wt) = tr(Wt^T D^{-1} W')`` cancels it exactly with the
    law above, and with the Riccati equation (9.20) ``V' <= -d^T Qr d + eta_t`` (9.29).
    (With ``V = ... + tr(...)``, no 1/2, the same argument gives half this ``W'``; the
    garbled (9.24) is read with the 1/2 because the book's ``L_t`` and law have the factor
    2 on ``e``.) Tests: ``tests/studies/ozonation/test_estimation.py`` checks the identity
    ``tr(Wt^T D^{-1} W') = -tr(L Wt)`` and ``V`` non-increasing on a plant that the network
    represents exactly.

    ``C+``: the book defines ``C+ = C^T / |C|^2`` but prints ``N = [[1.1, 1], [1, 1.1]]``,
    which is ``C C^T + delta I``; the derivation holds for any row ``C+`` with
    ``d^T C C+ = (C^T d) C+``. ``c_plus="pinv"`` (default, the definition) or
    ``"transpose"`` (the printed N). ``Lambda^{-1}``: the xi-term weight, a scalar (y is
    scalar); the book's ``Lambda1^{-1} = 2 I``, so 2.

    States: ``x`` (N,) scaled concentrations, ``W`` (N, N). Input: ``y`` (B, 1), the
    reconstructed total concentration (9.11) in the same units. Outputs: ``x_dot`` (B, N),
    the right side of (9.18) (the ``x_hat'`` of the least squares 9.31), and ``e`` (B, 1).
    Defaults = book 9.7.1: ``A = -1.5 I``, ``K = (3, 3)``, ``delta = 0.1``, ``D = 5 I``,
    ``P`` printed (:data:`BOOK_P`), ``W(0) = W* =`` :data:`BOOK_W_STAR`, ``x(0) = (1, 1)``
    (1e-5 mol/l).
    """

    A: Tensor
    K: Tensor
    W_star: Tensor
    W0: Tensor
    x0: Tensor
    P: Tensor
    G_e: Tensor
    G_w: Tensor
    H_w: Tensor

    input_names = ("y",)
    output_names = ("x_dot", "e")
    feedthrough = ("y",)

    def __init__(self, *, A=-1.5, K: Sequence[float] = (3.0, 3.0), W_star=BOOK_W_STAR,
                 P=BOOK_P, D=5.0, delta: float = 0.1, Lambda_inv: float = 2.0,
                 x0: Sequence[float] | None = None, W0=None, c_plus: str = "pinv"):
        super().__init__()
        K_t = torch.as_tensor(K, dtype=torch.float64).reshape(-1)
        n = K_t.numel()
        if n < 1:
            raise ValueError("K: expected (N,) observer gains, N >= 1")
        self.N = n
        A_m = _matrix("A", A, n)
        if not bool((torch.linalg.eigvals(A_m).real < 0).all()):
            raise ValueError(f"A: expected a Hurwitz matrix (book 9.18), got {A_m.tolist()}")
        Ws = torch.as_tensor(W_star, dtype=torch.float64)
        if Ws.shape != (n, n):
            raise ValueError(f"W_star: expected shape ({n}, {n}), got {tuple(Ws.shape)}")
        W0_t = Ws.clone() if W0 is None else torch.as_tensor(W0, dtype=torch.float64)
        if W0_t.shape != (n, n):
            raise ValueError(f"W0: expected shape ({n}, {n}), got {tuple(W0_t.shape)}")
        P_m = _spd("P", _matrix("P", P, n))
        D_m = _spd("D", _matrix("D", D, n))
        delta = positive("delta", delta)
        lam_inv = positive("Lambda_inv", Lambda_inv)
        x0_t = torch.ones(n, dtype=torch.float64) if x0 is None else \
            torch.as_tensor(x0, dtype=torch.float64).reshape(-1)
        if x0_t.shape != (n,):
            raise ValueError(f"x0: expected shape ({n},), got {tuple(x0_t.shape)}")
        C = torch.ones(n, dtype=torch.float64)
        if c_plus == "pinv":
            cp = C / n
        elif c_plus == "transpose":
            cp = C.clone()
        else:
            raise ValueError(f"c_plus: expected 'pinv' or 'transpose', got {c_plus!r}")
        eye = torch.eye(n, dtype=torch.float64)
        Ninv = torch.linalg.inv(torch.outer(C, cp) + delta * eye)
        M = lam_inv * torch.outer(cp, cp) + delta * eye
        self.register_buffer("A", A_m)
        self.register_buffer("K", K_t)
        self.register_buffer("W_star", Ws)
        self.register_buffer("W0", W0_t)
        self.register_buffer("x0", x0_t)
        self.register_buffer("P", P_m)
        self.register_buffer("G_e", 2 * D_m @ P_m @ Ninv @ cp)  # (N,): D P N^-1 2 C+^T
        self.register_buffer("G_w", D_m @ P_m @ Ninv)  # (N, N)
        self.register_buffer("H_w", M @ Ninv @ P_m)  # (N, N)
        self.state_shapes = {"x": (n,), "W": (n, n)}

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {"x": self.x0.to(dtype=dtype, device=device).expand(batch, self.N).clone(),
                "W": self.W0.to(dtype=dtype, device=device).expand(batch, self.N, self.N)
                .clone()}

    def _error(self, state: StateDict, inputs: Signals) -> Tensor:
        y = inputs["y"]
        if static_shape(y)[-1] != 1:
            raise ValueError(f"y: expected (B, 1) total concentration, got {tuple(y.shape)}")
        return y - state["x"].sum(-1, keepdim=True)

    def _x_dot(self, state: StateDict, e: Tensor) -> Tensor:
        x, W = state["x"], state["W"]
        s = book_sigmoid(x)
        return x @ self.A.T + (W @ s.unsqueeze(-1))[..., 0] + e * self.K

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = self._error(state, inputs)
        return {"x_dot": self._x_dot(state, e), "e": e}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        e = self._error(state, inputs)
        s = book_sigmoid(state["x"])
        Wt_s = ((state["W"] - self.W_star) @ s.unsqueeze(-1))[..., 0]  # (B, N)
        r = e * self.G_e - Wt_s @ (self.G_w @ self.H_w).T  # D P N^-1 [2 C+^T e - M N^-1 P Wt s]
        return {"x": self._x_dot(state, e), "W": r.unsqueeze(-1) * s.unsqueeze(-2)}

    def lyapunov(self, x: Tensor, c: Tensor, W: Tensor, D=5.0) -> Tensor:
        """``V = (x - c)^T P (x - c) + 1/2 tr(Wt^T D^{-1} Wt)`` (9.24), needs the true ``c``
        (..., N) (offline diagnostics); ``W`` (..., N, N)."""
        d = x - c
        Dm = _matrix("D", D, self.N).to(x)
        Wt = W - self.W_star.to(x)
        return (d * (d @ self.P.to(x))).sum(-1) + 0.5 * (Wt * (torch.linalg.inv(Dm) @ Wt)) \
            .sum((-1, -2))


class OracleConcentrations(Component):
    """The true concentrations as an "observer" (reference only: they are not measurable).

    Input ``x``: the reactor state (scaled units); outputs ``c`` (B, N), ``c_dot`` (B, N)
    (the exact (9.13) right side) and ``Q`` (B, 1), scaled as the reactor. Feeding them to
    the least squares isolates the estimator (9.31) from the observer (and from Qbar).
    """

    input_names = ("x",)
    output_names = ("c", "c_dot", "Q")
    feedthrough = ("x",)

    def __init__(self, reactor):
        super().__init__()
        self.r = reactor

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x = inputs["x"]
        N = self.r.N
        return {"c": x[..., :N], "c_dot": self.r.equations(t, x, x[..., :0])[..., :N],
                "Q": x[..., N:N + 1]}


class RateRegressor(Component):
    """Regressor of the rate-constant least squares (book 9.30-9.31), per compound.

    The model ``x_i' = -k_i x_i Qbar / v_liq`` (9.15 with the observer's estimate) in scaled
    units reads ``z_i = theta_i phi_i`` with ``phi_i = x_i Qbar`` (x in c_scale, Qbar in
    Q_scale units), ``z_i = -x_i'`` and ``theta_i = k_i Q_scale / v_liq`` (1/s); use
    :meth:`to_rate_constant` to get ``k_i`` in l/(mol s). Outputs ``phi`` (B, N, N) =
    ``diag(phi_i)`` (the N separate scalar regressions of 9.31 as one matrix regressor of
    :class:`torchdnn.laws.LeastSquaresLaw`: ``Gamma`` stays diagonal) and ``z`` (B, N).
    Inputs ``x_hat`` (B, N), ``x_dot`` (B, N), ``Qbar`` (B, 1).

    ``t_on`` (s): ``phi`` and ``z`` are zero before it (the estimator is switched on at
    ``t_on``). Qbar (9.7) needs ``c_gas(t - h)``, so it is only valid from ``t = h``; the
    experiment takes ``t_on = h``.
    """

    input_names = ("x_hat", "x_dot", "Qbar")
    output_names = ("phi", "z")

    def __init__(self, N: int, *, Q_scale: float, v_liq: float, t_on: float = 0.0):
        super().__init__()
        if not (math.isfinite(t_on) and t_on >= 0):
            raise ValueError(f"t_on: expected a finite time >= 0 s, got {t_on}")
        self.t_on = float(t_on)
        if N < 1:
            raise ValueError(f"N: expected >= 1 compounds, got {N}")
        self.N = int(N)
        self.theta_per_k = positive("Q_scale", Q_scale) / positive("v_liq", v_liq)

    def to_rate_constant(self, theta: Tensor) -> Tensor:
        """``theta`` (1/s) -> ``k = theta v_liq / Q_scale`` (l/(mol s))."""
        return theta / self.theta_per_k

    def to_theta(self, k) -> Tensor:
        """``k`` (l/(mol s)) -> ``theta = k Q_scale / v_liq`` (1/s)."""
        return torch.as_tensor(k, dtype=torch.float64) * self.theta_per_k

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        x, xd, qb = inputs["x_hat"], inputs["x_dot"], inputs["Qbar"]
        if (static_shape(x)[-1], static_shape(xd)[-1], static_shape(qb)[-1]) != (self.N, self.N, 1):
            raise ValueError(f"x_hat, x_dot: expected (B, {self.N}) and Qbar (B, 1), got "
                             f"{tuple(x.shape)}, {tuple(xd.shape)}, {tuple(qb.shape)}")
        on = (t >= self.t_on).to(x.dtype)
        return {"phi": torch.diag_embed(x * qb * on), "z": -xd * on}


def settling_time(t: Tensor, rel_err: Tensor, tol: float = 0.05) -> float:
    """First time after which every column of ``rel_err`` (T, p) stays ``<= tol``; ``inf``
    if the last sample is outside."""
    ok = (rel_err.reshape(rel_err.shape[0], -1) <= tol).all(-1)
    if not bool(ok[-1]):
        return math.inf
    bad = torch.nonzero(~ok)
    return float(t[0]) if bad.numel() == 0 else float(t[int(bad[-1]) + 1])
