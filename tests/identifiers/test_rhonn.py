"""RHONN identifier (Ricalde eqs. 1-4, 34) and the robust law (13) with its variants."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.identifiers.rhonn import RHONN, HighOrderTerms, first_order_terms, ricalde_terms
from torchdnn.laws.projection import SigmaModificationLaw, sigma_modification
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.sim import ClosedLoop, simulate

D64 = torch.float64


def test_ricalde_terms_values_at_known_point():
    x = torch.tensor([[0.5, -1.0]], dtype=D64)
    t1, t2 = math.tanh(0.5), math.tanh(-1.0)
    expected = [t1, t2, t1 * t2, t1**2, t2**2, t1**2 * t2**2, t1**3, t2**3, t1**3 * t2**3,
                t1**4, t2**4, t1**4 * t2**4]
    z = HighOrderTerms(ricalde_terms(), "tanh")(x)
    assert z.shape == (1, 12)
    assert torch.allclose(z[0], torch.tensor(expected, dtype=D64), atol=1e-15, rtol=0)


def test_general_terms_logistic_and_powers():
    # S(x) = 1/(1+exp(-2x)) + 0.1, terms S1^2 S3, S2, S1 S2^3 S3 (n = 3)
    h = HighOrderTerms([{0: 2, 2: 1}, [(1, 1)], {0: 1, 1: 3, 2: 1}],
                       {"name": "logistic", "beta": 2.0, "eps": 0.1})
    x = torch.tensor([[0.3, -0.7, 1.2], [0.0, 0.0, 0.0]], dtype=D64)
    S = 1 / (1 + torch.exp(-2 * x)) + 0.1
    ref = torch.stack([S[:, 0] ** 2 * S[:, 2], S[:, 1], S[:, 0] * S[:, 1] ** 3 * S[:, 2]], -1)
    assert torch.allclose(h(x), ref, atol=1e-15)
    assert h.n == 3 and h.L == 3


@pytest.mark.parametrize("bad", [[], [{}], [{0: 0}], [{-1: 1}], [{0: 1.5}]])
def test_invalid_terms_rejected(bad):
    with pytest.raises(ValueError, match="index_sets"):
        HighOrderTerms(bad)


def test_rhonn_vector_field_shared_and_batched_weights():
    torch.manual_seed(0)
    net = RHONN(2, A=-5.0)
    W = torch.randn(2, 12, dtype=D64)
    x_hat, x, u = (torch.randn(4, 2, dtype=D64) for _ in range(3))
    z = net.features(x_hat, x)
    ref = -5.0 * x_hat + z @ W.T + u
    assert torch.allclose(net.vector_field(x_hat, u, x, W), ref, atol=1e-14)
    assert torch.allclose(net.vector_field(x_hat, u, x, W.expand(4, 2, 12)), ref, atol=1e-14)
    net.load_weights({"W": W.expand(4, 2, 12)}, sample=2)
    assert torch.equal(net.W.detach(), W)
    with pytest.raises(ValueError, match="W"):
        net.load_weights({"W": torch.zeros(2, 5)})
    assert RHONN(3).L == 3 and first_order_terms(3) == [{0: 1}, {1: 1}, {2: 1}]


def test_invalid_A_rejected():
    with pytest.raises(ValueError, match="A"):
        RHONN(2, A=1.0)


def _integrate_law(mode, sigma, steps=4000, dt=1e-3, g=(10.0, 0.0, 0.0)):
    """Weights under a constant outward gradient G (|G| = gamma |e||z| = 250)."""
    gamma, w_max = 25.0, 5.0
    W = torch.tensor([[[4.0, 0.0, 0.0]]], dtype=D64)
    G = gamma * torch.tensor([[list(g)]], dtype=D64)
    norms = []
    for _ in range(steps):
        W = W + dt * sigma_modification(W, G, gamma=gamma, w_max=w_max, sigma=sigma, mode=mode)
        norms.append(float(W.norm(dim=-1).max()))
    return max(norms)


def test_switching_law_keeps_weights_bounded_and_unmodified_law_drifts():
    # W' = 250 - 125 w beyond w_max: the equilibrium |e||z|/sigma = 2 lies inside the
    # ball, so the row norm chatters at w_max (at most one Euler step, 0.25, above it)
    assert _integrate_law("switching", sigma=5.0) <= 5.0 + 1e-3 * 250 + 1e-9
    # continuous leakage: equilibrium 125 (w/5 - 1) w = 250, w = (5 + sqrt(65)) / 2
    assert _integrate_law("continuous", sigma=5.0) == pytest.approx((5 + 65**0.5) / 2,
                                                                   rel=1e-3)
    # without the modification (law 12) the weight drifts: 4 + 250 * 4 s
    assert _integrate_law("switching", sigma=0.0) == pytest.approx(1004.0, rel=1e-9)


def test_smooth_projection_stays_in_outer_ball():
    assert _integrate_law("projection", sigma=0.0) <= 5.0 * 1.1 + 1e-6
    # tangential gradients are not projected away
    W = torch.tensor([[[6.0, 0.0]]], dtype=D64)
    G = torch.tensor([[[0.0, 3.0]]], dtype=D64)
    out = sigma_modification(W, G, gamma=1.0, w_max=5.0, sigma=0.0, mode="projection")
    assert torch.equal(out, G)


def _ident_loop(mode="switching", x0=None):
    plant = ModifiedVanDerPol(x0=x0)
    net = RHONN(2, A=-5.0)
    law = SigmaModificationLaw(net, gamma=25.0, w_max=5.0, sigma=5.0, mode=mode)
    return ClosedLoop({"plant": plant, "rhonn": net, "law": law},
                      {"rhonn.x": "plant.x", "rhonn.W": "law.W", "law.x_hat": "rhonn.x_hat",
                       "law.x": "plant.x"})


@pytest.mark.parametrize("mode", ["switching", "projection"])
def test_identification_of_van_der_pol(mode):
    tr = simulate(_ident_loop(mode), (0.0, 5.0), 2e-3, method="euler", record_every=25,
                  progress=False)
    e = (tr["rhonn.x_hat"] - tr["plant.x"])[:, 0].norm(dim=-1)
    t = tr.t
    # the error shrinks (about 0.45 at its first peak, about 0.35 in the last second)
    assert float(e[t >= 4.0].max()) < float(e[t <= 1.5].max())
    assert float(e[t >= 4.0].max()) < 0.6
    assert float(tr["law.W"].norm(dim=-1).max()) <= 5.0 * 1.1 + 0.05
    assert float(tr["law.V_e"][-1, 0]) == pytest.approx(0.5 * float(e[-1]) ** 2, rel=1e-9)


def test_law_batch_equals_single_runs():
    x0s = torch.tensor([[0.0, 0.5], [1.0, -1.0], [-2.0, 0.3]], dtype=D64)
    loop = _ident_loop()
    batched = simulate(loop, (0.0, 1.0), 2e-3, method="euler", batch=3, record_every=50,
                       overrides={"plant.x": x0s}, progress=False)
    for i in range(3):
        single = simulate(_ident_loop(x0=x0s[i]), (0.0, 1.0), 2e-3, method="euler",
                          record_every=50, progress=False)
        assert torch.allclose(batched["law.W"][:, i], single["law.W"][:, 0], atol=1e-12)


def test_law_drives_dnn_identifier_W1():
    from torchdnn.identifiers.dnn import DNNIdentifier

    dnn = DNNIdentifier(2, 2, A=-5.0, series_parallel=True)
    law = SigmaModificationLaw(dnn, gamma=25.0)
    assert law.weight == "W1" and law.state_shapes == {"W1": (2, 2)}
    loop = ClosedLoop({"plant": ModifiedVanDerPol(), "dnn": dnn, "law": law},
                      {"dnn.x": "plant.x", "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat",
                       "law.x": "plant.x"})
    tr = simulate(loop, (0.0, 1.0), 2e-3, method="euler", record_every=50, progress=False)
    assert tr.status == "ok" and float(tr["law.W1"].abs().max()) > 0
