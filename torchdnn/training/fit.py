"""``torchdnn fit DATA_DIR --out DIR``: identify models from an imported dataset.

:func:`fit_dataset` builds a training config for the dataset (``torchdnn dataset
import`` or ``torchdnn generate`` output) and runs the library's Lightning pipeline
(:func:`~torchdnn.training.trainer.train_from_config`, then
:func:`~torchdnn.training.config.evaluate_from_config` on the test runs). Writes::

    OUT/dnn/, OUT/mlp/     model.pt, model.json, checkpoints/ (per trained model)
    OUT/tb/                TensorBoard (training curves; eval/ the test scores)
    OUT/eval_report.json   the full test-split report (per-output fit and NRMSE)
    OUT/metrics.json       fit_percent_<model> (mean over outputs), seconds, settings
    OUT/test_run<i>.png    predicted vs measured on each test run (up to 4)
    OUT/online.json/.png   with ``online``: on-line identification RMS over time

Models (``model``): ``dnn`` the two-layer DNN ``x_hat' = A x_hat + W1 sigma(V1 x_hat) + B u``
(book 6.36 without observer terms, hidden width ``hidden``), ``mlp`` the MLP neural ODE,
``linear`` least squares, ``all``. Choices (ours, not the book's): the DNN's input
matrix ``B`` is not learnt by gradient training (a known matrix in the identifier), and
the pipeline's ``A = -2 I``, ``W1 = 0`` start reached only 27.5 % on the two-tank
fixture (40 epochs, lr 0.01), so for a full-state dataset :func:`structured_init` takes
``A``, ``B`` from the continuous-time equivalent (matrix logarithm of the zero-order-hold
map) of the least-squares linear model of the training runs and ``W1`` from a ridge
regression of the remaining derivative on the features; training (Adam, lr 1e-3: the
initial ``W1`` is small, lr 0.01 destroys it in one epoch) then refines a model that
starts at least as good as the linear one. With a partial measurement (p < n) the state
coordinates are the encoder's: ``A = -2 I``, ``B = I`` (n, m), random ``V1``, ``W1 = 0``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

MODELS = ("dnn", "mlp", "linear")
#: default budget (measured on the two-tank fixture of tests/own_data_fixture.py, see
#: README "Your own data")
DEFAULTS: dict[str, Any] = {"hidden": 64, "epochs": 20, "lr": 1e-3, "A": -2.0, "V_scale": 0.4,
                            "mlp_hidden": 32, "mlp_lr": 0.01, "stride": 10,
                            "batch_size": 32}
ONLINE = {"riccati": {"K1": 20.0}, "sliding": {"P": 5.0, "tau": 0.01}}
#: on-line law name -> the factory's law type
ONLINE_TYPES = {"riccati": "riccati", "sliding": "sliding_mode"}


def continuous_linear_model(Ad: np.ndarray, Bd: np.ndarray, c: np.ndarray, period: float
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(A, B, c)`` of ``x' = A x + B u + c`` whose zero-order-hold discretisation is
    ``x_{k+1} = Ad x_k + Bd u_k + c_d``: blocks of ``logm([[Ad, Bd, c_d], [0, I, 0],
    [0, 0, 1]]) / T``; ``None`` where that logarithm is not real (e.g. an eigenvalue of
    ``Ad`` <= 0)."""
    from scipy.linalg import logm

    n, m = Bd.shape
    M = np.eye(n + m + 1)
    M[:n, :n], M[:n, n:n + m], M[:n, -1] = Ad, Bd, c
    L = logm(M) / period
    if not np.all(np.isfinite(L)) or np.abs(np.imag(L)).max() > 1e-8 * max(1.0, np.abs(L).max()):
        return None
    L = np.real(L)
    return L[:n, :n], L[:n, n:n + m], L[:n, -1]


