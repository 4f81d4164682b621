"""The backstepping partials (forward-mode AD through the RBF layers) against
reverse-mode autograd with ``create_graph`` (the implementation they replaced), and the
traced closed-loop step against the eager one."""

import pytest
import torch

from torchdnn.control.backstepping import AdaptiveBackstepping
from torchdnn.control.backstepping_blocks import DelayBounds, SineReference
from torchdnn.control.backstepping_loop import backstepping_loop
from torchdnn.plants.delay import GeExamplePlant, GeThirdOrderPlant
from torchdnn.sim import simulate

DT = torch.float64


def autograd_design(ctrl, x, xd, dx, Ws, I, dI):
    """``alpha_i``, ``d alpha_i / d xbar_i`` and ``omega_i`` by ``torch.autograd.grad`` of
    the leaves ``(x, x_d, W, I)``, with ``create_graph`` while a later step differentiates
    through them: the reference the forward-mode design must equal."""
    n, B = ctrl.n, x.shape[0]
    per = lambda v: v.to(DT).expand(B, *v.shape[1:])  # noqa: E731
    gamma, sigma, eps0, c_z, W0 = (per(getattr(ctrl, k)) for k in
                                   ("gamma", "sigma", "eps0", "c_z", "W0"))
    c_u, use_nn = per(ctrl.c_u) * per(ctrl.compensate)[:, None], per(ctrl.use_nn)
    th, thw = ctrl.theta.to(DT), ctrl.theta_w.to(DT)
    with torch.enable_grad():
        x = x.clone().requires_grad_(True)
        xd = xd[:, :n + 1].expand(B, -1).clone().requires_grad_(True)
        Ws = [w.clone().requires_grad_(True) for w in Ws]
        I = I.clone().requires_grad_(True)
        alpha_prev, omega_prev, partials = xd[:, 0], xd[:, 1], x[:, :0]
        coupling = torch.zeros_like(alpha_prev)
        out = {"alpha": [], "k": [], "dalpha_dx": [], "omega": []}
        dWs = []
        for i in range(n):
            z = x[:, i] - alpha_prev
            p = (z.abs() >= c_z[:, i]).to(DT)
            z_safe = torch.where(p > 0, z, torch.ones_like(z))
            Z = torch.cat([x[:, :i + 1], dx[:, :i], alpha_prev[:, None], partials,
                           omega_prev[:, None]], -1)
            S = ctrl.nets[i].basis(Z)
            arg = torch.cat([x[:, None, :i].expand(B, th.shape[0], i),
                             (th * z[:, None] + alpha_prev[:, None])[..., None]], -1)
            k = (1 + ctrl.gbar[i](arg) @ thw) / eps0[:, i] \
                + I[:, i].clamp_min(0) * c_u[:, i] / z_safe ** 2
            bracket = -coupling - k * z - ctrl.U(x)[:, i] / z_safe \
                - (Ws[i] * S).sum(-1) * use_nn
            gbar_i = ctrl.gbar[i](x[:, :i + 1])
            alpha = (ctrl.sign[i] * p) * bracket / gbar_i
            dWs.append(((p * use_nn)[:, None] * gamma[:, i:i + 1])
                       * (S * z[:, None] - sigma[:, i:i + 1] * (Ws[i] - W0[:, i:i + 1])))
            out["alpha"].append(alpha)
            out["k"].append(k)
            if i == n - 1:
                break
            leaves = [x, xd, *Ws[:i + 1], I]
            gs = torch.autograd.grad(alpha.sum(), leaves, create_graph=True, allow_unused=True)
            gs = [torch.zeros_like(v) if g is None else g for g, v in zip(gs, leaves, strict=True)]
            omega = (gs[1][:, :n] * xd[:, 1:]).sum(-1) + (gs[-1] * dI).sum(-1)
            for gj, dWj in zip(gs[2:-1], dWs, strict=True):
                omega = omega + (gj * dWj).sum(-1)
            partials = gs[0][:, :i + 1]
            out["dalpha_dx"].append(partials)
            out["omega"].append(omega)
            alpha_prev, omega_prev = alpha, omega
            coupling = ctrl.sign[i] * gbar_i * z
    return {"alpha": torch.stack(out["alpha"], -1).detach(),
            "k": torch.stack(out["k"], -1).detach(),
            "dalpha_dx": [d.detach() for d in out["dalpha_dx"]],
            "omega": torch.stack(out["omega"], -1).detach(), "dW": [d.detach() for d in dWs]}


