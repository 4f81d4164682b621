"""Gradient (off-line) training of identifiers: Lightning module, baselines, evaluation.

The names below are imported on first use (PEP 562): Lightning is imported only by the
code that needs it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_LAZY: dict[str, str] = {}
for _module, _names in {
    "torchdnn.training.fit": ("fit_dataset", "load_model"),
    "torchdnn.training.module": ("IdentifierModule", "ObservedIdentifier", "interp_linear",
                                 "integrate", "predict_outputs"),
    "torchdnn.training.baselines": ("LinearStateSpace", "MLPODE"),
    "torchdnn.training.evaluate": ("fit_metrics", "free_run", "evaluate_models"),
}.items():
    _LAZY.update(dict.fromkeys(_names, _module))

__all__ = list(_LAZY)

if TYPE_CHECKING:
    from torchdnn.training.baselines import MLPODE, LinearStateSpace  # noqa: F401
    from torchdnn.training.evaluate import (  # noqa: F401
        evaluate_models,
        fit_metrics,
        free_run,
    )
    from torchdnn.training.fit import fit_dataset, load_model  # noqa: F401
    from torchdnn.training.module import (  # noqa: F401
        IdentifierModule,
        ObservedIdentifier,
        integrate,
        interp_linear,
        predict_outputs,
    )


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
