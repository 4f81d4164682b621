"""Identifiers: multilayer DNN, RBF networks, config builder."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.factory import build_identifier, build_law
from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.identifiers.rbf import RBFNetwork, grid_centres
from torchdnn.laws.sliding_mode import SlidingModeLaw

F64 = torch.float64


def test_multilayer_with_identity_hidden_layer_equals_single_layer():
    torch.manual_seed(0)
    W1, W2 = torch.randn(3, 3, dtype=F64), torch.randn(3, 3, dtype=F64)
    single = DNNIdentifier(3, 3, A=-2.0, input_mode="phi", W1=W1, W2=W2)
    multi = MultilayerDNN(3, 3, A=-2.0, input_mode="phi", W1=W1, W2=W2, V_init="identity")
    x_hat, u = torch.randn(5, 3, dtype=F64), torch.randn(5, 3, dtype=F64)
    torch.testing.assert_close(multi.vector_field(x_hat, u), single.vector_field(x_hat, u))


def test_multilayer_per_sample_weights_and_formula():
    torch.manual_seed(1)
    m = MultilayerDNN(2, 1, k=4, A=[-1.0, -3.0], input_mode="direct",
                      input_matrix=[[0.0], [1.0]], W1=torch.randn(2, 4), V1=torch.randn(4, 2))
    x_hat, u = torch.randn(3, 2, dtype=F64), torch.randn(3, 1, dtype=F64)
    expected = x_hat * torch.tensor([-1.0, -3.0], dtype=F64) + \
        (m.W1 @ m.sigma(m.V1 @ x_hat.T)).T + u * torch.tensor([0.0, 1.0], dtype=F64)
    torch.testing.assert_close(m.vector_field(x_hat, u), expected)
    Wb, Vb = m.W1.expand(3, 2, 4), m.V1.expand(3, 4, 2)
    torch.testing.assert_close(m.vector_field(x_hat, u, W1=Wb, V1=Vb), expected)
    assert m.input_names == ("u", "W1", "V1")


def test_multilayer_load_weights_and_errors():
    m = MultilayerDNN(2, input_mode="none", k=3)
    W = torch.arange(6.0, dtype=F64).reshape(1, 2, 3)
    m.load_weights({"W1": W})
    torch.testing.assert_close(m.W1.detach(), W[0])
    with pytest.raises(ValueError, match="V1: expected shape"):
        m.load_weights({"V1": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match="A"):
        m.load_weights({"A": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match="W2"):
        MultilayerDNN(2, 2, input_mode="phi", W2=torch.zeros(2, 3))
    with pytest.raises(ValueError, match="x: a series-parallel"):
        MultilayerDNN(2, input_mode="none", series_parallel=True).vector_field(
            torch.zeros(1, 2, dtype=F64))


def test_grid_centres_layout():
    c = grid_centres([-1.0, 0.0], [1.0, 2.0], [3, 2])
    assert c.shape == (6, 2)
    assert c[:2].tolist() == [[-1.0, 0.0], [-1.0, 2.0]]  # last dimension fastest
    assert c[-1].tolist() == [1.0, 2.0]
    assert grid_centres(0.0, 1.0, 1, dim=2).tolist() == [[0.5, 0.5]]
    with pytest.raises(ValueError, match="per_dim"):
        grid_centres([0.0], [1.0], [0])


def test_rbf_basis_values_and_approximation():
    spacing = 2 * math.pi / 14
    net = RBFNetwork.on_grid([-math.pi], [math.pi], [15], widths=2 * spacing)
    Z = net.centres[:1].clone()
    assert float(net.basis(Z)[0, 0]) == pytest.approx(1.0)
    eta = float(net.widths[0])
    d = net.centres[1, 0] - net.centres[0, 0]
    assert float(net.basis(Z)[0, 1]) == pytest.approx(math.exp(-float(d) ** 2 / eta**2))
    # least-squares fit of sin on the box: the RBF expansion approximates it closely
    z = torch.linspace(-math.pi, math.pi, 200, dtype=F64).unsqueeze(-1)
    S = net.basis(z)
    W = torch.linalg.lstsq(S, torch.sin(z)).solution
    with torch.no_grad():
        net.W.copy_(W)
    err = (net(z) - torch.sin(z)).abs().max().detach()
    assert float(err) < 0.01  # measured 0.007 (width = 2 grid spacings, 15 centres)
    Wb = W.expand(200, *W.shape)
    torch.testing.assert_close(net(z, Wb), net(z))
    with pytest.raises(ValueError, match="widths"):
        RBFNetwork([[0.0]], widths=-1.0)


def test_rbf_gradient_training_float32():
    net = RBFNetwork(grid_centres([-1.0], [1.0], [7]), widths=0.4).float()
    z = torch.linspace(-1, 1, 50, dtype=torch.float32).unsqueeze(-1)
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    for _ in range(200):
        opt.zero_grad()
        loss = (net(z) - z**2).pow(2).mean()
        loss.backward()
        opt.step()
    assert net(z).dtype == torch.float32
    assert float(loss.detach()) < 1e-3


def test_config_builds_each_identifier_and_law():
    dnn = build_identifier({"type": "dnn", "n": 3, "m": 3, "A": -8.0,
                            "sigma": {"name": "sigmoid", "a": 2.0, "b": 2.0, "c": 0.5}})
    assert isinstance(dnn, DNNIdentifier) and float(dnn.A[0, 0]) == -8.0
    law = build_law({"type": "sliding_mode", "P": 20.0, "tau": 0.01}, dnn)
    assert isinstance(law, SlidingModeLaw)
    ml = build_identifier({"type": "multilayer", "n": 2, "k": 5, "input_mode": "none"})
    assert ml.W1.shape == (2, 5)
    rbf = build_identifier({"type": "rbf", "grid": {"low": [-1, -1], "high": [1, 1],
                                                    "per_dim": [3, 4]}, "q": 2})
    assert rbf.centres.shape == (12, 2) and rbf.W.shape == (12, 2)
    with pytest.raises(ValueError, match="identifier.type"):
        build_identifier({"type": "nope"})
    with pytest.raises(ValueError, match="missing key 'type'"):
        build_identifier({"n": 2})
    with pytest.raises(ValueError, match="identifier \\(dnn\\)"):
        build_identifier({"type": "dnn", "n": 2, "bogus": 1})
    with pytest.raises(ValueError, match="A: must be Hurwitz"):
        build_identifier({"type": "dnn", "n": 2, "input_mode": "none", "A": 1.0})
