"""Identifiers, observers and controllers called the torch way, and odeint training."""

from __future__ import annotations

import pytest
import torch
from torchdiffeq import odeint

from torchdnn.identifiers import RHONN, DNNIdentifier, MultilayerDNN
from torchdnn.ode import odefunc
from torchdnn.training.module import interp_linear

F64 = torch.float64


@pytest.mark.parametrize("make", [
    lambda: DNNIdentifier(2, 2, A=-2.0, W1=0.3 * torch.ones(2, 2), dtype=F64),
    lambda: DNNIdentifier(2, 2, A=-2.0, input_mode="phi", dtype=F64),
    lambda: MultilayerDNN(2, 2, k=5, A=-2.0, dtype=F64),
    lambda: RHONN(2, A=-5.0, series_parallel=False, dtype=F64),
])
def test_forward_is_the_vector_field(make):
    model = make()
    x, u = torch.randn(4, 2, dtype=F64), torch.randn(4, 2, dtype=F64)
    dx = model(x, u)
    assert dx.shape == (4, 2)
    assert torch.equal(dx, model.vector_field(x, u))  # the same code, not a second one
    # u left out is the zero input
    assert torch.allclose(model(x), model(x, torch.zeros(4, 2, dtype=F64)), atol=0, rtol=0)


def test_forward_refuses_a_mixed_dtype_naming_the_conversion():
    model = DNNIdentifier(2, 2, dtype=F64)
    with pytest.raises(TypeError, match=r"x_hat: dtype torch.float32 .*module.to"):
        model(torch.zeros(1, 2, dtype=torch.float32), torch.zeros(1, 2, dtype=torch.float32))


def _data(K=41):
    t = torch.linspace(0, 4, K, dtype=F64)
    u = torch.stack([torch.sin(t), torch.cos(2 * t)], -1)  # (K, 2)
    true = DNNIdentifier(2, 2, A=-2.0, W1=[[1.0, -0.5], [0.4, 0.8]], dtype=F64)
    x0 = torch.tensor([[0.5, -0.3]], dtype=F64)
    with torch.no_grad():
        x = odeint(odefunc(true, u, t), x0, t, method="rk4", options={"step_size": 0.05})
    return t, u, x0, x


def test_forward_training_reduces_the_loss():
    """Fit W1 on (x, u) -> dx/dt pairs by calling the module (equation-error training):
    the loss must fall by > 100x from W1 = 0 (the true W1 is reachable exactly)."""
    true = DNNIdentifier(2, 2, A=-2.0, W1=[[1.0, -0.5], [0.4, 0.8]], dtype=F64)
    x, u = torch.randn(64, 2, dtype=F64), torch.randn(64, 2, dtype=F64)
    with torch.no_grad():
        target = true(x, u)
    model = DNNIdentifier(2, 2, A=-2.0, dtype=F64)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    losses = []
    for _ in range(200):
        opt.zero_grad()
        loss = (model(x, u) - target).pow(2).mean()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 100


def test_odeint_training_reduces_the_loss():
    """Output-error training through torchdiffeq.odeint: gradients reach W1 and 30 Adam
    steps lower the free-run loss to below a quarter of its start."""
    t, u, x0, x = _data()
    model = DNNIdentifier(2, 2, A=-2.0, dtype=F64)
    f = odefunc(model, u, t)
    opt = torch.optim.Adam(model.parameters(), lr=0.1)
    losses = []
    for _ in range(30):
        opt.zero_grad()
        pred = odeint(f, x0, t, method="rk4", options={"step_size": 0.1})
        loss = (pred - x).pow(2).mean()
        loss.backward()
        assert model.W1.grad is not None and float(model.W1.grad.abs().sum()) > 0
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 4


