"""Riccati and Lyapunov equations in the source's sign convention
(see ``docs/theory/riccati.md``)."""

from .lyapunov import solve_lyapunov
from .riccati import (
    RiccatiError,
    check_riccati_conditions,
    riccati_residual,
    riccati_rhs,
    solve_riccati,
)

__all__ = [
    "RiccatiError",
    "check_riccati_conditions",
    "riccati_residual",
    "riccati_rhs",
    "solve_lyapunov",
    "solve_riccati",
]
