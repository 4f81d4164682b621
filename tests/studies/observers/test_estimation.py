"""observer-estimation: the chain-form DNN observer (ours) against the book's
design, the high-gain observer 8.12 and the EKF reference; the chain-form pieces and the
EKF checked against known results."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import torch

from torchdnn.observers import DNNObserver, HighGainObserver, ObserverLaw, observer_wiring
from torchdnn.observers.chain import chain_gains, output_bandwidth
from torchdnn.observers.ekf import ExtendedKalmanFilter, model_jacobian
from torchdnn.observers.law import quasi_static_inverse
from torchdnn.plants.base import Plant
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.studies.observers.design import (
    DESIGN_KEYS,
    ESTIMATION_DEFAULTS,
    chain_observer,
    design_riccati,
    input_signal,
    measured_bandwidth,
)

F64 = torch.float64
CFG = dict(ESTIMATION_DEFAULTS)


def _chain_run(cfg, bandwidth, *, learn=True, t_end=20.0):
    obs = chain_observer(cfg, bandwidth, noise=False)
    comps = {"plant": ModifiedVanDerPol(),
             "u": input_signal(cfg["u_amplitude"], cfg["u_frequency"]), "obs": obs}
    wiring = {"plant.u": "u.value"}
    kw = {}
    if learn:
        design = {k: cfg[k] for k in DESIGN_KEYS}
        comps["law"] = ObserverLaw(obs, design_riccati(obs, **design), K1=cfg["dnn_K1"],
                                   state_term=False, robust=False, learn_hidden=False,
                                   error_map="quasi_static", t_on=cfg["dnn_t_on"])
        kw = {"law": "law", "weights": obs.weight_names}
    wiring |= observer_wiring(u="u.value", **kw)
    hg = HighGainObserver(1, K1=2.0, K2=1.0, eps=1.0 / bandwidth, x1_hat0=cfg["x_hat0"][:1],
                          x2_hat0=cfg["x_hat0"][1:], input_matrix=torch.eye(2, dtype=F64))
    comps["hg"] = hg
    wiring |= {"hg.y": "obs.y", "hg.u": "u.value"}
    tr = simulate(ClosedLoop(comps, wiring), (0.0, t_end), cfg["dt"], method=cfg["method"],
                  record_every=2, progress=False)
    x = tr["plant.x"][:, 0]
    sel = tr.t >= t_end / 2
    x2_rms = float(x[sel, 1].pow(2).mean().sqrt())

    def ratio(sig):
        return float((tr[sig][:, 0, 1] - x[:, 1])[sel].pow(2).mean().sqrt()) / x2_rms

    return tr, ratio("obs.x_hat"), ratio("hg.x_hat")


@pytest.fixture(scope="module")
def bandwidth():
    return CFG["bandwidth_factor"] * measured_bandwidth(CFG)


def test_measured_bandwidth_of_the_van_der_pol_output(bandwidth):
    # RMS(y')/RMS(y) over the first 10 s: measured 0.843 rad/s (0.779 over 40 s)
    assert bandwidth / CFG["bandwidth_factor"] == pytest.approx(0.843, abs=0.01)


def test_chain_dnn_observer_meets_the_10_percent_target(bandwidth):
    """The target, noise-free: RMS error of the unmeasured x2 over the second half of
    the 20 s run <= 10 % of x2's RMS. Measured 0.060 (the high-gain observer with the
    same poles and no network: 0.224); the network's learning is what brings it below."""
    _, dnn, hg = _chain_run(CFG, bandwidth)
    assert dnn <= 0.10
    assert hg > 0.15
    assert dnn < 0.5 * hg


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_chain_dnn_observer_target_for_other_hidden_layers(bandwidth, seed):
    """Other random hidden layers V1 (dnn_seed): measured 0.049 / 0.050 / 0.056 / 0.042
    (without the learning onset, dnn_t_on = 0, and K1 = 3, seed 2 gave 0.20: the weights
    learn the observer's own initial transient and overshoot)."""
    _, dnn, _ = _chain_run(dict(CFG, dnn_seed=seed), bandwidth)
    assert dnn <= 0.10


def test_chain_observer_without_learning_is_the_high_gain_observer(bandwidth):
    """With W1 = 0 fixed, the chain form A0 x_hat + L (y - C x_hat) + u with
    L = (2 w, w^2) is 8.12 with K1 = 2, K2 = 1, eps = 1 / w and the known input: the two
    trajectories agree to round-off."""
    tr, _, _ = _chain_run(CFG, bandwidth, learn=False, t_end=4.0)
    torch.testing.assert_close(tr["obs.x_hat"], tr["hg.x_hat"], rtol=0, atol=1e-10)


