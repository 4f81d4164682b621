"""Identification and control of the distillation column (book 10.14-10.25): fast unit
checks of the components, slow reproduction runs of the experiments."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.linalg import solve_riccati
from torchdnn.sim.component import Signals
from torchdnn.studies.column.control import (
    ColumnLearningLaw,
    ColumnLocalOptimal,
    DecentralisedPI,
    column_identifier,
)


def test_identifier_A_reproduces_book_P():
    """A = -2.8 I with R = I, Q = 4 I in 10.19 gives P = 0.84 I (book, to 2 digits)."""
    ident = column_identifier(torch.tensor([0.8, 0.3]))
    P = solve_riccati(ident.A, torch.eye(2, dtype=torch.float64),
                      4 * torch.eye(2, dtype=torch.float64))
    assert torch.allclose(P, 0.84 * torch.eye(2, dtype=torch.float64), atol=5e-3)
    assert torch.equal(ident.W2.detach(), torch.eye(2, dtype=torch.float64))


def test_learning_law_is_the_book_form():
    ident = column_identifier(torch.tensor([0.5, 0.5]))
    law = ColumnLearningLaw(ident, gain=(2.0, 3.0))
    y_hat = torch.tensor([[0.6, 0.2]], dtype=torch.float64)
    y = torch.tensor([[0.5, 0.4]], dtype=torch.float64)
    u = torch.tensor([[4.0, 3.5]], dtype=torch.float64)
    st = law.initial_state(1, torch.float64, torch.device("cpu"))
    d = law.derivatives(torch.tensor(0.0), st, Signals({"x_hat": y_hat, "x": y, "u": u}))
    BD = torch.tensor([2.0, 3.0], dtype=torch.float64) * (y_hat - y)[0]
    sig = 2 / (1 + torch.exp(-2 * y_hat[0])) - 0.5
    assert torch.allclose(d["W1"][0], -torch.outer(BD, sig))
    assert torch.allclose(d["W2"][0], -torch.outer(BD, u[0]))
    with pytest.raises(ValueError, match="gain"):
        ColumnLearningLaw(ident, gain=-1.0)


def test_local_optimal_is_10_25():
    ident = column_identifier(torch.tensor([0.5, 0.5]))
    lo = ColumnLocalOptimal(ident, Rc=0.05, P_c=0.84)
    y_hat = torch.tensor([[0.7, 0.25]], dtype=torch.float64)
    W2 = torch.tensor([[[1.0, -0.5], [0.3, 2.0]]], dtype=torch.float64)
    y = torch.tensor([[0.75, 0.28]], dtype=torch.float64)
    r = torch.tensor([[0.8, 0.3]], dtype=torch.float64)
    out = lo.outputs(torch.tensor(0.0), {}, Signals({"x_hat": y_hat, "W2": W2, "y": y,
                                                      "y_ref": r}))["u_star"]
    phi = torch.diag(2 / (1 + torch.exp(-2 * y_hat[0])) - 0.5)
    # R = Rc / (1 + 1/eta), eta = 0.1 (10.24): R^-1 = 11 / 0.05
    ref = -(11 / 0.05) * phi.T @ W2[0].T @ (0.84 * (y - r)[0])
    assert torch.allclose(out[0], ref)
    sig = Signals({"x_hat": y_hat, "W2": W2, "y": y, "y_ref": r})
    plain = ColumnLocalOptimal(ident, Rc=0.05, P_c=0.84, eta=None)  # R = Rc
    assert torch.allclose(plain.outputs(torch.tensor(0.0), {}, sig)["u_star"][0], ref / 11)
    with pytest.raises(ValueError, match="eta"):
        ColumnLocalOptimal(ident, eta=0.0)


def test_pi_pairing_and_signs():
    pi = DecentralisedPI(u0=(4.0, 3.5), Kp=(10.0, 2.0), Ki=(0.0, 0.0))
    # top below its set point -> more reflux; bottom below its set point -> more boil-up
    y = torch.tensor([[0.7, 0.25]], dtype=torch.float64)   # (x155, x11)
    r = torch.tensor([[0.8, 0.3]], dtype=torch.float64)
    st = {"integral": torch.zeros(1, 2, dtype=torch.float64)}
    u = pi.outputs(torch.tensor(0.0), st, Signals({"y": y, "y_ref": r}))["u"][0]
    assert math.isclose(float(u[0]), 4.0 + 10.0 * 0.05)
    assert math.isclose(float(u[1]), 3.5 + 2.0 * 0.1)


@pytest.mark.slow
def test_column_identification_follows_outputs(tmp_path):
    from torchdnn.runner.base import run_experiment

    res, _ = run_experiment("column-identification", out=tmp_path, progress=False)
    assert res.status == "ok", res.message
    m = res.metrics
    # the identifier tracks both outputs through the three steps (mole fractions; measured
    # RMS 0.0041 / 0.0037, max 0.050 after the first 1000 s)
    assert m["rms_error_x155"] < 0.01 and m["rms_error_x11"] < 0.01
    assert m["max_error_after_10pct"] < 0.06
    assert m["fraction_sum_error"] < 1e-10 and m["bubble_residual_max"] < 1e-8
    assert m["inventory_balance_rel"] < 1e-3  # trapezoid over 50 s records


@pytest.mark.slow
def test_column_control_pi(tmp_path):
    """Documents what the PI baseline does (measured, see note_13): it holds the second
    set point (0.3, 0.9) to < 0.005; (0.3, 0.8) and (0.2, 0.8) need a worse separation
    than the column gives even at low internal flows, so both loops drive the flows down
    to the controller's limits (0.5 mol/s, back-calculation anti-windup) and the run
    completes the 40 000 s with those set points missed."""
    from torchdnn.runner.base import run_experiment

    res, _ = run_experiment("column-control", out=tmp_path, progress=False,
                            overrides={"methods": ["pi"]})
    m = res.metrics
    assert res.status == "ok", res.message
    assert m["pi_t_reached"] == 40000.0
    assert m["pi_sp2_mean_abs_err_x11"] < 0.01 and m["pi_sp2_mean_abs_err_x155"] < 0.01
    assert m["pi_fraction_sum_error"] < 3e-10 and m["pi_bubble_residual_max"] < 1e-8


def test_pi_limits_and_anti_windup():
    pi = DecentralisedPI(u0=(1.0, 1.0), Kp=(10.0, 10.0), Ki=(0.1, 0.1), u_min=(0.5, 0.5),
                         u_max=(30.0, 30.0))
    y = torch.tensor([[0.9, 0.5]], dtype=torch.float64)   # both above their set points
    r = torch.tensor([[0.8, 0.3]], dtype=torch.float64)
    st = {"integral": torch.zeros(1, 2, dtype=torch.float64)}
    sig = Signals({"y": y, "y_ref": r})
    u = pi.outputs(torch.tensor(0.0), st, sig)["u"][0]
    assert torch.equal(u, torch.tensor([0.5, 0.5], dtype=torch.float64))  # at the limit
    d = pi.derivatives(torch.tensor(0.0), st, sig)["integral"]
    raw = torch.tensor([1.0 + 10 * -0.2, 1.0 + 10 * -0.1], dtype=torch.float64)
    e = torch.tensor([-0.2, -0.1], dtype=torch.float64)
    # back-calculation: int' = e + (u - raw) / Kp = (u - u0 - Ki int) / Kp
    assert torch.allclose(d[0], e + (torch.tensor([0.5, 0.5], dtype=torch.float64) - raw) / 10)
    assert bool((d[0] > e).all())  # integration slowed at the limit
    with pytest.raises(ValueError, match="u_min"):
        DecentralisedPI(u_min=(2.0, 2.0), u_max=(1.0, 3.0))
