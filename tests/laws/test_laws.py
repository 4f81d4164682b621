"""Learning laws: Lyapunov decrease, dead-zone boundedness, sliding mode, LS, errors."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw, dead_zone_radius
from torchdnn.laws.least_squares import LeastSquaresLaw
from torchdnn.laws.multilayer import MultilayerLaw
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw
from torchdnn.linalg import RiccatiError, solve_lyapunov, solve_riccati
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.component import Component
from torchdnn.sim.signals import Constant, SumOfSines

F64 = torch.float64
W_STAR = torch.tensor([[1.0, -0.5], [0.3, 0.8]], dtype=F64)
A2 = -2.0 * torch.eye(2, dtype=F64)


def _excitation():
    return SumOfSines([[2.0, 1.0], [1.0, 2.0]], [[0.5, 1.3], [0.9, 2.1]])


def exact_riccati_loop(K1: float = 20.0, x_hat0=(1.5, 0.5)) -> ClosedLoop:
    """Plant = the same DNN with hidden weights W*; law with P from the Riccati equation
    of book 6.25: R = W* Lambda^-1 W*^T (Lambda = I), Q = L_sigma^2 I + Q0, L_sigma = 1
    (slope bound a b / 4 of 2/(1+exp(-2x)) - 0.5), Q0 = I."""
    plant = DNNIdentifier(2, 2, A=A2, W1=W_STAR, x_hat0=(0.5, -0.5))
    dnn = DNNIdentifier(2, 2, A=A2, x_hat0=x_hat0)
    P = solve_riccati(A2, W_STAR @ W_STAR.T, 2.0 * torch.eye(2, dtype=F64))
    law = RiccatiLaw(dnn, K1=K1, P=P, W_star={"W1": W_STAR})
    return ClosedLoop(
        {"plant": plant, "dnn": dnn, "law": law, "u": _excitation()},
        {"plant.u": "u.value", "dnn.u": "u.value", "law.u": "u.value", "dnn.W1": "law.W1",
         "law.x_hat": "dnn.x_hat", "law.x": "plant.x_hat"})


def test_riccati_exact_matching_error_to_zero_and_V_nonincreasing():
    loop = exact_riccati_loop()
    tr = simulate(loop, (0.0, 12.0), 0.02, record_every=1)
    V = tr["law.V"][:, 0]
    D = (tr["dnn.x_hat"] - tr["plant.x_hat"])[:, 0].norm(dim=-1)
    # theory: V' <= -D^T Q0 D; RK4 error with dt = 0.02 is far below 1e-8 per step
    assert float(torch.diff(V).max()) < 1e-8
    assert float(V[-1]) < 1e-3 * float(V[0])
    assert float(D[0]) == pytest.approx(math.sqrt(2.0))
    assert float(D[-25:].max()) < 0.02  # 1.4 % of D(0); it keeps decreasing


def test_riccati_batched_equals_single_runs():
    x0 = torch.tensor([[1.5, 0.5], [-1.0, 2.0], [0.0, 0.0]], dtype=F64)
    loop = exact_riccati_loop()
    batched = simulate(loop, (0.0, 2.0), 0.02, batch=3, overrides={"dnn.x_hat": x0})
    for b in range(3):
        single = simulate(loop, (0.0, 2.0), 0.02, overrides={"dnn.x_hat": x0[b]})
        torch.testing.assert_close(batched["law.W1"][:, b], single["law.W1"][:, 0],
                                   rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(batched["dnn.x_hat"][:, b], single["dnn.x_hat"][:, 0],
                                   rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------------ dead zone
XS = -math.log(3.0) / 2  # sigma(XS) = 0 for sigma = 2/(1+exp(-2x)) - 0.5


def test_dead_zone_keeps_weights_bounded_while_plain_law_drifts():
    """Scalar plant x' = -x + d, d = XS (bounded disturbance): the plant rests at XS where
    sigma = 0, so the identifier x_hat' = -x_hat + w sigma(x_hat) can only reach it with
    |w| -> inf: the plain law drifts (|w| ~ t^(1/3)). The dead zone freezes w once
    |P^(1/2) D| <= mu, i.e. |w| <= (|XS|/mu - 1) / sigma'(XS) (sigma'(XS) = 0.75)."""
    mu, d0 = 0.05, 0.05
    comps, wiring = {"plant": DNNIdentifier(1, 1, A=-1.0, x_hat0=(XS,)),
                     "d": Constant([XS])}, {"plant.u": "d.value"}
    for name, kw in (("plain", {}), ("ball", {"mu": mu}), ("switch", {"d0": d0})):
        dnn = DNNIdentifier(1, input_mode="none", A=-1.0)
        cls = RiccatiLaw if not kw else DeadZoneRiccatiLaw
        comps[f"dnn_{name}"], comps[f"law_{name}"] = dnn, cls(dnn, K1=200.0, P=1.0, **kw)
        wiring |= {f"dnn_{name}.W1": f"law_{name}.W1", f"law_{name}.x_hat": f"dnn_{name}.x_hat",
                   f"law_{name}.x": "plant.x_hat"}
    tr = simulate(ClosedLoop(comps, wiring), (0.0, 60.0), 0.05, record_every=20)
    w = {k: tr[f"law_{k}.W1"][:, 0, 0, 0].abs() for k in ("plain", "ball", "switch")}
    half = len(tr.t) // 2
    bound = (abs(XS) / mu - 1.0) / 0.75  # 13.31
    # plain law: still growing in the second half, beyond the dead-zone bound
    growth = float(w["plain"][-1] - w["plain"][half])
    assert growth > 2.0
    assert float(w["plain"][-1]) > 1.5 * bound
    # ball: bounded by the theory's value, creeping (s_t -> 0) far slower than the plain law
    assert float(w["ball"].max()) <= bound + 1e-6
    assert float(w["ball"][-1] - w["ball"][half]) < 0.25 * growth
    # switch: exactly frozen once inside
    assert float(w["switch"][-1] - w["switch"][half]) == 0.0
    s = tr["law_switch.s"][-1, 0]
    assert float(s) == 0.0


def test_dead_zone_radius_formula():
    P = torch.diag(torch.tensor([4.0, 1.0], dtype=F64))
    # P^-1/2 Q0 P^-1/2 = diag(1/4, 1): mu = sqrt(2 / 0.25)
    assert dead_zone_radius(P, 1.0, 2.0) == pytest.approx(math.sqrt(8.0), rel=1e-12)
    with pytest.raises(ValueError, match="eta_bar"):
        dead_zone_radius(P, 1.0, -1.0)


def test_dead_zone_gain_values():
    dnn = DNNIdentifier(2, input_mode="none", A=-1.0)
    law = DeadZoneRiccatiLaw(dnn, P=4.0, mu=1.0)
    D = torch.tensor([[0.25, 0.0], [1.0, 0.0]], dtype=F64)  # |P^1/2 D| = 0.5, 2
    assert law.gain(D)[:, 0, 0].tolist() == pytest.approx([0.0, 0.5])
    law2 = DeadZoneRiccatiLaw(dnn, P=4.0, d0=0.5)
    assert law2.gain(D)[:, 0, 0].tolist() == [0.0, 1.0]
    with pytest.raises(ValueError, match="mu, d0"):
        DeadZoneRiccatiLaw(dnn, P=4.0)


# ------------------------------------------------------------------------ sliding mode
def sliding_lorenz_loop(**kw) -> ClosedLoop:
    dnn = DNNIdentifier(3, 3, A=-8.0, x_hat0=(1.0, -5.0, 0.0))
    law = SlidingModeLaw(dnn, **({"P": 20.0, "tau": 0.01} | kw))
    return ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law},
                      {"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x"})


def _band(tr, t_from=1.0):
    D = (tr["dnn.x_hat"] - tr["plant.x"])[tr.t >= t_from]
    return float(D.abs().max()), float(D.pow(2).mean().sqrt())


def test_sliding_mode_lorenz_error_in_small_band():
    tr = simulate(sliding_lorenz_loop(), (0.0, 3.0), 2e-3, method="heun", record_every=5)
    worst, rms = _band(tr)
    assert worst < 0.2 and rms < 0.05
    W = tr["law.W1"][:, 0, 0, 0]
    assert float(W.max() - W.min()) > 20.0  # "fast weights" (book ch. 7)
    # the gain matters: with P = 0.5 I the derivative-estimate error is not dominated
    tr_weak = simulate(sliding_lorenz_loop(P=0.5), (0.0, 3.0), 2e-3, method="heun",
                       record_every=5)
    assert _band(tr_weak)[0] > 2 * worst


def test_sliding_mode_boundary_layer_and_V():
    tr = simulate(sliding_lorenz_loop(boundary_layer=0.05), (0.0, 2.0), 2e-3, method="heun",
                  record_every=5)
    worst, _ = _band(tr)
    assert worst < 0.2
    D = tr["dnn.x_hat"] - tr["plant.x"]
    torch.testing.assert_close(tr["law.V"], 0.5 * (D**2).sum(-1))


def test_sliding_mode_batched_equals_single_runs():
    x0 = torch.tensor([[1.0, -5.0, 0.0], [3.0, 2.0, 1.0]], dtype=F64)
    loop = sliding_lorenz_loop()
    kw = {"method": "heun", "record_every": 5}
    batched = simulate(loop, (0.0, 0.5), 2e-3, batch=2, overrides={"dnn.x_hat": x0}, **kw)
    for b in range(2):
        single = simulate(loop, (0.0, 0.5), 2e-3, overrides={"dnn.x_hat": x0[b]}, **kw)
        torch.testing.assert_close(batched["law.W1"][:, b], single["law.W1"][:, 0],
                                   rtol=1e-10, atol=1e-10)


def test_sliding_mode_algebraic_loop_reported():
    """A controller whose output reads W1 and drives the law's u is an algebraic loop."""

    class ReadsW1(Component):
        input_names = ("W1",)
        output_names = ("u",)

        def outputs(self, t, state, inputs):
            return {"u": inputs["W1"].sum(-1)}

    dnn = DNNIdentifier(3, 3, A=-8.0)
    law = SlidingModeLaw(dnn)
    with pytest.raises(ValueError, match="algebraic loop"):
        ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law, "ctrl": ReadsW1()},
                   {"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x",
                    "law.u": "ctrl.u", "ctrl.W1": "law.W1", "plant.u": "ctrl.u"})


