"""``torchdnn sweep``: the grid, the batched path (one simulate call) against one run per
variant, and the summary files."""

from __future__ import annotations

import json
import math

import pytest

from torchdnn.cli import main
from torchdnn.runner.base import get_experiment
from torchdnn.runner.sweep import grid_variants, parse_grid, run_sweep

# short horizons keep each variant well under a second
RICALDE = ["t_end=1.5", "t_on=1.0", "window=0.5", "record_every=20"]
LORENZ = ["t_end=0.3", "transient=0.1", "law=riccati"]


def test_grid_parsing_and_product():
    exp = get_experiment("ricalde-tracking")
    grid = parse_grid(exp, ["phi=0.1,1", "chi=2,4.5"])
    assert grid == {"phi": [0.1, 1.0], "chi": [2.0, 4.5]}  # ints coerced to float keys
    assert grid_variants(grid) == [{"phi": 0.1, "chi": 2.0}, {"phi": 0.1, "chi": 4.5},
                                   {"phi": 1.0, "chi": 2.0}, {"phi": 1.0, "chi": 4.5}]
    for items, match in [(["nope=1,2"], "unknown key"), (["phi=a,b"], "phi"),
                         (["phi"], "KEY=V1"), (["phi=1,1"], "repeated"), ([], "at least one"),
                         (["phi=1,"], "empty value"), (["phi=1", "phi=2"], "twice")]:
        with pytest.raises(ValueError, match=match):
            parse_grid(exp, items)
    ident = get_experiment("lorenz-identification")
    values = parse_grid(ident, ["x_hat0=[[1,0,0],[0,1,0]]"])["x_hat0"]
    assert values == [[1, 0, 0], [0, 1, 0]]  # list-valued keys: a YAML list of lists


def _close(a: float, b: float, rel: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or abs(a - b) <= rel * max(abs(a), abs(b), 1e-12)


def test_batched_ricalde_equals_batches_of_one(tmp_path):
    import torch

    from torchdnn.runner.base import RunContext, parse_overrides
    from torchdnn.runner.sweep import BATCHED

    exp = get_experiment("ricalde-tracking")
    cfg = parse_overrides(exp, RICALDE)
    ctx = RunContext(tmp_path, torch.float64, torch.device("cpu"), 0, False)
    variants = [{"phi": 0.1, "umax": 1.0}, {"phi": 2.0, "umax": 5.0}]
    fn = BATCHED["ricalde-tracking"].fn
    together, status = fn(cfg, variants, ctx)
    assert status == ["ok", "ok"]
    for v, row in zip(variants, together, strict=True):
        (alone,), _ = fn(cfg, [v], ctx)
        # same per-sample arithmetic in a batch of 2 and of 1 (a GEMM's summation order
        # may differ by an ulp, amplified by the switching law over 1.5 s): 1e-6
        for k in ("rms_tracking_error", "max_tracking_error", "max_abs_u", "J"):
            assert _close(row[k], alone[k], 1e-6), (k, row[k], alone[k])
    assert together[0]["max_abs_u"] != together[1]["max_abs_u"]


@pytest.mark.slow
def test_batched_ricalde_equals_one_run_per_variant(tmp_path):
    grid = ["phi=0.1,2.0"]
    batched = run_sweep("ricalde-tracking", grid, overrides=RICALDE, out=tmp_path / "b")
    single = run_sweep("ricalde-tracking", grid, overrides=RICALDE, out=tmp_path / "s",
                       batched=False)
    assert batched.mode == "batched" and single.mode == "sequential"
    assert len(batched.rows) == len(single.rows) == 2
    for rb, rs in zip(batched.rows, single.rows, strict=True):
        assert rb["phi"] == rs["phi"]
        # the same per-sample arithmetic in a batch of 4 and of 1: a GEMM's summation
        # order may differ by an ulp, amplified over 1.5 s by the switching law: 1e-6
        for k in ("rms_tracking_error", "max_tracking_error", "max_abs_u", "J"):
            assert _close(rb[k], rs[k], 1e-6), (k, rb[k], rs[k])
    # the variants differ (the sweep is not one scenario copied)
    assert len({round(r["max_abs_u"], 9) for r in batched.rows}) > 1
    for f in ("sweep.json", "sweep.md", "sweep.png"):
        assert (tmp_path / "b" / f).is_file()
    saved = json.loads((tmp_path / "b" / "sweep.json").read_text())
    assert saved["mode"] == "batched" and len(saved["rows"]) == 2
    assert "| variant | phi | status |" in (tmp_path / "b" / "sweep.md").read_text()
    assert (tmp_path / "s" / "variant-001" / "metrics.json").is_file()


def test_batched_identification_over_initial_states(tmp_path):
    grid = ["x_hat0=[[1.0,-5.0,0.0],[3.0,3.0,3.0]]"]
    batched = run_sweep("lorenz-identification", grid, overrides=LORENZ, out=tmp_path / "b")
    single = run_sweep("lorenz-identification", grid, overrides=LORENZ, out=tmp_path / "s",
                       batched=False)
    assert batched.mode == "batched"
    for rb, rs in zip(batched.rows, single.rows, strict=True):
        for k in ("rms_error_after_transient", "weight_max"):
            assert _close(rb[k], rs[k], 1e-9), (k, rb[k], rs[k])  # smooth law: round-off
    assert batched.rows[0]["rms_error_after_transient"] != \
        batched.rows[1]["rms_error_after_transient"]


def test_unbatchable_key_runs_sequentially_and_batched_flag_refuses(tmp_path):
    res = run_sweep("lorenz-identification", ["A=-8,-6"], overrides=LORENZ, out=tmp_path / "a")
    assert res.mode == "sequential" and [r["A"] for r in res.rows] == [-8.0, -6.0]
    with pytest.raises(ValueError, match="batches over"):
        run_sweep("lorenz-identification", ["A=-8,-6"], overrides=LORENZ,
                  out=tmp_path / "b", batched=True)
    with pytest.raises(ValueError, match="also swept"):
        run_sweep("lorenz-identification", ["A=-8,-6"], overrides=[*LORENZ, "A=-3"],
                  out=tmp_path / "c")


def test_sweep_figure_axes_carry_units(tmp_path):
    """sweep.png: each metric axis names its unit, the swept-key axis its description."""
    from torchdnn.runner.sweep import sweep_figure

    res = run_sweep("lorenz-identification", ["A=-8,-6"], overrides=LORENZ,
                    out=tmp_path / "a")
    fig = sweep_figure(res, ["rms_error_after_transient", "weight_max"])
    labels = [ax.get_ylabel() for ax in fig.axes]
    assert labels == ["rms_error_after_transient\n[state units]", "weight_max\n[-]"]
    assert fig.axes[-1].get_xlabel().startswith("A: ") and "(1/s)" in \
        fig.axes[-1].get_xlabel()


def test_cli_sweep(tmp_path, capsys):
    code = main(["sweep", "ricalde-tracking", "--grid", "phi=0.1,2.0", "--quiet",
                 "--out", str(tmp_path / "cli"), "--metrics", "max_abs_u,J",
                 *[a for s in RICALDE for a in ("--set", s)]])
    out = capsys.readouterr().out
    assert code == 0 and "| variant | phi | status | max_abs_u | J |" in out
    assert "2 variants, batched" in out
    assert main(["sweep", "ricalde-tracking", "--grid", "bogus=1,2", "--out",
                 str(tmp_path / "bad")]) == 2
