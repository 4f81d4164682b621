"""Rate constants of the ozonation compounds from the measured outlet gas alone (ours, beyond
the book): an exponential fit in the integrated dissolved ozone, with its identifiability.

Derivation (plant: book 9.2-9.4, 9.13 with n = 1; ``OzonationReactor``). Let
``G = Q - v_liq y`` (``y = sum_i c_i``). From (9.4) and (9.13),
``Q' - v_liq y' = Ksat (Qmax - Q)``, and the ozone balance (9.2) gives ``G`` from the
measured ``c_gas`` without differentiation::

    G(t) = G(0) + F(t) - v_gas (c_gas(t) - c_gas(0)),  F(t) = int_0^t w_gas (c_gas_in - c_gas)
    int_0^t Q ds = Qmax t - (G(t) - G(0)) / Ksat                      (from G' = Ksat (Qmax - Q))
    Y(t) := int_0^t y ds = (int_0^t Q ds - int_0^t G ds) / v_liq      (definition of G)

(``G(0) = Q0 - v_liq y(0)``: the initial ozone and concentrations are known, as in 9.11).
(9.13) integrates to ``c_i(t) = c_i(0) exp(-k_i tau(t))``, ``tau(t) = int_0^t Q ds / v_liq``,
so the measured pair ``(tau, Y)`` obeys, for every t::

    Y(t) = sum_i c_i(0) int_0^t exp(-k_i tau(s)) ds                          (*)

a sum of exponentials in ``tau`` whose only unknowns are the k_i. Unlike the reconstruction
(9.7), nothing here differentiates c_gas: a c_gas error ``d`` enters ``Y(t)`` and ``tau`` as
``v_gas d(t) / Ksat`` plus integrals of ``d`` (through F, a random walk for white ``d``), so
noise is not amplified by ``1/h``, but the errors of (*) are correlated in time, which the
generalised least squares below accounts for.

:func:`fit_rate_constants` solves (*) by nonlinear least squares on every window
``[0, t_w]`` (a growing-horizon estimate, causal: ``k_hat(t_w)`` uses data up to ``t_w``
only): a grid search over ``log k`` (no start value needed), Levenberg-Marquardt in
``log k``, then generalised least squares with the residual whitened by the map from c_gas
errors to residuals (to first order the maximum-likelihood fit of c_gas itself). The
integrals in (*) are trapezoidal sums over the samples.

Labelling: compounds with equal ``c_i(0)`` enter (*) symmetrically, so only the unordered
set of their k's is identifiable (this is why the book's observer cannot do it); within such
a group we label by rate, ``k_1 >= k_2 >= ...``. Compounds of different ``c_i(0)`` keep
their own label (their amplitude tells them apart).

Identifiability is reported, not assumed: the covariance of ``log k`` follows from the
sensor's noise std (``c_gas_std``, its resolution for noise-free data) and the whitened
Jacobian, and an estimate is returned only where every relative standard error is
``<= max_rel_std`` and the k's differ by more than 2 standard errors; otherwise the window
says why (nothing reacted, e.g. ``Q = 0``; one rate constant fits, e.g. ``k_1 = k_2`` or a
too short transient; or a k is too uncertain).

Units: scaled as the reactor. ``tau_s = int Q ds / Q_scale`` (s), ``theta_i = k_i Q_scale /
v_liq`` (1/s, so that ``k_i tau = theta_i tau_s``), ``Y_s = Y / c_scale`` (s),
``a_i = c_i(0) / c_scale``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.signals import SignalGenerator
from torchdnn.validation import positive


class OzoneBalanceIntegrals(Component):
    """The regressors ``tau_s(t)`` and ``Y_s(t)`` of (*) (module docstring) from the measured
    c_gas, integrated in the loop.

    Input ``x``: the reactor state (scaled); only its c_gas column is read, plus the optional
    sensor ``noise`` (a :class:`SignalGenerator` in cgas_scale units, as in
    ``OzonationMeasurement``). Known: the reactor's parameters, ``Q0``, ``c(0)`` and
    ``c_gas(0)`` (the initial conditions, as in 9.11). States ``F`` =
    ``int w_gas (c_gas_in - c_gas_meas) ds`` and ``IG`` = ``int G ds``, in units of
    ``Q_scale`` mol and ``Q_scale`` mol s. Outputs: ``c_gas`` (B, 1) the measured value
    (cgas_scale), ``tau`` (B, 1) = ``tau_s`` (s) and ``Y`` (B, 1) = ``Y_s`` (s).
    """

    input_names = ("x",)
    output_names = ("c_gas", "tau", "Y")
    feedthrough = ("x",)

    def __init__(self, reactor, noise: SignalGenerator | None = None):
        super().__init__()
        if noise is not None and not isinstance(noise, SignalGenerator):
            raise TypeError(f"noise: expected a SignalGenerator or None, got {type(noise)}")
        self.r = reactor
        self.noise = noise
        self.G0 = reactor.Q0 - reactor.v_liq * float(reactor.c0.sum())  # mol
        self.state_shapes = {"F": (1,), "IG": (1,)}

    def _c_gas(self, t: Tensor, inputs: Signals) -> Tensor:
        cg = self.r.measure(inputs["x"])
        if self.noise is not None:
            cg = cg + self.noise.value(t).to(cg).reshape(-1, 1)
        return cg

    def _G(self, state: StateDict, cg: Tensor) -> Tensor:
        """``G / Q_scale`` (B, 1) from the balance (9.2)."""
        r = self.r
        return (self.G0 + state["F"] * r.Q_scale
                - r.v_gas * (cg - r.c_gas0 / r.cgas_scale) * r.cgas_scale) / r.Q_scale

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        r = self.r
        cg = self._c_gas(t, inputs)
        G = self._G(state, cg)
        int_Q = r.Qmax / r.Q_scale * t - (G - self.G0 / r.Q_scale) / r.Ksat  # Q_scale s
        Y = (int_Q - state["IG"]) * r.Q_scale / (r.v_liq * r.c_scale)
        return {"c_gas": cg, "tau": int_Q, "Y": Y}

    def derivatives(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        r = self.r
        cg = self._c_gas(t, inputs)
        return {"F": r.w_gas * (r.c_gas_in / r.cgas_scale - cg) * r.cgas_scale / r.Q_scale,
                "IG": self._G(state, cg)}


@dataclass
class RateFit:
    """Result of :func:`fit_rate_constants` on W windows ``[0, t_w]``.

    ``t`` (W,) window ends (s); ``theta`` (W, N) fitted ``theta_i`` (1/s), NaN where not
    identifiable; ``theta_fit`` (W, N) the least-squares point everywhere; ``rel_std`` (W, N)
    relative standard errors of theta (inf: singular); ``identifiable`` (W,) bool;
    ``rms_misfit`` (W,) RMS of the whitened residual, the c_gas error that explains the
    misfit (mol/l); ``reason``: why the last window is not identifiable ('' if it is).
    """

    t: Tensor
    theta: Tensor
    theta_fit: Tensor
    rel_std: Tensor
    identifiable: Tensor
    rms_misfit: Tensor
    reason: str


def cumtrapz(f: Tensor, t: Tensor) -> Tensor:
    """Cumulative trapezoidal integral of ``f`` (..., M) over ``t`` (M,), starting at 0."""
    out = torch.zeros_like(f)
    torch.cumsum(0.5 * (f[..., 1:] + f[..., :-1]) * torch.diff(t), -1, out=out[..., 1:])
    return out


def _model(theta: Tensor, a: Tensor, tau: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """Right side of (*) for ``theta`` (W, N): ``m`` (W, M) and ``dm / d log theta``
    (W, N, M)."""
    e = torch.exp(-theta.unsqueeze(-1) * tau)  # (W, N, M)
    m = (a.unsqueeze(-1) * cumtrapz(e, t)).sum(-2)
    J = -(a * theta).unsqueeze(-1) * cumtrapz(tau * e, t)
    return m, J


def _normal_equations(r: Tensor, J: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``SSE`` (W,), ``J^T J`` (W, N, N), ``J^T r`` (W, N) over each window's samples."""
    Jm = J * mask.unsqueeze(-2)
    return (r * r * mask).sum(-1), Jm @ J.transpose(-1, -2), (Jm * r.unsqueeze(-2)).sum(-1)


