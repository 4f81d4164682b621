"""Projected-gradient QP of the constrained locally optimal control vs scipy."""

import numpy as np
import pytest
import scipy.optimize
import torch

from torchdnn.control.qp import (
    box_constraints,
    one_sweep_exact,
    project_polyhedron,
    solve_local_optimal_qp,
)


def _exact_qp(q, R, A0, b):
    """Reference: enumerate active sets, solve each KKT system (numpy), keep the feasible
    one with non-negative multipliers and the lowest objective (small active-set method);
    cross-checked with scipy SLSQP."""
    m, k = len(q), len(b)
    best, fbest = None, np.inf
    for mask in range(2**k):
        act = [i for i in range(k) if mask >> i & 1]
        Aa = A0[act]
        K = np.block([[2 * R, Aa.T], [Aa, np.zeros((len(act), len(act)))]])
        rhs = np.concatenate([-2 * q, b[act]])
        try:
            sol = np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:
            continue
        u, lam = sol[:m], sol[m:]
        if (A0 @ u - b).max() <= 1e-9 and (lam >= -1e-9).all():
            f = 2 * q @ u + u @ R @ u
            if f < fbest:
                best, fbest = u, f
    cons = {"type": "ineq", "fun": lambda u: b - A0 @ u, "jac": lambda u: -A0}
    res = scipy.optimize.minimize(lambda u: 2 * q @ u + u @ R @ u, best, method="SLSQP",
                                  jac=lambda u: 2 * q + 2 * R @ u, constraints=[cons])
    np.testing.assert_allclose(res.x, best, atol=1e-5)
    return best


@pytest.mark.parametrize("seed", range(4))
def test_matches_scipy_on_random_instances(seed):
    g = torch.Generator().manual_seed(seed)
    B, m, k = 3, 3, 4
    M = torch.randn(B, m, m, generator=g, dtype=torch.float64)
    R = M @ M.transpose(-1, -2) / m + torch.eye(m, dtype=torch.float64)
    q = 3 * torch.randn(B, m, generator=g, dtype=torch.float64)
    A0 = torch.randn(B, k, m, generator=g, dtype=torch.float64)
    u_feas = torch.randn(B, m, generator=g, dtype=torch.float64)
    b = (A0 @ u_feas.unsqueeze(-1)).squeeze(-1) + 0.3 * torch.rand(B, k, generator=g,
                                                                  dtype=torch.float64)
    u, info = solve_local_optimal_qp(q, R, A0, b, max_iter=2000, tol=1e-12, step_decay=0.0)
    assert float(info["violation"].max()) < 1e-8
    for i in range(B):
        ref = _exact_qp(q[i].numpy(), R[i].numpy(), A0[i].numpy(), b[i].numpy())
        f = lambda v, i=i: float(2 * q[i] @ v + v @ R[i] @ v)  # noqa: E731
        # objective agrees to 1e-6 relative; solution to 1e-4 (strongly convex problem)
        assert f(u[i]) == pytest.approx(f(torch.as_tensor(ref)), rel=1e-6, abs=1e-8)
        np.testing.assert_allclose(u[i].numpy(), ref, atol=1e-4)


def test_decaying_steps_converge_and_warm_start_is_faster():
    R = 0.3 * torch.eye(3, dtype=torch.float64)
    q = torch.tensor([[5.0, -8.0, 1.0]], dtype=torch.float64)
    A0, B0 = box_constraints(-1.0, 2.0, 3)
    u, info = solve_local_optimal_qp(q, R, A0, B0, step_decay=0.5)
    # box + diagonal R: the solution is the clipped unconstrained minimiser -R^-1 q
    expected = (-q / 0.3).clamp(-1.0, 2.0)
    torch.testing.assert_close(u, expected, atol=1e-8, rtol=0)
    _, info_warm = solve_local_optimal_qp(q, R, A0, B0, u0=u, step_decay=0.5)
    assert int(info_warm["iterations"]) < int(info["iterations"])


def test_projection_is_feasible_and_idempotent():
    g = torch.Generator().manual_seed(1)
    A0 = torch.randn(6, 3, generator=g, dtype=torch.float64)
    b = torch.rand(6, generator=g, dtype=torch.float64)  # 0 is feasible
    v = 5 * torch.randn(10, 3, generator=g, dtype=torch.float64)
    p = project_polyhedron(v, A0, b)
    assert float((p @ A0.T - b).max()) < 1e-9
    torch.testing.assert_close(project_polyhedron(p, A0, b), p, atol=1e-9, rtol=0)