def _random_signals(ctrl, seed, batch=5):
    """Random states (some inside the c_z band: the switch is part of the design)."""
    n = ctrl.n
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.rand(*s, generator=g, dtype=DT) * 2 - 1  # noqa: E731
    return (0.8 * r(batch, n), 0.5 * r(batch, n + 1), r(batch, n - 1),
            [0.3 * r(batch, net.N) for net in ctrl.nets],
            0.05 * torch.rand(batch, n, generator=g, dtype=DT) + 0.01, 0.02 * r(batch, n))


@pytest.mark.parametrize("partials", ["analytic", "jvp"])
@pytest.mark.parametrize("order", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_forward_partials_equal_autograd(order, seed, partials):
    """Same maths, other AD mode: equal to round-off (1e-12 relative, float64); the
    analytic first step (``partials="analytic"``, the default) and the forward-mode
    reference (``"jvp"``) both."""
    plant = GeExamplePlant() if order == 2 else GeThirdOrderPlant()
    ctrl = AdaptiveBackstepping(plant, per_dim=2, box=1.0, c_z=0.05, partials=partials,
                                compensate=[True, False, True, True, False],
                                use_nn=[True, True, False, True, True])
    sig = _random_signals(ctrl, seed)
    got = ctrl.design(*sig[:3], sig[3], *sig[4:])
    want = autograd_design(ctrl, *sig[:3], sig[3], *sig[4:])
    for key in ("alpha", "k", "omega"):
        torch.testing.assert_close(got[key], want[key], rtol=1e-12, atol=1e-12)
    for a, b in zip(got["dalpha_dx"], want["dalpha_dx"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    for a, b in zip(got["dW"], want["dW"], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert float(got["omega"].abs().max()) > 1e-3  # a non-trivial check


def test_closed_loop_step_is_traced_and_equals_eager():
    """The loop now steps traced (the simulator's default); the traced run equals the
    eager one (the simulator's trace check is 1e-12 relative on one step; over 20 steps
    the two runs agree to round-off)."""
    plant = GeExamplePlant()
    ctrl = AdaptiveBackstepping(plant, per_dim=2, compensate=[True, False],
                                use_nn=[True, False])
    ref = SineReference([0.5, 0.5], [1.0, 0.5], order=2)
    runs = {}
    for mode in ("trace", False):
        loop = backstepping_loop(plant, ctrl, ref)
        runs[mode] = simulate(loop, (0.0, 0.04), 2e-3, batch=2, record_every=5,
                              initial_history=plant.history_function("plant"),
                              compile=mode)
    assert runs["trace"].timings["traced"] == 1.0
    for name in ("plant.x", "ctrl.u", "ctrl.W2", "ctrl.I"):
        torch.testing.assert_close(runs["trace"][name], runs[False][name], rtol=1e-10,
                                   atol=1e-12)


def test_analytic_partials_with_state_dependent_bounds():
    """User callables for every bound (``rho_11`` and ``gbar_1`` depend on x_1): the
    analytic first step differentiates them by jvp, equal to autograd to 1e-12."""
    plant = GeExamplePlant()
    bounds = DelayBounds(gbar=[lambda xb: 1.0 + xb[..., 0] ** 2 + 0.1 * torch.sin(xb[..., 0]) ** 2,
                               4.0],
                         g0=[1.0, 2.0],
                         rho=[[lambda xb: 0.2 + 0.1 * xb[..., 0] ** 2],
                              [0.0, lambda xb: 0.2 + 0.05 * torch.cos(xb[..., 0]) ** 2]])
    ctrl = AdaptiveBackstepping(plant, bounds, per_dim=2, c_z=0.05)
    sig = _random_signals(ctrl, 3)
    got = ctrl.design(*sig[:3], sig[3], *sig[4:])
    want = autograd_design(ctrl, *sig[:3], sig[3], *sig[4:])
    for key in ("alpha", "omega"):
        torch.testing.assert_close(got[key], want[key], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(got["dalpha_dx"][0], want["dalpha_dx"][0], rtol=1e-12,
                               atol=1e-12)