def test_sliding_mode_float32():
    tr = simulate(sliding_lorenz_loop().to(torch.float32), (0.0, 1.5), 2e-3, method="heun",
                  record_every=5, dtype=torch.float32)
    assert tr["law.W1"].dtype == torch.float32
    assert tr.status == "ok" and _band(tr)[0] < 0.2


def test_riccati_float32_close_to_float64():
    loop = exact_riccati_loop()
    t64 = simulate(loop, (0.0, 2.0), 0.02)
    t32 = simulate(loop.to(torch.float32), (0.0, 2.0), 0.02, dtype=torch.float32)
    assert t32["law.W1"].dtype == torch.float32
    torch.testing.assert_close(t32["law.W1"].double(), t64["law.W1"], rtol=1e-4, atol=1e-4)


# ------------------------------------------------------------------------ multilayer
@pytest.mark.parametrize("series_parallel", [True, False])
def test_multilayer_law_V_decreases_exact_plant(series_parallel):
    """Plant = multilayer DNN with hidden weights (W1*, V1*); identifier starts from
    V1* + 0.2 and W1 = 0. V = D^T P D + |W~1|^2/K1 + |V~1|^2/L1 decreases up to the
    second-order residual nu of the derivation. Series-parallel: P solves the Lyapunov
    equation (A^T P + P A = -I) and only nu remains; parallel: P from the Riccati equation
    (R = W1* W1*^T, Q = 3 I bounds the W1* s~ term)."""
    V1s = torch.tensor([[1.0, 0.4], [-0.3, 0.8], [0.5, -0.6]], dtype=F64)
    W1s = torch.tensor([[1.0, -0.5, 0.4], [0.3, 0.8, -0.6]], dtype=F64)
    A3 = 1.5 * A2
    plant = MultilayerDNN(2, 2, k=3, A=A3, W1=W1s, V1=V1s, x_hat0=(0.5, -0.5))
    dnn = MultilayerDNN(2, 2, k=3, A=A3, V1=V1s + 0.2, x_hat0=(1.5, 0.5),
                        series_parallel=series_parallel)
    eye = torch.eye(2, dtype=F64)
    P = solve_lyapunov(A3, eye) if series_parallel else solve_riccati(A3, W1s @ W1s.T, 3 * eye)
    law = MultilayerLaw(dnn, K1=20.0, L1=5.0, P=P, W_star={"W1": W1s, "V1": V1s})
    wiring = {"plant.u": "u.value", "dnn.u": "u.value", "law.u": "u.value",
              "dnn.W1": "law.W1", "dnn.V1": "law.V1", "law.x_hat": "dnn.x_hat",
              "law.x": "plant.x_hat"}
    if series_parallel:
        wiring["dnn.x"] = "plant.x_hat"
    loop = ClosedLoop({"plant": plant, "dnn": dnn, "law": law, "u": _excitation()}, wiring)
    tr = simulate(loop, (0.0, 10.0), 0.02)
    V = tr["law.V"][:, 0]
    D = (tr["dnn.x_hat"] - tr["plant.x_hat"])[:, 0].norm(dim=-1)
    rise = float(torch.diff(V).clamp_min(0).sum())
    if series_parallel:
        assert rise < 1e-4 * float(V[0])  # measured ~1e-6 relative
        assert float(V[-1]) < 0.25 * float(V[0])
    else:
        assert rise < 0.02 * float(V[0])  # measured 0.8 %: the W1* s~ and nu terms
        assert float(V[-1]) < 0.3 * float(V[0])
    assert float(D[-25:].max()) < 0.1 * float(D[0])


