"""DNN observer (book 6.36) and its learning law 6.45 with the Riccati pair 6.43-6.44."""

from __future__ import annotations

import pytest
import torch

from torchdnn.identifiers.activations import Sigmoid
from torchdnn.laws.monitoring import rise_fraction
from torchdnn.linalg import RiccatiError, riccati_residual
from torchdnn.observers import (
    DNNObserver,
    MeasurementNoise,
    ObserverLaw,
    observer_riccati,
    observer_wiring,
    pseudo_inverse,
)
from torchdnn.plants.base import Plant
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import RandomSteps

A_M = [[-3.0, 1.0], [-1.0, -3.0]]
W_M = [[0.5, -0.3], [0.2, 0.4]]
C1 = [[1.0, 0.0]]
L1 = [4.0, 2.0]


class MatchedPlant(Plant):
    """``x' = A x + W* sigma(x)``: exactly the structure of the observer (no input)."""

    n, m = 2, 0
    x0_default = (1.0, -0.5)

    def __init__(self, x0=None):
        super().__init__(x0)
        self.register_buffer("Am", torch.tensor(A_M, dtype=torch.float64))
        self.register_buffer("W", torch.tensor(W_M, dtype=torch.float64))
        self.s = Sigmoid(2.0, 2.0, 1.0)

    def equations(self, t, x, u):
        return x @ self.Am.T + self.s(x) @ self.W.T


def make_observer(L2=None, h=None, k=None, noise=False):
    return DNNObserver(2, C1, A=A_M, L1=L1, L2=L2, h=h, k=k, input_mode="none", W1=W_M,
                       x_hat0=[0.0, 0.0], noise=noise)


def matched_run(*, L2=None, h=None, law=True, noise=0.0, t_end=8.0, dt=0.02, seed=1,
                k=None, design=None):
    obs = make_observer(L2, h, k, noise > 0)
    comps = {"plant": MatchedPlant(), "obs": obs}
    kw = {"noise": "nz"} if noise > 0 else {}
    if law:
        design = design or observer_riccati(obs, Lambda_d=0.3)
        comps["law"] = ObserverLaw(obs, design, K1=1.0, learn_hidden=False)
        kw |= {"law": "law", "weights": obs.weight_names}
    wiring = observer_wiring(**kw)
    if noise > 0:
        comps["gen"] = RandomSteps(1, 0.05, t_end + 1.0, -noise, noise, seed=seed)
        comps["nz"] = MeasurementNoise(1, 0.02)
        wiring["nz.r"] = "gen.value"
    tr = simulate(ClosedLoop(comps, wiring), (0.0, t_end), dt, method="rk4", record_every=5,
                  progress=False)
    err = (tr["obs.x_hat"][:, 0] - tr["plant.x"][:, 0]).norm(dim=-1)
    return tr, err


# ---------------------------------------------------------------- exact matching, no noise
@pytest.mark.parametrize("L2, h", [(None, None), ([0.2, 0.2], 0.1)],
                         ids=["luenberger", "delay_term"])
def test_matched_plant_error_below_1e_3_and_V_non_increasing(L2, h):
    tr, err = matched_run(L2=L2, h=h)
    # Remark 6.7: Delta -> 0. Error starts at |x0| = 1.1; A1 has eigenvalues ~ -5 so after
    # 8 s it is ~1e-13; 1e-3 is the threshold.
    assert float(err[tr.t >= 6.0].max()) < 1e-3
    V = tr["law.V"][:, 0]
    # Theorem 6.1 with beta = 0: V non-increasing. Tolerance 1e-9 of max V: RK4 error at
    # dt = 0.02 s on this smooth run is far below; the first h s are skipped (the
    # Krasovskii integral of 6.48 fills from t0 and its initial-history part is omitted).
    assert rise_fraction(tr.t, V, rtol=1e-9, t_min=h or 0.0) == 0.0
    assert float(V[-1]) < 1e-3 * float(V[0])


def test_plain_luenberger_without_learning_converges_and_its_V_decreases():
    tr, err = matched_run(law=False)
    assert float(err[tr.t >= 6.0].max()) < 1e-3
    # fixed W = W*, L2 = 0: V = Delta^T P Delta with P of 6.43 satisfies
    # V' <= Delta^T (A1^T P + P A1 + P Wbar P + Lam_sigma) Delta <= -Delta^T Q0 Delta
    P = observer_riccati(make_observer()).P
    obs = DNNObserver(2, C1, A=A_M, L1=L1, input_mode="none", W1=W_M, x_hat0=[0.0, 0.0], P=P)
    tr = simulate(ClosedLoop({"plant": MatchedPlant(), "obs": obs}, observer_wiring()),
                  (0.0, 4.0), 0.02, method="rk4", record_every=5, progress=False)
    V = tr["obs.V"][:, 0]
    assert rise_fraction(tr.t, V, rtol=1e-9) == 0.0  # tolerance: RK4 round-off level
    assert float(V[-1]) < 1e-6 * float(V[0])
    with pytest.raises(ValueError, match="P: expected a symmetric positive definite"):
        DNNObserver(2, C1, input_mode="none", P=[[1.0, 2.0], [2.0, 1.0]])


