"""Ozonation reactor (book 9.2-9.14) and the reconstruction of Q and y (9.5-9.11)."""

import pytest
import torch

from torchdnn.plants.ozonation import (
    PRESETS,
    OzonationMeasurement,
    OzonationReactor,
    OzoneFeedIntegral,
)
from torchdnn.sim import ClosedLoop, simulate

DT = torch.float64


def _run(r, t_end, dt, h=1.0, batch=1, overrides=None, record_every=10):
    loop = ClosedLoop({"plant": r, "meas": OzonationMeasurement(r, h=h),
                       "feed": OzoneFeedIntegral(r)},
                      {"meas.x": "plant.x", "feed.x": "plant.x"})
    return simulate(loop, (0.0, t_end), dt, batch=batch, overrides=overrides,
                    record_every=record_every, progress=False)


def test_defaults_satisfy_positivity_condition_and_literal_does_not():
    r = OzonationReactor()
    assert r.w_gas * r.c_gas_in >= r.Ksat * r.Qmax
    lit = OzonationReactor.preset("9.7.1-literal")
    assert lit.w_gas == 1.84e-3 and lit.w_gas * lit.c_gas_in < lit.Ksat * lit.Qmax
    assert OzonationReactor.preset("9.7.2").k.tolist() == [1e6, 1e5]
    assert set(PRESETS) >= {"9.7.1", "9.7.1-literal", "9.7.2"}
    with pytest.raises(ValueError, match="preset"):
        OzonationReactor.preset("9.9")
    with pytest.raises(ValueError, match="same length"):
        OzonationReactor(c0=(1e-5,), k=(1e5, 1e4))
    with pytest.raises(ValueError, match="w_gas"):
        OzonationReactor(w_gas=0.0)


def test_units_roundtrip_and_scaled_state_is_order_one():
    r = OzonationReactor()
    x0 = r.x0.reshape(1, -1)
    assert float(x0.abs().max()) <= 10 and float(x0.abs().min()) >= 0.1
    p = r.physical(x0)
    torch.testing.assert_close(p["c"], torch.tensor([[1e-5, 1e-5]], dtype=DT))
    assert float(p["Q"]) == pytest.approx(1e-8) and float(p["c_gas"]) == pytest.approx(1e-6)
    torch.testing.assert_close(r.scaled(p["c"], p["Q"], p["c_gas"]), x0)
    # rates at x0 in physical units, (9.4): Q' = Ksat (Qmax - Q0) - Q0 (k1 c1 + k2 c2)
    dQ = 0.2 * (1.68e-8 - 1e-8) - 1e-8 * (1e5 * 1e-5 + 1e4 * 1e-5)
    assert float(r.rates(x0)["Q"]) == pytest.approx(dQ, rel=1e-12)


def test_integral_balance_c_monotone_and_c_gas_nonnegative():
    r = OzonationReactor()
    tr = _run(r, 150.0, 0.05, record_every=10)
    x = tr["plant.x"][:, 0]
    hold = r.ozone_holdup(x)
    F = tr["feed.F"][:, 0, 0] * r.Q_scale
    # (9.2): a linear invariant of the augmented system, kept by RK to rounding error
    assert float((hold - hold[0] - F).abs().max() / hold.abs().max()) < 1e-12
    assert float(F[-1]) > 1e-8  # a real amount of ozone went in
    p = r.physical(x)
    assert bool((torch.diff(p["c"], dim=0) < 0).all())
    assert float(p["c_gas"].min()) > 0


def test_compounds_decay_to_zero_long_run():
    r = OzonationReactor()
    tr = simulate(ClosedLoop({"plant": r}), (0.0, 800.0), 0.2, record_every=50,
                  progress=False)
    c = r.physical(tr["plant.x"][:, 0])["c"]
    assert bool((torch.diff(c, dim=0) < 0).all())
    assert float((c[-1] / c[0]).max()) < 1e-5
    Q = r.physical(tr["plant.x"][-1, 0])["Q"]
    assert float(Q) == pytest.approx(r.Qmax, rel=1e-3)  # no compound left: Q -> Qmax


def test_literal_preset_drives_c_gas_negative():
    r = OzonationReactor.preset("9.7.1-literal")
    tr = simulate(ClosedLoop({"plant": r}), (0.0, 20.0), 0.05, record_every=10,
                  progress=False)
    assert float(r.physical(tr["plant.x"])["c_gas"].min()) < 0


def test_reconstruction_close_to_truth_and_first_order_in_h():
    r = OzonationReactor()
    errs = {}
    for h in (1.0, 0.5):
        tr = _run(r, 60.0, 0.05, h=h, record_every=10)
        late = tr.t >= 5.0
        p = r.physical(tr["plant.x"][:, 0])
        Qbar = tr["meas.Qbar"][:, 0, 0] * r.Q_scale
        y_hat = tr["meas.y"][:, 0, 0] * r.c_scale
        y = p["c"].sum(-1)
        errs[h] = float((Qbar - p["Q"])[late].abs().max() / r.Qmax)
        assert float((y_hat - y)[late].abs().max() / y[0]) < 5e-3
    assert errs[1.0] < 0.05
    # the backward difference (9.6) is first order in h
    assert 1.6 < errs[1.0] / errs[0.5] < 2.4, errs


def test_batched_runs_match_single_runs():
    r = OzonationReactor()
    x0 = torch.stack([r.x0, r.x0 * torch.tensor([0.5, 2.0, 1.0, 0.8], dtype=DT)])
    trb = _run(r, 10.0, 0.05, batch=2, overrides={"plant.x": x0})
    for b in range(2):
        tr1 = _run(r, 10.0, 0.05, overrides={"plant.x": x0[b]})
        torch.testing.assert_close(trb["plant.x"][:, b], tr1["plant.x"][:, 0])
        torch.testing.assert_close(trb["meas.y"][:, b], tr1["meas.y"][:, 0])
