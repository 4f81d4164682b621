"""Input checks of the distillation column
(:class:`~torchdnn.plants.distillation.DistillationColumn`): the nominal flows and the
initial mole fractions, before any work."""

from __future__ import annotations

import math

import torch

#: tolerance on each stage's mole fractions summing to 1 (x0 of the column)
FRACTION_SUM_TOL = 1e-6


def check_flows(name: str, value) -> None:
    """``u_nominal`` = (R_L, R_V) or ``feed_nominal`` = (L_f, V_f): two finite flows
    > 0 mol/s (a negative reflux makes the run "diverge" at once)."""
    labels = {"u_nominal": ("R_L", "R_V"), "feed_nominal": ("L_f", "V_f")}[name]
    v = torch.as_tensor(value, dtype=torch.float64)
    if v.shape != (2,):
        raise ValueError(f"{name}: expected 2 flows {labels} (mol/s), got shape "
                         f"{tuple(v.shape)}")
    for label, f in zip(labels, v.tolist(), strict=True):
        if not (math.isfinite(f) and f > 0):
            raise ValueError(f"{label} ({name}): expected a finite flow > 0 mol/s, got {f}")


def check_fractions(x0, stages: int) -> None:
    """``x0`` (75,) or (B, 75): mole fractions in [0, 1], each stage's 5 summing to 1
    (within :data:`FRACTION_SUM_TOL`)."""
    x = torch.as_tensor(x0, dtype=torch.float64)
    if x.shape[-1:] != (stages * 5,) or x.dim() > 2:
        raise ValueError(f"x0: expected ({stages * 5},) or (B, {stages * 5}) mole fractions "
                         f"(stage-major, 5 per stage), got shape {tuple(x.shape)}")
    x = x.reshape(-1, stages, 5)
    if not bool(torch.isfinite(x).all()) or bool((x < 0).any()) or bool((x > 1).any()):
        raise ValueError("x0: expected mole fractions in [0, 1]")
    err = (x.sum(-1) - 1).abs()
    if float(err.max()) > FRACTION_SUM_TOL:
        b, i = divmod(int(err.argmax()), stages)
        raise ValueError(f"x0: the 5 mole fractions of each stage must sum to 1; stage "
                         f"{i + 1} of sample {b} sums to {float(x[b, i].sum()):.6g}")
