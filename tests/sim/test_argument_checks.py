"""Bad inputs to ``simulate`` and to the loop wiring: a ``ValueError`` naming the parameter
(no silent wrong result, e.g. ``dt = inf`` used to return status ok)."""

from __future__ import annotations

import pytest
import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.plants import Duffing, Lorenz
from torchdnn.sim import ClosedLoop, Component, simulate
from torchdnn.sim.signals import Constant

INF, NAN = float("inf"), float("nan")


def lorenz_loop() -> ClosedLoop:
    return ClosedLoop({"plant": Lorenz()})


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"dt": INF}, "dt"), ({"dt": NAN}, "dt"), ({"dt": -INF}, "dt"), ({"dt": "0.01"}, "dt"),
    ({"dt": True}, "dt"), ({"dt": 0.0}, "dt"),
    ({"t_span": (0, INF)}, r"t_span\[1\]"), ({"t_span": (NAN, 1)}, r"t_span\[0\]"),
    ({"t_span": (0, 0.1, 0.2)}, "t_span"), ({"t_span": 1.0}, "t_span"),
    ({"t_span": ("0", "1")}, r"t_span\[0\]"), ({"t_span": (1, 0)}, "t_span"),
    ({"max_abs": NAN}, "max_abs"), ({"max_abs": INF}, "max_abs"), ({"max_abs": -1}, "max_abs"),
    ({"rtol": NAN, "method": "dopri5"}, "rtol"), ({"atol": INF}, "atol"),
    ({"rtol": -1e-6}, "rtol"), ({"rtol": 0.0, "atol": 0.0}, "rtol, atol"),
    ({"batch": 0}, "batch"), ({"batch": -2}, "batch"), ({"batch": 1.5}, "batch"),
    ({"batch": 2.0}, "batch"), ({"batch": True}, "batch"),
    ({"dtype": torch.int64}, "dtype"), ({"dtype": "float64"}, "dtype"),
    ({"device": "nope"}, "device"), ({"device": "cpu:x"}, "device"),
    ({"record_every": 1.0}, "record_every"), ({"compile": "yes"}, "compile"),
    ({"interpolation": "spline"}, "interpolation"), ({"method": 4}, "method"),
    ({"overrides": {"plant.x": "abc"}}, "overrides"),
    ({"overrides": {"plant.x": [1.0, NAN, 0.0]}}, "overrides"),
    ({"x0": torch.ones(2, 3), "batch": 3}, "x0, batch"),
    ({"x0": torch.full((1, 3), NAN)}, "x0"), ({"x0": "abc"}, "x0"),
])
def test_bad_argument_is_named(kwargs, match):
    args = {"t_span": (0, 0.1), "dt": 0.01} | kwargs
    with pytest.raises(ValueError, match=match):
        simulate(lorenz_loop(), args.pop("t_span"), args.pop("dt"), **args)


def test_infinite_step_is_not_a_result():
    with pytest.raises(ValueError, match="dt"):
        simulate(lorenz_loop(), (0, 0.1), float("inf"))


def test_cuda_on_a_machine_without_it_is_named():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ValueError, match="device.*CUDA"):
        simulate(lorenz_loop(), (0, 0.1), 0.01, device="cuda")


def test_x0_sets_the_batch_and_matching_batch_is_accepted():
    x0 = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    tr = simulate(lorenz_loop(), (0, 0.1), 0.01, x0=x0)
    assert tr["plant.x"].shape == (11, 2, 3)
    tr2 = simulate(lorenz_loop(), (0, 0.1), 0.01, x0=x0, batch=2)
    assert torch.equal(tr2["plant.x"], tr["plant.x"])


def test_numpy_and_tensor_numbers_are_accepted():
    import numpy as np

    tr = simulate(lorenz_loop(), (np.float64(0), torch.tensor(0.1, dtype=torch.float64)),
                  np.float64(0.01),
                  batch=np.int64(2))
    assert tr["plant.x"].shape[1] == 2 and tr.status == "ok"


