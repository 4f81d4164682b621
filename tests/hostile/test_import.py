"""Hostile input to `torchdnn dataset import`: non-finite cells, duplicate columns, a grid
that cannot fit, inputs inside --out, bad seeds, odd FILE arguments, quoted column names,
permuted outputs and runs of very unequal length. Each is refused with one line naming
the file, row, column or option (nothing written), or handled without loss."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.own_data_fixture import COLUMNS, IMPORT_ARGS, run_rows, simulate_runs, write_csv
from torchdnn.cli import main
from torchdnn.data.generate import load_dataset
from torchdnn.data.importer import import_records
from torchdnn.data.record_checks import RecordError, UnequalRunsWarning

ARGS = ["--time", "time [s]", "--states", "h1 [m],h2 [m]", "--inputs", "u1 [V],u2 [V]"]


@pytest.fixture(scope="module")
def runs():
    return simulate_runs(n_runs=5, horizon=6.0)


@pytest.fixture
def clean(tmp_path, runs):
    return [write_csv(tmp_path / f"run{i}.csv", run_rows(r)) for i, r in enumerate(runs)]


def _cli(files, out, *extra) -> int:
    return main(["dataset", "import", *map(str, files), *ARGS, "--out", str(out), *extra])


def _with_cell(tmp_path, runs, value: str, row: int = 3, col: int = 1, name="bad.csv"):
    rows = run_rows(runs[0])
    rows[row - 1][col] = value
    return write_csv(tmp_path / name, rows)


@pytest.mark.parametrize("value", ["inf", "-inf", "Infinity", "1e400", "-1E999"])
@pytest.mark.parametrize("fill", [[], ["--fill", "linear"]])
def test_infinite_csv_cell_refused_naming_file_row_column(tmp_path, runs, clean, capsys,
                                                          value, fill):
    bad = _with_cell(tmp_path, runs, value, row=3, col=2)
    out = tmp_path / "ds"
    assert _cli([*clean[1:], bad], out, *fill) == 2
    err = capsys.readouterr().err
    assert "bad.csv: row 3 (line 4), column 'h2 [m]': infinite value" in err, err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_infinite_npz_cell_refused(tmp_path, runs, clean, capsys):
    r = runs[0]
    u1 = r["u"][:, 0].copy()
    u1[7] = -np.inf
    np.savez(tmp_path / "bad.npz", **{"time [s]": r["t"], "h1 [m]": r["h"][:, 0],
                                      "h2 [m]": r["h"][:, 1], "u1 [V]": u1,
                                      "u2 [V]": r["u"][:, 1]})
    assert _cli([*clean[1:], tmp_path / "bad.npz"], tmp_path / "ds") == 2
    assert "bad.npz: row 8 (index 7), column 'u1 [V]': infinite value -inf" in \
        capsys.readouterr().err


def test_duplicate_column_name_refused(tmp_path, runs, clean, capsys):
    rows = [r + [r[1]] for r in run_rows(runs[0])]
    bad = write_csv(tmp_path / "dup.csv", rows, [*COLUMNS, "h1 [m]"])
    assert _cli([*clean[1:], bad], tmp_path / "ds") == 2
    err = capsys.readouterr().err
    assert "dup.csv: column 'h1 [m]' appears 2 times in the CSV header (line 1, columns " \
           "[2, 6])" in err, err


def test_tiny_period_refused_before_allocating(tmp_path, clean, capsys, monkeypatch):
    monkeypatch.setenv("TORCHDNN_MEMORY_LIMIT", "200M")
    out = tmp_path / "ds"
    assert _cli(clean, out, "--period", "1e-7") == 2
    err = capsys.readouterr().err
    assert "--period 1e-07: needs about" in err and "refused before allocating" in err, err
    assert not out.exists()


def test_tiny_period_under_a_memory_limit_in_a_subprocess(tmp_path, clean):
    """The real thing, bounded: under `ulimit -v` (4 GB; torch alone maps ~1.5 GB) the
    import with --period 1e-7 (3e8 samples per run) ends in the refusal, not in a
    MemoryError traceback or the kernel's OOM killer."""
    files = " ".join(f"'{f}'" for f in clean)
    cmd = textwrap.dedent(f"""\
        ulimit -v 4000000; exec {sys.executable} -m torchdnn.cli dataset import {files} \
        --time 'time [s]' --states 'h1 [m],h2 [m]' --inputs 'u1 [V],u2 [V]' \
        --out '{tmp_path / "ds"}' --period 1e-7""")
    proc = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "refused before allocating" in proc.stderr and "Traceback" not in proc.stderr


def test_out_holding_the_inputs_refused_even_with_force(tmp_path, clean, capsys):
    before = [f.read_bytes() for f in clean]
    assert _cli(clean, tmp_path, "--force") == 2
    assert "input file inside --out" in capsys.readouterr().err
    assert [f.read_bytes() for f in clean] == before


def test_negative_seed_is_a_clean_error(tmp_path, clean, capsys):
    assert _cli(clean, tmp_path / "ds", "--seed=-1") == 2
    err = capsys.readouterr().err
    assert "--seed: expected an integer 0 <= seed" in err and "Traceback" not in err


