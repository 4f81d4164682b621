"""The dtype and device a run uses, read from the loop: :func:`simulate` never converts a
user's modules unless asked (``convert=True``).

* ``dtype`` / ``device`` None (the default): the loop's own, i.e. the one that all its
  floating parameters and buffers share; a loop without any runs in float64 on the cpu
  (the library's precision for states built from Python numbers).
* given: the loop must hold it already, or ``convert=True`` moves the loop's parameters
  and buffers in place (:meth:`torch.nn.Module.to`).

A loop whose components disagree, or disagree with a given dtype/device, is refused with
a ``ValueError`` naming each component, what it holds and how to convert it.
"""

from __future__ import annotations

import torch
from torch import nn

#: the run's dtype for a loop that holds no floating tensors
TENSORLESS_DTYPE = torch.float64


def held(module: nn.Module) -> tuple[set[torch.dtype], set[torch.device]]:
    """The dtypes and devices of ``module``'s floating parameters and buffers."""
    dtypes: set[torch.dtype] = set()
    devices: set[torch.device] = set()
    for t in (*module.parameters(), *module.buffers()):
        if t.is_floating_point():
            dtypes.add(t.dtype)
            devices.add(t.device)
    return dtypes, devices


def _describe(values: set) -> str:
    return " and ".join(sorted(str(v) for v in values))


def resolve_placement(loop, dtype: torch.dtype | None, device: torch.device | None,
                      convert: bool) -> tuple[torch.dtype, torch.device]:
    """``(dtype, device)`` of the run (see the module docstring), after converting the loop
    when ``convert``; a ``ValueError`` naming the disagreeing components otherwise."""
    if device is not None and device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    per = {name: held(comp) for name, comp in loop.blocks.items()}
    all_dtypes = set().union(*(d for d, _ in per.values()))
    all_devices = set().union(*(v for _, v in per.values()))
    if convert:
        run_dtype = dtype if dtype is not None else (
            next(iter(all_dtypes)) if len(all_dtypes) == 1 else TENSORLESS_DTYPE)
        run_device = device if device is not None else (
            next(iter(all_devices)) if len(all_devices) == 1 else torch.device("cpu"))
        loop.to(dtype=run_dtype, device=run_device)
        return run_dtype, run_device
    if dtype is None:
        dtype = next(iter(all_dtypes)) if len(all_dtypes) == 1 else \
            TENSORLESS_DTYPE if not all_dtypes else None
    if device is None:
        device = next(iter(all_devices)) if len(all_devices) == 1 else \
            torch.device("cpu") if not all_devices else None
    bad = []
    for name, (dts, devs) in per.items():
        wrong = (dtype is None and dts) or (dtype is not None and dts - {dtype}) or \
            (device is None and devs) or (device is not None and devs - {device})
        if wrong:
            bad.append(f"{name!r} ({type(loop.blocks[name]).__name__}) holds "
                       f"{_describe(dts)} on {_describe(devs)}")
    if bad or dtype is None or device is None:
        want = f"{dtype if dtype is not None else 'one dtype'} on " \
               f"{device if device is not None else 'one device'}"
        target = dtype if dtype is not None else TENSORLESS_DTYPE
        raise ValueError(
            f"loop: the run needs every component in {want}, but " + "; ".join(bad) +
            f". Convert them (e.g. module.to({target}) or loop.to({target})), or pass "
            f"simulate(..., dtype={target}, convert=True) to convert the loop in place")
    return dtype, device
