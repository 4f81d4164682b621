"""Tests for torchdnn.linalg: Lyapunov and Riccati equations (source sign convention)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from torchdnn.linalg import (
    RiccatiError,
    check_riccati_conditions,
    riccati_residual,
    riccati_rhs,
    solve_lyapunov,
    solve_riccati,
)

D = torch.float64


def _spd(n: int, gen: torch.Generator, scale: float = 1.0, shift: float = 0.1) -> torch.Tensor:
    M = torch.randn(n, n, generator=gen, dtype=D)
    return scale * (M @ M.T / n + shift * torch.eye(n, dtype=D))


def _well_posed(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Hurwitz A, small R > 0, Q > 0 with a positive stabilising solution."""
    gen = torch.Generator().manual_seed(seed)
    M = torch.randn(n, n, generator=gen, dtype=D)
    S = torch.randn(n, n, generator=gen, dtype=D)
    A = -(M @ M.T / n + 1.0 * torch.eye(n, dtype=D)) + 0.5 * (S - S.T)
    R = _spd(n, gen, scale=0.2)
    Q = _spd(n, gen, scale=1.0)
    return A, R, Q


def _scipy_care(A: torch.Tensor, R: torch.Tensor, Q: torch.Tensor) -> np.ndarray:
    a, r, q = A.numpy(), R.numpy(), Q.numpy()
    n = a.shape[0]
    # A^T X + X A - X B r^{-1} B^T X + Q = 0 with B = I, r = -R^{-1}  ->  + X R X
    return sla.solve_continuous_are(a=a, b=np.eye(n), q=q, r=-np.linalg.inv(r))


# ----------------------------------------------------------------------------- Lyapunov


def test_lyapunov_matches_scipy_and_residual() -> None:
    for n in (1, 2, 3, 6):
        A, _, Q = _well_posed(n, seed=n)
        P = solve_lyapunov(A, Q)
        # scipy solves a X + X a^H = q: take a = A^T, q = -Q
        X = sla.solve_continuous_lyapunov(A.numpy().T, -Q.numpy())
        np.testing.assert_allclose(P.numpy(), X, atol=1e-10, rtol=1e-10)
        res = A.T @ P + P @ A + Q
        assert res.abs().max() < 1e-12
        assert torch.equal(P, P.T)
        assert torch.linalg.eigvalsh(P).min() > 0


def test_lyapunov_symmetric_for_roundoff_asymmetric_q() -> None:
    """A Q that is symmetric only up to round-off still gives a bit-symmetric P; a
    genuinely non-symmetric Q keeps its non-symmetric solution."""
    A, _, Q = _well_posed(4, seed=3)
    Q = 0.5 * (Q + Q.T)
    Q_round = Q.clone()
    Q_round[0, 1] += 4 * torch.finfo(D).eps * Q.abs().max()  # |Q - Q^T| ~ 1e-15 relative
    assert not torch.equal(Q_round, Q_round.T)
    P = solve_lyapunov(A, Q_round)
    assert torch.equal(P, P.T)
    torch.testing.assert_close(P, solve_lyapunov(A, Q), atol=1e-13, rtol=0)
    Q_skew = Q.clone()
    Q_skew[0, 1] += 0.1
    P_skew = solve_lyapunov(A, Q_skew)
    assert (P_skew - P_skew.T).abs().max() > 1e-3
    assert (A.T @ P_skew + P_skew @ A + Q_skew).abs().max() < 1e-12


def test_lyapunov_batched_equals_per_element_and_broadcasts() -> None:
    As = torch.stack([_well_posed(3, s)[0] for s in range(5)])
    Q = torch.eye(3, dtype=D)
    P = solve_lyapunov(As, Q)
    assert P.shape == (5, 3, 3)
    for i in range(5):
        torch.testing.assert_close(P[i], solve_lyapunov(As[i], Q), atol=1e-13, rtol=0)
    P2 = solve_lyapunov(As.reshape(5, 1, 3, 3), torch.stack([Q, 2 * Q]))
    assert P2.shape == (5, 2, 3, 3)
    torch.testing.assert_close(P2[:, 1], 2 * P, atol=1e-12, rtol=0)


def test_lyapunov_float32_and_grad() -> None:
    A, _, Q = _well_posed(3, seed=1)
    P32 = solve_lyapunov(A.float(), Q.float())
    assert P32.dtype == torch.float32
    torch.testing.assert_close(P32.double(), solve_lyapunov(A, Q), atol=1e-5, rtol=1e-5)
    A.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a: solve_lyapunov(a, Q), (A,))


