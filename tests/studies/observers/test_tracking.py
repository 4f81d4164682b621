"""Observer-based tracking (book 6.2.5): weight-dependent Riccati 6.75, local optimal
control 6.81 and the gradient scheme 6.77-6.79; the ch. 7 `riccati` option."""

from __future__ import annotations

import pytest
import torch

from torchdnn.control.differential_riccati import DifferentialRiccati
from torchdnn.control.observer_tracking import (
    ObserverTracker,
    StableDifferentialRiccati,
    WeightedRiccatiTerms,
    WeightRiccatiTerms,
    spd_report,
)
from torchdnn.linalg import riccati_residual, solve_riccati
from torchdnn.observers import DNNObserver
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.studies.observers.tracking import TRACKING_DEFAULTS, observer_tracking_loop

F64 = torch.float64


def test_weight_riccati_terms_formula():
    obs = DNNObserver(2, [[1.0, 0.0]], 2, A=-3.0, input_mode="direct")
    terms = WeightRiccatiTerms(obs, Lambda=4.0, Q=0.5)
    W1 = torch.tensor([[[1.0, 2.0], [0.0, -1.0]]], dtype=F64)
    R, Q = terms.terms(W1)
    # R_t = W1 Lam^-1 W1^T + Lam^-1 + B B^T with B = I, Lam = 4 I
    expected = W1[0] @ W1[0].T / 4.0 + 0.25 * torch.eye(2, dtype=F64) + torch.eye(2, dtype=F64)
    torch.testing.assert_close(R[0], expected, rtol=0, atol=1e-15)
    # Q_t = 2 Lam_sigma + Q, Lam_sigma = l_sigma^2 I = 1 for 2/(1+exp(-2x)) - 1
    torch.testing.assert_close(Q[0], 2.5 * torch.eye(2, dtype=F64), rtol=0, atol=1e-15)


def _riccati_run(cls, P0_scale: float, t_end: float = 2.0):
    A = torch.tensor([[-3.0, 1.0], [-1.0, -3.0]], dtype=F64)
    R, Q = 1.1 * torch.eye(2, dtype=F64), 2.5 * torch.eye(2, dtype=F64)
    Ps = solve_riccati(A, R, Q)
    dre = cls(A, R, Q, P0=P0_scale * Ps)
    tr = simulate(ClosedLoop({"dre": dre}), (0.0, t_end), 0.01, record_every=10,
                  progress=False, on_divergence="return")
    return tr, Ps


def test_book_6_75_repels_and_the_stable_variant_attracts():
    # A + R P* has eigenvalues -2.5 +- 1j: the book's forward 6.75 amplifies a 1 % error
    # like exp(5 t); the sign-reversed variant damps it like exp(-5 t)
    tr_book, Ps = _riccati_run(DifferentialRiccati, 0.99)
    tr_stab, _ = _riccati_run(StableDifferentialRiccati, 0.99)
    assert tr_book.status == "diverged" or float(
        torch.linalg.eigvalsh(tr_book["dre.P"][-1, 0])[0]) < 0
    err = float((tr_stab["dre.P"][-1, 0] - Ps).abs().max())
    assert err < 0.01 * float(Ps.abs().max()) * 1e-3  # 1 % * exp(-10) ~ 5e-7 relative
    # exact start: both stay at the algebraic solution (residual ~ round-off)
    tr0, _ = _riccati_run(StableDifferentialRiccati, 1.0)
    A = torch.tensor([[-3.0, 1.0], [-1.0, -3.0]], dtype=F64)
    res = riccati_residual(tr0["dre.P"][-1, 0], A, 1.1 * torch.eye(2, dtype=F64),
                           2.5 * torch.eye(2, dtype=F64))
    assert float(res.abs().max()) < 1e-12


