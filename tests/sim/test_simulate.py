"""Simulator core: integrators, batching, determinism, divergence, delays, compile."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, Component, SimulationDiverged, simulate
from torchdnn.sim.signals import Constant, Piecewise, RandomSteps, SumOfSines, Switch


class Linear(Component):
    """x' = a x + u, with u an input (zero if unwired)."""

    input_names = ("u",)
    output_names = ("y",)
    feedthrough = ()

    def __init__(self, a: float = -1.0, x0: float = 1.0):
        super().__init__()
        self.a, self.x0 = a, x0
        self.state_shapes = {"x": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.full((batch, 1), self.x0, dtype=dtype, device=device)}

    def has_default_input(self, name):
        return True

    def default_input(self, name, batch, dtype, device):
        return torch.zeros(batch, 1, dtype=dtype, device=device)

    def outputs(self, t, state, inputs):
        return {"y": 2 * state["x"]}

    def derivatives(self, t, state, inputs):
        return {"x": self.a * state["x"] + inputs["u"]}


class DelayDecay(Component):
    """x' = -x(t - 1): method of steps gives x = 1 - t on [0, 1] and
    1 - t + (t - 1)^2 / 2 on [1, 2] for the constant history 1."""

    input_names = ("x_past",)
    delays = {"x_past": 1.0}
    feedthrough = ()

    def __init__(self):
        super().__init__()
        self.state_shapes = {"x": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        return {"x": -inputs.delayed("x_past", 1.0)}


def delay_loop() -> ClosedLoop:
    return ClosedLoop({"d": DelayDecay()}, wiring={"d.x_past": "d.x"})  # reads its own past


def exact_delay(t: float) -> float:
    return 1 - t if t <= 1 else 1 - t + (t - 1) ** 2 / 2


@pytest.mark.parametrize(("method", "order"), [("euler", 1), ("heun", 2), ("rk4", 4)])
def test_fixed_step_order_on_linear_ode(method, order):
    loop = ClosedLoop({"p": Linear(-1.0)})
    errs = []
    for dt in (0.1, 0.05):
        tr = simulate(loop, (0, 1), dt, method=method)
        errs.append(abs(float(tr["p.x"][-1, 0, 0]) - math.exp(-1)))
    observed = math.log2(errs[0] / errs[1])
    assert abs(observed - order) < 0.25, observed


def test_lorenz_matches_scipy():
    plant = Lorenz()
    tr = simulate(ClosedLoop({"plant": plant}), (0, 2), 1e-3, record_every=100)
    ref = solve_ivp(lambda t, x: plant.f(t, torch.tensor(x)).numpy(), (0, 2),
                    [10.0, 10.0, 10.0], rtol=1e-12, atol=1e-12, t_eval=tr.t.numpy())
    # RK4 at dt = 1e-3 has a global error ~ C dt^4; chaos amplifies it ~e^{0.9 t}: 1e-6.
    np.testing.assert_allclose(tr["plant.x"][:, 0].numpy(), ref.y.T, atol=1e-6)


def test_adaptive_path_matches_fixed():
    loop = ClosedLoop({"plant": Lorenz()})
    fixed = simulate(loop, (0, 1), 1e-3, record_every=100)
    adaptive = simulate(loop, (0, 1), 1e-3, method="dopri5", record_every=100,
                        rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(adaptive["plant.x"], fixed["plant.x"], atol=1e-6, rtol=0)


def test_batch_equals_single_runs_and_determinism():
    x0 = torch.tensor([[1.0, 2.0, 3.0], [-4.0, 5.0, 20.0], [0.1, 0.1, 0.1]])
    loop = ClosedLoop({"plant": Lorenz()})
    batched = simulate(loop, (0, 1), 1e-3, batch=3, overrides={"plant.x": x0},
                       record_every=50)
    for b in range(3):
        single = simulate(loop, (0, 1), 1e-3, overrides={"plant.x": x0[b]}, record_every=50)
        torch.testing.assert_close(batched["plant.x"][:, b], single["plant.x"][:, 0],
                                   rtol=1e-12, atol=1e-12)
    again = simulate(loop, (0, 1), 1e-3, batch=3, overrides={"plant.x": x0}, record_every=50)
    assert torch.equal(again["plant.x"], batched["plant.x"])


def test_float32_and_recording_layout():
    loop = ClosedLoop({"plant": Lorenz()}).to(torch.float32)
    tr = simulate(loop, (0, 0.5), 1e-3, record_every=10, dtype=torch.float32)
    assert tr["plant.x"].dtype == torch.float32
    assert tr.t.shape == (51,) and tr["plant.x"].shape == (51, 1, 3)
    assert tr["plant.y"].shape == (51, 1, 3)
    assert tr.t[-1].item() == pytest.approx(0.5)


def test_wiring_errors_name_the_signal():
    with pytest.raises(ValueError, match="not a signal"):
        ClosedLoop({"p": Linear()}, wiring={"p.u": "q.value"})
    with pytest.raises(ValueError, match="not an input"):
        ClosedLoop({"p": Linear()}, wiring={"p.v": "p.x"})
    with pytest.raises(ValueError, match="overrides"):
        ClosedLoop({"p": Linear()}).initial_state(1, overrides={"p.z": 1.0})
    with pytest.raises(ValueError, match="expected shape"):
        ClosedLoop({"p": Linear()}).initial_state(2, overrides={"p.x": torch.ones(3, 1)})


def test_algebraic_loop_is_reported():
    class Echo(Component):
        input_names = ("a",)
        output_names = ("b",)

        def outputs(self, t, state, inputs):
            return {"b": inputs["a"]}

    with pytest.raises(ValueError, match="algebraic loop"):
        ClosedLoop({"e1": Echo(), "e2": Echo()}, wiring={"e1.a": "e2.b", "e2.a": "e1.b"})


def test_signal_wiring_and_outputs():
    # x' = -x + 1 (a constant input): x = 1 + (x0 - 1) e^{-t}; output y = 2 x.
    loop = ClosedLoop({"p": Linear(-1.0, 3.0), "c": Constant([1.0])}, wiring={"p.u": "c.value"})
    tr = simulate(loop, (0, 2), 1e-3, record_every=100, batch=2)
    assert tr["c.value"].shape == (21, 2, 1)  # a shared signal is recorded per sample
    exact = 1 + 2 * torch.exp(-tr.t)
    torch.testing.assert_close(tr["p.x"][:, 0, 0], exact, atol=1e-10, rtol=0)
    torch.testing.assert_close(tr["p.y"][:, 0, 0], 2 * exact, atol=1e-10, rtol=0)


def test_switch_schedule():
    loop = ClosedLoop({"p": Linear(-1.0, 0.0), "c": Constant([1.0]), "s": Switch(1.0)},
                      wiring={"s.after": "c.value", "p.u": "s.value"})
    tr = simulate(loop, (0, 2), 1e-3, record_every=10)
    x = tr["p.x"][:, 0, 0]
    assert torch.all(x[tr.t < 1.0] == 0)
    torch.testing.assert_close(x[-1], torch.tensor(1 - math.exp(-1.0), dtype=x.dtype),
                               atol=1e-3, rtol=0)  # the switch falls inside one step: O(dt)


def test_divergence_names_time_component_and_keeps_data():
    loop = ClosedLoop({"p": Linear(a=5.0)})  # x = e^{5t} exceeds 1e6 at t = ln(1e6)/5
    with pytest.raises(SimulationDiverged) as info:
        simulate(loop, (0, 10), 1e-3, record_every=100, max_abs=1e6)
    err = info.value
    assert err.component == "p" and err.variable == "x"
    assert err.time == pytest.approx(math.log(1e6) / 5, abs=2e-3)
    assert "t = 2.76" in str(err)
    kept = err.trajectory
    assert kept.status == "diverged" and kept.t[-1] < err.time and len(kept.t) > 20
    ret = simulate(loop, (0, 10), 1e-3, record_every=100, max_abs=1e6,
                   on_divergence="return")
    assert ret.status == "diverged" and "p.x" in ret.signals


def test_non_finite_state_is_divergence():
    class Blow(Linear):
        def derivatives(self, t, state, inputs):
            return {"x": torch.where(t > 0.5, state["x"] / 0.0, state["x"])}

    with pytest.raises(SimulationDiverged, match="t = 0.50"):
        simulate(ClosedLoop({"p": Blow()}), (0, 1), 1e-3)


def test_keyboard_interrupt_keeps_partial_result():
    class Stop(Linear):
        def derivatives(self, t, state, inputs):
            if float(t) > 0.3:
                raise KeyboardInterrupt
            return super().derivatives(t, state, inputs)

    tr = simulate(ClosedLoop({"p": Stop()}), (0, 1), 1e-2)
    assert tr.status == "interrupted" and 0.2 < float(tr.t[-1]) <= 0.3 + 1e-9


@pytest.mark.parametrize("dt", [1e-2, 2e-3])
@pytest.mark.parametrize(("interpolation", "bound"), [("linear", 0.2), ("cubic", 1e-9)])
def test_delay_buffer_matches_method_of_steps(dt, interpolation, bound):
    tr = simulate(delay_loop(), (0, 2), dt, record_every=10, interpolation=interpolation)
    exact = torch.tensor([exact_delay(float(t)) for t in tr.t], dtype=torch.float64)
    # the solution is piecewise polynomial of degree <= 2 with kinks at grid points only:
    # linear interpolation of the history errs by O(dt^2) on the quadratic piece (bound
    # 0.2 dt^2); the cubic one is exact for it away from the t0 kink, where it falls back
    # to linear on a linear piece (exact too): round-off only (bound 1e-9 dt^2).
    err = (tr["d.x"][:, 0, 0] - exact).abs().max()
    assert err < bound * dt**2, err


def test_delay_shorter_than_step_is_rejected():
    with pytest.raises(ValueError, match="shorter than one step"):
        simulate(delay_loop(), (0, 3), 1.5)


def test_delay_needs_fixed_step_method():
    with pytest.raises(ValueError, match="fixed-step"):
        simulate(delay_loop(), (0, 2), 1e-2, method="dopri5")


def test_bad_arguments():
    loop = ClosedLoop({"p": Linear()})
    with pytest.raises(ValueError, match="not both"):
        simulate(loop, (0, 1), 0.1, x0=torch.ones(1, 1), overrides={"p.x": 2.0})
    for kwargs, match in [({"dt": -1.0}, "dt"), ({"dt": 0.3}, "whole number"),
                          ({"dt": 0.1, "record_every": 0}, "record_every"),
                          ({"dt": 0.1, "on_divergence": "x"}, "on_divergence")]:
        with pytest.raises(ValueError, match=match):
            simulate(loop, (0, 1), **kwargs)


def test_signal_generators():
    s = SumOfSines([[1.0, 0.5]], [[1.0, 2.0]], offset=[0.2])
    t = torch.tensor(0.125, dtype=torch.float64)
    expected = 0.2 + math.sin(2 * math.pi * 0.125) + 0.5 * math.sin(2 * math.pi * 0.25)
    assert float(s(t)[0]) == pytest.approx(expected)
    p = Piecewise([0.0, 4.8], [[11.0, 11.0, 45.0], [8.5, 8.5, 28.0]])
    assert p(4.7).tolist() == [11.0, 11.0, 45.0] and p(4.8).tolist() == [8.5, 8.5, 28.0]
    smooth = Piecewise([0.0, 4.8], [[0.0], [1.0]], smooth=0.1)
    assert float(smooth(4.8)[0]) == pytest.approx(0.5)
    r1, r2 = RandomSteps(2, 0.5, 10.0, seed=3, batch=4), RandomSteps(2, 0.5, 10.0, seed=3, batch=4)
    assert torch.equal(r1(1.2), r2(1.2)) and r1(1.2).shape == (4, 2)
    assert torch.equal(r1(1.0), r1(1.49)) and not torch.equal(r1(1.0), r1(1.5))
    per_channel = SumOfSines([1.0, 2.0], [0.5, 0.5], phase=[0.0, math.pi / 2])
    assert per_channel(0.0).tolist() == pytest.approx([0.0, 2.0])  # phase per channel
    with pytest.raises(ValueError, match="phase"):
        SumOfSines([1.0], [1.0], phase=[float("nan")])
    prbs = RandomSteps(1, 0.1, 5.0, low=-2, high=2, binary=True, batch=2)
    assert set(prbs.levels.unique().tolist()) <= {-2.0, 2.0}


def test_compiled_path_equals_eager():
    loop = ClosedLoop({"p": Linear(-1.0, 3.0), "c": SumOfSines([[1.0]], [[0.5]])},
                      wiring={"p.u": "c.value"})
    eager = simulate(loop, (0, 1), 1e-2, record_every=4, batch=2)
    compiled = simulate(loop, (0, 1), 1e-2, record_every=4, batch=2, compile=True)
    torch.testing.assert_close(compiled["p.x"], eager["p.x"], rtol=1e-12, atol=1e-12)
    assert compiled.timings["compile_s"] > 0


def test_initial_history_function():
    # history x(s) = 1 + s on [-1, 0]: on [0, 1], x' = -(1 + t - 1) = -t, x = 1 - t^2 / 2
    tr = simulate(delay_loop(), (0, 1), 1e-2,
                  record_every=10, initial_history=lambda name, s, now: 1 + s + 0 * now)
    exact = 1 - tr.t**2 / 2
    torch.testing.assert_close(tr["d.x"][:, 0, 0], exact, atol=1e-12, rtol=0)


def test_compiled_path_with_history_equals_eager():
    loop = delay_loop()
    eager = simulate(loop, (0, 2), 0.25, record_every=4)
    compiled = simulate(loop, (0, 2), 0.25, record_every=4, compile=True)
    torch.testing.assert_close(compiled["d.x"], eager["d.x"], rtol=1e-12, atol=1e-12)


class PerSampleLinear(Linear):
    """x' = a_b x with one rate per sample."""

    def __init__(self, a):
        super().__init__()
        self.register_buffer("rates", torch.as_tensor(a, dtype=torch.float64).reshape(-1, 1))

    def derivatives(self, t, state, inputs):
        return {"x": self.rates.to(state["x"].dtype) * state["x"]}


def test_freeze_keeps_the_good_samples_of_a_batch():
    loop = ClosedLoop({"p": PerSampleLinear([-1.0, 5.0, 5.0])})
    x0 = torch.tensor([[1.0], [1.0], [10.0]])
    tr = simulate(loop, (0, 4), 1e-3, batch=3, overrides={"p.x": x0}, record_every=50,
                  max_abs=1e6, on_divergence="freeze")
    assert tr.status == "diverged" and "2 of 3 samples" in tr.message
    # e^{5t} x0 crosses 1e6 at ln(1e6 / x0) / 5: 2.763 s and 2.303 s
    assert math.isnan(float(tr.diverged_at[0]))
    assert float(tr.diverged_at[1]) == pytest.approx(math.log(1e6) / 5, abs=2e-3)
    assert float(tr.diverged_at[2]) == pytest.approx(math.log(1e5) / 5, abs=2e-3)
    x = tr["p.x"][:, :, 0]
    torch.testing.assert_close(x[:, 0], torch.exp(-tr.t), atol=1e-10, rtol=0)  # untouched
    assert torch.isnan(x[tr.t > 2.8, 1]).all() and torch.isfinite(x[tr.t < 2.7, 1]).all()
    assert float(tr.t[-1]) == pytest.approx(4.0)
    with pytest.raises(ValueError, match="fixed-step"):
        simulate(loop, (0, 1), 1e-2, method="dopri5", on_divergence="freeze")
