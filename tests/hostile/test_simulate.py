"""Hostile components for `simulate`: a derivative of the wrong shape (same number of
elements) or dtype is refused at the probe, naming the component and the state; a
component that raises inside a step keeps the partial trajectory, for the fixed-step,
the adaptive (dopri5) and the stiff (bdf) drivers."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.sim import ClosedLoop, Component, simulate


class Matrix(Component):
    """A (2, 3) state, x' = -x; ``bad`` picks a hostile derivative."""

    def __init__(self, bad: str = ""):
        super().__init__()
        self.bad = bad
        self.state_shapes = {"w": (2, 3)}

    def initial_state(self, batch, dtype, device):
        return {"w": torch.ones(batch, 2, 3, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        d = -state["w"]
        if self.bad == "transposed":
            d = d.transpose(1, 2).contiguous()  # (B, 3, 2): 6 elements, wrong layout
        elif self.bad == "flat":
            d = d.reshape(d.shape[0], 6)
        elif self.bad == "integer":
            d = d.to(torch.int64)
        elif self.bad in ("float32", "float16", "complex128"):
            d = d.to(getattr(torch, self.bad))
        return {"w": d}


class Raises(Component):
    """x' = -x, x(0) = 1; raises RuntimeError once t > ``at`` (s)."""

    def __init__(self, at: float):
        super().__init__()
        self.at = at
        self.state_shapes = {"x": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"x": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        if float(t) > self.at:
            raise RuntimeError("sensor fault")
        return {"x": -state["x"]}


@pytest.mark.parametrize("bad, got", [("transposed", "shape (2, 3, 2) and dtype float64"),
                                      ("flat", "shape (2, 6) and dtype float64"),
                                      ("integer", "dtype int64"), ("float32", "dtype float32"),
                                      ("float16", "dtype float16"),
                                      ("complex128", "dtype complex128")])
@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_wrong_derivative_shape_or_dtype_is_refused(bad, got, method):
    loop = ClosedLoop({"m": Matrix(bad)})
    with pytest.raises(ValueError) as exc:
        simulate(loop, (0.0, 1.0), 0.01, batch=2, method=method, compile=False,
                 progress=False, dtype=torch.float64)
    msg = str(exc.value)
    assert msg.startswith("m.derivatives()['w']: expected shape (2, 2, 3) and dtype float64 "
                          "like the state 'm.w'"), msg
    assert got in msg


def test_right_derivative_still_integrates():
    tr = simulate(ClosedLoop({"m": Matrix()}), (0.0, 1.0), 0.01, batch=2, compile=False,
                  progress=False, dtype=torch.float64)
    # rk4 at dt = 0.01 on x' = -x: global error ~1e-10
    assert float(tr["m.w"][-1].max()) == pytest.approx(math.exp(-1.0), abs=1e-8)


@pytest.mark.filterwarnings("ignore::torchdnn.sim.TraceFallbackWarning")  # float(t)
@pytest.mark.parametrize("method, kw", [("rk4", {"compile": False}), ("rk4", {}),
                                        ("dopri5", {}), ("bdf", {})])
def test_component_raising_inside_a_step_keeps_the_partial_trajectory(method, kw):
    loop = ClosedLoop({"p": Raises(at=0.5)})
    with pytest.raises(RuntimeError, match="sensor fault") as exc:
        simulate(loop, (0.0, 1.0), 0.01, method=method, progress=False,
                 dtype=torch.float64, **kw)
    tr = exc.value.partial_trajectory
    assert tr.status == "failed" and "sensor fault" in tr.message
    t = tr.t
    assert 0.3 < float(t[-1]) <= 0.5 + 1e-9, t[-5:]
    # the recorded samples are the solution x = exp(-t) (solver tolerances: 1e-3)
    x = tr["p.x"][:, 0, 0]
    assert torch.allclose(x, torch.exp(-t), atol=1e-3)
    assert any("partial_trajectory" in n for n in exc.value.__notes__)