def test_constrained_local_optimal_is_the_clipped_minimiser():
    """6.77-6.79 from u_0 = 0 with tau0 = 1 / (2 Rc) for Rc = rc I: the first projected
    step lands on Pi(u_free); the box projection of the isotropic QP minimiser is exact."""
    obs = DNNObserver(2, [[1.0, 0.0]], 2, A=[[-3.0, 1.0], [-1.0, -3.0]], input_mode="direct")
    P = torch.tensor([[0.5, 0.1], [0.1, 0.4]], dtype=F64)
    free = ObserverTracker(obs, Rc=0.1, P=P)
    box = ObserverTracker(obs, Rc=0.1, P=P, u_bounds=(-1.0, 1.0), qp_iters=20)
    sig = {"x_hat": torch.tensor([[0.3, -0.8], [0.05, 0.02]], dtype=F64),
           "W1": torch.zeros(2, 2, dtype=F64),
           "x_ref": torch.tensor([[0.0, 0.4], [0.0, 0.0]], dtype=F64),
           "dx_ref": torch.tensor([[0.1, 0.0], [0.0, 0.0]], dtype=F64), "P": P}
    from torchdnn.sim.component import Signals

    t = torch.tensor(0.0, dtype=F64)
    f = free.outputs(t, {}, Signals(sig))
    b = box.outputs(t, {}, Signals(sig))
    # u2 = -Rc^-1 B^T P (x_hat - x_ref) (6.81), B = I
    D = sig["x_hat"] - sig["x_ref"]
    torch.testing.assert_close(f["u2"], -(D @ P) / 0.1, rtol=0, atol=1e-12)
    torch.testing.assert_close(b["u"], f["u"].clamp(-1.0, 1.0), rtol=0, atol=1e-12)
    assert float(b["u"].abs().max()) <= 1.0 + 1e-12


@pytest.fixture(scope="module")
def tracking_runs():
    cfg = dict(TRACKING_DEFAULTS, t_end=8.0, W_nominal_scale=1.0)
    out = {}
    for name, kw in (("algebraic", {"riccati": "algebraic"}),
                     ("stable", {"riccati": "differential_stable"}),
                     ("book", {"riccati": "differential"}),
                     ("constrained", {"riccati": "differential_stable",
                                      "u_bounds": (-3.0, 3.0)})):
        loop = observer_tracking_loop(cfg, **kw)
        out[name] = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                             record_every=cfg["record_every"], progress=False,
                             on_divergence="return")
    return out


def test_observer_tracking_matched_plant_tracks(tracking_runs):
    """Matched plant, exact nominal weights, only y = x1 measured: tracking error after
    4 s below 5e-3 (measured 1.1e-3 over 12 s; the estimate converges like exp(-2.5 t))."""
    for name in ("algebraic", "stable", "constrained"):
        tr = tracking_runs[name]
        assert tr.status == "ok"
        sel = tr.t >= 4.0
        e = (tr["plant.x"][:, 0] - tr["ref.x"][:, 0])[sel].norm(dim=-1)
        assert float(e.max()) < 5e-3, name
    assert float(tracking_runs["constrained"]["sat.u"].abs().max()) <= 3.0 + 1e-9
    assert float(tracking_runs["constrained"]["ctl.u"].abs().max()) <= 3.0 + 1e-9


def test_Pc_stays_spd_with_the_stable_variant_and_not_with_the_book_sign(tracking_runs):
    rep = spd_report(tracking_runs["stable"]["dre.P"][:, 0])
    assert rep["min_eigenvalue"] > 0.4  # P_c(0) = 0.4545 I; measured min 0.4576
    assert rep["max_relative_asymmetry"] < 1e-12
    # the weights move (W1 learns), R_t changes and the book's forward 6.75 repels
    book = spd_report(tracking_runs["book"]["dre.P"][:, 0])
    assert book["min_eigenvalue"] < 0