def test_shape_mismatch_in_wiring_is_reported_at_build_time():
    dnn = DNNIdentifier(3, 3, A=-8.0)
    law = RiccatiLaw(dnn)
    # a 2-vector (the Duffing state) wired to the law's 3-input x
    with pytest.raises(ValueError, match=r"'law\.x'.*'duffing\.x'.*\(2,\).*\(3,\)|"
                                         r"'duffing\.x'.*\(2,\).*'law\.x'.*\(3,\)"):
        ClosedLoop({"duffing": Duffing(), "dnn": dnn, "law": law},
                   {"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "duffing.x"})


def test_shape_mismatch_from_an_output_is_reported():
    # a 2-channel constant into Lorenz's 3-input u
    with pytest.raises(ValueError, match=r"c\.value.*\(2,\).*plant\.u.*\(3,\)"):
        ClosedLoop({"plant": Lorenz(), "c": Constant([1.0, 2.0])}, {"plant.u": "c.value"})
    ok = ClosedLoop({"plant": Lorenz(), "c": Constant([1.0, 2.0, 3.0])}, {"plant.u": "c.value"})
    assert ok.signal_shape("c.value") == (3,)


def test_undeclared_shapes_are_not_checked():
    class Free(Component):
        input_names = ("a",)

        def __init__(self):
            super().__init__()
            self.state_shapes = {"z": (1,)}

        def derivatives(self, t, state, inputs):
            return {"z": inputs["a"][:, :1]}

    loop = ClosedLoop({"plant": Lorenz(), "f": Free()}, {"f.a": "plant.x"})
    assert simulate(loop, (0, 0.1), 0.01).status == "ok"


def test_solver_options_reach_the_adaptive_solver():
    """``options`` go to torchdiffeq's scipy wrapper: BDF and LSODA agree to their
    tolerances, but take different numbers of right-hand sides (so the option is used)."""
    loop = ClosedLoop({"p": Lorenz()}, {})
    runs = {s: simulate(loop, (0.0, 1.0), 0.1, method="scipy_solver", rtol=1e-9, atol=1e-11,
                        options={"solver": s}) for s in ("LSODA", "BDF")}
    # both at rtol 1e-9 over 1 s of Lorenz: agree to ~1e-6 (the local error grows ~e^{0.9})
    assert torch.allclose(runs["LSODA"]["p.x"], runs["BDF"]["p.x"], rtol=1e-5, atol=1e-5)
    assert runs["LSODA"].timings["rhs_calls"] != runs["BDF"].timings["rhs_calls"]
    with pytest.raises(ValueError, match="options"):
        simulate(loop, (0.0, 1.0), 0.1, options={"solver": "BDF"})
    with pytest.raises(ValueError, match="options"):
        simulate(loop, (0.0, 1.0), 0.1, method="dopri5", options=3)


class _Declares(Component):
    """Output ``y`` declared (2,); returns ``width`` columns; its state derivative has
    ``dwidth`` columns."""

    state_shapes = {"x": (1,)}
    output_names = ("y",)
    output_shapes = {"y": (2,)}

    def __init__(self, width=2, dwidth=1):
        super().__init__()
        self.width, self.dwidth = width, dwidth

    def outputs(self, t, state, inputs):
        x = state["x"]
        return {"y": x.expand(x.shape[0], self.width)}

    def derivatives(self, t, state, inputs):
        x = state["x"]
        return {"x": x.expand(x.shape[0], self.dwidth)}


class _Reads(Component):
    """Declares its input ``v`` as (3,)."""

    input_names = ("v",)
    input_shapes = {"v": (3,)}


@pytest.mark.parametrize("method", ["rk4", "dopri5"])
def test_the_probe_names_the_component_and_signal_of_a_bad_shape(method):
    """One eager evaluation at the start checks every signal against the declarations,
    before any stepping, for every driver."""
    with pytest.raises(ValueError, match=r"output 'c.y': expected shape \(B, 2\).*got \(1, 3\)"):
        simulate(ClosedLoop({"c": _Declares(width=3)}), (0, 0.1), 0.01, method=method)
    # an output without a declared shape, wired to an input that declares one
    class Free(_Declares):
        output_shapes = {}

    loop = ClosedLoop({"c": Free(width=2), "r": _Reads()}, {"r.v": "c.y"})
    with pytest.raises(ValueError, match=r"input 'r.v' \(wired to 'c.y'\).*\(B, 3\)"):
        simulate(loop, (0, 0.1), 0.01, method=method)
    with pytest.raises(ValueError, match=r"c.derivatives\(\)\['x'\]: expected shape \(1, 1\)"):
        simulate(ClosedLoop({"c": _Declares(dwidth=2)}), (0, 0.1), 0.01, method=method)
