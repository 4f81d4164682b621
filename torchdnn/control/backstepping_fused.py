"""The fused closed-loop RK4 step of the order-2 backstepping loop
(:func:`~torchdnn.control.backstepping.backstepping_loop`): the plant, the reference, the
derivative sensor and the controller's design written as one function of plain tensors,
no :class:`~torchdnn.sim.loop.ClosedLoop` bookkeeping, the design in closed form with
analytic partials (:mod:`torchdnn.control.backstepping_closed`; no AD at run time but
one forward derivative of the bound ``gbar_1``). Being one pure function of its inputs, it is
exported and compiled ahead of time (:mod:`torchdnn.sim.aot`), and the compiled step is
reused by later runs and processes.

The delayed reads ``x(t - tau)`` come in as inputs, made by :class:`FusedStepper` for a
whole chunk at once with the history buffer's stencil (cubic Lagrange, linear in the two
cells after t0, :func:`torchdnn.sim.history.stencil`), so the step holds no index
arithmetic. Equal to the traced loop up to round-off (``tests/control/test_backstepping_fused.py``).
"""

from __future__ import annotations

import math
import time
import warnings

import torch
from torch import Tensor

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_closed import ClosedFormDesign2
from torchdnn.plants.delay import StrictFeedbackDelayPlant
from torchdnn.sim.aot import aot_compiled
from torchdnn.sim.history import HistoryBuffer, stencil
from torchdnn.sim.integrators import TABLEAUX
from torchdnn.sim.loop import ClosedLoop
from torchdnn.sim.signals import SignalGenerator
from torchdnn.sim.steppers import Stepper

#: names of the loop's recorded outputs, in the order the fused step returns them
OUTPUTS = ("ref.value", "ctrl.u", "ctrl.z", "ctrl.alpha", "ctrl.k", "ctrl.p", "plant.y",
           "sensor.dx")


class FusedOrder2Step(torch.nn.Module):
    """One RK4 step of the order-2 backstepping loop, ``forward(t4, x, lag) -> (x_next,
    *outputs at stage 1)``: ``t4`` (4,) the stage times (s), ``x`` (B, N) the loop's
    flat state (``plant.x``, ``ctrl.W1``, ``ctrl.W2``, ``ctrl.I``), ``lag`` (4, 3, B, 2)
    the plant state at ``t_i - tau_1``, ``t_i - tau_2`` and ``t_i - tau_max`` per stage.
    The outputs are those of :data:`OUTPUTS` at ``(t4[0], x)``."""

    plant: StrictFeedbackDelayPlant
    ref: SignalGenerator
    ctrl: AdaptiveBackstepping

    def __init__(self, loop: ClosedLoop, dt: float):
        super().__init__()
        check_fusable(loop)
        self.plant, self.ref, self.ctrl = (loop.blocks[k] for k in ("plant", "ref", "ctrl"))  # type: ignore[assignment]  # check_fusable
        self.design = ClosedFormDesign2(self.ctrl)
        self.dt = float(dt)
        self.sizes = [s.stop - s.start for s in loop.slots]

    def rhs(self, t: Tensor, x: Tensor, lag: Tensor):
        """The loop's derivative (B, N) and outputs at time ``t``, state ``x``, delayed
        reads ``lag`` (3, B, 2) (module docstring)."""
        plant, ctrl = self.plant, self.ctrl
        xp, W1, W2, I = x.split_with_sizes(self.sizes, 1)
        B = x.shape[0]
        x_tau = [lag[0], lag[1]]
        xd = self.ref.value(t)
        dx = plant.vector_field(t, xp, xp.new_zeros(B, 1), x_tau).narrow(1, 0, 1)
        dI = ctrl.U(xp) - ctrl.U(lag[2])
        z, p, k, alpha, dW1, dW2 = self.design(xp, xd.reshape(1, -1), dx, W1, W2, I, dI)
        u = alpha.narrow(1, 1, 1)
        dxp = plant.vector_field(t, xp, u, x_tau)
        deriv = torch.cat([dxp, dW1, dW2, dI], -1)
        return deriv, (xd.reshape(1, -1), u, z, alpha, k, p, plant.measure(xp), dx)

    def forward(self, t4: Tensor, x: Tensor, lag: Tensor):
        a, b, _ = TABLEAUX["rk4"]
        dt = self.dt
        ks: list[Tensor] = []
        outs: tuple = ()
        for i in range(4):
            xi = x
            for j, aij in enumerate(a[i]):
                if aij != 0.0:
                    xi = torch.add(xi, ks[j], alpha=dt * aij)
            k, o = self.rhs(t4[i], xi, lag[i])
            if i == 0:
                outs = o
            ks.append(k)
        out = x
        for bi, k in zip(b, ks, strict=True):
            out = torch.add(out, k, alpha=dt * bi)
        return (out, *outs)


