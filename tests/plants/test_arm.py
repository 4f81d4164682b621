"""Two-link arm (book 8.1-8.5): M SPD, M' - 2C skew, energy conservation, scipy reference."""

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchdnn.plants.arm import TwoLinkArm
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import SumOfSines

DT = torch.float64


def _random_states(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    q = (torch.rand(n, 2, generator=g, dtype=DT) - 0.5) * 4 * math.pi
    qd = (torch.rand(n, 2, generator=g, dtype=DT) - 0.5) * 20
    return q, qd


def test_inertia_symmetric_positive_definite():
    arm = TwoLinkArm()
    q, _ = _random_states(2000)
    M = arm.inertia(q)
    assert M.shape == (2000, 2, 2)
    assert torch.equal(M, M.transpose(-1, -2))
    eig = torch.linalg.eigvalsh(M)
    # det M = m2 a1^2 a2^2 (m1 + m2 s2^2) >= m1 m2 a1^2 a2^2 > 0
    assert float(eig.min()) > 0
    det = torch.linalg.det(M)
    assert float(det.min()) >= 1.53 * 1.53 * 0.365**4 * (1 - 1e-12)


def test_inverse_inertia_equals_lapack_inverse():
    """The written-out LU of inverse_inertia reproduces torch.linalg.inv to the last bit
    (the saved robot-pd-observer-rbf metrics rely on it) with MKL's LAPACK, torch's
    x86 CPU build; another LAPACK may order its LU differently, so elsewhere to 1e-14;
    an arm whose M12 can exceed M11 (the LU would exchange rows) takes torch.linalg.inv
    itself."""
    same = torch.equal if torch.backends.mkl.is_available() else \
        lambda a, b: torch.allclose(a, b, rtol=1e-14, atol=0)
    q, _ = _random_states(2000, seed=7)
    for arm, keeps in ((TwoLinkArm(), True), (TwoLinkArm(m1=0.5, m2=3.0, l1=0.3, l2=0.6), False)):
        assert arm._lu_keeps_rows is keeps
        for batch in (1, 4):
            got = torch.cat([arm.inverse_inertia(q[i:i + batch]) for i in range(0, 2000, batch)])
            want = torch.cat([torch.linalg.inv(arm.inertia(q[i:i + batch]))
                              for i in range(0, 2000, batch)])
            assert same(got, want)
    eye = TwoLinkArm().inverse_inertia(q) @ TwoLinkArm().inertia(q)
    torch.testing.assert_close(eye, torch.eye(2, dtype=DT).expand(2000, 2, 2), rtol=0, atol=1e-14)


def test_w1_matches_book_formula():
    arm = TwoLinkArm()
    q, qd = _random_states(100, seed=1)
    W1 = (arm.coriolis(q, qd) @ qd.unsqueeze(-1)).squeeze(-1) + arm.gravity(q)
    m1 = m2 = 1.53
    a1 = a2 = 0.365
    g = 9.81
    s2, c1, c12 = torch.sin(q[:, 1]), torch.cos(q[:, 0]), torch.cos(q[:, 0] + q[:, 1])
    W1a = (-m2 * a1 * a2 * (2 * qd[:, 0] * qd[:, 1] + qd[:, 1] ** 2) * s2
           + (m1 + m2) * g * a1 * c1 + m2 * g * a2 * c12)
    W1b = m2 * a1 * a2 * qd[:, 0] ** 2 * s2 + m2 * g * a2 * c12
    torch.testing.assert_close(W1, torch.stack([W1a, W1b], -1), rtol=1e-13, atol=1e-12)


def test_gravity_is_gradient_of_potential():
    arm = TwoLinkArm()
    q, _ = _random_states(50, seed=2)
    q = q.requires_grad_(True)
    (grad,) = torch.autograd.grad(arm.potential(q).sum(), q)
    torch.testing.assert_close(grad, arm.gravity(q.detach()), rtol=1e-12, atol=1e-12)


def test_mdot_minus_2c_skew_symmetric():
    arm = TwoLinkArm()
    q, qd = _random_states(500, seed=3)
    # M' = dM/dq . q' by forward-mode autograd, checked against central differences
    _, Mdot = torch.func.jvp(arm.inertia, (q,), (qd,))
    h = 1e-6
    Mdot_fd = (arm.inertia(q + h * qd) - arm.inertia(q - h * qd)) / (2 * h)
    torch.testing.assert_close(Mdot, Mdot_fd, rtol=0, atol=1e-7)
    S = Mdot - 2 * arm.coriolis(q, qd)
    assert float((S + S.transpose(-1, -2)).abs().max()) < 1e-12
    assert float(S.abs().max()) > 1.0  # not trivially zero


def test_friction_exact_and_smooth():
    arm = TwoLinkArm()
    qd = torch.tensor([[1.0, -1.0]], dtype=DT)
    # book 8.5 (default): dkappa carries the factor w = 2; kappa(0) = kappa0 + 2 * cos-part,
    # v = (1, 1, -1, -1): 0.8 + (0.8 + 1.8) and -0.8 - (0.8 + 1.2)
    torch.testing.assert_close(arm.friction(0.0, qd), torch.tensor([[0.8 + 2.6, -0.8 - 2.0]],
                                                                   dtype=DT))
    t = 0.7
    w = 2.0
    k = torch.tensor([[0.8 + 0.5 * w * math.sin(w * t), 0.8 + 0.9 * w * math.cos(w * t), 0, 0],
                      [0, 0, 0.8 + 0.2 * w * math.sin(w * t), 0.8 + 0.6 * w * math.cos(w * t)]],
                     dtype=DT)
    qd = torch.tensor([[0.3, -2.0], [-0.1, 0.0]], dtype=DT)
    v = torch.stack([qd[:, 0], torch.sign(qd[:, 0]), qd[:, 1], torch.sign(qd[:, 1])], -1)
    torch.testing.assert_close(arm.friction(t, qd), v @ k.T)
    smooth = TwoLinkArm(friction="tanh", eps=1e-3)
    big = torch.tensor([[0.5, -0.5]], dtype=DT)
    torch.testing.assert_close(smooth.friction(t, big), arm.friction(t, big), rtol=0, atol=1e-12)
    assert float(smooth.friction(t, torch.zeros(1, 2, dtype=DT)).abs().max()) == 0.0
    with pytest.raises(ValueError, match="friction"):
        TwoLinkArm(friction="coulomb")
    with pytest.raises(ValueError, match="variation"):
        TwoLinkArm(variation="half")
    with pytest.raises(ValueError, match="m1"):
        TwoLinkArm(m1=-1.0)


def test_friction_preset_without_w_factor():
    # the earlier form (kept as a preset): dkappa without the factor w
    arm = TwoLinkArm.without_w_factor()
    qd = torch.tensor([[1.0, -1.0]], dtype=DT)
    torch.testing.assert_close(arm.friction(0.0, qd), torch.tensor([[0.8 + 1.7, -0.8 - 1.4]],
                                                                   dtype=DT))
    t = 0.7
    k = torch.tensor([[0.8 + 0.5 * math.sin(2 * t), 0.8 + 0.9 * math.cos(2 * t), 0, 0],
                      [0, 0, 0.8 + 0.2 * math.sin(2 * t), 0.8 + 0.6 * math.cos(2 * t)]],
                     dtype=DT)
    torch.testing.assert_close(arm.kappa(t), k)
    # the book's variation is exactly w = 2 times the preset's
    book = TwoLinkArm()
    torch.testing.assert_close(book.kappa(t) - book.kappa0, 2.0 * (arm.kappa(t) - arm.kappa0))


def test_book_friction_coefficients_turn_negative():
    # with the factor w the Coulomb coefficient of joint 1, 0.8 + 1.8 cos 2t, is negative
    # whenever cos 2t < -4/9, i.e. on the fraction 1 - acos(-4/9) / pi = 0.353 of a period
    arm = TwoLinkArm()
    t = torch.linspace(0.0, math.pi, 20001, dtype=DT)
    k1c = torch.stack([arm.kappa(ti)[0, 1] for ti in t[::10]])
    frac = float((k1c < 0).double().mean())
    assert abs(frac - (1 - math.acos(-4 / 9) / math.pi)) < 2e-3  # grid of 2001 points
    assert float(k1c.min()) == pytest.approx(0.8 - 1.8, abs=1e-6)
    assert float(TwoLinkArm.without_w_factor().kappa(math.pi / 2)[0, 1]) == pytest.approx(-0.1)


X0 = (0.5, 0.3, 0.0, 0.0)


def test_energy_conserved_scipy_tight():
    arm = TwoLinkArm(friction="none")
    E0 = float(arm.energy(torch.tensor([X0], dtype=DT)))
    sol = solve_ivp(lambda t, y: arm.f(t, torch.from_numpy(y)).numpy(), (0, 10), X0,
                    method="DOP853", rtol=1e-11, atol=1e-12)
    assert sol.success
    E = arm.energy(torch.from_numpy(sol.y.T)).numpy()
    assert np.abs(sol.y[2:]).max() > 10  # a large swing, not a trivial rest
    assert np.abs(E - E0).max() / abs(E0) < 1e-6


def test_energy_conserved_library_rk4_batched():
    arm = TwoLinkArm(friction="none")
    x0 = torch.tensor([X0, (-1.0, 1.0, 0.5, -0.5)], dtype=DT)
    tr = simulate(ClosedLoop({"plant": arm}), (0.0, 10.0), 1e-3, batch=2,
                  overrides={"plant.x": x0}, record_every=100, progress=False)
    E = arm.energy(tr["plant.x"])  # (T, B)
    drift = ((E - E[0]).abs().max(0).values / E[0].abs()).max()
    assert float(drift) < 1e-6  # measured 3.4e-8 (dt = 2e-3 gives 9.6e-7: too close)


def test_rk4_matches_scipy_reference_with_friction_and_torque():
    arm = TwoLinkArm(friction="tanh", eps=0.05, x0=(-1.0, 0.5, 0.0, 0.0))
    a = torch.tensor([[3.0, 1.0], [1.0, 0.5]], dtype=DT)
    fr = torch.tensor([[0.5, 1.3], [0.8, 2.1]], dtype=DT)
    exc = SumOfSines(a, fr)

    def rhs(t, y):
        u = exc.value(torch.tensor(t, dtype=DT)).reshape(1, 2)
        return arm.f(t, torch.from_numpy(y), u).numpy()

    sol = solve_ivp(rhs, (0, 2), arm.x0.numpy(), method="DOP853", rtol=1e-11, atol=1e-12,
                    dense_output=True)
    loop = ClosedLoop({"plant": arm, "tau": exc}, {"plant.u": "tau.value"})
    tr = simulate(loop, (0.0, 2.0), 1e-3, record_every=20, progress=False)
    ref = sol.sol(tr.t.numpy()).T
    err = np.abs(tr["plant.x"][:, 0].numpy() - ref).max()
    assert err < 1e-6, err
    assert np.abs(ref[:, 2:]).max() > 1.0


def test_dataset_recipe_validates():
    from pathlib import Path

    from torchdnn.data.recipe import load_recipe

    path = Path(__file__).resolve().parents[2] / "datasets" / "two_link_arm.yaml"
    r = load_recipe(path)
    assert r["plant"] == "two-link-arm"
    assert r.split_counts() == {"train": 24, "val": 4, "test": 4}