def test_lyapunov_errors() -> None:
    with pytest.raises(ValueError, match="lambda_i \\+ lambda_j"):
        solve_lyapunov(torch.diag(torch.tensor([1.0, -1.0], dtype=D)), torch.eye(2, dtype=D))
    with pytest.raises(ValueError, match="A must have shape"):
        solve_lyapunov(torch.zeros(2, 3, dtype=D), torch.eye(2, dtype=D))
    with pytest.raises(ValueError, match="Q must"):
        solve_lyapunov(-torch.eye(2, dtype=D), torch.eye(3, dtype=D))


# ----------------------------------------------------------------------------- Riccati


@pytest.mark.parametrize("method", ["hamiltonian", "newton"])
def test_riccati_matches_scipy(method: str) -> None:
    for n in (1, 2, 3, 5, 8):
        for seed in range(3):
            A, R, Q = _well_posed(n, seed=100 * n + seed)
            P = solve_riccati(A, R, Q, method=method)
            X = _scipy_care(A, R, Q)
            np.testing.assert_allclose(P.numpy(), X, atol=1e-8, rtol=1e-8)


def test_riccati_random_batched_residual_and_properties() -> None:
    for n in (2, 3, 5):
        probs = [_well_posed(n, seed=1000 + 10 * n + s) for s in range(8)]
        A, R, Q = (torch.stack(x) for x in zip(*probs, strict=True))
        for method in ("hamiltonian", "newton"):
            P = solve_riccati(A, R, Q, method=method)
            assert P.shape == (8, n, n)
            assert riccati_residual(P, A, R, Q).abs().max() < 1e-9
            assert torch.equal(P, P.mT)
            assert torch.linalg.eigvalsh(P).min() > 0
            # stabilising: A + R P Hurwitz
            assert torch.linalg.eigvals(A + R @ P).real.max() < 0
            # the minimal solution dominates the Lyapunov solution
            assert torch.linalg.eigvalsh(P - solve_lyapunov(A, Q)).min() > -1e-12
            for i in range(8):
                Pi = solve_riccati(A[i], R[i], Q[i], method=method)
                torch.testing.assert_close(P[i], Pi, atol=1e-12, rtol=1e-12)


def test_riccati_broadcast_float32_and_methods_agree() -> None:
    A, R, Q = _well_posed(3, seed=7)
    P = solve_riccati(A.expand(4, 3, 3), R, torch.stack([Q * (1 - k / 5) for k in range(4)]))
    assert P.shape == (4, 3, 3)
    torch.testing.assert_close(P[0], solve_riccati(A, R, Q))
    P32 = solve_riccati(A.float(), R.float(), Q.float(), method="newton")
    assert P32.dtype == torch.float32
    torch.testing.assert_close(P32.double(), solve_riccati(A, R, Q), atol=1e-6, rtol=1e-6)