def test_ch7_tracking_riccati_option():
    from torchdnn.control.reference import circle_reference
    from torchdnn.plants import Lorenz
    from torchdnn.studies.tracking.loops import neuro_tracking_loop

    loop = neuro_tracking_loop(Lorenz(x0=[10.0, 10.0, 10.0]), circle_reference(3, held=(50.0,)),
                               x_hat0=[1.0, -5.0, 0.0], law_boundary=0.05,
                               riccati="differential_stable")
    tr = simulate(loop, (0.0, 0.5), 2.5e-3, method="heun", record_every=4, progress=False)
    rep = spd_report(tr["dre.P"][:, 0])
    # P_c(0) = the algebraic P = diag(0.0627...) of the ch. 7 compensator
    torch.testing.assert_close(tr["dre.P"][0, 0], loop.blocks["comp"].P, rtol=0, atol=1e-15)
    assert rep["min_eigenvalue"] > 0.05 and rep["max_relative_asymmetry"] < 1e-12
    assert isinstance(loop.blocks["pc_terms"], WeightedRiccatiTerms)
    with pytest.raises(ValueError, match="riccati: expected 'algebraic'"):
        neuro_tracking_loop(Lorenz(), circle_reference(3, held=(50.0,)), riccati="diff")


def test_observer_tracker_rejects_observer_without_input():
    obs = DNNObserver(2, [[1.0, 0.0]], input_mode="none")
    with pytest.raises(ValueError, match="observer: needs an input term"):
        ObserverTracker(obs)
    with pytest.raises(ValueError, match="riccati: expected one of"):
        observer_tracking_loop(dict(TRACKING_DEFAULTS), riccati="both")


def test_chain_observer_tracking_on_van_der_pol():
    """Van der Pol, only y = x1 measured, the chain-form DNN observer of
    observer-estimation (ours) driving the tracker: RMS tracking error after 4 s below
    0.1 (measured 0.037 over 12 s; the book's observer gives 1.88 there, its x2 estimate
    being ~100 % off)."""
    cfg = dict(TRACKING_DEFAULTS, plant="van-der-pol", t_end=8.0)
    loop = observer_tracking_loop(cfg, riccati="differential_stable", observer="chain")
    tr = simulate(loop, (0.0, cfg["t_end"]), cfg["dt"], method=cfg["method"],
                  record_every=cfg["record_every"], progress=False)
    sel = tr.t >= 4.0
    e = (tr["plant.x"][:, 0] - tr["ref.x"][:, 0])[sel]
    assert float(e.pow(2).sum(-1).mean().sqrt()) < 0.1
    with pytest.raises(ValueError, match="observer: expected 'book' or 'chain'"):
        observer_tracking_loop(cfg, observer="ekf")


def test_tracker_with_a_separate_tracking_matrix():
    """``A_c``: u1 = B^+ (x*' - A_c x* - (A - A_c) x_hat - W1 sigma) gives
    Delta_m' = A_c Delta_m + B u2 for B = I (W1 = 0, no observer correction)."""
    A = [[-20.0, 1.0], [-100.0, 0.0]]
    obs = DNNObserver(2, [[1.0, 0.0]], 2, A=A, input_mode="direct")
    A_c = torch.tensor([[-3.0, 1.0], [-1.0, -3.0]], dtype=F64)
    ctl = ObserverTracker(obs, Rc=0.1, P=torch.eye(2, dtype=F64), A_c=A_c)
    from torchdnn.sim.component import Signals

    x_hat = torch.tensor([[0.3, -0.8]], dtype=F64)
    x_ref, dx_ref = torch.tensor([[0.1, 0.4]], dtype=F64), torch.tensor([[0.2, -0.1]], dtype=F64)
    out = ctl.outputs(torch.tensor(0.0, dtype=F64), {}, Signals(
        {"x_hat": x_hat, "W1": torch.zeros(2, 2, dtype=F64), "x_ref": x_ref,
         "dx_ref": dx_ref, "P": torch.eye(2, dtype=F64)}))
    D_dot = x_hat @ torch.tensor(A, dtype=F64).T + out["u"] - dx_ref
    # atol: the regularised G^+ (reg = 1e-6 relative) and the ~100 entries of A; measured 3e-11
    torch.testing.assert_close(D_dot, (x_hat - x_ref) @ A_c.T + out["u2"], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="A: must be Hurwitz"):
        ObserverTracker(obs, A_c=[[1.0, 0.0], [0.0, -1.0]])
