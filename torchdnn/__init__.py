"""torchdnn: differential neural networks for identification, observation and control.

The top-level names are imported on first use (PEP 562), so that ``import torchdnn`` and
``torchdnn --version`` / ``--help`` do not pay for importing torch. The subpackages
``sim``, ``linalg``, ``identifiers``, ``laws``, ``observers``, ``control``, ``plants``,
``data`` and ``training`` are attributes too (``torchdnn.plants.Lorenz``), imported on
first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchdnn.lazy import lazy_face

__version__ = "0.1.0"

#: generic subpackages, attributes of the package on first use
SUBPACKAGES = ("sim", "linalg", "identifiers", "laws", "observers", "control", "plants",
               "data", "training")

# defining module -> its public names
_public, __getattr__, __dir__ = lazy_face(__name__, {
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
}, subpackages=SUBPACKAGES, cache=True)
__all__ = [*_public, "__version__"]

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