def test_multilayer_law_is_gradient_of_VD():
    """The hidden-layer update equals -L1/2 * d(D^T P D)'/dV1-type backprop: compare
    with autograd of s = D^T P W1 sigma(V1 z) (the cross term the law cancels)."""
    torch.manual_seed(0)
    dnn = MultilayerDNN(2, input_mode="none", k=3, A=-1.0, W1=torch.randn(2, 3),
                        V1=torch.randn(3, 2))
    law = MultilayerLaw(dnn, K1=1.0, L1=1.0, P=torch.tensor([[2.0, 0.3], [0.3, 1.0]]))
    x_hat, x = torch.randn(4, 2, dtype=F64), torch.randn(4, 2, dtype=F64)
    st = law.initial_state(4, F64, torch.device("cpu"))
    V1 = st["V1"].clone().requires_grad_(True)
    W1 = st["W1"].clone().requires_grad_(True)
    PD = (x_hat - x) @ law.P
    s = (PD * (W1 @ dnn.sigma(V1 @ x_hat.unsqueeze(-1)))[..., 0]).sum()
    gW, gV = torch.autograd.grad(s, (W1, V1))
    d = law.derivatives(torch.tensor(0.0), st, {"x_hat": x_hat, "x": x})
    torch.testing.assert_close(d["W1"], -gW)
    torch.testing.assert_close(d["V1"], -gV)


