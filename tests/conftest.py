"""Fixtures that several test files share: small dataset recipes and their generated
datasets, and one intra-op thread for tests of tiny tensors."""

from __future__ import annotations

import copy

import pytest
import torch

from torchdnn.data.generate import generate_dataset, load_dataset
from torchdnn.threads import policy_threads

# The suite was written for float64 modules (the library's precision, and its default
# before the modules followed torch's default dtype); tests of that default set it
# themselves (the ``default_float32`` fixture).
torch.set_default_dtype(torch.float64)


@pytest.fixture
def default_float32():
    """torch's own default dtype, float32, for the test (restored after)."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float32)
    try:
        yield
    finally:
        torch.set_default_dtype(before)


#: Van der Pol, all three excitation kinds, 8 runs of 2 s (the dataset tests)
TINY_RECIPE = {"name": "tiny", "plant": "van-der-pol", "params": {"a": 0.0},
               "x0": {"low": [-1.0, -1.0], "high": [1.0, 1.0]}, "horizon": 2.0, "dt": 0.02,
               "sample_period": 0.1, "noise_std": 0.01,
               "excitation": [{"kind": "sines", "amplitude": 0.5, "n_sines": 2,
                               "freq": [0.1, 1.0]},
                              {"kind": "prbs", "amplitude": [0.2, 0.1], "hold": 0.3},
                              {"kind": "chirp", "amplitude": 0.3, "f0": 0.1, "f1": 2.0}],
               "n_trajectories": 8, "split": {"train": 0.5, "val": 0.25, "test": 0.25},
               "seed": 3}
#: Van der Pol under sums of sines, 8 noise-free runs of 3 s (the training tests)
VDP_RECIPE = {"name": "tiny_vdp", "plant": "van-der-pol", "params": {"a": 0.0},
              "x0": {"low": [-1.5, -1.5], "high": [1.5, 1.5]}, "horizon": 3.0, "dt": 0.02,
              "sample_period": 0.1, "noise_std": 0.0,
              "excitation": [{"kind": "sines", "amplitude": 0.5, "n_sines": 2,
                              "freq": [0.1, 0.5]}],
              "n_trajectories": 8, "split": {"train": 0.5, "val": 0.25, "test": 0.25},
              "seed": 1}


@pytest.fixture
def tiny():
    """A fresh copy of :data:`TINY_RECIPE`."""
    return copy.deepcopy(TINY_RECIPE)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    """:data:`TINY_RECIPE` generated once per test module."""
    return generate_dataset(TINY_RECIPE, tmp_path_factory.mktemp("ds") / "tiny")


@pytest.fixture(scope="module")
def ds_dir(tmp_path_factory):
    """:data:`VDP_RECIPE` generated once per test module."""
    return generate_dataset(VDP_RECIPE, tmp_path_factory.mktemp("ds") / "vdp")


@pytest.fixture(scope="module")
def ds(ds_dir):
    """The dataset of :func:`ds_dir`, loaded."""
    return load_dataset(ds_dir)


@pytest.fixture
def one_thread():
    """One intra-op thread: torch's thread pool only adds overhead on tiny tensors (5x CPU
    here); the previous setting is restored after the test."""
    with policy_threads():
        yield