def check_fusable(loop: ClosedLoop) -> None:
    """Raise ``ValueError`` unless ``loop`` is an order-2 :func:`backstepping_loop` with
    constant ``rho`` (what :class:`FusedOrder2Step` writes out; the loop's own
    ``partials`` setting is the same maths, so it does not matter here)."""
    ctrl = dict(loop.blocks).get("ctrl")
    if not isinstance(ctrl, AdaptiveBackstepping) or set(loop.blocks) != {
            "plant", "ref", "ctrl", "sensor"}:
        raise ValueError("loop: expected a backstepping_loop (plant, ref, sensor, ctrl)")
    if ctrl.n != 2:
        raise ValueError(f"loop: the fused step is written for order n = 2, got {ctrl.n}")
    names = [(s.component, s.name) for s in loop.slots]
    if names != [("plant", "x"), ("ctrl", "W1"), ("ctrl", "W2"), ("ctrl", "I")]:
        raise ValueError(f"loop: unexpected state layout {names}")
    if ctrl.rho2 is None:
        raise ValueError("loop: the fused step needs constant rho bounds")
    if not hasattr(loop.blocks["ref"], "value"):
        raise ValueError("loop: the reference must be a SignalGenerator (value(t))")


class LagPlan:
    """The history reads of one fixed-step run as one gather: for grid step ``s`` and
    stage fraction ``c`` the read at ``s + c - tau / dt`` uses the buffer rows and weights
    of :meth:`HistoryBuffer.reader <torchdnn.sim.history.HistoryBuffer.reader>`: the
    cubic stencil on the nodes -2..1 of its cell, linear (weights ``(0, 0, 1 - w, w)``
    on the same nodes) in the two cells after t0 or when ``cubic`` is off."""

    def __init__(self, taus: tuple[float, ...], dt: float, size: int, cubic: bool,
                 dtype: torch.dtype):
        self.size, self.cubic = size, cubic
        i_rel, cub, lin = [], [], []
        for c in TABLEAUX["rk4"][2]:
            ri, rc, rl = [], [], []
            for tau in taus:
                rel = c - tau / dt
                i = math.floor(rel + 1e-9)
                w = min(max(rel - i, 0.0), 1.0)
                ri.append(i)
                rc.append(list(stencil(w, True)[1]))
                rl.append([0.0, 0.0, 1 - w, w])
            i_rel.append(ri)
            cub.append(rc)
            lin.append(rl)
        self.i_rel = torch.tensor(i_rel)  # (4, T)
        self.offs = torch.tensor(stencil(0.0, True)[0])  # (4,) = -2, -1, 0, 1
        self.cub = torch.tensor(cub, dtype=dtype)  # (4, T, 4)
        self.lin = torch.tensor(lin, dtype=dtype)

    def rows_weights(self, step: int, n: int) -> tuple[Tensor, Tensor]:
        """Row indices and weights (n, 4, T, 4) of the reads of steps ``step..step+n-1``."""
        i0 = torch.arange(step, step + n)[:, None, None] + self.i_rel  # (n, 4, T)
        rows = torch.remainder(i0.unsqueeze(-1) + self.offs, self.size)
        if not self.cubic:
            return rows, self.lin.expand(n, -1, -1, -1)
        near = ((i0 >= 0) & (i0 < 2)).unsqueeze(-1)
        return rows, torch.where(near, self.lin, self.cub)