# ------------------------------------------------------------------------ least squares
class _Regression(Component):
    """phi(t) = 1 + 0.5 sin(2 t), y(t) = 2 phi + 0.3 cos(t) (not exactly representable)."""

    output_names = ("phi", "y")
    feedthrough = ()

    def outputs(self, t, state, inputs):
        B = 1
        phi = (1.0 + 0.5 * torch.sin(2 * t)).reshape(1, 1).expand(B, 1)
        y = 2.0 * phi + 0.3 * torch.cos(t)
        return {"phi": phi, "y": y}


def test_least_squares_matches_closed_form_scalar():
    eta, th0 = 2.0, 0.5
    law = LeastSquaresLaw(1, eta=eta, theta0=[th0])
    loop = ClosedLoop({"src": _Regression(), "ls": law},
                      {"ls.phi": "src.phi", "ls.y": "src.y"})
    tr = simulate(loop, (0.0, 5.0), 0.01)
    t = tr.t
    phi, y = tr["src.phi"][:, 0, 0], tr["src.y"][:, 0, 0]
    cum = lambda f: torch.cat([f.new_zeros(1), torch.cumsum(  # noqa: E731
        0.5 * (f[1:] + f[:-1]) * torch.diff(t), 0)])
    closed = (eta * th0 + cum(phi * y)) / (eta + cum(phi * phi))
    # trapezoid error O(dt^2) ~ 1e-5 on these smooth integrands
    torch.testing.assert_close(tr["ls.theta"][:, 0, 0], closed, rtol=0, atol=1e-4)
    torch.testing.assert_close(1.0 / tr["ls.Gamma"][:, 0, 0, 0], eta + cum(phi * phi),
                               rtol=0, atol=1e-4)


