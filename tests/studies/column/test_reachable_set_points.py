"""Attainable outputs of the distillation column (sharp split of comps. 1 and 5) and the
new pieces of the column control loop: input saturation, sign-informed W2(0), set-point
schedules and the per-window / feed-step metrics. Fast unit checks; the comparison with
simulated steady states is slow-marked."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.plants.distillation import DistillationColumn
from torchdnn.plants.sharp_split import (
    nearest_sharp_split,
    sharp_split_cut,
    sharp_split_outputs,
    sharp_split_residual,
)
from torchdnn.sim.component import Signals
from torchdnn.studies.column.control import (
    InputSum,
    column_identifier,
    equilibrium_identifier,
    step_gain_W2,
)
from torchdnn.studies.column.control_experiment import (
    BOOK_SET_POINTS,
    OPENLOOP_STEP_GAIN,
    column_set_points,
    step_recovery,
    window_errors,
)

Z = (0.15, 0.15, 0.13, 0.12, 0.45)
F64 = torch.float64


def test_sharp_split_curve_is_the_component_balance():
    d = torch.linspace(0.16, 0.54, 39, dtype=F64)
    y = sharp_split_outputs(Z, d)
    # D x11 = z1 F and B x155 = z5 F exactly (per unit feed), rounding only
    assert torch.allclose(d * y[:, 1], torch.full_like(d, 0.15), rtol=0, atol=1e-15)
    assert torch.allclose((1 - d) * y[:, 0], torch.full_like(d, 0.45), rtol=0, atol=1e-15)
    assert float(sharp_split_residual(Z, y).abs().max()) < 1e-14
    # outside [z1, 1 - z5] one product is pure
    y_lo, y_hi = sharp_split_outputs(Z, torch.tensor([0.1, 0.6], dtype=F64))
    assert float(y_lo[1]) == 1.0 and math.isclose(float(y_lo[0]), 0.45 / 0.9)
    assert float(y_hi[0]) == 1.0 and math.isclose(float(y_hi[1]), 0.15 / 0.6)
    with pytest.raises(ValueError, match="cut"):
        sharp_split_outputs(Z, 1.0)
    with pytest.raises(ValueError, match="z"):
        sharp_split_outputs((0.5, 0.5, 0.1, 0.0, 0.0), 0.5)


def test_book_set_points_cannot_all_be_attained():
    """The proof of the unreachability, by hand: sp1 (0.3, 0.8) and sp2 (0.3, 0.9) share
    x11, so both on the curve need z5 (1/0.8 - 1/0.9) = 0, i.e. z5 = 0, where x155 = 0.
    For the default z the residuals are 0.15/0.3 + 0.45/0.8 - 1 = 0.0625, 0 and
    0.15/0.2 + 0.45/0.8 - 1 = 0.3125."""
    sp = torch.tensor([[0.8, 0.3], [0.9, 0.3], [0.8, 0.2]], dtype=F64)  # (x155, x11)
    res = sharp_split_residual(Z, sp)
    assert torch.allclose(res, torch.tensor([0.0625, 0.0, 0.3125], dtype=F64), atol=1e-15)
    # any feed: sp1 and sp2 residuals differ by z5 (1/0.8 - 1/0.9) > 0 unless z5 = 0
    for z in [(0.2, 0.2, 0.1, 0.1, 0.4), (0.05, 0.1, 0.1, 0.1, 0.65), (0.3, 0.0, 0.0, 0.0, 0.7)]:
        r = sharp_split_residual(z, sp[:2])
        assert math.isclose(float(r[0] - r[1]), z[4] * (1 / 0.8 - 1 / 0.9), rel_tol=1e-12)


def test_nearest_sharp_split():
    sp = torch.tensor([[0.8, 0.3], [0.9, 0.3], [0.8, 0.2]], dtype=F64)
    y, d = nearest_sharp_split(Z, sp)
    # a point on the curve is its own nearest point (grid 5e-6 + parabolic step)
    assert float((y[1] - sp[1]).norm()) < 1e-9 and abs(float(d[1]) - 0.5) < 1e-9
    # independent check: brute force on a different, finer grid around the optimum
    for k in (0, 2):
        dd = torch.linspace(float(d[k]) - 0.01, float(d[k]) + 0.01, 200001, dtype=F64)
        dist = (sharp_split_outputs(Z, dd) - sp[k]).norm(dim=-1)
        assert float((y[k] - sp[k]).norm()) <= float(dist.min()) + 1e-12
        # first-order optimality: the error is normal to the curve's tangent
        tangent = torch.tensor([0.45 / (1 - d[k]) ** 2, -0.15 / d[k] ** 2], dtype=F64)
        assert abs(float((sp[k] - y[k]) @ tangent)) < 1e-6 * float(tangent.norm())
    # the book's first and third set points miss the curve by 0.038 and 0.129
    assert float((y[0] - sp[0]).norm()) == pytest.approx(0.0379, abs=1e-4)
    assert float((y[2] - sp[2]).norm()) == pytest.approx(0.1288, abs=1e-4)


def test_cut_is_the_plant_distillate_under_constant_molar_overflow():
    """sharp_split_cut uses D = R_V + V_f - R_L: the plant's D in any state (equimolar)."""
    col = DistillationColumn(enthalpy="equimolar", vapour_feed="same")
    u = torch.tensor([[4.0, 3.0], [6.0, 6.0]], dtype=F64)
    feed = torch.tensor([[4.0, 4.0], [6.0, 5.0]], dtype=F64)
    x = col.x0.to(F64).expand(2, -1)
    r = col.solve(torch.tensor(0.0), x, u, feed, col.z_nominal.expand(2, -1))
    assert torch.allclose(r["D"] / feed.sum(-1), sharp_split_cut(u, feed), atol=1e-12)


