"""Lyapunov monitoring: every on-line law outputs the V of its own proof, and
:func:`rise_fraction` measures how often V leaves the bound its theorem allows."""

from __future__ import annotations

import math

import pytest
import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.identifiers.multilayer import MultilayerDNN
from torchdnn.laws.dead_zone import DeadZoneRiccatiLaw
from torchdnn.laws.monitoring import rise_fraction
from torchdnn.laws.multilayer import MultilayerLaw
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.linalg import solve_riccati
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import SumOfSines

F64 = torch.float64
W_STAR = torch.tensor([[1.0, -0.5], [0.3, 0.8]], dtype=F64)
A2 = -2.0 * torch.eye(2, dtype=F64)


def _excitation():
    return SumOfSines([[2.0, 1.0], [1.0, 2.0]], [[0.5, 1.3], [0.9, 2.1]])


# ------------------------------------------------------------------ rise_fraction itself
def test_rise_fraction_counts_dt_weighted_rises():
    t = torch.linspace(0.0, 4.0, 5, dtype=F64)
    V = torch.tensor([4.0, 3.0, 3.5, 2.0, 2.5], dtype=F64)  # rises on 2 of the 4 steps
    assert rise_fraction(t, V) == pytest.approx(0.5)
    assert rise_fraction(t, V.flip(0).cummax(0).values.flip(0)) == 0.0  # non-increasing
    # inside the allowed ball G = [sqrt(V) - mu]_+^2 = 0: rises there do not count
    assert rise_fraction(t, V, mu=2.0) == pytest.approx(0.0)
    # mu = sqrt(3): only the rise 2.0 -> 2.5 is inside; the rise 3.0 -> 3.5 is outside
    assert rise_fraction(t, V, mu=math.sqrt(3.0)) == pytest.approx(0.25)
    assert rise_fraction(t, V, t_min=2.0) == pytest.approx(0.5)
    Vb = torch.stack([V, torch.full_like(V, 1.0)], dim=-1)  # batch: 2 rises of 8 steps
    assert rise_fraction(t, Vb) == pytest.approx(0.25)
    assert rise_fraction(t, torch.tensor([1.0, float("nan"), 0.5, 0.4, 0.3])) == 0.5
    with pytest.raises(ValueError, match="V: expected 5 records"):
        rise_fraction(t, V[:3])
    with pytest.raises(ValueError, match="mu: expected a radius"):
        rise_fraction(t, V, mu=-1.0)


# ------------------------------------------------------------------ dead-zone law's own V
def test_dead_zone_V_is_the_proof_function_and_does_not_rise():
    """Exactly matched plant (the DNN with W*), dead-zone law with ball radius mu: the
    output V is [|P^1/2 D| - mu]_+^2 + |W~|^2/K1 and is non-increasing; the Riccati
    function D^T P D + |W~|^2/K1 that the class inherited is not what it reports."""
    mu = 0.1
    plant = DNNIdentifier(2, 2, A=A2, W1=W_STAR, x_hat0=(0.5, -0.5))
    dnn = DNNIdentifier(2, 2, A=A2, x_hat0=(1.5, 0.5))
    P = solve_riccati(A2, W_STAR @ W_STAR.T, 2.0 * torch.eye(2, dtype=F64))
    law = DeadZoneRiccatiLaw(dnn, K1=20.0, P=P, W_star={"W1": W_STAR}, mu=mu)
    wiring = {"plant.u": "u.value", "dnn.u": "u.value", "law.u": "u.value",
              "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x_hat"}
    loop = ClosedLoop({"plant": plant, "dnn": dnn, "law": law, "u": _excitation()}, wiring)
    tr = simulate(loop, (0.0, 6.0), 0.02, record_every=5, progress=False)
    D = (tr["dnn.x_hat"] - tr["plant.x_hat"])[:, 0]
    W = tr["law.W1"][:, 0]
    Ph = law.P_half
    expected = ((D @ Ph).norm(dim=-1) - mu).clamp_min(0) ** 2 + \
        ((W - W_STAR) ** 2).sum((-2, -1)) / 20.0
    V = tr["law.V"][:, 0]
    torch.testing.assert_close(V, expected, rtol=1e-12, atol=1e-14)
    riccati_V = (D @ P * D).sum(-1) + ((W - W_STAR) ** 2).sum((-2, -1)) / 20.0
    assert float((riccati_V - V).abs().max()) > 1e-3  # a different function
    # d/dt [|P^1/2 D| - mu]_+^2 = 2 s D^T P D': the weight terms cancel as in the plain law,
    # leaving s (D^T (A^T P + P A) D + 2 D^T P W* s~) <= 0 for this P. Tolerance 1e-5 of
    # max V: RK4 steps across the kink of [.]_+ at the ball give a rise of 1.2e-6 of max V
    # at dt = 0.02 s (1e-17 at dt = 0.005 s).
    assert rise_fraction(tr.t, V, rtol=1e-5) == 0.0
    assert float(V[-1]) < 0.5 * float(V[0])


