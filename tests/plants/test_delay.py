"""Strict-feedback plants with unknown delays (Ge eq. 1) through the history buffer."""

import math

import numpy as np
import pytest
import torch

from torchdnn.plants.delay import (
    GeExamplePlant,
    StrictFeedbackDelayPlant,
    delay_loop,
    method_of_steps,
)
from torchdnn.sim import ClosedLoop, SimulationDiverged, simulate

DT = torch.float64


def _run(plant, t_end, dt, batch=1, record=0.1):
    loop = delay_loop(plant)
    return simulate(loop, (0.0, t_end), dt, batch=batch, record_every=int(round(record / dt)),
                    progress=False, initial_history=plant.history_function("plant"))


@pytest.fixture(scope="module")
def ge_reference():
    p = GeExamplePlant()
    ref = method_of_steps(p, 3.0)
    t = np.linspace(0.0, 3.0, 31)
    return t, np.stack([ref(s) for s in t])


def test_matches_method_of_steps_to_1e_6(ge_reference):
    t, R = ge_reference
    tr = _run(GeExamplePlant(), 3.0, 5e-3)
    np.testing.assert_allclose(tr.t.numpy(), t, atol=1e-12)
    err = np.abs(tr["plant.x"][:, 0].numpy() - R).max()
    assert err < 1e-6, err
    assert np.abs(R).max() > 2.0  # x1 grows to about 2.4: a non-trivial solution


def test_observed_convergence_order_is_three(ge_reference):
    # rk4 + cubic history interpolation, linear in the two cells after the kink at t0:
    # measured errors 1.05e-6, 1.32e-7, 1.66e-8 at dt = 0.05, 0.025, 0.0125 (order 2.99)
    _, R = ge_reference
    errs = [np.abs(_run(GeExamplePlant(), 3.0, dt)["plant.x"][:, 0].numpy() - R).max()
            for dt in (0.05, 0.025)]
    order = math.log2(errs[0] / errs[1])
    assert 2.8 < order < 3.2, (errs, order)


def test_general_third_order_plant_with_three_delays():
    p = StrictFeedbackDelayPlant(
        g=[lambda xb: 1.0 + 0.0 * xb[..., 0], lambda xb: 2.0 + torch.sin(xb[..., 0]),
           lambda xb: 1.0 + xb[..., 2] ** 2],
        f=[lambda xb: -xb[..., 0], lambda xb: -xb[..., 1] * xb[..., 0],
           lambda xb: -2.0 * xb[..., 2]],
        h=[lambda xd: 0.3 * xd[..., 0], lambda xd: 0.2 * torch.tanh(xd[..., 1]),
           lambda xd: 0.1 * xd[..., 0] * xd[..., 2]],
        tau=(0.5, 0.7, 1.0), tau_max=1.2,
        history=lambda s: torch.stack([1.0 + s, torch.cos(s), 0.5 * torch.ones_like(s)]))
    assert p.n == 3 and p.x0.tolist() == [1.0, 1.0, 0.5]
    ref = method_of_steps(p, 2.0)
    tr = _run(p, 2.0, 5e-3)
    R = np.stack([ref(s) for s in tr.t.numpy()])
    assert np.abs(tr["plant.x"][:, 0].numpy() - R).max() < 1e-5
    # the non-constant history is used: a constant-history run differs
    pc = StrictFeedbackDelayPlant(p.g_fns, p.f_fns, p.h_fns, p.tau, tau_max=1.2, x0=p.x0)
    trc = _run(pc, 2.0, 5e-3)
    assert float((trc["plant.x"] - tr["plant.x"]).abs().max()) > 1e-3


def test_invalid_delays_rejected():
    g = [lambda xb: 1.0 + 0.0 * xb[..., 0]] * 2
    with pytest.raises(ValueError, match=r"tau\[1\] = 0.0: delays must be finite and > 0"):
        StrictFeedbackDelayPlant(g, g, g, tau=(1.0, 0.0))
    with pytest.raises(ValueError, match=r"tau\[0\] = -1.0"):
        StrictFeedbackDelayPlant(g, g, g, tau=(-1.0, 1.0))
    with pytest.raises(ValueError, match="longer than the history buffer tau_max = 2.0"):
        StrictFeedbackDelayPlant(g, g, g, tau=(1.0, 2.5), tau_max=2.0)
    with pytest.raises(ValueError, match="longer than the history buffer"):
        GeExamplePlant(tau2=3.5)
    with pytest.raises(ValueError, match="expected 2 delays"):
        StrictFeedbackDelayPlant(g, g, g, tau=(1.0,))
    with pytest.raises(ValueError, match="tau_max"):
        GeExamplePlant(tau_max=0.0)
    # a step longer than the smallest delay is refused by the simulator
    with pytest.raises(ValueError, match="shorter than one step"):
        _run(GeExamplePlant(tau1=0.01, tau2=2.0), 1.0, 0.02)
    # the delayed input must be wired to the plant's own state
    with pytest.raises(ValueError, match="x_tau1"):
        ClosedLoop({"plant": GeExamplePlant()})
    with pytest.raises(NotImplementedError, match="vector_field"):
        GeExamplePlant().f(0.0, torch.zeros(2, dtype=DT))


def test_declared_delays():
    p = GeExamplePlant()
    loop = delay_loop(p)
    # one input per delay, so the simulator's chunks never outrun the smallest delay
    assert loop.max_delay == 2.0 and loop.min_delay == 1.0
    assert p.delays == {"x_tau1": 1.0, "x_tau2": 2.0}
    assert p.self_wiring("p") == {"p.x_tau1": "p.x", "p.x_tau2": "p.x"}


def test_long_record_interval_does_not_outrun_the_delay():
    # record_every * dt = 2.5 s > tau1 = 1 s: the result must not depend on it
    p = GeExamplePlant()
    runs = [simulate(delay_loop(p), (0.0, 2.5), 0.01, record_every=k, progress=False,
                     initial_history=p.history_function()).final for k in (10, 250)]
    torch.testing.assert_close(runs[0], runs[1], rtol=1e-13, atol=1e-13)


def test_batched_histories():
    hist = torch.tensor([[0.1, 0.1], [0.05, -0.1], [-0.2, 0.1]], dtype=DT)
    pb = GeExamplePlant(history=lambda s: hist)
    trb = _run(pb, 2.0, 0.01, batch=3)
    for b in range(3):
        p1 = GeExamplePlant(history=tuple(hist[b].tolist()))
        tr1 = _run(p1, 2.0, 0.01)
        torch.testing.assert_close(trb["plant.x"][:, b], tr1["plant.x"][:, 0],
                                   rtol=1e-12, atol=1e-12)
    assert float((trb["plant.x"][-1, 0] - trb["plant.x"][-1, 1]).abs().max()) > 1e-2


def test_finite_escape_reported_as_divergence_with_time():
    with pytest.raises(SimulationDiverged) as info:
        _run(GeExamplePlant(), 5.0, 0.01)
    err = info.value
    assert 4.0 < err.time < 4.3
    assert err.component == "plant" and err.variable == "x"
    assert err.trajectory.status == "diverged"
    assert float(err.trajectory.t[-1]) > 4.0
