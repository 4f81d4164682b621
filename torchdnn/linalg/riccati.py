"""Algebraic and differential Riccati equations in the source's sign convention.

The book (6.25, 6.43, 9.20, 10.19; appendix A, eq. 12.3) uses

    A^T P + P A + P R P + Q = 0,        R = R^T > 0,  Q = Q^T > 0,

which is *not* the LQR form (the quadratic term has the opposite sign): a positive definite
solution exists only under conditions (appendix A, Theorem 12.1, after Willems 1971).

Facts used here (``H = [[A, R], [-Q, -A^T]]`` is Hamiltonian):

* With ``A`` Hurwitz, ``R > 0``, ``Q > 0`` the pairs of Theorem 12.1 are trivially
  stabilisable/observable, and the frequency condition ``S(w) > 0`` for all ``w`` holds iff
  ``H`` has no eigenvalue on the imaginary axis (``S(w) -> I`` as ``|w| -> inf``, and
  ``det S(iw) = 0`` exactly at imaginary eigenvalues of ``H``). Then the *stabilising*
  solution (``A + R P`` Hurwitz) exists; it is the minimal positive solution and is
  positive definite (``P >= P_lyap > 0``, ``A^T P_lyap + P_lyap A = -Q``).
* ``P = X2 X1^{-1}`` with ``[X1; X2]`` spanning the stable invariant subspace of ``H``.
* Newton-Kleinman from ``P = 0`` (first iterate: the Lyapunov solution),
  ``(A + R P_k)^T P_{k+1} + P_{k+1} (A + R P_k) = P_k R P_k - Q``, increases monotonically
  to the same stabilising solution when it exists (concave-operator Newton of Damm and
  Hinrichsen applied to ``S = -P``); ``A + R P_k`` stays Hurwitz along the way.
* The mapping to ``scipy.linalg.solve_continuous_are(a=A, b=I, q=Q, r=-inv(R))`` gives the
  same (stabilising) solution.

Book values (checked numerically, see ``tests/linalg/test_linalg.py``):

* ch. 9 observer, ``A~ = A - K C^T = [[-4.5, -3], [-3, -4.5]]`` (eigenvalues -1.5, -7.5).
  No natural choice of ``R, Q`` built from the printed design matrices (``Lambda^{-1} = 2I``,
  ``D_sigma = [[1, .1], [.1, 1]]``, ``[[3, .1], [.1, 3]]``, ``[[1.1, 1], [1, 1.1]]``,
  ``delta = 0.1``, ``I``) reproduces the printed ``P = [[0.3614, 0.01], [0.01, 0.3614]]``
  (e.g. ``R = Q = I`` gives ``[[0.2245, -0.1575], [-0.1575, 0.2245]]``; ``R = 4I`` has
  no solution). For ``R = I`` the printed ``P`` is the solution for
  ``Q = -(A~^T P + P A~ + P P) = [[3.1819, 2.2512], [2.2512, 3.1819]]`` (positive
  definite). The printed ``P`` is closest (max. error 0.02) to the solution with
  ``A = diag(-1.5, -1.5)`` (not ``A~``), ``R = 0.1 I``, ``Q = 1.1 I``: ``0.3713 I``.
* ch. 10, ``P = 0.84 I`` (``A0`` is not printed): with ``R = I``, ``Q = q I`` it needs
  ``A0 = a I``, ``a = -(0.84^2 + q) / 1.68`` (``q = 4``: ``a = -2.80``; ``q = 1``:
  ``a = -1.015``).
* ch. 7, ``A = -8 I``, ``Q = Qc = I``, reading the printed ``diag(0.84, 0.74, 0.84)`` as the
  ``Lambda`` of (6.25) (as ``docs/theory/control.md`` does):
  ``P = diag(0.062706, 0.062682, 0.062706)``. (Read as ``P`` instead, it would need
  ``Lambda = (16 p - 1) / p^2``, about ``17.6`` for ``p = 0.84``.)
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from torchdnn.sim.shapes import static_shape

from .lyapunov import check_finite_nonempty, check_square, solve_lyapunov

__all__ = [
    "RiccatiError",
    "check_riccati_conditions",
    "riccati_residual",
    "riccati_rhs",
    "solve_riccati",
]

# relative tolerance below which an eigenvalue of H counts as lying on the imaginary axis
_IMAG_AXIS_RTOL = 1e-7


class RiccatiError(ValueError):
    """No (verified) positive definite stabilising solution of ``A^T P + P A + P R P + Q = 0``.

    Attributes:
        conditions: names of the failed conditions (keys of :func:`check_riccati_conditions`
            or ``"X1_invertible"``, ``"P_positive_definite"``, ``"residual"``,
            ``"newton_converged"``).
        indices: for batched input, the batch indices (tuples) that failed.
    """

    def __init__(self, message: str, conditions: list[str], indices: list[tuple[int, ...]]):
        super().__init__(message)
        self.conditions = conditions
        self.indices = indices


def _prepare(**mats: Tensor) -> tuple[list[Tensor], torch.Size]:
    names = list(mats)
    for name in names:
        check_square(name, mats[name])
        if mats[name].dtype.is_complex:
            raise ValueError(f"{name} must be real, got dtype {mats[name].dtype}")
    shapes = {name: static_shape(m) for name, m in mats.items()}
    n = shapes[names[0]][-1]
    for name in names[1:]:
        if shapes[name][-1] != n:
            got = ", ".join(f"{k} {tuple(v.shape)}" for k, v in mats.items())
            raise ValueError(f"{name} must be (..., {n}, {n}) like {names[0]}; got {got}")
    try:
        batch = torch.broadcast_shapes(*(shape[:-2] for shape in shapes.values()))
    except RuntimeError as exc:
        got = ", ".join(f"{k} {tuple(v.shape)}" for k, v in mats.items())
        raise ValueError(f"batch shapes do not broadcast: {got}") from exc
    dtype = mats[names[0]].dtype
    for m in mats.values():
        dtype = torch.promote_types(dtype, m.dtype)
    out = [m.to(dtype).expand(*batch, n, n) for m in mats.values()]
    return out, batch


def _sym(M: Tensor) -> Tensor:
    return 0.5 * (M + M.transpose(-1, -2))


def riccati_residual(P: Tensor, A: Tensor, R: Tensor, Q: Tensor) -> Tensor:
    """Residual ``A^T P + P A + P R P + Q`` of the algebraic Riccati equation (book 6.25).

    All inputs ``(..., n, n)`` with broadcastable batch dimensions. Differentiable.
    """
    (P, A, R, Q), _ = _prepare(P=P, A=A, R=R, Q=Q)
    return A.transpose(-1, -2) @ P + P @ A + P @ R @ P + Q


def riccati_rhs(P: Tensor, A: Tensor, R: Tensor, Q: Tensor) -> Tensor:
    """Right-hand side ``P' = -(A^T P + P A + P R P + Q)`` of the differential Riccati equation.

    Book 6.75 (also 8.5.2 method 3, ch. 7 ``P_c(t)``, 10.25): ``-P' = A^T P + P A + P R_t P
    + Q_t``, integrated forward in time alongside the closed loop with ``P(0)`` the algebraic
    solution at ``t = 0``. At an algebraic solution ``P' = 0``. The result is symmetrised.

    Shapes ``(..., n, n)``, broadcastable; differentiable (usable inside an ODE solver).

    Stability of forward integration: linearised at the stabilising solution ``P*``,
    ``dP' = -((A + R P*)^T dP + dP (A + R P*))`` has eigenvalues ``-(mu_i + mu_j) > 0``
    (``mu`` the eigenvalues of the Hurwitz ``A + R P*``), so ``P*`` is a *repelling*
    equilibrium forward in time: an error ``dP >= 0`` grows like ``exp(-2 mu t)`` and ``P``
    moves to the anti-stabilising (maximal) solution when one exists, an error ``dP <= 0``
    grows until ``P`` escapes to ``-inf`` in finite time. With constant ``A, R, Q`` and exact
    initialisation ``P`` stays put (up to round-off growth); with slowly varying ``R_t, Q_t``
    it does not track the frozen-time algebraic solution. Integrated backward in time (or
    with the sign flipped) ``P*`` is attracting.
    """
    return -_sym(riccati_residual(P, A, R, Q))


def _failed_indices(bad: Tensor) -> list[tuple[int, ...]]:
    if bad.ndim == 0:
        return [()] if bool(bad) else []
    return [tuple(i) for i in torch.nonzero(bad).tolist()]


def _sym_pd(M: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(is_symmetric, min eigenvalue of the symmetric part, is positive definite)."""
    scale = M.abs().amax(dim=(-1, -2)).clamp_min(torch.finfo(M.dtype).tiny)
    asym = (M - M.transpose(-1, -2)).abs().amax(dim=(-1, -2))
    symmetric = asym <= 1e3 * torch.finfo(M.dtype).eps * scale
    lmin = torch.linalg.eigvalsh(_sym(M))[..., 0]
    pd = symmetric & (lmin > 1e2 * torch.finfo(M.dtype).eps * scale)
    return symmetric, lmin, pd


