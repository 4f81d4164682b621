"""Controllers of book ch. 6: linearisation, compensators, saturation, performance."""

import math

import pytest
import torch

from torchdnn.control.compensators import (
    DerivativeEstimateCompensator,
    ExactCompensator,
    LocalOptimalCompensator,
    PlantDrift,
    SlidingModeCompensator,
)
from torchdnn.control.differential_riccati import DifferentialRiccati
from torchdnn.control.linearization import (
    CompensatedInput,
    DirectLinearization,
    IllConditionedError,
    regularized_pinv,
)
from torchdnn.control.performance import PerformanceIndex
from torchdnn.control.qp import box_constraints
from torchdnn.control.reference import SetPointReference
from torchdnn.control.saturation import Saturation
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.linalg import riccati_residual
from torchdnn.plants import Lorenz
from torchdnn.plants.base import Plant
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.component import Signals

D64 = torch.float64


class Representable(Plant):
    """x' = A x + W* sigma(x) + u: exactly the identifier's structure."""

    n, m = 3, 3
    x0_default = (2.0, -1.0, 0.5)

    def __init__(self, dnn, W):
        super().__init__()
        self.dnn, self.W = dnn, W

    def equations(self, t, x, u):
        return x @ self.dnn.A.T + self.dnn.sigma(x) @ self.W.T + u


def _exact_loop(plant, dnn, set_point):
    comps = {"plant": plant, "ref": SetPointReference([0.0], [set_point]), "dnn": dnn,
             "lin": DirectLinearization(dnn), "drift": PlantDrift(plant),
             "comp": ExactCompensator(dnn), "ctl": CompensatedInput()}
    w = {"dnn.u": "ctl.u", "lin.x_hat": "dnn.x_hat", "lin.x_ref": "ref.x",
         "lin.dx_ref": "ref.dx", "drift.x": "plant.x", "comp.x": "plant.x",
         "comp.x_hat": "dnn.x_hat", "comp.dx": "drift.dx", "ctl.u1": "lin.u1",
         "ctl.u2": "comp.u2", "ctl.G_pinv": "lin.G_pinv", "plant.u": "ctl.u"}
    return ClosedLoop(comps, w)


@pytest.mark.parametrize("plant_kind", ["representable", "lorenz"])
def test_exact_compensation_gives_error_dynamics_A(plant_kind):
    # book 6.12: with exact compensation D*' = A D*, whatever the (fixed, wrong) weights
    dnn = DNNIdentifier(3, 3, A=-4.0, x_hat0=(0.0, 0.0, 0.0),
                        W1=0.3 * torch.ones(3, 3, dtype=D64))
    W_true = torch.tensor([[1.0, -2.0, 0.5], [0.0, 3.0, 1.0], [2.0, 0.0, -1.0]], dtype=D64)
    plant = Representable(dnn, W_true) if plant_kind == "representable" else Lorenz()
    x_star = torch.tensor([1.0, 2.0, 20.0], dtype=D64)
    tr = simulate(_exact_loop(plant, dnn, x_star), (0.0, 2.0), 1e-3, record_every=100)
    D = tr["plant.x"][:, 0] - x_star
    expected = D[0] * torch.exp(-4.0 * tr.t).unsqueeze(-1)
    assert float((D - expected).abs().max()) < 1e-6 * float(D[0].abs().max())
    assert float(D[-1].norm()) < 1e-3 * float(D[0].norm())


def test_local_optimal_unconstrained_equals_minus_Rinv_P_D():
    A = -8.0 * torch.eye(3, dtype=D64)
    Lam = torch.diag(torch.tensor([0.84, 0.74, 0.84], dtype=D64))
    comp = LocalOptimalCompensator(R=0.3, A=A, Lambda=Lam, Q=1.0)
    assert float(riccati_residual(comp.P, A, Lam, torch.eye(3, dtype=D64)).abs().max()) < 1e-10
    x = torch.randn(4, 3, dtype=D64)
    xr = torch.randn(4, 3, dtype=D64)
    u2 = comp.outputs(torch.tensor(0.0), {}, Signals({"x": x, "x_ref": xr, "P": comp.P}))["u2"]
    expected = -((x - xr) @ comp.P.T) / 0.3
    torch.testing.assert_close(u2, expected, rtol=1e-12, atol=1e-12)
    comp2 = LocalOptimalCompensator(R=0.3, P=comp.P, gain=2.0)  # book's printed 6.28
    u2b = comp2.outputs(torch.tensor(0.0), {}, Signals({"x": x, "x_ref": xr, "P": comp.P}))
    torch.testing.assert_close(u2b["u2"], 2 * expected)


