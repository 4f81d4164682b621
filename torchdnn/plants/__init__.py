"""Simulated plants (the "unknown" systems), discoverable by name with :func:`make_plant`."""

from torchdnn.plants.arm import TwoLinkArm
from torchdnn.plants.base import PLANTS, Plant, make_plant, register_plant
from torchdnn.plants.chaotic import Chua, Duffing, DuffingReference, Lorenz, ModifiedVanDerPol
from torchdnn.plants.delay import GeExamplePlant, StrictFeedbackDelayPlant, delay_loop
from torchdnn.plants.distillation import DistillationColumn
from torchdnn.plants.ozonation import OzonationMeasurement, OzonationReactor

__all__ = ["PLANTS", "Plant", "make_plant", "register_plant", "Lorenz", "Duffing", "Chua",
           "ModifiedVanDerPol", "DuffingReference", "TwoLinkArm", "OzonationReactor",
           "OzonationMeasurement", "StrictFeedbackDelayPlant", "GeExamplePlant", "delay_loop",
           "DistillationColumn"]
