"""Gradient (off-line) training of identifiers: Lightning module, baselines, evaluation.

The names below are imported on first use (PEP 562): Lightning is imported only by the
code that needs it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchdnn.lazy import lazy_face

__all__, __getattr__, __dir__ = lazy_face(__name__, {
    "torchdnn.training.fit": ("fit_dataset", "load_model"),
    "torchdnn.training.module": ("IdentifierModule", "ObservedIdentifier", "interp_linear",
                                 "integrate", "predict_outputs"),
    "torchdnn.training.baselines": ("LinearStateSpace", "MLPODE"),
    "torchdnn.training.evaluate": ("fit_metrics", "free_run", "evaluate_models"),
})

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

