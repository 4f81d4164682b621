"""Stage 5 of the pipeline (:mod:`torchdnn.studies.pipeline.experiments`): the trained DNN as
a series-parallel identifier inside the direct-linearisation controller, tracking the
circle next to the untrained and frozen variants and a PID; and the figure styles shared
by the stages."""

from __future__ import annotations

import math
from pathlib import Path

import torch

from torchdnn.plotting import compare_states, plot_signals
from torchdnn.runner.base import RunContext


def stop_if_interrupted(tr) -> None:
    """Raise :class:`KeyboardInterrupt` for a run stopped by Ctrl-C (status
    ``"interrupted"``), so that the pipeline reports the stage it was in."""
    if tr.status == "interrupted":
        raise KeyboardInterrupt(tr.message)


def series_parallel_twin(mcfg: dict, n: int, m: int, weights: dict | None):
    """The identifier of model config ``mcfg`` in series-parallel form (features
    ``sigma(x)`` of the measured state), with ``weights`` (a state dict of the trained
    model) or its initial weights (``None``: the untrained identifier)."""
    from torchdnn.training.models import build_model

    dnn = build_model(mcfg, n, m, series_parallel=True)
    if weights is not None:
        dnn.load_state_dict(weights)
    return dnn.double()


def tracking_loop(plant, ref, identifier, *, umax: float, K1: float | None, R: float,
                  Lambda: float, Q: float):
    """Plant + reference + series-parallel DNN + Riccati law (``K1 = None``: frozen
    weights) + direct linearisation (book 6.9) + local-optimal ``u2`` (6.28, P from 6.25
    with the identifier's A) + ``u = clamp(u1 + u2, -umax, umax)`` (:class:`Saturation`).
    Signals: ``sat.u`` applied input, ``ctl.u`` requested input, ``law.W1`` weights."""
    from torchdnn.control.compensators import LocalOptimalCompensator
    from torchdnn.control.linearization import CompensatedInput, DirectLinearization
    from torchdnn.control.saturation import Saturation
    from torchdnn.laws.base import identifier_wiring
    from torchdnn.laws.riccati import RiccatiLaw
    from torchdnn.sim import ClosedLoop

    comps = {"plant": plant, "ref": ref, "dnn": identifier,
             "lin": DirectLinearization(identifier),
             "comp": LocalOptimalCompensator(R=R, A=identifier.A, Lambda=Lambda, Q=Q),
             "ctl": CompensatedInput(), "sat": Saturation(-umax, umax)}
    w = {"dnn.x": "plant.x", "dnn.u": "sat.u", "lin.x_hat": "dnn.x_hat", "lin.x": "plant.x",
         "lin.x_ref": "ref.x", "lin.dx_ref": "ref.dx", "comp.x": "plant.x",
         "comp.x_ref": "ref.x", "ctl.u1": "lin.u1", "ctl.u2": "comp.u2",
         "ctl.G_pinv": "lin.G_pinv", "sat.u": "ctl.u", "plant.u": "sat.u"}
    if K1 is not None:
        comps["law"] = RiccatiLaw(identifier, K1=K1)
        w |= identifier_wiring(u="sat.u") | {"lin.W1": "law.W1"}
    return ClosedLoop(comps, w)


def pid_tracking_loop(plant, ref, *, umax: float, Kp: float, Ki: float):
    """Model-free baseline: ``u = clamp(-Kp e - Ki int e, -umax, umax)``, ``e = x - x*``."""
    from torchdnn.control.baselines import PIDController
    from torchdnn.control.saturation import Saturation
    from torchdnn.sim import ClosedLoop

    return ClosedLoop({"plant": plant, "ref": ref, "ctl": PIDController(plant.n, Kp=Kp, Ki=Ki),
                       "sat": Saturation(-umax, umax)},
                      {"ctl.x": "plant.x", "ctl.x_ref": "ref.x", "sat.u": "ctl.u",
                       "plant.u": "sat.u"})