def check_riccati_conditions(A: Tensor, R: Tensor, Q: Tensor) -> dict[str, Tensor]:
    """Report the existence conditions for ``A^T P + P A + P R P + Q = 0``
    (``docs/theory/riccati.md``).

    Conditions of appendix A, Theorem 12.1 (``A`` Hurwitz, ``R > 0``, ``Q > 0``, frequency
    condition, here via the Hamiltonian) and the sufficient matrix inequality of Lemma 12.3,
    ``1/4 T R T^T < A^T R^{-1} A - Q`` with ``T = A^T R^{-1} - R^{-1} A``.

    Inputs ``(..., n, n)`` (broadcast). Returns a dict of tensors of the batch shape
    (0-d for unbatched input), computed in float64:

    * ``A_hurwitz`` (bool), ``A_spectral_abscissa`` (max real part of eig(A); < 0 is good)
    * ``R_symmetric``, ``R_positive_definite`` (bool), ``R_min_eigenvalue``
    * ``Q_symmetric``, ``Q_positive_definite`` (bool), ``Q_min_eigenvalue``
    * ``hamiltonian_no_imaginary_eigenvalues`` (bool: the frequency condition (12.4) holds),
      ``hamiltonian_min_abs_real`` (min ``|Re lambda(H)|``, the distance to failure)
    * ``lemma_12_3`` (bool), ``lemma_12_3_margin`` (min eigenvalue of
      ``A^T R^{-1} A - Q - 1/4 T R T^T``; NaN when ``R`` is not positive definite)
    * ``solvable`` (bool): all of Hurwitz, ``R > 0``, ``Q > 0`` and the Hamiltonian condition,
      i.e. a positive definite stabilising solution exists. Lemma 12.3 is only sufficient.
    """
    for name, M in (("A", A), ("R", R), ("Q", Q)):
        check_square(name, M)
        check_finite_nonempty(name, M)
    (A, R, Q), _ = _prepare(A=A, R=R, Q=Q)
    A, R, Q = (m.detach().to(torch.float64) for m in (A, R, Q))
    n = A.shape[-1]
    out: dict[str, Tensor] = {}
    abscissa = torch.linalg.eigvals(A).real.amax(dim=-1)
    a_scale = A.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    out["A_hurwitz"] = abscissa < -1e2 * torch.finfo(A.dtype).eps * a_scale
    out["A_spectral_abscissa"] = abscissa
    for name, M in (("R", R), ("Q", Q)):
        symmetric, lmin, pd = _sym_pd(M)
        out[f"{name}_symmetric"] = symmetric
        out[f"{name}_positive_definite"] = pd
        out[f"{name}_min_eigenvalue"] = lmin
    Rs, Qs = _sym(R), _sym(Q)
    H = _hamiltonian(A, Rs, Qs)
    min_re = torch.linalg.eigvals(H).real.abs().amin(dim=-1)
    h_scale = H.abs().amax(dim=(-1, -2)).clamp_min(1.0)
    out["hamiltonian_no_imaginary_eigenvalues"] = min_re > _IMAG_AXIS_RTOL * h_scale
    out["hamiltonian_min_abs_real"] = min_re
    r_pd = out["R_positive_definite"]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    R_safe = torch.where(r_pd[..., None, None], Rs, eye)
    Rinv_A = torch.linalg.solve(R_safe, A)  # R^{-1} A
    At_Rinv = Rinv_A.transpose(-1, -2)  # A^T R^{-1}
    T = At_Rinv - Rinv_A
    M = A.transpose(-1, -2) @ Rinv_A - Qs - 0.25 * T @ R_safe @ T.transpose(-1, -2)
    margin = torch.linalg.eigvalsh(_sym(M))[..., 0]
    margin = torch.where(r_pd, margin, torch.full_like(margin, float("nan")))
    out["lemma_12_3"] = r_pd & (margin > 0)
    out["lemma_12_3_margin"] = margin
    out["solvable"] = (
        out["A_hurwitz"]
        & out["R_positive_definite"]
        & out["Q_positive_definite"]
        & out["hamiltonian_no_imaginary_eigenvalues"]
    )
    return out