def test_multilayer_with_fixed_identity_hidden_layer_equals_single_layer():
    # Remark 6.4: V1 = V2 = I is the single layer; k = n with V1 = I kept fixed and the
    # same P, P2 must give the same trajectory (to round-off). (The multilayer design
    # itself is more conservative: W* enters R1 twice.)
    design = observer_riccati(make_observer(), Lambda_d=0.3)
    tr1, _ = matched_run(t_end=2.0, design=design)
    trk, _ = matched_run(t_end=2.0, k=2, design=design)
    assert torch.allclose(tr1["obs.x_hat"], trk["obs.x_hat"], atol=1e-12)


# ---------------------------------------------------------------- bounded noise
def test_noise_error_bounded_and_scales_with_d():
    errs = {}
    for d in (0.02, 0.04):
        tr, err = matched_run(noise=d, t_end=10.0)
        assert torch.isfinite(err).all()
        assert float(tr["nz.xi"].abs().max()) <= d * (1 + 1e-12)  # |xi| <= d by construction
        errs[d] = float(err[tr.t >= 5.0].max())
    # bounded: same order as the noise (gain |C+| ~ 1, measured ~0.4 d)
    assert errs[0.02] < 2 * 0.02
    # the error dynamics are close to linear in the noise (same noise sequence, double
    # amplitude): measured ratio 2.00; +-20 % allows the nonlinearity of sigma and the law
    assert errs[0.04] / errs[0.02] == pytest.approx(2.0, rel=0.2)


# ---------------------------------------------------------------- the delay term
def test_delay_term_compared_on_van_der_pol():
    """Fixed weights (W1 = 0), Van der Pol from y = x1 (the estimation experiment's
    plant): the delay term (L2 = (0, 1), h = 0.2 s) lowers the RMS error of the unmeasured
    x2 after 5 s: measured 0.58 vs 0.69 (ratio 0.84)."""
    from torchdnn.plants.chaotic import ModifiedVanDerPol
    from torchdnn.studies.observers.design import ESTIMATION_DEFAULTS, input_signal

    rms = {}
    for name, L2 in (("luenberger", None), ("delay_term", [0.0, 1.0])):
        obs = DNNObserver(2, C1, 2, A=[[-1.0, 1.0], [-1.0, -1.0]], L1=L1, L2=L2,
                          h=0.2 if L2 else None, input_mode="direct", x_hat0=[0.5, 0.0])
        u = input_signal(ESTIMATION_DEFAULTS["u_amplitude"], ESTIMATION_DEFAULTS["u_frequency"])
        loop = ClosedLoop({"plant": ModifiedVanDerPol(), "u": u, "obs": obs},
                          {"plant.u": "u.value", **observer_wiring(u="u.value")})
        tr = simulate(loop, (0.0, 20.0), 0.02, method="heun", record_every=2, progress=False)
        e = tr["obs.x_hat"][:, 0, 1] - tr["plant.x"][:, 0, 1]
        rms[name] = float(e[tr.t >= 5.0].pow(2).mean().sqrt())
    assert rms["luenberger"] == pytest.approx(0.69, abs=0.03)
    assert rms["delay_term"] / rms["luenberger"] < 0.9


def test_delay_term_derivative_matches_formula():
    obs = DNNObserver(2, C1, A=A_M, L1=L1, L2=[0.3, -0.1], h=0.1, input_mode="none", W1=W_M)
    f64 = torch.float64
    x, xh = torch.tensor([[0.4, -0.2]], dtype=f64), torch.tensor([[0.1, 0.3]], dtype=f64)
    xd, xhd = torch.tensor([[0.35, -0.1]], dtype=f64), torch.tensor([[0.05, 0.2]], dtype=f64)
    hist = {"x": xd, "x_hat": xhd}

    from torchdnn.sim.component import Signals

    sig = Signals({"x": x, "x_hat": xh, "W1": obs.W1.detach()}, lambda n, tau: hist[n])
    d = obs.derivatives(torch.tensor(0.0), {"x_hat": xh}, sig)["x_hat"]
    C = torch.tensor(C1, dtype=f64)
    s = Sigmoid(2.0, 2.0, 1.0)
    expected = (xh @ torch.tensor(A_M, dtype=f64).T + s(xh) @ torch.tensor(W_M, dtype=f64).T
                + (x @ C.T - xh @ C.T) @ torch.tensor([L1], dtype=f64)
                + ((x - xd) @ C.T - (xh - xhd) @ C.T) @ torch.tensor([[0.3, -0.1]],
                                                                     dtype=f64) / 0.1)
    assert torch.allclose(d, expected, atol=1e-14)


