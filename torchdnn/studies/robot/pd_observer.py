"""Two-link arm, book 8.5.3 and 8.12: PD + high-gain observer + RBF compensation
(``robot-pd-observer-rbf``, with the ablations of the printed terms) and the high-gain
observer's eps scaling (``highgain-observer``, Theorem 8.1); numerical choices in
:mod:`torchdnn.studies.robot`."""

from __future__ import annotations

import json

import torch

from torchdnn.metrics import rms
from torchdnn.observers.high_gain import HighGainObserver
from torchdnn.plants.arm import KAPPA0, TwoLinkArm
from torchdnn.plotting import plot_signals
from torchdnn.runner.base import ExperimentResult, RunContext, experiment
from torchdnn.runner.schema_rules import Rule, choices_of, fixed_step_methods
from torchdnn.runner.schema_tables import GE0, GT0
from torchdnn.sim import ClosedLoop
from torchdnn.sim.blocks import SampleSelect
from torchdnn.studies.robot.arm_setup import (
    ARM_RULES,
    FRICTION_DEFAULTS,
    FRICTION_HELP,
    OBSERVER_REF_HELP,
    arm_from_config,
    arm_reference,
    arm_step_factor,
    check_observer_steps,
    simulate_arm,
)
from torchdnn.studies.robot.controllers import (
    KD_BOOK,
    KP_BOOK,
    ComputedTorque,
    PDController,
    observer_eps_bound,
)
from torchdnn.studies.robot.rbf_compensator import BOOK_P, RBFCompensator, remark87_dead_zone

PD_VARIANTS = ("pd", "pd_rbf", "pd_rbf_hgo", "computed_torque")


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
        # measured velocity where not observed: plant.x is input a (SampleSelect casts its
        # input b to a's dtype, and in a traced step even a no-op cast hides later uses of
        # b from common-subexpression elimination: the plant's model terms then would not
        # merge with the computed-torque controller's)
        "vel": SampleSelect([not h for h in hgo_mask]),
        "eobs": SampleSelect(hgo_mask),
        "rbf": RBFCompensator(2, N=10, Kw=Kw, Kv=Kv, width=width, dead_zone=dead_zone,
                              rbf_input=rbf_input, velocity_free=True, inertia=arm.inertia,
                              inverse_inertia=arm.inverse_inertia,
                              eps=eps, K1=K1, K2=K2, P=P, d=d, w_taylor=w_taylor, l=l,
                              Lambda3=Lambda3),
        "comp": SampleSelect([v in ("pd_rbf", "pd_rbf_hgo") for v in variants]),
        "pd": PDController(2, Kp=Kp, Kd=Kd),
        "ct": ComputedTorque(arm, Kp=ct_Kp, Kd=ct_Kd),
        "ctl": SampleSelect([v == "computed_torque" for v in variants]),
    }
    wiring = {
        "hgo.y": "plant.x", "vel.a": "plant.x", "vel.b": "hgo.x_hat", "eobs.a": "hgo.e",
        "rbf.x": "plant.x", "rbf.v": "vel.value", "rbf.x_ref": "ref.x",
        "rbf.e_obs": "eobs.value", "comp.a": "rbf.tau_c",
        "pd.x": "plant.x", "pd.v": "vel.value", "pd.x_ref": "ref.x", "pd.tau_c": "comp.value",
        "ct.x": "plant.x", "ct.v": "plant.x", "ct.x_ref": "ref.x", "ct.ddx_ref": "ref.ddx",
        "ctl.a": "ct.u", "ctl.b": "pd.u", "plant.u": "ctl.value",
    }
    return ClosedLoop(comps, wiring)


