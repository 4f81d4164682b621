"""Rebuild the experiment table of ``docs/experiments.md`` from the experiments' own
metrics, and check it.

Each row of the table (``| `name` | source | what it shows (defaults) |``) is made from a
template in :data:`ROWS`: the text between ``{{`` and ``}}`` is a Python expression over
the metrics of the experiment's default run (``m["metric"]``) and of its named variant
runs (``v["variant"]["metric"]``, with the ``--set`` overrides of :data:`VARIANTS`;
``runs`` is the list of all of them, default first, for :func:`spread` in multi-seed
rows), followed by an optional ``|format`` (see :func:`fmt`). So every number of the table comes
from a run of the command that the row names.

Usage::

    python benchmarks/readme_table.py --check            # run, compare, exit 1 on a change
    python benchmarks/readme_table.py --write            # run, rewrite the table's rows
    python benchmarks/readme_table.py --check --only lorenz-identification chua-tracking
    python benchmarks/readme_table.py --check --reuse    # reuse runs of an earlier call

Runs go to ``--runs DIR`` (default ``runs/readme-table``), one folder per run
(``NAME`` or ``NAME@VARIANT``); ``--reuse`` takes a folder's ``metrics.json`` again when its
``config.json`` says the run finished with the configuration the row's overrides resolve
to today. The slow experiments
(column, backstepping, pipeline) take minutes each: see the experiment times in
``docs/benchmarks.md``.
``tests/test_readme_table.py`` runs the check on fast experiments.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import re
import statistics
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

#: the page that holds the experiment table
TABLE = Path(__file__).resolve().parents[1] / "docs/experiments.md"

#: extra runs of an experiment, by name: their ``--set`` overrides
VARIANTS: dict[str, dict[str, list[str]]] = {
    "lorenz-identification": {"riccati": ["law=riccati"]},
    "duffing-identification": {"riccati": ["law=riccati"]},
    "chua-identification": {"riccati": ["law=riccati"], "dead_zone": ["law=dead_zone"]},
    "lorenz-tracking": {"differential": ["riccati=differential_stable"]},
    "delay-openloop": {"escape": ["t_end=5"]},
    "ozonation-estimation": {
        "p972": ["preset=9.7.2"], "noisy": ["noise=0.01"],
        "p972_noisy": ["preset=9.7.2", "noise=0.01"], "book": ["observer=book"],
        "book_p972": ["observer=book", "preset=9.7.2"]},
    "observer-tracking": {"vdp": ["plant=van-der-pol"]},
    "pipeline": {"seed1": ["seed=1"], "seed2": ["seed=2"]},
}

#: experiment -> (source column, template of the "what it shows" column)
ROWS: dict[str, tuple[str, str]] = {
    "lorenz-identification": (
        "book Exp. 1.1",
        'sliding-mode DNN learning: RMS error {{m["rms_error_after_transient"]}} after 1 s '
        '(max {{m["max_error_after_transient"]}}), fast weights {{m["weight_min"]|int}}..'
        '{{m["weight_max"]|int}} (`--set law=riccati` K1 = 2e4: RMS '
        '{{v["riccati"]["rms_error_after_transient"]|3}})'),
    "duffing-identification": (
        "book Exp. 2.1",
        'RMS error {{m["rms_error_after_transient"]}} after 1 s (Riccati law: '
        '{{v["riccati"]["rms_error_after_transient"]|3}}, it cannot learn the time forcing)'),
    "chua-identification": (
        "book Exp. 3.1",
        'RMS error {{m["rms_error_after_transient"]}} after 1 s (Riccati law: '
        '{{v["riccati"]["rms_error_after_transient"]}}, dead zone: '
        '{{v["dead_zone"]["rms_error_after_transient"]}})'),
    "lorenz-regulation": (
        "book Exp. 1.2",
        'settling error {{m["neuro_settling_error_set1"]}} / '
        '{{m["neuro_settling_error_set2"]|1}} at (11, 11, 45) / (8.5, 8.5, 28); PID '
        '{{m["pid_settling_error_set1"]}} / {{m["pid_settling_error_set2"]}}; model-based '
        'LQR {{m["lqr_settling_error_set1"]|1}} / {{m["lqr_settling_error_set2"]|1}}; peak '
        'input {{m["neuro_peak_input"]|3}}'),
    "lorenz-tracking": (
        "book Exp. 1.3",
        'circle reference: RMS error {{m["neuro_rms_error_after_transient"]}} after 1 s (PID '
        '{{m["pid_rms_error_after_transient"]}}, LQR {{m["lqr_rms_error_after_transient"]|1}}'
        '), input RMS {{m["neuro_input_rms"]|3}}; `--set riccati=differential_stable`: '
        '{{v["differential"]["neuro_rms_error_after_transient"]}} with P_c(t) SPD (plot '
        "`riccati.png`, book Fig. 7.13)"),
    "duffing-tracking": (
        "book Exp. 2.2",
        'one input: RMS error {{m["neuro_rms_error_after_transient"]}} (PID '
        '{{m["pid_rms_error_after_transient"]}}, LQR {{m["lqr_rms_error_after_transient"]}})'),
    "chua-tracking": (
        "book Exp. 3.2",
        'RMS error {{m["neuro_rms_error_after_transient"]}} (PID '
        '{{m["pid_rms_error_after_transient"]}})'),
    "tracking-compensators": (
        "book 6.1, 6.3",
        'RMS error: exact {{m["exact_rms_error_after_transient"]}}, none '
        '{{m["none_rms_error_after_transient"]}}, local optimal '
        '{{m["local-optimal_rms_error_after_transient"]}}, derivative estimate '
        '{{m["derivative_rms_error_after_transient"]}}, sliding '
        '{{m["sliding_rms_error_after_transient"]}}, sliding with boundary layer '
        '{{m["sliding-bl_rms_error_after_transient"]}}; local optimal with \\|u_i\\| <= 250: '
        'peak {{m["local-optimal-constrained_peak_input"]|int}} (unconstrained '
        '{{m["local-optimal_peak_input"]|int}}), QP violation '
        '{{m["local-optimal-constrained_qp_max_violation"]|.3g}}'),
    "highgain-observer": (
        "book 8.12, Thm 8.1",
        "arm under PD, eps = 0.012 / 0.006 / 0.003: velocity-estimate RMS "
        '{{m["velocity_error_rms_eps0.012"]|3}} / {{m["velocity_error_rms_eps0.006"]|.4f}} / '
        '{{m["velocity_error_rms_eps0.003"]|.4f}} rad/s '
        '(x{{m["velocity_error_ratio_0.012_to_0.006"]|.1f}}, '
        'x{{m["velocity_error_ratio_0.006_to_0.003"]|.1f}} per halving), '
        'position-estimate RMS x{{m["position_error_ratio_0.012_to_0.006"]|.1f}}, '
        'x{{m["position_error_ratio_0.006_to_0.003"]|.1f}} per halving'),
    "observer-estimation": (
        "book 6.2, ours",
        "Van der Pol seen through y = x1, RMS error of x2 / RMS of x2 over 10-20 s, "
        "noise-free (noise d = 0.05): chain-form DNN observer (ours) "
        '{{m["dnn_observer_x2_error_ratio"]}} ({{m["dnn_observer_noisy_x2_error_ratio"]|3}}), '
        'high-gain 8.12 {{m["high_gain_x2_error_ratio"]|3}} '
        '({{m["high_gain_noisy_x2_error_ratio"]|3}}), EKF with the true model (reference) '
        '{{m["ekf_x2_error_ratio"]|1}} ({{m["ekf_noisy_x2_error_ratio"]}}); the book\'s printed '
        'design {{m["luenberger_x2_error_ratio"]|3}} ({{m["luenberger_noisy_x2_error_ratio"]|3}}),'
        ' with the delay term {{m["delay_term_x2_error_ratio"]|3}} '
        '({{m["delay_term_noisy_x2_error_ratio"]|3}})'),
    "observer-tracking": (
        "book 6.2.5, ours",
        "tracking with only y measured: RMS error after 4 s "
        '{{m["algebraic_rms_tracking_error"]|3}} (algebraic Riccati), '
        '{{m["differential_stable_rms_tracking_error"]|3}} (`differential_stable`), '
        '{{m["constrained_rms_tracking_error"]|3}} with \\|u_i\\| <= 3; the book-sign '
        'differential Riccati leaves the positive cone at t = '
        '{{m["differential_t_reached"]|.2f}} s; chain-form observer (ours) '
        '{{m["chain_rms_tracking_error"]|3}} (this matched plant is not in chain form); '
        '`--set plant=van-der-pol`: book observer '
        '{{v["vdp"]["differential_stable_rms_tracking_error"]|3}}, chain-form observer '
        '{{v["vdp"]["chain_rms_tracking_error"]|3}}'),
    "robot-identification": (
        "book 8.5.1",
        'RMS identification error after 2 s: dead-zone law {{m["dead_zone_rms_error"]|3}}, '
        'sliding-mode learning {{m["sliding_mode_rms_error"]|3}}'),
    "robot-pd-observer-rbf": (
        "book 8.5.3",
        'steady tracking RMS: PD {{m["pd_rms_error"]|3}} rad, PD + RBF '
        '{{m["pd_rbf_rms_error"]|3}} rad ({{-m["rbf_error_reduction"]|%}}), PD + RBF + '
        'high-gain observer {{m["pd_rbf_hgo_rms_error"]|3}} rad, computed torque '
        '{{m["computed_torque_rms_error"]|1}} rad'),
    "robot-neuro-control": (
        "book 8.5.2 (reconstructed)",
        'tracking RMS after the warm-up + 0.5 s: exact compensation '
        '{{m["exact_rms_error"]|3}} rad, sliding mode {{m["sliding_rms_error"]|3}} rad, local '
        'optimal {{m["local_optimal_rms_error"]|3}} rad; torque total variation '
        '{{m["exact_input_tv"]|int}} / {{m["sliding_input_tv"]|int}} / '
        '{{m["local_optimal_input_tv"]|int}} N m (the sgn compensator chatters)'),
    "column-openloop": (
        "book 10.1-10.12",
        'uniform start -> steady state x11 = {{m["x11_settle"]|.3f}}, x155 = '
        '{{m["x155_settle"]|.3f}}, D = {{m["D_settle"]|.1f}}, B = {{m["B_settle"]|.1f}} mol/s;'
        ' +0.2 mol/s R_L: dx11 = {{m["RL_step_dx11"]|+.3f}}, dx155 = '
        '{{m["RL_step_dx155"]|+.3f}}; +0.2 R_V: dx11 = {{m["RV_step_dx11"]|+.3f}}, dx155 = '
        '{{m["RV_step_dx155"]|+.3f}}; the book energy balance (10.9) is infeasible at t = '
        '{{m["book_energy_infeasible_at_s"]|.1f}} s (hence constant molar overflow, see '
        'below)'),
    "column-identification": (
        "book 10.14-10.20",
        'RMS identification error x155 {{m["rms_error_x155"]|.4f}}, x11 {{m["rms_error_x11"]|.4f}} '
        'after 1000 s (max {{m["max_error_after_10pct"]|.3f}})'),
    "column-control": (
        "book 10.21-10.25",
        "the book's set points (0.3, 0.8) and (0.2, 0.8) are "
        '{{"unreachable" if min(m["sp1_unreachable_by"], m["sp3_unreachable_by"]) > 1e-3 '
        'else "REACHABLE (check the proof)"}} for this column with any controller (comp. 5 '
        "is non-volatile, so z1/x11 + z5/x155 = 1; proof and check in Distillation); neuro "
        "(sign-informed W2(0), input limits) holds (0.3, 0.9) to "
        '{{m["neuro_sp2_mean_abs_err_x11"]}} / {{m["neuro_sp2_mean_abs_err_x155"]}} (PI '
        '{{m["pi_sp2_mean_abs_err_x11"]}} / {{m["pi_sp2_mean_abs_err_x155"]}}) and rejects '
        'the feed step (max {{m["neuro_feed_max_dev_x155"]|.3f}}, back within 0.005 in '
        '{{m["neuro_feed_recovery_s_x155"]|.0f}} s); on the reachable projection both '
        "controllers reach every set point"),
    "delay-backstepping": (
        "Ge, Hong & Lee §3-4",
        'RMS \\|z1\\| after 10 s: full controller {{m["backstepping_rms_z1"]}} (max '
        '{{m["backstepping_max_z1"]}}, max \\|u\\| {{m["backstepping_max_u"]|3}}); without '
        'delay compensation {{"diverges at t = %.2f s" % m["nocomp_divergence_time"] '
        'if m["nocomp_diverged"] else "bounded"}}; without networks '
        '{{m["nonn_rms_z1"]|3}}'),
    "delay-backstepping-sweep": (
        "Ge Remark 3.2",
        '{{sum(k.endswith("_diverged") for k in m)}} design points in one batch: eps_i0 = '
        '0.25 / 0.5 / 1: RMS \\|z1\\| {{m["eps00.25_rms_z1"]}} / {{m["eps00.5_rms_z1"]}} / '
        '{{m["nominal_rms_z1"]}}; {{", ".join(name for key, name in [("gamma0.5", "Gamma = '
        '0.5"), ("gamma8", "Gamma = 8"), ("sigma0.05", "sigma = 0.05"), ("sigma0.8", "sigma = '
        '0.8"), ("eps02", "eps_i0 = 2"), ("c_z0.005", "c_z = 0.005"), ("c_z0.08", "c_z = '
        '0.08")] if m[key + "_diverged"]) or "none"}} diverge'),
    "delay-backstepping-order3": (
        "own 3rd-order example",
        'order-n construction with a negative g_2: '
        '{{"diverged" if m["backstepping_diverged"] else "bounded"}}, RMS \\|z1\\| '
        '{{m["backstepping_rms_z1"]}} (no networks {{m["nonn_rms_z1"]}}: the networks '
        '{{"do not help" if m["nonn_rms_z1"] <= m["backstepping_rms_z1"] else "help"}} at '
        "this tuning)"),
    "ricalde-tracking": (
        "Ricalde & Sanchez §V",
        'RHONN + bounded inverse-optimal law: RMS error {{m["rms_tracking_error"]}} over the '
        'last 10 s, max \\|u\\| = {{m["max_abs_u"]|.3g}} = umax (hit at switch-on: '
        '\\|u\\| = {{m["u_norm_at_switch_on"]|.3g}}), settling {{m["settling_time"]}} s'),
    "ricalde-sweep": (
        "Ricalde §V",
        '{{m["scenarios"]|.0f}} scenarios in one batch: max error '
        '{{m["max_tracking_error_phi_0.02"]}} (phi = 0.02) to {{m["max_tracking_error_phi_2"]}}'
        ' (phi = 2); umax = 0.5 cannot track (max error {{m["max_tracking_error_umax_0.5"]}})'),
    "arm-openloop": (
        "book 8.1-8.5",
        "two-link arm with the book's time-varying friction (factor w) under sine torques: "
        'speeds up to {{m["max_speed"]}} rad/s, RMS friction torque {{m["rms_friction"]}} N m'),
    "ozonation-openloop": (
        "book 9.7.1",
        '{{"c_gas >= 0" if m["c_gas_min"] >= 0 else "c_gas < 0 (!)"}}, '
        '{{"c_i decrease monotonically" if m["c_max_increase"] <= 0 else "c_i increase (!)"}}'
        ', ozone balance (9.2) residual {{m["balance_rel_residual"]|1}}, reconstructed Qbar '
        'within {{m["Qbar_rel_max_error"]|%}}'),
    "delay-openloop": (
        "Ge eq. 1 example",
        'matches a method-of-steps reference to {{m["reference_max_error"]|1}}; '
        '`--set t_end=5` reports the finite escape (exit 0, status "diverged at t = '
        '{{v["escape"]["divergence_time"]|.2f}} s")'),
    "ozonation-estimation": (
        "book 9.5-9.7 + ours",
        'our fit of both rate constants from c_gas alone (default): errors '
        '{{100 * m["k1_rel_error"]|.3f}} % / {{100 * m["k2_rel_error"]|.4f}} % (9.7.1), '
        '{{100 * v["p972"]["k1_rel_error"]|.3f}} % / '
        '{{100 * v["p972"]["k2_rel_error"]|.4f}} % (9.7.2), within 5 % after '
        '{{m["time_to_5pct"]|.0f}} s / {{v["p972"]["time_to_5pct"]|.0f}} s; with 1 % noise '
        '{{100 * v["noisy"]["k1_rel_error"]|.2f}} % / {{100 * v["noisy"]["k2_rel_error"]|.1f}}'
        ' % and {{100 * v["p972_noisy"]["k1_rel_error"]|.1f}} % / '
        '{{100 * v["p972_noisy"]["k2_rel_error"]|.1f}} %; k1 = k2, Q = 0 and short '
        "transients reported as not identifiable. The book's neuro-observer (`--set "
        "observer=book`) cannot separate two compounds of equal c(0): "
        '{{100 * v["book"]["k1_rel_error"]|.0f}} % / {{100 * v["book"]["k2_rel_error"]|.0f}}'
        ' % (9.7.1), {{100 * v["book_p972"]["k1_rel_error"]|.0f}} % / '
        '{{100 * v["book_p972"]["k2_rel_error"]|.0f}} % (9.7.2)'),
    "pipeline": (
        "torchdnn",
        "3 seeds, mean ± sd (default run, seed 0, in brackets): test-split free-run fit DNN "
        '(k = 320, {{m["dnn_parameters"]|.0f}} parameters) '
        '{{spread(runs, "dnn_fit_mean", ".1f", " %")}}, MLP ODE '
        '({{m["mlp_parameters"]|.0f}} parameters) {{spread(runs, "mlp_fit_mean", ".1f", " %")}},'
        ' linear LS {{spread(runs, "linear_fit_mean", ".1f", " %")}}; tracking RMS after 5 s'
        ': trained + adapting {{spread(runs, "track_rms_error_trained", "3")}}, untrained + '
        'adapting {{spread(runs, "track_rms_error_untrained", "3")}} (pre-training gain '
        '{{spread(runs, "track_pretraining_gain", "3", "x")}}), PID '
        '{{spread(runs, "track_rms_error_pid")}}'),
    "gradient-identification": (
        "torchdnn",
        'the pipeline with a small budget (6 epochs each, 24 trajectories, 20 s adaptation, '
        '10 s tracking): fit DNN {{m["dnn_fit_mean"]|.1f}} %, linear '
        '{{m["linear_fit_mean"]|.1f}} %, MLP {{m["mlp_fit_mean"]|.1f}} % at that budget; '
        'pre-training gain {{m["track_pretraining_gain"]|.1f}}x'),
}

_FIELD = re.compile(r"\{\{(.+?)\}\}")
_ROW = re.compile(r"^\| `([a-z0-9-]+)` \| (.*?) \| (.*) \|$")


def fmt(x: float, spec: str = "") -> str:
    """A number as the table prints it.

    ``spec``: ``""`` or a digit ``n``: ``n`` significant digits (default 2), fixed point
    for ``1e-2 <= |x| < 1e4`` and ``1.4e-3`` style otherwise; ``int``: rounded, thousands
    grouped by spaces (``41 714``); ``%`` and ``+%``: ``x`` times 100 with 2 significant
    digits (``+`` keeps the sign); any other spec is Python's ``format(x, spec)``."""
    if spec == "int":
        return f"{x:,.0f}".replace(",", " ")
    if spec in ("%", "+%"):
        s = fmt(100 * x)
        return ("+" + s if spec == "+%" and x >= 0 else s) + " %"
    if spec and not spec.isdigit():
        return format(x, spec)
    n = int(spec or 2)
    if x == 0 or not math.isfinite(x):
        return str(x) if x else "0"
    a = abs(x)
    exp10 = math.floor(math.log10(a))
    if 1e-2 <= a < 1e4:
        digits = n - 1 - exp10
        if digits <= 0:
            return f"{round(x, digits):.0f}"
        out = f"{x:.{digits}f}"
        # a value that rounds up to the next decade keeps n significant digits
        if abs(float(out)) >= 10 ** (exp10 + 1) and digits > 0:
            out = f"{x:.{digits - 1}f}"
        return out
    mant, e = f"{x:.{n - 1}e}".split("e")
    return f"{mant}e{int(e)}"


