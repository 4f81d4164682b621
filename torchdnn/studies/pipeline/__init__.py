"""The end-to-end pipeline: generate data, train an identifier, adapt it on line and track.

:func:`tracking_loop` is the neuro tracking loop of a trained model with a user's plant.
"""

from torchdnn.studies.pipeline.tracking import tracking_loop

__all__ = ["tracking_loop"]