def structured_init(ds, hidden: int, seed: int, sigma: dict, *, v_scale: float = 1.0,
                    ridge: float = 1e-3) -> dict[str, Any]:
    """Model keys ``A``, ``input_matrix``, ``kwargs: {V1, W1}`` of the DNN
    ``x' = A x + W1 sigma(V1 x) + B u`` for a full-state dataset (ours, module docstring):
    ``A, B`` from the continuous-time equivalent of the least-squares linear model of the
    training runs (``A = -2 I`` if that is not Hurwitz or not real); ``V1 = N(0, 1) /
    sqrt(n) / s_x * v_scale`` (k, n) seeded; ``W1`` by ridge regression of the residual
    ``x' - A x - B u`` (``x'`` by central differences of the samples) on ``sigma(V1 x)``
    over all training samples, so that training starts from the linear model plus a
    least-squares nonlinear correction (the constant term included)."""
    from torchdnn.identifiers.activations import make_activation
    from torchdnn.training.baselines import LinearStateSpace

    tr = ds["train"]
    y = np.asarray(tr["y"], dtype=np.float64)
    u = np.asarray(tr["u"], dtype=np.float64)
    n, m, T = y.shape[-1], u.shape[-1], ds.sample_period
    lin = LinearStateSpace.fit(torch.as_tensor(y), torch.as_tensor(u))
    cont = continuous_linear_model(lin.A.numpy(), lin.B.numpy(), lin.c.numpy(), T)
    A, B = (cont[0], cont[1]) if cont is not None else (None, lin.B.numpy() / T)
    if A is None or np.linalg.eigvals(A).real.max() >= -1e-6:
        A = -2.0 * np.eye(n)
    g = torch.Generator().manual_seed(int(seed))
    s_x = y.reshape(-1, n).std(0).clip(1e-8)
    V1 = torch.randn(hidden, n, generator=g, dtype=torch.float64).numpy() * (
        v_scale / math.sqrt(n)) / s_x
    act = make_activation(sigma)
    phi = act(torch.as_tensor(y.reshape(-1, n) @ V1.T)).numpy()  # (K, k)
    dy = np.gradient(y, T, axis=1).reshape(-1, n)
    res = dy - y.reshape(-1, n) @ A.T - (u.reshape(-1, m) @ B.T if m else 0.0)
    G = phi.T @ phi
    W1 = np.linalg.solve(G + ridge * np.trace(G) / hidden * np.eye(hidden), phi.T @ res).T
    return {"A": A.tolist(), "input_matrix": B.tolist() if m else None,
            "kwargs": {"V1": V1.tolist(), "W1": W1.tolist()}}


def fit_config(ds, out: Path, *, hidden: int, epochs: int, seed: int = 0) -> dict[str, Any]:
    """The training config of the DNN (``name: dnn``) for dataset ``ds``; the MLP's
    comes from it through :func:`~torchdnn.training.settings.mlp_config`."""
    man = ds.manifest
    n, m, p = man["n"], man["m"], man["p"]
    C = man.get("C")
    if C is None and p < n:
        raise ValueError(f"{ds.path}: p = {p} < n = {n} outputs but no C in the manifest "
                         "(import with --outputs)")
    sigma = {"name": "sigmoid", "a": 4.0, "b": 1.0, "c": 2.0}
    model = {"kind": "multilayer", "k": hidden, "A": DEFAULTS["A"],
             "input_mode": "direct" if m else "none", "sigma": sigma}
    if p == n:
        model |= structured_init(ds, hidden, seed, sigma, v_scale=DEFAULTS["V_scale"])
    window = int((man.get("source") or {}).get("window", 20))
    return {
        "dataset": {"recipe": None, "dir": str(ds.path)},
        "model": model,
        "observe": {"C": C, "samples": min(5, window)},
        "windows": {"length": window, "stride": DEFAULTS["stride"],
                    "batch_size": DEFAULTS["batch_size"]},
        "train": {"lr": DEFAULTS["lr"], "max_epochs": epochs, "patience": 0,
                  "scheduler": "cosine", "seed": seed, "figure_every": 0},
        "eval": {"baselines": [], "mlp": {"lr": DEFAULTS["mlp_lr"], "max_epochs": epochs,
                                          "patience": 0, "hidden": DEFAULTS["mlp_hidden"]}},
        "name": "dnn", "out": str(out)}


