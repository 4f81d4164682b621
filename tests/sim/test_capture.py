"""Every registered experiment's loop captures whole with ``torch.compile(step,
fullgraph=True, backend="eager")`` (dynamo, no code generation), so the compiled
stepping path carries on the day TorchScript tracing goes (:mod:`torchdnn.sim.tracing`).

Each experiment is started as it is registered (its defaults, with small overrides
where its setup before the first simulation would be long); the simulator's driver
hand-off (:func:`torchdnn.sim.simulate.drive`, called by every ``simulate`` after its
checks) is replaced by a catcher that keeps the first run's loop, initial state and
settings and stops the experiment, so no simulation runs. One RK4 step of that loop,
a pure function of ``(time, step index, x[, history])``, is then captured with
``fullgraph=True`` and compared with the eager step. Loops that cannot be captured are
listed in :data:`NOT_CAPTURED` with the reason (a strict xfail: the list stays true).
"""

from __future__ import annotations

import importlib
import tempfile
import warnings
from pathlib import Path

import pytest
import torch
from torch._dynamo.exc import TorchDynamoException

from torchdnn.runner import load_all
from torchdnn.runner.base import RunContext
from torchdnn.sim.clock import GridClock
from torchdnn.sim.history import HistoryBuffer
from torchdnn.sim.probe import probe_signals
from torchdnn.sim.steppers import Stepper, rk_step
from torchdnn.sim.tracing import TraceFallbackWarning, trace_stepper

# the module (``torchdnn.sim.simulate`` is also the function's name in ``torchdnn.sim``)
sim_entry = importlib.import_module("torchdnn.sim.simulate")

#: Loops that do not capture whole, and why (each a strict xfail: the list stays true).
NOT_CAPTURED: dict[str, str] = {
    **dict.fromkeys(
        ("column-openloop", "column-identification", "column-control"),
        "the column's bubble point (book 10.6, torchdnn.plants.distillation) checks its "
        "inputs' feasibility and iterates a batched Newton solve until a data-dependent "
        "convergence test holds: Python branches on tensors, graph breaks (these runs use "
        "scipy's stiff solvers, which need no capture)"),
}

#: Config overrides that keep an experiment's setup before its first simulation short.
CHEAP: dict[str, dict] = {}

#: Captured in the default suite (one of each kind: plain, history reads, per-sample
#: parameters); the others are slow (dynamo takes 2-20 s per loop, ~3 min in all).
QUICK = {"lorenz-identification", "delay-openloop", "ricalde-tracking"}


class _Caught(Exception):
    """Stops an experiment at its first simulation, carrying what it would simulate."""

    def __init__(self, run, x, spec, initial_history):
        super().__init__("caught")
        self.run, self.x, self.spec, self.initial_history = run, x, spec, initial_history


def _catch(run, x, spec, initial_history):
    raise _Caught(run, x, spec, initial_history)


def first_run(name: str, monkeypatch) -> _Caught:
    exp = load_all()[name]
    cfg = {**exp.defaults, **CHEAP.get(name, {})}
    monkeypatch.setattr(sim_entry, "drive", _catch)
    with tempfile.TemporaryDirectory() as out:
        ctx = RunContext(Path(out), progress=False)
        with pytest.raises(_Caught) as caught:
            exp.fn(cfg, ctx)
    return caught.value


def _cases():
    for name in sorted(load_all()):
        marks = [] if name in QUICK else [pytest.mark.slow]
        if name in NOT_CAPTURED:
            marks.append(pytest.mark.xfail(reason=NOT_CAPTURED[name], strict=True,
                                           raises=TorchDynamoException))
        yield pytest.param(name, marks=marks, id=name)