def _hamiltonian(A: Tensor, R: Tensor, Q: Tensor) -> Tensor:
    top = torch.cat([A, R], dim=-1)
    bottom = torch.cat([-Q, -A.transpose(-1, -2)], dim=-1)
    return torch.cat([top, bottom], dim=-2)


def _hamiltonian_solve(A: Tensor, R: Tensor, Q: Tensor) -> tuple[Tensor, Tensor]:
    """Stable-subspace solution (float64 in, float64 out) and a mask of invertible X1."""
    n = A.shape[-1]
    H = _hamiltonian(A, R, Q).to(torch.complex128)
    lam, V = torch.linalg.eig(H)
    order = torch.argsort(lam.real, dim=-1)[..., :n]
    Vs = torch.gather(V, -1, order.unsqueeze(-2).expand(*V.shape[:-1], n))
    X1, X2 = Vs[..., :n, :], Vs[..., n:, :]
    cond = torch.linalg.cond(X1)
    ok = torch.isfinite(cond) & (cond < 1e12)
    eye = torch.eye(n, dtype=X1.dtype, device=X1.device)
    X1 = torch.where(ok[..., None, None], X1, eye)
    # P = X2 X1^{-1}  <=>  X1^T P^T = X2^T
    P = torch.linalg.solve(X1.transpose(-1, -2), X2.transpose(-1, -2)).transpose(-1, -2)
    return _sym(P.real), ok


