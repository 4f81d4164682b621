"""The argument checks of the library: errors name the offending parameter and the
expected range (every number validator of the package is one of these).

``error`` lets a caller raise its own ``ValueError`` subclass (e.g. the recipe's
``RecipeError``) with the same messages.
"""

from __future__ import annotations

import math
import numbers
from typing import Any


def excerpt(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to at most ``limit`` characters (with ``...`` and the full
    length): error messages never print a huge value in full."""
    text = repr(value)
    if len(text) <= limit:
        return text
    return f"{text[:limit - 3]}... ({len(text)} characters)"


def real(name: str, value: Any, *, positive: bool = False, allow_zero: bool = False,
         error: type[ValueError] = ValueError) -> float:
    """``float(value)`` for a finite real number (not a bool or a string; a one-element
    tensor or array is taken), ``> 0`` with ``positive``, ``>= 0`` with ``positive`` and
    ``allow_zero``; otherwise ``error`` naming ``name``."""
    if not isinstance(value, numbers.Real) and hasattr(value, "item"):
        size = value.numel() if callable(getattr(value, "numel", None)) else \
            getattr(value, "size", None)
        if size == 1:  # a one-element tensor or array
            value = value.item()
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise error(f"{name}: expected a finite real number, got {value!r} "
                    f"({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v):
        raise error(f"{name}: expected a finite number, got {v}")
    if positive and not (v > 0 or allow_zero and v == 0):
        raise error(f"{name}: expected {'>= 0' if allow_zero else '> 0'}, got {v}")
    return v


def finite(name: str, value: Any) -> float:
    """:func:`real`: a finite real number."""
    return real(name, value)


def positive(name: str, value: Any) -> float:
    """:func:`real` with ``positive``: a finite number > 0."""
    return real(name, value, positive=True)


def nonnegative(name: str, value: Any, *, error: type[ValueError] = ValueError) -> float:
    """:func:`real` with ``positive`` and ``allow_zero``: a finite number >= 0."""
    return real(name, value, positive=True, allow_zero=True, error=error)


def integer(name: str, value: Any, lo: int, allow: tuple = (),
            error: type[ValueError] = ValueError) -> int:
    """``value`` unchanged when an ``int`` (not a bool) ``>= lo`` or one of ``allow``;
    otherwise ``error`` naming ``name``."""
    if value in allow and not isinstance(value, bool):
        return value
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        extra = f" (or {', '.join(map(str, allow))})" if allow else ""
        raise error(f"{name}: expected an integer >= {lo}{extra}, got {value!r}")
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