def tracking_stage(cfg: dict, ctx: RunContext, recipe, model_dir: Path):
    """Stage ``tracking``: returns (metrics, trajectory arrays, figures, status, message)."""
    from torchdnn.control.reference import circle_reference
    from torchdnn.plants import make_plant
    from torchdnn.training.models import load_trained

    loaded, meta = load_trained(model_dir)
    n, m = meta["n"], meta["m"]
    weights = {"trained": loaded.state_dict(), "untrained": None}
    umax = float(recipe["params"].get("umax", 5.0))
    x0 = torch.as_tensor(cfg["track_x0"], dtype=ctx.dtype).reshape(1, n)
    kw = {"umax": umax, "R": cfg["track_R"], "Lambda": cfg["track_Lambda"], "Q": cfg["track_Q"]}
    runs = {}
    for name, wts in weights.items():
        for suffix, K1 in (("", cfg["track_K1"]), ("_frozen", None)):
            runs[name + suffix] = tracking_loop(
                make_plant(recipe["plant"], **recipe["params"]),
                circle_reference(2, x0=(cfg["track_radius"], 0.0), held=()),
                series_parallel_twin(meta["model"], n, m, wts), K1=K1, **kw)
    runs["pid"] = pid_tracking_loop(make_plant(recipe["plant"], **recipe["params"]),
                                    circle_reference(2, x0=(cfg["track_radius"], 0.0), held=()),
                                    umax=umax, Kp=cfg["track_pid_Kp"], Ki=cfg["track_pid_Ki"])
    rec = max(1, round(0.05 / cfg["track_dt"]))
    traj: dict[str, torch.Tensor]
    metrics, traj, status, msg, res = {"track_umax": umax}, {}, "ok", "", {}
    for name, loop in runs.items():
        ov = {"plant.x": x0} | ({} if name == "pid" else {"dnn.x_hat": x0})
        tr = ctx.simulate(loop.to(ctx.dtype), cfg, t_span=(0.0, cfg["track_t_end"]),
                          dt=cfg["track_dt"], batch=1, overrides=ov, record_every=rec)
        stop_if_interrupted(tr)
        t, x, xr = tr.t, tr["plant.x"][:, 0], tr["ref.x"][:, 0]
        u, u_req = tr["sat.u"][:, 0], tr["ctl.u"][:, 0]
        e = (x - xr).norm(dim=-1)
        late = t >= cfg["track_transient"]
        rms = lambda v: float(v.pow(2).mean().sqrt()) if v.numel() else math.nan  # noqa: E731
        metrics[f"track_rms_error_{name}"] = rms(e[late])
        metrics[f"track_max_error_{name}"] = float(e[late].max()) if late.any() else math.nan
        metrics[f"track_rms_error_all_{name}"] = rms(e)
        metrics[f"track_peak_input_{name}"] = float(u.abs().max())
        metrics[f"track_peak_requested_input_{name}"] = float(u_req.abs().max())
        metrics[f"track_saturated_fraction_{name}"] = float(
            (u_req.abs() > umax).any(-1).to(torch.float64).mean())
        if "law.W1" in tr.signals:
            metrics[f"track_weight_change_{name}"] = float(
                (tr["law.W1"][-1, 0] - tr["law.W1"][0, 0]).norm())
        res[name] = (t, x, u, e)
        if tr.status != "ok":
            status, msg = tr.status, f"tracking {name}: {tr.message}"
        if name == "trained":
            traj |= {"t_track": t, "x_track": x, "u_track": u, "u_track_requested": u_req,
                     "x_ref_track": xr, "x_hat_track": tr["dnn.x_hat"][:, 0],
                     "W1_track": tr["law.W1"][:, 0]}
        else:
            traj |= {f"x_track_{name}": x, f"u_track_{name}": u}
    # the linear error feedback of the neuro-controller: D*' = (A - R^-1 P) D* + d (6.10)
    P, A = runs["trained"].blocks["comp"].P, runs["trained"].blocks["dnn"].A
    metrics["track_error_feedback_rate"] = float(
        -torch.linalg.eigvals(A - P / cfg["track_R"]).real.max())
    metrics["track_pretraining_gain"] = metrics["track_rms_error_untrained"] / max(
        metrics["track_rms_error_trained"], 1e-300)
    t = res["trained"][0]
    labels = {k: v for k, v in TRACK_LABELS.items() if k != "untrained_frozen"}
    figs = {k: styled(f) for k, f in {
        "tracking": compare_states(t, {"reference": traj["x_ref_track"]}
                                   | {labels[k]: res[k][1] for k in labels},
                                   title="tracking the circle: states vs reference"),
        "tracking_inputs": plot_signals(t, {labels[k]: res[k][2] for k in
                                            ("trained", "untrained", "pid")},
                                        ylabel="applied u", title=f"inputs (|u_i| <= {umax:g})"),
        "tracking_error": plot_signals(t, {TRACK_LABELS[k]: res[k][3].clamp_min(1e-12)
                                           for k in res},
                                       ylabel="|x - x*|", logy=True, title="tracking error"),
    }.items()}
    for sgn in (-1, 1):
        figs["tracking_inputs"].axes[0].axhline(sgn * umax, color="k", ls=":", lw=0.8)
    return metrics, traj, figs, status, msg


