"""torchdnn: differential neural networks for identification, observation and control."""

from torchdnn.sim import ClosedLoop, Component, SimulationDiverged, Trajectory, simulate

__version__ = "0.1.0"
__all__ = ["ClosedLoop", "Component", "SimulationDiverged", "Trajectory", "simulate",
           "__version__"]
