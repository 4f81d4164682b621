"""Input-constrained locally optimal control: a batched QP by projected gradient.

Problem (book 6.28 with constraints, appendix C): minimise ``Psi(u) = 2 q^T u + u^T R u``
(``q = P D*``) subject to ``A0 u <= b`` (``b = B0 - A0 u1``). Solved by the gradient
projection procedure (book 14.8, 6.77-6.79):
``u_{k+1} = Pi_U(u_k - tau_k grad Psi(u_k))``, ``grad Psi = 2 q + 2 R u``, with steps
``tau_k = tau0 / (1 + k)^r`` (``r = step_decay`` in (0, 1]: ``tau_k > 0``,
``sum tau_k = inf``, ``tau_k -> 0`` as 6.79 requires; ``r = 0`` gives a constant step).
``tau0 = 1 / (2 lambda_max(R))`` by default (the inverse Lipschitz constant).
The projection onto the polyhedron ``U`` is computed by Dykstra's alternating projections
onto its half-spaces (exact after one sweep for box constraints).
"""

from __future__ import annotations

import torch
from torch import Tensor


def _batch_mat(M: Tensor, batch: int) -> Tensor:
    return M.expand(batch, *M.shape[-2:]) if M.dim() == 2 else M


def project_polyhedron(v: Tensor, A0: Tensor, b: Tensor, *, max_sweeps: int = 200,
                       tol: float = 1e-13) -> Tensor:
    """Euclidean projection of ``v`` (B, m) onto ``{u : A0 u <= b}`` (Dykstra).

    ``A0``: (k, m) or (B, k, m); ``b``: (k,) or (B, k). Rows of ``A0`` must be non-zero.
    """
    batch = v.shape[0]
    A = _batch_mat(A0.to(v.dtype), batch)
    b = b.to(v.dtype).expand(batch, A.shape[1])
    norms2 = (A**2).sum(-1)
    if bool((norms2 == 0).any()):
        raise ValueError("A0: constraint rows must be non-zero")
    x = v.clone()
    corr = torch.zeros(batch, A.shape[1], v.shape[1], dtype=v.dtype, device=v.device)
    for _ in range(max_sweeps):
        x_start = x
        for i in range(A.shape[1]):
            y = x + corr[:, i]
            a = A[:, i]
            excess = ((a * y).sum(-1) - b[:, i]).clamp_min(0.0)
            x = y - (excess / norms2[:, i]).unsqueeze(-1) * a
            corr[:, i] = y - x
        if float((x - x_start).abs().max()) <= tol * (1.0 + float(x.abs().max())):
            break
    return x


def solve_local_optimal_qp(q: Tensor, R: Tensor, A0: Tensor, b: Tensor, *,
                           u0: Tensor | None = None, max_iter: int = 200, tol: float = 1e-10,
                           tau0: float | None = None, step_decay: float = 0.5
                           ) -> tuple[Tensor, dict[str, Tensor]]:
    """Minimise ``2 q^T u + u^T R u`` s.t. ``A0 u <= b`` by projected gradient (book 14.8).

    Shapes: ``q`` (B, m); ``R`` (m, m) or (B, m, m) SPD; ``A0`` (k, m) or (B, k, m);
    ``b`` (k,) or (B, k). ``u0`` (B, m): warm start (projected first). Stops when
    ``max |u_{k+1} - u_k| <= tol (1 + max |u|)``.

    Returns ``u`` (B, m) and ``info``: ``iterations`` (0-d), ``violation``
    (B,) = ``max(A0 u - b)`` clipped at 0, ``converged`` (0-d bool).
    """
    if not 0.0 <= step_decay <= 1.0:
        raise ValueError(f"step_decay: expected in [0, 1], got {step_decay}")
    batch = q.shape[0]
    Rb = _batch_mat(R.to(q.dtype), batch)
    Rs = 0.5 * (Rb + Rb.transpose(-1, -2))
    if tau0 is None:
        tau0 = 1.0 / (2.0 * float(torch.linalg.eigvalsh(Rs)[..., -1].max()))
    u = project_polyhedron(q.new_zeros(q.shape) if u0 is None else u0, A0, b)
    converged = False
    k = 0
    for k in range(max_iter):
        grad = 2.0 * q + 2.0 * (Rs @ u.unsqueeze(-1)).squeeze(-1)
        step = tau0 / (1.0 + k) ** step_decay
        u_new = project_polyhedron(u - step * grad, A0, b)
        delta = float((u_new - u).abs().max())
        u = u_new
        if delta <= tol * (1.0 + float(u.abs().max())):
            converged = True
            break
    A = _batch_mat(A0.to(q.dtype), batch)
    viol = ((A @ u.unsqueeze(-1)).squeeze(-1) - b.to(q.dtype)).amax(-1).clamp_min(0.0)
    info = {"iterations": torch.tensor(k + 1), "violation": viol,
            "converged": torch.tensor(converged)}
    return u, info


def box_constraints(lower, upper, n: int) -> tuple[Tensor, Tensor]:
    """``A0 = [I; -I]``, ``B0 = [upper; -lower]`` for ``lower <= u1 + u2 <= upper``."""
    lo = torch.as_tensor(lower, dtype=torch.float64).expand(n)
    hi = torch.as_tensor(upper, dtype=torch.float64).expand(n)
    eye = torch.eye(n, dtype=torch.float64)
    return torch.cat([eye, -eye]), torch.cat([hi, -lo])
