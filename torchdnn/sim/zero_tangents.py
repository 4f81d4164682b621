"""A pass over traced graphs that contain forward-mode AD (``torch.func.jvp`` inside a
component, e.g. the backstepping partials).

Forward AD gives an operand without a tangent a zero tangent where a formula needs one,
and a trace records it as ``aten::_efficientzerotensor``: a ZeroTensor, whose arithmetic
then runs through Python decompositions (``prims::add``, ...) on every replay, ~10x the
cost of the whole step. The same zeros as ordinary tensors (``aten::zeros``, the same
arguments) give the same values at the speed of the other operations.
"""

from __future__ import annotations

import torch


def materialise_zero_tangents(graph: torch._C.Graph) -> int:
    """Replace every ``aten::_efficientzerotensor`` node of ``graph`` (in place) by
    ``aten::zeros`` with the same size, dtype, layout, device and pin-memory arguments;
    returns how many were replaced."""
    replaced = 0
    for node in list(graph.nodes()):
        if node.kind() == "aten::_efficientzerotensor":
            zeros = graph.create("aten::zeros", list(node.inputs()))  # type: ignore[call-arg]  # num_outputs=1
            zeros.insertBefore(node)
            zeros.output().setType(node.output().type())
            node.output().replaceAllUsesWith(zeros.output())
            node.destroy()
            replaced += 1
    return replaced
