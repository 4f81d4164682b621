"""Gradient (off-line) training of identifiers with torchdiffeq
(``docs/theory/identification.md``, gradient training).

For every window (multiple-shooting segment) of ``L + 1`` samples, integrate
``x_hat' = f_theta(x_hat, u(t)[, x(t)])`` from the measured ``x_hat(0) = y(0)`` over the
window's sample times with :func:`torchdiffeq.odeint` (direct backprop) or
:func:`torchdiffeq.odeint_adjoint`, ``u(t)`` (and, series-parallel, ``x(t)``) linearly
interpolated between the samples, and minimise

``loss = mean_{b, k>=1, j} rho((x_hat_j(t_k) - y_j(t_k)) / s_j)``

with ``rho`` = square (``"mse"``), absolute value (``"l1"``) or Huber (``"huber"``) and
``s_j`` the training-split standard deviation of output j (scale-free loss). Choices: with
the full state measured (``y = x``, p = n) the segment initial states are the measured
samples (no free shooting variables, so no continuity penalty is needed). With a partial
measurement ``y = C x`` (p < n) the model is wrapped in :class:`ObservedIdentifier`: a
linear encoder estimates each window's initial state from its first ``h`` samples of
``y`` and ``u`` and the loss compares ``C x_hat`` with ``y``.

``f_theta`` is ``model.vector_field(x_hat, u, x)`` (the identifier protocol, e.g.
:class:`~torchdnn.identifiers.dnn.DNNIdentifier`) or ``model(x_hat, u)``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn

MODES = ("free-run", "series-parallel")
LOSSES: dict[str, Callable[[Tensor], Tensor]] = {
    "mse": lambda e: e.pow(2).mean(),
    "l1": lambda e: e.abs().mean(),
    "huber": lambda e: F.huber_loss(e, torch.zeros_like(e), delta=1.0),
}


def interp_linear(values: Tensor, period: float, s: Tensor) -> Tensor:
    """Linear interpolation of samples ``values`` (B, K, c) taken every ``period`` s from
    ``s = 0``, at relative time ``s`` (0-d); held constant outside ``[0, (K-1) period]``."""
    K = values.shape[1]
    if K == 1:
        return values[:, 0]
    pos = min(max(float(s.detach()) / period, 0.0), K - 1.0)  # time is not differentiated
    i = min(int(pos), K - 2)
    v0 = values[:, i]
    return v0 + (pos - i) * (values[:, i + 1] - v0)


def model_field(model: Any, x_hat: Tensor, u: Tensor | None, x: Tensor | None) -> Tensor:
    """``x_hat'`` of an identifier: ``vector_field(x_hat, u, x)`` or ``model(x_hat, u)``."""
    if hasattr(model, "vector_field"):
        return model.vector_field(x_hat, u, x) if x is not None else \
            model.vector_field(x_hat, u)
    return model(x_hat, u)


class WindowODE(nn.Module):
    """The ODE right-hand side over one batch of windows (``torchdiffeq`` ``func``)."""

    def __init__(self, model: nn.Module, period: float, series_parallel: bool = False):
        super().__init__()
        self.model, self.period, self.series_parallel = model, float(period), series_parallel
        self.u: Tensor | None = None
        self.y: Tensor | None = None
        self.nfe = 0

    def set_window(self, u: Tensor, y: Tensor | None = None) -> None:
        self.u, self.y = u, y

    def forward(self, s: Tensor, x_hat: Tensor) -> Tensor:
        self.nfe += 1
        assert self.u is not None  # set_window first
        u = interp_linear(self.u, self.period, s)
        x = interp_linear(self.y, self.period, s) if self.series_parallel else None  # type: ignore[arg-type]  # y
        return model_field(self.model, x_hat, u, x)


