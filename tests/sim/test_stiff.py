"""The stiff scipy driver (``simulate(method="bdf" | "radau" | "lsoda")``, torchdnn.sim.stiff)
and simulated-time progress (torchdnn.sim.progress)."""

import io

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from torchdnn.sim import ClosedLoop, Component, SimulationDiverged, simulate
from torchdnn.sim.progress import SimTimeProgress
from torchdnn.sim.stiff import loop_jacobian


class Robertson(Component):
    """Robertson's chemical kinetics (Hairer & Wanner II, IV.1): stiff ratio ~1e11."""

    state_shapes = {"y": (3,)}
    output_names = ("total",)

    def initial_state(self, batch, dtype, device):
        return {"y": torch.tensor([1.0, 0.0, 0.0], dtype=dtype, device=device)
                .expand(batch, 3).clone()}

    def outputs(self, t, state, inputs):
        return {"total": state["y"].sum(-1, keepdim=True)}

    def derivatives(self, t, state, inputs):
        y1, y2, y3 = state["y"].unbind(-1)
        return {"y": torch.stack([-0.04 * y1 + 1e4 * y2 * y3,
                                  0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2 ** 2,
                                  3e7 * y2 ** 2], -1)}


def robertson_np(t, y):
    y1, y2, y3 = y
    return [-0.04 * y1 + 1e4 * y2 * y3, 0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2 ** 2,
            3e7 * y2 ** 2]


def robertson_jac(t, y):
    _, y2, y3 = y
    return np.array([[-0.04, 1e4 * y3, 1e4 * y2],
                     [0.04, -1e4 * y3 - 6e7 * y2, -1e4 * y2],
                     [0.0, 6e7 * y2, 0.0]])


@pytest.mark.parametrize("method", ["bdf", "radau", "lsoda"])
def test_stiff_driver_is_scipy_solve_ivp(method):
    """Same solver, same Jacobian, same t_eval: the records are scipy's to round-off (the
    driver steps scipy's own solver class as solve_ivp does)."""
    loop = ClosedLoop({"r": Robertson()})
    tr = simulate(loop, (0.0, 40.0), 0.5, method=method, record_every=4, rtol=1e-6,
                  atol=1e-10)
    ref = solve_ivp(robertson_np, (0.0, 40.0), [1.0, 0.0, 0.0], method=method.upper()
                    if method != "radau" else "Radau", t_eval=np.arange(0.0, 40.0 + 1, 2.0),
                    rtol=1e-6, atol=1e-10, jac=robertson_jac)
    assert ref.success and tr.status == "ok"
    got = tr["r.y"][:, 0].numpy()
    np.testing.assert_allclose(tr.t.numpy(), ref.t, rtol=0, atol=1e-12)
    # the torch Jacobian and the hand-written one agree to round-off, so the two runs
    # take the same steps; 1e-9 relative allows the round-off to move a Newton iterate
    np.testing.assert_allclose(got, ref.y.T, rtol=1e-9, atol=1e-15)
    assert tr.timings["jac_calls"] >= 1 and tr.timings["rhs_calls"] > 0
    assert torch.allclose(tr["r.total"][:, 0, 0], torch.ones(len(tr.t), dtype=torch.float64),
                          atol=1e-9)  # mass conservation