class FusedStepper(Stepper):
    """A :class:`~torchdnn.sim.steppers.Stepper` running :class:`FusedOrder2Step` (or
    its compiled form ``step_fn``), the history reads of a chunk gathered at once
    (:class:`LagPlan`)."""

    kind = "fused"

    def __init__(self, base: Stepper, step_fn, plan: LagPlan):
        super().__init__(base.loop, base.method, base.clock, base.reader, base.keep_all)
        self.step_fn, self.plan = step_fn, plan

    def lags(self, step: int, n: int, hdata: Tensor) -> Tensor:
        """The delayed plant states (n, 4, T, B, 2) of steps ``step..step+n-1``."""
        rows, w = self.plan.rows_weights(step, n)
        gathered = hdata[rows.reshape(-1)].reshape(*rows.shape, *hdata.shape[1:])
        return (w.to(hdata.device)[..., None, None] * gathered).sum(3)

    def times(self, step: int, n: int, x: Tensor) -> Tensor:
        """The stage times (n, 4) of grid steps ``step..step+n-1``, as the loop's
        stepper makes them (:meth:`GridClock.step_time`, :meth:`GridClock.at`)."""
        clock, fracs = self.clock, TABLEAUX["rk4"][2]
        return torch.tensor([[clock.at(t, c) for c in fracs] for t in
                             (clock.step_time(k) for k in range(step, step + n))],
                            dtype=x.dtype, device=x.device)

    def chunk(self, step: int, n: int, x: Tensor, hdata: Tensor | None, timings: dict):
        """``n`` steps; the outputs at the end come from the stage 1 of the next step,
        whose result is kept for the next chunk when it starts from the same state (the
        driver hands it back unless it froze a sample). That step's time is the one the
        loop's stepper steps it at (:meth:`GridClock.step_time`), which may differ from
        the recording time of the traced loop by a rounding of ``t0 + k dt``: the
        recorded outputs differ at round-off level only."""
        lags = self.lags(step, n + 1, hdata)  # type: ignore[arg-type]  # a history (fuse_stepper)
        times = self.times(step, n + 1, x)
        xs = []
        start = time.perf_counter()
        pending, self._pending = getattr(self, "_pending", None), None
        for k in range(n):
            if k == 0 and pending is not None and pending[0] == step and pending[1] is x:
                got = pending[2]
            else:
                got = self.step_fn(times[k], x, lags[k])
            x = got[0]
            xs.append(x)
        got = self.step_fn(times[n], x, lags[n])
        self._pending = (step + n, x, got)
        timings["fused_s"] = timings.get("fused_s", 0.0) + time.perf_counter() - start
        outs = dict(zip(OUTPUTS, got[1:], strict=True))
        return x, torch.stack(xs), outs


class FusedStep:
    """``simulate(..., compile=FusedStep())`` for an order-2 backstepping loop: the run
    steps by :class:`FusedOrder2Step`, compiled ahead of time and cached on disk
    (``mode="aot"``, :func:`torchdnn.sim.aot.aot_compiled`) or eager (``mode="eager"``,
    slow: for checks). Where the loop, method or history does not fit, or the
    compilation fails, it warns once and the run is traced as by ``compile="trace"``.
    Sets ``timings["fused"]`` (1/0) and the ``aot_*`` timings."""

    def __init__(self, mode: str = "aot"):
        if mode not in ("aot", "eager"):
            raise ValueError(f"mode: expected 'aot' or 'eager', got {mode!r}")
        self.mode = mode

    def make_stepper(self, eager: Stepper, hdata: Tensor | None, x: Tensor, size: int,
                     timings: dict) -> Stepper | None:
        timings["fused"] = 0.0
        try:
            step_fn, plan = self._build(eager, hdata, x, timings)
        except Exception as exc:  # noqa: BLE001 - reported, then traced
            warnings.warn(f"FusedStep: {exc}; tracing the loop instead", RuntimeWarning,
                          stacklevel=6)
            return None
        timings["fused"] = 1.0
        return FusedStepper(eager, step_fn, plan)

    def _build(self, eager: Stepper, hdata: Tensor | None, x: Tensor, timings: dict):
        if eager.method != "rk4":
            raise ValueError(f"method {eager.method!r}: the fused step is RK4")
        loop = eager.loop
        check_fusable(loop)
        history = getattr(eager.reader, "__self__", None)
        if not isinstance(history, HistoryBuffer) or hdata is None or [
                s.signal for s in history.slots] != ["plant.x"]:
            raise ValueError("the loop's history must hold plant.x only")
        plant, ctrl = loop.blocks["plant"], loop.blocks["ctrl"]
        taus = (*plant.tau, ctrl.tau_max)  # type: ignore[misc]  # check_fusable: the delay plant
        module = FusedOrder2Step(loop, eager.clock.dt)
        plan = LagPlan(taus, eager.clock.dt, history.size, history.cubic, x.dtype)  # type: ignore[arg-type]  # floats
        probe = FusedStepper(eager, module, plan)
        lag, t4 = probe.lags(0, 1, hdata)[0], probe.times(0, 1, x)[0]
        if self.mode == "eager":
            return module, plan
        fn = aot_compiled(module, (t4, x, lag), name="backstepping2",
                          tag=f"dt={eager.clock.dt!r}", timings=timings)
        return fn, plan
