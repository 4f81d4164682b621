"""Ozonation estimation (book 9.15-9.32): observability, neuro-observer, LS with projection,
and what the chapter's 5 % / ~100 s claim does and does not reproduce."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from torchdnn.laws.least_squares import LeastSquaresLaw, least_squares_closed_form
from torchdnn.linalg import RiccatiError, riccati_residual
from torchdnn.runner.base import run_experiment
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.component import Component
from torchdnn.studies.ozonation.estimation import estimation_loop
from torchdnn.studies.ozonation.observer import (
    ObservabilityError,
    OzonationNeuroObserver,
    RateRegressor,
    book_sigmoid,
    check_observability,
    neuro_observer_riccati,
    observability_determinant,
    observability_matrix,
    settling_time,
)

F64 = torch.float64


# ------------------------------------------------------------------ least squares (9.30-9.32)
class _DiagonalRegression(Component):
    """Two separate scalar regressions as in (9.31): phi = diag(phi_1, phi_2), z (B, 2);
    z is *not* exactly theta phi (a residual), so the estimate keeps moving."""

    output_names = ("phi", "z")
    feedthrough = ()

    def outputs(self, t, state, inputs):
        p1 = 1.0 + 0.5 * torch.sin(2 * t)
        p2 = 0.3 * torch.exp(-0.2 * t) + 0.1 * torch.cos(t)
        z1 = 2.0 * p1 + 0.3 * torch.cos(t)
        z2 = 0.5 * p2 + 0.05 * torch.sin(3 * t)
        phi = torch.diag_embed(torch.stack([p1, p2]).reshape(1, 2))
        return {"phi": phi, "z": torch.stack([z1, z2]).reshape(1, 2)}


@pytest.mark.parametrize("form", ["covariance", "information"])
def test_ls_ode_matches_closed_form(form):
    eta, th0 = [0.5, 0.05], [0.1, 0.1]
    law = LeastSquaresLaw(2, eta=eta, theta0=th0, project=False, form=form)
    loop = ClosedLoop({"src": _DiagonalRegression(), "ls": law},
                      {"ls.phi": "src.phi", "ls.y": "src.z"})
    tr = simulate(loop, (0.0, 8.0), 0.01, progress=False)
    phi, z = tr["src.phi"][:, 0], tr["src.z"][:, 0]
    closed = least_squares_closed_form(tr.t, phi, z, eta, th0)
    # scalar form of the issue, compound by compound
    cum = lambda f: torch.cat([f.new_zeros(1), torch.cumsum(  # noqa: E731
        0.5 * (f[1:] + f[:-1]) * torch.diff(tr.t), 0)])
    for i in range(2):
        p, y = phi[:, i, i], z[:, i]
        scalar = (eta[i] * th0[i] + cum(p * y)) / (eta[i] + cum(p * p))
        torch.testing.assert_close(closed[:, i], scalar, rtol=0, atol=1e-12)
    theta = tr["ls.theta"][:, 0]
    # the ODE is integrated by RK4 (error ~dt^4), the closed form by the trapezoidal rule on
    # the same samples (error ~dt^2 |f''| T / 12 ~ 4e-5 here)
    torch.testing.assert_close(theta, closed, rtol=0, atol=2e-4)
    G = tr["ls.Gamma"][:, 0]
    assert float(G[:, 0, 1].abs().max()) < 1e-12  # diagonal regressor: Gamma stays diagonal


def test_ls_forms_agree_and_information_form_is_not_stiff():
    """eta = 1e-3 with |phi| ~ 1: the covariance form's first step has rate |phi|^2/eta =
    1e3 1/s and RK4 at dt = 0.05 diverges; the information form follows the closed form."""
    kw = dict(eta=1e-3, theta0=[0.1, 0.1], project=False)
    src = {"ls.phi": "src.phi", "ls.y": "src.z"}
    tr = simulate(ClosedLoop({"src": _DiagonalRegression(),
                              "ls": LeastSquaresLaw(2, form="information", **kw)}, src),
                  (0.0, 5.0), 0.05, progress=False)
    closed = least_squares_closed_form(tr.t, tr["src.phi"][:, 0], tr["src.z"][:, 0], 1e-3,
                                       [0.1, 0.1])
    torch.testing.assert_close(tr["ls.theta"][:, 0], closed, rtol=0, atol=2e-3)
    bad = simulate(ClosedLoop({"src": _DiagonalRegression(),
                               "ls": LeastSquaresLaw(2, **kw)}, src),
                   (0.0, 5.0), 0.05, progress=False, on_divergence="return")
    assert bad.status == "diverged"


@pytest.mark.parametrize("form", ["covariance", "information"])
def test_ls_projection_keeps_k_nonnegative(form):
    """Data of theta* = (-1, 0.5): the unconstrained estimate of theta_1 goes negative, the
    projected one (9.32) stays >= 0; theta_2 is unaffected."""

    class Src(Component):
        output_names = ("phi", "z")
        feedthrough = ()

        def outputs(self, t, state, inputs):
            p = torch.stack([1.0 + 0.5 * torch.sin(t), 0.8 + 0.0 * t]).reshape(1, 2)
            return {"phi": torch.diag_embed(p), "z": p * torch.tensor([-1.0, 0.5]).to(p)}

    wiring = {"ls.phi": "src.phi", "ls.y": "src.z"}
    runs = {}
    for project in (True, False):
        law = LeastSquaresLaw(2, eta=0.5, theta0=[0.2, 0.2], project=project, form=form)
        runs[project] = simulate(ClosedLoop({"src": Src(), "ls": law}, wiring), (0.0, 10.0),
                                 0.02, progress=False)
    assert float(runs[False]["ls.theta_plus"][-1, 0, 0]) < -0.9  # the data pull it to -1
    tp = runs[True]["ls.theta_plus"][:, 0]
    assert float(tp.min()) >= 0.0
    assert float(tp[-1, 0]) == 0.0
    # theta_2 = (eta 0.2 + int phi z) / (eta + int phi^2), phi = 0.8, z = 0.4, t = 10 s
    assert float(tp[-1, 1]) == pytest.approx((0.1 + 3.2) / (0.5 + 6.4), abs=1e-6)
    if form == "covariance":  # derivative projection: at most one step below zero,
        # dt |Gamma0 phi e| <= 0.02 * 2 * 1.5 * 1.8
        assert float(runs[True]["ls.theta"][..., 0].min()) > -0.11


def test_ls_bad_input_is_rejected_with_the_parameter_named():
    for eta in (0.0, -1.0, float("nan"), [1.0, -1.0], [1.0, 1.0, 1.0]):
        with pytest.raises(ValueError, match="eta"):
            LeastSquaresLaw(2, eta=eta)
    with pytest.raises(ValueError, match="theta0"):
        LeastSquaresLaw(2, theta0=[-0.1, 0.0])
    with pytest.raises(ValueError, match="theta0"):
        LeastSquaresLaw(2, theta0=[0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="form"):
        LeastSquaresLaw(2, form="kalman")
    with pytest.raises(ValueError, match="p"):
        LeastSquaresLaw(0)
    law = LeastSquaresLaw(2, form="information")
    st = law.initial_state(1, F64, torch.device("cpu"))
    with pytest.raises(ValueError, match="phi"):
        law.derivatives(torch.tensor(0.0), st, {"phi": torch.ones(1, 3), "y": torch.ones(1)})
    with pytest.raises(ValueError, match="y"):
        law.derivatives(torch.tensor(0.0), st, {"phi": torch.ones(1, 2, 2),
                                                "y": torch.ones(1, 3)})
    with pytest.raises(ValueError, match="K0"):
        estimation_loop("9.7.1", K0=[-1.0, 0.1])
    with pytest.raises(ValueError, match="K0"):
        estimation_loop("9.7.1", K0=[0.1])
    with pytest.raises(ValueError, match="eta"):
        estimation_loop("9.7.1", eta=0.0)
    with pytest.raises(ValueError, match="preset"):
        estimation_loop("9.7.3")
    with pytest.raises(ValueError, match="observer"):
        estimation_loop("9.7.1", observer="kalman")
    with pytest.raises(ValueError, match="noise"):
        estimation_loop("9.7.1", noise=-0.1)
    with pytest.raises(ValueError, match="q_source"):
        estimation_loop("9.7.1", q_source="true")
    with pytest.raises(ValueError, match="t_on"):
        RateRegressor(2, Q_scale=1e-8, v_liq=8e-3, t_on=-1.0)
    reg = RateRegressor(2, Q_scale=1e-8, v_liq=8e-3)
    with pytest.raises(ValueError, match="x_hat"):
        reg.outputs(torch.tensor(0.0), {}, {"x_hat": torch.ones(1, 3), "x_dot": torch.ones(1, 2),
                                            "Qbar": torch.ones(1, 1)})


def test_rate_regressor_units():
    reg = RateRegressor(2, Q_scale=1e-8, v_liq=8e-3)
    # theta = k Q_scale / v_liq: 1e5 l/(mol s) * 1e-8 mol / 8e-3 l = 0.125 1/s
    assert float(reg.to_theta(1e5)) == pytest.approx(0.125)
    assert float(reg.to_rate_constant(torch.tensor(0.125))) == pytest.approx(1e5)


# ------------------------------------------------------------------ observability (9.15-9.17)
def test_observability_determinant_matches_matrix_and_book_condition():
    g = torch.Generator().manual_seed(0)
    for N in (1, 2, 3):
        k = torch.rand(N, generator=g, dtype=F64) * 1e5 + 1e3
        Q = torch.rand(7, generator=g, dtype=F64) * 1e-8
        dQ = (torch.rand(7, generator=g, dtype=F64) - 0.5) * 1e-9
        O = observability_matrix(k, Q, dQ, v_liq=8e-3)
        assert O.shape == (7, N, N)
        det = observability_determinant(k, Q, v_liq=8e-3)  # Q' drops out (docstring)
        torch.testing.assert_close(torch.linalg.det(O), det, rtol=1e-9, atol=0)
    # N = 2 by hand: det [[1, 1], [-k1 Q, -k2 Q]] / v = Q (k1 - k2) / v
    d = observability_determinant([1e5, 1e4], torch.tensor([2e-9]), v_liq=8e-3)
    assert float(d) == pytest.approx(2e-9 * 9e4 / 8e-3)
    with pytest.raises(ValueError, match="N <= 3"):
        observability_matrix([1.0, 2.0, 3.0, 4.0], torch.ones(2))


def test_check_observability_messages():
    Q = torch.linspace(1e-9, 1.68e-8, 50, dtype=F64)
    rep = check_observability([1e5, 1e4], Q, v_liq=8e-3)
    assert rep.observable and rep.reason == "" and float(rep.rel_det.min()) > 0.05
    rep = check_observability([1e5, 1e5, 1e4], Q, v_liq=8e-3)
    assert not rep.observable and "k_1" in rep.reason and "k_2" in rep.reason
    Qz = Q.clone()
    Qz[10] = 0.0
    t = torch.arange(50, dtype=F64)
    with pytest.raises(ObservabilityError, match="singular at t = 10 s .*Q_t = 0 mol"):
        check_observability([1e5, 1e4], Qz, v_liq=8e-3, t=t, require=True)
    with pytest.raises(ValueError, match="rtol"):
        check_observability([1e5, 1e4], Q, rtol=0.0)


# ------------------------------------------------------------------ neuro-observer (9.18-9.21)
def test_learning_law_is_the_one_derived_from_the_lyapunov_function():
    """tr(Wt^T D^{-1} W') must equal the measurable part of the derivative of
    D^T P D that the law is built to cancel:
    2 e C+ N^{-1} P Wt s - s^T Wt^T P N^{-1} M N^{-1} P Wt s (docstring)."""
    g = torch.Generator().manual_seed(1)
    Ws = torch.randn(2, 2, generator=g, dtype=F64)
    D = torch.tensor([[4.0, 0.5], [0.5, 3.0]], dtype=F64)
    obs = OzonationNeuroObserver(W_star=Ws, D=D, delta=0.2, Lambda_inv=1.5)
    P, delta, lam = obs.P, 0.2, 1.5
    C = torch.ones(2, dtype=F64)
    cp = C / 2
    Ninv = torch.linalg.inv(torch.outer(C, cp) + delta * torch.eye(2, dtype=F64))
    M = lam * torch.outer(cp, cp) + delta * torch.eye(2, dtype=F64)
    for _ in range(5):
        x = torch.randn(1, 2, generator=g, dtype=F64)
        W = torch.randn(1, 2, 2, generator=g, dtype=F64)
        y = torch.randn(1, 1, generator=g, dtype=F64)
        dW = obs.derivatives(torch.tensor(0.0), {"x": x, "W": W}, {"y": y})["W"][0]
        s = book_sigmoid(x[0])
        e = float(y - x.sum())
        Wt = W[0] - Ws
        lhs = torch.trace(Wt.T @ torch.linalg.inv(D) @ dW)
        rhs = 2 * e * cp @ Ninv @ P @ Wt @ s - s @ Wt.T @ P @ Ninv @ M @ Ninv @ P @ Wt @ s
        torch.testing.assert_close(lhs, rhs, rtol=1e-10, atol=1e-12)


class _DNNPlant(Component):
    """Plant that the DNN represents exactly: c' = A c + W* sigma(c), y = C^T c (psi = 0,
    xi = 0 in Theorem 9.1)."""

    output_names = ("y",)
    feedthrough = ()

    def __init__(self, A, Ws, c0):
        super().__init__()
        self.A, self.Ws, self.c0 = A, Ws, torch.tensor(c0, dtype=F64)
        self.state_shapes = {"c": (2,)}

    def initial_state(self, batch, dtype, device):
        return {"c": self.c0.to(dtype).expand(batch, 2).clone()}

    def outputs(self, t, state, inputs):
        return {"y": state["c"].sum(-1, keepdim=True)}

    def derivatives(self, t, state, inputs):
        c = state["c"]
        return {"c": c @ self.A.T + book_sigmoid(c) @ self.Ws.T}


def test_theorem_9_1_lyapunov_function_decreases_on_an_exact_dnn_plant():
    """With P from the Riccati equation (9.20) of a feasible design and a plant that is
    exactly A c + W* sigma(c), V (9.24, with 1/2 tr) is non-increasing (proof of
    Theorem 9.1: V' <= -D^T Qr D)."""
    A = -1.5 * torch.eye(2, dtype=F64)
    Ws = 0.3 * torch.tensor([[1.0, -0.5], [0.5, 1.0]], dtype=F64)
    # A9.1: |sigma(x) - sigma(c)|^2_{Lambda_sigma} <= |x - c|^2_{D_sigma} with sigma' <= 1/2:
    # Lambda_sigma = 1 / 0.5 = 2, so D_sigma >= 0.5 I; we take I.
    P = neuro_observer_riccati(A, (3.0, 3.0), Lambda1_inv=0.1, Lambda_psi_inv=0.1, W_star=Ws,
                               Lambda_sigma_inv=0.5, D_sigma=torch.eye(2, dtype=F64),
                               delta=0.1)
    At = A - 3.0 * torch.ones(2, 2, dtype=F64)
    R = 0.2 * torch.eye(2, dtype=F64) + 0.5 * Ws @ Ws.T
    torch.testing.assert_close(riccati_residual(P, At, R, 1.1 * torch.eye(2, dtype=F64)),
                               torch.zeros(2, 2, dtype=F64), atol=1e-10, rtol=0)
    obs = OzonationNeuroObserver(A=A, W_star=Ws, P=P, D=5.0, x0=(0.2, 1.5),
                                 W0=Ws + torch.tensor([[0.4, -0.3], [0.2, 0.5]], dtype=F64))
    loop = ClosedLoop({"plant": _DNNPlant(A, Ws, (1.0, -0.5)), "obs": obs},
                      {"obs.y": "plant.y"})
    tr = simulate(loop, (0.0, 10.0), 0.005, record_every=4, progress=False)
    V = obs.lyapunov(tr["obs.x"][:, 0], tr["plant.c"][:, 0], tr["obs.W"][:, 0], D=5.0)
    assert float(V[0]) > 0.5
    # RK4 at dt = 0.005 on a smooth loop: relative steps of V are exact to ~1e-10
    assert float(torch.diff(V).max()) <= 1e-9 * float(V[0])
    assert float(V[-1]) < 0.9 * float(V[0])


def test_printed_riccati_design_has_no_solution_and_bad_observer_input():
    with pytest.raises(RiccatiError):  # R ~ 4 I (Lambda1^-1 = Lambda_psi^-1 = 2 I)
        neuro_observer_riccati(-1.5, (3.0, 3.0))
    with pytest.raises(ValueError, match="A"):
        OzonationNeuroObserver(A=0.5)
    with pytest.raises(ValueError, match="W_star"):
        OzonationNeuroObserver(W_star=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="P"):
        OzonationNeuroObserver(P=-1.0)
    with pytest.raises(ValueError, match="D"):
        OzonationNeuroObserver(D=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="x0"):
        OzonationNeuroObserver(x0=(1.0,))
    with pytest.raises(ValueError, match="c_plus"):
        OzonationNeuroObserver(c_plus="left")
    with pytest.raises(ValueError, match="delta"):
        OzonationNeuroObserver(delta=0.0)


def _run(preset, t_end, dt=0.1, **kw):
    loop, r, reg = estimation_loop(preset, t_end=t_end, **kw)
    tr = simulate(loop, (0.0, t_end), dt, record_every=5, progress=False)
    k_hat = reg.to_rate_constant(tr["ls.theta_plus"][:, 0])
    return tr, r, k_hat, (k_hat - r.k) / r.k


def test_symmetric_design_cannot_tell_the_compounds_apart():
    """c1(0) = c2(0), A = -1.5 I, K = (3, 3): with a symmetric W* the two estimates are
    identical for all t, so are the two k estimates; the printed W* (~1e-6) changes that by
    ~1e-6 only. The total sum c_i is tracked (within 10 % RMS of its start)."""
    loop, r, reg = estimation_loop("9.7.1", t_end=40.0)
    loop.blocks["obs"] = OzonationNeuroObserver(W_star=torch.zeros(2, 2, dtype=F64))
    loop = ClosedLoop(dict(loop.blocks), loop.wiring)
    tr = simulate(loop, (0.0, 40.0), 0.1, record_every=5, progress=False)
    x = tr["obs.x"][:, 0]
    # equal up to rounding (the matrix products are not evaluated in a symmetric order)
    assert float((x[:, 0] - x[:, 1]).abs().max()) < 1e-12
    th = tr["ls.theta_plus"][:, 0]
    assert float((th[:, 0] - th[:, 1]).abs().max()) < 1e-12 * float(th.abs().max())
    tr2, r2, k_hat, rel = _run("9.7.1", 40.0)  # printed W*
    x2 = tr2["obs.x"][:, 0]
    assert float((x2[:, 0] - x2[:, 1]).abs().max()) < 1e-4
    assert float((k_hat[-1, 0] - k_hat[-1, 1]).abs() / k_hat[-1, 0]) < 1e-3
    c = r2.physical(tr2["plant.x"][:, 0])["c"] / r2.c_scale
    assert float((x2.sum(-1) - c.sum(-1)).pow(2).mean().sqrt()) < 0.1 * 2.0


def test_least_squares_on_true_concentrations_meets_the_5_percent_claim():
    """Reference (not measurable): the true c, c' and Q. Then (9.31) is an exact regression
    and both k reach 5 % within a few seconds (prior weight eta / (eta + int phi^2))."""
    tr, r, k_hat, rel = _run("9.7.1", 30.0, observer="oracle", q_source="exact")
    t5 = settling_time(tr.t, rel.abs(), 0.05)
    assert t5 <= 5.0
    assert float(rel[-1].abs().max()) < 5e-3  # only the RK4/dt error of the transient


def test_time_to_5_percent_on_exact_data_is_set_by_eta_not_by_the_plant():
    """On exact data theta - theta* = eta Gamma (theta0 - theta*) (closed form), so the
    relative error of k_i is eta (k0_i - k_i) / (k_i (eta + int phi_i^2)). The information
    on the fast compound is exhausted after ~60 s (int phi_1^2 -> 1.8 in 9.7.1): with
    eta = 0.2 k1 never gets within 5 % (final ~11 %), whatever the horizon."""
    eta = 0.2
    tr, r, k_hat, rel = _run("9.7.1", 80.0, observer="oracle", q_source="exact", eta=eta)
    G = tr["ls.Gamma"][:, 0].diagonal(dim1=-2, dim2=-1)
    expected = eta * G * (0.1 - r.k) / r.k
    torch.testing.assert_close(rel, expected, rtol=0, atol=1e-6)  # RK4 at dt = 0.1
    info = 1.0 / G[-1, 0] - eta  # int phi_1^2 from t_on = 1 s to 80 s
    assert 1.0 < float(info) < 1.8
    assert 0.08 < float(rel[-1, 0].abs()) < 0.2
    assert settling_time(tr.t, rel.abs(), 0.05) == math.inf


def test_qbar_backward_difference_biases_the_fast_constant():
    """With Qbar (9.7, h = 1 s) instead of Q the slow constant is within 5 % but the fast one
    is biased by ~6 % (the lag of the backward difference in the fast transient); h = 0.2 s
    brings it within 1 %."""
    _, _, _, rel = _run("9.7.1", 40.0, observer="oracle")
    assert float(rel[-1, 1].abs()) < 0.05  # 1.1 % at 40 s, 0.24 % at 150 s
    assert 0.04 < float(rel[-1, 0]) < 0.08
    _, _, _, rel = _run("9.7.1", 40.0, observer="oracle", h=0.2)
    assert float(rel[-1].abs().max()) < 0.01


def test_experiment_files_and_noise(tmp_path):
    res, out = run_experiment("ozonation-estimation", out=tmp_path / "run",
                              overrides={"t_end": 20.0, "noise": 0.01, "observer": "book",
                                         "record_every": 5}, progress=False)
    z = np.load(out / "trajectory.npz")
    T = z["t"].shape[0]
    assert z["c"].shape == (T, 2) and z["c_hat"].shape == (T, 2)
    assert z["k_hat"].shape == (T, 2) and z["y"].shape == (T,) and z["Qbar"].shape == (T,)
    assert (z["k_hat"] >= 0).all()
    m = json.loads((out / "metrics.json").read_text())
    assert {"k1_rel_error", "k2_rel_error", "time_to_5pct", "c_rms_error"} <= set(m)
    # the noise reaches Qbar, amplified by v_gas / (Ksat h) = 0.03 l: 1 % of c_gas_in
    # (1e-8 mol/l) -> ~3e-10 mol rms, i.e. 1.8 % of Qmax (vs 0.13 % without noise)
    assert 0.005 < m["Qbar_rel_rms_error"] < 0.05
    for name in ("concentrations", "rate_constants", "reconstruction"):
        assert (out / f"{name}.png").exists()


# ------------------------------------------------------------------ the book's claim (slow)
@pytest.mark.slow
@pytest.mark.parametrize("preset", ["9.7.1", "9.7.2"])
def test_book_claim_with_the_neuro_observer_does_not_reproduce(preset):
    """Book: both k within 5 % in ~100 s. With the printed design, the two estimates coincide
    (the observer cannot separate the compounds), so the claim fails in both presets."""
    tr, r, k_hat, rel = _run(preset, 150.0)
    assert settling_time(tr.t, rel.abs(), 0.05) == math.inf
    assert float((k_hat[-1, 0] - k_hat[-1, 1]).abs() / k_hat[-1, 0]) < 1e-3
    assert float(rel[-1, 0].abs()) > 0.5  # the fast constant is off by more than half


@pytest.mark.slow
def test_fast_preset_needs_the_first_second_of_data():
    """9.7.2: the information on k1 (int phi_1^2 = 0.063 in total) is almost all in the first
    0.3 s, where Qbar (h = 1 s) is not yet available; with the true c, Q from t = 0 and
    dt = 0.05 both k are within 5 %, with t_on = h = 1 s k1 is not."""
    _, _, _, rel = _run("9.7.2", 30.0, observer="oracle", q_source="exact", t_on=0.0,
                        dt=0.05)
    assert float(rel[-1].abs().max()) < 0.05
    _, _, _, rel = _run("9.7.2", 30.0, observer="oracle", q_source="exact")
    assert float(rel[-1, 0].abs()) > 0.05
