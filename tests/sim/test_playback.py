"""Playback: recorded signals as a plant. An on-line law run on the records of a live
simulation equals the same law run on the live plant, within interpolation error."""

from __future__ import annotations

import pytest
import torch

from torchdnn.identifiers.dnn import DNNIdentifier
from torchdnn.laws.riccati import RiccatiLaw
from torchdnn.laws.sliding_mode import SlidingModeLaw
from torchdnn.plants import make_plant
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.playback import Playback
from torchdnn.sim.signals import SumOfSines

DT, HORIZON, EVERY = 2.5e-3, 2.0, 2  # records of the live runs every 5 ms
X0 = torch.tensor([[1.0, 0.5], [-1.0, 1.0]])


def _law(kind, dnn):
    return RiccatiLaw(dnn, K1=20.0) if kind == "riccati" else SlidingModeLaw(dnn, P=5.0,
                                                                             tau=0.01)


def _wiring(u):
    return {"dnn.u": u, "dnn.W1": "law.W1", "law.x_hat": "dnn.x_hat", "law.x": "plant.x",
            "law.u": u}


@pytest.fixture(scope="module")
def live():
    """Van der Pol (a = 0) under two sum-of-sines inputs, each law on the live plant."""
    g = torch.Generator().manual_seed(0)
    exc = SumOfSines(torch.rand(2, 2, 3, generator=g) * 0.5,
                     torch.rand(2, 2, 3, generator=g) * 0.5,
                     torch.rand(2, 2, 3, generator=g) * 6)
    out = {}
    for kind in ("riccati", "sliding"):
        dnn = DNNIdentifier(2, 2, A=-2.0)
        loop = ClosedLoop({"plant": make_plant("van-der-pol", a=0.0), "exc": exc, "dnn": dnn,
                           "law": _law(kind, dnn)}, _wiring("exc.value") | {"plant.u": "exc.value"})
        out[kind] = simulate(loop, (0.0, HORIZON), DT, batch=2, method="rk4",
                             record_every=EVERY, overrides={"plant.x": X0, "dnn.x_hat": X0})
    return out


def _replay(tr, kind, every):
    """The same law on the records of ``tr`` kept every ``every`` rows (5 ms each); the
    replay is recorded on the live run's grid."""
    t = tr.t[::every]
    x, u = tr["plant.x"][::every].transpose(0, 1), tr["exc.value"][::every].transpose(0, 1)
    dnn = DNNIdentifier(2, 2, A=-2.0)
    loop = ClosedLoop({"plant": Playback(t, x, u), "dnn": dnn, "law": _law(kind, dnn)},
                      _wiring("plant.u"))
    return simulate(loop, (0.0, HORIZON), DT, batch=2, method="rk4", record_every=EVERY,
                    overrides={"dnn.x_hat": X0})


def _rms(tr):
    return float((tr["dnn.x_hat"] - tr["plant.x"]).pow(2).mean().sqrt())


def test_riccati_on_records_equals_live_plant(live):
    """Records every 0.02 s and 0.01 s: the replayed x and the identifier's x_hat agree
    with the live run to O(T_s^2) (measured on x_hat 3.4e-5 -> 8.4e-6, ratio 4.0), the
    identification RMS (0.437) to 1e-4 relative (measured 2e-5)."""
    tr = live["riccati"]
    errs = []
    for every in (4, 2):
        rp = _replay(tr, "riccati", every)
        assert rp.status == "ok"
        errs.append(float((rp["dnn.x_hat"] - tr["dnn.x_hat"]).abs().max()))
        assert float((rp["plant.x"] - tr["plant.x"]).abs().max()) < 2e-4
        assert _rms(rp) == pytest.approx(_rms(tr), rel=1e-4)
    assert errs[0] < 5e-5 and 3.0 < errs[0] / errs[1] < 5.0


def test_sliding_law_reads_replayed_past(live):
    """The sliding-mode law reads x(t - tau) from the loop history: Playback's x is a
    state. Records every 5 ms: x_hat within 1e-4 of the live run's (measured 1.5e-6), RMS
    within 1 %."""
    tr = live["sliding"]
    rp = _replay(tr, "sliding", 1)
    assert float((rp["dnn.x_hat"] - tr["dnn.x_hat"]).abs().max()) < 1e-4
    assert _rms(rp) == pytest.approx(_rms(tr), rel=1e-2)
    assert _rms(tr) < 0.01  # and the law does identify (RMS of x_hat - x)


def test_playback_interpolates_to_second_order():
    """x = (sin t, cos 2t) sampled every h, replayed with rk4: error ~ h^2 (ratio ~4),
    within the linear-interpolation bound h^2 / 8 max|x''| = 5e-3 at h = 0.1 (the one-sided
    end slopes dominate; measured 2.8e-3 -> 7.0e-4)."""
    def err(h):
        t = torch.arange(0.0, 3.0 + 1e-9, h, dtype=torch.float64)
        x = torch.stack([t.sin(), (2 * t).cos()], -1)
        u = torch.zeros(t.shape[0], 1)  # (a loop without outputs trips the trace check)
        tr = simulate(ClosedLoop({"plant": Playback(t, x, u)}, {}), (0.0, 3.0), h / 4,
                      method="rk4", record_every=1)
        exact = torch.stack([tr.t.sin(), (2 * tr.t).cos()], -1)
        return float((tr["plant.x"][:, 0] - exact).abs().max())

    e1, e2 = err(0.1), err(0.05)
    assert e1 < 5e-3 and 3.0 < e1 / e2 < 5.0


def test_playback_inputs_linear_and_zoh_and_checks():
    t = torch.tensor([0.0, 1.0, 2.0])
    x = torch.zeros(3, 1)
    u = torch.tensor([[0.0], [2.0], [4.0]])
    for how, want in (("linear", 1.0), ("zoh", 0.0)):
        pb = Playback(t, x, u, input_interp=how)
        s = pb.initial_state(1, torch.float64, torch.device("cpu"))
        assert float(pb.outputs(torch.tensor(0.5, dtype=torch.float64), s, {})["u"]) == want
    with pytest.raises(ValueError, match="t: expected"):
        Playback(torch.tensor([0.0, 0.0, 1.0]), x)
    with pytest.raises(ValueError, match="u: expected"):
        Playback(t, x, torch.zeros(2, 1))
    with pytest.raises(ValueError, match="x: expected finite"):
        Playback(t, torch.tensor([[0.0], [float("nan")], [1.0]]))
    with pytest.raises(ValueError, match="holds 2 recorded runs"):
        Playback(t, torch.zeros(2, 3, 1)).initial_state(3, torch.float64, torch.device("cpu"))