@pytest.mark.parametrize("mode", ["fd", "ad"])
def test_jacobian_matches_finite_differences_and_batches(mode):
    """The batched-call Jacobian (central differences / forward-mode AD) vs the analytic
    one and per-column central differences; B > 1 gives each sample's own block."""
    loop = ClosedLoop({"r": Robertson()})
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(3, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1e-4, 1.0],
                                                                            dtype=torch.float64)
    t = torch.tensor(0.0, dtype=torch.float64)
    J = loop_jacobian(loop, t, x, mode)
    assert J.shape == (3, 3, 3)
    for b in range(3):
        # Robertson is quadratic: central differences are exact up to round-off
        np.testing.assert_allclose(J[b].numpy(), robertson_jac(0.0, x[b].numpy()),
                                   rtol=1e-9, atol=1e-7 if mode == "fd" else 1e-12)
        J1 = loop_jacobian(loop, t, x[b:b + 1], mode)[0]  # the replicated-batch path
        torch.testing.assert_close(J1, J[b], rtol=1e-12, atol=1e-9)
        h = 1e-7 * x[b].abs().clamp_min(1e-6)
        fd = torch.stack([(loop.rhs(t, (x[b] + h[k] * torch.eye(3, dtype=x.dtype)[k])[None])
                           - loop.rhs(t, (x[b] - h[k] * torch.eye(3, dtype=x.dtype)[k])[None]))
                          [0] / (2 * h[k]) for k in range(3)], -1)
        np.testing.assert_allclose(J[b].numpy(), fd.numpy(), rtol=1e-6, atol=1e-6)


def test_forward_difference_jacobian_has_its_truncation_error():
    """``"fd-forward"`` (N + 1 rows per sample): Robertson's only second derivative along
    one axis is d^2 f / dy2^2 = (0, -6e7, 6e7), so column 2 is off by exactly
    (0, -3e7, 3e7) h_2 (h_2 = sqrt(eps) max(|y2|, 1)) and columns 1, 3 are exact up to
    round-off (eps |f| / h ~ 1e-8); B > 1 gives each sample's own block."""
    loop = ClosedLoop({"r": Robertson()})
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(3, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1e-4, 1.0],
                                                                            dtype=torch.float64)
    t = torch.tensor(0.0, dtype=torch.float64)
    J = loop_jacobian(loop, t, x, "fd-forward")
    h2 = torch.finfo(torch.float64).eps ** 0.5
    for b in range(3):
        expected = robertson_jac(0.0, x[b].numpy())
        expected[:, 1] += np.array([0.0, -3e7, 3e7]) * h2
        np.testing.assert_allclose(J[b].numpy(), expected, rtol=1e-9, atol=1e-6)
        J1 = loop_jacobian(loop, t, x[b:b + 1], "fd-forward")[0]  # the replicated-batch path
        torch.testing.assert_close(J1, J[b], rtol=1e-12, atol=1e-6)


def test_stiff_batch_matches_single_runs():
    loop = ClosedLoop({"r": Robertson()})
    x0 = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.0, 0.5]], dtype=torch.float64)
    both = simulate(loop, (0.0, 10.0), 1.0, method="bdf", x0=x0, rtol=1e-8, atol=1e-12)
    for b in range(2):
        one = simulate(loop, (0.0, 10.0), 1.0, method="bdf", x0=x0[b:b + 1], rtol=1e-8,
                       atol=1e-12)
        # one solve of the stacked system: shared steps, agreement to the tolerance
        torch.testing.assert_close(both["r.y"][:, b], one["r.y"][:, 0], rtol=1e-6, atol=1e-9)


class Blowup(Component):
    """``y' = y^2``, ``y(0) = 1``: ``y = 1 / (1 - t)`` blows up at t = 1."""

    state_shapes = {"y": (1,)}

    def initial_state(self, batch, dtype, device):
        return {"y": torch.ones(batch, 1, dtype=dtype, device=device)}

    def derivatives(self, t, state, inputs):
        return {"y": state["y"] ** 2}


@pytest.mark.parametrize("method", ["bdf", "lsoda"])
def test_stiff_divergence_reports_and_keeps_partial(method):
    loop = ClosedLoop({"p": Blowup()})
    with pytest.raises(SimulationDiverged) as err:
        simulate(loop, (0.0, 2.0), 0.05, method=method, max_abs=1e3)
    e = err.value
    assert e.component == "p" and e.variable == "y"
    assert 0.99 < e.time <= 1.05, e.time  # |y| > 1e3 at t > 0.999
    part = e.trajectory
    assert part.status == "diverged" and float(part.t[-1]) < 1.0
    y = part["p.y"][:, 0, 0]
    np.testing.assert_allclose(y.numpy(), 1 / (1 - part.t.numpy()), rtol=1e-4)
    tr = simulate(loop, (0.0, 2.0), 0.05, method=method, max_abs=1e3, on_divergence="return")
    assert tr.status == "diverged"


