"""Shared parts of the two-link arm experiments (book ch. 8; the numerical choices are
in :mod:`torchdnn.studies.robot`): the arm with the configurable friction entries,
the reference ``q_d = a (1 - cos w t)``, the simulation call and the step checks."""

from __future__ import annotations

import math

from torchdnn.plants.arm import KAPPA0, TwoLinkArm
from torchdnn.runner.base import RunContext
from torchdnn.runner.schema_tables import GE0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.integrators import STABILITY_POLYNOMIALS, loop_step_factor
from torchdnn.studies.robot.controllers import JointReference
from torchdnn.threads import policy_threads

#: the config rules of the arm's friction, shared by the arm experiments
ARM_RULES = {"kappa0_last": GE0, "viscous": GE0}


# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
OBSERVER_REF_HELP = {
    "K1": "high-gain observer gain K1 (x1_hat' = x2_hat + K1 e / eps), scalar x I (-)",
    "K2": "high-gain observer gain K2 (x2_hat' = K2 e / eps^2), scalar x I (-)",
    "ref_amplitude": "amplitude a of q_d = a (1 - cos w t), per joint (rad)",
    "ref_frequency": "angular frequency w of q_d = a (1 - cos w t), per joint (rad/s)",
}
# the arm's friction data (TwoLinkArm decisions 1-2)
FRICTION_HELP = {
    "kappa0_last": "kappa0[1, 3], joint 2's Coulomb coefficient: ASSUMED, the book's entry "
                   "is illegible ('0.8 O.i') (N m)",
    "viscous": "viscous entries kappa0[0, 0], kappa0[1, 2]: the printed kappa0 has 0.8, "
               "the text's v1 = v2 = 0.4 names the same entries (--set "
               "'viscous=[0.4, 0.4]') (N m s/rad)",
}
FRICTION_DEFAULTS = {"kappa0_last": KAPPA0[1][3], "viscous": [KAPPA0[0][0], KAPPA0[1][2]]}


def arm_from_config(cfg: dict) -> TwoLinkArm:
    """The arm with the friction keys of :data:`FRICTION_DEFAULTS` applied."""
    k0 = [list(r) for r in KAPPA0]
    k0[1][3] = float(cfg["kappa0_last"])
    return TwoLinkArm(kappa0=k0, viscous=cfg["viscous"])


def simulate_arm(loop: ClosedLoop, t_end: float, cfg: dict, ctx: RunContext, batch: int = 1):
    """:meth:`RunContext.simulate` over ``(0, t_end)`` (the experiment's ``dt``,
    ``method``, ``compile``, ``record_every``; a divergence kept as a result) under one
    intra-op thread."""
    with policy_threads():  # tensors of a few dozen numbers: one thread by default
        return ctx.simulate(loop, cfg, t_span=(0.0, t_end), batch=batch)


def arm_reference(amplitude, frequency) -> JointReference:
    """``q_d = a (1 - cos w t)`` per joint (rad): starts at rest at q = 0."""
    return JointReference(amplitude, frequency, offset=amplitude, phase=-math.pi / 2)


def arm_step_factor(loop: ClosedLoop, dt: float, method: str, *, batch: int = 1,
                    velocity: float = 0.01, tol: float = 1e-4) -> tuple[float, float]:
    """:func:`~torchdnn.sim.integrators.loop_step_factor` of an arm loop (its plant named
    ``plant``) at the initial state with the joint velocities set to ``velocity`` rad/s,
    where the sign friction is differentiable. ``tol``: the default 1e-4 ignores
    rounding-level growth of near-neutral modes, e.g. 1 + 3e-6 seen for the 8.5.3 batch
    at dt = 5e-4, against 1.55 at dt = 1e-3."""
    x0 = loop.initial_state(batch)
    sl = next(s for s in loop.slots if s.signal == "plant.x")
    x0[:, sl.start + 2:sl.start + 4] = velocity
    return loop_step_factor(loop, dt, method, x0=x0, tol=tol)


def check_observer_steps(observers, dt: float, method: str) -> dict[str, float]:
    """Each high-gain observer's ``|R(dt lambda)|`` (``name -> observer.check_step(dt,
    method)``, raises for a too-large step), before any work; an adaptive ``method`` is
    refused (its error poles ~ -1/eps make it take ~1e-4 s steps)."""
    if method not in STABILITY_POLYNOMIALS:
        eps = min(o.eps for o in observers.values())
        raise ValueError(f"method={method!r}: expected a fixed-step method "
                         f"{sorted(STABILITY_POLYNOMIALS)}; the high-gain observer (eps = "
                         f"{eps:g}, error poles ~ -1/eps) makes an adaptive solver crawl, "
                         "and its step check needs a fixed step")
    return {name: o.check_step(dt, method) for name, o in observers.items()}


__all__ = ["arm_from_config", "simulate_arm", "arm_reference", "arm_step_factor",
           "check_observer_steps", "OBSERVER_REF_HELP", "FRICTION_HELP", "FRICTION_DEFAULTS"]