def test_riccati_law_V_non_increasing_exact_plant():
    plant = DNNIdentifier(2, 2, A=A2, W1=W_STAR, x_hat0=(0.5, -0.5))
    dnn = DNNIdentifier(2, 2, A=A2, x_hat0=(1.5, 0.5))
    P = solve_riccati(A2, W_STAR @ W_STAR.T, 2.0 * torch.eye(2, dtype=F64))
    law = RiccatiLaw(dnn, K1=20.0, P=P, W_star={"W1": W_STAR})
    wiring = {"plant.u": "u.value", "dnn.u": "u.value", "law.u": "u.value",
              "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x_hat"}
    loop = ClosedLoop({"plant": plant, "dnn": dnn, "law": law, "u": _excitation()}, wiring)
    tr = simulate(loop, (0.0, 6.0), 0.02, record_every=5, progress=False)
    assert rise_fraction(tr.t, tr["law.V"][:, 0], rtol=1e-6) == 0.0


# ------------------------------------------------------------------ multilayer: both forms
def _multilayer_run(form: str, V1_offset: float = 0.0, t_end: float = 6.0):
    V1s = torch.tensor([[1.0, 0.4], [-0.3, 0.8], [0.5, -0.6]], dtype=F64)
    W1s = torch.tensor([[1.0, -0.5, 0.4], [0.3, 0.8, -0.6]], dtype=F64)
    A3 = 1.5 * A2
    plant = MultilayerDNN(2, 2, k=3, A=A3, W1=W1s, V1=V1s, x_hat0=(0.5, -0.5))
    dnn = MultilayerDNN(2, 2, k=3, A=A3, W1=W1s, V1=V1s + V1_offset, x_hat0=(1.5, 0.5))
    eye = torch.eye(2, dtype=F64)
    P = solve_riccati(A3, W1s @ W1s.T, 3 * eye)
    law = MultilayerLaw(dnn, K1=20.0, L1=5.0, P=P, W_star={"W1": W1s, "V1": V1s}, form=form)
    wiring = {"plant.u": "u.value", "dnn.u": "u.value", "law.u": "u.value",
              "dnn.W1": "law.W1", "dnn.V1": "law.V1", "law.x_hat": "dnn.x_hat",
              "law.x": "plant.x_hat"}
    loop = ClosedLoop({"plant": plant, "dnn": dnn, "law": law, "u": _excitation()}, wiring)
    return simulate(loop, (0.0, t_end), 0.02, record_every=5, progress=False)


@pytest.mark.parametrize("form", ["gradient", "robust"])
def test_multilayer_V_with_nominal_weights_exact(form):
    """W(0) = W* (the nominal weights are exact, as 6.45 assumes): V of the derivation
    decreases; the robust terms (leakage to W(0) = W*) only add -tr(W~^T P M P W~ s s^T)."""
    tr = _multilayer_run(form)
    V = tr["law.V"][:, 0]
    # tolerance 1e-3 of max V: the second-order residual nu of the hidden-layer expansion
    # (measured max rise 1.0e-4 of max V for the gradient form, none for the robust form)
    assert rise_fraction(tr.t, V, rtol=1e-3) == 0.0
    assert float(V[-1]) < 0.2 * float(V[0])


def test_multilayer_robust_form_differs_and_stays_bounded():
    """Off-nominal start (V1(0) = V1* + 0.2): the robust 6.45 form differs from the plain
    gradient law, and its leakage keeps the weights closer to W(0)."""
    g = _multilayer_run("gradient", 0.2, t_end=4.0)
    r = _multilayer_run("robust", 0.2, t_end=4.0)
    W0 = g["law.W1"][0, 0]
    dg = float((g["law.W1"][-1, 0] - W0).norm())
    dr = float((r["law.W1"][-1, 0] - W0).norm())
    assert abs(dg - dr) > 1e-4
    assert dr < dg
    with pytest.raises(ValueError, match="form: expected 'gradient' or 'robust'"):
        MultilayerLaw(MultilayerDNN(2, 2, k=3), form="bp")