def spread(runs: Sequence[Mapping[str, float]], key: str, spec: str = "",
           unit: str = "") -> str:
    """``mean ± sd (first)`` of metric ``key`` over ``runs`` (sample standard deviation;
    the first run, the default seed, in brackets), each number by :func:`fmt`."""
    xs = [float(r[key]) for r in runs]
    return (f"{fmt(statistics.mean(xs), spec)} ± {fmt(statistics.stdev(xs), spec)}{unit} "
            f"({fmt(xs[0], spec)}{unit})")


def render(template: str, m: Mapping[str, float], v: Mapping[str, Mapping[str, float]]) -> str:
    """The template with each ``{{expression|format}}`` replaced by its value."""

    def one(match: re.Match) -> str:
        expr, _, spec = match.group(1).rpartition("|") if "|" in match.group(1) else \
            (match.group(1), "", "")
        try:
            value = eval(expr, {"math": math, "m": m, "v": v, "runs": [m, *v.values()],
                                "spread": spread})  # noqa: S307 - our own templates
        except KeyError as exc:
            raise KeyError(f"template field {{{{{match.group(1)}}}}}: no metric {exc}") \
                from None
        return value if isinstance(value, str) else fmt(float(value), spec.strip())

    return _FIELD.sub(one, template)


def readme_rows(text: str) -> dict[str, tuple[str, str]]:
    """``name -> (source, what it shows)`` of the experiment table."""
    rows = {}
    for line in text.splitlines():
        hit = _ROW.match(line)
        if hit:
            rows.setdefault(hit.group(1), (hit.group(2), hit.group(3)))
    return rows


