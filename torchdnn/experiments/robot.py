"""Two-link robot manipulator (book ch. 8): PD + high-gain observer + RBF compensation
(8.5.3), the high-gain observer's eps scaling (8.12, Theorem 8.1), DNN identification
(8.5.1) and neuro control (8.5.2).

Numerical choices shared by the arm experiments (all fixed-step RK4):

* The book's PD gains Kd = diag(60, 80) N m s/rad make the arm's velocity loop fast: the
  eigenvalues of ``M(q)^-1 Kd`` reach about 2300 1/s (``M22 = m2 a2^2 = 0.204 kg m^2``),
  so RK4 needs ``dt < 2.785 / 2300 = 1.2e-3 s`` even without an observer. dt = 1e-3 s.
* The book states no observer gains K1, K2, but its printed P and Q of 8.5.3 solve
  8.49 exactly for ``K1 = K2 = 10`` (:func:`~torchdnn.control.robot.
  book_observer_matrices`), the default of ``robot-pd-observer-rbf`` (error poles
  ``-1.13 / eps``, ``-8.87 / eps`` = -376, -2958 1/s at eps = 0.003; stable in the loop).
  With ``K1 = 2, K2 = 1`` (double pole ``-1 / eps = -333 1/s``) the PD loop closed
  through ``x2_hat`` is unstable (bursts to 40 rad/s at t ~ 0.45 s in our runs).
  ``K1 = 10, K2 = 25`` (a double pole at ``-5 / eps = -1667 1/s``, the earlier default
  and still that of :func:`pd_observer_rbf_loop`) is stable too. The linearised closed
  loop (Jacobian of the whole loop at the start) has poles down to about -3100 1/s: RK4
  is unstable there at dt = 1e-3 s (|R| = 1.55) and stable at dt = 5e-4 s, the default
  of ``robot-pd-observer-rbf``. Both checks run before simulating: the observer's own
  modes by
  :meth:`HighGainObserver.check_step` (raises :class:`StiffStepError`) and the loop's by
  :func:`loop_step_factor` (raises as well when ``|R(dt lambda)| > 1``).
* The reference starts at rest at the initial state, ``q_d = a (1 - cos w t)``: a jump of
  the reference makes the high-gain loop kick (the peaking of high-gain observers).
* 8.5.2 (``robot-neuro-control``): the book's first-order network runs on the filtered
  variable ``theta = q' + Lambda_s q`` with the torque ``tau = M(q) v`` (see
  :func:`neuro_control_loop` for the derivation); one book step = ``step_time`` =
  2 ms, RK4 with dt = 6 ms (3 book steps; the results change by < 1 % for dt = 2-6 ms
  except the sliding compensator's, whose chattering scales with dt).
"""

from __future__ import annotations

import json
import math

import torch

from torchdnn.control.robot import (
    BOOK_P,
    KD_BOOK,
    KP_BOOK,
    ComputedTorque,
    JointReference,
    PDController,
    RBFCompensator,
    observer_eps_bound,
    remark87_dead_zone,
)
from torchdnn.experiments.base import ExperimentResult, RunContext, experiment
from torchdnn.identifiers.activations import Sigmoid
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw
from torchdnn.metrics import rms
from torchdnn.observers.high_gain import (
    STABILITY_POLYNOMIALS,
    HighGainObserver,
    StiffStepError,
    stability_factor,
)
from torchdnn.plants.arm import KAPPA0, TwoLinkArm
from torchdnn.plotting import compare_states, plot_signals
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.blocks import SampleSelect
from torchdnn.sim.component import Component
from torchdnn.sim.signals import SumOfSines
from torchdnn.threads import policy_threads

PD_VARIANTS = ("pd", "pd_rbf", "pd_rbf_hgo", "computed_torque")

# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``)
_OBSERVER_REF_HELP = {
    "K1": "high-gain observer gain K1 (x1_hat' = x2_hat + K1 e / eps), scalar x I (-)",
    "K2": "high-gain observer gain K2 (x2_hat' = K2 e / eps^2), scalar x I (-)",
    "ref_amplitude": "amplitude a of q_d = a (1 - cos w t), per joint (rad)",
    "ref_frequency": "angular frequency w of q_d = a (1 - cos w t), per joint (rad/s)",
}
# the arm's friction data (TwoLinkArm decisions 1-2)
_FRICTION_HELP = {
    "kappa0_last": "kappa0[1, 3], joint 2's Coulomb coefficient: ASSUMED, the book's entry "
                   "is illegible ('0.8 O.i') (N m)",
    "viscous": "viscous entries kappa0[0, 0], kappa0[1, 2]: the printed kappa0 has 0.8, "
               "the text's v1 = v2 = 0.4 names the same entries (--set "
               "'viscous=[0.4, 0.4]') (N m s/rad)",
}
_FRICTION_DEFAULTS = {"kappa0_last": KAPPA0[1][3], "viscous": [KAPPA0[0][0], KAPPA0[1][2]]}


def arm_from_config(cfg: dict) -> TwoLinkArm:
    """The arm with the friction keys of :data:`_FRICTION_DEFAULTS` applied."""
    k0 = [list(r) for r in KAPPA0]
    k0[1][3] = float(cfg["kappa0_last"])
    return TwoLinkArm(kappa0=k0, viscous=cfg["viscous"])


def _simulate(loop: ClosedLoop, t_end: float, cfg: dict, ctx: RunContext, batch: int = 1):
    """``simulate`` over ``(0, t_end)`` with the experiment's ``dt``, ``method`` and
    ``record_every``, one intra-op thread, a divergence kept as a result."""
    with policy_threads():  # tensors of a few dozen numbers: one thread by default
        return simulate(loop, (0.0, t_end), cfg["dt"], method=cfg["method"], batch=batch,
                        record_every=cfg["record_every"], progress=ctx.progress,
                        dtype=ctx.dtype, device=ctx.device, on_divergence="return")


def arm_reference(amplitude, frequency) -> JointReference:
    """``q_d = a (1 - cos w t)`` per joint (rad): starts at rest at q = 0."""
    return JointReference(amplitude, frequency, offset=amplitude, phase=-math.pi / 2)


def pd_observer_rbf_loop(variants=PD_VARIANTS, *, eps: float = 0.003, K1=10.0, K2=25.0,
                         Kp=KP_BOOK, Kd=KD_BOOK, Kw: float = 200.0, Kv: float = 5.0,
                         width: float = 1.5, dead_zone: float = 0.01, d: float = 0.5,
                         rbf_input: str = "state", ct_Kp: float = 100.0, ct_Kd: float = 20.0,
                         ref_amplitude=(0.5, 0.4), ref_frequency=(1.0, 1.3),
                         w_taylor: str = "none", l: float = 0.0, Lambda3=1.0, P=None,
                         plant: TwoLinkArm | None = None) -> ClosedLoop:
    """The four controllers of 8.5.3 as one batch (sample b runs ``variants[b]``):

    * ``pd``: ``u = -Kp (q - q_d) - Kd (q' - q'_d)`` (measured velocity);
    * ``pd_rbf``: + ``W Phi(V z)`` learned by 8.30 (measured velocity);
    * ``pd_rbf_hgo``: velocity from the high-gain observer, 8.42 with the law 8.50;
    * ``computed_torque``: the exact-model baseline.

    Every sample carries the same blocks; :class:`SampleSelect` picks per sample the
    velocity (``plant.x`` or ``hgo.x_hat``), whether ``tau_c`` is applied and which
    controller drives the plant, so the variants share each simulator step.
    ``w_taylor``, ``l``, ``Lambda3``, ``P``: the printed terms of 8.30 / 8.50 and the
    observer's Lyapunov matrix (:class:`RBFCompensator`); ``dead_zone``: the band.
    """
    variants = tuple(variants)
    bad = set(variants) - set(PD_VARIANTS)
    if bad:
        raise ValueError(f"variants: unknown {sorted(bad)}; expected from {PD_VARIANTS}")
    arm = plant if plant is not None else TwoLinkArm()
    hgo_mask = [v == "pd_rbf_hgo" for v in variants]
    comps = {
        "plant": arm,
        "ref": arm_reference(ref_amplitude, ref_frequency),
        "hgo": HighGainObserver(2, K1=K1, K2=K2, eps=eps, y_index=(0, 1)),
        "vel": SampleSelect(hgo_mask),
        "eobs": SampleSelect(hgo_mask),
        "rbf": RBFCompensator(2, N=10, Kw=Kw, Kv=Kv, width=width, dead_zone=dead_zone,
                              rbf_input=rbf_input, velocity_free=True, inertia=arm.inertia,
                              eps=eps, K1=K1, K2=K2, P=P, d=d, w_taylor=w_taylor, l=l,
                              Lambda3=Lambda3),
        "comp": SampleSelect([v in ("pd_rbf", "pd_rbf_hgo") for v in variants]),
        "pd": PDController(2, Kp=Kp, Kd=Kd),
        "ct": ComputedTorque(arm, Kp=ct_Kp, Kd=ct_Kd),
        "ctl": SampleSelect([v == "computed_torque" for v in variants]),
    }
    wiring = {
        "hgo.y": "plant.x", "vel.a": "hgo.x_hat", "vel.b": "plant.x", "eobs.a": "hgo.e",
        "rbf.x": "plant.x", "rbf.v": "vel.value", "rbf.x_ref": "ref.x",
        "rbf.e_obs": "eobs.value", "comp.a": "rbf.tau_c",
        "pd.x": "plant.x", "pd.v": "vel.value", "pd.x_ref": "ref.x", "pd.tau_c": "comp.value",
        "ct.x": "plant.x", "ct.v": "plant.x", "ct.x_ref": "ref.x", "ct.ddx_ref": "ref.ddx",
        "ctl.a": "ct.u", "ctl.b": "pd.u", "plant.u": "ctl.value",
    }
    return ClosedLoop(comps, wiring)


