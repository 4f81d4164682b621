"""Argument checks of :func:`torchdnn.sim.simulate`: every argument is checked before
anything runs, and a bad one raises a ``ValueError`` naming it and what was expected."""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from dataclasses import dataclass

import torch
from torch import Tensor

from torchdnn.sim.integrators import TABLEAUX, TORCHDIFFEQ_METHODS
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.placement import resolve_placement
from torchdnn.sim.stiff import STIFF_METHODS
from torchdnn.validation import real


@dataclass(frozen=True)
class RunSpec:
    """The checked settings of one run (see :func:`torchdnn.sim.simulate`)."""

    t0: float
    t1: float
    dt: float
    n_steps: int
    method: str
    kind: str  # "fixed", "stiff" or "adaptive"
    record_every: int
    compile: bool | str
    on_divergence: str
    interpolation: str
    max_abs: float
    rtol: float
    atol: float
    options: dict | None
    dtype: torch.dtype
    device: torch.device


def torchdiffeq_methods() -> set[str]:
    return set(TORCHDIFFEQ_METHODS)


def check_arguments(loop, t_span, dt, *, method, batch, x0, overrides, record_every,
                    compile, max_abs, on_divergence, interpolation, dtype, device, rtol,
                    atol, options, convert: bool = False) -> tuple[RunSpec, dict]:
    """``(spec, overrides)``: the checked settings and state overrides, or a
    ``ValueError`` (``TypeError`` for ``loop``) naming the first bad argument."""
    if not isinstance(loop, ClosedLoop):
        raise TypeError(f"loop: expected a ClosedLoop, got {type(loop).__name__}")
    t0, t1 = check_t_span(t_span)
    dt = real("dt", dt, positive=True)
    if isinstance(record_every, bool) or not isinstance(record_every, numbers.Integral) \
            or record_every < 1:
        raise ValueError(f"record_every: expected an int >= 1, got {record_every!r}")
    record_every = int(record_every)
    if batch is not None and (isinstance(batch, bool) or not isinstance(batch, numbers.Integral)
                              or batch < 1):
        raise ValueError(f"batch: expected an int >= 1 (number of scenarios), got {batch!r}")
    if on_divergence not in ("raise", "return", "freeze"):
        raise ValueError("on_divergence: expected 'raise', 'return' or 'freeze', got "
                         f"{on_divergence!r}")
    if not callable(getattr(compile, "make_stepper", None)) and \
            compile not in (True, False, "auto", "trace"):  # or a loop's own stepper
        raise ValueError(f"compile: expected True, False, 'trace' or 'auto', got {compile!r}")
    if interpolation not in ("cubic", "linear"):
        raise ValueError(f"interpolation: expected 'cubic' or 'linear', got {interpolation!r}")
    max_abs = real("max_abs", max_abs, positive=True)
    rtol = real("rtol", rtol, positive=True, allow_zero=True)
    atol = real("atol", atol, positive=True, allow_zero=True)
    if rtol == 0 and atol == 0:
        raise ValueError("rtol, atol: expected at least one of them > 0")
    if dtype is not None and (not isinstance(dtype, torch.dtype)
                              or not dtype.is_floating_point):
        raise ValueError(f"dtype: expected a floating torch dtype (torch.float64 or "
                         f"torch.float32), got {dtype!r}")
    device = None if device is None else check_device(device)
    if not isinstance(convert, bool):
        raise ValueError(f"convert: expected True or False, got {convert!r}")
    if not isinstance(method, str):
        raise ValueError(f"method: expected a string, got {method!r}")
    fixed = method in TABLEAUX
    stiff = method in STIFF_METHODS
    if not fixed and not stiff and method not in torchdiffeq_methods():
        raise ValueError(f"method: expected one of {sorted(TABLEAUX)}, a stiff scipy method "
                         f"{sorted(STIFF_METHODS)} or a torchdiffeq method "
                         f"{sorted(torchdiffeq_methods())}, got {method!r}")
    if not fixed and on_divergence == "freeze":
        raise ValueError("on_divergence='freeze' needs a fixed-step method: an adaptive step "
                         "is shared by the whole batch")
    if not fixed and loop.history_slots:
        raise ValueError(f"method={method!r}: loops with delayed signals need a fixed-step "
                         f"method {sorted(TABLEAUX)}")
    if options is not None:
        if not isinstance(options, Mapping):
            raise ValueError(f"options: expected a mapping of solver options, got "
                             f"{type(options).__name__}")
        if fixed:
            raise ValueError(f"options: solver options apply to adaptive methods, not "
                             f"method={method!r}")
        options = dict(options)
    if x0 is not None and overrides:
        raise ValueError("x0, overrides: give a full flat x0 or per-state overrides, not both")
    overrides = check_overrides(overrides)
    n_steps = int(round((t1 - t0) / dt))
    if n_steps < 1 or abs(n_steps * dt - (t1 - t0)) > 1e-9 * max(1.0, abs(t1 - t0)):
        raise ValueError(f"dt={dt}: the horizon {t1 - t0} s is not a whole number of steps")
    kind = "fixed" if fixed else "stiff" if stiff else "adaptive"
    dtype, device = resolve_placement(loop, dtype, device, convert)
    spec = RunSpec(t0, t1, dt, n_steps, method, kind, record_every, compile, on_divergence,
                   interpolation, max_abs, rtol, atol, options, dtype, device)
    return spec, overrides


