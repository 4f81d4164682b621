"""Distillation column (book ch. 10): identification, neuro control and the PI baseline;
the experiments column-openloop, column-identification and column-control."""

from torchdnn.studies.column.control import (
    ColumnLearningLaw,
    ColumnLocalOptimal,
    DecentralisedPI,
    column_identifier,
)

__all__ = ["ColumnLearningLaw", "ColumnLocalOptimal", "DecentralisedPI", "column_identifier"]
