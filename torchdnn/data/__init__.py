"""Datasets from simulated plants: recipes, generation, trajectory windows.

The names below are imported on first use (PEP 562): the windows need Lightning, which
the command line's ``data`` commands do not import.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchdnn.lazy import lazy_face

__all__, __getattr__, __dir__ = lazy_face(__name__, {
    "torchdnn.data.recipe": ("Recipe", "RecipeError", "load_recipe", "validate_recipe"),
    "torchdnn.data.generate": ("DatasetError", "GenerationFailed", "LoadedDataset",
                               "generate_dataset", "load_dataset", "ensure_dataset"),
    "torchdnn.data.importer": ("import_records",),
    "torchdnn.data.record_checks": ("RecordError",),
    "torchdnn.data.io_records": ("import_io_records",),
    "torchdnn.data.windows": ("Normalization", "TrajectoryWindows", "WindowDataModule"),
})

if TYPE_CHECKING:
    from torchdnn.data.generate import (  # noqa: F401
        DatasetError,
        GenerationFailed,
        LoadedDataset,
        ensure_dataset,
        generate_dataset,
        load_dataset,
    )
    from torchdnn.data.importer import import_records  # noqa: F401
    from torchdnn.data.io_records import import_io_records  # noqa: F401
    from torchdnn.data.recipe import (  # noqa: F401
        Recipe,
        RecipeError,
        load_recipe,
        validate_recipe,
    )
    from torchdnn.data.record_checks import RecordError  # noqa: F401
    from torchdnn.data.windows import (  # noqa: F401
        Normalization,
        TrajectoryWindows,
        WindowDataModule,
    )