def row_line(name: str, source: str, shows: str) -> str:
    return f"| `{name}` | {source} | {shows} |"


def run_metrics(name: str, variant: str | None, runs: Path, reuse: bool) -> dict[str, float]:
    """Metrics of experiment ``name`` at its defaults (or with ``VARIANTS[name][variant]``),
    run now or, with ``reuse``, read back from a finished earlier run whose recorded
    configuration equals the one these overrides resolve to today."""
    from torchdnn.runner import run_experiment
    from torchdnn.runner.base import get_experiment, parse_overrides

    overrides = VARIANTS.get(name, {}).get(variant, []) if variant else []
    out = runs / (f"{name}@{variant}" if variant else name)
    if reuse and (out / "config.json").is_file():
        saved = json.loads((out / "config.json").read_text())
        want = json.loads(json.dumps(parse_overrides(get_experiment(name), overrides)))
        if saved.get("status") in ("ok", "diverged") and saved.get("config") == want:
            return json.loads((out / "metrics.json").read_text())
    result, _ = run_experiment(name, out=out, overrides=overrides, progress=False, force=True)
    if result.status == "interrupted":
        raise KeyboardInterrupt
    return {k: float(x) for k, x in result.metrics.items()}


def build_rows(names: Sequence[str], runs: Path, reuse: bool) -> dict[str, str]:
    """``name -> rendered table line`` for ``names``."""
    lines = {}
    for name in names:
        source, template = ROWS[name]
        m = run_metrics(name, None, runs, reuse)
        v = {k: run_metrics(name, k, runs, reuse) for k in VARIANTS.get(name, {})}
        lines[name] = row_line(name, source, render(template, m, v))
        print(f"  {name}: done", file=sys.stderr)
    return lines


