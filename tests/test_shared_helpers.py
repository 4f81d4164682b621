"""The shared helpers of the library: argument checks, RMS figures, the learning laws'
base (wiring, learned weights back into the identifier) and the factory."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torchdnn.factory import IDENTIFIERS, LAWS, build_identifier, build_law
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import LearningLaw, identifier_wiring
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw
from torchdnn.metrics import rms, rms_after
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.validation import integer, nonnegative, positive, real


class _OwnError(ValueError):
    pass


def test_real_accepts_numbers_and_one_element_tensors():
    assert real("a", 2) == 2.0 and isinstance(real("a", 2), float)
    assert real("a", torch.tensor([1.5])) == 1.5
    assert real("a", np.float64(-3.0)) == -3.0
    assert nonnegative("a", 0) == 0.0 and positive("a", 1e-300) == 1e-300


@pytest.mark.parametrize(("check", "value", "message"), [
    (real, True, "a: expected a finite real number, got True (bool)"),
    (real, "1.0", "a: expected a finite real number, got '1.0' (str)"),
    (real, math.inf, "a: expected a finite number, got inf"),
    (positive, 0.0, "a: expected > 0, got 0.0"),
    (nonnegative, -1, "a: expected >= 0, got -1.0"),
])
def test_number_checks_name_the_parameter(check, value, message):
    with pytest.raises(ValueError) as err:
        check("a", value)
    assert str(err.value) == message


def test_integer_and_own_error_class():
    assert integer("n", 3, 1) == 3 and integer("n", -1, 1, allow=(-1,)) == -1
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=r"^n: expected an integer >= 1"):
            integer("n", bad, 1)
    with pytest.raises(_OwnError, match="^k: expected > 0"):
        real("k", -2.0, positive=True, error=_OwnError)


def test_rms_against_numpy():
    g = torch.Generator().manual_seed(0)
    t = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    v = torch.randn(11, 3, 2, generator=g, dtype=torch.float64)
    a = v.numpy()
    np.testing.assert_allclose(rms(v, 0).numpy(), np.sqrt((a**2).mean(0)), rtol=1e-15)
    late = a[t.numpy() >= 0.5]
    assert rms_after(t, v, 0.5) == pytest.approx(np.sqrt((late**2).mean()), rel=1e-15)
    assert rms_after(t, v, 0.5, norm=True) == pytest.approx(
        np.sqrt((late**2).sum(-1).mean()), rel=1e-15)
    assert math.isnan(rms_after(t, v, 2.0))  # nothing recorded after t0


def test_identifier_wiring_spells_the_usual_wires():
    assert identifier_wiring() == {"dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat",
                                   "law.x": "plant.x"}
    assert identifier_wiring(("W1", "W2"), u="exc.value") == {
        "dnn.W1": "law.W1", "dnn.W2": "law.W2", "law.x_hat": "dnn.x_hat",
        "law.x": "plant.x", "dnn.u": "exc.value", "law.u": "exc.value"}


@pytest.mark.parametrize("kind", ["riccati", "sliding_mode"])
def test_learned_weights_load_back_as_parameters(kind):
    # Lorenz identified for 0.2 s (book Exp. 1.1 set-up): the weights the law ends with,
    # a state (Riccati) or an output (sliding mode), become the identifier's W1
    dnn = DNNIdentifier(3, 0, A=-8.0, x_hat0=(1.0, -5.0, 0.0), input_mode="none")
    cfg = {"riccati": {"K1": 200.0}, "sliding_mode": {"P": 20.0, "tau": 0.01}}[kind]
    law = build_law({"type": kind, **cfg}, dnn)
    assert isinstance(law, LearningLaw) and law.weight_names == ("W1",)
    loop = ClosedLoop({"plant": Lorenz(), "dnn": dnn, "law": law}, law.wiring())
    tr = simulate(loop, (0.0, 0.2), 2e-3, method="heun", batch=2)
    end = tr.final_state()["law"]["W1"] if kind == "riccati" else tr["law.W1"][-1]
    assert float(end[1].abs().max()) > 1e-3  # it learned something
    law.load_learned(tr, sample=1)
    torch.testing.assert_close(dnn.W1.detach(), end[1], rtol=0, atol=0)


def test_factory_tables_hold_classes():
    assert IDENTIFIERS["dnn"] is DNNIdentifier
    assert LAWS["riccati"] is RiccatiLaw and LAWS["sliding_mode"] is SlidingModeLaw
    with pytest.raises(ValueError, match=r"law \(riccati\)"):
        build_law({"type": "riccati", "bogus": 1},
                  build_identifier({"type": "dnn", "n": 2, "input_mode": "none"}))
