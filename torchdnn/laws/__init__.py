"""On-line learning laws: components whose states are the weights they learn."""

from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw, dead_zone_radius
from torchdnn.laws.least_squares import LeastSquaresLaw, least_squares_closed_form
from torchdnn.laws.monitoring import rise_fraction
from torchdnn.laws.multilayer import MultilayerLaw
from torchdnn.laws.projection import SigmaModificationLaw, sigma_modification
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw

__all__ = ["RiccatiLaw", "DeadZoneRiccatiLaw", "dead_zone_radius", "SigmaModificationLaw",
           "sigma_modification", "MultilayerLaw", "SlidingModeLaw", "LeastSquaresLaw",
           "least_squares_closed_form", "rise_fraction"]