def test_least_squares_projection_and_lyapunov():
    """Two parameters, theta* = (1, 0): a noise-free fit; V non-increasing; projection
    keeps theta >= 0 when the data pull theta2 negative (theta* with -0.5)."""

    class Src(Component):
        output_names = ("phi", "y")
        feedthrough = ()

        def __init__(self, theta):
            super().__init__()
            self.theta = torch.tensor(theta, dtype=F64)

        def outputs(self, t, state, inputs):
            phi = torch.stack([torch.sin(t), torch.cos(3 * t)]).reshape(1, 2)
            return {"phi": phi, "y": phi @ self.theta.to(phi.dtype).reshape(2, 1)}

    law = LeastSquaresLaw(2, eta=0.01, theta0=[0.2, 0.2], theta_star=[1.0, 0.0])
    loop = ClosedLoop({"src": Src([1.0, 0.0]), "ls": law}, {"ls.phi": "src.phi", "ls.y": "src.y"})
    tr = simulate(loop, (0.0, 10.0), 0.01, record_every=5)
    V = tr["ls.V"][:, 0]
    assert float(torch.diff(V).max()) < 1e-9
    torch.testing.assert_close(tr["ls.theta"][-1, 0], torch.tensor([1.0, 0.0], dtype=F64),
                               atol=2e-2, rtol=0)
    law2 = LeastSquaresLaw(2, eta=0.1, theta0=[0.2, 0.2])
    loop2 = ClosedLoop({"src": Src([1.0, -0.5]), "ls": law2},
                       {"ls.phi": "src.phi", "ls.y": "src.y"})
    tr2 = simulate(loop2, (0.0, 10.0), 0.01, record_every=5)
    # the projection acts on the derivative: one step may overshoot by ~ dt |Gamma0 phi e|
    # = 0.01 * 10 * 0.7
    assert float(tr2["ls.theta"][..., 1].min()) > -0.1
    assert float(tr2["ls.theta_plus"][..., 1].min()) == 0.0
    assert float(tr2["ls.theta"][-1, 0, 0]) == pytest.approx(1.0, abs=0.1)


# ------------------------------------------------------------------------ misconfiguration
def test_misconfiguration_errors_name_the_parameter():
    with pytest.raises(ValueError, match="A: must be Hurwitz"):
        DNNIdentifier(2, input_mode="none", A=[[0.5, 0.0], [0.0, -1.0]])
    with pytest.raises(ValueError, match="A: must be Hurwitz"):
        MultilayerDNN(2, input_mode="none", A=1.0)
    with pytest.raises(ValueError, match="W1"):
        DNNIdentifier(2, input_mode="none", W1=torch.zeros(3, 2))
    with pytest.raises(ValueError, match="V1"):
        MultilayerDNN(2, input_mode="none", k=3, V1=torch.zeros(2, 2))
    dnn = DNNIdentifier(2, input_mode="none", A=-1.0)
    with pytest.raises(RiccatiError):  # R too large: no positive solution
        RiccatiLaw(dnn, R=100.0, Q=100.0)
    with pytest.raises(ValueError, match="K1"):
        RiccatiLaw(dnn, K1=-1.0, P=1.0)
    with pytest.raises(ValueError, match="K1"):
        DeadZoneRiccatiLaw(dnn, K1=0.0, P=1.0, d0=0.1)
    with pytest.raises(ValueError, match="mu"):
        DeadZoneRiccatiLaw(dnn, P=1.0, mu=-0.1)
    with pytest.raises(ValueError, match="P"):
        SlidingModeLaw(dnn, P=-20.0)
    with pytest.raises(ValueError, match="tau"):
        SlidingModeLaw(dnn, tau=0.0)
    with pytest.raises(ValueError, match="boundary_layer"):
        SlidingModeLaw(dnn, boundary_layer=-1.0)
    ml = MultilayerDNN(2, input_mode="none", A=-1.0)
    with pytest.raises(ValueError, match="L1"):
        MultilayerLaw(ml, L1=-2.0, P=1.0)
    with pytest.raises(ValueError, match="W_star"):
        MultilayerLaw(ml, P=1.0, W_star={"V1": torch.zeros(3, 3)})
    with pytest.raises(ValueError, match="eta"):
        LeastSquaresLaw(2, eta=-1.0)
    with pytest.raises(ValueError, match="theta0"):
        LeastSquaresLaw(2, theta0=[-1.0, 0.0])


def test_sliding_mode_needs_fixed_step_history():
    with pytest.raises(ValueError, match="fixed-step"):
        simulate(sliding_lorenz_loop(), (0.0, 0.1), 1e-3, method="dopri5")
