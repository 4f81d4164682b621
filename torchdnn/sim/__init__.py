"""Components, closed loops and the batched simulator."""

from torchdnn.sim.component import Component, Signals, StateDict
from torchdnn.sim.loop import ClosedLoop, StateSlot
from torchdnn.sim.simulate import simulate
from torchdnn.sim.tracing import TraceFallbackWarning
from torchdnn.sim.trajectory import SimulationDiverged, Trajectory

__all__ = ["Component", "Signals", "StateDict", "ClosedLoop", "StateSlot", "simulate",
           "SimulationDiverged", "Trajectory", "TraceFallbackWarning"]