def loop_step_factor(loop: ClosedLoop, dt: float, method: str, *, batch: int = 1,
                     velocity: float = 0.01, tol: float = 1e-4) -> tuple[float, float]:
    """Linearised step check of a whole loop: eigenvalues ``lambda`` of the Jacobian of its
    right-hand side at the initial state (joint velocities set to ``velocity`` rad/s so
    that the sign friction is differentiable there), returns ``(max |R(dt lambda)|`` over
    the decaying modes ``Re lambda < 0``, ``min Re lambda)``. Raises
    :class:`StiffStepError` when a decaying mode is amplified by the step by more than
    ``tol`` per step (an unstable step, not an unstable loop; the default 1e-4 ignores
    rounding-level growth of near-neutral modes, e.g. 1 + 3e-6 seen for the 8.5.3 batch
    at dt = 5e-4, against 1.55 at dt = 1e-3)."""
    if method not in STABILITY_POLYNOMIALS:
        return 0.0, float("nan")
    x0 = loop.initial_state(batch)
    sl = next(s for s in loop.slots if s.signal == "plant.x")
    x0[:, sl.start + 2:sl.start + 4] = velocity
    t = torch.tensor(dt, dtype=torch.float64)
    N = x0.shape[1]
    J = torch.autograd.functional.jacobian(lambda x: loop.evaluate(t, x)[0], x0)
    J = J.reshape(batch * N, batch * N)
    ev = torch.linalg.eigvals(J)
    stable = ev[ev.real < -1e-9]  # modes the step must not destabilise
    factor = float(stability_factor(dt * stable, method).max()) if stable.numel() else 0.0
    if factor > 1 + tol:
        raise StiffStepError(
            f"dt = {dt:g} s with method {method!r}: the linearised loop has eigenvalues down "
            f"to {float(ev.real.min()):.4g} 1/s and |R(dt lambda)| = {factor:.3g} > 1; "
            "reduce dt (or the observer/PD gains)")
    return factor, float(ev.real.min())


def _check_fixed_step(observers, dt: float, method: str) -> dict[str, float]:
    return {name: o.check_step(dt, method) for name, o in observers.items()}


def residual_bounds(arm: TwoLinkArm, amplitude, frequency, t_end: float,
                    samples: int = 2001) -> tuple[float, float]:
    """A priori bounds for Remark 8.7 from the model over the reference ``q_d`` on
    ``[0, t_end]``: ``b = max |g(q_d) + W2(t, q_d')|`` (N m; the residual of the
    compensation with W* = 0, so a valid if crude bound of ``|p~ + W* nu|``) and
    ``C_H = max |M(q_d)^-1 (g + W2)|`` (rad/s^2; the acceleration the observer must
    follow, our stand-in for Theorem 8.1's bound)."""
    ref = arm_reference(amplitude, frequency)
    t = torch.linspace(0.0, t_end, samples, dtype=torch.float64)
    x = torch.cat([ref.outputs(ti, {}, {})["x"] for ti in t], 0)
    q, qd = x[:, :2], x[:, 2:]
    p = torch.stack([arm.gravity(q[i:i + 1])[0] + arm.friction(t[i], qd[i:i + 1])[0]
                     for i in range(samples)])
    acc = torch.linalg.solve(arm.inertia(q), p.unsqueeze(-1)).squeeze(-1)
    return float(p.norm(dim=-1).max()), float(acc.norm(dim=-1).max())


def _rbf_settings(cfg: dict, arm: TwoLinkArm) -> tuple[dict, dict[str, float]]:
    """Keyword arguments of :func:`pd_observer_rbf_loop` for the RBF choices of ``cfg``
    and the dead-zone numbers (metrics)."""
    for key, allowed in (("dead_zone_rule", ("fixed", "remark-8.7")),
                         ("P21", ("lyapunov", "book"))):
        if cfg[key] not in allowed:
            raise ValueError(f"{key}: expected one of {allowed}, got {cfg[key]!r}")
    info: dict[str, float] = {}
    band = cfg["dead_zone"]
    if cfg["dead_zone_rule"] == "remark-8.7":
        b, C_H = residual_bounds(arm, cfg["ref_amplitude"], cfg["ref_frequency"],
                                 cfg["t_end"])
        band = remark87_dead_zone(b=b, Kd=KD_BOOK, eps=cfg["eps"], C_H=C_H)
        info = {"remark87_b": b, "remark87_C_H": C_H}
    info["dead_zone_band"] = band
    kw = {"eps": cfg["eps"], "K1": cfg["K1"], "K2": cfg["K2"], "Kw": cfg["Kw"],
          "Kv": cfg["Kv"], "width": cfg["width"], "dead_zone": band, "d": cfg["d"],
          "rbf_input": cfg["rbf_input"], "ref_amplitude": cfg["ref_amplitude"],
          "ref_frequency": cfg["ref_frequency"], "w_taylor": cfg["w_taylor"], "l": cfg["l"],
          "Lambda3": cfg["Lambda3"], "P": BOOK_P if cfg["P21"] == "book" else None,
          "plant": arm}
    return kw, info


#: the printed terms / choices that ``ablations`` flips, one at a time: key -> the value
#: that switches it on (the other side is the default)
RBF_ABLATIONS = {"w_printed": ("w_taylor", "printed"), "w_derived": ("w_taylor", "derived"),
                 "v_robustness": ("l", 1.0), "dead_zone_remark87": ("dead_zone_rule",
                                                                   "remark-8.7"),
                 "p21_book": ("P21", "book"), "viscous_book": ("viscous", [0.4, 0.4])}
_ABLATION_VARIANTS = ("pd", "pd_rbf", "pd_rbf_hgo")
#: the "off" side of each ablated key (the library's form before issue 25)
_RBF_OFF = {"w_taylor": "none", "l": 0.0, "dead_zone_rule": "fixed", "P21": "lyapunov",
            "viscous": [KAPPA0[0][0], KAPPA0[1][2]]}