# ---------------------------------------------------------------- Riccati pair
def test_riccati_pair_solves_its_equations():
    obs = DNNObserver(2, C1, A=A_M, L1=L1, L2=[0.2, 0.2], h=0.1, input_mode="none", W1=W_M)
    d = observer_riccati(obs, Lambda_d=0.3)
    for P, A, R, Q in ((d.P, d.A1, d.R1, d.Q1), (d.P2, obs.A, d.R2, d.Q2)):
        res = riccati_residual(P, A, R, Q)
        assert float(res.abs().max()) < 1e-9 * float(Q.abs().max())
        assert float(torch.linalg.eigvalsh(P).min()) > 0
    # A1 = A - (L1 + L2/h) C
    Lh = torch.tensor([[4.0 + 2.0], [2.0 + 2.0]], dtype=torch.float64)
    assert torch.allclose(d.A1, torch.tensor(A_M, dtype=torch.float64)
                          - Lh @ torch.tensor(C1, dtype=torch.float64))
    assert d.alpha > 0


def test_pseudo_inverse_identity():
    C = torch.tensor([[1.0, 2.0, 0.0], [0.0, 1.0, 1.0]], dtype=torch.float64)
    Cp, N = pseudo_inverse(C, 0.01)
    D = torch.tensor([0.3, -0.7, 1.1], dtype=torch.float64)
    # 6.39 with xi2 = 0: Delta = C+ (C Delta) + delta N_delta Delta
    assert torch.allclose(Cp @ (C @ D) + 0.01 * N @ D, D, atol=1e-12)


# ---------------------------------------------------------------- bad input
def test_bad_input_errors_name_the_parameter():
    with pytest.raises(ValueError, match=r"C: expected shape \(p, 2\)"):
        DNNObserver(2, [[1.0, 0.0, 0.0]], input_mode="none")
    with pytest.raises(ValueError, match="A: must be Hurwitz"):
        DNNObserver(2, C1, A=[[1.0, 0.0], [0.0, -1.0]], input_mode="none")
    with pytest.raises(ValueError, match="h: expected a positive delay"):
        DNNObserver(2, C1, L2=[0.1, 0.1], h=0.0, input_mode="none")
    with pytest.raises(ValueError, match="h: the delay term"):
        DNNObserver(2, C1, L2=[0.1, 0.1], input_mode="none")
    with pytest.raises(ValueError, match="L1: expected"):
        DNNObserver(2, C1, L1=[1.0, 2.0, 3.0], input_mode="none")
    obs = DNNObserver(2, C1, A=A_M, L1=L1, L2=[0.1, 0.1], h=0.01, input_mode="none")
    with pytest.raises(ValueError, match="h=0.01: the delay of the L2 term is shorter"):
        obs.check_step(0.02)
    loop = ClosedLoop({"plant": MatchedPlant(), "obs": obs}, observer_wiring())
    with pytest.raises(ValueError, match="shorter than one step"):
        simulate(loop, (0.0, 0.1), 0.02, progress=False)
    with pytest.raises(ValueError, match="delta: expected a small positive"):
        observer_riccati(DNNObserver(2, C1, A=A_M, L1=L1, input_mode="none"), delta=0.0)
    # infeasible pair: a large output gain with a small Lam4 makes R2 (the x_hat^T P2 Lh C
    # Delta term) too large for A: the P2 equation fails while P is solvable
    fast = DNNObserver(2, C1, A=A_M, L1=[20.0, 20.0], input_mode="none", W1=W_M)
    with pytest.raises(RiccatiError, match="P2") as info:
        observer_riccati(fast, Lambda4=1.0, Lambda_xi2=1e4)
    assert "hamiltonian_no_imaginary_eigenvalues" in info.value.conditions
    # huge nominal weights: R1 too large (the P equation fails)
    big = DNNObserver(2, C1, A=A_M, L1=L1, input_mode="none", W1=[[30.0, 0.0], [0.0, 30.0]])
    with pytest.raises(RiccatiError, match=r"for P \(6.43"):
        observer_riccati(big)