def test_stiff_ctrl_c_returns_partial_trajectory():
    class Interrupting(Robertson):
        def derivatives(self, t, state, inputs):
            if float(t) > 5.0:
                raise KeyboardInterrupt
            return super().derivatives(t, state, inputs)

    loop = ClosedLoop({"r": Interrupting()})
    tr = simulate(loop, (0.0, 40.0), 1.0, method="radau")
    assert tr.status == "interrupted"
    assert 0.0 < float(tr.t[-1]) <= 5.0 and len(tr.t) == len(tr["r.y"])


def test_stiff_checks_its_arguments():
    loop = ClosedLoop({"r": Robertson()})
    with pytest.raises(ValueError, match="jacobian"):
        simulate(loop, (0.0, 1.0), 0.5, method="bdf", options={"jacobian": "exact"})
    with pytest.raises(ValueError, match="mode"):
        loop_jacobian(loop, torch.tensor(0.0), torch.ones(1, 3), "exact")
    with pytest.raises(ValueError, match="freeze"):
        simulate(loop, (0.0, 1.0), 0.5, method="bdf", on_divergence="freeze")
    with pytest.raises(ValueError, match="stiff scipy method"):
        simulate(loop, (0.0, 1.0), 0.5, method="BDFX")
    # scipy's finite-difference Jacobian: same result within the tolerance
    a = simulate(loop, (0.0, 10.0), 1.0, method="bdf", rtol=1e-8, atol=1e-12)
    b = simulate(loop, (0.0, 10.0), 1.0, method="bdf", rtol=1e-8, atol=1e-12,
                 options={"jacobian": "scipy"})
    torch.testing.assert_close(a["r.y"], b["r.y"], rtol=1e-5, atol=1e-10)


@pytest.mark.parametrize("method", ["bdf", "lsoda"])
def test_inference_mode_changes_no_number(method):
    """``options={"inference_mode": True}``: the same arithmetic without autograd
    bookkeeping, so the records are equal bit for bit and are ordinary tensors."""
    loop = ClosedLoop({"r": Robertson()})
    a = simulate(loop, (0.0, 10.0), 0.5, method=method, rtol=1e-8, atol=1e-12)
    b = simulate(loop, (0.0, 10.0), 0.5, method=method, rtol=1e-8, atol=1e-12,
                 options={"inference_mode": True})
    assert torch.equal(a["r.y"], b["r.y"]) and a.timings["rhs_calls"] == b.timings["rhs_calls"]
    assert not b["r.y"].is_inference()
    with pytest.raises(ValueError, match="inference_mode"):
        simulate(loop, (0.0, 1.0), 0.5, method=method, options={"inference_mode": "yes"})


def test_sim_time_progress_follows_time():
    buf = io.StringIO()
    bar = SimTimeProgress(10.0, 30.0, True, file=buf)
    bar.to(15.0)
    bar.to(12.0)  # never back
    assert bar.bar.n == pytest.approx(5.0)
    bar.to(99.0)  # clipped to t1
    assert bar.bar.n == pytest.approx(20.0)
    bar.close()


@pytest.mark.parametrize("method", ["bdf", "dopri5"])
def test_adaptive_and_stiff_bars_run_over_simulated_time(method, monkeypatch):
    """The bar of an adaptive/stiff run ends at t1 - t0 (s), and moves between records."""
    seen = []
    orig = SimTimeProgress.to

    def spy(self, t):
        orig(self, t)
        seen.append(self.reached)

    monkeypatch.setattr(SimTimeProgress, "to", spy)
    loop = ClosedLoop({"p": Blowup()})  # y = 1 / (1 - t): smooth on [0, 0.5]
    simulate(loop, (0.0, 0.5), 0.25, method=method, progress=True, rtol=1e-6, atol=1e-10)
    assert seen[-1] == pytest.approx(0.5)
    assert any(0.0 < s < 0.25 for s in seen)  # before the first record