@pytest.mark.parametrize("seed", range(3))
def test_compensator_default_converges_on_interior_and_active_mix(seed):
    """The compensator's defaults (constant step, 200 iterations) solve a box-constrained
    problem with a general SPD R where some coordinates end inside the box."""
    from torchdnn.control.compensators import LocalOptimalCompensator
    from torchdnn.sim.component import Signals

    g = torch.Generator().manual_seed(seed)
    m = 3
    M = torch.randn(m, m, generator=g, dtype=torch.float64)
    R = M @ M.T / m + 0.5 * torch.eye(m, dtype=torch.float64)
    A0, B0 = box_constraints(-torch.ones(m), torch.ones(m), m)
    comp = LocalOptimalCompensator(R=R, P=torch.eye(m), A0=A0, B0=B0.to(torch.float64))
    D = 1.5 * torch.randn(1, m, generator=g, dtype=torch.float64)
    out = comp.outputs(torch.tensor(0.0), {}, Signals({
        "x": D, "x_ref": torch.zeros(1, m, dtype=torch.float64), "P": comp.P,
        "u1": torch.zeros(1, m, dtype=torch.float64)}))
    assert float(out["qp_converged"][0]) == 1.0
    ref = _exact_qp(D[0].numpy(), R.numpy(), A0.numpy(), B0.numpy())
    np.testing.assert_allclose(out["u2"][0].numpy(), ref, atol=1e-7)
    assert float(out["violation"][0]) <= 1e-12


@pytest.mark.parametrize("sweeps", [1, 2])
def test_box_sweeps_are_the_row_by_row_sweeps(sweeps):
    """``box=True`` (block form for A0 = [I; -I]) does the row-by-row Dykstra sweep's
    floating-point operations: equal bit for bit, the bounds active or not."""
    g = torch.Generator().manual_seed(2)
    A0, B0 = box_constraints(-torch.rand(4, generator=g, dtype=torch.float64),
                             torch.rand(4, generator=g, dtype=torch.float64), 4)
    v = 2 * torch.randn(50, 4, generator=g, dtype=torch.float64)
    u1 = 0.3 * torch.randn(50, 4, generator=g, dtype=torch.float64)
    b = B0 - u1 @ A0.T
    rows = project_polyhedron(v, A0, b, sweeps=sweeps)
    assert torch.equal(project_polyhedron(v, A0, b, sweeps=sweeps, box=True), rows)
    assert 0 < int(((rows - v).abs() > 0).sum()) < v.numel()  # a mix of active and inactive


def test_one_sweep_is_exact_for_orthogonal_or_parallel_rows():
    g = torch.Generator().manual_seed(3)
    Qm, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    A0 = torch.cat([Qm, -2.0 * Qm])  # a rotated box: rows pairwise orthogonal or parallel
    assert one_sweep_exact(A0)
    assert not one_sweep_exact(torch.randn(6, 3, generator=g, dtype=torch.float64))
    b = torch.cat([torch.ones(3), 2.0 * torch.ones(3)]).to(torch.float64)  # |Q^T u| <= 1
    v = 4 * torch.randn(20, 3, generator=g, dtype=torch.float64)
    one = project_polyhedron(v, A0, b, sweeps=1)
    torch.testing.assert_close(one, project_polyhedron(v, A0, b), atol=1e-12, rtol=0)
    torch.testing.assert_close(one, (v @ Qm.T).clamp(-1, 1) @ Qm, atol=1e-12, rtol=0)


def test_constrained_compensator_keeps_no_state_between_evaluations():
    """u2 is a function of the inputs: evaluating other inputs in between (as a change
    of record_every does) leaves it bit for bit as it was (a warm start carried between
    evaluations changed it at the QP tolerance)."""
    from torchdnn.control.compensators import LocalOptimalCompensator
    from torchdnn.sim.component import Signals

    g = torch.Generator().manual_seed(4)
    M = torch.randn(3, 3, generator=g, dtype=torch.float64)
    R = M @ M.T / 3 + 0.5 * torch.eye(3, dtype=torch.float64)
    A0, B0 = box_constraints(-1.0, 1.0, 3)
    comp = LocalOptimalCompensator(R=R, P=torch.eye(3), A0=A0, B0=B0)

    def u2(D):
        return comp.outputs(torch.tensor(0.0), {}, Signals({
            "x": D, "x_ref": torch.zeros_like(D), "P": comp.P,
            "u1": torch.zeros_like(D)}))["u2"]

    D1, D2 = (1.5 * torch.randn(1, 3, generator=g, dtype=torch.float64) for _ in range(2))
    first = u2(D1)
    u2(D2)
    assert torch.equal(u2(D1), first)
