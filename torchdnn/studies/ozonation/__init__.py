"""Ozonation (book ch. 9): observability, the differential neuro-observer, the rate-constant
estimation from the outlet gas; the experiments ozonation-openloop and ozonation-estimation."""

from torchdnn.studies.ozonation.observer import (
    ObservabilityError,
    OzonationNeuroObserver,
    RateRegressor,
    check_observability,
    neuro_observer_riccati,
)

__all__ = ["ObservabilityError", "OzonationNeuroObserver", "RateRegressor",
           "check_observability", "neuro_observer_riccati"]