def initial_state(loop: ClosedLoop, spec: RunSpec, batch: int | None, x0,
                  overrides: dict) -> Tensor:
    """The flat initial state ``(B, N)``: ``x0`` checked, or built from the components
    and ``overrides``, in the run's dtype and device (those of the loop, see
    :mod:`torchdnn.sim.placement`)."""
    dtype, device = spec.dtype, spec.device
    if x0 is None:
        x = loop.initial_state(1 if batch is None else int(batch), dtype=dtype, device=device,
                               overrides=overrides)
    else:
        try:
            x = torch.as_tensor(x0, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"x0: expected an array of numbers of shape (B, "
                             f"{loop.state_dim}), got {type(x0).__name__}") from None
        if x.dim() != 2 or x.shape[1] != loop.state_dim:
            raise ValueError(f"x0: expected shape (B, {loop.state_dim}), got {tuple(x.shape)}")
        if batch is not None and x.shape[0] != batch:
            raise ValueError(f"x0, batch: x0 holds {x.shape[0]} scenarios but batch={batch}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("x0: expected finite values")
    return x


def check_t_span(t_span) -> tuple[float, float]:
    try:
        items = list(t_span)
    except TypeError:
        raise ValueError(f"t_span: expected (t0, t1) in s, got {t_span!r}") from None
    if len(items) != 2:
        raise ValueError(f"t_span: expected two times (t0, t1) in s, got {len(items)}: "
                         f"{t_span!r}")
    t0, t1 = (real(f"t_span[{i}]", v) for i, v in enumerate(items))
    if not t1 > t0:
        raise ValueError(f"t_span: expected finite (t0, t1) with t1 > t0, got {t_span}")
    return t0, t1


def check_device(device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"device: {device!r} is not a torch device ({exc})") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {device!r} requested but CUDA is not available in this "
                         "torch build/machine; use device='cpu'")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"device: {device!r} does not exist; {torch.cuda.device_count()} "
                         "CUDA device(s) visible")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device: {device!r} requested but MPS is not available")
    if dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device: expected 'cpu', 'cuda[:i]' or 'mps', got {device!r}")
    return dev


def check_overrides(overrides) -> dict:
    if overrides is None:
        return {}
    if not isinstance(overrides, Mapping):
        raise ValueError(f"overrides: expected a mapping 'comp.state' -> value, got "
                         f"{type(overrides).__name__}")
    out = {}
    for k, v in overrides.items():
        try:
            t = torch.as_tensor(v)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"overrides[{k!r}]: expected a number or an array of numbers, "
                             f"got {v!r}") from None
        if not (t.dtype.is_floating_point or t.dtype in (torch.int64, torch.int32,
                                                         torch.int16, torch.int8,
                                                         torch.uint8)):
            raise ValueError(f"overrides[{k!r}]: expected real numbers, got dtype {t.dtype}")
        if t.dtype.is_floating_point and not bool(torch.isfinite(t).all()):
            raise ValueError(f"overrides[{k!r}]: expected finite values")
        out[k] = v
    return out
