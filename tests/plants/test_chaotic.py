"""Chaotic plants of book ch. 7 and Ricalde §V: vector fields, scipy references, chaos."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchdnn.plants import (
    PLANTS,
    Chua,
    Duffing,
    DuffingReference,
    Lorenz,
    ModifiedVanDerPol,
    make_plant,
)
from torchdnn.sim import ClosedLoop, simulate


def largest_lyapunov(plant, x0, *, dt=0.01, horizon=200.0, transient=20.0, batch=16,
                     renorm=10, d0=1e-8, seed=0) -> tuple[float, float]:
    """Benettin's two-trajectory estimate, averaged over ``batch`` starts on the attractor.

    Returns (mean, standard error of the mean)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.as_tensor(x0, dtype=torch.float64).expand(batch, -1) \
        + 0.1 * torch.randn(batch, plant.n, generator=g, dtype=torch.float64)
    u = torch.zeros(2 * batch, plant.m, dtype=torch.float64)

    def step(t, x):
        def f(tt, xx):
            return plant.equations(torch.tensor(tt, dtype=torch.float64), xx, u[: len(xx)])

        k1 = f(t, x)
        k2 = f(t + dt / 2, x + dt / 2 * k1)
        k3 = f(t + dt / 2, x + dt / 2 * k2)
        k4 = f(t + dt, x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    t = 0.0
    for _ in range(int(transient / dt)):
        x, t = step(t, x), t + dt
    v = torch.randn(batch, plant.n, generator=g, dtype=torch.float64)
    X = torch.cat([x, x + v / v.norm(dim=1, keepdim=True) * d0])
    logs = torch.zeros(batch, dtype=torch.float64)
    n = int(horizon / dt)
    for i in range(n):
        X, t = step(t, X), t + dt
        if (i + 1) % renorm == 0:
            d = X[batch:] - X[:batch]
            nd = d.norm(dim=1)
            logs += torch.log(nd / d0)
            X = torch.cat([X[:batch], X[:batch] + d / nd[:, None] * d0])
    est = logs / (n * dt)
    return float(est.mean()), float(est.std() / math.sqrt(batch))


def test_registry():
    assert {"lorenz", "duffing", "chua", "van-der-pol", "duffing-reference"} <= set(PLANTS)
    assert isinstance(make_plant("lorenz", r=28.0), Lorenz)
    with pytest.raises(ValueError, match="unknown"):
        make_plant("nope")


def test_lorenz_equilibria_are_zeros():
    p = Lorenz()
    eq = p.equilibria()
    assert torch.allclose(p.f(0.0, eq), torch.zeros(3, 3, dtype=torch.float64), atol=1e-12)
    assert eq[1, 2] == pytest.approx(27.0) and eq[1, 0] == pytest.approx(math.sqrt(72.0))


@pytest.mark.parametrize("plant", [Lorenz(), Duffing(), Chua(), ModifiedVanDerPol(),
                                   DuffingReference()], ids=lambda p: type(p).__name__)
def test_matches_scipy_reference(plant):
    """RK4 at dt = 1e-3 against solve_ivp (DOP853, rtol 1e-12) over 3 s with an input."""
    m = plant.m
    u_fn = (lambda t: 0.3 * np.sin(2 * t) * np.ones(m)) if m else (lambda t: np.zeros(0))

    from torchdnn.sim.signals import SumOfSines

    comps = {"p": plant}
    wiring = {}
    if m:
        comps["u"] = SumOfSines(0.3 * np.ones((m, 1)), np.full((m, 1), 1 / math.pi))
        wiring["p.u"] = "u.value"
    tr = simulate(ClosedLoop(comps, wiring), (0, 3), 1e-3, record_every=100)
    x0 = plant.x0.numpy()

    def rhs(t, x):
        u = torch.as_tensor(u_fn(t)).reshape(1, m)
        return plant.f(t, torch.as_tensor(x).reshape(1, -1), u)[0].numpy()

    ref = solve_ivp(rhs, (0, 3), x0, method="DOP853", rtol=1e-12, atol=1e-12,
                    t_eval=tr.t.numpy())
    # RK4 at dt = 1e-3: global error ~1e-10 for smooth fields (1e-7 is ample and still
    # sensitive to any wrong term); Chua's |x +- Bp| kinks drop RK4 to low order at the
    # crossings, measured 9e-7, hence 1e-5 there.
    tol = 1e-5 if isinstance(plant, Chua) else 1e-7
    np.testing.assert_allclose(tr["p.x"][:, 0].numpy(), ref.y.T, atol=tol)


def test_lorenz_largest_lyapunov_exponent():
    """Published value 0.9056 for s = 10, r = 28, b = 8/3; tolerance +-0.02."""
    mean, sem = largest_lyapunov(Lorenz(), (1.0, 1.0, 1.0), horizon=150.0, transient=10.0)
    assert abs(mean - 0.906) < 0.02, (mean, sem)


def test_duffing_sign_convention_decides_chaos():
    """Double well (default): exponent ~0.28 (chaotic); hardening spring: not chaotic."""
    chaotic, _ = largest_lyapunov(Duffing(), (1.0, 1.0), horizon=150.0, batch=8)
    hardening, _ = largest_lyapunov(Duffing(sign_linear=-1), (1.0, 1.0), horizon=100.0,
                                    batch=4)
    assert 0.2 < chaotic < 0.36, chaotic
    assert hardening < 0.02, hardening


def test_chua_double_scroll():
    plant = Chua()
    tr = simulate(ClosedLoop({"p": plant}), (0, 200), 1e-2, record_every=5)
    x1 = tr["p.x"][tr.t > 20, 0, 0]
    assert x1.min() < -1.5 and x1.max() > 1.5  # visits both scrolls
    assert 2.0 < x1.abs().max() < 2.5  # |x1| up to about 2.2
    assert 0.3 < float((x1 > 0).double().mean()) < 0.7
    lam, _ = largest_lyapunov(plant, (0.1, 0.1, 0.1), horizon=150.0, batch=8)
    # expected "about 0.26"; we measure 0.23 +- 0.01 for these parameters (tolerance 0.05)
    assert 0.18 < lam < 0.31, lam


def test_van_der_pol_saturates_input():
    p = ModifiedVanDerPol(umax=5.0)
    x = torch.zeros(1, 2, dtype=torch.float64)
    big = p.f(0.0, x, torch.tensor([[100.0, -100.0]], dtype=torch.float64))
    sat = p.f(0.0, x, torch.tensor([[5.0, -5.0]], dtype=torch.float64))
    assert torch.equal(big, sat)


def test_bad_parameters_are_rejected():
    with pytest.raises(ValueError, match="x0"):
        Lorenz(x0=(1.0, 2.0))
    with pytest.raises(ValueError, match="sign_linear"):
        Duffing(sign_linear=0.5)
    with pytest.raises(ValueError, match="inv_c1"):
        Chua(inv_c1=-1.0)
    with pytest.raises(ValueError, match="umax"):
        ModifiedVanDerPol(umax=0.0)