def test_sampled_input_is_the_library_linear_interpolation():
    t, u, _, _ = _data()
    f = odefunc(DNNIdentifier(2, 2, dtype=F64), u, t)
    period = float(t[1] - t[0])
    for s in (0.0, 0.013, 1.05, 2.5, 3.99, 4.0, 7.0, -1.0):
        ours = f.u(torch.tensor(s, dtype=F64))
        lib = interp_linear(u.unsqueeze(0), period, torch.tensor(s - float(t[0]), dtype=F64))[0]
        assert torch.allclose(ours, lib, rtol=0, atol=1e-14), s
    hold = odefunc(DNNIdentifier(2, 2, dtype=F64), u, t, interpolation="hold")
    assert torch.equal(hold.u(torch.tensor(1.05, dtype=F64)), u[10])


def test_odefunc_reproduces_the_library_free_run():
    """load_model's reported fit integrates rk4 with linear inputs: odefunc + odeint gives
    the same prediction (to round-off: the same arithmetic in another order)."""
    from torchdnn.training.module import integrate

    t, u, x0, _ = _data()
    model = DNNIdentifier(2, 2, A=-2.0, W1=[[0.5, -0.2], [0.1, 0.3]], dtype=F64)
    period = float(t[1] - t[0])
    ub = torch.stack([u, 0.5 * u], 1)  # (K, B=2, m)
    x0b = torch.cat([x0, -x0])
    with torch.no_grad():
        lib = integrate(model, x0b, ub.transpose(0, 1), period, method="rk4", substeps=2)
        ours = odeint(odefunc(model, ub, t), x0b, t, method="rk4",
                      options={"step_size": period / 2})
    assert torch.allclose(ours.transpose(0, 1), lib, rtol=0, atol=1e-12)


def test_callable_input_and_batched_samples():
    model = DNNIdentifier(2, 2, A=-1.0, dtype=F64)
    x0 = torch.zeros(3, 2, dtype=F64)
    t = torch.linspace(0, 1, 11, dtype=F64)
    a = odeint(odefunc(model, lambda s: torch.ones(2, dtype=F64)), x0, t, method="rk4")
    b = odeint(odefunc(model, torch.ones(11, 3, 2, dtype=F64), t), x0, t, method="rk4")
    assert a.shape == (11, 3, 2)
    assert torch.allclose(a, b, rtol=0, atol=1e-15)
    # x' = -x + 1 from 0: 1 - e^{-t}
    assert torch.allclose(a[-1], (1 - torch.exp(-t[-1])).expand(3, 2), atol=1e-5)


def test_odefunc_refuses_bad_input():
    model = DNNIdentifier(2, 2, dtype=F64)
    with pytest.raises(ValueError, match="t: sampled u needs"):
        odefunc(model, torch.zeros(5, 2, dtype=F64))
    with pytest.raises(ValueError, match=r"t: expected shape \(5,\)"):
        odefunc(model, torch.zeros(5, 2, dtype=F64), torch.zeros(4))
    with pytest.raises(ValueError, match="interpolation"):
        odefunc(model, None, interpolation="cubic")


def test_components_are_callable():
    """An observer and a controller called outside a loop: (derivatives, outputs)."""
    from torchdnn.control import PIDController
    from torchdnn.observers import DNNObserver

    obs = DNNObserver(2, [[1.0, 0.0]], 2, A=-3.0, L1=[[2.0], [1.0]])
    x_hat = torch.tensor([[0.1, 0.2]], dtype=F64)
    x = torch.tensor([[0.3, -0.1]], dtype=F64)
    d, out = obs(0.0, {"x_hat": x_hat}, {"x": x, "x_hat": x_hat})
    assert d["x_hat"].shape == (1, 2)
    assert torch.allclose(out["e"], (x_hat - x)[:, :1])
    pid = PIDController(2, Kp=2.0)
    x = torch.tensor([[1.0, -1.0]], dtype=F64)
    d, out = pid(0.0, None, {"x": x, "x_ref": torch.zeros(1, 2, dtype=F64)})
    assert torch.allclose(out["u"], -2.0 * x)
    assert torch.equal(d["integral"], x)