def integrate(model: nn.Module, y0: Tensor, u: Tensor, period: float, *,
              y: Tensor | None = None, series_parallel: bool = False, method: str = "rk4",
              substeps: int = 1, adjoint: bool = False, rtol: float = 1e-6,
              atol: float = 1e-8) -> Tensor:
    """Predicted states (B, K, n) at the K sample times of ``u`` (B, K, m) from ``y0``
    (B, n); ``y`` (B, K, n) is the measured state series-parallel identifiers read."""
    if series_parallel and y is None:
        raise ValueError("y: series-parallel integration needs the measured states")
    if method == "rk4" and not adjoint:
        return rk4_windows(model, y0, u, period, y=y, series_parallel=series_parallel,
                           substeps=substeps)
    import torchdiffeq

    func = WindowODE(model, period, series_parallel)
    func.set_window(u, y)
    K = u.shape[1]
    s = torch.arange(K, dtype=y0.dtype, device=y0.device) * period
    opts = {"step_size": period / substeps} if method in ("rk4", "euler", "midpoint",
                                                          "explicit_adams", "implicit_adams") \
        else None
    solver = torchdiffeq.odeint_adjoint if adjoint else torchdiffeq.odeint
    kw = {"adjoint_params": tuple(model.parameters())} if adjoint else {}
    out = solver(func, y0, s, method=method, options=opts, rtol=rtol, atol=atol, **kw)
    return out.transpose(0, 1)


def rk4_windows(model: nn.Module, y0: Tensor, u: Tensor, period: float, *,
                y: Tensor | None = None, series_parallel: bool = False,
                substeps: int = 1) -> Tensor:
    """:func:`integrate`'s ``method="rk4"`` without torchdiffeq's per-step bookkeeping:
    the same fixed grid (``substeps`` steps of ``h = period / substeps`` per sample) and
    the same step, torchdiffeq's ``rk4`` being Kutta's 3/8 rule (``rk4_alt_step_func``):
    ``k1 = f(t, x)``, ``k2 = f(t + h/3, x + h k1/3)``, ``k3 = f(t + 2h/3, x + h (k2 -
    k1/3))``, ``k4 = f(t + h, x + h (k1 - k2 + k3))``, ``x+ = x + h (k1 + 3 (k2 + k3) +
    k4) / 8``, with ``u`` (and, series-parallel, ``y``) linearly interpolated within the
    sample interval. Equal to the torchdiffeq path to round-off (tests/training/test_training.py);
    ~15 % less time per training step. The interpolated inputs of every stage are formed
    before the loop, for all intervals at once (the same elementwise operations, so the
    same values). Returns (B, K, n)."""
    K = u.shape[1]
    h = period / substeps
    fractions = {(j + c) / substeps for j in range(substeps) for c in (0, 1 / 3, 2 / 3, 1)}

    def between(v: Tensor) -> dict[float, Tensor]:  # a -> v at t_i + a period, (B, K-1, .)
        v0, dv = v[:, :-1], v[:, 1:] - v[:, :-1]
        return {a: v0 + a * dv for a in fractions}

    u_at = between(u)
    y_at = between(y) if series_parallel else None  # type: ignore[arg-type]  # y given
    x, out = y0, [y0]
    for i in range(K - 1):
        def field(a: float, xs: Tensor, i: int = i) -> Tensor:  # inputs at t_i + a period
            z = y_at[a][:, i] if series_parallel else None  # type: ignore[index]  # y_at too
            return model_field(model, xs, u_at[a][:, i], z)

        for j in range(substeps):
            k1 = field(j / substeps, x)
            k2 = field((j + 1 / 3) / substeps, x + h * k1 * (1 / 3))
            k3 = field((j + 2 / 3) / substeps, x + h * (k2 - k1 * (1 / 3)))
            k4 = field((j + 1) / substeps, x + h * (k1 - k2 + k3))
            x = x + (k1 + 3 * (k2 + k3) + k4) * h * 0.125
        out.append(x)
    return torch.stack(out, 1)


