"""State observers: the DNN (Luenberger + delay term) observer, the high-gain observer and
the ozonation neuro-observer, as loop components."""

from torchdnn.observers.dnn_observer import (  # noqa: F401
    DNNObserver,
    MeasurementNoise,
    observer_wiring,
)
from torchdnn.observers.high_gain import HighGainObserver, StiffStepError  # noqa: F401
from torchdnn.observers.law import (  # noqa: F401
    ObserverDesign,
    ObserverLaw,
    observer_riccati,
    pseudo_inverse,
)
from torchdnn.observers.ozonation import (  # noqa: F401
    ObservabilityError,
    OzonationNeuroObserver,
    RateRegressor,
    check_observability,
    neuro_observer_riccati,
)
