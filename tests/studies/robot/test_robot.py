"""Book ch. 8 controllers: PD, computed torque, RBF compensator (laws 8.30 / 8.50, dead
zone), the observer-gain bound 8.54 / 8.65 and the batched PD / RBF / observer loop."""

import math

import pytest
import torch

from torchdnn.linalg import solve_lyapunov
from torchdnn.observers import StiffStepError
from torchdnn.plants.arm import TwoLinkArm
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.blocks import SampleSelect
from torchdnn.sim.component import Signals
from torchdnn.studies.robot import (
    NEURO_DEFAULTS,
    NEURO_VARIANTS,
    PD_VARIANTS,
    NeuroRobotReference,
    arm_reference,
    arm_step_factor,
    neuro_control_loop,
    pd_observer_rbf_loop,
)
from torchdnn.studies.robot.controllers import (
    CompositeVariable,
    ComputedTorque,
    InertiaMap,
    PDController,
    observer_eps_bound,
    observer_gain_polynomial,
)
from torchdnn.studies.robot.rbf_compensator import RBFCompensator

DT = torch.float64
T0 = torch.tensor(0.0, dtype=DT)


pytestmark = pytest.mark.usefixtures("one_thread")


def _inputs(B=3, seed=0, **extra):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, 4, generator=g, dtype=DT)
    v = torch.randn(B, 4, generator=g, dtype=DT)
    r = torch.randn(B, 4, generator=g, dtype=DT)
    return Signals({"x": x, "v": v, "x_ref": r, **extra})


# ---------------------------------------------------------------------------- 8.54 / 8.65
def test_observer_eps_bound_reproduces_book():
    # book 8.65 / Fig. 8.21: eps < 0.0558309561787 for d = 0.5; the printed constants
    # (kappa2 = 84.3242, beta1 = 80.0288, ...) are rounded to ~6 digits, so 2e-6
    eps_bar = observer_eps_bound(0.5)
    assert eps_bar == pytest.approx(0.0558309561787, abs=2e-6)
    c = observer_gain_polynomial(0.5, a1=80.0, a2=45.0, kappa2=84.3242, beta1=80.0288)
    # the book's numeric coefficients (x d-factors 0.25 at d = 0.5)
    assert c[0] == pytest.approx(3555.3 * 0.25, rel=1e-4)
    assert c[2] == pytest.approx(6748.4 * 0.25, rel=1e-4)
    assert c[3] == pytest.approx(6745.9 * 0.25, rel=1e-4)
    assert c[4] == pytest.approx((3202.3 - 3600.0) * 0.25, rel=1e-3)

    def f(e):
        return sum(ci * e ** (4 - i) for i, ci in enumerate(c))

    assert abs(f(eps_bar)) < 1e-8
    assert all(f(e) < 0 for e in torch.linspace(1e-6, eps_bar * 0.999, 50).tolist())
    assert f(eps_bar * 1.01) > 0
    # the book's eps = 0.003 is admissible
    assert eps_bar > 0.003
    # f(0) >= 0: no admissible eps (d too small for these gains) -> clear error
    with pytest.raises(ValueError, match="no eps"):
        observer_eps_bound(0.1)
    with pytest.raises(ValueError, match="d"):
        observer_eps_bound(1.0)
    with pytest.raises(ValueError, match="kappa2"):
        observer_gain_polynomial(0.5, a1=80.0, a2=45.0, kappa2=-1.0, beta1=80.0)


# ---------------------------------------------------------------------------- PD / CT
def test_pd_law_and_gain_validation():
    pd = PDController(2)
    inp = _inputs(tau_c=torch.tensor([[1.0, -2.0]], dtype=DT))
    u = pd.outputs(T0, {}, inp)["u"]
    e1 = inp["x"][:, :2] - inp["x_ref"][:, :2]
    e2 = inp["v"][:, 2:] - inp["x_ref"][:, 2:]
    ref = -e1 * torch.tensor([31.0, 45.0], dtype=DT) - e2 * torch.tensor([60.0, 80.0],
                                                                          dtype=DT)
    torch.testing.assert_close(u, ref + torch.tensor([[1.0, -2.0]], dtype=DT))
    with pytest.raises(ValueError, match="Kp"):
        PDController(2, Kp=torch.ones(3))
    with pytest.raises(ValueError, match="Kd"):
        PDController(2, Kd=-1.0)
    with pytest.raises(ValueError, match="n"):
        PDController(0)