def traceable(model: nn.Module) -> bool:
    """Whether :func:`rk4_windows` over ``model`` may be recorded by ``torch.jit.trace``:
    the library identifiers whose vector fields branch on their configuration and on
    shapes only, never on values (exact classes: a subclass may override that), also
    inside :class:`ObservedIdentifier`."""
    from torchdnn.identifiers.dnn import DNNIdentifier
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.training.baselines import MLPODE

    if type(model) is ObservedIdentifier:
        model = model.model
    return type(model) in (DNNIdentifier, MultilayerDNN, MLPODE)


class WindowRK4(nn.Module):
    """:func:`rk4_windows` over ``model`` as a module ``(y0, u[, y]) -> (B, K, n)``, the
    form :class:`TracedWindows` hands to ``torch.jit.trace`` (the model's parameters stay
    its parameters, so gradients reach them)."""

    def __init__(self, model: nn.Module, period: float, series_parallel: bool, substeps: int):
        super().__init__()
        self.model, self.period = model, float(period)
        self.series_parallel, self.substeps = series_parallel, substeps

    def forward(self, y0: Tensor, u: Tensor, y: Tensor | None = None) -> Tensor:
        return rk4_windows(self.model, y0, u, self.period, y=y,
                           series_parallel=self.series_parallel, substeps=self.substeps)


class TracedWindows:
    """The training forward's fixed-step rk4 over windows, traced (``torch.jit.trace``) once per
    window length, dtype and device (a plain object, not a module: no state_dict entries,
    dropped when pickled). The trace runs the same operations as :func:`rk4_windows`
    without the Python interpreter between them, unoptimised, so that autograd records
    the same graph: values and gradients bit for bit the eager ones
    (tests/training/test_training.py), a training step ~20 % less CPU (README "Where the main
    job's time went")."""

    def __init__(self, model: nn.Module, period: float, series_parallel: bool, substeps: int):
        self.window = WindowRK4(model, period, series_parallel, substeps)
        self.cache: dict[tuple, Callable[..., Tensor]] = {}

    def __call__(self, y0: Tensor, u: Tensor, y: Tensor | None = None) -> Tensor:
        params = tuple(p.data_ptr() for p in self.window.parameters())
        key = (u.shape[1], u.dtype, u.device, params)
        traced = self.cache.get(key)
        if traced is None:
            import warnings

            from torchdnn.sim.tracing import TRACE_DEPRECATION, Unoptimised

            args = (y0, u) if not self.window.series_parallel else (y0, u, y)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                warnings.filterwarnings("ignore", TRACE_DEPRECATION, DeprecationWarning)
                # unoptimised execution: optimising the unrolled graph (TorchScript's
                # autodiff) took ~20 s of CPU before the first step; eager autograd
                # records each op instead
                traced = Unoptimised(torch.jit.trace(self.window, args, check_trace=False))
            self.cache = {key: traced}  # one live trace: the training windows' length
        return traced(y0, u) if not self.window.series_parallel else traced(y0, u, y)  # type: ignore[arg-type]  # y


