"""Monitoring components of the distillation column: its algebraic quantities (temperatures,
flows, holdups) and the component balances, as loop signals."""

from __future__ import annotations

from torch import Tensor

from torchdnn.plants.distillation import DistillationColumn, batch_input
from torchdnn.sim.component import Component, Signals, StateDict


class ColumnMonitor(Component):
    """Output-only companion of a :class:`DistillationColumn`: the algebraic quantities
    (temperatures, flows, holdups, products, feed vapour) for recording.

    Wire ``x``, ``u``, ``feed``, ``z_feed`` like the column's. Not consumed by other
    components, so the loop evaluates it only when it records. Outputs ``T`` (15,), ``L``,
    ``V``, ``M`` (15,), ``D``, ``B`` (1,), ``y_feed`` (5,), ``T_feed`` (1,),
    ``bubble_residual`` (16,) and ``inventory`` (5,) = ``sum_i M_i x_ij``.
    """

    input_names = ("x", "u", "feed", "z_feed")
    output_names = ("T", "L", "V", "M", "D", "B", "y_feed", "T_feed", "bubble_residual",
                    "inventory", "product_flow")

    def __init__(self, column: DistillationColumn):
        super().__init__()
        self.column = column

    def has_default_input(self, name: str) -> bool:
        return name in ("u", "feed", "z_feed")

    def default_input(self, name, batch, dtype, device) -> Tensor:
        return self.column.default_input(name, batch, dtype, device)

    def outputs(self, t: Tensor, state: StateDict, inputs: Signals) -> StateDict:
        col = self.column
        x = inputs["x"]
        b = x.shape[0]
        u, feed, z = (batch_input(inputs[k], b, k, s) for k, s in (("u", 2), ("feed", 2),
                                                              ("z_feed", 5)))
        r = col.solve(t, x, u, feed, z, check=False)
        X = x.reshape(b, col.stages, 5)
        flow = (feed[:, :1] * z + feed[:, 1:] * r["y_feed"] - r["D"][:, None] * X[:, 0]
                - r["B"][:, None] * X[:, -1])
        return {"T": r["T"], "L": r["L"], "V": r["V"], "M": r["M"], "D": r["D"][:, None],
                "B": r["B"][:, None], "y_feed": r["y_feed"], "T_feed": r["T_feed"][:, None],
                "bubble_residual": r["bubble_residual"],
                "inventory": col.inventory(x, r["M"]), "product_flow": flow}


class ComponentBalance(Component):
    """Integral of the component flows into the column, ``int (L_f z + V_f y_F - D x_D -
    B x_B) dt`` (5,) mol, as a state: the check of ``d/dt sum_i M_i x_ij`` to ODE accuracy.
    Input ``flow`` (wire ``monitor.product_flow``)."""

    input_names = ("flow",)
    state_shapes = {"N": (5,)}

    def derivatives(self, t, state, inputs):
        return {"N": inputs["flow"].expand_as(state["N"])}