def residual_bounds(arm: TwoLinkArm, amplitude, frequency, t_end: float,
                    samples: int = 2001) -> tuple[float, float]:
    """A priori bounds for Remark 8.7 from the model over the reference ``q_d`` on
    ``[0, t_end]``: ``b = max |g(q_d) + W2(t, q_d')|`` (N m; the residual of the
    compensation with W* = 0, so a valid if crude bound of ``|p~ + W* nu|``) and
    ``C_H = max |M(q_d)^-1 (g + W2)|`` (rad/s^2; the acceleration the observer must
    follow, our stand-in for Theorem 8.1's bound)."""
    ref = arm_reference(amplitude, frequency)
    t = torch.linspace(0.0, t_end, samples, dtype=torch.float64)
    x = torch.cat([ref.outputs(ti, {}, {})["x"] for ti in t], 0)  # type: ignore[arg-type]  # no inputs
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
#: the "off" side of each ablated key (the library's earlier form)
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
            c = cfg | {key: value}
            arm = arm_from_config(c)
            kw, info = _rbf_settings(c, arm)
            out[f"effect_{name}_band_{side}"] = info["dead_zone_band"]
            tag = json.dumps(c, sort_keys=True)
            if tag in done:
                errs, ok = done[tag]
            else:
                tr = simulate_arm(pd_observer_rbf_loop(_ABLATION_VARIANTS, **kw), c["t_end"], c,  # type: ignore[arg-type]  # a float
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


PD_OBSERVER_RULES = {
    **ARM_RULES, "method": Rule(choices=fixed_step_methods), "Kw": GT0, "Kv": GT0,
    "dead_zone": GE0, "d": Rule(gt=0.0, lt=1.0), "rbf_input": Rule(choices=("state", "error")),
    "ref_frequency": GT0, "dead_zone_rule": Rule(choices=("fixed", "remark-8.7")),
    "w_taylor": Rule(choices=choices_of("torchdnn.studies.robot.rbf_compensator", "W_TAYLOR")),
    "l": GE0, "P21": Rule(choices=("lyapunov", "book"))}
HIGHGAIN_RULES = {
    "method": Rule(choices=fixed_step_methods),
    "eps": Rule(free_shape=True, min_length=1, gt=0.0),
    "feedback": Rule(choices=("measured", "observer")), "ref_frequency": GT0}


@experiment("robot-pd-observer-rbf",
            rules=PD_OBSERVER_RULES,
            help="book 8.5.3: PD vs PD + RBF compensation (measured velocity) vs PD + RBF + "
                 "high-gain observer (eps = 0.003) vs computed torque, two-link arm",
            defaults={"t_end": 3.0, "dt": 5e-4, "method": "rk4", "compile": "trace",
                      "record_every": 20,
                      "transient": 1.5, "eps": 0.003, "K1": 10.0, "K2": 10.0,
                      "Kw": 200.0, "Kv": 5.0, "width": 1.5, "dead_zone": 0.01, "d": 0.5,
                      "rbf_input": "state", "ref_amplitude": [0.5, 0.4],
                      "ref_frequency": [1.0, 1.3], "dead_zone_rule": "fixed",
                      "w_taylor": "printed", "l": 0.0, "Lambda3": 1.0, "P21": "book",
                      "ablations": False, **FRICTION_DEFAULTS},
            key_help={
                **OBSERVER_REF_HELP, **FRICTION_HELP,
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
    factor = check_observer_steps({"hgo": loop.blocks["hgo"]}, cfg["dt"], cfg["method"])["hgo"]
    loop_factor, fastest = arm_step_factor(loop, cfg["dt"], cfg["method"],
                                           batch=len(PD_VARIANTS))
    tr = simulate_arm(loop, cfg["t_end"], cfg, ctx, batch=len(PD_VARIANTS))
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
            rules=HIGHGAIN_RULES,
            help="book 8.12 / Theorem 8.1: high-gain observers with eps = 0.012, 0.006, 0.003 "
                 "on the two-link arm under PD control; steady estimation error per eps",
            defaults={"t_end": 4.0, "dt": 1e-3, "method": "rk4", "compile": "trace",
                      "record_every": 5,
                      "transient": 1.0, "eps": [0.012, 0.006, 0.003], "K1": 2.0, "K2": 1.0,
                      "feedback": "measured", "ref_amplitude": [0.5, 0.4],
                      "ref_frequency": [1.0, 1.3]},
            key_help={
                **OBSERVER_REF_HELP,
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
    factors = check_observer_steps(obs, cfg["dt"], cfg["method"])
    comps = {"plant": arm, "ref": arm_reference(cfg["ref_amplitude"], cfg["ref_frequency"]),
             "pd": PDController(2), **obs}
    fb = "plant.x" if cfg["feedback"] == "measured" else \
        f"hgo{min(range(len(eps_list)), key=lambda i: eps_list[i])}.x_hat"
    wiring = {"pd.x": "plant.x", "pd.v": fb, "pd.x_ref": "ref.x", "plant.u": "pd.u",
              **{f"{k}.y": "plant.x" for k in obs}}
    tr = simulate_arm(ClosedLoop(comps, wiring), cfg["t_end"], cfg, ctx)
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



__all__ = ["pd_observer_rbf_loop", "PD_VARIANTS", "RBF_ABLATIONS", "residual_bounds"]
