"""The batch of a run from ``batch=``, ``x0`` and the state ``overrides`` of
:func:`torchdnn.simulate`: where they agree it is inferred, otherwise refused naming the
ones that disagree."""

from __future__ import annotations

from collections.abc import Mapping

import torch


def override_batches(loop, overrides: Mapping[str, object]) -> dict[str, int]:
    """``"comp.state" -> B`` for every override given batched, i.e. as
    ``(B, *per-sample shape)`` (a per-sample value says nothing about the batch)."""
    shapes = {s.signal: tuple(s.shape) for s in loop.slots}
    out: dict[str, int] = {}
    for name, value in overrides.items():
        shape = shapes.get(name)
        if shape is None:
            continue  # an unknown state: the loop's own check names it
        v = torch.as_tensor(value)
        if v.dim() == len(shape) + 1 and tuple(v.shape[1:]) == shape:
            out[name] = int(v.shape[0])
    return out


def infer_batch(loop, batch: int | None, x0, overrides: Mapping[str, object]) -> int | None:
    """The run's batch: ``batch`` if given, else that of ``x0`` (B, N), else the one the
    batched ``overrides`` share (None: no information, a batch of 1). A ``ValueError``
    names ``batch`` and the overrides whose batches differ."""
    if x0 is not None:
        return batch  # x0's own checks compare it with batch
    found = override_batches(loop, overrides)
    sizes = set(found.values())
    if batch is not None:
        sizes.add(int(batch))
    if len(sizes) > 1:
        parts = ([f"batch={batch}"] if batch is not None else []) + \
            [f"overrides[{k!r}] holds {b} samples" for k, b in found.items()]
        raise ValueError("batch, overrides: the batch sizes disagree: " + ", ".join(parts) +
                         "; give every batched override the same first dimension (or a "
                         "per-sample value, shared by the batch)")
    return next(iter(sizes)) if sizes else None