class ObservedIdentifier(nn.Module):
    """A state model seen through ``y = C x`` (p < n): initial state from an encoder.

    ``x_hat(0) = E [(y_0..y_{h-1} - mu_y) / s_y, (u_0..u_{h-1} - mu_u) / s_u] + e``, a
    linear map (``encoder``, trained with the model) of the first ``h = samples``
    normalised samples of the window; ``x_hat' = f(x_hat, u)`` (the wrapped ``model``);
    output ``y_hat = C x_hat`` with the known ``C`` (p, n). The encoder starts at
    ``x_hat(0) = C^+ y_0`` (unmeasured directions zero). Choice (partial
    observation, not in the book's gradient setting): a linear encoder over a short
    window is the discrete analogue of an observer's finite-time state reconstruction
    (for ``y = x1`` of a second-order plant it can learn ``x2 ~ (y_1 - y_0) / T``).
    """

    C: Tensor
    y_mean: Tensor
    y_std: Tensor
    u_mean: Tensor
    u_std: Tensor

    def __init__(self, model: nn.Module, C, samples: int = 5, norm=None):
        super().__init__()
        C = torch.as_tensor(C, dtype=torch.float64)
        n = int(getattr(model, "n", C.shape[-1]))
        if C.dim() != 2 or C.shape[1] != n or C.shape[0] < 1:
            raise ValueError(f"observe.C: expected shape (p, {n}), got {tuple(C.shape)}")
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
            raise ValueError(f"observe.samples: expected an int >= 1, got {samples!r}")
        p, m = C.shape[0], int(getattr(model, "m", 0))
        self.model, self.samples, self.n, self.m, self.p = model, samples, n, m, p
        self.series_parallel = False
        self.register_buffer("C", C)
        f64 = torch.float64
        for k, size, fill in (("y_mean", p, 0.0), ("y_std", p, 1.0), ("u_mean", m, 0.0),
                              ("u_std", m, 1.0)):
            v = getattr(norm, k, None) if norm is not None else None
            self.register_buffer(k, torch.full((size,), fill, dtype=f64) if v is None
                                 else torch.as_tensor(v, dtype=f64).clone())
        self.encoder = nn.Linear(samples * (p + m), n, dtype=f64)
        with torch.no_grad():
            pinv = torch.linalg.pinv(C)  # (n, p)
            self.encoder.weight.zero_()
            self.encoder.weight[:, :p] = pinv * self.y_std
            self.encoder.bias.copy_(pinv @ self.y_mean)

    def encode(self, y: Tensor, u: Tensor) -> Tensor:
        """Initial state (B, n) from ``y`` (B, K, p) and ``u`` (B, K, m), K >= samples."""
        h = self.samples
        if y.shape[1] < h:
            raise ValueError(f"observe.samples: the encoder reads {h} samples, the window "
                             f"has {y.shape[1]}")
        dt = y.dtype
        parts = [((y[:, :h] - self.y_mean.to(dt)) / self.y_std.to(dt)).flatten(1)]
        if self.m:
            parts.append(((u[:, :h] - self.u_mean.to(dt)) / self.u_std.to(dt)).flatten(1))
        return self.encoder(torch.cat(parts, -1))

    def observe(self, x_hat: Tensor) -> Tensor:
        """``y_hat = C x_hat`` (..., p)."""
        return x_hat @ self.C.to(x_hat.dtype).T

    def vector_field(self, x_hat: Tensor, u: Tensor | None = None,
                     x: Tensor | None = None) -> Tensor:
        return model_field(self.model, x_hat, u, None)

    def forward(self, x_hat: Tensor, u: Tensor) -> Tensor:
        return self.vector_field(x_hat, u)


def predict_outputs(model: nn.Module, y: Tensor, u: Tensor, period: float, *,
                    series_parallel: bool = False, windows: TracedWindows | None = None,
                    **kw) -> Tensor:
    """Free-run (or series-parallel, ``kw``) prediction of the measured outputs over
    windows ``y`` (B, K, p), ``u`` (B, K, m): from ``y(0)`` (full state) or the encoder's
    estimate (:class:`ObservedIdentifier`), read through ``C``; ``windows``: the traced
    rk4 of ``model`` instead of :func:`integrate` (``kw`` then unused)."""
    if isinstance(model, ObservedIdentifier):
        y0 = model.encode(y, u)
        return model.observe(windows(y0, u) if windows is not None else
                             integrate(model, y0, u, period, **kw))
    if windows is not None:
        return windows(y[:, 0], u, y if series_parallel else None)
    return integrate(model, y[:, 0], u, period, y=y, series_parallel=series_parallel, **kw)


