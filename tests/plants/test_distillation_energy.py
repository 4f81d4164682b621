"""The column's energy-balance variants (book 10.9 as printed, its exact form) with Table 1:
where each one becomes infeasible, and the one that runs (README, "Distillation column").
Nominal inputs R_L = 4, R_V = 3.5, L_f = V_f = 2 mol/s; "CMO state": the steady state of
the constant-molar-overflow column (``enthalpy="equimolar"``, the experiments' model)."""

from __future__ import annotations

import pytest
import torch

from torchdnn.plants.column_data import InfeasibleOperation
from torchdnn.plants.distillation import DistillationColumn
from torchdnn.sim import simulate
from torchdnn.sim.signals import Constant
from torchdnn.studies.column.run import column_loop

U, FEED = (4.0, 3.5), (2.0, 2.0)


def _run(enthalpy: str, vapour_feed: str, x0, t_end: float):
    col = DistillationColumn(u_nominal=U, feed_nominal=FEED, enthalpy=enthalpy,
                             vapour_feed=vapour_feed, x0=x0)
    loop = column_loop(col, {"u": Constant(list(U))}, {"plant.u": "u.value"},
                       feed=Constant(list(FEED)), z=Constant(col.z_nominal))
    tr = simulate(loop, (0.0, t_end), 100.0, method="scipy_solver", rtol=1e-6, atol=1e-10,
                  progress=False)
    return col, tr


def test_printed_energy_balance_is_infeasible_at_a_uniform_start():
    # algebra only (t = 0): with the vapour feed of the liquid's composition the printed
    # 10.9 already gives B < 0 at the uniform start; its exact form does not
    col = DistillationColumn(enthalpy="book", vapour_feed="same")
    x = col.x0[None]
    args = (col.u_nominal[None], col.feed_nominal[None], col.z_nominal[None])
    with pytest.raises(InfeasibleOperation, match="bottoms B") as err:
        col.solve(0.0, x, *args)
    assert err.value.balance == "B"
    exact = DistillationColumn(enthalpy="exact", vapour_feed="same")
    r = exact.solve(0.0, x, *args)
    assert float(r["D"][0]) > 0 and float(r["B"][0]) > 0  # measured 2.23, 3.33 mol/s


@pytest.mark.slow
def test_energy_balance_variants_and_the_one_that_runs():
    torch.set_num_threads(1)
    _, tr = _run("equimolar", "same", None, 20000.0)
    x_cmo = tr["plant.x"][-1, 0]
    # (enthalpy, vapour feed, start, failing balance, time window s); measured times:
    # 14.8, 0, 107.3, 0, 34.5, 39.0, 0
    cases = [("book", "equilibrium", None, "D", (10.0, 20.0)),
             ("book", "same", None, "B", (0.0, 0.0)),
             ("book", "same", x_cmo, "B", (90.0, 125.0)),
             ("book", "equilibrium", x_cmo, "D", (0.0, 0.0)),
             ("exact", "same", None, "D", (28.0, 42.0)),
             ("exact", "equilibrium", None, "D", (32.0, 46.0)),
             ("exact", "equilibrium", x_cmo, "B", (0.0, 0.0))]
    for enthalpy, vf, x0, balance, (lo, hi) in cases:
        with pytest.raises(InfeasibleOperation) as err:
            _run(enthalpy, vf, x0, 2000.0)
        assert err.value.balance == balance, (enthalpy, vf, x0 is None)
        assert lo <= err.value.time <= hi, (enthalpy, vf, x0 is None, err.value.time)
    # the nonideal-flow variant that runs: exact balance, vapour feed "same", CMO start
    col, tr = _run("exact", "same", x_cmo, 20000.0)
    y = col.measure(tr["plant.x"][:, 0])
    col2, tr2 = _run("exact", "same", tr["plant.x"][-1, 0], 4000.0)
    y2 = col2.measure(tr2["plant.x"][:, 0])
    # measured: x155 = 0.99961, x11 = 0.27282, then changes of 1.3e-7 / 3.9e-6 over 4000 s
    assert float((y2[-1] - y2[0]).abs().max()) < 2e-5
    assert y[-1, 1] == pytest.approx(0.2728, abs=2e-3)
    assert y[-1, 0] == pytest.approx(0.9996, abs=1e-3)
    # a larger cut than the CMO column's x11 = 0.400, x155 = 0.720 at the same inputs
    y_cmo = col.measure(x_cmo[None])[0]
    assert float(y_cmo[1]) == pytest.approx(0.400, abs=1e-3)
