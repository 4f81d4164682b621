"""Defaults that learn: the multilayer DNN's hidden units differentiate from the default
(random, seeded) start, and stay tied from the identity start."""

from __future__ import annotations

import torch

from torchdnn.identifiers import MultilayerDNN

F64 = torch.float64


def _train(model: MultilayerDNN, steps: int = 60) -> MultilayerDNN:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(128, 2, generator=g, dtype=F64)
    u = torch.randn(128, 1, generator=g, dtype=F64)
    target = torch.stack([torch.sin(2 * x[:, 1]), x[:, 0] * x[:, 1]], -1)
    opt = torch.optim.Adam(model.parameters(), lr=0.02)
    for _ in range(steps):
        opt.zero_grad()
        (model(x, u) - target).pow(2).mean().backward()
        opt.step()
    return model


def _distinct_units(model: MultilayerDNN) -> int:
    rows = torch.unique(model.V1.detach(), dim=0)
    return rows.shape[0]


def test_hidden_units_differentiate_from_the_default_start():
    model = _train(MultilayerDNN(2, 1, k=32, A=-1.0, dtype=F64))
    assert _distinct_units(model) == 32
    # the features span more than the 2 directions an identity start can reach
    x = torch.randn(256, 2, dtype=F64)
    s = torch.linalg.svdvals(model.features(x))
    assert int((s > 1e-6 * s[0]).sum()) >= 16


def test_identity_start_is_kept_as_an_option_and_its_padding_stays_tied():
    model = MultilayerDNN(2, 1, k=32, A=-1.0, V_init="identity", dtype=F64)
    assert torch.equal(model.V1[:2], torch.eye(2, dtype=F64))
    _train(model)
    # rows 2..31 start equal (zero) and get identical gradients: they never differentiate
    # (equal to round-off: BLAS may sum the tied rows in different orders)
    pad = model.V1.detach()[2:]
    assert float(pad.abs().max()) > 1e-3  # they did move...
    assert float((pad - pad[0]).abs().max()) < 1e-12 * float(pad.abs().max())  # ...together


def test_default_start_is_seeded_and_scaled():
    a = MultilayerDNN(3, 1, k=200, dtype=F64)
    b = MultilayerDNN(3, 1, k=200, dtype=F64)
    c = MultilayerDNN(3, 1, k=200, seed=1, dtype=F64)
    assert torch.equal(a.V1, b.V1) and not torch.equal(a.V1, c.V1)
    # V_scale * N(0, 1) / sqrt(n): row norms ~ V_scale (sampling error ~ 1/sqrt(2 k n))
    assert abs(float(a.V1.detach().pow(2).sum(-1).mean()) - 1.0) < 0.15
    d = MultilayerDNN(3, 1, k=200, V_scale=0.1, dtype=F64)
    assert torch.allclose(d.V1, 0.1 * a.V1, rtol=1e-15, atol=0)