TRACK_LABELS = {"trained": "neuro, trained + adapt", "untrained": "neuro, untrained + adapt",
                "trained_frozen": "neuro, trained frozen",
                "untrained_frozen": "neuro, untrained frozen", "pid": "PID"}

#: one colour per curve name in every figure of the pipeline (the PID's and the
#: reference's as in :data:`~torchdnn.plotting.CONTROLLERS`)
STYLES = {"reference": "black", "plant": "black", "frozen DNN": "tab:gray",
          "adapted DNN": "tab:blue", "neuro, trained + adapt": "tab:blue",
          "neuro, untrained + adapt": "tab:orange", "neuro, trained frozen": "tab:green",
          "neuro, untrained frozen": "tab:purple", "PID": "tab:red"}


def styled(fig):
    """``fig`` with every line named in :data:`STYLES` in its colour (the columns of a
    multi-column signal, ``name[j]``, told apart by line style) and its legends redrawn."""
    from torchdnn.plotting import legend_outside

    for ax in fig.axes:
        for line in ax.get_lines():
            name, _, col = line.get_label().partition("[")
            if name in STYLES:
                line.set_color(STYLES[name])
                if col:
                    line.set_linestyle(("-", "--", ":", "-.")[int(col.rstrip("]")) % 4])
        old = ax.get_legend()
        if old is not None:
            legend_outside(ax, fontsize=old.get_texts()[0].get_fontsize())
    return fig


def tracking_notes(cfg: dict) -> dict:
    return {
        "tracking": (
            "trained DNN loaded from OUT/dnn, run series-parallel (x_hat' = A x_hat + "
            "W1 sigma(V1 x) + u, same weights; the controller's W1 sigma(V1 x) is then the "
            "model's estimate of f(x) - A x at the measured state), Riccati law "
            f"K1 = {cfg['track_K1']} on W1 from the trained W1 (V1 kept); u = sat(v1 + u2), "
            "v1 = x*' - A x* - W1 sigma(V1 x) (6.9), u2 = -R^-1 P D* (local optimal 6.28, "
            "gain 1), P from A^T P + P A + P Lambda P + Q = 0 (6.25) with A = the "
            f"identifier's, Lambda = {cfg['track_Lambda']} I, Q = {cfg['track_Q']} I, "
            f"R = {cfg['track_R']} I; so D*' = (A - R^-1 P) D* + d with d = f(x) - A x - "
            "W1 sigma(V1 x) the model error: the tracking error scales with the identifier's "
            "error, which is what pre-training should lower. Not the exact (6.11) or "
            "derivative-estimate (6.18) compensators: with the true drift or a differentiated "
            "x they cancel f(x) whatever W1 is, i.e. they need the plant model or a "
            "noise-amplifying derivative and would hide the identifier"),
        "tracking_reference": (
            f"circle x1*' = x2*, x2*' = -sin(x1*), x*(0) = ({cfg['track_radius']}, 0) (period "
            "~6.7 s for radius 1; needs |u| <~ 2, inside |u_i| <= umax); plant x(0) = "
            f"{cfg['track_x0']} = x_hat(0); applied input clamped to |u_i| <= umax by a "
            "Saturation block (identifier and law see the applied input)"),
        "tracking_metrics": (
            f"track_rms_error_* = RMS of |x - x*| over t >= {cfg['track_transient']} s; "
            "_all over the whole run; runs: trained / untrained (initial weights W1 = 0) with "
            "the law, *_frozen without it, pid = model-free PID Kp = "
            f"{cfg['track_pid_Kp']}, Ki = {cfg['track_pid_Ki']} (the tracking experiments' "
            "gains, not tuned here) with the same saturation; track_pretraining_gain = "
            "untrained + adapt RMS / trained + adapt RMS; track_error_feedback_rate = the "
            "slowest rate of A - R^-1 P (the PID's proportional rate is Kp)"),
    }


__all__ = ["tracking_stage", "tracking_loop", "pid_tracking_loop", "series_parallel_twin",
           "styled", "tracking_notes", "TRACK_LABELS", "STYLES", "stop_if_interrupted"]
