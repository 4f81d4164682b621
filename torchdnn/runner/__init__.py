"""The experiment runner: the registry of named experiments, the run contract
(:mod:`~torchdnn.runner.base`), the config schema, sweeps and the TensorBoard writer.

No experiment lives here: the studies register theirs with
:func:`~torchdnn.runner.base.experiment`, and :func:`load_all` imports every module of the
packages named in :data:`EXPERIMENT_PACKAGES` (by default :mod:`torchdnn.studies`; append
your own package's name to run its experiments through ``torchdnn run``). The names below
are imported from :mod:`torchdnn.runner.base` on first use, so that the light
command-line modules of this package (``sweep_cli``) do not import torch.
"""

from __future__ import annotations

import importlib
import pkgutil

from torchdnn.lazy import lazy_face

_base_names, __getattr__, __dir__ = lazy_face(__name__, {f"{__name__}.base": (
    "EXPERIMENTS", "ExperimentResult", "RunContext", "experiment", "get_experiment",
    "run_experiment")})
__all__ = [*_base_names, "EXPERIMENT_PACKAGES", "load_all"]

#: packages whose modules (all of them, sub-packages included) register experiments
EXPERIMENT_PACKAGES: list[str] = ["torchdnn.studies"]


def load_all() -> dict:
    """Import every module of :data:`EXPERIMENT_PACKAGES` (once) and return the registry."""
    for package in EXPERIMENT_PACKAGES:
        root = importlib.import_module(package)
        for info in pkgutil.walk_packages(root.__path__, prefix=f"{package}."):
            importlib.import_module(info.name)
    return importlib.import_module(f"{__name__}.base").EXPERIMENTS