def assert_step_captures(loop, x, clock: GridClock, initial_history=None,
                         interpolation: str = "cubic") -> None:
    """One RK4 step of ``loop`` from ``x`` at grid point 0, as a pure function of
    ``(time, step index, x[, history])``, captured by dynamo with ``fullgraph=True``
    (a graph break raises), equals the eager step."""
    reader, hdata = None, None
    if loop.history_slots:
        buf = HistoryBuffer(loop.history_slots, x, clock.t0, clock.dt, loop.max_delay,
                            initial_history, interpolation)
        reader, hdata = buf.reader, buf.data
    read = None if reader is None else reader(hdata)
    with torch.no_grad():
        t0 = torch.tensor(clock.t0, dtype=x.dtype)
        probe_signals(loop, t0, x, None if read is None else lambda n, tau: read(n, tau, 0, 0.0))
        want = rk_step(loop, "rk4", clock, clock.t0, 0, x, read)

        def step(t, index, x, *h):
            return rk_step(loop, "rk4", clock, t, index, x, reader(h[0]) if h else None)

        torch._dynamo.reset()
        compiled = torch.compile(step, fullgraph=True, backend="eager")
        have = compiled(t0, torch.tensor(0), x, *(() if hdata is None else (hdata,)))
    # the same operations, run from dynamo's graph: equal to rounding
    torch.testing.assert_close(have, want, rtol=1e-12,
                               atol=1e-12 * float(want.abs().max() + 1))


@pytest.mark.parametrize("name", _cases())
def test_experiment_loop_captures_whole(name, monkeypatch):
    got = first_run(name, monkeypatch)
    spec = got.spec
    # an RK4 step of the run's dt, or of 1 ms for a stiff or adaptive run (the column's
    # record spacing of 50 s is far beyond an explicit step's stability)
    dt = spec.dt if spec.kind == "fixed" else min(spec.dt, 1e-3)
    assert_step_captures(got.run.loop, got.x, GridClock(spec.t0, dt), got.initial_history,
                         spec.interpolation)


#: Fixed-step first runs that TorchScript cannot trace (they step eagerly), and why.
NOT_TRACED: dict[str, str] = {}


@pytest.mark.parametrize("name", [n for n in sorted(load_all()) if n not in NOT_CAPTURED])
def test_experiment_loop_traces(name, monkeypatch):
    """The default stepping: the first run's step traces (no TraceFallbackWarning), or
    the loop is listed in NOT_TRACED; stiff and adaptive runs are not traced."""
    got = first_run(name, monkeypatch)
    spec, loop, x = got.spec, got.run.loop, got.x
    if spec.kind != "fixed" or spec.compile is False:
        pytest.skip(f"{spec.kind} run, compile={spec.compile}: not traced")
    buf = None
    if loop.history_slots:
        buf = HistoryBuffer(loop.history_slots, x, spec.t0, spec.dt, loop.max_delay,
                            got.initial_history, spec.interpolation)
    eager = Stepper(loop, spec.method, GridClock(spec.t0, spec.dt), buf and buf.reader,
                    buf is not None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kind = trace_stepper(eager, buf and buf.data, x, {}).kind
    fallbacks = [str(w.message) for w in caught if w.category is TraceFallbackWarning]
    if name in NOT_TRACED:
        assert kind == "eager" and fallbacks, f"{name} traces now: remove it from NOT_TRACED"
    else:
        assert kind == "traced" and not fallbacks, fallbacks


def _qp_compensator_loop():
    """tracking-compensators' ``local-optimal-constrained`` variant (not its first run)."""
    from torchdnn.control.reference import circle_reference
    from torchdnn.plants import Lorenz
    from torchdnn.studies.tracking.experiments import controller_kwargs
    from torchdnn.studies.tracking.loops import neuro_tracking_loop

    cfg = load_all()["tracking-compensators"].defaults
    loop = neuro_tracking_loop(Lorenz(x0=cfg["x0"]), circle_reference(3, held=(cfg["x3_ref"],)),
                               x_hat0=cfg["x_hat0"], **controller_kwargs(cfg),
                               compensator="local-optimal",
                               u_bounds=(-cfg["u_max"], cfg["u_max"]))
    return loop.to(torch.float64), cfg


def test_qp_compensator_traces():
    """The input-constrained QP is a fixed sequence of operations (box: one Dykstra
    sweep; R = r I: no iteration), so its step traces."""
    loop, cfg = _qp_compensator_loop()
    x = loop.initial_state(1)
    buf = HistoryBuffer(loop.history_slots, x, 0.0, cfg["dt"], loop.max_delay, None, "cubic")
    eager = Stepper(loop, cfg["method"], GridClock(0.0, cfg["dt"]), buf.reader, True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        kind = trace_stepper(eager, buf.data, x, {}).kind
    assert kind == "traced", [str(w.message) for w in caught]


@pytest.mark.slow
def test_qp_compensator_captures():
    loop, cfg = _qp_compensator_loop()
    assert_step_captures(loop, loop.initial_state(1), GridClock(0.0, cfg["dt"]))
