"""The public face: top-level and package names, lazily imported, typed."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import torchdnn

ROOT = Path(torchdnn.__file__).parent


def test_every_top_level_name_resolves():
    for name in torchdnn.__all__:
        assert getattr(torchdnn, name) is not None, name
    assert callable(torchdnn.simulate) and callable(torchdnn.odefunc)
    assert callable(torchdnn.export) and callable(torchdnn.set_threads)
    assert torchdnn.DNNIdentifier.__module__ == "torchdnn.identifiers.dnn"


def test_one_level_below():
    assert torchdnn.plants.Lorenz.__name__ == "Lorenz"
    assert torchdnn.observers.DNNObserver.__name__ == "DNNObserver"
    assert torchdnn.control.DirectLinearization.__name__ == "DirectLinearization"
    assert torchdnn.training.interp_linear is torchdnn.interp_linear
    assert torchdnn.data.load_dataset.__name__ == "load_dataset"


@pytest.mark.parametrize("package", [m.name for m in pkgutil.iter_modules([str(ROOT)])
                                     if m.ispkg])
def test_every_package_has_all_and_its_names_resolve(package):
    mod = importlib.import_module(f"torchdnn.{package}")
    assert hasattr(mod, "__all__"), package
    for name in mod.__all__:
        assert getattr(mod, name) is not None, f"{package}.{name}"


def test_import_stays_light():
    """``import torchdnn`` (the CLI's first step) imports neither torch nor the names."""
    code = ("import sys, torchdnn; print('torch' in sys.modules, "
            "'torchdnn.sim' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT.parent, check=True)
    assert res.stdout.split() == ["False", "False"]


def test_py_typed_ships():
    assert (ROOT / "py.typed").is_file()
    pyproject = (ROOT.parent / "pyproject.toml").read_text()
    assert 'torchdnn = ["py.typed"]' in pyproject