def test_computed_torque_gives_the_linear_error_dynamics():
    # exact model: e'' + Kd e' + Kp e = 0 with Kp = 100, Kd = 20 -> critically damped,
    # e(t) = e0 (1 + 10 t) exp(-10 t) from rest, reference q_d = a (1 - cos w t)
    arm = TwoLinkArm(x0=(0.1, -0.2, 0.0, 0.0))
    loop = ClosedLoop({"plant": arm, "ref": arm_reference([0.5, 0.4], [1.0, 1.3]),
                       "ct": ComputedTorque(arm)},
                      {"ct.x": "plant.x", "ct.v": "plant.x", "ct.x_ref": "ref.x",
                       "ct.ddx_ref": "ref.ddx", "plant.u": "ct.u"})
    tr = simulate(loop, (0.0, 0.3), 1e-3, record_every=100, progress=False)
    e = (tr["plant.x"][:, 0] - tr["ref.x"][:, 0])[:, :2]
    t = tr.t.unsqueeze(-1)
    e0 = torch.tensor([0.1, -0.2], dtype=DT)
    # 1e-7: RK4 error of the exact-model loop (the sign friction is cancelled exactly)
    torch.testing.assert_close(e, e0 * (1 + 10 * t) * torch.exp(-10 * t), rtol=0, atol=1e-7)


# ---------------------------------------------------------------------------- RBF
def test_rbf_laws_cancel_the_lyapunov_cross_terms():
    # 8.33-8.37: with W~ = W* - W, V~ = V* - V, the law makes
    # tr(W~^T Kw^-1 W') + x~2^T W~ Phi = 0 and tr(V~^T Kv^-1 V') + x~2^T W D V~ z = 0
    rbf = RBFCompensator(2, N=10, Kw=7.0, Kv=3.0)
    inp = _inputs(B=2)
    st = {k: v + 0.1 * torch.randn_like(v) for k, v in rbf.initial_state(2, DT, "cpu").items()}
    d = rbf.derivatives(T0, st, inp)
    s = rbf.tracking_error(inp)
    z = rbf.rbf_argument(inp, s)
    Phi, D = rbf.basis((st["V"] @ z.unsqueeze(-1)).squeeze(-1))
    x2 = s[:, 2:]
    Wt = torch.randn(2, 2, 10, dtype=DT)
    Vt = torch.randn(2, 4, 4, dtype=DT)
    lhs_w = (Wt * d["W"]).sum((-2, -1)) / 7.0 + torch.einsum("bi,bij,bj->b", x2, Wt, Phi)
    WDVz = torch.einsum("bij,bjk,bkl,bl->bi", st["W"], D, Vt, z)
    lhs_v = (Vt * d["V"]).sum((-2, -1)) / 3.0 + (x2 * WDVz).sum(-1)
    torch.testing.assert_close(lhs_w, torch.zeros(2, dtype=DT), atol=1e-12, rtol=0)
    torch.testing.assert_close(lhs_v, torch.zeros(2, dtype=DT), atol=1e-12, rtol=0)
    # D_sigma = dPhi / d(Vz), checked by autograd
    zeta = torch.randn(4, dtype=DT, requires_grad=True)
    J = torch.autograd.functional.jacobian(lambda q: rbf.basis(q.unsqueeze(0))[0][0], zeta)
    torch.testing.assert_close(rbf.basis(zeta.detach().unsqueeze(0))[1][0], J)
    # tau_c = W Phi(V z)
    out = rbf.outputs(T0, st, inp)
    torch.testing.assert_close(out["tau_c"], (st["W"] @ Phi.unsqueeze(-1)).squeeze(-1))