def _ablation_errors(cfg: dict, ctx: RunContext, base: dict[str, float]) -> dict[str, float]:
    """For each entry of :data:`RBF_ABLATIONS`: RMS tracking errors (rad, over
    ``t >= transient``) of PD, PD + RBF and PD + RBF + observer with the term on and off
    (``effect_<name>_<variant>_with`` / ``_without``; ``_status_<side>`` 1 = ok, the
    dead-zone band ``_band_<side>``). The side equal to ``cfg`` reuses ``base``
    (variant -> error of the main run); a configuration is simulated once."""
    out: dict[str, float] = {}
    done: dict[str, tuple[dict[str, float], bool]] = {json.dumps(cfg, sort_keys=True):
                                                      (base, True)}
    for name, (key, on) in RBF_ABLATIONS.items():
        for side, value in (("with", on), ("without", _RBF_OFF[key])):
            c = {**cfg, key: value}
            arm = arm_from_config(c)
            kw, info = _rbf_settings(c, arm)
            out[f"effect_{name}_band_{side}"] = info["dead_zone_band"]
            tag = json.dumps(c, sort_keys=True)
            if tag in done:
                errs, ok = done[tag]
            else:
                tr = _simulate(pd_observer_rbf_loop(_ABLATION_VARIANTS, **kw), c["t_end"], c,
                               ctx, batch=len(_ABLATION_VARIANTS))
                e = (tr["plant.x"] - tr["ref.x"])[..., :2][tr.t >= c["transient"]]
                errs = {v: float(e[:, b].pow(2).sum(-1).mean().sqrt())
                        for b, v in enumerate(_ABLATION_VARIANTS)}
                ok = tr.status == "ok"
                done[tag] = errs, ok
            for v in _ABLATION_VARIANTS:
                out[f"effect_{name}_{v}_{side}"] = errs[v]
            out[f"effect_{name}_status_{side}"] = float(ok)
    return out


@experiment("robot-pd-observer-rbf",
            help="book 8.5.3: PD vs PD + RBF compensation (measured velocity) vs PD + RBF + "
                 "high-gain observer (eps = 0.003) vs computed torque, two-link arm",
            defaults={"t_end": 3.0, "dt": 5e-4, "method": "rk4", "record_every": 20,
                      "transient": 1.5, "eps": 0.003, "K1": 10.0, "K2": 10.0,
                      "Kw": 200.0, "Kv": 5.0, "width": 1.5, "dead_zone": 0.01, "d": 0.5,
                      "rbf_input": "state", "ref_amplitude": [0.5, 0.4],
                      "ref_frequency": [1.0, 1.3], "dead_zone_rule": "fixed",
                      "w_taylor": "printed", "l": 0.0, "Lambda3": 1.0, "P21": "book",
                      "ablations": False, **_FRICTION_DEFAULTS},
            key_help={
                **_OBSERVER_REF_HELP, **_FRICTION_HELP,
                "dead_zone_rule": "'fixed' (band = dead_zone) or 'remark-8.7' (band of the "
                                  "residual bound, remark87_dead_zone) (-)",
                "w_taylor": "W-law term -2 d Kw D_sigma V^T s x~2^T of 8.30: 'none', "
                            "'printed' (as printed) or 'derived' (opposite sign, from the "
                            "exact expansion) (-)",
                "l": "l of the V-law robustness term +2 d l Kv s s^T V Lambda3 (0: off) (-)",
                "Lambda3": "Lambda3 = W*^T Lambda1 W* of that term (unknown), scalar x I (-)",
                "P21": "P21 of 8.50: 'lyapunov' (8.49 with Q = I and K1, K2) or 'book' (the "
                       "printed 8.5.3 P) (-)",
                "ablations": "also run PD+RBF with each printed term / choice flipped "
                             "(metrics effect_*) (bool)",
                "eps": "high-gain observer eps: error poles scale as -1/eps (s)",
                "Kw": "learning gain of the RBF output weights W (8.30 / 8.50) (1/s per unit)",
                "Kv": "learning gain of the RBF hidden weights V (8.30 / 8.50) (1/s per unit)",
                "width": "width sigma of the 10 Gaussian RBF nodes, in units of z "
                         "(rad, rad/s)",
                "dead_zone": "learning stops while |s| <= dead_zone (units of s: rad, rad/s)",
                "d": "d in (0, 1) of 8.55, also in the eps bound of 8.65 (-)",
                "rbf_input": "RBF input z: 'state' (q, velocity; 8.25) or 'error' (s; 8.42) (-)",
            })
