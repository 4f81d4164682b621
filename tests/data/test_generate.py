"""Dataset recipes, generation (determinism, integrity) and windows."""

import json

import numpy as np
import pytest
import torch

from torchdnn.data.generate import DatasetError, generate_dataset, load_dataset
from torchdnn.data.recipe import RecipeError, load_recipe, validate_recipe
from torchdnn.data.windows import Normalization, TrajectoryWindows, WindowDataModule


def test_generate_shapes_and_bounds(tiny_dir):
    ds = load_dataset(tiny_dir)
    assert ds.manifest["splits"] == {"train": 4, "val": 2, "test": 2}
    tr = ds["train"]
    assert tr["t"].shape == (21,) and tr["y"].shape == (4, 21, 2) and tr["u"].shape == (4, 21, 2)
    np.testing.assert_allclose(tr["t"][1] - tr["t"][0], 0.1)
    # |u_i| <= sum of the terms' amplitude bounds (0.5 + 0.2 + 0.3, 0.5 + 0.1 + 0.3)
    assert (np.abs(tr["u"]).max(axis=(0, 1)) <= np.array([1.0, 0.9]) + 1e-12).all()
    # measurement noise: y differs from x by about noise_std
    assert 0.005 < np.std(tr["y"] - tr["x"]) < 0.02
    assert ds.manifest["recipe"]["plant"] == "van-der-pol"
    assert ds.manifest["torchdnn_version"]


def test_regeneration_identical_bytes(tiny_dir, tmp_path, tiny):
    again = generate_dataset(tiny, tmp_path / "again")
    for f in ("train.npz", "val.npz", "test.npz", "manifest.json"):
        assert (tiny_dir / f).read_bytes() == (again / f).read_bytes(), f
    other = generate_dataset(tiny | {"seed": 4}, tmp_path / "other")
    assert (other / "train.npz").read_bytes() != (tiny_dir / "train.npz").read_bytes()


def test_corrupted_dataset_rejected(tiny_dir, tmp_path):
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(tiny_dir, bad)
    data = bytearray((bad / "val.npz").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "val.npz").write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"val\.npz: sha256 mismatch"):
        load_dataset(bad)
    shutil.copy(tiny_dir / "val.npz", bad / "val.npz")
    man = json.loads((bad / "manifest.json").read_text())
    man["files"]["test.npz"]["arrays"]["y"]["shape"] = [3, 21, 2]
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match=r"test\.npz: array 'y' has shape"):
        load_dataset(bad)
    shutil.copy(tiny_dir / "manifest.json", bad / "manifest.json")
    (bad / "train.npz").unlink()
    with pytest.raises(DatasetError, match="missing"):
        load_dataset(bad)
    with pytest.raises(DatasetError, match="no manifest"):
        load_dataset(tmp_path)


def test_recipe_errors_name_the_key(tiny):
    r = dict(tiny)
    del r["dt"]
    with pytest.raises(RecipeError, match="^dt: missing"):
        validate_recipe(r)
    with pytest.raises(RecipeError, match="^sample_period: expected a whole multiple"):
        validate_recipe(tiny | {"sample_period": 0.03})
    with pytest.raises(RecipeError, match=r"^excitation\[0\]\.kind"):
        validate_recipe(tiny | {"excitation": [{"kind": "noise"}]})
    with pytest.raises(RecipeError, match=r"^x0\.low: expected a number or a list of 2"):
        validate_recipe(tiny | {"x0": {"low": [0, 0, 0], "high": [1, 1]}})
    with pytest.raises(RecipeError, match="^plant/params"):
        validate_recipe(tiny | {"plant": "nope"})
    with pytest.raises(RecipeError, match="^colour: unknown recipe key"):
        validate_recipe(tiny | {"colour": 1})


@pytest.mark.parametrize("name", ["lorenz", "duffing", "van_der_pol"])
def test_repo_recipes_validate(name):
    from pathlib import Path

    r = load_recipe(Path(__file__).parents[2] / "datasets" / f"{name}.yaml")
    assert r.name == name and r.split_counts()["test"] >= 1


def test_normalisation_from_train_split_only(tiny_dir):
    ds = load_dataset(tiny_dir)
    dm = WindowDataModule(ds, length=5, stride=5, batch_size=4)
    y = ds["train"]["y"].reshape(-1, 2)
    np.testing.assert_allclose(dm.norm.y_mean.numpy(), y.mean(0), rtol=1e-12)
    np.testing.assert_allclose(dm.norm.y_std.numpy(), y.std(0, ddof=1), rtol=1e-12)
    # changing the validation/test data leaves the statistics unchanged
    ds.splits["val"]["y"] = ds["val"]["y"] * 100 + 7
    ds.splits["test"]["u"] = ds["test"]["u"] * 100
    n2 = Normalization.from_split(ds["train"])
    assert torch.equal(n2.y_mean, dm.norm.y_mean) and torch.equal(n2.u_std, dm.norm.u_std)
    all_y = np.concatenate([ds[s]["y"].reshape(-1, 2) for s in ("train", "val", "test")])
    assert not np.allclose(all_y.mean(0), y.mean(0))


def test_windows_carry_input(tiny_dir):
    ds = load_dataset(tiny_dir)
    w = TrajectoryWindows(ds["train"], length=5, stride=3)
    assert len(w) == 4 * len(range(0, 21 - 5, 3))
    item = w[1]
    assert item["y"].shape == (6, 2) and item["u"].shape == (6, 2)
    np.testing.assert_array_equal(item["u"].numpy(), ds["train"]["u"][0, 3:9])
    np.testing.assert_allclose(item["t"].numpy(), ds["train"]["t"][3:9])


def test_window_loaders_fetch_the_default_batches(tiny_dir):
    """The DataModule's loaders gather each batch at once (TrajectoryWindows.batch): the
    same batches, in the same shuffled order, as the default per-window fetch + collate."""
    from torch.utils.data import DataLoader

    ds = load_dataset(tiny_dir)
    dm = WindowDataModule(ds, length=5, stride=3, batch_size=7, seed=4)
    ref = DataLoader(TrajectoryWindows(ds["train"], 5, 3), batch_size=7, shuffle=True,
                     generator=torch.Generator().manual_seed(4))
    got = list(dm.train_dataloader())
    want = list(ref)
    assert len(got) == len(want) > 1 and got[-1]["y"].shape[0] < 7
    for a, b in zip(got, want, strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_generate_cli(tmp_path, tiny):
    import yaml

    from torchdnn.cli import main

    path = tmp_path / "r.yaml"
    path.write_text(yaml.safe_dump(tiny))
    assert main(["generate", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 0
    assert load_dataset(tmp_path / "o").manifest["name"] == "tiny"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(tiny | {"horizon": -1}))
    assert main(["generate", str(bad), "--quiet"]) == 2
