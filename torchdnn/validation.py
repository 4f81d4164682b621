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
