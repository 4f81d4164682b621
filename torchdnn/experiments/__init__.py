"""Named, runnable reproductions of the source documents' simulation studies.

Every module of this package that registers experiments with
:func:`~torchdnn.experiments.base.experiment` is discovered by :func:`load_all`.
"""

import importlib
import pkgutil

from torchdnn.experiments.base import (
    EXPERIMENTS,
    ExperimentResult,
    RunContext,
    experiment,
    get_experiment,
    run_experiment,
)

__all__ = ["EXPERIMENTS", "ExperimentResult", "RunContext", "experiment", "get_experiment",
           "run_experiment", "load_all"]

_SKIP = {"base", "plotting"}


def load_all() -> dict:
    """Import every experiment module (once) and return the registry."""
    for info in pkgutil.iter_modules(__path__):
        if info.name not in _SKIP:
            importlib.import_module(f"{__name__}.{info.name}")
    return EXPERIMENTS