def test_chain_gains_place_every_pole_at_minus_the_bandwidth():
    for n, w in ((2, 10.0), (3, 4.0)):
        A, L = chain_gains(w, n)
        ev = torch.linalg.eigvals(A)
        # a pole of multiplicity n: eigenvalues spread ~ (round-off)^(1/n)
        assert torch.allclose(ev.real, torch.full((n,), -w, dtype=F64), atol=1e-4 * w)
        assert float(ev.imag.abs().max()) < 1e-4 * w
        assert L.tolist() == [math.comb(n, i) * w**i for i in range(1, n + 1)]
    with pytest.raises(ValueError, match="bandwidth: expected a finite number > 0"):
        chain_gains(0.0, 2)
    with pytest.raises(ValueError, match="n: expected an int >= 1"):
        chain_gains(1.0, 0)


def test_output_bandwidth_of_a_sine_and_bad_records():
    t = torch.linspace(0.0, 20.0, 2001, dtype=F64)
    # an integer number of periods of a 3 rad/s sine: RMS(y')/RMS(y) = 3 (central
    # differences with dt = 0.01: relative error (3 dt)^2 / 6 = 1.5e-4)
    w = 2 * math.pi / (20.0 / 9)
    assert output_bandwidth(t, torch.sin(w * t) + 0.7) == pytest.approx(w, rel=1e-3)
    with pytest.raises(ValueError, match="t: expected increasing"):
        output_bandwidth(t.flip(0), torch.sin(t))
    with pytest.raises(ValueError, match=r"y: expected shape \(2001,\)"):
        output_bandwidth(t, torch.sin(t)[:-1])
    with pytest.raises(ValueError, match="a constant record has no bandwidth"):
        output_bandwidth(t, torch.ones_like(t))
    with pytest.raises(ValueError, match="t: expected a 1-d record"):
        output_bandwidth(t[:4], t[:4])


def test_quasi_static_inverse_of_the_chain_form():
    w = 10.0
    A, L = chain_gains(w, 2)
    C = torch.tensor([[1.0, 0.0]], dtype=F64)
    Cq = quasi_static_inverse(A, C, torch.tensor([[0.0], [1.0]], dtype=F64))
    # frozen weights, slowly varying residual d in the x2 row: Delta = (1, 2 w) Delta_1
    torch.testing.assert_close(Cq, torch.tensor([[1.0], [2 * w]], dtype=F64), rtol=1e-12,
                               atol=0)
    torch.testing.assert_close(C @ Cq, torch.ones(1, 1, dtype=F64), rtol=1e-12, atol=0)


def test_book_design_P21_is_negative():
    """Why the printed design cannot learn x2: C+ e sees only the x1 error, so the x2 row
    of W1 moves with P21 e, and P21 < 0 for A1 = A - L1 C of the printed gains."""
    from torchdnn.studies.observers.design import make_observer

    for delay in (False, True):
        obs = make_observer(CFG, delay=delay, noise=False)
        design = {k: CFG[k] for k in DESIGN_KEYS}
        assert float(design_riccati(obs, **design).P[1, 0]) < 0


def test_chain_pieces_reject_bad_input():
    with pytest.raises(ValueError, match=r"network_rows: expected distinct state indices"):
        DNNObserver(2, [[1.0, 0.0]], input_mode="none", network_rows=[2])
    with pytest.raises(ValueError, match=r"Ly: expected a scalar, \(2,\)"):
        DNNObserver(2, [[1.0, 0.0]], input_mode="none", Ly=[1.0, 2.0, 3.0])
    obs = DNNObserver(2, [[1.0, 0.0]], input_mode="none")
    from torchdnn.observers import observer_riccati

    with pytest.raises(ValueError, match="error_map: expected one of"):
        ObserverLaw(obs, observer_riccati(obs), error_map="exact")
    with pytest.raises(ValueError, match=r"t_on: expected a switch-on time >= 0"):
        ObserverLaw(obs, observer_riccati(obs), t_on=-1.0)
    with pytest.raises(ValueError, match=r"input_matrix: expected shape \(2, m\)"):
        HighGainObserver(1, input_matrix=[[1.0, 0.0]])


# ---------------------------------------------------------------------------- EKF
class LinearPlant(Plant):
    """``x' = A x`` (no input), ``y = x1``."""

    n, m = 2, 0
    x0_default = (1.0, 0.0)

    def __init__(self, A, x0=None):
        super().__init__(x0)
        self.register_buffer("A", torch.as_tensor(A, dtype=F64))

    def equations(self, t, x, u):
        return x @ self.A.to(x.dtype).T

    def measure(self, x):
        return x[..., :1]  # y = C x, C = (1, 0)