def test_riccati_gradient_is_implicit_derivative() -> None:
    A, R, Q = _well_posed(3, seed=3)

    def f(a: torch.Tensor, r: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return solve_riccati(a, 0.5 * (r + r.T), 0.5 * (q + q.T))

    inputs = tuple(x.clone().requires_grad_(True) for x in (A, R, Q))
    assert torch.autograd.gradcheck(f, inputs)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(
    n=st.integers(1, 4),
    seed=st.integers(0, 10**6),
    r_scale=st.floats(0.01, 20.0),
    q_scale=st.floats(0.01, 20.0),
)
def test_conditions_predict_solver(n: int, seed: int, r_scale: float, q_scale: float) -> None:
    gen = torch.Generator().manual_seed(seed)
    M = torch.randn(n, n, generator=gen, dtype=D)
    A = -(M @ M.T / n + 0.3 * torch.eye(n, dtype=D))
    R = _spd(n, gen, scale=r_scale)
    Q = _spd(n, gen, scale=q_scale)
    c = check_riccati_conditions(A, R, Q)
    if bool(c["lemma_12_3"]):  # Lemma 12.3 is sufficient
        assert bool(c["solvable"])
    if bool(c["solvable"]) and float(c["hamiltonian_min_abs_real"]) > 1e-4:
        for method in ("hamiltonian", "newton"):
            P = solve_riccati(A, R, Q, method=method, max_iter=200)
            assert riccati_residual(P, A, R, Q).abs().max() < 1e-8 * (1 + P.abs().max()) ** 2
            assert torch.linalg.eigvalsh(P).min() > 0
    elif not bool(c["solvable"]):
        with pytest.raises(RiccatiError, match="hamiltonian_no_imaginary_eigenvalues"):
            solve_riccati(A, R, Q)
        with pytest.raises(RiccatiError):
            solve_riccati(A, R, Q, method="newton")


def test_check_conditions_report() -> None:
    A, R, Q = _well_posed(3, seed=5)
    c = check_riccati_conditions(A, R, Q)
    expected = {
        "A_hurwitz",
        "A_spectral_abscissa",
        "R_symmetric",
        "R_positive_definite",
        "R_min_eigenvalue",
        "Q_symmetric",
        "Q_positive_definite",
        "Q_min_eigenvalue",
        "hamiltonian_no_imaginary_eigenvalues",
        "hamiltonian_min_abs_real",
        "lemma_12_3",
        "lemma_12_3_margin",
        "solvable",
    }
    assert set(c) == expected
    assert bool(c["solvable"]) and bool(c["A_hurwitz"])
    # scalar: a^2 > r q  <=>  solvable;  Lemma 12.3 reads a^2 / r - q > 0, i.e. the same
    for r, ok in ((0.9, True), (1.1, False)):
        cs = check_riccati_conditions(*(torch.tensor([[v]], dtype=D) for v in (-1.0, r, 1.0)))
        assert bool(cs["solvable"]) is ok and bool(cs["lemma_12_3"]) is ok
    cb = check_riccati_conditions(torch.stack([A, -A]), R, Q)
    assert cb["A_hurwitz"].tolist() == [True, False]


def test_ill_posed_problems_raise() -> None:
    A, R, Q = _well_posed(3, seed=11)
    eye = torch.eye(3, dtype=D)
    # R too large: the frequency condition fails (imaginary Hamiltonian eigenvalues)
    for method in ("hamiltonian", "newton"):
        with pytest.raises(RiccatiError, match="frequency condition") as ei:
            solve_riccati(A, 100 * eye, Q, method=method)
        assert ei.value.conditions == ["hamiltonian_no_imaginary_eigenvalues"]
    with pytest.raises(RiccatiError, match="A_hurwitz"):
        solve_riccati(-A, R, Q)
    with pytest.raises(RiccatiError, match="Q_positive_definite"):
        solve_riccati(A, R, torch.diag(torch.tensor([1.0, -0.5, 1.0], dtype=D)))
    with pytest.raises(RiccatiError, match="R_positive_definite"):
        solve_riccati(A, -R, Q)
    with pytest.raises(RiccatiError, match="R_symmetric"):
        solve_riccati(A, R + torch.triu(torch.ones(3, 3, dtype=D), 1), Q)
    assert issubclass(RiccatiError, ValueError)
    # batch: the message names the failing indices
    Ab = torch.stack([A, A, -A, A])
    Rb = torch.stack([R, 100 * eye, R, R])
    with pytest.raises(RiccatiError) as ei:
        solve_riccati(Ab, Rb, Q)
    msg = str(ei.value)
    assert "A_hurwitz failed at batch indices [(2,)]" in msg
    assert "hamiltonian_no_imaginary_eigenvalues failed at batch indices [(1,)]" in msg
    assert ei.value.indices == [(1,), (2,)]
    with pytest.raises(ValueError, match="R must be"):
        solve_riccati(A, torch.eye(2, dtype=D), Q)
    with pytest.raises(RiccatiError, match="newton_converged"):
        solve_riccati(A, R, Q, method="newton", max_iter=2)
    with pytest.raises(ValueError, match="method"):
        solve_riccati(A, R, Q, method="schur")  # type: ignore[arg-type]


def test_scalar_closed_form() -> None:
    # 2 a p + r p^2 + q = 0: stabilising root p = (-a - sqrt(a^2 - r q)) / r
    a, r, q = -2.0, 0.5, 3.0
    P = solve_riccati(*(torch.tensor([[v]], dtype=D) for v in (a, r, q)))
    assert abs(P.item() - (-a - np.sqrt(a * a - r * q)) / r) < 1e-14


# ----------------------------------------------------------------------------- differential


def _rk4(P: torch.Tensor, A, R, Q, dt: float, steps: int, sign: float = 1.0) -> list[float]:
    traj = [P]
    for _ in range(steps):
        k1 = sign * riccati_rhs(P, A, R, Q)
        k2 = sign * riccati_rhs(P + 0.5 * dt * k1, A, R, Q)
        k3 = sign * riccati_rhs(P + 0.5 * dt * k2, A, R, Q)
        k4 = sign * riccati_rhs(P + dt * k3, A, R, Q)
        P = P + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        traj.append(P)
    return traj


def _anti_stabilising(A, R, Q) -> torch.Tensor:
    n = A.shape[-1]
    H = np.block([[A.numpy(), R.numpy()], [-Q.numpy(), -A.numpy().T]])
    lam, V = np.linalg.eig(H)
    Vu = V[:, lam.real > 0]
    return torch.from_numpy(np.real(Vu[n:] @ np.linalg.inv(Vu[:n])))


def test_riccati_rhs_zero_at_solution_and_forward_behaviour() -> None:
    A = torch.tensor([[-1.0, 0.3], [0.0, -2.0]], dtype=D)
    R = 0.2 * torch.eye(2, dtype=D)
    Q = torch.eye(2, dtype=D)
    P_star = solve_riccati(A, R, Q)
    assert riccati_rhs(P_star, A, R, Q).abs().max() < 1e-13
    assert torch.equal(riccati_rhs(P_star + 0.1, A, R, Q), riccati_rhs(P_star + 0.1, A, R, Q).T)
    P_plus = _anti_stabilising(A, R, Q)  # maximal solution, A + R P_plus anti-stable
    assert riccati_residual(P_plus, A, R, Q).abs().max() < 1e-10
    eye = torch.eye(2, dtype=D)
    # forward from P* + eps I: P* repels, P moves up to the anti-stabilising solution
    traj = _rk4(P_star + 1e-3 * eye, A, R, Q, dt=0.01, steps=1600)
    dev = [float((P - P_star).abs().max()) for P in traj]
    assert dev[100] > 3 * dev[0] and dev[200] > dev[100]
    torch.testing.assert_close(traj[-1], P_plus, atol=1e-6, rtol=1e-6)
    # forward from P* - eps I: runs away downwards (finite-time escape to -inf)
    traj = _rk4(P_star - 1e-3 * eye, A, R, Q, dt=0.01, steps=250)
    assert float(torch.linalg.eigvalsh(traj[-1]).min()) < float(P_star.min()) - 0.05
    # reversed time (P' = +(...)): P* attracts
    traj = _rk4(P_star + 0.05 * eye, A, R, Q, dt=0.01, steps=800, sign=-1.0)
    torch.testing.assert_close(traj[-1], P_star, atol=1e-6, rtol=0)
    # exact initialisation stays put over a moderate horizon
    traj = _rk4(P_star, A, R, Q, dt=0.01, steps=200)
    assert (traj[-1] - P_star).abs().max() < 1e-9


def test_riccati_rhs_batched_and_differentiable() -> None:
    probs = [_well_posed(3, seed=s) for s in range(4)]
    A, R, Q = (torch.stack(x) for x in zip(*probs, strict=True))
    P = solve_riccati(A, R, Q)
    Pdot = riccati_rhs(P, A, R, Q)
    assert Pdot.shape == (4, 3, 3) and Pdot.abs().max() < 1e-12
    Pp = (P + 0.01).requires_grad_(True)
    Ar = A.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p, a: riccati_rhs(p, a, R, Q), (Pp, Ar))
    for i in range(4):
        torch.testing.assert_close(
            riccati_rhs(P[i] + 0.1, A[i], R[i], Q[i]), riccati_rhs(P + 0.1, A, R, Q)[i]
        )


