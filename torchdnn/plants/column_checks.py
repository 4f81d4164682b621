"""Input checks of the distillation column
(:class:`~torchdnn.plants.distillation.DistillationColumn`): the nominal flows and the
initial mole fractions, before any work, and the flows of each right-hand side evaluation."""

from __future__ import annotations

import math

import torch

from torchdnn.plants.column_data import InfeasibleOperation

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


def check_operating_inputs(t, RL, RV, FL, FV) -> None:
    """Reflux and boil-up > 0, feeds >= 0 mol/s (B,) at time ``t``, else
    :class:`~torchdnn.plants.column_data.InfeasibleOperation` naming the flow and sample."""
    for name, v, strict in (("R_L (reflux, u[0])", RL, True), ("R_V (boil-up, u[1])", RV, True),
                            ("L_f (liquid feed)", FL, False), ("V_f (vapour feed)", FV, False)):
        bad = ~(v > 0) if strict else ~(v >= 0)
        if bool(bad.any()):
            sample = int(torch.nonzero(bad)[0])
            raise InfeasibleOperation(
                f"{name} = {float(v[sample]):.6g} mol/s is not "
                f"{'positive' if strict else 'non-negative'} at t = {float(t):.6g} s in "
                f"sample {sample}", balance=name.split()[0], time=float(t), sample=sample,
                value=float(v[sample]))

def check_flow_solution(t, info, Vi, Li, D, Bf) -> None:
    """The flow system 10.12 solved (``info`` 0) and every flow positive, else raise."""
    if bool((info != 0).any()):
        sample = int(torch.nonzero(info)[0])
        raise InfeasibleOperation(
            f"flow system A Phi = B (book 10.12) is singular at t = {float(t):.6g} s in "
            f"sample {sample}", balance="10.12", time=float(t), sample=sample,
            value=math.nan)
    check_positive_flows(t, Vi, Li, D, Bf)

def check_positive_flows(t, Vi, Li, D, Bf) -> None:
    """Distillate ``D``, bottoms ``Bf`` (B,) and the stage flows ``Vi``, ``Li`` (B, n - 2)
    mol/s all > 0, else :class:`~torchdnn.plants.column_data.InfeasibleOperation`."""
    checks = [(D, "distillate D = V_2 - R_L (total balance of the condenser)", "D"),
              (Bf, "bottoms B = L_{n-1} - R_V (total balance of the reboiler)", "B")]
    for v, what, short in checks:
        bad = ~(v > 0)
        if bool(bad.any()):
            s = int(torch.nonzero(bad)[0])
            raise InfeasibleOperation(
                f"infeasible operation at t = {float(t):.6g} s, sample {s}: {what} = "
                f"{float(v[s]):.6g} mol/s <= 0 (in the ideal case D, B > 0 needs "
                "R_L + L_f > R_V > R_L - V_f)", balance=short, time=float(t), sample=s,
                value=float(v[s]))
    for v, what in ((Vi, "V"), (Li, "L")):
        bad = ~(v > 0)
        if bool(bad.any()):
            s, r = (int(i) for i in torch.nonzero(bad)[0])
            eq = "energy balance 10.9" if what == "V" else "holdup balance 10.10"
            raise InfeasibleOperation(
                f"infeasible operation at t = {float(t):.6g} s, sample {s}: {what}_{r + 2} "
                f"= {float(v[s, r]):.6g} mol/s <= 0 (flows from the {eq} of stage "
                f"{r + 2}, system 10.12)", balance=f"{what}_{r + 2}", time=float(t),
                sample=s, value=float(v[s, r]))