def test_ekf_on_a_linear_plant_reaches_the_kalman_bucy_riccati_solution():
    """Linear f: the EKF is the Kalman-Bucy filter; P(t) tends to the stabilising solution
    of A P + P A^T + Q - P C^T R^-1 C P = 0 (scipy's CARE of the dual pair), and the
    noise-free estimate converges (the filter error matrix A - P C^T R^-1 C is Hurwitz)."""
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    C = np.array([[1.0, 0.0]])
    Q, R = np.diag([0.01, 0.1]), np.array([[0.05]])
    P_inf = scipy.linalg.solve_continuous_are(A.T, C.T, Q, R)
    plant = LinearPlant(A)
    ekf = ExtendedKalmanFilter(LinearPlant(A), C, Q=Q, R=R, P0=1.0, x_hat0=[0.0, 0.5])
    loop = ClosedLoop({"plant": plant, "ekf": ekf}, {"ekf.y": "plant.y"})
    tr = simulate(loop, (0.0, 20.0), 0.02, method="rk4", record_every=100, progress=False)
    P = tr["ekf.P"][-1, 0].numpy()
    np.testing.assert_allclose(P, P_inf, rtol=1e-6, atol=1e-9)
    err = (tr["ekf.x_hat"][-1, 0] - tr["plant.x"][-1, 0]).norm()
    assert float(err) < 1e-4  # from 0.5 at t = 0; measured 4.3e-6 at t = 20 s


def test_ekf_scalar_covariance_matches_the_closed_form():
    """x' = 0, Q -> 0: P' = -P^2 / R, P(t) = P0 R / (R + P0 t) (RK4, dt = 0.002: the
    global error ~ (dt P0 / R)^4 = 1.6e-7 of the fastest rate, measured < 1e-9)."""

    class Constant(Plant):
        n, m = 1, 0
        x0_default = (0.3,)

        def equations(self, t, x, u):
            return torch.zeros_like(x)

    R, P0 = 0.2, 2.0
    ekf = ExtendedKalmanFilter(Constant(), [[1.0]], Q=1e-300, R=R, P0=P0)
    tr = simulate(ClosedLoop({"plant": Constant(), "ekf": ekf}, {"ekf.y": "plant.y"}),
                  (0.0, 1.0), 0.002, method="rk4", record_every=50, progress=False)
    expected = P0 * R / (R + P0 * tr.t)
    torch.testing.assert_close(tr["ekf.P"][:, 0, 0, 0], expected, rtol=1e-8, atol=0)


def test_ekf_jacobian_of_van_der_pol_by_central_differences():
    vdp = ModifiedVanDerPol()
    x = torch.tensor([[0.7, -1.2], [1.5, 0.4]], dtype=F64)
    u = torch.tensor([[0.1, -0.2], [0.0, 0.3]], dtype=F64)
    J = model_jacobian(vdp, torch.tensor(0.4, dtype=F64), x, u)
    x1, x2 = x.unbind(-1)
    exact = torch.stack([torch.stack([torch.zeros_like(x1), torch.ones_like(x1)], -1),
                         torch.stack([-2 * x1 * x2 - 1, 0.5 - x1**2], -1)], -2)
    torch.testing.assert_close(J, exact, rtol=0, atol=1e-8)


def test_ekf_rejects_bad_input():
    vdp = ModifiedVanDerPol()
    with pytest.raises(TypeError, match="model: expected a Plant"):
        ExtendedKalmanFilter(lambda t, x, u: x, [[1.0, 0.0]])
    with pytest.raises(ValueError, match=r"Q: expected a symmetric positive definite \(2, 2\)"):
        ExtendedKalmanFilter(vdp, [[1.0, 0.0]], Q=[[1.0, 2.0], [2.0, 1.0]])
    with pytest.raises(ValueError, match="R: expected a symmetric positive definite"):
        ExtendedKalmanFilter(vdp, [[1.0, 0.0]], R=0.0)
    with pytest.raises(ValueError, match=r"x_hat0: expected shape \(2,\)"):
        ExtendedKalmanFilter(vdp, [[1.0, 0.0]], x_hat0=[0.0])
    with pytest.raises(ValueError, match=r"C: expected shape \(p, 2\)"):
        ExtendedKalmanFilter(vdp, [[1.0, 0.0, 0.0]])


# ---------------------------------------------------------------------------- experiment
@pytest.mark.slow
def test_observer_estimation_defaults_every_variant(tmp_path):
    """The experiment's defaults (one batch of ten observers, 20 s): measured ratios of
    the x2 RMS error to x2's RMS over 10-20 s, noise-free / noisy d = 0.05: DNN observer
    (ours) 0.060 / 0.170, high-gain 0.224 / 0.231, EKF (true model) 2e-4 / 1.9e-3, book
    luenberger 0.524 / 0.524, delay_term 0.514 / 0.514."""
    from torchdnn.runner.base import run_experiment

    res, _ = run_experiment("observer-estimation", out=tmp_path, progress=False)
    m = res.metrics
    assert res.status == "ok"
    assert m["dnn_observer_x2_error_ratio"] <= 0.10
    # with noise, better than the model-free high-gain observer at the same bandwidth
    assert m["dnn_observer_noisy_x2_error_ratio"] < m["high_gain_noisy_x2_error_ratio"]
    assert m["ekf_x2_error_ratio"] < 0.01 and m["ekf_noisy_x2_error_ratio"] < 0.01
    assert 0.15 < m["high_gain_x2_error_ratio"] < 0.3
    for v in ("luenberger", "delay_term"):
        assert m[f"{v}_x2_error_ratio"] > 0.4
