"""`torchdnn dataset import`: measured records (CSV / npz) -> dataset folder, on records
made with scipy (tests/own_data_fixture.py), and every dirty case with its message."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.own_data_fixture import (
    COLUMNS,
    IMPORT_ARGS,
    run_rows,
    simulate_runs,
    write_csv,
    write_fixture,
)
from torchdnn.cli import main
from torchdnn.data.generate import load_dataset
from torchdnn.data.importer import import_records
from torchdnn.data.record_checks import RecordError
from torchdnn.data.resampling import resample


@pytest.fixture(scope="module")
def runs():
    return simulate_runs(n_runs=5, horizon=12.0)


@pytest.fixture
def clean(tmp_path, runs):
    return [write_csv(tmp_path / f"run{i}.csv", run_rows(r)) for i, r in enumerate(runs)]


def _import(files, out, **kw):
    return import_records(files, out=out, **(IMPORT_ARGS | kw))


def test_clean_csv_round_trip(tmp_path, clean, runs):
    man = _import(clean, tmp_path / "ds")
    ds = load_dataset(tmp_path / "ds")  # sha256 and shapes verified
    assert man["splits"] == {"train": 3, "val": 1, "test": 1}
    assert (man["n"], man["m"], man["p"], man["n_samples"]) == (2, 2, 2, 121)
    assert man["sample_period"] == pytest.approx(0.1)
    assert not man["source"]["resampled"]
    assert man["units"] == {"t": "s", "x": ["m", "m"], "y": ["m", "m"], "u": ["V", "V"]}
    # split by run: every run lands whole in exactly one split, values as written (6 dp)
    placed = {r["run"]: sp for sp, rs in man["source"]["runs"].items() for r in rs}
    assert sorted(placed) == [f"run{i}.csv" for i in range(5)]
    for sp in ("train", "val", "test"):
        names = [r["run"] for r in man["source"]["runs"][sp]]
        for j, name in enumerate(names):
            r = runs[int(name[3])]
            np.testing.assert_allclose(ds[sp]["y"][j], r["h"], atol=1e-6)
            np.testing.assert_allclose(ds[sp]["u"][j], r["u"], atol=1e-6)
            np.testing.assert_allclose(ds[sp]["x0"][j], r["h"][0], atol=1e-6)
    np.testing.assert_allclose(ds["train"]["t"], np.arange(121) * 0.1, atol=1e-12)


def test_semicolon_decimal_comma_and_run_column(tmp_path, runs):
    rows = []
    for i, r in enumerate(runs[:3]):
        rows += [[f"run-{i}"] + [c.replace(".", ",") for c in row] for row in run_rows(r)]
    f = write_csv(tmp_path / "all.csv", rows, ["run"] + COLUMNS, delimiter=";")
    man = _import([f], tmp_path / "ds", run="run")
    ds = load_dataset(tmp_path / "ds")
    assert man["splits"] == {"train": 1, "val": 1, "test": 1}
    name = man["source"]["runs"]["test"][0]["run"]
    assert name.startswith("all.csv run 'run-")
    np.testing.assert_allclose(ds["test"]["y"][0], runs[int(name[-2])]["h"], atol=1e-6)


def test_npz_records(tmp_path, runs):
    files = []
    for i, r in enumerate(runs[:3]):
        files.append(tmp_path / f"r{i}.npz")
        np.savez(files[-1], **{"time [s]": r["t"], "h1 [m]": r["h"][:, 0],
                               "h2 [m]": r["h"][:, 1], "u1 [V]": r["u"][:, 0],
                               "u2 [V]": r["u"][:, 1]})
    man = _import(files, tmp_path / "ds")
    ds = load_dataset(tmp_path / "ds")
    assert man["splits"] == {"train": 1, "val": 1, "test": 1}
    i = int(man["source"]["runs"]["val"][0]["run"][1])
    np.testing.assert_array_equal(ds["val"]["y"][0], runs[i]["h"])


def test_irregular_sampling_is_resampled_within_interpolation_error(tmp_path):
    """Jittered sample times (0.05-0.15 s steps): states linearly interpolated onto the
    median-step grid agree with the exact (noise-free) solution within the linear
    interpolation bound h^2 / 8 max|h''| (h <= 0.15 s, |h''| <~ 0.15 m/s^2 on these
    runs: 4.2e-4 m; CSV rounding 5e-7), inputs held (zoh)."""
    def times(rng):
        return np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.15, 120))])

    runs = simulate_runs(n_runs=3, noise=0.0, times=times)
    files = [write_csv(tmp_path / f"run{i}.csv", run_rows(r)) for i, r in enumerate(runs)]
    man = _import(files, tmp_path / "ds")
    assert man["source"]["resampled"]
    T = man["sample_period"]
    assert 0.09 < T < 0.11
    ds = load_dataset(tmp_path / "ds")
    name = man["source"]["runs"]["test"][0]["run"]
    r = runs[int(name[3])]
    grid = ds["test"]["t"]
    # the same runs (same seed and draws) sampled on the grid
    exact = simulate_runs(n_runs=3, noise=0.0,
                          times=lambda rng: (times(rng), grid)[1])
    err = np.abs(ds["test"]["y"][0] - exact[int(name[3])]["h_true"]).max()
    assert 1e-6 < err < 4.3e-4
    # zero-order hold: each grid value is the last recorded input at or before it
    k = np.searchsorted(r["t"], grid, side="right") - 1
    np.testing.assert_allclose(ds["test"]["u"][0], r["u"][k], atol=5.1e-7)


def test_resample_zoh_and_linear():
    t = np.array([0.0, 1.0, 3.0])
    v = np.array([0.0, 1.0, 5.0])
    g = np.array([0.0, 0.5, 1.0, 2.0, 3.0])
    np.testing.assert_allclose(resample(t, v, g, "zoh"), [0, 0, 1, 1, 5])
    np.testing.assert_allclose(resample(t, v, g, "linear"), [0, 0.5, 1, 3, 5])


def test_unequal_lengths_are_cut_into_segments(tmp_path, runs):
    long = dict(runs[0])
    files = [write_csv(tmp_path / f"run{i}.csv", run_rows(r)) for i, r in enumerate(runs[1:4])]
    short = {k: v[:50] for k, v in long.items()}
    files.append(write_csv(tmp_path / "short.csv", run_rows(short)))
    man = _import(files, tmp_path / "ds")
    assert man["n_samples"] == 50
    segs = {r["run"]: r["segments"] for rs in man["source"]["runs"].values() for r in rs}
    assert segs["short.csv"] == 1 and segs["run0.csv"] == 121 // 50
    assert man["source"]["dropped_samples"]["run0.csv"] == 121 - 2 * 50


def test_partial_outputs_record_C(tmp_path, clean):
    man = _import(clean, tmp_path / "ds", outputs="h2 [m]")
    assert man["p"] == 1 and man["C"] == [[0.0, 1.0]]
    ds = load_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(ds["train"]["y"][..., 0], ds["train"]["x"][..., 1])
    with pytest.raises(RecordError, match="'q' is not a --states column"):
        _import(clean, tmp_path / "ds2", outputs="q")


# --- dirty files: each case names file, row (line) and column; nothing is written -----

def _dirty(tmp_path, runs, edit, **kw):
    rows = run_rows(runs[0])
    header = list(COLUMNS)
    rows, header = edit(rows, header)
    bad = write_csv(tmp_path / "dirty.csv", rows, header)
    others = [write_csv(tmp_path / f"ok{i}.csv", run_rows(r)) for i, r in enumerate(runs[1:3])]
    out = tmp_path / "out"
    with pytest.raises(RecordError) as exc:
        _import([*others, bad], out, **kw)
    assert not out.exists()  # nothing written, not even the folder
    return str(exc.value)


def test_dirty_missing_column(tmp_path, runs):
    def edit(rows, header):
        return [r[:2] + r[3:] for r in rows], header[:2] + header[3:]
    msg = _dirty(tmp_path, runs, edit)
    assert "dirty.csv" in msg and "missing column 'h2 [m]'" in msg and "line 1" in msg


def test_dirty_non_monotonic_time(tmp_path, runs):
    def edit(rows, header):
        rows[7][0], rows[8][0] = rows[8][0], rows[7][0]
        return rows, header
    msg = _dirty(tmp_path, runs, edit)
    assert "dirty.csv: row 9 (line 10), column 'time [s]': time goes backwards" in msg


def test_dirty_duplicate_time(tmp_path, runs):
    def edit(rows, header):
        rows[4][0] = rows[3][0]
        return rows, header
    msg = _dirty(tmp_path, runs, edit)
    assert "dirty.csv: row 5 (line 6), column 'time [s]': duplicate time" in msg
    assert "row 4 (line 5)" in msg


def test_dirty_non_numeric_cell(tmp_path, runs):
    def edit(rows, header):
        rows[11][3] = "1.2V"
        return rows, header
    msg = _dirty(tmp_path, runs, edit)
    assert "dirty.csv: row 12 (line 13), column 'u1 [V]': non-numeric cell '1.2V'" in msg


def test_dirty_run_too_short(tmp_path, runs):
    def edit(rows, header):
        return rows[:15], header
    msg = _dirty(tmp_path, runs, edit)
    assert "dirty.csv" in msg and "too short: 15 samples" in msg and "needs 21" in msg


def test_dirty_nan_refused_with_count_and_filled_on_request(tmp_path, runs):
    def edit(rows, header):
        rows[5][1], rows[6][1], rows[20][4] = "", "nan", "NA"
        return rows, header
    msg = _dirty(tmp_path, runs, edit)
    assert msg.startswith("3 missing (NaN) cells")
    assert "dirty.csv: h1 [m]: 2 (first at" in msg and "row 6 (line 7)" in msg
    assert "dirty.csv: u2 [V]: 1" in msg and "--fill linear" in msg
    man = _import(sorted(tmp_path.glob("*.csv")), tmp_path / "filled", fill="linear")
    assert man["source"]["missing_cells"]["dirty.csv: h1 [m]"]["count"] == 2
    ds = load_dataset(tmp_path / "filled")
    sp = next(s for s, rs in man["source"]["runs"].items() if rs[0]["run"] == "dirty.csv")
    h = runs[0]["h"][:, 0]
    want = h[4] + (h[7] - h[4]) * np.array([1, 2]) / 3  # linear in time between rows 4, 7
    np.testing.assert_allclose(ds[sp]["y"][0, 5:7, 0], want, atol=1e-6)


def test_nan_time_cell_refused(tmp_path, runs):
    def edit(rows, header):
        rows[2][0] = ""
        return rows, header
    msg = _dirty(tmp_path, runs, edit, fill="linear")
    assert "row 3 (line 4), column 'time [s]': missing or non-finite time" in msg


def test_output_folder_checked_before_reading(tmp_path, clean):
    out = tmp_path / "busy"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        _import([tmp_path / "nope.csv"], out)  # refused before the missing file is seen
    assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_cli_import_and_error_exit(tmp_path, clean, capsys):
    out = tmp_path / "ds"
    args = ["dataset", "import", *map(str, clean), "--time", "time [s]", "--states",
            "h1 [m],h2 [m]", "--inputs", "u1 [V],u2 [V]", "--out", str(out),
            "--split", "0.6,0.2,0.2"]
    assert main(args) == 0
    assert "5 runs -> train 3 trajectories, val 1 trajectories, test 1" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text())["source"]["split"] == [0.6, 0.2, 0.2]
    bad = args[:]
    bad[bad.index("--states") + 1] = "h1 [m],h3"
    bad[bad.index("--out") + 1] = str(tmp_path / "ds2")
    assert main(bad) == 2
    err = capsys.readouterr().err
    assert "missing column 'h3'" in err and "nothing was written" in err
    assert not (tmp_path / "ds2").exists()


def test_too_few_runs_for_the_split(tmp_path, clean):
    with pytest.raises(RecordError, match="2 run\\(s\\) cannot give train, val"):
        _import(clean[:2], tmp_path / "ds")


def test_fixture_default_size(tmp_path):
    files = write_fixture(tmp_path / "csv")
    assert len(files) == 7 and files[0].read_text().splitlines()[0] == ",".join(COLUMNS)


def test_npz_dirty_cells_and_missing_column(tmp_path, runs):
    r = runs[0]
    cols = {"time [s]": r["t"], "h1 [m]": r["h"][:, 0], "h2 [m]": r["h"][:, 1],
            "u1 [V]": r["u"][:, 0].astype(str), "u2 [V]": r["u"][:, 1]}
    cols["u1 [V]"][6] = "off"
    np.savez(tmp_path / "a.npz", **cols)
    with pytest.raises(RecordError, match=r"a.npz: row 7 \(index 6\), column 'u1 \[V\]': "
                                          r"non-numeric cell 'off'"):
        _import([tmp_path / "a.npz"], tmp_path / "o")
    del cols["h2 [m]"]
    np.savez(tmp_path / "b.npz", **cols)
    with pytest.raises(RecordError, match="b.npz: missing column 'h2 \\[m\\]' in its npz"):
        _import([tmp_path / "b.npz"], tmp_path / "o")
    assert not (tmp_path / "o").exists()
