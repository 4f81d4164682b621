"""Tensor shapes as Python ints, also while :func:`torch.jit.trace` records a step.

While a trace records, ``x.shape`` gives its sizes as traced 0-d tensors, so that a
component's plain shape check (``if u.shape[-1] != self.m: raise ...``) turns a tensor
into a Python bool: a :class:`torch.jit.TracerWarning`, and the simulator refuses the
trace (:mod:`torchdnn.sim.tracing`). The simulator's traces are made per run for the
run's fixed shapes, so a check on static sizes is valid for the whole graph:
:func:`static_shape` reads them with the tracer paused. Under :func:`torch.compile` and
in eager code it is ``x.shape``.
"""

from __future__ import annotations

import torch
from torch import Tensor


def static_shape(x: Tensor) -> torch.Size:
    """``x.shape`` as Python ints (see the module docstring)."""
    if not torch.jit.is_tracing():
        return x.shape
    state = torch._C._get_tracing_state()
    torch._C._set_tracing_state(None)  # type: ignore[attr-defined]  # private; reading sizes records nothing
    try:
        return x.shape
    finally:
        torch._C._set_tracing_state(state)  # type: ignore[attr-defined]  # private API
