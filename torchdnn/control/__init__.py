"""Controllers that wrap identifiers: direct linearisation + compensators (book ch. 6),
local-optimal control with constraints, bounded inverse-optimal control (Ricalde &
Sanchez), saturation, performance indices, references and model-free baselines."""

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import DelayBounds, SineReference, StateDerivativeSensor
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.control.baselines import LQRController, PIDController
from torchdnn.control.compensators import (
    DerivativeEstimateCompensator,
    ExactCompensator,
    LocalOptimalCompensator,
    PlantDrift,
    SlidingModeCompensator,
)
from torchdnn.control.differential_riccati import DifferentialRiccati
from torchdnn.control.inverse_optimal import BoundedInverseOptimalControl
from torchdnn.control.linearization import (
    CompensatedInput,
    DirectLinearization,
    IllConditionedError,
    InputAverage,
    regularized_pinv,
)
from torchdnn.control.observer_tracking import (
    ObserverTracker,
    StableDifferentialRiccati,
    WeightedRiccatiTerms,
    WeightRiccatiTerms,
    weight_riccati,
)
from torchdnn.control.performance import PerformanceIndex
from torchdnn.control.qp import box_constraints, project_polyhedron, solve_local_optimal_qp
from torchdnn.control.reference import (
    FilteredErrorReference,
    ReferenceModel,
    SetPointReference,
    circle_reference,
)
from torchdnn.control.saturation import Saturation

__all__ = ["AdaptiveBackstepping", "DelayBounds", "SineReference",
           "StateDerivativeSensor", "backstepping_loop", "LQRController", "PIDController",
           "DerivativeEstimateCompensator",
           "ExactCompensator", "LocalOptimalCompensator", "PlantDrift",
           "SlidingModeCompensator", "BoundedInverseOptimalControl", "CompensatedInput",
           "DirectLinearization", "IllConditionedError", "InputAverage", "regularized_pinv",
           "PerformanceIndex", "box_constraints", "project_polyhedron",
           "solve_local_optimal_qp", "FilteredErrorReference", "ReferenceModel",
           "SetPointReference", "circle_reference", "Saturation", "ObserverTracker",
           "DifferentialRiccati",
           "StableDifferentialRiccati", "WeightedRiccatiTerms", "WeightRiccatiTerms",
           "weight_riccati"]