def test_dead_zone_freezes_learning_inside_its_band():
    rbf = RBFCompensator(2, dead_zone=0.05)
    st = rbf.initial_state(2, DT, "cpu")
    x = torch.tensor([[0.3, -0.2, 0.1, 0.4]], dtype=DT).expand(2, 4).clone()
    ref = x.clone()
    ref[0] -= torch.tensor([0.02, 0.0, 0.0, 0.03], dtype=DT)  # |s| = 0.036 < 0.05: inside
    ref[1] -= torch.tensor([0.02, 0.0, 0.0, 0.06], dtype=DT)  # |s| = 0.063 > 0.05: outside
    inp = Signals({"x": x, "v": x, "x_ref": ref})
    d = rbf.derivatives(T0, st, inp)
    assert float(d["W"][0].abs().max()) == 0.0 and float(d["V"][0].abs().max()) == 0.0
    assert float(d["W"][1].abs().max()) > 1.0
    torch.testing.assert_close(rbf.outputs(T0, st, inp)["d"], torch.tensor([0.0, 1.0],
                                                                           dtype=DT))
    # in a loop: weights stay exactly constant while the error is inside the band
    arm = TwoLinkArm(friction="none")
    big = RBFCompensator(2, dead_zone=10.0)  # band larger than any error of this run
    loop = ClosedLoop({"plant": arm, "ref": arm_reference([0.5, 0.4], [1.0, 1.3]),
                       "pd": PDController(2), "rbf": big},
                      {"pd.x": "plant.x", "pd.v": "plant.x", "pd.x_ref": "ref.x",
                       "pd.tau_c": "rbf.tau_c", "rbf.x": "plant.x", "rbf.v": "plant.x",
                       "rbf.x_ref": "ref.x", "plant.u": "pd.u"})
    tr = simulate(loop, (0.0, 0.2), 1e-3, record_every=50, progress=False)
    assert torch.equal(tr["rbf.W"][-1], tr["rbf.W"][0])
    assert torch.equal(tr["rbf.V"][-1], tr["rbf.V"][0])


