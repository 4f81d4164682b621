"""torchdnn.sim.segments.concat: a run integrated in segments equals the run in one piece."""

import pytest
import torch

from torchdnn.plants import Duffing
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.segments import concat
from torchdnn.sim.signals import SumOfSines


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
    assert concat([first]).t is not None and torch.equal(concat([first]).t, first.t)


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
