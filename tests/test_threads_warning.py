"""The one-line thread call for library users and the warning on a loaded machine."""

from __future__ import annotations

import os

import pytest
import torch

import torchdnn
from torchdnn import threads
from torchdnn.plants import Lorenz
from torchdnn.sim import ClosedLoop, simulate


@pytest.fixture
def two_threads(monkeypatch):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    monkeypatch.setattr(threads, "_warned", False)
    yield
    torch.set_num_threads(before)


def test_set_threads_is_the_policy():
    before = torch.get_num_threads()
    try:
        assert torchdnn.set_threads() == 1 and torch.get_num_threads() == 1
        assert torchdnn.set_threads(2) == 2
    finally:
        torch.set_num_threads(before)


def test_warns_once_when_threads_exceed_free_cores(two_threads, monkeypatch):
    cores = os.cpu_count() or 1
    monkeypatch.setattr(os, "getloadavg", lambda: (float(cores), 0.0, 0.0))  # all busy
    with pytest.warns(threads.ThreadsWarning, match=r"2 intra-op threads but only 1.0 of"):
        assert "torchdnn.set_threads()" in threads.oversubscription_warning("training")
    assert threads.oversubscription_warning("training") is None  # once


def test_no_warning_on_an_idle_machine_or_with_one_thread(two_threads, monkeypatch):
    monkeypatch.setattr(os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    monkeypatch.setattr(os, "cpu_count", lambda: 4)
    assert threads.oversubscription_warning("training") is None
    torch.set_num_threads(1)
    monkeypatch.setattr(os, "getloadavg", lambda: (99.0, 0.0, 0.0))
    assert threads.oversubscription_warning("training") is None


def test_a_long_simulation_warns(two_threads, monkeypatch):
    import sys

    sim_mod = sys.modules["torchdnn.sim.simulate"]  # the module (the package shadows it)
    monkeypatch.setattr(os, "getloadavg", lambda: (99.0, 0.0, 0.0))
    monkeypatch.setattr(sim_mod, "LONG_RUN_STEPS", 50)
    with pytest.warns(threads.ThreadsWarning, match=r"simulate \(100 steps\)"):
        simulate(ClosedLoop({"plant": Lorenz()}), (0.0, 1.0), 0.01, compile=False)