def test_input_saturation():
    sat = InputSum(u_min=(0.5, 0.5), u_max=(30.0, 30.0))
    u1 = torch.tensor([[-3.0, 10.0], [40.0, 0.7]], dtype=F64)
    us = torch.tensor([[1.0, 1.0], [0.0, -0.1]], dtype=F64)
    u = sat.outputs(torch.tensor(0.0), {}, Signals({"u1": u1, "u_star": us}))["u"]
    assert torch.equal(u, torch.tensor([[0.5, 11.0], [30.0, 0.6]], dtype=F64))
    free = InputSum().outputs(torch.tensor(0.0), {}, Signals({"u1": u1, "u_star": us}))["u"]
    assert torch.equal(free, u1 + us)  # the book's unlimited form
    with pytest.raises(ValueError, match="u_min"):
        InputSum(u_min=(2.0, 2.0), u_max=(1.0, 3.0))
    with pytest.raises(ValueError, match="u_max"):
        InputSum(u_max=(1.0,))


def test_step_gain_W2_signs_and_static_gain():
    y0 = torch.tensor([0.9, 0.3], dtype=F64)
    K = torch.tensor(OPENLOOP_STEP_GAIN, dtype=F64)
    W2 = step_gain_W2(K, y0, A=-2.8)
    assert torch.equal(torch.sign(W2), torch.sign(K))
    assert torch.equal(torch.sign(K), torch.tensor([[-1.0, 1.0], [1.0, -1.0]], dtype=F64))
    ident = column_identifier(y0)
    # -A^-1 W2 diag(phi(y0)) = K (the formula's static gain, slopes neglected)
    assert torch.allclose(W2 * ident.phi(y0).unsqueeze(0) / 2.8, K, atol=1e-14)
    # the identifier with W1(0) at equilibrium: y_hat' = 0 at (y0, u0)
    eq = equilibrium_identifier(y0, (6.0, 6.0), W2=W2)
    f = -2.8 * y0 + eq.W1.detach() @ eq.sigma(y0) + (W2 * eq.phi(y0).unsqueeze(0)) @ torch.tensor(
        [6.0, 6.0], dtype=F64)
    assert float(f.abs().max()) < 1e-13
    with pytest.raises(ValueError, match="K"):
        step_gain_W2(torch.ones(3), y0)
    with pytest.raises(ValueError, match="A"):
        step_gain_W2(K, y0, A=1.0)


def test_set_point_schedule():
    cfg = {"set_points": BOOK_SET_POINTS, "set_points_mode": "given"}
    assert column_set_points(cfg, Z) == [[0.8, 0.3], [0.9, 0.3], [0.8, 0.2]]  # (x155, x11)
    y = torch.tensor(column_set_points({**cfg, "set_points_mode": "reachable"}, Z), dtype=F64)
    assert float(sharp_split_residual(Z, y).abs().max()) < 1e-9
    with pytest.raises(ValueError, match="set_points_mode"):
        column_set_points({**cfg, "set_points_mode": "nearest"}, Z)
    with pytest.raises(ValueError, match="set_points"):
        column_set_points({**cfg, "set_points": [[0.3, 0.8]]}, Z)
    with pytest.raises(ValueError, match="set_points"):
        column_set_points({**cfg, "set_points": [[0.3, 1.2], [0.3, 0.9], [0.2, 0.8]]}, Z)


