"""What a run hands back: the recorded :class:`Trajectory`, or a
:class:`SimulationDiverged` carrying the part recorded before the state went bad."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

from torchdnn.sim.loop import ClosedLoop


class SimulationDiverged(RuntimeError):
    """The state became non-finite or exceeded ``max_abs``.

    ``time``, ``component``, ``variable``, ``index`` and ``sample`` locate the first bad
    value; ``trajectory`` holds everything recorded up to the last good record.
    """

    def __init__(self, message: str, *, time: float, component: str, variable: str,
                 index: tuple[int, ...], sample: int, value: float, trajectory: Trajectory):
        super().__init__(message)
        self.time, self.component, self.variable = time, component, variable
        self.index, self.sample, self.value = index, sample, value
        self.trajectory = trajectory


@dataclass
class Trajectory:
    """Recorded signals of a run.

    ``t``: ``(T,)``; ``signals[name]``: ``(T, B, *shape)`` for every state and output
    signal ``"component.name"``; ``final``: flat loop state ``(B, N)`` at the last step
    reached; ``status``: ``"ok"``, ``"diverged"`` or ``"interrupted"``. With
    ``on_divergence="freeze"``, ``diverged_at`` (B,) holds each sample's divergence time
    (NaN for samples that did not diverge) and their signals are NaN from then on.
    ``timings``: ``compile_s`` (time spent compiling, s), ``run_s`` (the rest of the
    integration, s), ``compiled`` (1.0 when compiled chunks ran, else 0.0), ``traced``
    and ``trace_s`` (fixed-step runs that tried a trace: 1.0 when the traced step ran, and
    the time spent recording it, s) and, for the adaptive methods, ``rhs_calls``.
    """

    t: Tensor
    signals: dict[str, Tensor]
    final: Tensor
    loop: ClosedLoop
    status: str = "ok"
    message: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    diverged_at: Tensor | None = None

    def __getitem__(self, name: str) -> Tensor:
        try:
            return self.signals[name]
        except KeyError:
            raise KeyError(f"no signal {name!r}; recorded: {sorted(self.signals)}") from None

    def final_state(self) -> dict[str, dict[str, Tensor]]:
        """States at the end of the run, per component (e.g. learned weights)."""
        return self.loop.unpack(self.final)
