"""The pipeline's progress report (:mod:`torchdnn.studies.pipeline.experiments`): a header and a
closing line per stage, and the time-left estimate from the work the config asks for."""

from __future__ import annotations

import math
import time

STAGES = ("dataset", "training", "evaluation", "adaptation", "tracking")


class Talker:
    """The main job's voice (stdout, flushed): a header per stage, a closing line per stage
    with its own duration, the elapsed time and, once a stage has shown how fast this
    machine is, an estimate of the time left (:meth:`estimate`)."""

    def __init__(self, total: int, quiet: bool = False):
        self.total, self.quiet, self.t0 = total, quiet, time.perf_counter()
        self.stage, self.started = "", self.t0
        self.durations: dict[str, float] = {}
        self.work: dict[str, float] = {}  # predicted seconds per stage (set by the job)

    def header(self, i: int, name: str, what: str) -> None:
        self.end()
        self.stage, self.started = name, time.perf_counter()
        if not self.quiet:
            print(f"\n== [{i}/{self.total}] {name}: {what}", flush=True)

    def end(self) -> None:
        """Close the running stage: ``-- training took 21.3 s (elapsed 24 s, about 18 s
        left)``."""
        if not self.stage or self.stage in self.durations:
            return
        now = time.perf_counter()
        self.durations[self.stage] = now - self.started
        left = self.estimate()
        if not self.quiet:
            est = f", about {left:.0f} s left" if left is not None and left > 0.5 else ""
            print(f"   -- {self.stage} took {self.durations[self.stage]:.1f} s (elapsed "
                  f"{now - self.t0:.0f} s{est})", flush=True)

    def estimate(self) -> float | None:
        """Seconds left: the predicted cost of the stages to come (``work``, quiet-machine
        seconds) scaled by how much longer than predicted the finished stages took;
        ``None`` before a predicted stage has finished."""
        done = [k for k in self.durations if self.work.get(k, 0) > 0]
        if not done:
            return None
        speed = sum(self.durations[k] for k in done) / sum(self.work[k] for k in done)
        return speed * sum(v for k, v in self.work.items() if k not in self.durations)

    def say(self, line: str) -> None:
        if not self.quiet:
            print(f"   {line}", flush=True)


#: quiet-machine seconds (one intra-op thread, 2-core machine) per unit of work of each
#: stage, for the time-left estimate of :class:`Talker`: a training step (batch of
#: windows, forward + backward), an adaptation step, a tracking step of one loop
STAGE_COST = {"train_step": 0.04, "adapt_step": 8e-4, "track_step": 8e-4}


def _batches(cfg: dict, ds) -> int:
    """Training batches per epoch of the DNN (windows of the train split / batch size)."""
    N, T = ds["train"]["y"].shape[:2]
    return math.ceil(N * len(range(0, T - cfg["window"], cfg["stride"])) / cfg["batch_size"])


def mlp_training_seconds(cfg: dict, ds) -> float:
    """Predicted quiet-machine seconds of the MLP baseline's training (0 without it)."""
    if "mlp" not in cfg["baselines"]:
        return 0.0
    return (cfg["mlp_epochs"] * _batches(cfg, ds) * cfg["batch_size"] / cfg["mlp_batch_size"]
            * STAGE_COST["train_step"])


def predicted_seconds(cfg: dict, ds) -> dict[str, float]:
    """Predicted quiet-machine seconds of the stages after the dataset (:data:`STAGE_COST`
    times the work the config asks for: epochs x batches, integration steps)."""
    c = STAGE_COST
    return {"training": cfg["max_epochs"] * _batches(cfg, ds) * c["train_step"],
            "evaluation": mlp_training_seconds(cfg, ds) + 0.5,
            "adaptation": cfg["adapt_t_end"] / cfg["adapt_dt"] * c["adapt_step"],
            "tracking": (5 * cfg["track_t_end"] / cfg["track_dt"] * c["track_step"]
                         if cfg["tracking"] else 0.0)}


__all__ = ["STAGES", "Talker", "STAGE_COST", "mlp_training_seconds", "predicted_seconds"]