def test_window_errors_and_step_recovery():
    t = torch.arange(0.0, 10001.0, 50.0, dtype=F64)
    r = torch.tensor([0.9, 0.3], dtype=F64).expand(len(t), 2)
    y = r + torch.tensor([0.01, -0.02], dtype=F64)
    m = window_errors(t, y, r, torch.tensor([0.9, 0.3], dtype=F64), (1000.0, 2000.0))
    assert m["mean_abs_err_x155"] == pytest.approx(0.01, abs=1e-15)
    assert m["mean_abs_err_x11"] == pytest.approx(0.02, abs=1e-15)
    assert m["dist_to_reachable"] == pytest.approx(math.hypot(0.01, 0.02), abs=1e-15)
    assert m["mean_err_norm"] == pytest.approx(math.hypot(0.01, 0.02), abs=1e-15)
    assert window_errors(t, y, r, r[0], (20000.0, 30000.0)) == {}
    # first-order recovery a exp(-(t - ts) / tau) leaves the 0.005 band until
    # tau ln(a / band) = 1000 ln 4 = 1386 s: the last record outside is at 1350 s
    ts, tau = 5000.0, 1000.0
    dev = torch.where(t > ts, 0.02 * torch.exp(-(t - ts) / tau), torch.zeros_like(t))
    y = torch.stack([0.9 + dev, 0.3 + 0.001 * (t > ts).to(F64)], -1)
    s = step_recovery(t, y, ts, band=0.005)
    assert s["recovery_s_x155"] == 1350.0 and s["recovered_x155"] == 1.0
    assert s["max_dev_x155"] == pytest.approx(0.02 * math.exp(-0.05), rel=1e-12)
    assert s["recovery_s_x11"] == 0.0 and s["max_dev_x11"] == pytest.approx(0.001)
    # a deviation that stays: not recovered
    y2 = torch.stack([0.9 + 0.01 * (t > ts).to(F64), y[:, 1]], -1)
    s2 = step_recovery(t, y2, ts, band=0.005)
    assert s2["recovered_x155"] == 0.0 and math.isnan(s2["recovery_s_x155"])
    with pytest.raises(ValueError, match="band"):
        step_recovery(t, y, ts, band=0.0)


@pytest.mark.slow
@pytest.mark.parametrize("u", [(0.5, 0.5), (4.0, 3.2), (2.5, 0.5)])
def test_simulated_steady_state_lies_on_the_sharp_split(u):
    """Long open-loop runs (30 000 s from a uniform start, BDF, rtol 1e-7) at the lower
    input limit 0.5 mol/s and inside: the steady outputs are the sharp-split outputs of
    the cut D/F (measured deviation < 1e-7; leakage x_15,1 <= 4e-9). Tolerance 1e-6:
    the ODE tolerances (rtol 1e-7) and the slowest mode's remaining decay."""
    from torchdnn.sim import simulate
    from torchdnn.sim.signals import Constant
    from torchdnn.studies.column.run import column_loop

    feed = (4.0, 4.0)
    col = DistillationColumn(u_nominal=u, feed_nominal=feed, enthalpy="equimolar",
                             vapour_feed="same")
    loop = column_loop(col, {"u": Constant(list(u))}, {"plant.u": "u.value"},
                       feed=Constant(list(feed)), z=Constant(col.z_nominal))
    with pytest.warns(UserWarning, match="no effect"):  # torchdiffeq passes min_step
        tr = simulate(loop, (0.0, 30000.0), 5000.0, method="scipy_solver", rtol=1e-7,
                      atol=1e-11, progress=False, options={"solver": "BDF"})
    y = tr["plant.y"][:, 0]
    assert float((y[-1] - y[-2]).abs().max()) < 1e-7  # steady over the last 5000 s
    pred = sharp_split_outputs(Z, sharp_split_cut(torch.tensor(u), torch.tensor(feed)))
    assert torch.allclose(y[-1], pred, atol=1e-6)
    X = tr["plant.x"][-1, 0].reshape(15, 5)
    assert float(X[0, 4]) < 1e-12 and float(X[-1, 0]) < 1e-7  # the leakage


def test_reconstruction_block_is_complete_and_agrees_with_the_docs():
    # every choice not in the book is listed once, numbered P* (plant) / C* (controller),
    # and recorded in the experiments' config notes; the feed z of the docstring and of
    # P8 puts exactly the book's second set point on the attainable curve
    import torchdnn.plants.distillation as dist
    from torchdnn.studies.column.control import BOOK_ETA, CONTROLLER_RECONSTRUCTION
    from torchdnn.studies.column.run import reconstruction

    rec = reconstruction()
    keys = [k.split()[0] for k in rec]
    assert keys == [f"P{i}" for i in range(1, 12)] + [f"C{i}" for i in range(1, 10)]
    assert set(CONTROLLER_RECONSTRUCTION) <= set(rec)
    assert DistillationColumn().notes()["reconstruction"] == dist.RECONSTRUCTION
    assert "the three set points of\n  book section 10.4 are reachable" not in dist.__doc__
    assert "No feed makes more than\n  one of the three set points attainable" in dist.__doc__
    sp = torch.tensor([[0.8, 0.3], [0.9, 0.3], [0.8, 0.2]], dtype=F64)  # (x155, x11)
    on = sharp_split_residual(DistillationColumn().z_nominal, sp).abs() < 1e-12
    assert on.tolist() == [False, True, False]
    assert BOOK_ETA == 0.1 and "eta = 0.1" in rec["C6 controller R"]
