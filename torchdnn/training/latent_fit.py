"""``torchdnn fit DIR`` on input-output records (a dataset imported with ``--order``):
latent-state ``linear``, ``dnn`` and ``mlp`` models (:mod:`torchdnn.training.latent`),
trained by simulation error and scored in free run in the data's units.

Pipeline (ours):

1. ``linear``: PO-MOESP subspace model of order N on the normalised training records,
   ``B``, offset by least-squares output error, converted to continuous time
   (:mod:`torchdnn.training.subspace`); its least-squares initial-state encoder; then
   refined by the same simulation-error training as the others (output-error
   refinement, its share of the budget).
2. Step size: RK4 substeps per sample chosen so that ``|lambda| h <= 2`` for the fastest
   mode of the linear model (RK4's stability region holds the left half-disc of radius
   ~2.6); more than 64 substeps, or a ``--substeps`` below the need, is refused with the
   reason. After training the trained model's Jacobian along the validation free run is
   checked the same way (a model that would need more substeps is an error).
3. ``dnn``: ``A, B, c, C`` and the encoder from the trained linear model, ``W1 = 0``
   (so it starts as the linear model), all trainable. ``mlp``: ``C`` and the encoder from
   the linear model, its own dynamics.
4. Training: windows of ``window`` samples (stride ``stride``) of the training records,
   each window's initial state from the encoder applied to its first ``init_samples``
   samples, loss = mean squared normalised output error of the free run over the
   window; Adam, gradient norm clipped at 1; the validation records simulated in free
   run every ``eval_every`` steps, whole, with the training records (a validation part
   cut from the end of one record is short, and a selection on it alone picks by luck;
   the training records' free run over their whole length is a long-horizon test the
   windows do not train), the weights of the lowest pooled free-run RMS kept.
   A non-finite loss restores the best weights and halves the rate; the third time it is
   an error naming the model.
5. Scoring: every validation and test record simulated in free run over its whole length
   from the encoder's initial state (its first ``init_samples`` samples only).

The budget (wall seconds of the whole fit, default 100, so that ``torchdnn fit`` with
its start-up stays within 120 s) is shared after the subspace step and a reserve of
``RESERVE`` s for scoring: linear 10 %, dnn 45 %, mlp 45 % (renormalised over the models
asked for; the dnn and mlp always need the linear model first). The training stops on
wall time, so its result depends on the machine's speed and load.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchdnn.training.latent import (
    MAX_SUBSTEPS,
    RK4_LIMIT,
    LatentModel,
    least_squares_encoder,
    save_latent,
)

LATENT_DEFAULTS: dict[str, Any] = {"budget": 100.0, "hidden": 32, "init_samples": 20,
                                   "window": 64, "stride": 4, "batch": 64, "eval_every": 50,
                                   "lr": {"linear": 5e-3, "dnn": 2e-3, "mlp": 5e-3}}
SHARES = {"linear": 0.1, "dnn": 0.45, "mlp": 0.45}
#: seconds of the budget kept for scoring, plots and saving
RESERVE = 8.0
#: RK4's stability boundary on the negative real axis is 2.785 (and ~2.6 at worst angle)
RK4_BOUNDARY = 2.6
INITIAL_STATE = ("x(t0) = E [y(t0..t_{K-1}); u(t0..t_{K-1})] + e: a linear map of the first "
                 "K normalised samples of the record; for the linear model the least-squares "
                 "fit of its free-run output over those K samples (x0 = O^+ (y - G u - g)), "
                 "for dnn and mlp that encoder trained with the dynamics from the linear "
                 "model's")


class LatentFitError(ValueError):
    """A latent fit refused or failed (message names the model and the cause)."""


def _records(split: dict[str, np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``[(u (T_r, m), y (T_r, p))]`` of a split, padding removed."""
    return [(split["u"][i, :L], split["y"][i, :L])
            for i, L in enumerate(np.asarray(split["lengths"]).tolist())]


