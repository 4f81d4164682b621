"""Import of input-output records with a latent state (``dataset import --order``):
splits by file, validation cut from the end of a training record, test never cut."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests import io_fixtures as fx
from torchdnn.cli import main  # noqa: E402
from torchdnn.data.generate import load_dataset  # noqa: E402


def _short(folder: Path, n: int = 200) -> tuple[Path, Path]:
    """Two short tank records (n samples) written with solve_ivp."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for seed, name in ((1, "est.csv"), (2, "val.csv")):
        rec = {k: v[:n] for k, v in fx.tank_record(seed).items()}
        out.append(fx.write_record(folder / name, rec, fx.TANK_COLUMNS))
    return out[0], out[1]


@pytest.fixture(scope="module")
def records(tmp_path_factory):
    return _short(tmp_path_factory.mktemp("io"))


ARGS = ["--time", "time [s]", "--inputs", "pump [V]", "--outputs", "level [V]"]


def _run(argv, capsys):
    rc = main(["dataset", "import", *argv])
    return rc, capsys.readouterr()


def test_single_training_record_val_cut_from_its_end(records, tmp_path, capsys):
    est, val = records
    rc, cap = _run([str(est), *ARGS, "--order", "2", "--test", str(val), "--out",
                    str(tmp_path / "d")], capsys)
    assert rc == 0, cap.err
    ds = load_dataset(tmp_path / "d")
    man = ds.manifest
    assert man["latent"] and man["n"] == 2 and man["p"] == 1 and man["m"] == 1
    assert man["splits"] == {"train": 1, "val": 1, "test": 1}
    tr, va, te = ds["train"], ds["val"], ds["test"]
    assert int(tr["lengths"][0]) == 160 and int(va["lengths"][0]) == 40
    assert int(te["lengths"][0]) == 200  # the test record whole, not cut
    rec = fx.tank_record(1)
    # training = the first 160 samples, validation = the last 40, in time order
    np.testing.assert_allclose(tr["y"][0, :, 0], rec["y"][:160], atol=1e-7)
    np.testing.assert_allclose(va["y"][0, :, 0], rec["y"][160:200], atol=1e-7)
    np.testing.assert_allclose(va["u"][0, :, 0], rec["u"][160:200], atol=1e-7)
    assert man["records"]["val"][0]["first_sample"] == 160
    assert man["units"]["y"] == ["V"] and man["sample_period"] == pytest.approx(4.0)


def test_val_and_test_files_whole(records, tmp_path, capsys):
    est, val = records
    rc, cap = _run([str(est), *ARGS, "--order", "3", "--val", str(val), "--test", str(val),
                    "--out", str(tmp_path / "d")], capsys)
    assert rc == 0, cap.err
    ds = load_dataset(tmp_path / "d")
    assert [int(ds[s]["lengths"][0]) for s in ("train", "val", "test")] == [200, 200, 200]
    assert ds.manifest["source"]["val_from_training_end"] is None
    assert ds.manifest["n"] == 3


def test_records_of_different_lengths_padded_not_cut(tmp_path, capsys):
    a = _short(tmp_path / "a", 200)[0]
    b = _short(tmp_path / "b", 120)[1]
    rc, cap = _run([str(a), *ARGS, "--order", "2", "--test", str(a), str(b), "--out",
                    str(tmp_path / "d")], capsys)
    assert rc == 0, cap.err
    te = load_dataset(tmp_path / "d")["test"]
    assert te["lengths"].tolist() == [200, 120]
    assert np.isnan(te["y"][1, 120:]).all() and np.isfinite(te["y"][1, :120]).all()


@pytest.mark.parametrize("extra, message", [
    ([], "--states or --order"),
    (["--order", "0"], "--order: expected an integer >= the number of outputs (1)"),
    (["--order", "2", "--states", "level [V]"], "--order, --val and --test are for "
                                                 "input-output records"),
    (["--order", "2", "--split", "0.5,0.25,0.25"], "--split: input-output records are "
                                                  "split by file"),
    (["--order", "2", "--run", "x"], "--run: input-output records are one record per file"),
    (["--order", "2", "--window", "190"], "cannot give a training part of 191"),
    (["--order", "2", "--test", "nofile.csv"], "--test nofile.csv: no such file"),
])
def test_refusals(records, tmp_path, capsys, extra, message):
    rc, cap = _run([str(records[0]), *ARGS, *extra, "--out", str(tmp_path / "d")], capsys)
    assert rc == 2
    assert message in cap.err
    assert not (tmp_path / "d").exists()


def test_outputs_required(records, tmp_path, capsys):
    rc, cap = _run([str(records[0]), "--time", "time [s]", "--inputs", "pump [V]",
                    "--order", "2", "--out", str(tmp_path / "d")], capsys)
    assert rc == 2 and "--outputs: input-output records need" in cap.err


@pytest.mark.parametrize("cell", ["inf", "-Infinity", "1e400"])
def test_infinite_cell_in_an_input_output_record_is_refused(records, tmp_path, capsys, cell):
    est, val = records
    lines = est.read_text().splitlines()
    head = next(i for i, line in enumerate(lines) if "time [s]" in line)
    row = lines[head + 5].split(",")
    row[-1] = cell
    lines[head + 5] = ",".join(row)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    rc, cap = _run([str(bad), *ARGS, "--order", "2", "--test", str(val), "--out",
                    str(tmp_path / "d")], capsys)
    assert rc != 0 and "bad.csv" in cap.err and "infinite value" in cap.err, cap.err
    assert not (tmp_path / "d" / "manifest.json").exists()


def test_input_output_records_share_the_file_checks(records, tmp_path, capsys):
    """A folder as a record, and an input inside --out, are refused as in the full-state
    import."""
    est, val = records
    rc, cap = _run([str(est), *ARGS, "--order", "2", "--test", str(est.parent), "--out",
                    str(tmp_path / "d")], capsys)
    assert rc != 0 and "--test " in cap.err and "is a folder" in cap.err, cap.err
    rc, cap = _run([str(est), *ARGS, "--order", "2", "--test", str(val), "--out",
                    str(est.parent), "--force"], capsys)
    assert rc != 0 and "input file inside --out" in cap.err, cap.err
    assert est.exists() and val.exists()