class InterruptFlag(L.Callback):
    """Records a Ctrl-C inside ``Trainer.fit`` (which Lightning turns into
    ``sys.exit(1)`` after ignoring SIGINT), so the caller can report it as such, and saves
    the training state to ``checkpoint`` (resumable). Not Lightning's
    ``OnExceptionCheckpoint``: with it, ``fit`` silently resumes from any old "last"
    checkpoint found in the folder."""

    def __init__(self, checkpoint: str | None = None):
        self.interrupted, self.checkpoint = False, checkpoint

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if isinstance(exception, KeyboardInterrupt):
            self.interrupted = True
            if self.checkpoint is not None:
                trainer.save_checkpoint(self.checkpoint)


def epoch_label(epoch: int, max_epochs: int) -> str:
    """``"epoch 3/45"``: the 0-based ``epoch`` counted from 1, with its total."""
    return f"epoch {epoch + 1}/{max_epochs}" if max_epochs > 0 else f"epoch {epoch + 1}"


def epoch_progress_bar() -> L.Callback:
    """Lightning's tqdm bar, its description the epoch counter with its total
    (:func:`epoch_label`, e.g. ``epoch 3/45``) instead of the bare 0-based ``Epoch 2``;
    off a terminal, one line per epoch (:class:`~torchdnn.training.epoch_lines.EpochLines`)."""
    from lightning.pytorch.callbacks import TQDMProgressBar

    from torchdnn.sim.progress import on_terminal
    from torchdnn.training.epoch_lines import EpochLines

    if not on_terminal():
        return EpochLines()

    class EpochBar(TQDMProgressBar):
        def on_train_epoch_start(self, trainer, *args) -> None:
            super().on_train_epoch_start(trainer, *args)
            self.train_progress_bar.set_description(
                epoch_label(trainer.current_epoch, trainer.max_epochs))

    return EpochBar()


class FinalCheckpoint(L.Callback):
    """``checkpoint`` ("last.ckpt") written at every epoch end and at the end of ``fit``,
    at the true final step (``max_steps`` can stop mid-epoch); runs inside DDP workers too.
    (Not ``ModelCheckpoint(save_last=True)``: it versions a last.ckpt it did not write.)"""

    def __init__(self, checkpoint: str):
        self.checkpoint = checkpoint

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        trainer.save_checkpoint(self.checkpoint)

    def on_train_end(self, trainer, pl_module) -> None:
        trainer.save_checkpoint(self.checkpoint)