def _check_fit_size(ds, hidden: int, names: list[str]) -> None:
    """Refuse (before allocating) a DNN width whose structured start (features ``phi``
    (K, k) twice and four (k, k) matrices of the ridge solve, :func:`structured_init`,
    K training samples) cannot fit in memory."""
    from torchdnn.limits import check_allocation

    if "dnn" not in names:
        return
    y = ds["train"]["y"]
    K = int(np.prod(y.shape[:-1]))
    check_allocation(f"--hidden {hidden}", 8 * (2 * K * hidden + 4 * hidden ** 2),
                     hint=f"{K} training samples x {hidden} hidden units; lower --hidden")


def fit_dataset(data_dir: str | Path, out: str | Path, *, model: str = "all",
                hidden: int | None = None, epochs: int | None = None,
                online: str | None = None, seed: int = 0, force: bool = False,
                progress: bool = False, **io_options: Any) -> dict[str, Any]:
    """Train and score the ``model`` identifiers on ``data_dir``; returns the metrics
    (also in ``OUT/metrics.json``). The output folder is checked before any training.
    A dataset of input-output records (``dataset import --order``) goes to
    :func:`torchdnn.training.latent_fit.fit_latent`, which alone takes ``io_options``
    (``budget``, ``substeps``, ``init_samples``, ``window``).
    Runs with one intra-op thread (batches of a few thousand numbers: torch's thread pool
    only adds overhead, and on a loaded machine it stalls: 8 min instead of 1 at load 8
    on 2 cores), restored afterwards."""
    from torchdnn.threads import policy_threads

    with policy_threads():
        return _fit(data_dir, out, model=model, hidden=hidden, epochs=epochs, online=online,
                    seed=seed, force=force, progress=progress, **io_options)


