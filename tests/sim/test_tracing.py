"""The traced stepping path (``simulate(compile="trace")``, the default): a TorchScript
trace of one step, made per run, that must give the eager numbers, see the time and the
history as inputs, see parameter changes between runs, and fall back to eager stepping
for any loop it cannot trace faithfully."""

from __future__ import annotations

import pytest
import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.plants import Duffing, Lorenz
from torchdnn.sim import ClosedLoop, Component, simulate
from torchdnn.sim.signals import Constant, Switch
from torchdnn.sim.tracing import TraceFallbackWarning
from torchdnn.studies.chaos.identification import (
    identification_defaults,
    identification_loop,
    lorenz_identification_loop,
)


def _same(a, b, tol=0.0):
    """Every floating signal of two trajectories equal (to ``tol`` relative)."""
    for k in a.signals:
        if a[k].is_floating_point():
            torch.testing.assert_close(a[k], b[k], rtol=tol, atol=tol * (1 + a[k].abs().max()))


def test_traced_rk4_run_is_the_eager_run():
    """Same aten operations in the same order: the numbers are bit-identical (the trace
    only removes the Python work between them)."""
    loop = lorenz_identification_loop()
    eager = simulate(loop, (0.0, 0.2), 1e-3, record_every=10, compile=False, batch=3)
    traced = simulate(loop, (0.0, 0.2), 1e-3, record_every=10, compile="trace", batch=3)
    assert traced.timings["traced"] == 1.0 and "traced" not in eager.timings
    assert traced.timings["traced_outputs"] == 1.0  # the recorded outputs too
    _same(eager, traced)


def test_traced_history_reads_match_the_eager_reads():
    """The sliding-mode law reads x(t - tau) at every Heun stage: the traced grid read
    (constant weights, the grid index as a traced input) gives the eager index-arithmetic
    read's values to rounding (1e-12: the cell offset is computed from ``frac - tau/dt``
    instead of ``(t - tau - t0)/dt``)."""
    cfg = identification_defaults([1.0, -5.0, 0.0])
    loop = identification_loop(Lorenz(), cfg)
    kw = dict(method="heun", record_every=5, progress=False)
    eager = simulate(loop, (0.0, 0.5), cfg["dt"], compile=False, **kw)
    traced = simulate(loop, (0.0, 0.5), cfg["dt"], compile="trace", **kw)
    assert traced.timings["traced"] == 1.0 and traced.timings["traced_outputs"] == 1.0
    _same(eager, traced, 1e-12)


def test_time_is_an_input_of_the_trace_not_a_constant():
    """A time switch inside the vector field flips at 0.05 s, after the trace was made at
    t = 0: the traced run must still switch (a frozen time would not)."""
    plant = Duffing()
    loop = ClosedLoop({"plant": plant, "high": Constant([5.0]), "sw": Switch(0.05)},
                      {"sw.after": "high.value", "plant.u": "sw.value"})
    eager = simulate(loop, (0.0, 0.1), 1e-3, record_every=10, compile=False)
    traced = simulate(loop, (0.0, 0.1), 1e-3, record_every=10, compile="trace")
    assert traced.timings["traced"] == 1.0
    _same(eager, traced)
    u = traced["sw.value"][:, 0, 0]
    assert float(u[0]) == 0.0 and float(u[-1]) == pytest.approx(5.0)


def test_parameters_changed_between_runs_are_seen():
    """An unwired weight is the module's parameter, baked into the trace as a constant;
    the trace is made per run, so a changed parameter changes the next run."""
    dnn = DNNIdentifier(3, 3, A=-1.0, x_hat0=(1.0, 0.0, 0.0))
    loop = ClosedLoop({"dnn": dnn}, {})
    first = simulate(loop, (0.0, 0.1), 1e-2, compile="trace")
    with torch.no_grad():
        dnn.W1.fill_(0.5)
    second = simulate(loop, (0.0, 0.1), 1e-2, compile="trace")
    reference = simulate(loop, (0.0, 0.1), 1e-2, compile=False)
    assert second.timings["traced"] == 1.0
    assert not torch.equal(first["dnn.x_hat"], second["dnn.x_hat"])
    _same(reference, second)
    assert all(p.requires_grad for p in dnn.parameters())  # restored after tracing


