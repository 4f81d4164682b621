"""What the on-line learning laws share: the learned weights of one model (an identifier
or an observer) as the law's signals, the wires that carry them, and the way back into the
model's parameters."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import Tensor, nn

from torchdnn.sim.component import Component, StateDict

if TYPE_CHECKING:
    from torchdnn.identifiers.base import Identifier


def identifier_wiring(weights: Sequence[str] = ("W1",), *, law: str = "law",
                      identifier: str = "dnn", x: str = "plant.x",
                      u: str | None = None) -> dict[str, str]:
    """The wires between an identifier and its law: ``identifier.W -> law.W`` for each
    learned weight, the law's ``x_hat`` from the identifier and ``x`` from the signal
    ``x``; with ``u``, the identifier and the law both read that input signal."""
    wiring = {f"{identifier}.{k}": f"{law}.{k}" for k in weights}
    wiring |= {f"{law}.x_hat": f"{identifier}.x_hat", f"{law}.x": x}
    if u is not None:
        wiring |= {f"{identifier}.u": u, f"{law}.u": u}
    return wiring


class LearningLaw(Component):
    """Base of the learning laws. A law learns the weights ``weight_names`` of its model
    (the submodule named by ``model_attr``): as its states, started from the model's
    parameters (:meth:`declare_weights`), or as outputs (an output-only law such as the
    sliding-mode law). It reads ``x_hat``, ``x`` and, when the model has inputs, ``u``
    (zero when unwired). :meth:`wiring` gives its wires, :meth:`load_learned` copies what
    a run learned back into the model's parameters (e.g. for a later run or training).

    :class:`~torchdnn.laws.least_squares.LeastSquaresLaw` is no learning law of this kind:
    it estimates the parameter vector of a linear regression, not a model's weights.
    """

    model_attr: ClassVar[str] = "identifier"
    weight_names: tuple[str, ...] = ()

    @property
    def model(self) -> Identifier:
        """The identifier or observer whose weights this law learns."""
        return getattr(self, self.model_attr)

    def declare_weights(self, model: nn.Module, names: Sequence[str], *,
                        states: bool = True, reads_u: bool = True) -> None:
        """Attach ``model`` and learn its weights ``names``: states of the model's weight
        shapes (``states``), inputs ``x_hat``, ``x`` (and ``u`` if ``model.m``, with
        ``reads_u``)."""
        setattr(self, self.model_attr, model)
        self.weight_names = tuple(names)
        if states:
            self.state_shapes = {k: tuple(getattr(model, k).shape) for k in self.weight_names}
        if reads_u:
            self.input_names = ("x_hat", "x", "u") if model.m else ("x_hat", "x")

    def initial_weight(self, name: str) -> Tensor:
        """The start of weight ``name`` (per sample): the model's parameter now."""
        return getattr(self.model, name).detach()

    def initial_state(self, batch, dtype, device) -> StateDict:
        return {k: self.initial_weight(k).to(dtype=dtype, device=device)
                .expand(batch, *self.state_shapes[k]).clone()
                for k in self.weight_names if k in self.state_shapes}

    def has_default_input(self, name: str) -> bool:
        return name == "u"

    def default_input(self, name, batch, dtype, device):
        return torch.zeros(batch, self.model.m, dtype=dtype, device=device)

    def wiring(self, *, law: str = "law", identifier: str = "dnn", x: str = "plant.x",
               u: str | None = None) -> dict[str, str]:
        """:func:`identifier_wiring` of this law's weights."""
        return identifier_wiring(self.weight_names, law=law, identifier=identifier, x=x, u=u)

    def learned(self, trajectory, name: str = "law") -> dict[str, Tensor]:
        """The weights at the end of ``trajectory`` (B, ...), this law being the loop's
        component ``name``: its final states, or the last record of an output weight."""
        final = trajectory.final_state().get(name, {})
        return {k: final[k] if k in final else trajectory[f"{name}.{k}"][-1]
                for k in self.weight_names}

    def load_learned(self, trajectory, name: str = "law", sample: int = 0) -> None:
        """Copy :meth:`learned` of batch entry ``sample`` into the model's parameters."""
        self.model.load_weights(self.learned(trajectory, name), sample)