def choose_substeps(radius: float, period: float, substeps: int | None, what: str) -> int:
    """Substeps per sample with ``radius * period / substeps <= RK4_LIMIT`` (or the
    given ``substeps`` checked); refused beyond :data:`MAX_SUBSTEPS`."""
    need = max(1, math.ceil(radius * period / RK4_LIMIT))
    if need > MAX_SUBSTEPS:
        raise LatentFitError(
            f"{what}: the fastest mode |lambda| = {radius:.4g} 1/s at a sample period of "
            f"{period:.4g} s needs {need} RK4 substeps per sample (|lambda| h <= "
            f"{RK4_LIMIT}), more than {MAX_SUBSTEPS}: the model is too stiff for this "
            "sampling; try a lower --order")
    if substeps is not None and substeps < need:
        raise LatentFitError(
            f"--substeps {substeps}: the fastest mode of the {what} model, |lambda| = "
            f"{radius:.4g} 1/s, gives |lambda| h = {radius * period / substeps:.3g} per RK4 "
            f"step of {period / substeps:.4g} s, outside RK4's stability region (<= "
            f"{RK4_LIMIT} kept); give --substeps >= {need} or leave it out")
    return substeps if substeps is not None else need


def _windows(model: LatentModel, recs, window: int, stride: int
             ) -> tuple[torch.Tensor, torch.Tensor]:
    us, ys = [], []
    for u, y in recs:
        for s in range(0, len(y) - window + 1, stride):
            us.append(u[s:s + window])
            ys.append(y[s:s + window])
    U = torch.as_tensor(np.stack(us), dtype=torch.float64)
    Y = torch.as_tensor(np.stack(ys), dtype=torch.float64)
    return model.normalise(U, Y)