# ----------------------------------------------------------------------------- book values


def test_book_ch9_observer_values() -> None:
    A = torch.diag(torch.tensor([-1.5, -1.5], dtype=D))
    K = torch.tensor([[3.0], [3.0]], dtype=D)
    C = torch.tensor([[1.0, 1.0]], dtype=D)
    At = A - K @ C
    torch.testing.assert_close(At, torch.tensor([[-4.5, -3.0], [-3.0, -4.5]], dtype=D))
    lam = torch.linalg.eigvalsh(At)
    torch.testing.assert_close(lam, torch.tensor([-7.5, -1.5], dtype=D))
    P_book = torch.tensor([[0.3614, 0.01], [0.01, 0.3614]], dtype=D)
    eye = torch.eye(2, dtype=D)
    # the natural choice R = Q = I does not give the printed P ...
    P_ii = solve_riccati(At, eye, eye)
    torch.testing.assert_close(
        P_ii, torch.tensor([[0.2245, -0.1575], [-0.1575, 0.2245]], dtype=D), atol=1e-4, rtol=0
    )
    # ... nor does R = Lambda1^{-1} + Lambda^{-1} = 4 I (no solution exists)
    with pytest.raises(RiccatiError, match="frequency condition"):
        solve_riccati(At, 4 * eye, eye)
    # for R = I the printed P solves the equation with this (positive definite) Q
    Q_imp = -(At.T @ P_book + P_book @ At + P_book @ P_book)
    torch.testing.assert_close(
        Q_imp, torch.tensor([[3.1819, 2.2512], [2.2512, 3.1819]], dtype=D), atol=1e-4, rtol=0
    )
    assert torch.linalg.eigvalsh(Q_imp).min() > 0
    torch.testing.assert_close(solve_riccati(At, eye, Q_imp), P_book, atol=1e-12, rtol=0)
    # closest natural match: A (not A~) = -1.5 I, R = 0.1 I, Q = 1.1 I -> 0.3713 I
    P_a = solve_riccati(A, 0.1 * eye, 1.1 * eye)
    assert (P_a - P_book).abs().max() < 0.02


