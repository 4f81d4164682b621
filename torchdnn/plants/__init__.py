"""Simulated plants (the "unknown" systems), discoverable by name with :func:`make_plant`."""

from torchdnn.plants.base import PLANTS, Plant, make_plant, register_plant
from torchdnn.plants.chaotic import Chua, Duffing, DuffingReference, Lorenz, ModifiedVanDerPol

__all__ = ["PLANTS", "Plant", "make_plant", "register_plant", "Lorenz", "Duffing", "Chua",
           "ModifiedVanDerPol", "DuffingReference"]