def _grid_start(Y: Tensor, a: Tensor, tau: Tensor, t: Tensor, ends: Tensor,
                max_cells: float = 1.2e7) -> Tensor:
    """Best point (W, N) of a log-spaced theta grid per window: the range spans rates whose
    decay ``theta tau_s`` is 1e-2 at the end of the data to 1e2 at its first sample."""
    N, M = a.numel(), t.numel()
    pos = tau[tau > 0]
    lo = 1e-2 / float(tau[-1])
    hi = 1e2 / float(pos[0]) if pos.numel() else 1e2 * lo
    G = max(8, min(64, int((max_cells / M) ** (1.0 / N))))
    grid = torch.logspace(math.log10(lo), math.log10(max(hi, 10 * lo)), G, dtype=tau.dtype)
    S = cumtrapz(torch.exp(-grid.unsqueeze(-1) * tau), t)  # (G, M)
    combos = torch.tensor(list(itertools.product(range(G), repeat=N)), dtype=torch.long)
    m = sum(a[i] * S[combos[:, i]] for i in range(N))  # (C, M)
    sse = torch.cumsum((Y - m) ** 2, -1)[:, ends]  # (C, W)
    return grid[combos[sse.argmin(0)]]


def _label(theta: Tensor, C: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
    """Within groups of equal ``a_i``, order theta descending (k_1 >= k_2 ...); permute the
    covariance ``C`` (W, N, N) alike."""
    perm = torch.arange(a.numel()).expand_as(theta).clone()
    for g in torch.unique(a):
        idx = torch.nonzero(a == g).reshape(-1)
        order = torch.argsort(theta[:, idx], -1, descending=True)
        perm[:, idx] = idx[order]
    th = torch.gather(theta, 1, perm)
    Cp = torch.gather(torch.gather(C, 1, perm.unsqueeze(-1).expand_as(C)), 2,
                      perm.unsqueeze(-2).expand_as(C))
    return th, Cp


def rate_order(k, c0) -> Tensor:
    """Rate constants ``k`` (N,) labelled as :func:`fit_rate_constants` labels them:
    descending within each group of equal initial concentration ``c0`` (N,)."""
    k_t = torch.as_tensor(k, dtype=torch.float64).reshape(1, -1)
    a = torch.as_tensor(c0, dtype=torch.float64).reshape(-1)
    if k_t.shape[1] != a.numel():
        raise ValueError(f"k, c0: expected the same length, got {k_t.shape[1]} and "
                         f"{a.numel()}")
    C = torch.zeros(1, a.numel(), a.numel(), dtype=torch.float64)
    return _label(k_t, C, a)[0][0]


def _levenberg_marquardt(phi: Tensor, evaluate, iters: int = 60) -> Tensor:
    """Minimise a windowed sum of squares over ``phi = log theta`` (W, N), all windows at
    once; ``evaluate(phi) -> (SSE (W,), J^T J (W, N, N), -J^T r (W, N))``."""
    lam = torch.full(phi.shape[:1], 1e-3, dtype=phi.dtype)
    sse, A, g = evaluate(phi)
    for _ in range(iters):
        D = torch.diag_embed(A.diagonal(dim1=-2, dim2=-1).clamp_min(1e-300))
        step = torch.linalg.solve(A + lam[:, None, None] * D, g.unsqueeze(-1))[..., 0]
        step = step.clamp(-2.0, 2.0)  # at most a factor e^2 per iteration
        sse2, A2, g2 = evaluate(phi + step)
        ok = sse2 <= sse
        phi = torch.where(ok[:, None], phi + step, phi)
        sse = torch.where(ok, sse2, sse)
        A = torch.where(ok[:, None, None], A2, A)
        g = torch.where(ok[:, None], g2, g)
        lam = torch.where(ok, lam / 3, lam * 4).clamp(1e-12, 1e12)
        if bool((step.abs().max(-1).values < 1e-9).all()):
            break
    return phi


def whiten(x: Tensor, g: Tensor, t: Tensor, balance: OzoneBalanceIntegrals) -> Tensor:
    """``B^-1 x`` along the last axis of ``x`` (W, K, M): ``B`` (M, M) is the linear map
    from c_gas errors at the samples (mol/l) to the residuals of (*), linearised at a fit
    with ``g`` (W, M) = ``dm/dtau_s``. The c_gas error ``d`` gives ``dG = L d``,
    ``L = -(v_gas I + w_gas T)`` (T: cumulative trapezoid), and ``dr = P dG``,
    ``P = alpha I + T diag(beta + gamma g)``, ``alpha = -1/(Ksat v_liq c_scale)``,
    ``beta = -1/(v_liq c_scale)``, ``gamma = 1/(Ksat Q_scale)``. Both are lower triangular
    (causal); ``B^-1 = L^-1 P^-1`` by forward substitution, sample by sample."""
    r = balance.r
    alpha = -1.0 / (r.Ksat * r.v_liq * r.c_scale)
    h = (-1.0 / (r.v_liq * r.c_scale) + g / (r.Ksat * r.Q_scale)).unsqueeze(-2)
    half = torch.cat([t.new_zeros(1), 0.5 * torch.diff(t)]).tolist()
    out = torch.empty_like(x)
    S = x.new_zeros(x.shape[:-1])  # (T diag(h) v)_(j-1) and (T u)_(j-1)
    Su, hv, u = S.clone(), S.clone(), S.clone()
    for j in range(x.shape[-1]):
        hj = h[..., j]
        v = (x[..., j] - S - hv * half[j]) / (alpha + hj * half[j])
        S = S + (hv + hj * v) * half[j]
        hv = hj * v
        u_new = (v + r.w_gas * (Su + u * half[j])) / (-r.v_gas - r.w_gas * half[j])
        Su = Su + (u + u_new) * half[j]
        u = u_new
        out[..., j] = u
    return out


def _gls_normal_equations(phi: Tensor, Y: Tensor, a: Tensor, tau: Tensor, t: Tensor,
                          mask: Tensor, balance) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Whitened residual ``B^-1 r`` and Jacobian at ``phi`` (W, N): ``SSE``, ``A``,
    ``-J^T r`` as :func:`_normal_equations`, and the whitened rows (W, N + 1, M)."""
    theta = phi.exp()
    m, J = _model(theta, a, tau, t)
    g = -(a[:, None] * theta.unsqueeze(-1) * torch.exp(-theta.unsqueeze(-1) * tau)).sum(-2)
    X = torch.cat([(Y - m).unsqueeze(-2), J], -2) * mask.unsqueeze(-2)
    E = whiten(X, g, t, balance) * mask.unsqueeze(-2)
    return (*_normal_equations(E[:, 0], E[:, 1:], mask), E)


def fit_rate_constants(t: Tensor, tau: Tensor, Y: Tensor, balance: OzoneBalanceIntegrals, *,
                       ends: Tensor | None = None, c_gas_std: float, corr_time: float = 0.0,
                       max_rel_std: float = 0.1) -> RateFit:
    """Fit (*) of the module docstring on the windows ``[0, t[ends[w]]]``.

    Two stages: least squares on (*) from a grid start (robust), then generalised least
    squares from there: the residual is whitened, ``e = B^-1 r`` (:func:`whiten`), which is
    the c_gas error sequence that explains the misfit, so the second stage is to first
    order the output-error (maximum likelihood) fit of c_gas itself; c_gas noise reaches
    (*) partly integrated (through ``F``), which the first stage alone weighs badly.
    Covariance of ``log k``: ``sigma^2 (E_J^T E_J)^-1``, ``E_J = B^-1 J``.

    Args:
        t: (M,) sample times (s), increasing, from the start of the batch.
        tau: (M,) ``tau_s`` (s), Y: (M,) ``Y_s`` (s), outputs of ``balance``.
        balance: the :class:`OzoneBalanceIntegrals` that produced them (its reactor gives
            the known parameters and ``c_i(0)``).
        ends: (W,) window end indices into t (default: every sample from the (N+2)-th).
        c_gas_std: std of the c_gas measurement error (mol/l), the sensor's noise or
            resolution, > 0.
        corr_time: correlation time of that error (s); errors are taken white with
            variance ``sigma^2 = c_gas_std^2 max(1, corr_time / dt)`` per sample (the same
            spectral density at low frequency, which is what the integrals in (*) see).
        max_rel_std: an estimate is identifiable when every relative standard error of its
            k_i is at most this and every pair of k's differs by more than 2 standard
            errors.
    """
    t, tau, Y = (torch.as_tensor(v, dtype=torch.float64).reshape(-1) for v in (t, tau, Y))
    a = (balance.r.c0 / balance.r.c_scale).to(torch.float64)
    M, N = t.numel(), a.numel()
    if tau.shape != (M,) or Y.shape != (M,):
        raise ValueError(f"tau, Y: expected shape ({M},) like t, got {tuple(tau.shape)}, "
                         f"{tuple(Y.shape)}")
    if M < N + 2 or not bool((torch.diff(t) > 0).all()):
        raise ValueError(f"t: expected at least {N + 2} increasing sample times, got {M}")
    if not bool((a > 0).all()):
        raise ValueError(f"c0: expected initial concentrations > 0, got {a.tolist()}")
    positive("c_gas_std", c_gas_std)
    if not (corr_time >= 0 and math.isfinite(corr_time)):
        raise ValueError(f"corr_time: expected a finite time >= 0 s, got {corr_time}")
    positive("max_rel_std", max_rel_std)
    ends = torch.arange(N + 1, M) if ends is None else torch.as_tensor(ends).reshape(-1)
    if ends.numel() < 1 or int(ends.min()) < N + 1 or int(ends.max()) >= M:
        raise ValueError(f"ends: expected indices in [{N + 1}, {M - 1}], got {ends.tolist()}")
    M = int(ends.max()) + 1  # later samples are in no window
    t, tau, Y = t[:M], tau[:M], Y[:M]
    mask = (torch.arange(M) <= ends[:, None]).to(t.dtype)  # (W, M)
    n = mask.sum(-1)

    def ols(phi):
        m, J = _model(phi.exp(), a, tau, t)
        return _normal_equations(Y - m, J, mask)

    phi = _levenberg_marquardt(_grid_start(Y, a, tau, t, ends).log(), ols)
    phi = _levenberg_marquardt(phi, lambda p: _gls_normal_equations(p, Y, a, tau, t, mask,
                                                                    balance)[:3], iters=20)
    sse, A, _, E = _gls_normal_equations(phi, Y, a, tau, t, mask, balance)
    var = c_gas_std ** 2 * max(1.0, corr_time / float(torch.diff(t).mean()))
    ev = torch.linalg.eigvalsh(A)
    good = (ev > 1e-12 * ev[:, -1:].abs().clamp_min(1e-300)).all(-1)
    C = var * torch.linalg.pinv(A)
    C = torch.where(good[:, None, None], C, torch.full_like(C, math.inf))
    theta, C = _label(phi.exp(), C, a)
    rel_std = C.diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    sep = _separated(theta, C)
    ok = (rel_std <= max_rel_std).all(-1) & sep
    w = ends.numel() - 1
    reason = ""
    if not bool(ok[w]):
        ec = float(E[w, 1:].sum(0).pow(2).sum())  # whitened d m / d(common log theta)
        e0 = whiten(((Y - a.sum() * t) * mask[w]).reshape(1, 1, M), torch.zeros(1, M), t,
                     balance)[0, 0] * mask[w]  # the misfit of "nothing reacts"
        reason = _why_not(float(t[ends[w]]), float(e0.pow(2).sum() / (n[w] * var)),
                          int(n[w]), float(tau[ends[w]]),
                          float(theta[w].log().mean().exp()) * balance.r.v_liq
                          / balance.r.Q_scale, bool(sep[w]),
                          math.sqrt(var / ec) if ec > 0 else math.inf, rel_std[w],
                          max_rel_std)
    return RateFit(t=t[ends], theta=torch.where(ok[:, None], theta, math.nan),
                   theta_fit=theta, rel_std=rel_std, identifiable=ok,
                   rms_misfit=(sse / n).sqrt(), reason=reason)


def _separated(theta: Tensor, C: Tensor) -> Tensor:
    """(W,) every pair of rates differs by more than 2 standard errors of
    ``log(k_i / k_j)``; equal rates make (*) degenerate (J's columns collinear), so a pair
    that is not separated has no individual values."""
    N = theta.shape[-1]
    if N < 2:
        return torch.ones(theta.shape[0], dtype=torch.bool)
    i, j = torch.triu_indices(N, N, 1)
    phi = theta.log()
    d = (phi[:, i] - phi[:, j]).abs()
    var = C[:, i, i] + C[:, j, j] - 2 * C[:, i, j]
    return (torch.nan_to_num(d * d - 4 * var, nan=-1.0) > 0).all(-1)


def _why_not(tw: float, null_chi2: float, n: int, tau_end: float, k_common: float,
             separated: bool, common_std: float, rel_std: Tensor, max_rel_std: float) -> str:
    """Why the window ending at ``tw`` (s) is not identifiable, in words: "nothing reacts"
    explains the data (its whitened misfit per sample over ``sigma^2``, ``null_chi2``, is
    within 3 std of a chi-square's mean, ``1 + 3 sqrt(2/n)``); the rates are not separated
    but one common rate ``k_common`` (l/(mol s)) is determined; or a k_i is too uncertain
    (the transient is too short for it)."""
    if null_chi2 <= 1 + 3 * math.sqrt(2 / n):
        return (f"no measurable reaction up to t = {tw:g} s: 'nothing reacts' explains the "
                f"c_gas record within its noise (misfit {null_chi2:.3g} sigma^2 per sample); "
                f"int Q dt = {tau_end:.3g} x 1e-8 mol s (Q = 0?)")
    if not separated and common_std <= max_rel_std:
        return (f"one rate constant, k = {k_common:.4g} l/(mol s), fits the data up to "
                f"t = {tw:g} s: the compounds' constants cannot be separated (equal rate "
                "constants, or too short a transient)")
    worst = int(torch.nan_to_num(rel_std, nan=math.inf).argmax())
    if not separated and float(rel_std[worst]) <= max_rel_std:
        return (f"the rate constants are not separated up to t = {tw:g} s: they differ by "
                "less than 2 standard errors (equal rate constants?)")
    return (f"too short a transient up to t = {tw:g} s: relative standard error of "
            f"k{worst + 1} is {float(rel_std[worst]):.3g} > max_rel_std = {max_rel_std:g}")