def test_book_ch7_ch10_values() -> None:
    # ch. 7: A = -8 I, Lambda = diag(0.84, 0.74, 0.84), Q = I
    A = -8 * torch.eye(3, dtype=D)
    Lam = torch.diag(torch.tensor([0.84, 0.74, 0.84], dtype=D))
    P = solve_riccati(A, Lam, torch.eye(3, dtype=D))
    torch.testing.assert_close(
        torch.diagonal(P), torch.tensor([0.062706, 0.062682, 0.062706], dtype=D), atol=1e-6, rtol=0
    )
    # ch. 10: P = 0.84 I with R = I, Q = q I requires A0 = a I, a = -(0.84^2 + q) / 1.68
    for q in (1.0, 4.0):
        a = -(0.84**2 + q) / 1.68
        eye = torch.eye(2, dtype=D)
        torch.testing.assert_close(solve_riccati(a * eye, eye, q * eye), 0.84 * eye)


def test_differential_riccati_component_matches_scipy():
    """The loop component integrates -P' = A^T P + P A + P R P + Q like solve_ivp does."""
    from scipy.integrate import solve_ivp

    from torchdnn.control.differential_riccati import DifferentialRiccati
    from torchdnn.sim import ClosedLoop, simulate

    A = torch.tensor([[-2.0, 0.5], [0.0, -3.0]], dtype=torch.float64)
    R, Q = 0.2 * torch.eye(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)
    P_star = solve_riccati(A, R, Q)
    loop = ClosedLoop({"dre": DifferentialRiccati(A, R, Q, P0=P_star + 0.05 * torch.eye(2))})
    tr = simulate(loop, (0.0, 0.5), 1e-3, record_every=100)

    def rhs(t, p):
        P = p.reshape(2, 2)
        return (-(A.T.numpy() @ P + P @ A.numpy() + P @ R.numpy() @ P + Q.numpy())).ravel()

    ref = solve_ivp(rhs, (0.0, 0.5), (P_star + 0.05 * torch.eye(2)).numpy().ravel(),
                    rtol=1e-12, atol=1e-12, t_eval=tr.t.numpy())
    np.testing.assert_allclose(tr["dre.P"][:, 0].reshape(-1, 4).numpy(), ref.y.T, atol=1e-9)
    # started at the algebraic solution it stays there (P' = 0)
    still = simulate(ClosedLoop({"dre": DifferentialRiccati(A, R, Q)}), (0.0, 1.0), 1e-2)
    torch.testing.assert_close(still["dre.P"][-1, 0], P_star, atol=1e-10, rtol=0)


def test_cast_only_when_needed_and_batched_matvec_equals_matmul() -> None:
    from torchdnn.linalg.matrices import batched_matvec, cast

    P = torch.eye(2, dtype=torch.float64)
    assert cast(P, torch.zeros(3, dtype=torch.float64)) is P  # no aten::to in a trace
    assert cast(P, torch.zeros(3, dtype=torch.float32)).dtype == torch.float32
    g = torch.Generator().manual_seed(0)
    M = torch.randn(5, 3, 4, generator=g, dtype=torch.float64)
    x = torch.randn(5, 4, generator=g, dtype=torch.float64)
    assert torch.equal(batched_matvec(M, x), (M @ x.unsqueeze(-1)).squeeze(-1))
    assert torch.equal(batched_matvec(M.mT.contiguous().mT, x), batched_matvec(M, x))
    assert torch.equal(batched_matvec(M[:1], x), (M[:1] @ x.unsqueeze(-1)).squeeze(-1))