def _fit(data_dir, out, *, model, hidden, epochs, online, seed, force, progress,
         **io_options) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    from torchdnn.data.generate import load_dataset
    from torchdnn.io import atomic_save_figure, atomic_write_json, inside, prepare_output_dir
    from torchdnn.training.baselines import LinearStateSpace
    from torchdnn.training.config import evaluate_from_config
    from torchdnn.training.evaluate import prediction_figure
    from torchdnn.training.settings import mlp_config
    from torchdnn.training.trainer import train_from_config
    from torchdnn.validation import integer

    t_start = time.perf_counter()
    hidden_given, epochs_given = hidden, epochs
    names = list(MODELS) if model == "all" else [model]
    if model != "all" and model not in MODELS:
        raise ValueError(f"--model: expected dnn, mlp, linear or all, got {model!r}")
    hidden = integer("--hidden", DEFAULTS["hidden"] if hidden is None else hidden, 1)
    epochs = integer("--epochs", DEFAULTS["epochs"] if epochs is None else epochs, 1)
    ds = load_dataset(data_dir)
    if ds.manifest.get("latent"):
        from torchdnn.training.latent_fit import fit_latent

        if epochs_given is not None:
            raise ValueError("--epochs: input-output datasets train for a wall-time budget; "
                             "give --budget SECONDS")
        return fit_latent(ds, out, model=model, hidden=hidden_given, online=online,
                          seed=seed, force=force, progress=progress, **io_options)
    if online not in (None, *ONLINE):
        raise ValueError(f"--online: expected riccati or sliding, got {online!r}"
                         + ("; the observer runs on input-output datasets (`dataset import "
                            "--order`)" if online == "observer" else ""))
    given = sorted(k for k, v in io_options.items() if v is not None)
    if given:
        raise ValueError(f"--{given[0].replace('_', '-')}: only for input-output datasets "
                         f"(`dataset import --order`); {data_dir} holds measured states")
    empty = [k for k in ("train", "val", "test") if not ds.manifest["splits"].get(k)]
    if empty:
        raise ValueError(f"{data_dir}: the {empty[0]} split is empty; fit needs train, val "
                         "and test runs (re-import with another --split)")
    if online and ds.manifest["p"] < ds.manifest["n"]:
        raise ValueError(f"--online: the on-line laws need the full state; {data_dir} "
                         f"measures p = {ds.manifest['p']} of n = {ds.manifest['n']}")
    _check_fit_size(ds, hidden, names)
    if inside(data_dir, out):
        raise ValueError(f"--out {str(out)!r}: is or holds DATA_DIR {str(data_dir)!r}; fit "
                         "would write over its dataset, choose another --out")
    out = prepare_output_dir(out, force=force, what="--out")
    cfg = fit_config(ds, out, hidden=hidden, epochs=epochs, seed=seed)
    models: dict[str, nn.Module] = {}
    summaries: dict[str, Any] = {}
    for name in names:
        if name == "linear":
            continue
        c = cfg if name == "dnn" else mlp_config(cfg)
        res = train_from_config(c, out=out, progress=progress, dataset=ds, force=force)
        models[name] = res["model"]
        summaries[name] = res["summary"]
    if "linear" in names:
        cfg["eval"]["baselines"] = ["linear"]
    if not models:  # linear only: score it as the "main" model
        tr = ds["train"]
        models["linear"] = LinearStateSpace.fit(torch.as_tensor(tr["y"]),
                                                torch.as_tensor(tr["u"]))
        cfg["eval"]["baselines"] = []
    cfg["name"] = next(iter(models))
    ev = evaluate_from_config(cfg, out=out, progress=progress, models=models, dataset=ds,
                              report_dir=out, weights="best validation weights of this fit")
    rep = ev["report"]["models"]
    test = ev["dataset"]["test"]
    y = torch.as_tensor(test["y"])
    for i in range(min(4, y.shape[0])):
        fig = prediction_figure(test["t"], y, ev["predictions"], sample=i, report=rep,
                                title="test run {sample}: predicted (free run) vs measured")
        atomic_save_figure(out / f"test_run{i}.png", fig)
        matplotlib.pyplot.close(fig)
    metrics: dict[str, Any] = {f"fit_percent_{k}": float(v["fit_mean"]) for k, v in rep.items()}
    metrics |= {f"diverged_{k}": int(v["diverged"]) for k, v in rep.items()}
    metrics |= {f"parameters_{k}": int(v["parameters"]) for k, v in rep.items()}
    metrics["fit_definition"] = ev["report"]["definition"]
    metrics["test_runs"] = int(y.shape[0])
    metrics["settings"] = {"model": model, "hidden": hidden, "epochs": epochs, "seed": seed,
                           "input_matrix": cfg["model"].get("input_matrix"),
                           "observe_C": cfg["observe"]["C"]}
    metrics["training"] = summaries
    if online == "riccati":  # the gain chosen from the training runs
        from torchdnn.training.online_gains import online_riccati

        metrics["online"] = online_riccati(ds, out, cfg)
    elif online:
        metrics["online"] = online_identification(ds, online, out, cfg)
    metrics["seconds"] = time.perf_counter() - t_start
    atomic_write_json(out / "metrics.json", metrics)
    return metrics