def _newton_step(P: Tensor, A: Tensor, R: Tensor, Q: Tensor) -> Tensor:
    """One Newton-Kleinman step: solve (A+RP)^T X + X (A+RP) = P R P - Q (symmetric).

    Kleinman's operator equals the Frechet derivative only on symmetric P: an antisymmetric
    round-off part of P would not be damped, so P and the result are symmetrised.
    """
    P = _sym(P)
    Acl = A + R @ P
    return _sym(solve_lyapunov(Acl, _sym(Q - P @ R @ P), check=False))


def _is_hurwitz(M: Tensor) -> Tensor:
    return torch.linalg.eigvals(M).real.amax(dim=-1) < 0


def _newton_solve(A: Tensor, R: Tensor, Q: Tensor, max_iter: int) -> tuple[Tensor, Tensor, Tensor]:
    """Newton-Kleinman from P = 0 (float64). Returns P, converged mask, stable mask."""
    P = torch.zeros_like(A)
    active = torch.ones(A.shape[:-2], dtype=torch.bool, device=A.device)
    converged = torch.zeros_like(active)
    stable = torch.ones_like(active)
    prev_step = torch.full(A.shape[:-2], float("inf"), dtype=A.dtype, device=A.device)
    for _ in range(max_iter):
        P_new = _newton_step(P, A, R, Q)
        finite = torch.isfinite(P_new).all(dim=-1).all(dim=-1)
        P_new = torch.where(finite[..., None, None], P_new, P)
        step = (P_new - P).abs().amax(dim=(-1, -2))
        size = P_new.abs().amax(dim=(-1, -2)).clamp_min(torch.finfo(A.dtype).tiny)
        st = finite & _is_hurwitz(A + R @ P_new)
        stable = stable & (st | ~active)
        P = torch.where(active[..., None, None], P_new, P)
        # converged: tiny step, or round-off stagnation (step no longer decreasing) near
        # the boundary of solvability where the Lyapunov operator is ill-conditioned
        small = (step <= 1e-13 * size) | ((step <= 1e-8 * size) & (step >= prev_step))
        converged = converged | (active & st & small)
        prev_step = step
        active = active & st & ~converged
        if not bool(active.any()):
            break
    return P, converged, stable


