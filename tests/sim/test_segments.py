"""torchdnn.sim.segments.concat: a run integrated in segments equals the run in one piece."""

import pytest
import torch

from torchdnn.plants import Duffing
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.segments import concat, simulate_segments
from torchdnn.sim.signals import SumOfSines


class _Broken(RuntimeError):
    pass


class _FailingInput(SumOfSines):
    """The forcing, until it raises at t > 1.2 s (a stand-in for an infeasible state)."""

    def value(self, t):
        if float(t) > 1.2:
            raise _Broken(f"no input at t = {float(t):.3g} s")
        return super().value(t)


def _loop():
    # forced Duffing: a time-dependent input, so the segments must carry absolute time
    return ClosedLoop({"plant": Duffing(), "u": SumOfSines([[0.5]], [[0.3]])},
                      {"plant.u": "u.value"})


def test_two_segments_join_into_the_one_piece_run():
    dt = 0.01
    whole = simulate(_loop(), (0.0, 2.0), dt, method="rk4", compile=False, progress=False)
    first = simulate(_loop(), (0.0, 1.0), dt, method="rk4", compile=False, progress=False)
    second = simulate(_loop(), (1.0, 2.0), dt, method="rk4", compile=False, progress=False,
                      x0=first.final)
    joined = concat([first, second])
    assert joined.t.shape == whole.t.shape == (201,)  # the shared instant t = 1 once
    torch.testing.assert_close(joined.t, whole.t, rtol=0.0, atol=1e-12)
    assert set(joined.signals) == set(whole.signals)
    for k in whole.signals:  # same steps; only the time values may round differently
        torch.testing.assert_close(joined[k], whole[k], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(joined.final, whole.final, rtol=1e-12, atol=1e-12)
    assert joined.status == "ok"
    assert joined.timings["run_s"] == pytest.approx(first.timings["run_s"]
                                                    + second.timings["run_s"])
    assert torch.equal(concat([first]).t, first.t)
    pieces, status, message = simulate_segments(_loop(), (0.0, 2.0), dt, segment=0.7,
                                                 method="rk4", compile=False, progress=False)
    assert status == "ok" and message == "" and pieces.t.shape == (201,)
    torch.testing.assert_close(pieces["plant.x"], whole["plant.x"], rtol=1e-12, atol=1e-12)


def test_a_failing_segment_keeps_the_ones_before():
    loop = ClosedLoop({"plant": Duffing(), "u": _FailingInput([[0.5]], [[0.3]])},
                      {"plant.u": "u.value"})
    tr, status, message = simulate_segments(loop, (0.0, 2.0), 0.01, segment=0.5,
                                            stop=(_Broken,), method="rk4", compile=False,
                                            progress=False)
    assert status == "diverged" and "no input at t = 1.2" in message
    assert float(tr.t[-1]) == pytest.approx(1.0) and tr.t.shape == (101,)
    with pytest.raises(_Broken):  # not a stop type: the error propagates
        simulate_segments(loop, (0.0, 2.0), 0.01, segment=0.5, method="rk4", compile=False,
                          progress=False)
    with pytest.raises(ValueError, match="segment"):
        simulate_segments(loop, (0.0, 2.0), 0.01, segment=0.0)


def test_concat_refuses_parts_that_do_not_follow_each_other():
    a = simulate(_loop(), (0.0, 1.0), 0.1, method="rk4", compile=False, progress=False)
    b = simulate(_loop(), (1.5, 2.0), 0.1, method="rk4", compile=False, progress=False,
                 x0=a.final)
    with pytest.raises(ValueError, match=r"parts\[1\]: starts at t = 1.5"):
        concat([a, b])
    c = simulate(_loop(), (1.0, 2.0), 0.1, method="rk4", compile=False, progress=False,
                 x0=a.final)
    c.signals.pop("u.value")
    with pytest.raises(ValueError, match=r"parts\[1\]: signals"):
        concat([a, c])
    with pytest.raises(ValueError, match="at least one"):
        concat([])