def online_identification(ds, law: str, out: Path, cfg: dict[str, Any], *,
                          bins: int = 10, split: str = "test", gains: dict | None = None,
                          write: bool = True) -> dict[str, Any]:
    """The on-line law ``law`` (``riccati``: book ch. 2 gradient law, ``sliding``: book
    ch. 3 sliding-mode learning) identifying the recorded runs of ``split`` (one batch,
    :class:`~torchdnn.sim.playback.Playback` as the plant), single-layer DNN
    ``x_hat' = A x_hat + W1 sigma(x_hat) + B u`` from ``W1 = 0``, ``x_hat(0) = x(0)``,
    ``A = -2 I`` (the least-squares ``A`` of a slow plant leaves the Riccati equation
    6.25 of the law without a solution at ``R = Q = I``), ``B`` as for training;
    rk4 at a tenth of the sampling period (and <= the sliding law's tau). Returns the
    RMS of ``x_hat - x`` (pooled over runs and states) in ``bins`` equal time bins;
    writes ``OUT/online.json`` and ``OUT/online.png`` (with ``write``). ``gains``
    replaces :data:`ONLINE`'s (``--online riccati`` chooses ``K1`` from the data:
    :mod:`torchdnn.training.online_gains`)."""
    from torchdnn.factory import build_law
    from torchdnn.identifiers.dnn import DNNIdentifier
    from torchdnn.io import atomic_save_figure, atomic_write_json
    from torchdnn.plotting import plot_signals
    from torchdnn.sim import ClosedLoop, simulate
    from torchdnn.sim.playback import Playback

    sp = ds[split]
    n, m = ds.manifest["n"], ds.manifest["m"]
    x = torch.as_tensor(sp["y"], dtype=torch.float64)
    u = torch.as_tensor(sp["u"], dtype=torch.float64)
    t = torch.as_tensor(sp["t"], dtype=torch.float64)
    dnn = DNNIdentifier(n, m, A=DEFAULTS["A"], input_mode="direct" if m else "none",
                        input_matrix=cfg["model"].get("input_matrix"), dtype=torch.float64)
    gains = ONLINE[law] if gains is None else gains
    rule = build_law({"type": ONLINE_TYPES[law], **gains}, dnn)
    loop = ClosedLoop({"plant": Playback(t, x, u), "dnn": dnn, "law": rule},
                      rule.wiring(u="plant.u" if m else None))
    period = ds.sample_period
    dt = period / 10 if law == "riccati" else min(period / 10, gains["tau"])
    steps = max(1, round(period / dt))
    tr = simulate(loop, (0.0, float(t[-1])), period / steps, batch=x.shape[0], method="rk4",
                  record_every=steps, overrides={"dnn.x_hat": x[:, 0]}, on_divergence="return")
    err = (tr["dnn.x_hat"] - tr["plant.x"]).pow(2).mean((1, 2))  # (T,)
    edges = np.linspace(0.0, float(tr.t[-1]), bins + 1)
    rows = []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        sel = (tr.t >= a) & (tr.t <= b)
        rows.append({"t_from": float(a), "t_to": float(b),
                     "rms": float(err[sel].mean().sqrt()) if bool(sel.any()) else math.nan})
    res = {"law": law, "gains": gains, "dt": period / steps, "split": split,
           "runs": int(x.shape[0]), "status": tr.status,
           "rms_over_time": rows, "rms_last_bin": rows[-1]["rms"],
           "rms_all": float(err.mean().sqrt()),
           "definition": "RMS of x_hat - x over the runs and states of each time bin"}
    if not write:
        return res
    atomic_write_json(out / "online.json", res)
    fig = plot_signals(tr.t, {f"{law} law": err.sqrt().clamp_min(1e-12)}, ylabel="RMS x_hat - x",
                       logy=True, title=f"on-line identification on the recorded {split} runs")
    atomic_save_figure(out / "online.png", fig)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return res


def load_model(path: str | Path, *, model: str = "dnn", series_parallel: bool = False
               ) -> nn.Module:
    """The trained identifier of a ``torchdnn fit`` (or ``torchdnn train``) output as an
    ``nn.Module`` (float64, eval mode): ``path`` is the fit folder (``model`` picks
    ``OUT/<model>``) or a model folder. ``series_parallel``: the twin whose features
    read the measured state (same weights), as direct linearisation (book 6.9) uses it.

    The fit that ``torchdnn fit`` reports is the free run of ``model(x, u)`` with
    torchdiffeq's ``rk4`` (Kutta's 3/8 rule) at ``substeps`` steps per sample period and
    the input interpolated linearly between samples (:func:`~torchdnn.training.module.
    interp_linear`); ``odeint(torchdnn.odefunc(model, u, t), x0, t, method="rk4",
    options={"step_size": period / substeps})`` reproduces it (``u`` (K, B, m) at the
    sample times ``t``; linear is odefunc's default)."""
    from torchdnn.training.models import build_model, load_trained

    path = Path(path)
    mdir = path / model if (path / model / "model.json").exists() else path
    if not (mdir / "model.json").exists():
        raise ValueError(f"{path}: no trained model (expected {path / model}/model.json from "
                         "`torchdnn fit`, or a `torchdnn train` model folder)")
    if '"latent": true' in (mdir / "model.json").read_text():
        from torchdnn.training.latent import load_latent

        return load_latent(mdir)  # model(u, y_init): the fit's free run and score
    loaded, meta = load_trained(mdir)
    if series_parallel:
        twin = build_model(meta["model"], meta["n"], meta["m"], series_parallel=True)
        twin.load_state_dict(loaded.state_dict())
        loaded = twin.double()
    return loaded.eval()