def robot_pd_observer_rbf(cfg: dict, ctx: RunContext) -> ExperimentResult:
    arm = arm_from_config(cfg)
    kw, dz_info = _rbf_settings(cfg, arm)
    loop = pd_observer_rbf_loop(PD_VARIANTS, **kw)
    factor = _check_fixed_step({"hgo": loop.blocks["hgo"]}, cfg["dt"], cfg["method"])["hgo"]
    loop_factor, fastest = loop_step_factor(loop, cfg["dt"], cfg["method"],
                                            batch=len(PD_VARIANTS))
    tr = _simulate(loop, cfg["t_end"], cfg, ctx, batch=len(PD_VARIANTS))
    t = tr.t
    x, xr = tr["plant.x"], tr["ref.x"].expand_as(tr["plant.x"])
    u, x_hat = tr["ctl.value"], tr["hgo.x_hat"]
    e = (x - xr)[..., :2]
    sel = t >= cfg["transient"]
    rms_q = rms(e[sel], 0)  # (B, 2)
    metrics: dict[str, float] = {}
    for b, name in enumerate(PD_VARIANTS):
        metrics[f"{name}_rms_error_q1"] = float(rms_q[b, 0])
        metrics[f"{name}_rms_error_q2"] = float(rms_q[b, 1])
        metrics[f"{name}_rms_error"] = float(e[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_max_error"] = float(e[sel][:, b].norm(dim=-1).max())
        metrics[f"{name}_input_rms"] = float(u[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_input_tv"] = float(u[:, b].diff(dim=0).abs().sum())
    b_hgo = PD_VARIANTS.index("pd_rbf_hgo")
    ve = (x_hat[..., 2:] - x[..., 2:])[sel][:, b_hgo]
    metrics["pd_rbf_hgo_velocity_estimation_rms"] = float(ve.pow(2).sum(-1).mean().sqrt())
    metrics["pd_rbf_hgo_dead_zone_active_fraction"] = float(tr["rbf.d"][sel][:, b_hgo].mean())
    metrics["rbf_error_reduction"] = 1.0 - metrics["pd_rbf_rms_error"] / metrics["pd_rms_error"]
    metrics["hgo_to_measured_error_ratio"] = (metrics["pd_rbf_hgo_rms_error"]
                                              / metrics["pd_rbf_rms_error"])
    metrics["hgo_step_stability_factor"] = factor
    metrics["loop_step_stability_factor"] = loop_factor
    metrics["loop_fastest_eigenvalue"] = fastest
    metrics["eps_bound_book_865"] = observer_eps_bound(cfg["d"])
    metrics |= dz_info
    if cfg["ablations"]:
        metrics |= _ablation_errors(cfg, ctx, {v: metrics[f"{v}_rms_error"]
                                               for v in _ABLATION_VARIANTS})
    figures = {}
    for j in range(2):
        figures[f"positions_link{j + 1}"] = plot_signals(
            t, {"reference": xr[:, 0, j], **{n: x[:, b, j] for b, n in enumerate(PD_VARIANTS)}},
            ylabel=f"q{j + 1} [rad]", title=f"positions of link {j + 1} (book fig. 8.23-8.24)")
        figures[f"errors_link{j + 1}"] = plot_signals(
            t, {n: e[:, b, j] for b, n in enumerate(PD_VARIANTS)}, ylabel=f"q{j + 1} - q{j + 1}d "
            "[rad]", title=f"tracking errors of link {j + 1} (book fig. 8.25-8.26)")
    figures["observer"] = plot_signals(
        t, {"q'": x[:, b_hgo, 2:], "q'_hat": x_hat[:, b_hgo, 2:]}, ylabel="[rad/s]",
        title=f"high-gain observer, eps = {cfg['eps']:g} (book fig. 8.22)")
    figures["rbf_weights"] = plot_signals(
        t, {"W (PD + RBF + high-gain observer)": tr["rbf.W"][:, b_hgo].reshape(len(t), -1)},
        ylabel="W [N m]", title="RBF output weights")
    figures["inputs"] = plot_signals(t, {n: u[:, b] for b, n in enumerate(PD_VARIANTS)},
                                     ylabel="tau [N m]", title="joint torques")
    status = tr.status
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": u, "x_hat": x_hat, "x_ref": xr[:, 0],
                    "q": x[..., :2], "qd": x[..., 2:], "qd_hat": x_hat[..., 2:],
                    "q_ref": xr[:, 0, :2], "tau": u, "W": tr["rbf.W"], "V": tr["rbf.V"],
                    "dead_zone": tr["rbf.d"]},
        metrics=metrics, figures=figures, status=status, message=tr.message,
        notes={
            "batch": f"batch axis = variants {list(PD_VARIANTS)}",
            "reference": "q_d = a (1 - cos w t), a = ref_amplitude rad, w = ref_frequency "
                         "rad/s (book: unspecified smooth reference)",
            "observer": f"x1_hat' = x2_hat + K1 e / eps, x2_hat' = K2 e / eps^2, eps = "
                        f"{cfg['eps']}, K1 = {cfg['K1']} I, K2 = {cfg['K2']} I (book: no K "
                        "values, but its printed P, Q solve 8.49 for K1 = K2 = 10; "
                        "K1 = 2, K2 = 1 is unstable in the loop, see module doc)",
            "rbf": "N = 10 Gaussian nodes, Sobol centres in [-1.5, 1.5]^4, sigma = width, "
                   "input z = (q, velocity) (book 8.5.3 W Phi(V x)), W(0) = 0.7, V(0) = 0.7 I; "
                   f"law W' = -d_t Kw xi (Phi + c D V z)^T (w_taylor = {cfg['w_taylor']!r}), "
                   f"V' = -d_t Kv D^T W^T xi z^T + d_t l Kv Lambda3 V z z^T (l = {cfg['l']}) "
                   "with xi = q'~ (8.30) or psi (8.50, known M, P21 "
                   f"{cfg['P21']!r}); dead zone d_t = [|s| > band], band = "
                   f"{dz_info['dead_zone_band']:.4g} ({cfg['dead_zone_rule']})",
            "friction": f"kappa0 last entry {cfg['kappa0_last']} (ASSUMED: illegible in the "
                        f"book), viscous entries {cfg['viscous']} (book: kappa0 prints 0.8, "
                        "the text v1 = v2 = 0.4)",
            "computed_torque": "exact model, Kp = 100, Kd = 20 (1/s^2, 1/s)",
            "integration": f"RK4, dt = {cfg['dt']} s (the linearised loop's fastest pole "
                           "~ -3100 1/s needs dt < ~9e-4 s; checked before the run)",
        })


@experiment("highgain-observer",
            help="book 8.12 / Theorem 8.1: high-gain observers with eps = 0.012, 0.006, 0.003 "
                 "on the two-link arm under PD control; steady estimation error per eps",
            defaults={"t_end": 4.0, "dt": 1e-3, "method": "rk4", "record_every": 5,
                      "transient": 1.0, "eps": [0.012, 0.006, 0.003], "K1": 2.0, "K2": 1.0,
                      "feedback": "measured", "ref_amplitude": [0.5, 0.4],
                      "ref_frequency": [1.0, 1.3]},
            key_help={
                **_OBSERVER_REF_HELP,
                "eps": "eps of each parallel high-gain observer (error poles ~ -1/eps) (s)",
                "feedback": "PD velocity: 'measured' or 'observer' (the smallest eps) (-)",
            })
def highgain_observer(cfg: dict, ctx: RunContext) -> ExperimentResult:
    eps_list = [float(e) for e in cfg["eps"]]
    if not eps_list:
        raise ValueError("eps: expected at least one value")
    if cfg["feedback"] not in ("measured", "observer"):
        raise ValueError(f"feedback: expected 'measured' or 'observer', got {cfg['feedback']!r}")
    arm = TwoLinkArm()
    obs = {f"hgo{i}": HighGainObserver(2, K1=cfg["K1"], K2=cfg["K2"], eps=e, y_index=(0, 1))
           for i, e in enumerate(eps_list)}
    factors = _check_fixed_step(obs, cfg["dt"], cfg["method"])
    comps = {"plant": arm, "ref": arm_reference(cfg["ref_amplitude"], cfg["ref_frequency"]),
             "pd": PDController(2), **obs}
    fb = "plant.x" if cfg["feedback"] == "measured" else \
        f"hgo{min(range(len(eps_list)), key=lambda i: eps_list[i])}.x_hat"
    wiring = {"pd.x": "plant.x", "pd.v": fb, "pd.x_ref": "ref.x", "plant.u": "pd.u",
              **{f"{k}.y": "plant.x" for k in obs}}
    tr = _simulate(ClosedLoop(comps, wiring), cfg["t_end"], cfg, ctx)
    t, x = tr.t, tr["plant.x"][:, 0]
    sel = t >= cfg["transient"]
    metrics: dict[str, float] = {}
    vel_err, pos_err = {}, {}
    for (k, o), e in zip(obs.items(), eps_list, strict=True):
        xh = tr[f"{k}.x_hat"][:, 0]
        ev, ep = xh[:, 2:] - x[:, 2:], xh[:, :2] - x[:, :2]
        vel_err[e] = float(ev[sel].pow(2).sum(-1).mean().sqrt())
        pos_err[e] = float(ep[sel].pow(2).sum(-1).mean().sqrt())
        metrics[f"velocity_error_rms_eps{e:g}"] = vel_err[e]
        metrics[f"position_error_rms_eps{e:g}"] = pos_err[e]
        metrics[f"step_stability_factor_eps{e:g}"] = factors[k]
        metrics[f"max_stable_dt_eps{e:g}"] = o.max_stable_step(cfg["method"])
    order = sorted(eps_list, reverse=True)
    for a, b in zip(order[:-1], order[1:], strict=True):
        metrics[f"velocity_error_ratio_{a:g}_to_{b:g}"] = vel_err[a] / vel_err[b]
        metrics[f"position_error_ratio_{a:g}_to_{b:g}"] = pos_err[a] / pos_err[b]
    figures = {
        "velocity_error": plot_signals(
            t, {f"eps = {e:g}": (tr[f"{k}.x_hat"][:, 0, 2:] - x[:, 2:]).norm(dim=-1)
                for k, e in zip(obs, eps_list, strict=True)},
            ylabel="|q'_hat - q'| [rad/s]", logy=True,
            title="velocity estimation error per eps (O(eps))"),
        "position_error": plot_signals(
            t, {f"eps = {e:g}": (tr[f"{k}.x_hat"][:, 0, :2] - x[:, :2]).norm(dim=-1)
                for k, e in zip(obs, eps_list, strict=True)},
            ylabel="|q_hat - q| [rad]", logy=True,
            title="position estimation error per eps (O(eps^2))"),
        "velocities": plot_signals(
            t, {"q'": x[:, 2:], f"q'_hat eps={eps_list[-1]:g}": tr[f"hgo{len(obs) - 1}.x_hat"]
                [:, 0, 2:]}, ylabel="[rad/s]", title="joint velocities and estimate"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": tr["pd.u"][:, 0], "x_ref": tr["ref.x"][:, 0],
                    **{f"x_hat_eps{e:g}": tr[f"{k}.x_hat"][:, 0]
                       for k, e in zip(obs, eps_list, strict=True)},
                    "x_hat": tr[f"hgo{len(obs) - 1}.x_hat"][:, 0],
                    **{f"V_eps{e:g}": tr[f"{k}.V"][:, 0]
                       for k, e in zip(obs, eps_list, strict=True)}},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={
            "scaling": "quasi-steady error z = -eps^2 A^-1 B H: x1 - x1_hat = eps^2 K2^-1 H "
                       "(O(eps^2), Theorem 8.1 bounds z) but x2 - x2_hat = eps K1 K2^-1 H "
                       "(O(eps)): halving eps divides the velocity error by ~2 and the "
                       "position error by ~4 (the issue's expected 3-5 holds for the "
                       "position estimate only)",
            "loop": f"PD (book Kp, Kd) with {cfg['feedback']} velocity; the observers run in "
                    "parallel on the same trajectory (feedback=observer closes the loop "
                    "through the smallest eps)",
            "stiffness": "fixed-step RK4; each observer's step is checked against its error "
                         "eigenvalues lambda(A)/eps (StiffStepError for a too-large dt)",
            "K": f"K1 = {cfg['K1']} I, K2 = {cfg['K2']} I (double pole at -1/eps)",
        })


# ---------------------------------------------------------------------------- 8.5.1
class StateTap(Component):
    """A copy ``z = x[index]`` of some plant states as a *state* of its own,
    ``z' = f(t, x, u)[index]``, ``z(0) = x0[index]``: integrated by the same stages as the
    plant, it equals the selected states to rounding, and being a state its past can be
    read through the loop's history (the sliding-mode law's derivative estimate needs
    that). Inputs ``x`` (plant state), ``u`` (plant input)."""

    input_names = ("x", "u")

    def __init__(self, plant, index):
        super().__init__()
        self.plant = plant
        self.register_buffer("index", torch.as_tensor(list(index), dtype=torch.long))
        self.state_shapes = {"z": (len(index),)}

    def initial_state(self, batch, dtype, device):
        x0 = self.plant.x0.to(dtype=dtype, device=device).index_select(0, self.index)
        return {"z": x0.expand(batch, -1).clone()}

    def derivatives(self, t, state, inputs):
        f = self.plant.equations(t, inputs["x"], inputs["u"])
        return {"z": f.index_select(-1, self.index)}


def arm_identifier() -> DNNIdentifier:
    """2-state network of 8.5.1: ``x_hat' = -2 x_hat + W sigma(x_hat) + W' phi(x_hat) tau``,
    ``sigma = 2/(1+e^-2x) - 1/2``, ``phi = 0.2/(1+e^-0.2x) - 0.05``, W(0) = [[1, 10], [10,
    1]], W'(0) = 0.1 I."""
    return DNNIdentifier(2, 2, A=-2.0, sigma=Sigmoid(2.0, 2.0, 0.5),
                         phi=Sigmoid(0.2, 0.2, 0.05), input_mode="phi",
                         W1=torch.tensor([[1.0, 10.0], [10.0, 1.0]]), W2=0.1 * torch.eye(2),
                         x_hat0=torch.zeros(2))


@experiment("robot-identification",
            help="book 8.5.1: two DNNs identify the arm's positions and velocities under "
                 "tau = (7 sin t, 0); dead-zone Riccati law vs sliding-mode learning",
            defaults={"t_end": 10.0, "dt": 2e-3, "method": "rk4", "record_every": 5,
                      "transient": 2.0, "amplitude": 7.0, "P": 0.2, "K": 50.0, "d0": 0.1,
                      "sliding_P": 20.0, "sliding_tau": 0.01, "sliding_boundary": 0.05},
            key_help={
                "amplitude": "excitation torque tau = (amplitude sin t, 0) on link 1 (N m)",
                "P": "P of the dead-zone Riccati law, scalar x I (-)",
                "K": "learning gains K1 = K2 of the dead-zone Riccati law (-)",
                "d0": "dead zone: learning stops while |x_hat - x| <= d0 (rad or rad/s)",
                "sliding_P": "gain P of the sat(D / boundary) term of sliding-mode "
                             "learning (rad/s or rad/s^2)",
                "sliding_tau": "delay tau of the derivative estimate (x_t - x_t-tau) / tau (s)",
                "sliding_boundary": "boundary layer of sat(D / boundary) (rad or rad/s)",
            })
def robot_identification(cfg: dict, ctx: RunContext) -> ExperimentResult:
    arm = TwoLinkArm()
    exc = SumOfSines([[cfg["amplitude"]], [0.0]], [[1 / (2 * math.pi)], [0.0]])
    comps = {"plant": arm, "tau": exc, "pos": StateTap(arm, (0, 1)),
             "vel": StateTap(arm, (2, 3))}
    wiring = {"plant.u": "tau.value", "pos.x": "plant.x", "pos.u": "tau.value",
              "vel.x": "plant.x", "vel.u": "tau.value"}
    for law in ("dead_zone", "sliding_mode"):
        for part in ("pos", "vel"):
            dnn, name = arm_identifier(), f"{law}_{part}"
            if law == "dead_zone":
                lw = DeadZoneRiccatiLaw(dnn, d0=cfg["d0"], P=cfg["P"], K1=cfg["K"], K2=cfg["K"])
                wiring |= {f"{name}_dnn.W2": f"{name}_law.W2"}
            else:
                lw = SlidingModeLaw(dnn, P=cfg["sliding_P"], tau=cfg["sliding_tau"],
                                    boundary_layer=cfg["sliding_boundary"])
            comps[f"{name}_dnn"], comps[f"{name}_law"] = dnn, lw
            wiring |= {f"{name}_dnn.W1": f"{name}_law.W1", f"{name}_dnn.u": "tau.value",
                       f"{name}_law.x_hat": f"{name}_dnn.x_hat", f"{name}_law.x": f"{part}.z",
                       f"{name}_law.u": "tau.value"}
    tr = _simulate(ClosedLoop(comps, wiring), cfg["t_end"], cfg, ctx)
    t, x = tr.t, tr["plant.x"][:, 0]
    sel = t >= cfg["transient"]
    metrics: dict[str, float] = {}
    x_hat = {}
    for law in ("dead_zone", "sliding_mode"):
        xh = torch.cat([tr[f"{law}_pos_dnn.x_hat"][:, 0], tr[f"{law}_vel_dnn.x_hat"][:, 0]], -1)
        x_hat[law] = xh
        err = xh - x
        metrics[f"{law}_rms_error_position"] = float(err[sel, :2].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_rms_error_velocity"] = float(err[sel, 2:].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_rms_error"] = float(err[sel].pow(2).sum(-1).mean().sqrt())
        metrics[f"{law}_max_weight"] = float(max(tr[f"{law}_{p}_law.W1"].abs().max()
                                                 for p in ("pos", "vel")))
    metrics["rms_ratio_dead_zone_to_sliding"] = (metrics["dead_zone_rms_error"]
                                                 / metrics["sliding_mode_rms_error"])
    metrics["tap_mismatch"] = float((tr["pos.z"][:, 0] - x[:, :2]).abs().max())
    names = ("q1", "q2", "q1'", "q2'")
    figures = {
        "dead_zone": compare_states(t, {"plant": x, "DNN": x_hat["dead_zone"]}, names=names,
                                    title="dead-zone law (book fig. 8.2-8.3, 8.5-8.6)"),
        "sliding_mode": compare_states(t, {"plant": x, "DNN": x_hat["sliding_mode"]},
                                       names=names, title="sliding-mode learning "
                                       "(book fig. 8.8-8.11)"),
        "weights": plot_signals(t, {"W (dead zone, positions)": tr["dead_zone_pos_law.W1"][
            :, 0].reshape(len(t), -1)}, ylabel="W", title="weights (book fig. 8.4)"),
    }
    return ExperimentResult(
        trajectory={"t": t, "x": x, "u": tr["tau.value"][:, 0],
                    "x_hat": x_hat["sliding_mode"], "x_hat_dead_zone": x_hat["dead_zone"],
                    "W1_dead_zone_pos": tr["dead_zone_pos_law.W1"][:, 0],
                    "W1_dead_zone_vel": tr["dead_zone_vel_law.W1"][:, 0],
                    "W1_sliding_pos": tr["sliding_mode_pos_law.W1"][:, 0],
                    "W1_sliding_vel": tr["sliding_mode_vel_law.W1"][:, 0]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={
            "networks": "positions and velocities each by x_hat' = -2 x_hat + W sigma(x_hat) + "
                        "W' phi(x_hat) tau (parallel), W(0) = [[1, 10], [10, 1]], W'(0) = 0.1 I",
            "dead_zone": f"W' = -s_t K P D sigma^T (and W'), P = {cfg['P']} I, K = {cfg['K']} "
                         f"(book: no K printed), s_t = [|D| > {cfg['d0']}]",
            "sliding_mode": f"algebraic W = [(x_t - x_t-tau)/tau - A x_hat - W' phi tau - P "
                            f"sat(D/phi)] sigma^T / |sigma|^2, P = {cfg['sliding_P']}, tau = "
                            f"{cfg['sliding_tau']} s, boundary {cfg['sliding_boundary']} "
                            "(ch. 3/7 reconstruction; W' fixed at 0.1 I)",
            "excitation": f"tau = ({cfg['amplitude']} sin t, 0) N m, open loop; the arm swings "
                          "through large angles",
            "states": "the laws read the arm's positions / velocities through StateTap "
                      "states (equal to the plant's to rounding: metric tap_mismatch)",
        })


# ---------------------------------------------------------------------------- 8.5.2
class NeuroRobotReference(Component):
    """8.5.2 references: link 1 ``a1 sin(w1 t)`` (smooth), link 2 a square wave of +-amp2
    starting at -amp2 and switching at ``switches`` (s), each jump smoothed by a sigmoid of
    time constant ``smooth`` (s) (book 10.21), so that ``q*''`` (peak ``0.38 amp2 /
    smooth^2``) and the feedforward of 6.9 stay finite.

    Outputs ``x = (q*, q*')`` (4,), ``dx = (q*', q*'')`` (4,) and ``x_pd = (q*, 0)`` (4,)
    for the warm-up PD ``tau = -Kp (q - q*) - Kd q'`` (book 8.5.2)."""

    output_names = ("x", "dx", "x_pd")
    feedthrough = ()

    def __init__(self, switches, *, a1: float = 0.5, w1: float = 1.0, amp2: float = 2.0,
                 smooth: float = 0.1):
        super().__init__()
        if not smooth > 0:
            raise ValueError(f"smooth: expected > 0 s, got {smooth}")
        sw = torch.as_tensor(list(switches), dtype=torch.float64)
        self.register_buffer("switches", sw)
        self.a1, self.w1, self.amp2, self.smooth = float(a1), float(w1), float(amp2), \
            float(smooth)
        # jump k: +2 amp2 for even k (from -amp2 up), -2 amp2 for odd k
        self.register_buffer("jumps", 2 * self.amp2 * (-1.0) ** torch.arange(
            len(sw), dtype=torch.float64))

    def outputs(self, t, state, inputs):
        sw, s, jump = self.switches.to(t.dtype), self.smooth, self.jumps.to(t.dtype)
        w = torch.sigmoid((t - sw) / s)
        x2 = -self.amp2 + (jump * w).sum()
        dx2 = (jump * w * (1 - w) / s).sum()
        ddx2 = (jump * w * (1 - w) * (1 - 2 * w) / s**2).sum()
        wt = self.w1 * t
        x1, dx1 = self.a1 * torch.sin(wt), self.a1 * self.w1 * torch.cos(wt)
        ddx1 = -self.a1 * self.w1**2 * torch.sin(wt)
        x = torch.stack([x1, x2, dx1, dx2]).unsqueeze(0)
        return {"x": x, "dx": torch.stack([dx1, dx2, ddx1, ddx2]).unsqueeze(0),
                "x_pd": torch.cat([x[:, :2], torch.zeros_like(x[:, :2])], -1)}


NEURO_VARIANTS = ("exact", "sliding", "local_optimal")
#: the items of :data:`NEURO_BEYOND_BOOK` (metric ``<compensator>_uses_<item>`` = 1 / 0)
NEURO_EXTRA_INFORMATION = {
    "known_inertia": "known M(q) (tau = M v, Remark 8.6)",
    "measured_velocity": "measured q' (theta = q' + Lambda_s q)",
    "true_drift": "the plant's true drift theta' at zero input (PlantDrift)",
    "chosen_gain": "a constant of ours where the book's is unreadable or missing",
}
_NEURO_USES = {"exact": ("known_inertia", "measured_velocity", "true_drift"),
               "sliding": ("known_inertia", "measured_velocity", "chosen_gain"),
               "local_optimal": ("known_inertia", "measured_velocity", "chosen_gain")}
_NEURO_DETAIL = {"exact": "", "sliding": " (k = 40)",
                 "local_optimal": " (Q = 0.5, book: none; R read as 1/30)"}
#: what each 8.5.2 compensator uses that the book's controller does not have (composite
#: variable; see :func:`neuro_control_loop`)
NEURO_BEYOND_BOOK = {name: "; ".join(NEURO_EXTRA_INFORMATION[k] for k in uses)
                     + _NEURO_DETAIL[name] for name, uses in _NEURO_USES.items()}
NEURO_VARIABLES = ("composite", "position")

#: defaults of ``robot-neuro-control`` (also used by :func:`neuro_control_loop`)
NEURO_DEFAULTS = {
    "step_time": 0.002, "warmup_steps": 480, "switch_steps": [800, 2000, 2800],
    "end_steps": 3000, "dt": 6e-3, "method": "rk4", "record_every": 1, "smooth": 0.1,
    "variable": "composite", "Lambda_s": 5.0, "A": -1.5, "K_law": 50.0, "Kp_warmup": 5.0,
    "Kd_warmup": 10.0, "k_sliding": 40.0, "Lambda": 4.5, "Q": 0.5, "R": 1 / 30,
    "gain": 2.0, "transient_steps": 250, **_FRICTION_DEFAULTS,
}


def scalar_riccati_root(a: float, lam: float, q: float) -> float:
    """Stabilising root of ``2 a P + lam P^2 + q = 0`` (6.25 with ``A = a I``,
    ``Lambda = lam I``, ``Q = q I``): ``P = (-a - sqrt(a^2 - lam q)) / lam``; also at the
    double root ``a^2 = lam q``, where the Hamiltonian test of :func:`solve_riccati`
    refuses (eigenvalues on the imaginary axis)."""
    if not (a < 0 and lam > 0 and q >= 0):
        raise ValueError(f"expected A = a I with a < 0, Lambda > 0, Q >= 0; got a = {a}, "
                         f"Lambda = {lam}, Q = {q}")
    disc = a * a - lam * q
    if disc < 0:
        raise ValueError(f"Q = {q}: no real Riccati solution, need Q <= a^2 / Lambda = "
                         f"{a * a / lam:g}")
    return (-a - math.sqrt(disc)) / lam


def neuro_control_loop(cfg: dict | None = None, variants=NEURO_VARIANTS) -> ClosedLoop:
    """Book 8.5.2 as one batch (sample b runs ``variants[b]``; ``cfg`` overrides
    :data:`NEURO_DEFAULTS`).

    **Why not the literal form.** The book's network ``theta_hat' = -1.5 theta_hat +
    W sigma(theta_hat) + tau`` on the joint positions ``theta = q`` treats the torque as a
    velocity: the arm is second order, ``q'`` carries no ``tau``, the exact compensator
    6.11 then degenerates to a weak PD and the sliding / local-optimal ones have no
    velocity damping (they diverge: ``variable = "position"`` keeps this form).

    **Reconstruction** (``variable = "composite"``, default): the same first-order network
    (2 states, ``A = -1.5 I``, unit input gain) on the filtered variable
    ``theta = q' + Lambda_s q`` (:class:`CompositeVariable`), and the torque
    ``tau = M(q) v`` (:class:`InertiaMap`, M known as in Remark 8.6). Then

        theta' = f(t, q, q') + v,   f = Lambda_s q' - M^-1 (C q' + g + W2)

    (f: the arm's drift, unknown to the controller), so ``v`` enters ``theta'`` exactly as
    ``tau`` enters the network: the plant model of 6.4 ``theta' = A theta + W sigma +
    v + d`` holds with the identification residual ``d = f - A theta - W sigma(theta_hat)``.
    The network is trained on-line by the Riccati gradient law ``W' = -K P (theta_hat -
    theta) sigma^T`` (P = I; K = ``K_law``; the book gives none) from t = 0 on.

    * warm-up (``t < warmup_steps``): the book's PD ``tau = -Kp (q - q*) - Kd q'``,
      ``Kp = 5 I``, ``Kd = 10 I`` (the network sees ``v = M^-1 tau``);
    * then direct linearisation 6.9 ``v = u1 + u2``, ``u1 = theta*' - A theta* -
      W sigma(theta_hat)`` (:class:`DirectLinearization`, ``B = I``) with ``theta* =
      q*' + Lambda_s q*``, ``theta*' = q*'' + Lambda_s q*'``, so that the tracking error
      ``D = theta - theta*`` obeys ``D' = A D + u2 + d`` (6.10) and ``e = q - q*`` obeys
      ``e' = -Lambda_s e + D``.

    Compensators ``u2`` (sample's variant):

    * ``exact`` (6.11, :class:`ExactCompensator`): ``u2 = A (theta - theta_hat) -
      (theta' - theta_hat')``, both derivatives at zero input (``theta'`` from the
      measured drift, :class:`PlantDrift`): ``u2 = -d`` and ``D' = A D`` exactly (6.12):
      ``D(t) = exp(A (t - t_on)) D(t_on)`` (metric ``exact_decay_mismatch``);
    * ``sliding`` (6.16, :class:`SlidingModeCompensator`): ``u2 = -k P^-1 sgn(D)``,
      ``A^T P + P A = -I`` (``P = I / 3``), sliding while ``k > lambda_max(P) |d|``
      (metric ``sliding_gain_margin = k / (lambda_max(P) max |d|)``; the book's gain is
      unreadable: k = 40 gives a margin of 1.17 at the defaults, k = 30 one of 0.98);
      chatters;
    * ``local_optimal`` (6.28, :class:`LocalOptimalCompensator`): ``u2 = -g R^-1 P_t D``,
      ``P_t`` from the differential Riccati ``A^T P + P A + P Lambda P + Q = -P'``
      (:class:`DifferentialRiccati`), ``Lambda = 4.5 I`` (book), started on the
      algebraic root ``P = (-a - sqrt(a^2 - 4.5 Q)) / 4.5`` (A = a I; real for
      Q <= a^2 / 4.5 = 0.5). **Reading of R (decision, issue 25):** the book prints
      ``R = 1/4``, ``P ~ 0.33`` and the law ``u2 = -20 (theta - theta*)``; with its own
      ``u2 = -2 R^-1 P D`` R = 1/4 gives -2.7, not -20. ``R = 1/30`` with ``Q = 0.5``
      (the book gives no Q; 0.5 is the double root, ``P = 1/3``) gives every printed
      number at once: P = 0.333, ``2 R^-1 P = 20`` exactly, with no fitted factor, so
      ``R = 1/30`` (a misread 1/4 in the print, we assume) and ``g = 2`` are the
      defaults. The earlier reading (R = 1/4, Q = 0.49, P = 0.286 and a fitted factor
      ``g = 17.5`` for the gain 20) gives the same closed loop (only ``g R^-1 P`` enters):
      ``--set R=0.25 --set Q=0.49 --set gain=17.5``; R = 1/4 with the printed factor 2
      is too weak (``--set R=0.25``: closing note of the README).

    Information each compensator uses beyond the book's controller
    (:data:`NEURO_BEYOND_BOOK`, also in ``config.json`` and the README table): all three
    use the known M(q) (``tau = M v``) and the measured q' (in ``theta``); ``exact`` also
    the plant's true drift (:class:`PlantDrift`) for ``theta'`` at zero input;
    ``sliding`` a gain k of our choice (the book's is unreadable); ``local_optimal`` our
    Q (the book gives none) and the R reading above.
    """
    from torchdnn.control.compensators import (
        ExactCompensator,
        LocalOptimalCompensator,
        PlantDrift,
        SlidingModeCompensator,
    )
    from torchdnn.control.differential_riccati import DifferentialRiccati
    from torchdnn.control.linearization import CompensatedInput, DirectLinearization
    from torchdnn.control.robot import CompositeVariable, InertiaMap
    from torchdnn.laws.riccati import RiccatiLaw
    from torchdnn.sim.signals import Switch

    cfg = {**NEURO_DEFAULTS, **(cfg or {})}
    variants = tuple(variants)
    bad = set(variants) - set(NEURO_VARIANTS)
    if bad:
        raise ValueError(f"variants: unknown {sorted(bad)}; expected from {NEURO_VARIANTS}")
    if cfg["variable"] not in NEURO_VARIABLES:
        raise ValueError(f"variable: expected one of {NEURO_VARIABLES}, got "
                         f"{cfg['variable']!r}")
    composite = cfg["variable"] == "composite"
    if composite and not cfg["Lambda_s"] > 0:
        raise ValueError(f"Lambda_s: expected > 0 1/s, got {cfg['Lambda_s']}")
    st = cfg["step_time"]
    arm = arm_from_config(cfg)
    A = float(cfg["A"])
    dnn = DNNIdentifier(2, 2, A=A, input_mode="direct", x_hat0=torch.zeros(2))
    Am = A * torch.eye(2, dtype=torch.float64)
    lam = cfg["Lambda_s"] if composite else 0.0
    comps = {
        "plant": arm, "drift": PlantDrift(arm),
        "theta": CompositeVariable(2, Lambda_s=lam),
        "theta_ref": CompositeVariable(2, Lambda_s=lam),
        "ref": NeuroRobotReference([s * st for s in cfg["switch_steps"]],
                                   smooth=cfg["smooth"]),
        "dnn": dnn, "law": RiccatiLaw(dnn, K1=cfg["K_law"], P=1.0),
        "lin": DirectLinearization(dnn),
        "exact": ExactCompensator(dnn),
        "sliding": SlidingModeCompensator(Am, cfg["k_sliding"]),
        "riccati": DifferentialRiccati(Am, cfg["Lambda"], cfg["Q"],
                                       P0=scalar_riccati_root(A, cfg["Lambda"], cfg["Q"])),
        "lo": LocalOptimalCompensator(R=cfg["R"], P=torch.eye(2), gain=cfg["gain"]),
        "sel1": SampleSelect([v == "exact" for v in variants]),
        "sel2": SampleSelect([v == "local_optimal" for v in variants]),
        "neuro": CompensatedInput(),
        "pd": PDController(2, Kp=cfg["Kp_warmup"], Kd=cfg["Kd_warmup"]),
        "switch": Switch(cfg["warmup_steps"] * st),
    }
    wiring = {
        "drift.x": "plant.x", "theta.x": "plant.x", "theta.dx": "drift.dx",
        "theta_ref.x": "ref.x", "theta_ref.dx": "ref.dx",
        "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "theta.theta",
        "lin.x_hat": "dnn.x_hat", "lin.W1": "law.W1", "lin.x_ref": "theta_ref.theta",
        "lin.dx_ref": "theta_ref.dtheta",
        "exact.x": "theta.theta", "exact.x_hat": "dnn.x_hat", "exact.dx": "theta.dtheta",
        "exact.W1": "law.W1", "sliding.x": "theta.theta", "sliding.x_ref": "theta_ref.theta",
        "lo.x": "theta.theta", "lo.x_ref": "theta_ref.theta", "lo.P": "riccati.P",
        "sel1.a": "exact.u2", "sel1.b": "sliding.u2", "sel2.a": "lo.u2", "sel2.b": "sel1.value",
        "neuro.u1": "lin.u1", "neuro.u2": "sel2.value",
        "pd.x": "plant.x", "pd.v": "plant.x", "pd.x_ref": "ref.x_pd",
    }
    if composite:  # network input v (rad/s^2), torque tau = M(q) v
        comps |= {"pd_v": InertiaMap(arm, inverse=True), "tau": InertiaMap(arm)}
        wiring |= {"pd_v.x": "plant.x", "pd_v.v": "pd.u", "switch.before": "pd_v.out",
                   "switch.after": "neuro.u", "tau.x": "plant.x", "tau.v": "switch.value",
                   "plant.u": "tau.out"}
    else:  # the book's literal form: network input = torque
        wiring |= {"switch.before": "pd.u", "switch.after": "neuro.u",
                   "plant.u": "switch.value"}
    wiring |= {"dnn.u": "switch.value", "law.u": "switch.value"}
    return ClosedLoop(comps, wiring)


def neuro_torque_signal(cfg: dict) -> str:
    """The loop signal that carries the applied joint torque (N m) of
    :func:`neuro_control_loop`."""
    return "tau.out" if cfg.get("variable", "composite") == "composite" else "switch.value"


@experiment("robot-neuro-control",
            help="book 8.5.2: PD warm-up while the DNN learns, then direct linearisation "
                 "with the exact / sliding / local-optimal (differential Riccati) compensators",
            defaults=NEURO_DEFAULTS,
            key_help={
                **_FRICTION_HELP,
                "step_time": "duration of one book time step (the book's time axis is in "
                             "steps) (s)",
                "warmup_steps": "PD warm-up length; neuro control from then on (steps)",
                "switch_steps": "times of the link-2 square-wave switches (steps)",
                "end_steps": "simulated horizon (steps)",
                "smooth": "time constant of the sigmoid smoothing each link-2 jump (s)",
                "variable": "network variable: 'composite' theta = q' + Lambda_s q with "
                            "tau = M(q) v (default), or 'position' theta = q with tau = v "
                            "(the book's literal form; diverges) (-)",
                "Lambda_s": "Lambda_s of theta = q' + Lambda_s q; position error = D "
                            "low-pass filtered at Lambda_s (1/s)",
                "A": "network matrix A = a I (book: -1.5) (1/s)",
                "K_law": "learning gain K of the network's Riccati gradient law (-)",
                "Kp_warmup": "proportional gain of the warm-up PD (N m/rad)",
                "Kd_warmup": "derivative gain of the warm-up PD (N m s/rad)",
                "k_sliding": "gain k of the sliding-mode compensator u2 = -k P^-1 sgn(D) "
                             "(units of theta')",
                "Lambda": "Lambda of the differential Riccati A^T P + P A + P Lambda P + Q "
                          "= -P' (book 4.5) (-)",
                "Q": "Q of the differential Riccati (<= 0.5 for a real solution; 0.5: "
                     "P = 1/3, the book's ~0.33) (-)",
                "R": "input weight R of the local-optimal compensator (printed 1/4; read "
                     "as 1/30, the value for which -2 R^-1 P gives the printed -20) (-)",
                "gain": "factor g of u2 = -g R^-1 P D (book: 2) (-)",
                "transient_steps": "steps after the warm-up left out of the error metrics "
                                   "(steps)",
            })
def robot_neuro_control(cfg: dict, ctx: RunContext) -> ExperimentResult:
    st = cfg["step_time"]
    loop = neuro_control_loop(cfg)
    B = len(NEURO_VARIANTS)
    tr = _simulate(loop, cfg["end_steps"] * st, cfg, ctx, batch=B)
    t = tr.t
    q, qr = tr["plant.x"][..., :2], tr["ref.x"][..., :2].expand(len(t), B, 2)
    u = tr[neuro_torque_signal(cfg)]
    e = q - qr
    D = tr["theta.theta"] - tr["theta_ref.theta"].expand(len(t), B, 2)
    t_on = cfg["warmup_steps"] * st
    on = t >= t_on - 1e-9 * st
    sel = t >= t_on + cfg["transient_steps"] * st - 1e-9 * st
    metrics: dict[str, float] = {}
    for b, name in enumerate(NEURO_VARIANTS):
        eb = e[sel][:, b]
        metrics[f"{name}_rms_error"] = float(eb.pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_rms_error_q1"] = float(eb[:, 0].pow(2).mean().sqrt())
        metrics[f"{name}_rms_error_q2"] = float(eb[:, 1].pow(2).mean().sqrt())
        metrics[f"{name}_max_error"] = float(eb.norm(dim=-1).max())
        metrics[f"{name}_rms_theta_error"] = float(D[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_input_tv"] = float(u[on][:, b].diff(dim=0).abs().sum())
        metrics[f"{name}_input_rms"] = float(u[sel][:, b].pow(2).sum(-1).mean().sqrt())
        metrics[f"{name}_input_max"] = float(u[on][:, b].abs().max())
    # 6.12: D(t) = exp(A (t - t_on)) D(t_on) under exact compensation
    b_ex = NEURO_VARIANTS.index("exact")
    i_on = int(on.nonzero()[0])
    D_on = D[i_on, b_ex]
    pred = torch.exp(cfg["A"] * (t[on] - t[i_on])).unsqueeze(-1) * D_on
    metrics["exact_decay_mismatch"] = float((D[on][:, b_ex] - pred).norm(dim=-1).max()
                                            / D_on.norm())
    # residual d = -u2_exact (every sample computes it) against the sliding gain (6.16)
    b_sl = NEURO_VARIANTS.index("sliding")
    d_max = float(tr["exact.d_hat"][sel][:, b_sl].abs().max())
    lam_P = float(torch.linalg.eigvalsh(loop.blocks["sliding"].P).max())
    metrics["sliding_residual_max"] = d_max
    metrics["sliding_gain_margin"] = cfg["k_sliding"] / (lam_P * d_max)
    P_end = tr["riccati.P"][-1, NEURO_VARIANTS.index("local_optimal")]
    metrics["riccati_P"] = float(P_end[0, 0])
    metrics["local_optimal_feedback_gain"] = float(cfg["gain"] / cfg["R"] * P_end[0, 0])
    metrics["identification_error_at_switch"] = float(
        (tr["dnn.x_hat"][i_on, 0] - tr["theta.theta"][i_on, 0]).norm())
    for name in NEURO_VARIANTS:  # information beyond the book (README table column)
        for item in NEURO_EXTRA_INFORMATION:
            metrics[f"{name}_uses_{item}"] = float(item in _NEURO_USES[name])
    metrics["tv_ratio_sliding_to_local_optimal"] = (metrics["sliding_input_tv"]
                                                    / metrics["local_optimal_input_tv"])
    figures = {}
    for j in range(2):
        figures[f"link{j + 1}"] = plot_signals(
            t, {"reference": qr[:, 0, j], **{n: q[:, b, j] for b, n in
                                             enumerate(NEURO_VARIANTS)}},
            ylabel=f"q{j + 1} [rad]", title=f"link {j + 1} (book fig. 8.12-8.19)")
    figures["inputs"] = plot_signals(t, {n: u[:, b] for b, n in enumerate(NEURO_VARIANTS)},
                                     ylabel="tau [N m]", title="joint torques "
                                     "(book fig. 8.14, 8.17, 8.20)")
    figures["theta_error"] = plot_signals(
        t, {n: D[:, b] for b, n in enumerate(NEURO_VARIANTS)},
        ylabel="theta - theta* [rad/s]", title="filtered tracking error D (6.10)")
    lam = cfg["Lambda_s"]
    return ExperimentResult(
        trajectory={"t": t, "x": tr["plant.x"], "u": u, "x_ref": tr["ref.x"][:, 0],
                    "q": q, "q_ref": qr[:, 0], "tau": u, "theta": tr["theta.theta"],
                    "theta_ref": tr["theta_ref.theta"][:, 0], "x_hat": tr["dnn.x_hat"],
                    "W1": tr["law.W1"], "P": tr["riccati.P"], "d_hat": tr["exact.d_hat"]},
        metrics=metrics, figures=figures, status=tr.status, message=tr.message,
        notes={
            "batch": f"batch axis = variants {list(NEURO_VARIANTS)}",
            "time": f"one book step = {st} s (the book's axis is in steps): PD until "
                    f"{cfg['warmup_steps']} steps, link-2 switches at {cfg['switch_steps']}, "
                    f"end {cfg['end_steps']}; RK4 step dt = {cfg['dt']} s; errors over t >= "
                    f"warm-up + {cfg['transient_steps']} steps",
            "variable": (f"theta = q' + {lam} q (1/s), theta* = q*' + {lam} q*; torque tau = "
                         "M(q) v (known M, Remark 8.6): v enters theta' with unit gain as "
                         "tau enters the book's network (the literal theta = q treats the "
                         "torque as a velocity and diverges: --set variable=position)")
            if cfg["variable"] == "composite" else
            "theta = q, tau = v (book literal; torque acts as a velocity)",
            "identifier": f"theta_hat' = {cfg['A']} theta_hat + W sigma(theta_hat) + v, "
                          f"sigma = 2/(1+e^-2x) - 1/2, W(0) = 0, Riccati law K = "
                          f"{cfg['K_law']}, P = I (book: no K)",
            "linearisation": "v = u1 + u2, u1 = theta*' - A theta* - W sigma(theta_hat) "
                             "(6.9); D = theta - theta*: D' = A D + u2 + d (6.10)",
            "reference": f"q1* = 0.5 sin t, q2* = +-2 square wave, jumps smoothed by a "
                         f"sigmoid of {cfg['smooth']} s",
            "exact": "u2 = A (theta - theta_hat) - (theta' - theta_hat') at zero input, "
                     "theta' from the measured drift: D' = A D exactly (6.12)",
            "sliding": f"u2 = -k P^-1 sgn(D), P = {lam_P:.4g} I (A^T P + P A = -I), k = "
                       f"{cfg['k_sliding']} (book: garbled gain); sliding needs k > "
                       "lambda_max(P) |d| (metric sliding_gain_margin)",
            "local_optimal": f"u2 = -g R^-1 P D, g = {cfg['gain']}, R = {cfg['R']}, P from "
                             f"A^T P + P A + P Lambda P + Q = -P', Lambda = {cfg['Lambda']}, "
                             f"Q = {cfg['Q']} (book: none; real P needs Q <= 0.5): P = "
                             f"{metrics['riccati_P']:.3f}, gain g R^-1 P = "
                             f"{metrics['local_optimal_feedback_gain']:.2f} (book prints -20 "
                             "and P ~ 0.33 with R = 1/4, which its -2 R^-1 P does not give; "
                             "R = 1/30 with Q = 0.5 gives both: our reading)",
            "information_beyond_book": dict(NEURO_BEYOND_BOOK),
        })


__all__ = ["pd_observer_rbf_loop", "arm_reference", "PD_VARIANTS", "loop_step_factor",
           "StateTap", "arm_identifier", "neuro_control_loop", "NEURO_VARIANTS",
           "NEURO_DEFAULTS", "NeuroRobotReference", "NEURO_BEYOND_BOOK", "RBF_ABLATIONS",
           "scalar_riccati_root", "residual_bounds", "arm_from_config"]
