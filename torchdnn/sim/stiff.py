"""Stiff solvers of scipy (``BDF``, ``Radau``, ``LSODA``) stepping a closed loop, with the
Jacobian of the batched right-hand side from torch.

``simulate(..., method="bdf" | "radau" | "lsoda")`` drives scipy's own solver classes
(:class:`scipy.integrate.BDF`, ...) step by step, exactly as
:func:`scipy.integrate.solve_ivp` does with ``t_eval`` = the record grid (the records
are the solver's dense output at the grid times), so the run shares the simulator's
recording, simulated-time progress, Ctrl-C and divergence handling.

The Jacobian ``d(dx/dt)/dx`` of :meth:`ClosedLoop.rhs` comes from torch in one batched
call (:func:`loop_jacobian`; scipy's own finite differences cost one call per state):
``options={"jacobian": "fd"}`` (default) central differences on the state replicated
2N times in the batch, ``"fd-forward"`` forward differences on N + 1 rows (half the
batch, error ``O(sqrt(eps))`` relative: enough for the solver's Newton iteration, which
needs only an approximate Jacobian), ``"ad"`` forward-mode AD (:mod:`torch.autograd.forward_ad`) on
the state replicated N times with unit tangents, ``"scipy"`` scipy's finite
differences. ``"ad"`` is exact for a right-hand side in closed form, but an inner
iterative solve that may stop before its first iteration from a warm start (the
column's bubble point, :mod:`torchdnn.plants.distillation`) has no tangent there, and
forward AD runs several operations through Python decompositions (~60 ms per column
Jacobian against ~5 ms for ``"fd"``). ``options={"inference_mode": True}`` evaluates
the right-hand sides and the ``"fd"`` Jacobians under :func:`torch.inference_mode`
(no autograd bookkeeping: ~20 % less time per small torch operation, measured on the
column's right-hand side); only for loops whose components do not differentiate inside
(:func:`torch.autograd.grad` needs ordinary tensors), so it is off by default. The
records are made outside it, as ordinary tensors. Every other option (``max_step``,
``first_step``, ...) goes to the scipy solver.
"""

from __future__ import annotations

from contextlib import nullcontext

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD
from torch import Tensor

from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.probe import probe_signals
from torchdnn.sim.recording import first_bad

#: ``method`` -> the scipy solver class name.
STIFF_METHODS = {"bdf": "BDF", "radau": "Radau", "lsoda": "LSODA"}


def loop_jacobian(loop: ClosedLoop, t: Tensor, x: Tensor, mode: str = "fd") -> Tensor:
    """``J[b] = d rhs(t, x)[b] / d x[b]`` (B, N, N); samples are independent, so the
    cross-sample blocks are zero and not returned.

    ``mode="fd"``: central differences, step ``h_k = eps^(1/3) max(|x_k|, 1)`` (error
    ``O(h^2)``, ~1e-10 relative in float64); ``"fd-forward"``: forward differences, step
    ``h_k = eps^(1/2) max(|x_k|, 1)`` (error ``h_k/2 d^2f/dx_k^2``, ~1e-8 relative);
    ``"ad"``: forward-mode AD, exact for a right-hand side in closed form. For one sample
    each evaluates all columns in one batched right-hand-side call (the state replicated
    2N, N + 1 or N times); for B > 1 one call per column (per-sample parameters need the
    batch as it is)."""
    batch, n = x.shape
    eye = torch.eye(n, dtype=x.dtype, device=x.device)
    if mode == "fd":
        h = torch.finfo(x.dtype).eps ** (1 / 3) * x.abs().clamp_min(1.0)  # (B, N)
        if batch == 1:
            step = eye * h  # row k: h_k e_k
            f = loop.rhs(t, torch.cat([x + step, x - step]))  # (2N, N)
            return ((f[:n] - f[n:]) / (2 * h[0, :, None])).T.unsqueeze(0)
        out = torch.empty(batch, n, n, dtype=x.dtype, device=x.device)
        for k in range(n):
            step = eye[k] * h[:, k:k + 1]
            out[:, :, k] = (loop.rhs(t, x + step) - loop.rhs(t, x - step)) / (2 * h[:, k:k + 1])
        return out
    if mode == "fd-forward":
        h = torch.finfo(x.dtype).eps ** 0.5 * x.abs().clamp_min(1.0)  # (B, N)
        if batch == 1:
            f = loop.rhs(t, torch.cat([x, x + eye * h]))  # (N + 1, N): f(x), f(x + h_k e_k)
            return ((f[1:] - f[:1]) / h[0, :, None]).T.unsqueeze(0)
        f0 = loop.rhs(t, x)
        out = torch.empty(batch, n, n, dtype=x.dtype, device=x.device)
        for k in range(n):
            out[:, :, k] = (loop.rhs(t, x + eye[k] * h[:, k:k + 1]) - f0) / h[:, k:k + 1]
        return out
    if mode != "ad":
        raise ValueError(f"mode: expected 'fd', 'fd-forward' or 'ad', got {mode!r}")
    with fwAD.dual_level():
        if batch == 1:
            dual = fwAD.make_dual(x.expand(n, n).clone(), eye)  # (N, N)
            # row k of the tangent: the derivative along e_k, i.e. column k of J
            tangent = _tangent(fwAD.unpack_dual(loop.rhs(t, dual)).tangent, dual)
            return tangent.T.unsqueeze(0)
        out = torch.empty(batch, n, n, dtype=x.dtype, device=x.device)
        for k in range(n):
            dual = fwAD.make_dual(x, eye[k].expand(batch, n))
            out[:, :, k] = _tangent(fwAD.unpack_dual(loop.rhs(t, dual)).tangent, x)
        return out


