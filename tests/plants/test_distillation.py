"""Fast checks of the distillation column (book ch. 10): thermodynamics against independent
references (scipy root finding, finite differences), the algebraic flow system, the
conservation laws and the error paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize
import torch

from torchdnn.plants import make_plant
from torchdnn.plants.column_data import T1, T2, VP2, BubblePointError, InfeasibleOperation
from torchdnn.plants.distillation import DistillationColumn
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.studies.column.monitor import ColumnMonitor, ComponentBalance


def _inputs(col, b=1, u=None, feed=None):
    u = col.u_nominal if u is None else torch.as_tensor(u, dtype=torch.float64)
    feed = col.feed_nominal if feed is None else torch.as_tensor(feed, dtype=torch.float64)
    return u.expand(b, 2), feed.expand(b, 2), col.z_nominal.expand(b, 5)


def _random_state(col, b, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, col.stages, 5, generator=g, dtype=torch.float64) + 0.05
    return (x / x.sum(-1, keepdim=True)).reshape(b, -1)


def test_registered_and_vapour_pressure_through_table_points():
    col = make_plant("distillation")
    assert isinstance(col, DistillationColumn)
    for j in range(5):  # ln VP = A + B / T passes through (T1, 14.7) and (T2, VP2), Table 1
        assert math.isclose(float(col.A_vp[j] + col.B_vp[j] / T1[j]), math.log(14.7),
                            rel_tol=1e-13)
        assert math.isclose(float(col.A_vp[j] + col.B_vp[j] / T2[j]), math.log(VP2[j]),
                            rel_tol=1e-13)
    assert float(col.P[0]) == 19.7 and math.isclose(float(col.P[-1]), 21.2)


def test_bubble_point_matches_scipy_brentq():
    col = DistillationColumn()
    x = _random_state(col, 3).reshape(3, col.stages, 5)
    T, w, resid = col.bubble_point(x, col.P)
    assert float(resid.abs().max()) < 1e-10
    A, B = col.A_vp.numpy(), col.B_vp.numpy()
    for s in range(3):
        for i in (0, 7, 14):
            xi, P = x[s, i].numpy(), float(col.P[i])
            ref = scipy.optimize.brentq(lambda T, xi=xi, P=P: (xi * np.exp(A + B / T)).sum() - P,
                                        300.0, 1500.0, xtol=1e-13, rtol=1e-15)
            # Newton stops at |relative residual| < 1e-11: T within ~1e-9 R of the root
            assert abs(float(T[s, i]) - ref) < 1e-8


def test_bubble_point_error_names_stage_time_and_sample():
    col = DistillationColumn(newton_max_iter=1)
    x = _random_state(col, 2).reshape(2, col.stages, 5)
    with pytest.raises(BubblePointError, match=r"stage \d+ of sample \d at t = 12.5 s") as err:
        col.bubble_point(x, col.P, t=12.5)
    assert err.value.time == 12.5


def test_bubble_point_error_for_negative_or_not_finite_fractions():
    """Negative fractions (sum_j x_j p_j <= 0) or a NaN name their stage and sample."""
    col = DistillationColumn()
    x = col.x0.expand(2, -1).clone().reshape(2, col.stages, 5)
    x[1, 2] = torch.tensor([-0.9, 0.1, 0.1, 0.1, -0.5], dtype=torch.float64)
    with pytest.raises(BubblePointError, match="stage 3 of sample 1 .*negative fractions"):
        col.bubble_point(x, col.P, t=1.0)
    x[1, 2] = col.z_nominal
    x[1, 4, 0] = float("nan")
    with pytest.raises(BubblePointError, match="stage 5 of sample 1 .*not finite"):
        col.bubble_point(x, col.P, t=1.0)


def test_fractions_conserved_and_holdup_balance_10_10_holds():
    """sum_j dx_ij/dt = 0 (normalised Raoult), and the flows solve 10.10: the holdup
    change CS dg/dt along dx (finite differences of M(x)) equals the stage's total flow
    balance L_{i-1} + V_{i+1} - L_i - V_i (+ feed)."""
    col = DistillationColumn()
    x = _random_state(col, 2, seed=3)
    u, feed, z = _inputs(col, 2)
    r = col.solve(0.0, x, u, feed, z, check=False)
    dx = r["dx"].reshape(2, col.stages, 5)
    assert float(dx.sum(-1).abs().max()) < 1e-15
    h = 1e-6
    M_plus = col.solve(0.0, x + h * r["dx"], u, feed, z, check=False)["M"]
    M_minus = col.solve(0.0, x - h * r["dx"], u, feed, z, check=False)["M"]
    dM = (M_plus - M_minus) / (2 * h)
    L, V = r["L"], r["V"]
    balance = L[:, :-2] + V[:, 2:] - L[:, 1:-1] - V[:, 1:-1]
    f = col.feed_stage - 1
    balance[:, f - 1] += feed.sum(-1)
    # central differences: rounding ~ |M| eps / h ~ 300 * 2e-16 / 1e-6 ~ 1e-7 mol/s
    # (truncation O(h^2) is smaller); the flows themselves are O(1) mol/s
    assert float((dM[:, 1:-1] - balance).abs().max()) < 1e-6


def test_exact_energy_balance_10_9_holds():
    """With ``enthalpy='exact'`` the flows satisfy the tray energy balance
    d(M h)/dt = L_{i-1} h_{i-1} + V_{i+1} H_{i+1} - L_i h_i - V_i H_i (+ feed), checked by
    central differences of M(x) h(x) along dx (h from the bubble-point temperature)."""
    col = DistillationColumn(enthalpy="exact")
    x = _random_state(col, 1, seed=5)
    u, feed, z = _inputs(col)

    def enthalpies(xx):
        r = col.solve(0.0, xx, u, feed, z, check=False)
        X = xx.reshape(1, col.stages, 5)
        h = r["T"] * (X * col.C3).sum(-1)
        H = (r["y_vap"] * (col.C1 + col.C2 * r["T"].unsqueeze(-1))).sum(-1)
        return r, h, H

    r, h, H = enthalpies(x)
    eps = 1e-6
    _, hp, _ = enthalpies(x + eps * r["dx"])
    _, hm, _ = enthalpies(x - eps * r["dx"])
    rp = col.solve(0.0, x + eps * r["dx"], u, feed, z, check=False)
    rm = col.solve(0.0, x - eps * r["dx"], u, feed, z, check=False)
    dMh = (rp["M"] * hp - rm["M"] * hm) / (2 * eps)
    L, V = r["L"], r["V"]
    flux = L[:, :-2] * h[:, :-2] + V[:, 2:] * H[:, 2:] - L[:, 1:-1] * h[:, 1:-1] \
        - V[:, 1:-1] * H[:, 1:-1]
    f = col.feed_stage - 1
    TF = r["T_feed"]
    hF = TF * (z * col.C3).sum(-1)
    HF = (r["y_feed"] * (col.C1 + col.C2 * TF.unsqueeze(-1))).sum(-1)
    flux[:, f - 1] += feed[:, 0] * hF + feed[:, 1] * HF
    scale = float((V[:, 1:-1] * H[:, 1:-1]).abs().max())  # ~1e5 Btu/s
    assert float((dMh[:, 1:-1] - flux).abs().max()) < 1e-7 * scale


@pytest.mark.parametrize("enthalpy, horizon", [("book", 10.0), ("equimolar", 100.0)])
def test_component_inventory_balance_integrated(enthalpy, horizon):
    """Each component's total holdup changes by feed in - D x_D - B x_B (integrated by the
    simulator as a state; relative 1e-6 of the throughput). From the uniform start the
    book energy balance stays feasible for ~15 s only (D < 0 after), so it runs 10 s."""
    col = DistillationColumn(enthalpy=enthalpy)
    mon = ColumnMonitor(col)
    loop = ClosedLoop({"plant": col, "mon": mon, "bal": ComponentBalance()},
                      {"mon.x": "plant.x", "bal.flow": "mon.product_flow"})
    tr = simulate(loop, (0.0, horizon), horizon / 2, method="scipy_solver", rtol=1e-10,
                  atol=1e-13, x0=torch.cat([col.x0, torch.zeros(5, dtype=torch.float64)])[None],
                  progress=False)
    inv = tr["mon.inventory"][:, 0]
    N = tr["bal.N"][:, 0]
    through = float(col.feed_nominal.sum() * horizon)
    err = (inv[-1] - inv[0] - N[-1]).abs().max()
    assert float(err) < 1e-6 * through
    assert float((inv[-1] - inv[0]).abs().max()) > 1e-3 * through  # the check is not vacuous
    xs = tr["plant.x"][:, 0].reshape(-1, col.stages, 5)
    assert float((xs.sum(-1) - 1).abs().max()) < 1e-10
    assert float(xs.min()) > -1e-10 and float(xs.max()) < 1 + 1e-10
    assert float(tr["mon.bubble_residual"].abs().max()) < 1e-8


def test_infeasible_operation_names_balance_and_time():
    col = DistillationColumn()
    x = col.x0[None]
    u, feed, z = _inputs(col, u=(12.0, 3.5))  # reflux far above the vapour: D < 0
    with pytest.raises(InfeasibleOperation, match=r"t = 7 s.*D = V_2 - R_L") as err:
        col.solve(torch.tensor(7.0, dtype=torch.float64), x, u, feed, z)
    assert err.value.balance == "D" and err.value.time == 7.0
    u, feed, z = _inputs(col, u=(1.0, 6.0))  # boil-up above the liquid: B < 0
    with pytest.raises(InfeasibleOperation, match="B = L_{n-1} - R_V"):
        col.solve(0.0, x, u, feed, z)
    with pytest.raises(InfeasibleOperation, match="R_L"):
        col.solve(0.0, x, *_inputs(col, u=(-1.0, 3.5))[:1], feed, z)


def test_parameter_errors():
    with pytest.raises(ValueError, match="feed_stage"):
        DistillationColumn(feed_stage=1)
    with pytest.raises(ValueError, match="z_nominal"):
        DistillationColumn(z_nominal=(0.5, 0.5, 0.5, 0.0, 0.0))
    with pytest.raises(ValueError, match="enthalpy"):
        DistillationColumn(enthalpy="ideal")
    with pytest.raises(ValueError, match="x0"):
        DistillationColumn(x0=torch.zeros(7))


def test_batched_equals_one_by_one():
    col = DistillationColumn()
    x = _random_state(col, 3, seed=2)
    u = torch.tensor([[4.0, 3.5], [4.5, 3.5], [4.0, 4.0]], dtype=torch.float64)
    feed, z = col.feed_nominal.expand(3, 2), col.z_nominal.expand(3, 5)
    full = col.solve(0.0, x, u, feed, z, check=False)["dx"]
    col2 = DistillationColumn()
    for s in range(3):
        one = col2.solve(0.0, x[s:s + 1], u[s:s + 1], feed[:1], z[:1], check=False)["dx"]
        assert torch.allclose(full[s:s + 1], one, rtol=1e-9, atol=1e-14)


def test_equimolar_energy_gives_constant_molar_overflow():
    """``enthalpy='equimolar'``: V_i = R_V below the feed, R_V + V_f from the feed up."""
    col = DistillationColumn(enthalpy="equimolar", vapour_feed="same")
    x = _random_state(col, 2, seed=7)
    u, feed, z = _inputs(col, 2)
    r = col.solve(0.0, x, u, feed, z, check=False)
    f = col.feed_stage - 1
    V = r["V"]
    assert torch.allclose(V[:, f + 1:], u[:, 1:].expand(2, col.stages - f - 1), atol=1e-12)
    assert torch.allclose(V[:, 1:f + 1], (u[:, 1:] + feed[:, 1:]).expand(2, f), atol=1e-12)
    assert torch.equal(r["y_feed"], z)


@pytest.mark.slow
def test_column_openloop_experiment(tmp_path):
    from torchdnn.runner.base import run_experiment

    res, _ = run_experiment("column-openloop", out=tmp_path, progress=False)
    m = res.metrics
    assert res.status == "ok", res.message
    # LSODA at rtol 1e-7 keeps sum_j x_ij = 1 to ~1e-10 (measured 1.07e-10; the tight
    # fast test at rtol 1e-10 gives < 1e-10): the integrator, not the model (sum dx = 0
    # to rounding)
    assert m["fraction_sum_error"] < 3e-10 and m["fraction_min"] > -1e-10
    assert m["bubble_residual_max"] < 1e-8
    # outputs settle within t_settle; an intermediate component (3) keeps accumulating
    # in the middle trays much more slowly (classic), so only the outputs are asserted
    assert m["steady_change_y_over_t_step"] < 1e-6
    assert m["steady_change_x_over_t_step"] < 1e-6
    # with z1 = z2 = 0.15 both light components leave entirely at the top, so x_1,1 and
    # x_1,2 tie (0.4 each, measured difference 5e-8); the heavy end is clear
    assert m["top_light_minus_max_other"] > -1e-6 and m["bottom_heavy_minus_max_other"] > 0.3
    assert m["RL_step_dx11"] > 0 and m["RV_step_dx155"] > 0
    assert m["book_energy_infeasible_at_s"] < 200.0


def test_holdups_set_after_a_solve_are_seen():
    """The per-batch-size constants of solve() follow M_D / M_B changed on the plant (to the
    bubble point's Newton tolerance: the first solve warm-starts the second, the fresh
    column starts cold)."""
    col = DistillationColumn()
    x = _random_state(col, 2, seed=3)
    u, feed, z = _inputs(col, 2)
    col.solve(0.0, x, u, feed, z, check=False)
    col.M_D, col.M_B = 300.0, 800.0
    got = col.solve(0.0, x, u, feed, z, check=False)["dx"]
    want = DistillationColumn(M_D=300.0, M_B=800.0).solve(0.0, x, u, feed, z, check=False)["dx"]
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-15), float((got - want).abs().max())