class IdentifierModule(L.LightningModule):
    """LightningModule fitting ``model`` to trajectory windows (module docstring).

    ``y_scale`` (n,): loss scale per output (training-split std); ``mode``: ``"free-run"``
    or ``"series-parallel"`` (the model must then read the measured state, e.g.
    ``DNNIdentifier(series_parallel=True)``); ``method``/``substeps``: torchdiffeq solver
    and fixed steps per sampling interval; ``adjoint``: ``odeint_adjoint`` backprop;
    ``scheduler``: ``"none"``, ``"cosine"`` (over ``max_epochs``) or ``"plateau"``.
    """

    y_scale: Tensor

    def __init__(self, model: nn.Module, *, sample_period: float, y_scale: Tensor | None = None,
                 mode: str = "free-run", method: str = "rk4", substeps: int = 1,
                 adjoint: bool = False, loss: str = "mse", lr: float = 1e-2,
                 weight_decay: float = 0.0, scheduler: str = "none", max_epochs: int = 10,
                 figure_every: int = 5):
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
        if loss not in LOSSES:
            raise ValueError(f"loss: expected one of {sorted(LOSSES)}, got {loss!r}")
        if scheduler not in ("none", "cosine", "plateau"):
            raise ValueError(f"scheduler: expected none, cosine or plateau, got {scheduler!r}")
        if mode == "series-parallel" and not getattr(model, "series_parallel", False):
            raise ValueError("mode='series-parallel': the model must read the measured state "
                             "(series_parallel=True)")
        self.model = model
        self.save_hyperparameters(ignore=["model", "y_scale"])
        n = y_scale.shape[0] if y_scale is not None else None
        self.register_buffer("y_scale", torch.ones(n or 1, dtype=torch.float64)
                             if y_scale is None else torch.as_tensor(y_scale).clone())
        self._fig_batch: dict[str, Tensor] | None = None
        self.steps_this_run = 0  # optimisation steps since construction (resume checks)
        self._windows = (TracedWindows(model, sample_period, mode == "series-parallel",
                                       substeps)
                         if method == "rk4" and not adjoint and traceable(model) else None)

    def __getstate__(self) -> dict:  # pickled (e.g. ddp_spawn): the traces are rebuilt
        state = dict(super().__getstate__())
        if state.get("_windows") is not None:
            w = state["_windows"].window
            state["_windows"] = TracedWindows(w.model, w.period, w.series_parallel, w.substeps)
        return state

    def forward(self, batch: dict[str, Tensor]) -> Tensor:
        """Predicted states (B, L+1, n) over the windows of ``batch`` (library identifiers
        with fixed-step rk4 through :class:`TracedWindows`)."""
        h: Any = self.hparams  # the saved hyper-parameters (an AttributeDict)
        y = batch["y"]
        return predict_outputs(self.model, y, batch["u"], h.sample_period,
                               series_parallel=h.mode == "series-parallel", method=h.method,
                               substeps=h.substeps, adjoint=h.adjoint, windows=self._windows)

    def loss_of(self, y_hat: Tensor, y: Tensor) -> Tensor:
        e = (y_hat[:, 1:] - y[:, 1:].to(y_hat.dtype)) / self.y_scale.to(y_hat.dtype)
        return LOSSES[self.hparams.loss](e)  # type: ignore[attr-defined]  # a saved hparam

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        loss = self.loss_of(self(batch), batch["y"])
        self.steps_this_run += 1
        self.log("train/loss", loss, on_step=True, on_epoch=True, prog_bar=True,
                 batch_size=batch["y"].shape[0], sync_dist=self._distributed())
        return loss

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor:
        y_hat = self(batch)
        loss = self.loss_of(y_hat, batch["y"])
        # sync_dist: under DDP every rank sees the same (averaged) val/loss, so that
        # checkpointing and early stopping agree across processes
        self.log("val/loss", loss, on_epoch=True, prog_bar=True, batch_size=batch["y"].shape[0],
                 sync_dist=self._distributed())
        if batch_idx == 0:
            self._fig_batch = {"t": batch["t"][0], "y": batch["y"][0], "y_hat": y_hat[0]}
        return loss

    def _distributed(self) -> bool:
        trainer = self._trainer
        return trainer is not None and trainer.world_size > 1

    def on_validation_epoch_end(self) -> None:
        fe = self.hparams.figure_every  # type: ignore[attr-defined]  # a saved hparam
        if (self._fig_batch is None or fe <= 0 or self.current_epoch % fe
                or self.global_rank != 0
                or self.logger is None or not hasattr(self.logger, "experiment")
                or not hasattr(self.logger.experiment, "add_figure")):
            return
        import matplotlib

        matplotlib.use("Agg")
        from torchdnn.plotting import compare_states

        b = self._fig_batch
        fig = compare_states(b["t"], {"measured": b["y"], "predicted": b["y_hat"]},
                             title=f"validation window, epoch {self.current_epoch}")
        self.logger.experiment.add_figure("val/prediction", fig, self.global_step, close=True)

    def configure_optimizers(self):
        h = self.hparams
        opt = torch.optim.Adam(self.model.parameters(), lr=h.lr, weight_decay=h.weight_decay)
        if h.scheduler == "cosine":
            sch = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, h.max_epochs))
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sch, "interval": "epoch"}}
        if h.scheduler == "plateau":
            sch = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, factor=0.5, patience=2)
            return {"optimizer": opt, "lr_scheduler": {"scheduler": sch, "monitor": "val/loss"}}
        return opt