def test_folder_as_file(tmp_path, clean, capsys):
    (tmp_path / "sub").mkdir()
    assert _cli([*clean, tmp_path / "sub"], tmp_path / "ds") == 2
    assert "sub: is a folder; FILE must be a CSV or .npz file" in capsys.readouterr().err


def test_csv_named_npz(tmp_path, clean, capsys):
    fake = tmp_path / "fake.npz"
    fake.write_bytes(clean[0].read_bytes())
    assert _cli([*clean[1:], fake], tmp_path / "ds") == 2
    err = capsys.readouterr().err
    assert "fake.npz: named .npz but not an npz (zip) archive" in err and "pickle" not in err


def test_upper_case_npz_extension_read_as_npz(tmp_path, runs, clean):
    r = runs[0]
    np.savez(tmp_path / "r.npz", **{"time [s]": r["t"], "h1 [m]": r["h"][:, 0],
                                    "h2 [m]": r["h"][:, 1], "u1 [V]": r["u"][:, 0],
                                    "u2 [V]": r["u"][:, 1]})
    (tmp_path / "r.npz").rename(tmp_path / "R.NPZ")
    man = import_records([*clean[1:], tmp_path / "R.NPZ"], out=tmp_path / "ds", **IMPORT_ARGS)
    assert sum(man["splits"].values()) == 5


def test_quoted_column_name_with_a_comma_is_selectable(tmp_path, runs):
    header = ["time [s]", "flow, in [l/s]", "h2 [m]", "u1 [V]", "u2 [V]"]
    files = [write_csv(tmp_path / f"q{i}.csv", run_rows(r), header) for i, r in enumerate(runs)]
    man = import_records(files, out=tmp_path / "ds", time="time [s]",
                         states='"flow, in [l/s]",h2 [m]', inputs="u1 [V],u2 [V]")
    assert man["source"]["columns"]["x"] == ["flow, in [l/s]", "h2 [m]"]
    assert man["units"]["x"] == ["l/s", "m"]


def test_same_file_three_times_refused(tmp_path, clean, capsys):
    assert _cli([clean[0], clean[0], clean[0], *clean[1:]], tmp_path / "ds") == 2
    assert "run0.csv: given twice" in capsys.readouterr().err


def test_permuted_outputs_record_C(tmp_path, clean):
    man = import_records(clean, out=tmp_path / "ds", **(IMPORT_ARGS | {
        "outputs": "h2 [m],h1 [m]"}))
    assert man["C"] == [[0.0, 1.0], [1.0, 0.0]]
    ds = load_dataset(tmp_path / "ds")
    y, x = ds["train"]["y"], ds["train"]["x"]
    np.testing.assert_array_equal(y, x @ np.asarray(man["C"]).T)
    assert json.loads((tmp_path / "ds" / "manifest.json").read_text())["C"] == man["C"]


def test_very_unequal_run_lengths_warn(tmp_path):
    """One run 20x longer than the others: cut into segments of the shortest run's
    length it alone holds most of the data, whatever split it lands in."""
    long = simulate_runs(n_runs=1, horizon=60.0, seed=3)
    short = simulate_runs(n_runs=4, horizon=3.0, seed=4)
    files = [write_csv(tmp_path / f"r{i}.csv", run_rows(r))
             for i, r in enumerate(long + short)]
    with pytest.warns(UnequalRunsWarning, match="runs of very unequal length"):
        import_records(files, out=tmp_path / "ds", **IMPORT_ARGS)


def test_equal_runs_do_not_warn(tmp_path, clean, recwarn):
    import_records(clean, out=tmp_path / "ds", **IMPORT_ARGS, split=(0.6, 0.2, 0.2))
    assert not [w for w in recwarn if issubclass(w.category, UnequalRunsWarning)]


def test_nan_still_reported_as_missing_not_infinite(tmp_path, runs, clean):
    bad = _with_cell(tmp_path, runs, "nan")
    with pytest.raises(RecordError, match="missing \\(NaN\\) cells"):
        import_records([*clean[1:], bad], out=tmp_path / "ds", **IMPORT_ARGS)


@pytest.mark.slow
def test_sigterm_during_import_writes_nothing_and_exits_143(tmp_path):
    """SIGTERM while a large CSV is being read: exit 143, no folder left behind (it was
    created empty by the import), no lock or staging leftover; a rerun is possible."""
    from tests.hostile.signals import signal_when
    from torchdnn.io import lock_path

    t = np.arange(600_000) * 0.01
    table = np.column_stack([t, np.sin(t), np.cos(t), np.sin(2 * t), np.cos(3 * t)])
    files = []
    for i in range(3):
        path = tmp_path / f"big{i}.csv"
        np.savetxt(path, table, delimiter=",", fmt="%.6f", header=",".join(COLUMNS),
                   comments="")
        files.append(str(path))
    out = tmp_path / "ds"
    proc = signal_when(["dataset", "import", *files, *ARGS, "--out", str(out)],
                       lambda: out.is_dir(), delay=1.0)
    assert proc.returncode == 143, proc.stderr[-2000:]
    assert not out.exists() and not lock_path(out).exists()