def test_local_optimal_constrained_respects_box():
    P = torch.eye(3, dtype=D64)
    A0, B0 = box_constraints(-2.0, 2.0, 3)
    comp = LocalOptimalCompensator(R=0.1, P=P, A0=A0, B0=B0)
    x = torch.tensor([[5.0, -5.0, 0.01]], dtype=D64)
    u1 = torch.tensor([[1.5, 0.0, -1.0]], dtype=D64)
    out = comp.outputs(torch.tensor(0.0), {}, Signals({"x": x, "x_ref": torch.zeros(1, 3,
                                                       dtype=D64), "P": P, "u1": u1}))
    total = u1 + out["u2"]
    assert float(total.abs().max()) <= 2.0 + 1e-9
    # separable problem: the solution is the clipped unconstrained one
    expected = (u1 - x / 0.1).clamp(-2, 2) - u1
    torch.testing.assert_close(out["u2"], expected, atol=1e-7, rtol=0)


def test_saturation_is_respected_in_a_loop():
    sat = Saturation(-1.0, torch.tensor([1.0, 0.5, 2.0]))
    u = torch.tensor([[3.0, -3.0, 1.0], [0.2, 0.7, -5.0]], dtype=D64)
    out = sat.outputs(torch.tensor(0.0), {}, Signals({"u": u}))
    torch.testing.assert_close(out["u"], torch.tensor([[1.0, -1.0, 1.0], [0.2, 0.5, -1.0]],
                                                      dtype=D64))
    torch.testing.assert_close(out["active"], torch.tensor([2.0, 2.0], dtype=D64))


def test_singular_W2phi_is_reported_and_bounded():
    W2 = torch.tensor([[1.0, 2.0, 0.0], [2.0, 4.0, 0.0], [0.0, 0.0, 1.0]], dtype=D64)  # rank 2
    dnn = DNNIdentifier(3, 3, input_mode="phi", W2=W2, A=-1.0)
    x_hat = torch.tensor([[0.5, -0.3, 1.0]], dtype=D64)
    sig = {"x_hat": x_hat, "W1": dnn.W1.detach(), "W2": W2, "x_ref": torch.ones(1, 3, dtype=D64),
           "dx_ref": torch.zeros(1, 3, dtype=D64)}
    lin = DirectLinearization(dnn, reg=1e-3, on_ill="flag")
    out = lin.outputs(torch.tensor(0.0), {}, Signals(sig))
    assert float(out["ill"][0]) == 1.0 and float(out["cond"][0]) > 1e12
    G = lin.input_gain(x_hat, None, W2)
    smax = float(torch.linalg.svdvals(G).max())
    # regularised: |G^+| <= 1 / (2 reg s_max)
    assert float(out["u1"].norm()) <= float(out["v1"].norm()) / (2e-3 * smax) * (1 + 1e-9)
    with pytest.raises(IllConditionedError, match="ill-conditioned"):
        DirectLinearization(dnn, on_ill="raise").outputs(torch.tensor(0.0), {}, Signals(sig))
    with pytest.warns(RuntimeWarning):
        DirectLinearization(dnn, on_ill="warn").outputs(torch.tensor(0.0), {}, Signals(sig))
    # well-conditioned: pinv is the inverse
    Gi = torch.tensor([[[2.0, 1.0], [0.0, 1.0]]], dtype=D64)
    pinv, cond = regularized_pinv(Gi, 0.0)
    torch.testing.assert_close(pinv[0], torch.linalg.inv(Gi[0]))
    assert float(cond) == pytest.approx(float(torch.linalg.cond(Gi[0])))