def _tangent(tangent: Tensor | None, x: Tensor) -> Tensor:
    """A right-hand side that does not depend on the state has no tangent: zeros."""
    return torch.zeros_like(x) if tangent is None else tangent


def solver_class(method: str):
    import scipy.integrate

    return getattr(scipy.integrate, STIFF_METHODS[method])


def simulate_stiff(run, x: Tensor, method: str, record_every: int, on_divergence: str,
                   rtol: float, atol: float, options: dict | None):
    """The stiff driver for :func:`torchdnn.sim.simulate` (``run`` is its shared
    :class:`~torchdnn.sim.recording.Run`): one scipy solve over ``[t0, t1]``, recording
    at every ``record_every``-th step of ``dt`` by the solver's dense output."""
    loop, n_steps = run.loop, run.n_steps
    opts = dict(options or {})
    jac_mode = opts.pop("jacobian", "fd")
    if jac_mode not in ("fd", "fd-forward", "ad", "scipy"):
        raise ValueError(f"options['jacobian']: expected 'fd', 'fd-forward', 'ad' or "
                         f"'scipy', got {jac_mode!r}")
    inference = opts.pop("inference_mode", False)
    if not isinstance(inference, bool):
        raise ValueError(f"options['inference_mode']: expected True or False, got "
                         f"{inference!r}")
    rhs_mode = torch.inference_mode if inference else nullcontext  # (no_grad already)
    jac_grad = (torch.inference_mode if inference and jac_mode.startswith("fd")
                else nullcontext)
    rec_steps = list(range(0, n_steps, record_every)) + [n_steps]
    grid = [run.time_of(s) for s in rec_steps]
    batch, width = x.shape
    dtype, device = x.dtype, x.device
    counts = {"rhs_calls": 0.0, "jac_calls": 0.0}
    run.timings.pop("compiled", None)
    run.sim_time = True

    def state(y: np.ndarray) -> Tensor:
        return torch.as_tensor(y, dtype=dtype).reshape(batch, width).to(device)

    def fun(t: float, y: np.ndarray) -> np.ndarray:
        counts["rhs_calls"] += 1
        run.bar.to(t)
        with rhs_mode():
            tt = torch.tensor(t, dtype=dtype, device=device)
            return loop.rhs(tt, state(y)).reshape(-1).cpu().numpy().astype(np.float64)

    def jac(t: float, y: np.ndarray) -> np.ndarray:
        counts["jac_calls"] += 1
        with jac_grad():
            tt = torch.tensor(t, dtype=dtype, device=device)
            blocks = loop_jacobian(loop, tt, state(y), jac_mode).cpu().numpy().astype(
                np.float64)
        return blocks[0] if batch == 1 else _block_diag(blocks)

    def body(run, bar) -> Tensor:
        x = run.x
        outs = probe_signals(loop, torch.tensor(grid[0], dtype=dtype, device=device), x)
        run.rec.add(run.t0, x, outs)
        solver = solver_class(method)(
            fun, grid[0], x.reshape(-1).cpu().numpy().astype(np.float64), grid[-1],
            rtol=rtol, atol=atol, jac=None if jac_mode == "scipy" else jac, **opts)
        k, t_last = 1, grid[0]
        while k < len(grid):
            message = solver.step() if solver.status == "running" else None
            failed = solver.status == "failed"  # e.g. the step size fell below round-off
            y_bad = np.full(batch * width, np.nan) if failed else solver.y
            bad = first_bad(state(y_bad), run.max_abs)
            if bad is not None:
                sample, col = bad
                raise run.diverged(
                    f"simulation diverged between t = {t_last:.6g} s and "
                    f"{solver.t:.6g} s: {{where}} in sample {sample}"
                    + (f" ({method}: {message})" if message else ""),
                    time=float(solver.t), col=col, sample=sample,
                    value=float(state(y_bad)[sample, col]), x_last=x)
            dense = None
            while k < len(grid) and (grid[k] <= solver.t or solver.status == "finished"):
                if dense is None:
                    dense = solver.dense_output()
                x_k = state(dense(grid[k]))
                bad = first_bad(x_k, run.max_abs)
                if bad is not None:
                    sample, col = bad
                    raise run.diverged(
                        f"simulation diverged between t = {t_last:.6g} s and {grid[k]:.6g} "
                        f"s: {{where}} in sample {sample}", time=grid[k], col=col,
                        sample=sample, value=float(x_k[sample, col]), x_last=x)
                x = x_k
                run.x, run.step, t_last = x, rec_steps[k], grid[k]
                _, outs = loop.evaluate(torch.tensor(grid[k], dtype=dtype, device=device),
                                        x, need_derivative=False)
                run.rec.add(grid[k], x, outs)
                k += 1
            bar.to(solver.t)
            run.timings.update(counts)
        return x

    traj, stopped = run.drive(body, x, on_divergence)
    if stopped:
        return traj
    traj.timings.update(counts)
    return traj


def _block_diag(blocks: np.ndarray) -> np.ndarray:
    b, n, _ = blocks.shape
    out = np.zeros((b * n, b * n))
    for i in range(b):
        out[i * n:(i + 1) * n, i * n:(i + 1) * n] = blocks[i]
    return out
