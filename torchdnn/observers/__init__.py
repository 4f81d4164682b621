"""State observers: the DNN (Luenberger + delay term) observer and its chain form, the
high-gain observer, the extended Kalman filter (a model-based reference) as loop
components (the ozonation neuro-observer is in :mod:`torchdnn.studies.ozonation`)."""

from torchdnn.observers.chain import chain_gains, output_bandwidth  # noqa: F401
from torchdnn.observers.dnn_observer import (  # noqa: F401
    DNNObserver,
    MeasurementNoise,
    observer_wiring,
)
from torchdnn.observers.ekf import ExtendedKalmanFilter  # noqa: F401
from torchdnn.observers.high_gain import HighGainObserver  # noqa: F401
from torchdnn.observers.law import (  # noqa: F401
    ObserverDesign,
    ObserverLaw,
    observer_riccati,
    pseudo_inverse,
    quasi_static_inverse,
)
from torchdnn.sim.integrators import StiffStepError  # noqa: F401

__all__ = ["DNNObserver", "MeasurementNoise", "observer_wiring", "ExtendedKalmanFilter",
           "HighGainObserver", "StiffStepError", "ObserverDesign", "ObserverLaw",
           "observer_riccati", "pseudo_inverse", "quasi_static_inverse", "chain_gains",
           "output_bandwidth"]
