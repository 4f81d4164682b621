"""The batched loops of tracking-compensators (book 6.1): every sample of the batch
computes what its variant's own loop computes (compensator_variants_loop, baseline_loop
with several kinds), and a frozen (diverged) sample is cut where its own run would stop."""

import pytest
import torch

from torchdnn.control.reference import circle_reference
from torchdnn.plants import Lorenz
from torchdnn.sim import simulate
from torchdnn.sim.trajectory import Trajectory
from torchdnn.studies.tracking.experiments import controller_kwargs, sample_run
from torchdnn.studies.tracking.loops import (
    baseline_loop,
    compensator_variants_loop,
    neuro_tracking_loop,
)

CFG = {"x0": [10.0, 10.0, 10.0], "x_hat0": [1.0, -5.0, 0.0], "A": -8.0, "law": "sliding",
       "law_P": 20.0, "tau": 0.01, "law_boundary": 0.05, "R": 0.3, "Q": 1.0, "gain": 1.0,
       "riccati": "algebraic"}
VARIANTS = {"none": {"compensator": "none"}, "exact": {"compensator": "exact"},
            "sliding": {"compensator": "sliding", "k_sliding": 2.0},
            "derivative": {"compensator": "derivative"},
            "lo": {"compensator": "local-optimal"},
            "lo_c": {"compensator": "local-optimal", "u_bounds": (-250.0, 250.0)},
            "sliding_bl": {"compensator": "sliding", "k_sliding": 2.0, "boundary": 0.05}}
SIM = {"method": "heun", "record_every": 1, "on_divergence": "return"}
T_END, DT = 0.25, 2.5e-3  # 100 steps: the constrained variant's bound is active
# x86 SIMD kernels run 8 doubles a pass: the last sample's 3 entries of a (7, 3) tensor
# lie in the scalar tail, as in its own (1, 3) run (other widths place the tail elsewhere)
X86_SIMD = torch.backends.cpu.get_cpu_capability() in ("AVX2", "AVX512")


def _ref():
    return circle_reference(3, held=(50.0,))


def _neuro(fn, **kw):
    return fn(Lorenz(x0=CFG["x0"]), _ref(), x_hat0=CFG["x_hat0"],
              **controller_kwargs(CFG), **kw)


def test_compensator_batch_equals_each_variants_own_loop():
    batch = simulate(_neuro(compensator_variants_loop, variants=VARIANTS), (0.0, T_END), DT,
                     batch=len(VARIANTS), **SIM)
    assert batch.status == "ok"
    for b, (tag, kw) in enumerate(VARIANTS.items()):
        own = simulate(_neuro(neuro_tracking_loop, **kw), (0.0, T_END), DT, **SIM)
        pairs = {"plant.x": "plant.x", "dnn.x_hat": "dnn.x_hat", "law.W1": "law.W1",
                 "perf.int_u": "perf.int_u", "ctl.u": "ctl.u",
                 "u.value": "sat.u" if "u_bounds" in kw else "ctl.u"}
        peak = float(own["ctl.u"].abs().max())
        if "u_bounds" in kw:
            pairs[f"comp_{tag}.violation"] = "comp.violation"
            assert peak >= 250.0 * (1 - 1e-6)  # the QP's bound binds in this window
        elif tag == "lo":  # beyond the bound: a wrongly saturated sample would show
            assert peak > 300.0
        for got, want in pairs.items():
            g, w = batch[got][:, b], own[want][:, 0]
            if b == len(VARIANTS) - 1 and X86_SIMD:  # in the kernels' scalar tail: bit for bit
                assert torch.equal(g, w), (tag, got)
            else:  # torch's SIMD and scalar sigmoid may differ in the last bit
                scale = float(w.abs().max()) + 1e-300
                torch.testing.assert_close(g, w, rtol=0.0, atol=1e-12 * scale,
                                           msg=f"{tag}: {got}")


def test_baseline_batch_equals_each_baselines_own_loop():
    x_op = _ref().x0.tolist()
    batch = simulate(baseline_loop(Lorenz(x0=CFG["x0"]), _ref(), ("pid", "lqr"), x_op=x_op),
                     (0.0, T_END), DT, batch=2, **SIM)
    for b, kind in enumerate(("pid", "lqr")):
        own = simulate(baseline_loop(Lorenz(x0=CFG["x0"]), _ref(), kind, x_op=x_op),
                       (0.0, T_END), DT, **SIM)
        for got, want in (("plant.x", "plant.x"), ("u.value", "ctl.u"),
                          ("perf.int_u", "perf.int_u")):
            assert torch.equal(batch[got][:, b], own[want][:, 0]), (kind, got)


def test_sample_run_cuts_a_frozen_sample_at_its_divergence():
    t = torch.linspace(0.0, 1.0, 11, dtype=torch.float64)
    x = torch.arange(11 * 2 * 3, dtype=torch.float64).reshape(11, 2, 3)
    tr = Trajectory(t=t, signals={"plant.x": x, "ref.x": x[:, :1]}, final=x[-1], loop=None,
                    status="diverged",
                    diverged_at=torch.tensor([float("nan"), 0.45], dtype=torch.float64))
    ok, bad = (sample_run(tr, b, {"x": "plant.x"}) for b in (0, 1))
    assert ok["status"] == "ok" and torch.equal(ok["x"], x[:, 0]) and torch.equal(ok["t"], t)
    assert bad["status"] == "diverged" and "0.45" in bad["message"]
    assert torch.equal(bad["t"], t[:5]) and torch.equal(bad["x"], x[:5, 1])
    assert bad["x_ref"].shape == (5, 3)


def test_bad_variant_sets_are_refused():
    with pytest.raises(ValueError, match="variants"):
        _neuro(compensator_variants_loop, variants={})
    with pytest.raises(ValueError, match="tag"):
        _neuro(compensator_variants_loop, variants={"exact": {"compensator": "exact"}})
    with pytest.raises(ValueError, match="compensator"):
        _neuro(compensator_variants_loop, variants={"a": {"compensator": "exakt"},
                                                    "b": {"compensator": "none"}})
    with pytest.raises(ValueError, match="kind"):
        baseline_loop(Lorenz(), _ref(), ())
    with pytest.raises(ValueError, match="baseline"):
        baseline_loop(Lorenz(), _ref(), ("pid", "mpc"))
