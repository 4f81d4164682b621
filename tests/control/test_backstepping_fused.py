"""The fused order-2 backstepping step (torchdnn.control.backstepping_fused) against the
traced closed loop it replaces: the same trajectories up to round-off over the first
seconds (where the loop is not yet sensitive to round-off, see the experiment's
docstring), with the traced loop's default forward-mode partials as the reference."""

from __future__ import annotations

import pytest
import torch

from torchdnn.control import AdaptiveBackstepping, SineReference, backstepping_loop
from torchdnn.control.backstepping_fused import FusedStep, LagPlan, check_fusable
from torchdnn.plants.delay import GeExamplePlant, GeThirdOrderPlant
from torchdnn.sim import simulate

SIGNALS = ("plant.x", "ctrl.W1", "ctrl.W2", "ctrl.I", "ctrl.u", "ctrl.z", "ctrl.alpha",
           "ctrl.k", "ctrl.p", "sensor.dx", "ref.value", "plant.y")


def _loop(**kw):
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, compensate=[True, False, True],
                                use_nn=[True, True, False], partials="jvp", **kw)
    return plant, backstepping_loop(plant, ctrl, SineReference([0.5, 0.5], [1.0, 0.5],
                                                               order=2))


def _run(plant, loop, t_end: float, compile):
    return simulate(loop, (0.0, t_end), 1e-3, batch=3, record_every=10, compile=compile,
                    initial_history=plant.history_function("plant"),
                    on_divergence="freeze", progress=False)


def _assert_same(a, b, rtol: float) -> None:
    """Every recorded signal equal to ``rtol`` relative to its largest magnitude (a
    signal crossing zero has no elementwise relative error)."""
    torch.testing.assert_close(a.t, b.t, rtol=0, atol=0)
    for k in SIGNALS:
        x, y = a[k], b[k]
        assert x.shape == y.shape, k
        err = float((x - y).abs().max())
        assert err <= rtol * float(y.abs().max()) + 1e-300, (k, err)


def test_eager_fused_step_equals_the_traced_loop():
    plant, loop = _loop()
    ref = _run(plant, loop, 0.1, "trace")
    got = _run(plant, loop, 0.1, FusedStep("eager"))
    assert got.timings["fused"] == 1.0 and ref.timings.get("fused", 0.0) == 0.0
    _assert_same(got, ref, 1e-12)


def test_lag_plan_equals_the_history_reader_near_and_after_t0():
    """The gathered reads equal the buffer's own reader, in the cells after t0 (linear)
    and elsewhere (cubic), at the three delays of the loop."""
    from torchdnn.sim.history import HistoryBuffer

    plant, loop = _loop()
    x0 = loop.initial_state(3)
    hb = HistoryBuffer(loop.history_slots, x0, 0.0, 1e-3, loop.max_delay,
                       plant.history_function("plant"))
    hb.write(torch.randn(2002, 3, x0.shape[1], dtype=torch.float64))
    plan = LagPlan((1.0, 2.0, 3.0), 1e-3, hb.size, True, torch.float64)
    read = hb.reader(hb.data)
    for step in (998, 999, 1000, 1001, 1002, 1003, 1999, 2000, 2001):
        rows, w = plan.rows_weights(step, 1)
        got = (w[..., None, None] * hb.data[rows.reshape(-1)].reshape(
            *rows.shape, 3, 2)).sum(3)[0]
        for i, frac in enumerate((0.0, 0.5, 0.5, 1.0)):
            for j, tau in enumerate((1.0, 2.0, 3.0)):
                pos = step + frac - tau / 1e-3
                if not hb.count - hb.size + 4 <= pos <= hb.count:
                    continue  # outside the written part of the ring
                torch.testing.assert_close(got[i, j], read("plant.x", tau, step, frac),
                                           rtol=1e-14, atol=1e-15)


def test_not_fusable_loops_are_refused_and_traced():
    plant = GeThirdOrderPlant()
    ctrl = AdaptiveBackstepping(plant, per_dim=(3, 2, 2))
    loop = backstepping_loop(plant, ctrl, SineReference([0.5], [1.0], order=3))
    with pytest.raises(ValueError, match="order n = 2"):
        check_fusable(loop)
    with pytest.warns(RuntimeWarning, match="FusedStep"):
        tr = simulate(loop, (0.0, 0.02), 5e-3, batch=1, compile=FusedStep("eager"),
                      initial_history=plant.history_function("plant"), progress=False)
    assert tr.timings["fused"] == 0.0 and tr.timings["traced"] == 1.0


@pytest.mark.slow
def test_compiled_fused_step_equals_the_traced_loop_over_3_s(tmp_path, monkeypatch):
    """The ahead-of-time compiled step (a cold compilation into a fresh cache, ~1-2 min
    on 2 cores) against the traced loop over the first 3 s: 1e-9 relative."""
    monkeypatch.setenv("TORCHDNN_CACHE_DIR", str(tmp_path))
    plant, loop = _loop()
    ref = _run(plant, loop, 3.0, "trace")
    got = _run(plant, loop, 3.0, FusedStep())
    assert got.timings["fused"] == 1.0 and got.timings["aot_hit"] == 0.0
    _assert_same(got, ref, 1e-9)