class _PythonBranch(Component):
    """``x' = -x`` before t = 1 s, ``x' = +x`` after, decided by a Python ``if`` on the
    time: a trace would freeze the branch taken at t = 0."""

    state_shapes = {"x": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        x = state["x"]
        return {"x": -x if float(t) < 1.0 else x}


def test_an_untraceable_loop_falls_back_to_eager_and_says_why():
    """A visible warning, once per run, naming the component, its line and the reason."""
    loop = ClosedLoop({"c": _PythonBranch()}, {})
    with pytest.warns(TraceFallbackWarning) as caught:
        tr = simulate(loop, (0.0, 2.0), 1e-2, record_every=10, compile="trace")
    assert tr.timings["traced"] == 0.0
    fallbacks = [w for w in caught if issubclass(w.category, TraceFallbackWarning)]
    assert len(fallbacks) == 1
    text = str(fallbacks[0].message)
    assert "component 'c'" in text and "test_tracing.py" in text and "float" in text
    # x(1) = e^-1, then it grows back: x(2) = 1 (to O(dt) = 0.005: the step ending at t = 1
    # already uses the new branch in its last stage); a frozen branch would give e^-2
    assert float(tr["c.x"][-1, 0, 0]) == pytest.approx(1.0, abs=0.005)


def test_traced_reads_off_the_grid_and_near_t0_match_the_eager_reads():
    """A delay of 4.5 steps read at RK4's half-step stages falls between grid points, and
    in the first two cells after t0 the eager read interpolates linearly (the cubic
    stencil would straddle the kink at t0): the traced run leaves those steps to eager
    stepping and matches to rounding (1e-12)."""
    cfg = {**identification_defaults([1.0, -5.0, 0.0]), "tau": 0.009}
    loop = identification_loop(Lorenz(), cfg)
    kw = dict(method="rk4", record_every=5, progress=False)
    eager = simulate(loop, (0.0, 0.1), cfg["dt"], compile=False, **kw)
    traced = simulate(loop, (0.0, 0.1), cfg["dt"], compile="trace", **kw)
    assert traced.timings["traced"] == 1.0
    _same(eager, traced, 1e-12)


def test_deprecation_as_error_does_not_change_the_stepping():
    """``-W error::DeprecationWarning`` (torch 2.13 deprecates torch.jit.trace): the
    simulator ignores that warning around its own trace call only, so the run is still
    traced and gives the eager numbers; the user's filter is left as it was."""
    import warnings

    loop = lorenz_identification_loop()
    eager = simulate(loop, (0.0, 0.05), 1e-3, record_every=10, compile=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        traced = simulate(loop, (0.0, 0.05), 1e-3, record_every=10, compile="trace")
        with pytest.raises(DeprecationWarning):
            warnings.warn("still an error outside the trace", DeprecationWarning, stacklevel=1)
    assert traced.timings["traced"] == 1.0
    _same(eager, traced)


def test_tracing_leaves_the_modules_as_they_were():
    """No side effect on the user's modules: every parameter's ``requires_grad`` is as
    before (True and False ones, after a traced and after a refused trace), and the
    history buffer the trace reads is not modified."""
    from torchdnn.sim.clock import GridClock
    from torchdnn.sim.history import HistoryBuffer
    from torchdnn.sim.steppers import Stepper
    from torchdnn.sim.tracing import trace_stepper

    cfg = {**identification_defaults([1.0, -5.0, 0.0]), "tau": 0.009}
    loop = identification_loop(Lorenz(), cfg)
    for name, flag in (("on", True), ("off", False)):  # unused by the dynamics
        loop.blocks["plant"].register_parameter(name, torch.nn.Parameter(
            torch.ones(1, dtype=torch.float64), requires_grad=flag))
    flags = [p.requires_grad for p in loop.parameters()]
    assert any(flags) and not all(flags)
    simulate(loop, (0.0, 0.02), cfg["dt"], method="rk4", compile="trace")
    assert [p.requires_grad for p in loop.parameters()] == flags
    x = loop.initial_state(2)
    buf = HistoryBuffer(loop.history_slots, x, 0.0, cfg["dt"], loop.max_delay)
    before = (buf.data.clone(), buf.count, dict(vars(buf)))
    eager = Stepper(loop, "rk4", GridClock(0.0, cfg["dt"]), buf.reader, True)
    timings = {}
    assert trace_stepper(eager, buf.data, x, timings).kind == "traced"
    assert torch.equal(buf.data, before[0]) and buf.count == before[1]
    assert vars(buf).keys() == before[2].keys()
    branch = ClosedLoop({"c": _PythonBranch()}, {})
    p = torch.nn.Parameter(torch.ones(1, dtype=torch.float64))
    branch.blocks["c"].register_parameter("w", p)
    with pytest.warns(TraceFallbackWarning):
        simulate(branch, (0.0, 0.1), 1e-2, compile="trace")
    assert p.requires_grad


def test_record_times_come_from_the_step_count():
    """Every record time is ``t0 + k dt`` for its integer step k (no accumulated sum)."""
    loop = ClosedLoop({"plant": Duffing()})
    t0, dt = 0.1, 1e-3
    tr = simulate(loop, (t0, t0 + 0.3), dt, record_every=7)
    steps = list(range(0, 300, 7)) + [300]
    assert tr.t.tolist() == [t0 + k * dt for k in steps]


def test_inference_mode_replay_is_the_no_grad_replay(monkeypatch):
    """The traced chunks replay under ``torch.inference_mode`` (the eager steps near t0
    of the history reads under ``no_grad``): the same operations, so bit-identical to
    the replay without it, and what the run returns is ordinary tensors."""
    import torchdnn.sim.fixed as fixed

    cfg = identification_defaults([1.0, -5.0, 0.0])
    loop = identification_loop(Lorenz(), cfg)
    kw = dict(method="heun", record_every=1, progress=False, compile="trace")
    fast = simulate(loop, (0.0, 0.1), cfg["dt"], **kw)
    assert fast.timings["inference_mode"] == 1.0
    monkeypatch.setattr(fixed, "replays_in_inference_mode", lambda *args: False)
    slow = simulate(loop, (0.0, 0.1), cfg["dt"], **kw)
    assert slow.timings["inference_mode"] == 0.0
    _same(slow, fast)
    assert not any(v.is_inference() for v in fast.signals.values())
    assert not fast.final.is_inference()


class _TwoRates(Component):
    """``x' = -(a x + b x)`` with two Python-number rates (trace constants)."""

    state_shapes = {"x": (1,)}

    def __init__(self, a: float, b: float):
        super().__init__()
        self.a, self.b = a, b

    def initial_state(self, batch, dtype, device):
        return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        x = state["x"]
        return {"x": -(x * self.a + x * self.b)}


@pytest.mark.parametrize("rel", [1e-9, 1e-16])
def test_trace_constants_close_in_float32_are_not_merged(rel):
    """TorchScript's optimised executor merges tensor constants that agree to about float32
    precision (0.3 and 0.3 (1 + 1e-9): the step then runs 2 a x, 1.6e-10 off the eager
    run over 100 steps, which the trace's 1e-12 check does not see): such a graph
    replays unoptimised and is the eager run to the last bit; one value rounded two
    ways (1e-16 apart) stays optimised, the merge being round-off."""
    from torchdnn.sim.tracing import Unoptimised, mergeable_constants

    loop = ClosedLoop({"p": _TwoRates(0.3, 0.3 * (1 + rel))}, {})
    eager = simulate(loop, (0.0, 1.0), 1e-2, compile=False, progress=False)
    traced = simulate(loop, (0.0, 1.0), 1e-2, compile="trace", progress=False)
    assert traced.timings["traced"] == 1.0
    _same(eager, traced)
    g = torch.jit.trace(lambda x: x * 0.3 + x * (0.3 * (1 + rel)),
                        (torch.ones(2, dtype=torch.float64),))
    assert bool(mergeable_constants(g.graph)) is (rel > 1e-14)
    assert isinstance(Unoptimised(g)(torch.ones(2, dtype=torch.float64)), torch.Tensor)
