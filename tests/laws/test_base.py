"""The learning laws' base: the usual wiring, learned weights back into the identifier."""

from __future__ import annotations

import pytest
import torch

from torchdnn.factory import build_law
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.base import LearningLaw, identifier_wiring
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate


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