def test_sliding_mode_compensator_gain_and_boundary_layer():
    A = -8.0 * torch.eye(2, dtype=D64)
    comp = SlidingModeCompensator(A, k=2.0)
    torch.testing.assert_close(comp.P, torch.eye(2, dtype=D64) / 16)
    s = Signals({"x": torch.tensor([[0.1, -3.0]], dtype=D64), "x_ref": torch.zeros(1, 2)})
    torch.testing.assert_close(comp.outputs(0, {}, s)["u2"],
                               torch.tensor([[-32.0, 32.0]], dtype=D64))
    bl = SlidingModeCompensator(A, k=2.0, boundary=0.2)
    torch.testing.assert_close(bl.outputs(0, {}, s)["u2"],
                               torch.tensor([[-16.0, 32.0]], dtype=D64))


def test_derivative_estimate_approximates_exact_compensation():
    # same loop as exact, compensator replaced by the tau-difference (6.18)
    dnn = DNNIdentifier(3, 3, A=-4.0, W1=0.3 * torch.ones(3, 3, dtype=D64))
    plant = Lorenz()
    x_star = [1.0, 2.0, 20.0]
    loop = _exact_loop(plant, dnn, x_star)
    comps = dict(loop.blocks.items())
    comps["est"] = DerivativeEstimateCompensator(-4.0 * torch.eye(3), tau=0.005)
    w = dict(loop.wiring) | {"est.x": "plant.x", "est.x_hat": "dnn.x_hat"}
    tr = simulate(ClosedLoop(comps, w), (0.0, 1.0), 1e-3, record_every=50)
    exact, est = tr["comp.d_hat"][:, 0], tr["est.d_hat"][:, 0]
    sel = tr.t > 0.1
    rel = float((exact - est)[sel].norm(dim=-1).max() / exact[sel].norm(dim=-1).max())
    assert rel < 0.05  # O(tau |x''| / 2) error


def test_differential_riccati_stays_at_algebraic_solution_and_J_indices():
    A = -8.0 * torch.eye(3, dtype=D64)
    dre = DifferentialRiccati(A, torch.tensor([0.84, 0.74, 0.84]), 1.0)
    perf = PerformanceIndex(3, 3, Qc=2.0, Rc=0.5)
    loop = ClosedLoop({"dre": dre, "perf": perf,
                       "ref": SetPointReference([0.0], [[1.0, 0.0, -1.0]]),
                       "x": SetPointReference([0.0], [[0.0, 0.0, 0.0]])},
                      {"perf.x": "x.x", "perf.x_ref": "ref.x", "perf.u": "ref.x"})
    tr = simulate(loop, (0.0, 1.0), 1e-2, record_every=10)
    torch.testing.assert_close(tr["dre.P"][-1, 0], dre.P0, atol=1e-9, rtol=0)
    # constant D = -(1, 0, -1), u = (1, 0, -1): J_D = 2 * 2 = 4, J_u = 0.5 * 2 = 1
    assert float(tr["perf.J_D"][-1, 0]) == pytest.approx(4.0, rel=1e-9)
    assert float(tr["perf.J_u"][-1, 0]) == pytest.approx(1.0, rel=1e-9)
    assert math.isfinite(float(tr["perf.J_D"][0, 0]))


def test_filtered_error_reference_chain():
    # x1' = x2 with input on x2: x2^r = x2* - c (x1 - x1*), dx2^r = x2*' - c (x2 - x2*)
    from torchdnn.control.reference import FilteredErrorReference

    ch = FilteredErrorReference([(0, 1)], c=3.0)
    x = torch.tensor([[1.5, 0.2]], dtype=D64)
    xr = torch.tensor([[1.0, -0.5]], dtype=D64)
    dxr = torch.tensor([[-0.5, 0.7]], dtype=D64)
    out = ch.outputs(torch.tensor(0.0), {}, Signals({"x": x, "x_ref": xr, "dx_ref": dxr}))
    torch.testing.assert_close(out["x"], torch.tensor([[1.0, -0.5 - 3.0 * 0.5]], dtype=D64))
    torch.testing.assert_close(out["dx"], torch.tensor([[-0.5, 0.7 - 3.0 * 0.7]], dtype=D64))


def test_plant_input_matrix():
    from torchdnn.plants import Chua, Duffing
    from torchdnn.studies.tracking.loops import plant_input_matrix

    torch.testing.assert_close(plant_input_matrix(Chua()), torch.diag(torch.tensor(
        [9.0, 1.0, 7.0], dtype=D64)))
    torch.testing.assert_close(plant_input_matrix(Duffing()), torch.tensor([[0.0], [1.0]],
                                                                           dtype=D64))
