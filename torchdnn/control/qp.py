"""Input-constrained locally optimal control: a batched QP by projected gradient.

Problem (book 6.28 with constraints, appendix C): minimise ``Psi(u) = 2 q^T u + u^T R u``
(``q = P D*``) subject to ``A0 u <= b`` (``b = B0 - A0 u1``). Solved by the gradient
projection procedure (book 14.8, 6.77-6.79):
``u_{k+1} = Pi_U(u_k - tau_k grad Psi(u_k))``, ``grad Psi = 2 q + 2 R u``, with steps
``tau_k = tau0 / (1 + k)^r`` (``r = step_decay`` in (0, 1]: ``tau_k > 0``,
``sum tau_k = inf``, ``tau_k -> 0`` as 6.79 requires; ``r = 0`` gives a constant step).
``tau0 = 1 / (2 lambda_max(R))`` by default (the inverse Lipschitz constant).
The projection onto the polyhedron ``U`` is computed by Dykstra's alternating projections
onto its half-spaces (exact after one sweep when the rows of ``A0`` are pairwise orthogonal
or parallel, e.g. box constraints: :func:`one_sweep_exact`).

Traced stepping (:mod:`torchdnn.sim.tracing`) needs a fixed amount of work: a fixed
number of sweeps (``sweeps``) and of iterations (``early_stop=False``), with the
convergence reported as a tensor, and ``tau0`` given.
"""

from __future__ import annotations

import torch
from torch import Tensor


def _batch_mat(M: Tensor, batch: int) -> Tensor:
    return M.expand(batch, *M.shape[-2:]) if M.dim() == 2 else M


def check_constraint_rows(A0: Tensor) -> None:
    """``A0`` (k, m) or (B, k, m): every row non-zero, else ``ValueError``."""
    if bool(((A0**2).sum(-1) == 0).any()):
        raise ValueError("A0: constraint rows must be non-zero")


def one_sweep_exact(A0: Tensor, tol: float = 1e-12) -> bool:
    """Whether one Dykstra sweep projects exactly onto ``{u : A0 u <= b}`` (any ``b``
    with a non-empty set): the rows of ``A0`` (k, m) are pairwise orthogonal or parallel
    (``|cos| <= tol`` or ``>= 1 - tol``), so the set is a product of intervals along
    orthogonal directions, and clipping to each half-space in turn lands in it."""
    A = A0.to(torch.float64)
    norms = A.norm(dim=-1)
    cos = ((A @ A.T) / (norms[:, None] * norms[None, :])).abs()
    off = ~torch.eye(A.shape[0], dtype=torch.bool)
    return bool(((cos[off] <= tol) | (cos[off] >= 1.0 - tol)).all())


def project_polyhedron(v: Tensor, A0: Tensor, b: Tensor, *, max_sweeps: int = 200,
                       tol: float = 1e-13, sweeps: int | None = None,
                       box: bool = False) -> Tensor:
    """Euclidean projection of ``v`` (B, m) onto ``{u : A0 u <= b}`` (Dykstra).

    ``A0``: (k, m) or (B, k, m); ``b``: (k,) or (B, k). Rows of ``A0`` must be non-zero
    (checked unless ``sweeps`` is given: :func:`check_constraint_rows` once instead).
    Sweeps until the change is ``<= tol (1 + max |x|)`` (at most ``max_sweeps``), or
    exactly ``sweeps`` sweeps (no data-dependent test: traces). ``box=True`` (with
    ``sweeps``) declares ``A0 = [I; -I]`` (:func:`box_constraints`, not read): the sweep
    is :func:`_box_sweeps`, the same floating-point operations in a few tensor ops.
    """
    batch = v.shape[0]
    b = b.to(v.dtype).expand(batch, b.shape[-1])
    if box:
        if sweeps is None:
            raise ValueError("box=True: expected a fixed number of sweeps")
        return _box_sweeps(v, b, sweeps)
    A = _batch_mat(A0.to(v.dtype), batch)
    if sweeps is None:
        check_constraint_rows(A)
    norms2 = (A**2).sum(-1)
    x = v.clone()
    corr = torch.zeros(batch, A.shape[1], v.shape[1], dtype=v.dtype, device=v.device)
    for _ in range(max_sweeps if sweeps is None else sweeps):
        x_start = x
        for i in range(A.shape[1]):
            y = x + corr[:, i]
            a = A[:, i]
            excess = ((a * y).sum(-1) - b[:, i]).clamp_min(0.0)
            x = y - (excess / norms2[:, i]).unsqueeze(-1) * a
            corr[:, i] = y - x
        if sweeps is None and float((x - x_start).abs().max()) <= tol * (
                1.0 + float(x.abs().max())):
            break
    return x


