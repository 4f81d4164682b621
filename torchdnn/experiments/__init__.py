"""Named, runnable reproductions of the source documents' simulation studies.

Every module of this package that registers experiments with
:func:`~torchdnn.experiments.base.experiment` is discovered by :func:`load_all`. The names
below are imported from :mod:`torchdnn.experiments.base` on first use, so that the light
command-line modules of this package (``sweep_cli``) do not import torch.
"""

from __future__ import annotations

import importlib
import pkgutil
from typing import Any

_BASE_NAMES = ("EXPERIMENTS", "ExperimentResult", "RunContext", "experiment",
               "get_experiment", "run_experiment")
__all__ = [*_BASE_NAMES, "load_all"]

_SKIP = {"base", "sweep_cli"}


def __getattr__(name: str) -> Any:
    if name in _BASE_NAMES:
        return getattr(importlib.import_module(f"{__name__}.base"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load_all() -> dict:
    """Import every experiment module (once) and return the registry."""
    for info in pkgutil.iter_modules(__path__):
        if info.name not in _SKIP:
            importlib.import_module(f"{__name__}.{info.name}")
    return importlib.import_module(f"{__name__}.base").EXPERIMENTS