def solve_riccati(
    A: Tensor,
    R: Tensor,
    Q: Tensor,
    *,
    method: Literal["hamiltonian", "newton"] = "hamiltonian",
    rtol: float = 1e-8,
    max_iter: int = 50,
) -> Tensor:
    """Positive definite stabilising solution of ``A^T P + P A + P R P + Q = 0`` (book 6.25).

    Existence: appendix A, Theorem 12.1 (sufficient matrix test: Lemma 12.3); see
    :func:`check_riccati_conditions`.

    Args:
        A: ``(..., n, n)`` Hurwitz matrix.
        R, Q: ``(..., n, n)`` symmetric positive definite (batch dims broadcast with ``A``).
        method: ``"hamiltonian"``: stable invariant subspace of
            ``H = [[A, R], [-Q, -A^T]]``, ``P = X2 X1^{-1}`` (eigendecomposition in
            complex128); ``"newton"``: Newton-Kleinman Lyapunov iterations from ``P = 0``
            (the first iterate is the Lyapunov solution of ``A^T P + P A = -Q``).
        rtol: accepted relative residual
            ``|A^T P + P A + P R P + Q| / (2 |A^T P| + |P R P| + |Q|)`` (max-norms).
        max_iter: Newton iterations (``method="newton"``).

    Returns:
        ``P = P^T > 0`` of the broadcast batch shape and the promoted input dtype, with
        ``A + R P`` Hurwitz. Computed in float64 and finished by one Newton step, through
        which gradients flow: the gradient with respect to ``A, R, Q`` is the implicit one
        (``(A + R P)^T dP + dP (A + R P) = -(dA^T P + P dA + P dR P + dQ)``).

    Raises:
        RiccatiError: naming the failed condition(s) (``A_hurwitz``, ``R_symmetric``,
            ``R_positive_definite``, ``Q_...``, ``hamiltonian_no_imaginary_eigenvalues`` =
            frequency condition of Theorem 12.1, ``X1_invertible``, ``newton_converged``,
            ``P_positive_definite``, ``residual``) and, for batched input, the batch indices.
        ValueError: bad shapes or dtypes, a 0x0 matrix, or a NaN/inf entry (naming the
            argument; checked before any eigenvalue routine).
    """
    if method not in ("hamiltonian", "newton"):
        raise ValueError(f"method must be 'hamiltonian' or 'newton', got {method!r}")
    for name, M in (("A", A), ("R", R), ("Q", Q)):
        check_square(name, M)
        check_finite_nonempty(name, M)
    (A, R, Q), batch = _prepare(A=A, R=R, Q=Q)
    dtype = A.dtype
    if not dtype.is_floating_point:
        raise ValueError(f"A, R, Q must be floating point, got {dtype}")

    def fail(conds: dict[str, Tensor], detail: dict[str, str] | None = None) -> None:
        failed = [k for k, bad in conds.items() if bool(bad.any())]
        if not failed:
            return
        parts = []
        all_idx: set[tuple[int, ...]] = set()
        for k in failed:
            idx = _failed_indices(conds[k])
            all_idx.update(idx)
            extra = f" ({detail[k]})" if detail and k in detail else ""
            where = (
                f" at batch indices {idx[:10]}{' ...' if len(idx) > 10 else ''}" if batch else ""
            )
            parts.append(f"{k} failed{where}{extra}")
        raise RiccatiError(
            "solve_riccati: no positive definite stabilising solution of "
            "A^T P + P A + P R P + Q = 0: " + "; ".join(parts),
            failed,
            sorted(all_idx),
        )

    c = check_riccati_conditions(A, R, Q)
    pre = {
        k: ~c[k]
        for k in (
            "A_hurwitz",
            "R_symmetric",
            "R_positive_definite",
            "Q_symmetric",
            "Q_positive_definite",
        )
    }
    pre["hamiltonian_no_imaginary_eigenvalues"] = ~c["hamiltonian_no_imaginary_eigenvalues"] & (
        c["A_hurwitz"] & c["R_positive_definite"] & c["Q_positive_definite"]
    )
    fail(
        pre,
        {
            "A_hurwitz": "A must be Hurwitz; max Re eig(A) = "
            f"{c['A_spectral_abscissa'].max().item():.3e}",
            "R_positive_definite": f"min eig(R) = {c['R_min_eigenvalue'].min().item():.3e}",
            "Q_positive_definite": f"min eig(Q) = {c['Q_min_eigenvalue'].min().item():.3e}",
            "hamiltonian_no_imaginary_eigenvalues": "H = [[A, R], [-Q, -A^T]] has eigenvalues "
            "on the imaginary axis: the frequency condition of Theorem 12.1 fails, R is too "
            "large for A and Q; min |Re eig(H)| = "
            f"{c['hamiltonian_min_abs_real'].min().item():.3e}",
        },
    )

    A64, R64, Q64 = (m.detach().to(torch.float64) for m in (A, _sym(R), _sym(Q)))
    with torch.no_grad():
        if method == "hamiltonian":
            P64, ok = _hamiltonian_solve(A64, R64, Q64)
            fail({"X1_invertible": ~ok}, {"X1_invertible": "stable subspace not a graph"})
            # two refinement steps (Newton is locally quadratic at the stabilising solution)
            for _ in range(2):
                P64 = _newton_step(P64, A64, R64, Q64)
        else:
            P64, converged, stable = _newton_solve(A64, R64, Q64, max_iter)
            fail(
                {"newton_converged": ~converged},
                {
                    "newton_converged": f"in {max_iter} iterations"
                    + ("; A + R P_k lost stability" if not bool(stable.all()) else "")
                },
            )
    # final Newton step with autograd: value refinement and implicit-function gradients
    A_, R_, Q_ = (m.to(torch.float64) for m in (A, _sym(R), _sym(Q)))
    P = _sym(_newton_step(P64, A_, R_, Q_))
    with torch.no_grad():
        Pd = P.detach()
        pd = torch.linalg.eigvalsh(Pd)[..., 0] > 0
        res = riccati_residual(Pd, A64, R64, Q64).abs().amax(dim=(-1, -2))
        scale = (
            2 * (A64.transpose(-1, -2) @ Pd).abs().amax(dim=(-1, -2))
            + (Pd @ R64 @ Pd).abs().amax(dim=(-1, -2))
            + Q64.abs().amax(dim=(-1, -2))
        )
        rel = res / scale
        bad_res = ~(rel <= rtol)
        fail(
            {"P_positive_definite": ~pd, "residual": bad_res},
            {"residual": f"max relative residual {rel.max().item():.3e} > rtol = {rtol:g}"},
        )
    return P.to(dtype)
