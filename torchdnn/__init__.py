"""torchdnn: differential neural networks for identification, observation and control.

The top-level names are imported on first use (PEP 562), so that ``import torchdnn`` and
``torchdnn --version`` / ``--help`` do not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {name: "torchdnn.sim" for name in
         ("ClosedLoop", "Component", "SimulationDiverged", "Trajectory", "simulate")}
_LAZY["load_model"] = "torchdnn.training.fit"  # the model of `torchdnn fit` (Lightning)
__all__ = [*_LAZY, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'torchdnn' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
