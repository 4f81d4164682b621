"""The fast paths of the simulator compute what the general paths compute:
O(1) history reads, the matmul form of ``matvec``, one adaptive solve per run,
``compile="auto"`` and no_grad stepping that still returns ordinary tensors."""

from __future__ import annotations

import importlib
import math
import warnings

import pytest
import torch
import torchdiffeq

from torchdnn.linalg.matrices import matvec
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, Component, simulate
from torchdnn.sim.history import HistoryBuffer
from torchdnn.sim.signals import SumOfSines

# the package exports the function `simulate`, which shadows the submodule's name
sim_mod = importlib.import_module("torchdnn.sim.steppers")


@pytest.mark.parametrize("interpolation", ["cubic", "linear"])
def test_grid_read_equals_tensor_read(interpolation):
    loop = ClosedLoop({"plant": Lorenz()})
    x0 = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    dt = 0.01
    buf = HistoryBuffer(loop.slots, x0, 0.0, dt, 0.5, lambda n, s, now: now * (1 + s),
                        interpolation)
    xs = torch.randn(40, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    buf.write(xs)  # newest grid index 40: t = 0.4
    read = buf.reader(buf.data)
    # (step, frac, tau): on and off the grid, at RK4's half step, in the first two cells
    # after t0 (where the cubic read falls back to linear), at the oldest buffered rows
    for step, frac, tau in [(40, 0.0, 0.1), (39, 0.5, 0.1), (40, 0.0, 0.2345), (40, 0.0, 0.4),
                            (1, 0.3, 0.003), (1, 0.5, 0.005), (2, 0.5, 0.004),
                            (40, 0.0, 0.5 - 4 * dt), (25, 0.0, 0.01), (30, 0.0, 0.4)]:
        eager = read("plant.x", tau, step, frac)
        # the traced / compiled path: the step index a tensor, the same constant weights
        indexed = read("plant.x", tau, torch.tensor(step), frac)
        torch.testing.assert_close(indexed, eager, rtol=1e-14, atol=1e-14)
        # per-sample delays: the same interpolation formula in tensors, round-off only
        general = read("plant.x", torch.full((3, 1), tau, dtype=torch.float64), step, frac)
        torch.testing.assert_close(general, eager, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="outside the buffered"):
        read("plant.x", 0.05, 46, 0.0)  # t - tau = 0.41 > newest 0.40
    # a read at a grid point is a copy, never a view of the ring written later
    v = read("plant.x", 0.1, 40, 0.0)
    before = v.clone()
    buf.data.zero_()
    assert torch.equal(v, before)


@pytest.mark.parametrize(("Ms", "xs"), [((3, 3), (5, 3)), ((5, 3, 4), (5, 4)), ((3, 4), (4,)),
                                        ((5, 3, 4), (7, 5, 4)), ((1, 2, 3), (6, 3))])
def test_matvec_matmul_form_equals_broadcast_sum(Ms, xs):
    g = torch.Generator().manual_seed(0)
    M = torch.randn(*Ms, dtype=torch.float64, generator=g)
    x = torch.randn(*xs, dtype=torch.float64, generator=g)
    # a GEMM and a sum differ only in summation order: a few ulps of the O(1) entries
    torch.testing.assert_close(matvec(M, x), (M * x.unsqueeze(-2)).sum(-1), rtol=0,
                               atol=1e-14)
    assert matvec(M.float(), x).dtype == torch.float64  # mixed dtypes still promote


class VanDerPol(Component):
    def __init__(self):
        super().__init__()
        self.state_shapes = {"x": (2,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.tensor([[2.0, 0.0]], dtype=dtype, device=device).expand(batch, 2)}

    def derivatives(self, t, state, inputs):
        x1, x2 = state["x"].unbind(-1)
        return {"x": torch.stack([x2, (1 - x1 * x1) * x2 - x1], -1)}


def test_adaptive_path_is_one_solve():
    loop = ClosedLoop({"vdp": VanDerPol()})
    t_end, dt, tol = 5.0, 0.01, 1e-9
    calls = [0]

    def f(t, x):
        calls[0] += 1
        return loop.rhs(t, x)

    tr = simulate(loop, (0, t_end), dt, method="dopri5", rtol=tol, atol=tol)
    grid = torch.linspace(0, t_end, 501, dtype=torch.float64)
    with torch.no_grad():
        bare = torchdiffeq.odeint(f, loop.initial_state(1), grid, method="dopri5", rtol=tol,
                                  atol=tol)
    # the criterion: within 1.2x of one bare odeint call (restarting at every
    # record interval took 8x); the same solve gives the same numbers
    assert tr.timings["rhs_calls"] <= 1.2 * calls[0], (tr.timings["rhs_calls"], calls[0])
    torch.testing.assert_close(tr["vdp.x"][:, 0], bare[:, 0], rtol=0, atol=1e-12)
    assert tr.t.shape == (501,) and float(tr.t[-1]) == pytest.approx(t_end)


def test_adaptive_divergence_keeps_the_records_before_it():
    class Blow(Component):
        def __init__(self):
            super().__init__()
            self.state_shapes = {"x": (1,)}

        def initial_state(self, batch, dtype, device):
            return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

        def derivatives(self, t, state, inputs):
            return {"x": state["x"] ** 2}  # x = 1 / (1 - t): blows up at t = 1

    tr = simulate(ClosedLoop({"b": Blow()}), (0, 2), 0.01, method="dopri5", max_abs=1e6,
                  on_divergence="return")
    assert tr.status == "diverged" and "b.x" in tr.message
    assert 0.9 < float(tr.t[-1]) < 1.0
    torch.testing.assert_close(tr["b.x"][:, 0, 0], 1 / (1 - tr.t), rtol=1e-5, atol=0)


def sines_loop() -> ClosedLoop:
    from tests.sim.test_simulate import Linear

    return ClosedLoop({"p": Linear(-1.0, 3.0), "c": SumOfSines([[1.0]], [[0.5]])},
                      wiring={"p.u": "c.value"})


def test_auto_compile_stays_eager_on_short_runs(monkeypatch):
    made = []
    monkeypatch.setattr(sim_mod.torch, "compile", lambda fn, **kw: made.append(fn) or fn)
    tr = simulate(sines_loop(), (0, 1), 1e-2, record_every=4, compile="auto")
    assert made == [] and tr.timings["compiled"] == 0.0


def test_auto_compile_switches_when_it_pays(monkeypatch):
    made = []
    monkeypatch.setattr(sim_mod.torch, "compile", lambda fn, **kw: made.append(fn) or fn)
    monkeypatch.setattr(sim_mod, "AUTO_COMPILE_PROBE_S", 0.0)
    monkeypatch.setattr(sim_mod, "AUTO_COMPILE_BREAK_EVEN_S", 0.0)
    loop = sines_loop()
    eager = simulate(loop, (0, 1), 1e-2, record_every=4, batch=2)
    auto = simulate(loop, (0, 1), 1e-2, record_every=4, batch=2, compile="auto")
    assert len(made) == 1 and auto.timings["compiled"] == 1.0
    torch.testing.assert_close(auto["p.x"], eager["p.x"], rtol=1e-12, atol=1e-12)
    # the compiled chunk is cached on the loop: a second run reuses it from the start
    again = simulate(loop, (0, 1), 1e-2, record_every=4, batch=2, compile="auto")
    assert len(made) == 1 and again.timings["compiled"] == 1.0


def test_auto_compile_failure_falls_back_to_eager(monkeypatch):
    def broken(fn, **kw):
        def call(*a):
            raise RuntimeError("no compiler here")
        return call

    monkeypatch.setattr(sim_mod.torch, "compile", broken)
    monkeypatch.setattr(sim_mod, "AUTO_COMPILE_PROBE_S", 0.0)
    monkeypatch.setattr(sim_mod, "AUTO_COMPILE_BREAK_EVEN_S", 0.0)
    loop = sines_loop()
    eager = simulate(loop, (0, 1), 1e-2, record_every=4)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        auto = simulate(loop, (0, 1), 1e-2, record_every=4, compile="auto")
    assert any("continuing eagerly" in str(w.message) for w in caught)
    torch.testing.assert_close(auto["p.x"], eager["p.x"], rtol=0, atol=0)
    with pytest.raises(RuntimeError, match="no compiler"):
        simulate(sines_loop(), (0, 1), 1e-2, record_every=4, compile=True)


def test_results_are_ordinary_tensors():
    tr = simulate(ClosedLoop({"plant": Lorenz()}), (0, 0.1), 1e-2)
    for v in [tr.t, tr.final, *tr.signals.values()]:
        assert not v.is_inference()
    tr.final.add_(1.0)  # in-place use is allowed
    w = torch.ones(3, dtype=torch.float64, requires_grad=True)
    (tr["plant.x"][-1, 0] * w).sum().backward()  # and autograd on them
    assert w.grad is not None and math.isfinite(float(w.grad.sum()))


def test_components_may_differentiate_inside_the_simulator():
    """Stepping runs under no_grad (not inference mode): a component's own
    ``enable_grad`` block works, as the backstepping controller's autograd partials need."""
    from torchdnn.sim.component import Component

    class GradientFlow(Component):  # x' = -d/dx (x^2 / 2) = -x, by autograd
        state_shapes = {"x": (1,)}

        def initial_state(self, batch, dtype, device):
            return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

        def derivatives(self, t, state, inputs):
            with torch.enable_grad():
                x = state["x"].detach().requires_grad_(True)
                (g,) = torch.autograd.grad((0.5 * x**2).sum(), x)
            return {"x": -g}

    tr = simulate(ClosedLoop({"g": GradientFlow()}), (0, 1), 1e-2, method="rk4")
    assert abs(float(tr["g.x"][-1, 0, 0]) - math.exp(-1.0)) < 1e-8  # RK4 error ~1e-10


def test_loop_is_reusable_for_autograd_after_simulate():
    loop = ClosedLoop({"plant": Lorenz()})  # unwired u: a cached default input
    simulate(loop, (0, 0.1), 1e-2)
    x = loop.initial_state(1).requires_grad_()
    loop.rhs(torch.tensor(0.0, dtype=torch.float64), x).sum().backward()
    assert x.grad is not None


def test_adaptive_run_leaves_the_loop_usable_for_autograd():
    loop = ClosedLoop({"plant": Lorenz()})
    simulate(loop, (0, 0.1), 1e-2, method="dopri5")
    x = loop.initial_state(1).requires_grad_()
    loop.rhs(torch.tensor(0.0, dtype=torch.float64), x).sum().backward()
    assert x.grad is not None



def test_compiled_chunks_capture_whole_and_match_eager(monkeypatch):
    """``compile=True`` end to end with dynamo's graph run eagerly (``backend="eager"``,
    ``fullgraph=True``: no inductor compilation, a graph break raises): a loop with
    history reads gives the eager numbers to rounding."""
    real = torch.compile
    monkeypatch.setattr(sim_mod.torch, "compile", lambda fn, **kw: real(
        fn, backend="eager", fullgraph=True, dynamic=False))
    from torchdnn.studies.chaos.identification import identification_defaults, identification_loop

    cfg = {**identification_defaults([1.0, -5.0, 0.0]), "tau": 0.009}
    loop = identification_loop(Lorenz(), cfg)
    kw = dict(method="rk4", record_every=5, progress=False)
    eager = simulate(loop, (0.0, 0.05), cfg["dt"], compile=False, **kw)
    compiled = simulate(loop, (0.0, 0.05), cfg["dt"], compile=True, **kw)
    assert compiled.timings["compiled"] == 1.0
    for k in eager.signals:
        torch.testing.assert_close(compiled[k], eager[k], rtol=1e-12, atol=1e-12)