def compare(text: str, lines: Mapping[str, str]) -> list[str]:
    """Unified diffs of the table rows that differ from ``lines`` (empty: all agree)."""
    have = readme_rows(text)
    diffs = []
    for name, want in lines.items():
        got = row_line(name, *have[name]) if name in have else "(no row)"
        if got != want:
            diffs.append("\n".join(difflib.unified_diff([got], [want], "docs/experiments.md",
                                                        "rebuilt", lineterm="")))
    return diffs


def rewrite(text: str, lines: Mapping[str, str]) -> str:
    """``text`` with the experiment rows of ``lines`` replaced (the first row of each
    name: the main table comes before the sections' own tables)."""
    out, done = [], set()
    for line in text.splitlines(keepends=True):
        hit = _ROW.match(line.rstrip("\n"))
        if hit and hit.group(1) in lines and hit.group(1) not in done:
            done.add(hit.group(1))
            line = lines[hit.group(1)] + "\n"
        out.append(line)
    return "".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--check", action="store_true", help="exit 1 when a row differs")
    mode.add_argument("--write", action="store_true", help="rewrite the table's rows")
    p.add_argument("--only", nargs="+", default=None, metavar="NAME")
    p.add_argument("--runs", type=Path, default=Path("runs/readme-table"))
    p.add_argument("--reuse", action="store_true",
                   help="reuse finished runs of an earlier call (same resolved config)")
    args = p.parse_args(argv)
    names = args.only or list(ROWS)
    unknown = sorted(set(names) - set(ROWS))
    if unknown:
        p.error(f"--only: no template for {unknown}; templates: {sorted(ROWS)}")
    lines = build_rows(names, args.runs, args.reuse)
    text = TABLE.read_text()
    if args.write:
        from torchdnn.io import atomic_write_bytes

        atomic_write_bytes(TABLE, rewrite(text, lines).encode())
        print(f"rewrote {len(lines)} rows of {TABLE}")
        return 0
    diffs = compare(text, lines)
    for d in diffs:
        print(d)
    print(f"{len(lines) - len(diffs)} of {len(lines)} rows agree with {TABLE.name}")
    return 1 if diffs else 0


if __name__ == "__main__":
    sys.exit(main())