def test_velocity_free_law_uses_psi():
    arm = TwoLinkArm()
    eps, d = 0.003, 0.5
    rbf = RBFCompensator(2, velocity_free=True, inertia=arm.inertia, eps=eps, K1=10.0,
                         K2=25.0, d=d)
    meas = RBFCompensator(2)
    st = rbf.initial_state(2, DT, "cpu")
    inp = _inputs(B=2, e_obs=torch.zeros(2, 2, dtype=DT))
    # with x1 = x1_hat, psi = x2_hat - x2d: the same law as 8.30 fed x2_hat
    dv, dm = rbf.derivatives(T0, st, inp), meas.derivatives(T0, st, inp)
    torch.testing.assert_close(dv["W"], dm["W"])
    e_obs = torch.tensor([[1e-3, -2e-3], [3e-3, 1e-3]], dtype=DT)
    inp2 = _inputs(B=2, e_obs=e_obs)
    A = torch.zeros(4, 4, dtype=DT)
    A[:2, :2], A[:2, 2:], A[2:, :2] = -10 * torch.eye(2), torch.eye(2), -25 * torch.eye(2)
    P21 = solve_lyapunov(A, torch.eye(4, dtype=DT))[2:, :2]
    s = rbf.tracking_error(inp2)
    Minv = torch.linalg.inv(arm.inertia(inp2["x"][:, :2]))
    psi = s[:, 2:] + 2 * d * eps / (1 - d) * (Minv @ (e_obs @ P21.T).unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(rbf.learning_signal(inp2, s), psi)
    with pytest.raises(ValueError, match="velocity_free"):
        RBFCompensator(2, velocity_free=True)
    with pytest.raises(ValueError, match="eps"):
        RBFCompensator(2, velocity_free=True, inertia=arm.inertia, eps=0.0)
    with pytest.raises(ValueError, match="d"):
        RBFCompensator(2, velocity_free=True, inertia=arm.inertia, eps=0.003, d=1.0)


def test_rbf_bad_input():
    with pytest.raises(ValueError, match="N"):
        RBFCompensator(2, N=0)
    with pytest.raises(ValueError, match="centres"):
        RBFCompensator(2, N=10, centres=torch.zeros(10, 3))
    with pytest.raises(ValueError, match="W0"):
        RBFCompensator(2, W0=torch.zeros(3, 10))
    with pytest.raises(ValueError, match="Kw"):
        RBFCompensator(2, Kw=0.0)
    with pytest.raises(ValueError, match="dead_zone"):
        RBFCompensator(2, dead_zone=-1.0)
    with pytest.raises(ValueError, match="width"):
        RBFCompensator(2, width=0.0)
    with pytest.raises(ValueError, match="rbf_input"):
        RBFCompensator(2, rbf_input="q")
    with pytest.raises(ValueError, match="x_ref|signal"):
        PDController(2).outputs(T0, {}, Signals({"x": torch.zeros(1, 4), "v": torch.zeros(
            1, 4), "x_ref": torch.zeros(1, 3), "tau_c": torch.zeros(1, 2)}))
    sel = SampleSelect([True, False])
    out = sel.outputs(T0, {}, Signals({"a": torch.ones(2, 3), "b": torch.zeros(())}))
    torch.testing.assert_close(out["value"], torch.tensor([[1.0] * 3, [0.0] * 3]))


# ---------------------------------------------------------------------------- 8.5.3 loop
def test_loop_step_check_rejects_unstable_step():
    # linearised loop poles reach ~ -3100 1/s: RK4 unstable at dt = 1e-3, stable at 5e-4
    loop = pd_observer_rbf_loop(["pd_rbf_hgo"])
    factor, fastest = arm_step_factor(loop, 5e-4, "rk4")
    assert factor <= 1.0 and -4000 < fastest < -2000
    with pytest.raises(StiffStepError, match="dt = 0.001"):
        arm_step_factor(loop, 1e-3, "rk4")


def test_pd_rbf_observer_short_run():
    # 0.4 s of the 8.5.3 batch (errors over [0.2, 0.4] s, measured: pd 0.069, pd_rbf
    # 0.0336, pd_rbf_hgo 0.0334 rad RMS): compensation already halves the error and the
    # observer variant tracks like the measured one; computed torque is exact
    loop = pd_observer_rbf_loop(PD_VARIANTS)
    tr = simulate(loop, (0.0, 0.4), 5e-4, batch=4, record_every=20, progress=False)
    e = (tr["plant.x"] - tr["ref.x"])[..., :2]
    sel = tr.t >= 0.2
    rms = e[sel].pow(2).sum(-1).mean(0).sqrt()  # (B,)
    pd, rbf, hgo, ct = (float(v) for v in rms)
    assert ct < 1e-9
    assert rbf < 0.6 * pd
    assert abs(hgo / rbf - 1) < 0.05
    assert math.isfinite(float(tr["rbf.W"].abs().max()))


# ---------------------------------------------------------------------------- experiments
@pytest.mark.slow
def test_robot_pd_observer_rbf_experiment(tmp_path):
    from torchdnn.runner import run_experiment

    res, _ = run_experiment("robot-pd-observer-rbf", out=tmp_path, progress=False,
                            overrides={"ablations": True})
    m = res.metrics
    assert res.status == "ok"
    # measured at the defaults (printed W term, l = 0, K1 = K2 = 10, P21 from the
    # printed P): PD 0.328 rad RMS, PD + RBF 0.0330 (-90 %), with the observer 0.0322
    # (ratio 0.974), computed torque 5e-14
    assert m["rbf_error_reduction"] > 0.8
    assert abs(m["hgo_to_measured_error_ratio"] - 1) < 0.1
    assert m["computed_torque_rms_error"] < 1e-9
    assert m["pd_rbf_hgo_velocity_estimation_rms"] < 0.01
    assert m["eps_bound_book_865"] == pytest.approx(0.0558309561787, abs=2e-6)
    # effect of each printed term / choice (PD + RBF RMS error with and without)
    for name in ("w_printed", "w_derived", "v_robustness", "dead_zone_remark87", "p21_book",
                 "viscous_book"):
        assert m[f"effect_{name}_status_with"] == m[f"effect_{name}_status_without"] == 1.0
    ratio = {name: m[f"effect_{name}_pd_rbf_with"] / m[f"effect_{name}_pd_rbf_without"]
             for name in ("w_printed", "w_derived", "p21_book", "viscous_book")}
    # the Taylor term of the W law and the book's viscous reading change PD + RBF by a
    # few % (measured 0.0330 vs 0.0305 without the printed term), the printed P21 by
    # < 1e-3 (its term carries x1 - x1_hat = O(eps^2))
    assert abs(ratio["w_printed"] - 1) < 0.2 and abs(ratio["w_derived"] - 1) < 0.2
    assert abs(ratio["viscous_book"] - 1) < 0.1
    assert abs(m["effect_p21_book_pd_rbf_hgo_with"] / m["effect_p21_book_pd_rbf_hgo_without"]
               - 1) < 1e-3
    # the V-law robustness term is positive feedback on V: with l = 1, Lambda3 = I the
    # compensation is lost (measured 0.178 vs 0.033 rad)
    assert m["effect_v_robustness_pd_rbf_with"] > 3 * m["effect_v_robustness_pd_rbf_without"]
    # Remark 8.7's band from the a priori residual bound (measured 1.32) is wider than the
    # errors: learning mostly stops and PD + RBF loses most of its gain over PD
    assert m["effect_dead_zone_remark87_band_with"] > 1.0
    assert m["effect_dead_zone_remark87_pd_rbf_with"] > 2 * m[
        "effect_dead_zone_remark87_pd_rbf_without"]


@pytest.mark.slow
def test_robot_identification_experiment(tmp_path):
    from torchdnn.runner import run_experiment

    res, _ = run_experiment("robot-identification", out=tmp_path, progress=False)
    m = res.metrics
    # measured: dead zone 1.71, sliding mode 0.0136 (RMS over t >= 2 s, rad and rad/s)
    assert m["sliding_mode_rms_error"] < 0.05
    assert m["sliding_mode_rms_error"] < 0.1 * m["dead_zone_rms_error"]
    assert m["tap_mismatch"] < 1e-9


@pytest.mark.slow
def test_highgain_observer_experiment(tmp_path):
    from torchdnn.runner import run_experiment

    res, _ = run_experiment("highgain-observer", out=tmp_path, progress=False)
    m = res.metrics
    # measured: velocity ratios 1.92, 1.77; position ratios 3.99, 3.91
    for a, b in (("0.012", "0.006"), ("0.006", "0.003")):
        assert 1.6 < m[f"velocity_error_ratio_{a}_to_{b}"] < 2.3
        assert 3.0 < m[f"position_error_ratio_{a}_to_{b}"] < 5.0


# ---------------------------------------------------------------------------- 8.5.2
def test_inertia_map_gives_theta_unit_input_gain():
    # theta = q' + Lambda_s q and tau = M(q) v: theta' = (theta' at tau = 0) + v exactly,
    # the input term of the book's network theta_hat' = A theta_hat + W sigma + tau
    arm = TwoLinkArm()
    g = torch.Generator().manual_seed(3)
    x = torch.randn(5, 4, generator=g, dtype=DT)
    v = 10 * torch.randn(5, 2, generator=g, dtype=DT)
    t = torch.tensor(0.3, dtype=DT)
    tau = InertiaMap(arm).outputs(t, {}, Signals({"x": x, "v": v}))["out"]
    torch.testing.assert_close(tau, (arm.inertia(x[:, :2]) @ v.unsqueeze(-1)).squeeze(-1))
    back = InertiaMap(arm, inverse=True).outputs(t, {}, Signals({"x": x, "v": tau}))["out"]
    torch.testing.assert_close(back, v, rtol=1e-12, atol=1e-12)
    th = CompositeVariable(2, Lambda_s=5.0)
    drift = th.outputs(t, {}, Signals({"x": x, "dx": arm.equations(t, x, 0 * v)}))
    full = th.outputs(t, {}, Signals({"x": x, "dx": arm.equations(t, x, tau)}))
    torch.testing.assert_close(full["theta"], x[:, 2:] + 5.0 * x[:, :2])
    torch.testing.assert_close(full["dtheta"], drift["dtheta"] + v, rtol=1e-10, atol=1e-10)
    # Lambda_s = 0: the book's literal variable theta = q, theta' = q' (no torque in it)
    lit = CompositeVariable(2, Lambda_s=0.0).outputs(
        t, {}, Signals({"x": x, "dx": arm.equations(t, x, tau)}))
    torch.testing.assert_close(lit["dtheta"], x[:, 2:])
    with pytest.raises(ValueError, match="Lambda_s"):
        CompositeVariable(2, Lambda_s=-1.0)
    with pytest.raises(TypeError, match="plant"):
        InertiaMap(object())


def test_neuro_reference_derivatives_are_consistent():
    # the feedforward theta*' = q*'' + Lambda_s q*' of 6.9 needs the analytic q*', q*'':
    # compare with central differences (h = 1e-5 s: truncation ~ h^2 |q*^(4)| / 6 and
    # rounding ~ 1e-16 / h, both < 1e-5 here)
    ref = NeuroRobotReference([0.5, 1.5], smooth=0.05)
    h = 1e-5
    for tt in (0.2, 0.49, 0.52, 1.51):
        t = torch.tensor(tt, dtype=DT)
        out = ref.outputs(t, {}, Signals({}))
        xp = ref.outputs(t + h, {}, Signals({}))["x"]
        xm = ref.outputs(t - h, {}, Signals({}))["x"]
        torch.testing.assert_close(out["dx"], (xp - xm) / (2 * h), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(out["dx"][:, :2], out["x"][:, 2:])
    # square wave: -2 before the first switch, +2 between the first and the second, -2
    # after (10 smoothing time constants from a switch: off by 4 sigmoid(-10) = 2e-4)
    for tt, level in ((0.0, -2.0), (1.0, 2.0), (2.0, -2.0)):
        x = ref.outputs(torch.tensor(tt, dtype=DT), {}, Signals({}))["x"]
        assert float(x[0, 1]) == pytest.approx(level, abs=1e-3)
    with pytest.raises(ValueError, match="smooth"):
        NeuroRobotReference([1.0], smooth=0.0)


def test_neuro_exact_compensation_gives_linear_error_dynamics():
    # 6.11 / 6.12: after the switch the exact compensator cancels the identification
    # residual, so D = theta - theta* obeys D' = A D: D(t) = exp(A (t - t_on)) D(t_on)
    # (measured 6.9e-8 relative: RK4 on a linear mode at dt |A| = 0.009 plus the one step
    # whose last stage falls on the switch; bound 1e-6). The sliding / local-optimal
    # samples do not follow it (their u2 adds to A D): they must differ by > 5 %
    # (measured 109 % and 143 %). Without the inertia map (tau = v) the test fails.
    cfg = {**NEURO_DEFAULTS, "warmup_steps": 60, "end_steps": 360, "switch_steps": [200]}
    st = cfg["step_time"]
    loop = neuro_control_loop(cfg)
    tr = simulate(loop, (0.0, cfg["end_steps"] * st), cfg["dt"], batch=3, progress=False)
    assert tr.status == "ok"
    D = tr["theta.theta"] - tr["theta_ref.theta"]
    t_on = cfg["warmup_steps"] * st
    on = tr.t >= t_on - 1e-12
    i_on = int(on.nonzero()[0])
    decay = torch.exp(cfg["A"] * (tr.t[on] - tr.t[i_on])).unsqueeze(-1)
    for b, name in enumerate(NEURO_VARIANTS):
        dev = float((D[on][:, b] - decay * D[i_on, b]).norm(dim=-1).max() / D[i_on, b].norm())
        if name == "exact":
            assert dev < 1e-6
        else:
            assert dev > 0.05
    # 6.9: u1 = theta*' - A theta* - W sigma(theta_hat) makes the network follow the
    # reference model: theta_hat' = A (theta_hat - theta*) + theta*' (+ u2) for any W
    lin, dnn = loop.blocks["lin"], loop.blocks["dnn"]
    g = torch.Generator().manual_seed(1)
    x_hat = torch.randn(3, 2, generator=g, dtype=DT)
    W = 5 * torch.randn(3, 2, 2, generator=g, dtype=DT)
    r, dr = torch.randn(3, 2, generator=g, dtype=DT), torch.randn(3, 2, generator=g, dtype=DT)
    u1 = lin.outputs(T0, {}, Signals({"x_hat": x_hat, "W1": W, "x_ref": r,
                                      "dx_ref": dr}))["u1"]
    torch.testing.assert_close(dnn.vector_field(x_hat, u1, None, W),
                               -1.5 * (x_hat - r) + dr)


def test_neuro_loop_bad_input():
    with pytest.raises(ValueError, match="variable"):
        neuro_control_loop({"variable": "velocity"})
    with pytest.raises(ValueError, match="variants"):
        neuro_control_loop(variants=("exact", "pid"))
    with pytest.raises(ValueError, match="Lambda_s"):
        neuro_control_loop({"Lambda_s": 0.0})
    # the book's literal form stays reachable (network on theta = q, torque as input)
    loop = neuro_control_loop({"variable": "position"})
    assert "tau" not in loop.blocks and loop.blocks["theta"].Lambda_s == 0.0


@pytest.mark.slow
def test_robot_neuro_control_experiment(tmp_path):
    from torchdnn.runner import run_experiment

    res, _ = run_experiment("robot-neuro-control", out=tmp_path, progress=False)
    m = res.metrics
    assert res.status == "ok"
    # measured at the defaults (dt = 6e-3 s, errors over t >= 1.46 s): exact 0.287 rad,
    # sliding 0.0267, local optimal 0.0878. Step study (dt = 2e-3 / 4e-3 / 6e-3 / 8e-3):
    # exact 0.288 / 0.289 / 0.287 / 0.287, local optimal 0.0879 / 0.0879 / 0.0878 /
    # 0.0908, sliding (chattering amplitude ~ k P^-1 dt) 0.022 / 0.024 / 0.027 / 0.031:
    # bounds ~1.2-1.4x (exact, local optimal) and ~1.9x (sliding) the measured values.
    # Without learning (K_law ~ 0) local optimal gives 0.46 and sliding 0.14: both fail.
    assert m["exact_rms_error"] < 0.35
    assert m["local_optimal_rms_error"] < 0.12
    assert m["sliding_rms_error"] < 0.05
    # 6.12 holds along the whole run (measured 8.5e-8 relative)
    assert m["exact_decay_mismatch"] < 1e-6
    # chattering: the sgn compensator's torque has by far the largest total variation
    # (measured 41714 vs 900 local optimal and 379 exact N m)
    assert m["sliding_input_tv"] > 10 * m["local_optimal_input_tv"]
    assert m["sliding_input_tv"] > 10 * m["exact_input_tv"]
    # the differential Riccati started on its double root (Q = 0.5): 4.5 P^2 - 3 P + 0.5
    # = 0 -> P = 1/3 (book ~0.33) kept; with R = 1/30 the printed 2 R^-1 P = 20
    assert m["riccati_P"] == pytest.approx(1 / 3, rel=1e-9)
    assert m["local_optimal_feedback_gain"] == pytest.approx(20.0, rel=1e-9)
    # information beyond the book: only the exact compensator reads the true drift
    assert [m[f"{n}_uses_true_drift"] for n in NEURO_VARIANTS] == [1.0, 0.0, 0.0]
    assert all(m[f"{n}_uses_known_inertia"] == 1.0 for n in NEURO_VARIANTS)


# ------------------------------------------------------------ printed terms and readings
def test_printed_P_and_Q_solve_the_observer_lyapunov_equation():
    # the row-by-row reading of 8.5.3's P, Q solves 8.49 exactly for K1 = K2 = 10 and has
    # |Q| (largest real part of an eigenvalue, the book's norm) = 45 = a2 of 8.65
    from torchdnn.studies.robot.controllers import BOOK_865
    from torchdnn.studies.robot.rbf_compensator import book_observer_matrices

    P, Q, A = book_observer_matrices()
    torch.testing.assert_close(A.T @ P + P @ A, -Q, atol=0, rtol=0)
    assert float(torch.linalg.eigvals(Q).real.max()) == pytest.approx(BOOK_865["a2"])
    # not a Lyapunov matrix: the symmetric part is indefinite
    ev = torch.linalg.eigvalsh((P + P.T) / 2)
    assert float(ev.min()) < 0 < float(ev.max())
    # the compensator uses the symmetric part's coupling block: (-5 - 0.5) / 2 = -2.75
    arm = TwoLinkArm()
    rbf = RBFCompensator(2, velocity_free=True, inertia=arm.inertia, eps=0.003, P=P)
    torch.testing.assert_close(rbf.P21, -2.75 * torch.eye(2, dtype=DT))
    with pytest.raises(ValueError, match="P"):
        RBFCompensator(2, velocity_free=True, inertia=arm.inertia, eps=0.003, P=torch.eye(3))


def test_printed_taylor_and_robustness_terms():
    # W law 8.30: "printed" adds -Kw xi (D_sigma V z)^T, "derived" the opposite sign;
    # V law: + l Kv Lambda3 (V z) z^T; both vanish inside the dead zone
    inp = _inputs(B=2)
    base = RBFCompensator(2, Kw=7.0, Kv=3.0)
    st = {k: v + 0.1 * torch.randn_like(v) for k, v in base.initial_state(2, DT, "cpu").items()}
    s = base.tracking_error(inp)
    z = base.rbf_argument(inp, s)
    Vz = (st["V"] @ z.unsqueeze(-1)).squeeze(-1)
    Phi, D = base.basis(Vz)
    xi = s[:, 2:]
    DVz = (D @ Vz.unsqueeze(-1)).squeeze(-1)
    d0 = base.derivatives(T0, st, inp)
    for mode, sign in (("printed", 1.0), ("derived", -1.0)):
        d = RBFCompensator(2, Kw=7.0, Kv=3.0, w_taylor=mode).derivatives(T0, st, inp)
        torch.testing.assert_close(d["W"] - d0["W"], -7.0 * sign * xi.unsqueeze(-1)
                                   * DVz.unsqueeze(-2))
        torch.testing.assert_close(d["V"], d0["V"])
    # the derived sign cancels the W~ (Phi - D_sigma V z) cross term of the exact expansion
    d = RBFCompensator(2, Kw=7.0, Kv=3.0, w_taylor="derived").derivatives(T0, st, inp)
    Wt = torch.randn(2, 2, 10, dtype=DT)
    lhs = (Wt * d["W"]).sum((-2, -1)) / 7.0 + torch.einsum("bi,bij,bj->b", xi, Wt, Phi - DVz)
    torch.testing.assert_close(lhs, torch.zeros(2, dtype=DT), atol=1e-12, rtol=0)
    L3 = torch.diag(torch.tensor([0.5, 1.0, 2.0, 3.0], dtype=DT))
    d = RBFCompensator(2, Kw=7.0, Kv=3.0, l=0.2, Lambda3=L3).derivatives(T0, st, inp)
    torch.testing.assert_close(d["V"] - d0["V"], 0.2 * 3.0 * (Vz @ L3).unsqueeze(-1)
                               * z.unsqueeze(-2))
    frozen = RBFCompensator(2, l=0.2, w_taylor="printed", dead_zone=1e3)
    d = frozen.derivatives(T0, st, inp)
    assert float(d["W"].abs().max()) == 0.0 and float(d["V"].abs().max()) == 0.0
    with pytest.raises(ValueError, match="w_taylor"):
        RBFCompensator(2, w_taylor="book")
    with pytest.raises(ValueError, match="l:"):
        RBFCompensator(2, l=-1.0)
    with pytest.raises(ValueError, match="Lambda3"):
        RBFCompensator(2, Lambda3=-1.0)


def test_remark87_dead_zone_formula():
    from torchdnn.studies.robot.rbf_compensator import remark87_dead_zone

    mu = remark87_dead_zone(b=24.0, Kd=KD, a=0.5, eps=0.003, C_H=100.0, R1=2.0)
    assert mu == pytest.approx(math.sqrt(0.5 + 24.0**2 / (4 * 60.0) + 4 * 0.003**2 * 2.0
                                         * 100.0), rel=1e-12)
    # measured velocity, no constant part: the band where |x~2| Kd can lose to b
    assert remark87_dead_zone(b=24.0, Kd=60.0) == pytest.approx(24.0 / math.sqrt(240.0))
    with pytest.raises(ValueError, match="b"):
        remark87_dead_zone(b=-1.0, Kd=60.0)
    with pytest.raises(ValueError, match="Kd"):
        remark87_dead_zone(b=1.0, Kd=-60.0)
    with pytest.raises(ValueError, match="eps"):
        remark87_dead_zone(b=1.0, Kd=60.0, eps=-1.0)


KD = ((60.0, 0.0), (0.0, 80.0))


def test_arm_viscous_reading_and_assumed_entry():
    from torchdnn.plants.arm import KAPPA0, KAPPA0_LAST_ASSUMED, VISCOUS_BOOK

    assert KAPPA0[1][3] == KAPPA0_LAST_ASSUMED == 0.8
    a, b = TwoLinkArm(), TwoLinkArm(viscous=VISCOUS_BOOK)
    qd = torch.tensor([[0.7, -1.3]], dtype=DT)
    # only the viscous entries change: W2 differs by (v - 0.8) q'
    torch.testing.assert_close(b.friction(0.3, qd) - a.friction(0.3, qd),
                               (torch.tensor(VISCOUS_BOOK, dtype=DT) - 0.8) * qd)
    with pytest.raises(ValueError, match="viscous"):
        TwoLinkArm(viscous=(0.4,))


def test_scalar_riccati_root_and_r_reading():
    # R = 1/30 with Q = 0.5 (double root P = 1/3) gives the printed -2 R^-1 P = -20
    from torchdnn.linalg import solve_riccati
    from torchdnn.studies.robot import scalar_riccati_root

    I2 = torch.eye(2, dtype=DT)
    P = scalar_riccati_root(-1.5, 4.5, 0.49)
    torch.testing.assert_close(solve_riccati(-1.5 * I2, 4.5 * I2, 0.49 * I2), P * I2)
    assert scalar_riccati_root(-1.5, 4.5, 0.5) == pytest.approx(1 / 3, rel=1e-15)
    assert NEURO_DEFAULTS["gain"] / NEURO_DEFAULTS["R"] * (1 / 3) == pytest.approx(20.0)
    with pytest.raises(ValueError, match="Q = 0.6"):
        scalar_riccati_root(-1.5, 4.5, 0.6)