def _box_sweeps(v: Tensor, b: Tensor, sweeps: int) -> Tensor:
    """Dykstra's sweeps of :func:`project_polyhedron` for ``A0 = [I; -I]``, ``b`` (B, 2m)
    = ``[upper; -lower]``. The rows ``e_j`` of a sweep act on distinct coordinates, and so
    do the rows ``-e_j``: taking each block at once gives, coordinate by coordinate, the
    row-by-row operations (``a . y = +-y_j`` and ``|a|^2 = 1`` exactly)."""
    m = v.shape[1]
    upper, minus_lower = b[:, :m], b[:, m:]
    x = v
    corr_upper = corr_lower = torch.zeros_like(v)
    for _ in range(sweeps):
        y = x + corr_upper
        x = y - (y - upper).clamp_min(0.0)
        corr_upper = y - x
        y = x + corr_lower
        x = y + (-y - minus_lower).clamp_min(0.0)
        corr_lower = y - x
    return x


def solve_local_optimal_qp(q: Tensor, R: Tensor, A0: Tensor, b: Tensor, *,
                           u0: Tensor | None = None, max_iter: int = 200, tol: float = 1e-10,
                           tau0: float | None = None, step_decay: float = 0.5,
                           early_stop: bool = True, sweeps: int | None = None,
                           box: bool = False) -> tuple[Tensor, dict[str, Tensor]]:
    """Minimise ``2 q^T u + u^T R u`` s.t. ``A0 u <= b`` by projected gradient (book 14.8).

    Shapes: ``q`` (B, m); ``R`` (m, m) or (B, m, m) SPD; ``A0`` (k, m) or (B, k, m);
    ``b`` (k,) or (B, k). ``u0`` (B, m): start (projected first). Converged when
    ``max |u_{k+1} - u_k| <= tol (1 + max |u|)``: stops there (``early_stop``), or runs
    all ``max_iter`` iterations and tests the last one (``early_stop=False``, with
    ``sweeps`` and ``tau0`` given: no data-dependent branch, the solve traces).
    ``sweeps``, ``box``: Dykstra sweeps per projection, and ``A0 = [I; -I]`` declared
    (:func:`project_polyhedron`).

    Returns ``u`` (B, m) and ``info``: ``iterations`` (0-d), ``violation``
    (B,) = ``max(A0 u - b)`` clipped at 0, ``converged`` (0-d bool).
    """
    if not 0.0 <= step_decay <= 1.0:
        raise ValueError(f"step_decay: expected in [0, 1], got {step_decay}")
    batch = q.shape[0]
    Rb = _batch_mat(R.to(q.dtype), batch)
    Rs = 0.5 * (Rb + Rb.transpose(-1, -2))
    if tau0 is None:
        tau0 = lipschitz_step(Rs)
    u = project_polyhedron(q.new_zeros(q.shape) if u0 is None else u0, A0, b, sweeps=sweeps,
                           box=box)
    converged: bool | Tensor = False
    k = 0
    for k in range(max_iter):
        grad = 2.0 * q + 2.0 * (Rs @ u.unsqueeze(-1)).squeeze(-1)
        step = tau0 / (1.0 + k) ** step_decay
        u_new = project_polyhedron(u - step * grad, A0, b, sweeps=sweeps, box=box)
        delta = (u_new - u).abs().max()
        u = u_new
        converged = delta <= tol * (1.0 + u.abs().max())
        if early_stop and bool(converged):
            break
    if not isinstance(converged, Tensor):  # max_iter = 0
        converged = q.new_full((), converged, dtype=torch.bool)
    info = {"iterations": q.new_full((), k + 1, dtype=torch.int64),
            "violation": constraint_violation(u, A0, b), "converged": converged}
    return u, info


def lipschitz_step(R: Tensor) -> float:
    """The default step ``tau0 = 1 / (2 lambda_max(R))`` of :func:`solve_local_optimal_qp`
    (the inverse Lipschitz constant of the gradient), for ``R`` (m, m) or (B, m, m)
    symmetrised first: the largest over the batch."""
    Rs = 0.5 * (R + R.transpose(-1, -2))
    return 1.0 / (2.0 * float(torch.linalg.eigvalsh(Rs)[..., -1].max()))


def constraint_violation(u: Tensor, A0: Tensor, b: Tensor) -> Tensor:
    """``max(A0 u - b)`` (B,) clipped at 0, for ``u`` (B, m), ``A0`` (k, m) or (B, k, m)."""
    A = _batch_mat(A0.to(u.dtype), u.shape[0])
    return ((A @ u.unsqueeze(-1)).squeeze(-1) - b.to(u.dtype)).amax(-1).clamp_min(0.0)


def box_constraints(lower, upper, n: int) -> tuple[Tensor, Tensor]:
    """``A0 = [I; -I]``, ``B0 = [upper; -lower]`` for ``lower <= u1 + u2 <= upper``."""
    lo = torch.as_tensor(lower, dtype=torch.float64).expand(n)
    hi = torch.as_tensor(upper, dtype=torch.float64).expand(n)
    eye = torch.eye(n, dtype=torch.float64)
    return torch.cat([eye, -eye]), torch.cat([hi, -lo])
