"""Argument checks whose errors name the offending parameter and the expected range."""

from __future__ import annotations

import math


def finite(name: str, value: float) -> float:
    """``float(value)``, or a ``ValueError`` naming ``name`` if it is not finite."""
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name}: expected a finite number, got {value}")
    return value


def positive(name: str, value: float) -> float:
    """``float(value)``, or a ``ValueError`` naming ``name`` unless finite and > 0."""
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected a finite positive number, got {value}")
    return value


def finite_tensor(name: str, value):
    """``value`` (a tensor or anything ``torch.as_tensor`` takes) unchanged, or a
    ``ValueError`` naming ``name`` when an entry is NaN or infinite.

    Called wherever a matrix parameter enters, before any eigenvalue routine: LAPACK's
    ``geev`` on a non-finite matrix hangs or crashes the process instead of raising."""
    import torch

    t = value if isinstance(value, torch.Tensor) else torch.as_tensor(value)
    if (t.dtype.is_floating_point or t.dtype.is_complex) and t.numel():
        with torch.no_grad():
            bad = ~torch.isfinite(t.detach())
            if bool(bad.any()):
                idx = [tuple(i) for i in torch.nonzero(bad).tolist()][:5]
                where = f" at index {idx[0]}" if t.dim() and len(idx) == 1 else \
                    (f" at indices {idx}" if t.dim() else "")
                first = t.detach()[bad].flatten()[0].item()
                raise ValueError(f"{name}: expected finite entries, got {first}{where}")
    return value
