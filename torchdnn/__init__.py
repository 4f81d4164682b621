"""torchdnn: differential neural networks for identification, observation and control.

The top-level names are imported on first use (PEP 562), so that ``import torchdnn`` and
``torchdnn --version`` / ``--help`` do not pay for importing torch. The subpackages
``sim``, ``linalg``, ``identifiers``, ``laws``, ``observers``, ``control``, ``plants``,
``data`` and ``training`` are attributes too (``torchdnn.plants.Lorenz``), imported on
first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: public name -> the module it lives in
_LAZY: dict[str, str] = {}
for _module, _names in {
    "torchdnn.sim": ("ClosedLoop", "Component", "SimulationDiverged", "Trajectory",
                     "simulate"),
    "torchdnn.sim.signals": ("Constant", "SumOfSines", "Chirp", "RandomSteps", "Piecewise"),
    "torchdnn.ode": ("odefunc", "ODEFunc"),
    "torchdnn.identifiers": ("DNNIdentifier", "MultilayerDNN", "RHONN", "RBFNetwork",
                             "Sigmoid"),
    "torchdnn.laws": ("RiccatiLaw", "DeadZoneRiccatiLaw", "SlidingModeLaw",
                      "MultilayerLaw", "SigmaModificationLaw"),
    "torchdnn.laws.base": ("identifier_wiring",),
    "torchdnn.linalg": ("solve_riccati", "solve_lyapunov"),
    "torchdnn.observers": ("DNNObserver", "HighGainObserver", "ExtendedKalmanFilter",
                           "ObserverLaw", "observer_wiring"),
    "torchdnn.control": ("DirectLinearization", "PIDController", "LQRController",
                         "Saturation"),
    "torchdnn.plants": ("Plant", "make_plant", "register_plant"),
    "torchdnn.factory": ("build_identifier", "build_law"),
    "torchdnn.training.fit": ("load_model",),  # the model of `torchdnn fit` (Lightning)
    "torchdnn.training.module": ("interp_linear",),
    "torchdnn.exporting": ("export",),
    "torchdnn.threads": ("set_threads",),
}.items():
    _LAZY.update(dict.fromkeys(_names, _module))

#: generic subpackages, attributes of the package on first use
SUBPACKAGES = ("sim", "linalg", "identifiers", "laws", "observers", "control", "plants",
               "data", "training")

__all__ = [*_LAZY, *SUBPACKAGES, "__version__"]

if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from torchdnn import (  # noqa: F401
        control,
        data,
        identifiers,
        laws,
        linalg,
        observers,
        plants,
        sim,
        training,
    )
    from torchdnn.control import (  # noqa: F401
        DirectLinearization,
        LQRController,
        PIDController,
        Saturation,
    )
    from torchdnn.exporting import export  # noqa: F401
    from torchdnn.factory import build_identifier, build_law  # noqa: F401
    from torchdnn.identifiers import (  # noqa: F401
        RHONN,
        DNNIdentifier,
        MultilayerDNN,
        RBFNetwork,
        Sigmoid,
    )
    from torchdnn.laws import (  # noqa: F401
        DeadZoneRiccatiLaw,
        MultilayerLaw,
        RiccatiLaw,
        SigmaModificationLaw,
        SlidingModeLaw,
    )
    from torchdnn.laws.base import identifier_wiring  # noqa: F401
    from torchdnn.linalg import solve_lyapunov, solve_riccati  # noqa: F401
    from torchdnn.observers import (  # noqa: F401
        DNNObserver,
        ExtendedKalmanFilter,
        HighGainObserver,
        ObserverLaw,
        observer_wiring,
    )
    from torchdnn.ode import ODEFunc, odefunc  # noqa: F401
    from torchdnn.plants import Plant, make_plant, register_plant  # noqa: F401
    from torchdnn.sim import (  # noqa: F401
        ClosedLoop,
        Component,
        SimulationDiverged,
        Trajectory,
        simulate,
    )
    from torchdnn.sim.signals import (  # noqa: F401
        Chirp,
        Constant,
        Piecewise,
        RandomSteps,
        SumOfSines,
    )
    from torchdnn.threads import set_threads  # noqa: F401
    from torchdnn.training.fit import load_model  # noqa: F401
    from torchdnn.training.module import interp_linear  # noqa: F401


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    if name in SUBPACKAGES:
        return importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module 'torchdnn' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