def free_run(model: LatentModel, u: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Free-run output (T, p) in the data's units of one record from the encoder's
    initial state (its first K samples)."""
    with torch.no_grad():
        out = model(torch.as_tensor(u[None], dtype=torch.float64),
                    torch.as_tensor(y[None, :model.init_samples], dtype=torch.float64))
    return out[0].numpy()


def _val_rms(model: LatentModel, recs) -> float:
    with np.errstate(over="ignore", invalid="ignore"):  # a diverged run scores inf
        err = [((free_run(model, u, y) - y) / model.y_std.numpy()) ** 2 for u, y in recs]
        v = float(np.sqrt(np.concatenate(err).mean()))
    return v if math.isfinite(v) else math.inf


def train_latent(model: LatentModel, train_recs, val_recs, *, seconds: float, lr: float,
                 window: int, stride: int, batch: int, eval_every: int, seed: int,
                 progress: bool = False) -> dict[str, Any]:
    """Simulation-error training (module docstring, step 4) for ``seconds`` of wall time;
    leaves the best-validation weights in ``model``; returns a summary."""
    U, Y = _windows(model, train_recs, window, stride)
    val_recs = list(val_recs) + list(train_recs)  # selection: whole free runs of both
    g = torch.Generator().manual_seed(int(seed))
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    best = _val_rms(model, val_recs)
    start_val = best
    best_state = copy.deepcopy(model.state_dict())
    t0, steps, failures = time.perf_counter(), 0, 0
    last_loss = math.nan
    while (elapsed := time.perf_counter() - t0) < seconds:
        for grp in opt.param_groups:  # cosine decay over the wall-time budget
            grp["lr"] = lr * 0.5 ** failures * 0.5 * (1.0 + math.cos(math.pi * elapsed
                                                                   / seconds))
        idx = torch.randperm(len(U), generator=g)[:batch]
        un, yn = U[idx], Y[idx]
        yhat = model.simulate_normalised(un, model.encode(un, yn))
        loss = (yhat - yn).pow(2).mean()
        if not torch.isfinite(loss):
            failures += 1
            if failures >= 3:
                raise LatentFitError(f"{model.kind}: training diverged (non-finite "
                                     f"simulation-error loss at step {steps}, 3 times after "
                                     "halving the learning rate)")
            model.load_state_dict(best_state)
            continue
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        steps += 1
        last_loss = float(loss.detach())
        if steps % eval_every == 0:
            v = _val_rms(model, val_recs)
            if v < best:
                best, best_state = v, copy.deepcopy(model.state_dict())
            if progress:
                print(f"  {model.kind}: step {steps} loss {last_loss:.4g} val {v:.4g} "
                      f"(best {best:.4g})", flush=True)
    v = _val_rms(model, val_recs)
    if v < best:
        best, best_state = v, copy.deepcopy(model.state_dict())
    model.load_state_dict(best_state)
    return {"steps": steps, "seconds": time.perf_counter() - t0, "last_loss": last_loss,
            "val_rms_normalised_start": start_val, "val_rms_normalised_best": best,
            "lr": lr, "windows": len(U)}


def score(model: LatentModel, recs, columns: list[str]) -> dict[str, Any]:
    """RMS (data's units, pooled over the records' samples) and fit % per output;
    raises :class:`LatentFitError` on a non-finite free run."""
    sims = []
    for r, (u, y) in enumerate(recs):
        s = free_run(model, u, y)
        bad = np.flatnonzero(~np.isfinite(s).all(1))
        if bad.size:
            raise LatentFitError(f"{model.kind}: the free run of record {r} diverged "
                                 f"(non-finite output from sample {int(bad[0])} of {len(y)})")
        sims.append(s)
    y = np.concatenate([r[1] for r in recs])
    s = np.concatenate(sims)
    rms = np.sqrt(((s - y) ** 2).mean(0))
    fit = 100.0 * (1.0 - np.linalg.norm(s - y, axis=0) / np.linalg.norm(y - y.mean(0), axis=0))
    return {"rms": float(np.sqrt(((s - y) ** 2).mean())), "fit_percent": float(fit.mean()),
            "rms_per_output": dict(zip(columns, rms.tolist(), strict=True)),
            "fit_per_output": dict(zip(columns, fit.tolist(), strict=True)), "sims": sims}


def check_trained_step(model: LatentModel, recs) -> float:
    """``|lambda| h`` of the trained model's Jacobian along its validation free runs;
    an error beyond RK4's stability boundary."""
    xs, us = [], []
    for u, y in recs:
        with torch.no_grad():
            un, yn = model.normalise(torch.as_tensor(u[None]), torch.as_tensor(y[None]))
            xs.append(model.states(un, model.encode(un, yn))[0])
            us.append(un[0])
    xs, us = [torch.cat(xs)], [torch.cat(us)]
    X, Uu = xs[0][::4], us[0][::4]
    if not torch.isfinite(X).all():
        raise LatentFitError(f"{model.kind}: the free run of a validation record diverged "
                             "(non-finite state)")
    r = model.jacobian_radius(X, Uu)
    lh = r * model.period / model.substeps
    if lh > RK4_BOUNDARY:
        need = math.ceil(r * model.period / RK4_LIMIT)
        raise LatentFitError(
            f"{model.kind}: after training the fastest local mode |lambda| = {r:.4g} 1/s "
            f"gives |lambda| h = {lh:.3g} per RK4 step, outside RK4's stability region; "
            f"the score would be the integrator's, not the model's: rerun with --substeps "
            f"{need}")
    return lh


def fit_latent(ds, out: str | Path, *, model: str = "all", hidden: int | None = None,
               budget: float | None = None, substeps: int | None = None,
               init_samples: int | None = None, window: int | None = None,
               online: str | None = None, seed: int = 0, force: bool = False,
               progress: bool = False) -> dict[str, Any]:
    """Fit and score the latent models on the loaded input-output dataset ``ds``
    (module docstring); writes ``OUT/<model>/model.pt|json``, ``OUT/metrics.json`` and
    ``OUT/<split>_record<i>.png``; returns the metrics."""
    from torchdnn.io import atomic_write_json, prepare_output_dir
    from torchdnn.training.subspace import SubspaceError, identify_linear
    from torchdnn.validation import integer

    t_start = time.perf_counter()
    d = LATENT_DEFAULTS
    names = ["linear", "dnn", "mlp"] if model == "all" else [model]
    if model not in ("all", "linear", "dnn", "mlp"):
        raise LatentFitError(f"--model: expected dnn, mlp, linear or all, got {model!r}")
    hidden = integer("--hidden", d["hidden"] if hidden is None else hidden, 1)
    K = integer("--init-samples", d["init_samples"] if init_samples is None else init_samples,
                1)
    W = integer("--window", d["window"] if window is None else window, 2)
    if substeps is not None:
        substeps = integer("--substeps", substeps, 1)
    budget = float(d["budget"] if budget is None else budget)
    if not math.isfinite(budget) or budget <= 0:
        raise LatentFitError(f"--budget: expected seconds > 0, got {budget!r}")
    if online not in (None, "observer"):
        raise LatentFitError(f"--online {online}: the on-line laws identify a measured full "
                             f"state; {ds.path} holds input-output records of a latent "
                             f"state (order {ds.manifest['n']}); not available for them "
                             "(--online observer runs the trained model as an observer)")
    man = ds.manifest
    n, p, T = man["n"], man["p"], float(man["sample_period"])
    cols = man["source"]["columns"]["y"]
    units = man["units"]["y"]
    train, val = _records(ds["train"]), _records(ds["val"])
    test = _records(ds["test"]) if man["splits"].get("test") else []
    if not train or not val:
        raise LatentFitError(f"{ds.path}: the {'train' if not train else 'val'} split is "
                             "empty; re-import with training FILEs (and --val)")
    shortest = min(len(y) for _, y in val + test)
    if shortest <= K:
        raise LatentFitError(f"--init-samples {K}: the shortest validation/test record has "
                             f"{shortest} samples; the initial state must come from fewer")
    if K > W:
        raise LatentFitError(f"--init-samples {K} > --window {W}: a training window must "
                             "contain the samples its initial state is estimated from")
    W = min(W, min(len(y) for _, y in train))
    if K > W:
        raise LatentFitError(f"--init-samples {K}: the shortest training record has {W} "
                             "samples")
    out = prepare_output_dir(out, force=force, what="--out")
    us = np.concatenate([u for u, _ in train])
    ys = np.concatenate([y for _, y in train])
    norm = {"u_mean": us.mean(0).tolist(), "u_std": us.std(0).clip(1e-12).tolist(),
            "y_mean": ys.mean(0).tolist(), "y_std": ys.std(0).clip(1e-12).tolist()}
    mu, su = np.asarray(norm["u_mean"]), np.asarray(norm["u_std"])
    my, sy = np.asarray(norm["y_mean"]), np.asarray(norm["y_std"])
    try:
        lin = identify_linear([(u - mu) / su for u, _ in train],
                              [(y - my) / sy for _, y in train], n, T)
    except SubspaceError as exc:
        raise LatentFitError(str(exc)) from None
    radius = float(np.abs(np.linalg.eigvals(lin["A"])).max())
    s = choose_substeps(radius, T, substeps, "linear")
    shares = {k: SHARES[k] for k in ("linear", *[x for x in names if x != "linear"])}
    total = sum(shares.values())
    setup = time.perf_counter() - t_start
    seconds = {k: max(0.5, (budget - setup - RESERVE) * v / total) for k, v in shares.items()}
    cfg: dict[str, Any]
    cfg = {"period": T, "substeps": s, "init_samples": K, "norm": norm, "hidden": hidden,
           "seed": seed}
    common = {"window": W, "stride": d["stride"], "batch": d["batch"],
              "eval_every": d["eval_every"], "seed": seed, "progress": progress}
    linear = LatentModel("linear", n, man["m"], p, **cfg)
    linear.set_linear(lin)
    least_squares_encoder(linear)
    models: dict[str, LatentModel] = {}
    summaries: dict[str, Any] = {}
    for name in shares:
        if name == "linear":
            mdl = linear
        else:
            mdl = LatentModel(name, n, man["m"], p, **cfg)
            mdl.set_linear({k: getattr(linear, k).detach() / (1.0 if k == "C" else T)
                            for k in ("A", "B", "c", "C")})
            with torch.no_grad():
                mdl.E.copy_(linear.E)
                mdl.e.copy_(linear.e)
        summaries[name] = train_latent(mdl, train, val, seconds=seconds[name],
                                       lr=d["lr"][name], **common)
        summaries[name]["rk4_lambda_h"] = check_trained_step(mdl, val)
        models[name] = mdl
    scored_split = "test" if test else "val"
    scored = test or val
    metrics: dict[str, Any] = {"scored_split": scored_split, "scored_records": len(scored)}
    sims: dict[str, list] = {}
    for name in names:
        for split, recs in (("val", val), ("test", test)):
            if not recs:
                continue
            sc = score(models[name], recs, cols)
            if split == scored_split:
                sims[name] = sc["sims"]
                metrics[f"rms_{name}"] = sc["rms"]
                metrics[f"fit_percent_{name}"] = sc["fit_percent"]
                for c, v in sc["rms_per_output"].items():
                    metrics[f"rms_{name}_{c}"] = v
            metrics[f"{split}_rms_{name}"] = sc["rms"]
            metrics[f"{split}_fit_percent_{name}"] = sc["fit_percent"]
        save_latent(models[name], out / name, {"columns": {"y": cols, "u": man["source"][
            "columns"]["u"]}, "units": man["units"], "dataset": str(ds.path),
            "score": {scored_split: metrics[f"rms_{name}"]}})
    for i, (_u, y) in enumerate(scored):
        _plot(out / f"{scored_split}_record{i}.png", T, y, {k: v[i] for k, v in sims.items()},
              cols, units, man["units"]["t"], f"{scored_split} record {i}: free run from "
              f"x(0) of the first {K} samples")
    metrics["initial_state"] = {"method": "encoder", "init_samples": K,
                                "definition": INITIAL_STATE}
    metrics["rms_definition"] = ("sqrt(mean((y - y_sim)^2)) over every sample of the scored "
                                 "records and the outputs, in the output's units")
    metrics["fit_definition"] = "100 (1 - |y - y_sim| / |y - mean y|) per output, mean"
    metrics["units"] = dict(zip(cols, units, strict=True))
    metrics["settings"] = {"model": model, "hidden": hidden, "budget_s": budget,
                           "substeps": s, "integrator": "rk4", "input_interpolation": "zoh",
                           "window": W, "stride": d["stride"], "batch": d["batch"],
                           "init_samples": K, "seed": seed, "order": n,
                           "linear_eigenvalues_1_per_s": [
                               [float(z.real), float(z.imag)]
                               for z in np.linalg.eigvals(lin["A"])],
                           "subspace_adjusted_discrete_eigenvalues": lin["adjusted_eigenvalues"]}
    metrics["training"] = summaries
    if online == "observer":
        from torchdnn.training.latent_observer import online_observer

        obs = models["dnn"] if "dnn" in names else models[names[-1]]
        A = (obs.A.detach().numpy() / T) if obs.kind != "mlp" else lin["A"]
        metrics["online"] = online_observer(obs, A, train, scored, out, T, cols,
                                            man["units"]["t"])
    metrics["seconds"] = time.perf_counter() - t_start
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def _plot(path: Path, T: float, y: np.ndarray, sims: dict[str, np.ndarray], cols, units,
          t_unit: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchdnn.io import atomic_save_figure

    t = np.arange(len(y)) * T
    fig, axes = plt.subplots(len(cols), 1, figsize=(9, 2.8 * len(cols)), squeeze=False)
    for j, (ax, c) in enumerate(zip(axes[:, 0], cols, strict=True)):
        ax.plot(t, y[:, j], "k", lw=1.0, label="measured")
        for name, s in sims.items():
            rms = float(np.sqrt(((s[:, j] - y[:, j]) ** 2).mean()))
            ax.plot(t, s[:, j], lw=1.0, label=f"{name} (RMS {rms:.3g} {units[j]})")
        ax.set_ylabel(c)
        ax.legend(fontsize=8, loc="best")
    axes[-1, 0].set_xlabel(f"time [{t_unit}]")
    axes[0, 0].set_title(title)
    atomic_save_figure(path, fig)
    plt.close(fig)


def summary_lines(out, met: dict[str, Any]) -> list[str]:
    """What ``torchdnn fit`` prints for a latent fit."""
    sp, units = met["scored_split"], met["units"]
    unit = ", ".join(f"{c}: {u}" for c, u in units.items())
    lines = [f"wrote {out} ({met['seconds']:.0f} s); free run over {met['scored_records']} "
             f"{sp} record(s) from x(0) estimated from the first "
             f"{met['initial_state']['init_samples']} samples; RMS in the output's units "
             f"({unit}):"]
    for name in ("linear", "dnn", "mlp"):
        if f"rms_{name}" in met:
            lines.append(f"  {name:<7} RMS {met[f'rms_{name}']:.4g}   fit "
                         f"{met[f'fit_percent_{name}']:6.1f} %")
    lines.append(f"RK4 with {met['settings']['substeps']} substep(s) per sample, zero-order-"
                 "hold input")
    if "online" in met:
        on = met["online"]
        tc = on["t_converged"]
        lines.append(f"{on['model']} observer from x_hat(0) = 0 on the first {sp} record: "
                     f"output error {on['initial_output_error']:.4g} at t = 0, "
                     + (f"within {on['tolerance']:.3g} (2 x free-run RMS) from t = {tc:.4g} s; "
                        if tc is not None else "never within 2 x the free-run RMS; ")
                     + "RMS per tenth of the record:")
        lines.append("  " + " ".join(f"{r['rms']:.3g}" for r in on["rms_over_time"]))
    return lines
