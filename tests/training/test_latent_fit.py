"""``torchdnn fit`` on input-output records (latent state): the subspace start, the
least-squares initial state, the short-budget mechanics of fit / score / load_model and
every refusal message. The full-budget comparison on the fixtures is
tests/training/test_latent_fit_fixtures.py (slow)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.linalg import expm

from tests import io_fixtures as fx
from torchdnn.cli import main  # noqa: E402
from torchdnn.data.generate import load_dataset  # noqa: E402
from torchdnn.data.io_records import import_io_records  # noqa: E402
from torchdnn.training.fit import load_model  # noqa: E402
from torchdnn.training.latent import LatentModel, least_squares_encoder  # noqa: E402
from torchdnn.training.latent_fit import (  # noqa: E402
    LatentFitError,
    check_trained_step,
    choose_substeps,
    score,
    train_latent,
)
from torchdnn.training.subspace import identify_linear  # noqa: E402

NORM = {"u_mean": [0.0], "u_std": [1.0], "y_mean": [0.0], "y_std": [1.0]}


def linear_record(A: np.ndarray, B: np.ndarray, C: np.ndarray, T: float, n: int,
                  seed: int, noise: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``(u (n, 1), y (n, 1))`` of ``x' = A x + B u`` under a zero-order-hold random
    input, exactly discretised (matrix exponential)."""
    rng = np.random.default_rng(seed)
    k = A.shape[0]
    M = expm(np.block([[A, B], [np.zeros((1, k + 1))]]) * T)
    Ad, Bd = M[:k, :k], M[:k, k:]
    u = np.repeat(rng.standard_normal(n // 5 + 1), 5)[:n, None]
    x = np.zeros(k)
    ys = []
    for j in range(n):
        ys.append(C @ x)
        x = Ad @ x + Bd @ u[j]
    return u, np.asarray(ys) + noise * rng.standard_normal((n, 1))


def write_linear(folder: Path, A, T: float, n: int = 400) -> Path:
    """A dataset of two records of a 2-state linear system (train and test)."""
    B, C = np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    folder.mkdir(parents=True, exist_ok=True)
    files = []
    for seed in (1, 2):
        u, y = linear_record(A, B, C, T, n, seed)
        files.append(fx.write_record(folder / f"r{seed}.csv",
                                     {"t": np.arange(n) * T, "u": u[:, 0], "y": y[:, 0]},
                                     ["time [s]", "u [V]", "y [m]"]))
    import_io_records([files[0]], test=[files[1]], time="time [s]", inputs="u [V]",
                      outputs="y [m]", order=2, out=folder / "ds")
    return folder / "ds"


def test_subspace_recovers_continuous_poles():
    """Noise-free 2-state system, poles -0.5 +- 2j 1/s at T = 0.1 s: the continuous-time
    eigenvalues of the identified model within 1e-3 relative (a similarity transform
    keeps them; the error of PO-MOESP without noise is the lstsq rounding)."""
    A = np.array([[0.0, 1.0], [-4.25, -1.0]])
    u, y = linear_record(A, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]), 0.1, 600, 0)
    lin = identify_linear([u], [y], 2, 0.1)
    ev = np.sort_complex(np.linalg.eigvals(lin["A"]))
    np.testing.assert_allclose(ev, np.sort_complex(np.linalg.eigvals(A)), rtol=1e-3)


def test_least_squares_encoder_recovers_initial_state():
    """The linear model's encoder gives back the x0 a noise-free free run started from
    (its output is affine in x0: exact up to rounding)."""
    m = LatentModel("linear", 2, 1, 1, period=0.1, substeps=2, init_samples=10, norm=NORM)
    m.set_linear({"A": [[0.0, 1.0], [-4.0, -0.5]], "B": [[0.0], [1.0]], "c": [0.1, 0.0],
                  "C": [[1.0, 0.3]]})
    least_squares_encoder(m)
    x0 = torch.tensor([[0.7, -1.2]], dtype=torch.float64)
    u = torch.randn(1, 30, 1, dtype=torch.float64)
    with torch.no_grad():
        y = m.simulate_normalised(u, x0)
        np.testing.assert_allclose(m.encode(u, y).numpy(), x0.numpy(), atol=1e-9)


@pytest.fixture(scope="module")
def short_tanks(tmp_path_factory):
    """Tank records of 200 samples: training est (the last 20 % for validation), test val."""
    root = tmp_path_factory.mktemp("lat")
    paths = []
    for seed, name in ((4, "est.csv"), (5, "val.csv")):
        rec = {k: v[:200] for k, v in fx.tank_record(seed).items()}
        paths.append(fx.write_record(root / name, rec, fx.TANK_COLUMNS))
    import_io_records([paths[0]], test=[paths[1]], **fx.TANK_IMPORT, out=root / "ds")
    return root / "ds"


def test_fit_scores_and_load_model_reproduces(short_tanks, tmp_path, capsys):
    """All three models for a 6 s budget: finite scores in V, the per-output keys, the
    plot, a dnn that is never selected worse than the linear model it starts from
    (selection criterion), and load_model's free run giving the reported RMS (same
    substeps, ZOH input, encoder: identical to rounding)."""
    out = tmp_path / "fit"
    rc = main(["fit", str(short_tanks), "--out", str(out), "--budget", "6", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    assert "RMS in the output's units (level [V]: V)" in cap.out
    met = json.loads((out / "metrics.json").read_text())
    assert met["scored_split"] == "test" and met["initial_state"]["init_samples"] == 20
    for name in ("linear", "dnn", "mlp"):
        assert math.isfinite(met[f"rms_{name}"]) and met[f"rms_{name}"] > 0
        assert met[f"rms_{name}_level [V]"] == met[f"rms_{name}"]
        assert met[f"fit_percent_{name}"] < 100
    tr = met["training"]
    assert tr["dnn"]["val_rms_normalised_best"] <= tr["linear"]["val_rms_normalised_best"] \
        + 1e-12
    assert (out / "test_record0.png").stat().st_size > 10_000
    te = load_dataset(short_tanks)["test"]
    for name in ("linear", "dnn", "mlp"):
        model = load_model(out, model=name)
        u, y = torch.as_tensor(te["u"]), torch.as_tensor(te["y"])
        with torch.no_grad():
            s = model(u, y[:, :model.init_samples])
        assert float((s - y).pow(2).mean().sqrt()) == pytest.approx(met[f"rms_{name}"],
                                                                     rel=1e-9)


def test_substeps_chosen_and_refused(tmp_path, capsys):
    """Poles -0.5 +- 5j 1/s sampled every 0.5 s: |lambda| T ~ 2.5 > 2 needs 2 RK4
    substeps (chosen by default); --substeps 1 is refused with the reason, exit 2."""
    A = np.array([[0.0, 1.0], [-25.25, -1.0]])
    ds = write_linear(tmp_path, A, 0.5)
    rc = main(["fit", str(ds), "--out", str(tmp_path / "o1"), "--model", "linear",
               "--substeps", "1", "--budget", "2", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert "--substeps 1: the fastest mode of the linear model" in err
    assert "outside RK4's stability region" in err and "give --substeps >= 2" in err
    rc = main(["fit", str(ds), "--out", str(tmp_path / "o2"), "--model", "linear",
               "--budget", "2", "--quiet"])
    assert rc == 0, capsys.readouterr().err
    met = json.loads((tmp_path / "o2" / "metrics.json").read_text())
    assert met["settings"]["substeps"] == 2
    # noise-free linear data: the free run is near exact, up to RK4's error at
    # |lambda| h = 1.25 against the exact zero-order-hold response (~3 % here)
    assert met["fit_percent_linear"] > 95


def test_stiff_refusals():
    with pytest.raises(LatentFitError, match=r"needs 100 RK4 substeps per sample .* more "
                                             r"than 64: the model is too stiff"):
        choose_substeps(200.0, 1.0, None, "linear")


def test_mode_faster_than_sampling_is_moved():
    """Poles -1 and -40 1/s at T = 1 s: the fast mode's discrete eigenvalue e^-40 (with
    noise, any sign) has no real logarithm; it is moved to 0.05 (continuous -3.0 1/s)
    and reported (a noisy estimate near 0 moves to its modulus, at least 0.05), the slow
    pole kept to 2 %."""
    A = np.array([[0.0, 1.0], [-40.0, -41.0]])
    u, y = linear_record(A, np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]]), 1.0, 400, 0,
                         noise=1e-4)
    lin = identify_linear([u], [y], 2, 1.0)
    assert len(lin["adjusted_eigenvalues"]) == 1
    old, new = lin["adjusted_eigenvalues"][0]
    assert old < 0.05 and new == pytest.approx(max(abs(old), 0.05))
    ev = np.sort(np.linalg.eigvals(lin["A"]).real)
    assert ev[0] == pytest.approx(math.log(new), rel=1e-6)
    assert ev[1] == pytest.approx(-1.0, rel=0.02)


def _unstable(kind: str = "linear") -> LatentModel:
    m = LatentModel(kind, 2, 1, 1, period=1.0, substeps=1, init_samples=5, norm=NORM)
    m.set_linear({"A": [[30.0, 0.0], [0.0, 30.0]], "B": [[1.0], [1.0]], "c": [0.0, 0.0],
                  "C": [[1.0, 1.0]]})
    with torch.no_grad():
        m.e.fill_(1.0)
    return m


def _recs(n: int = 400):
    rng = np.random.default_rng(0)
    return [(rng.standard_normal((n, 1)), rng.standard_normal((n, 1)))]


def test_diverged_training_is_an_error():
    """x' = 30 x simulated over 128 samples overflows: non-finite loss, the best weights
    (the same) restored, the third time an error naming the model."""
    with pytest.raises(LatentFitError, match=r"linear: training diverged \(non-finite "
                                             r"simulation-error loss"):
        train_latent(_unstable(), _recs(), _recs(200), seconds=20.0, lr=1e-3, window=128,
                     stride=50, batch=4, eval_every=5, seed=0)


def test_diverged_score_is_an_error():
    with pytest.raises(LatentFitError, match=r"linear: the free run of record 0 diverged "
                                             r"\(non-finite output from sample"):
        score(_unstable(), _recs(), ["y"])


def test_trained_step_outside_rk4_region_is_an_error():
    """A dnn whose Jacobian has |lambda| h ~ 5 along its free run: refused, naming the
    substeps it would need."""
    m = LatentModel("dnn", 2, 1, 1, period=1.0, substeps=1, init_samples=5, norm=NORM)
    m.set_linear({"A": [[-5.0, 0.0], [0.0, -5.0]], "B": [[0.0], [0.0]], "c": [0.0, 0.0],
                  "C": [[1.0, 0.0]]})
    with pytest.raises(LatentFitError, match=r"dnn: after training the fastest local mode "
                                             r".* rerun with --substeps 3"):
        check_trained_step(m, _recs(50))


@pytest.mark.parametrize("argv, message", [
    (["--online", "riccati"], "--online riccati: the on-line laws identify a measured full "
                              "state"),
    (["--epochs", "3"], "--epochs: input-output datasets train for a wall-time budget"),
    (["--init-samples", "40"], "--init-samples 40: the shortest validation/test record has "
                               "40 samples"),
    (["--init-samples", "30", "--window", "20"], "--init-samples 30 > --window 20"),
    (["--substeps", "0"], "--substeps"),
    (["--budget", "-1"], "--budget: expected seconds > 0"),
])
def test_refusals(short_tanks, tmp_path, capsys, argv, message):
    rc = main(["fit", str(short_tanks), "--out", str(tmp_path / "o"), *argv, "--quiet"])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "metrics.json").exists()


def test_io_options_refused_on_full_state_data(ds_dir, tmp_path, capsys):
    rc = main(["fit", str(ds_dir), "--out", str(tmp_path / "o"), "--budget", "5"])
    assert rc == 2
    assert "--budget: only for input-output datasets" in capsys.readouterr().err
    rc = main(["fit", str(ds_dir), "--out", str(tmp_path / "o"), "--online", "observer"])
    assert rc == 2
    assert "the observer runs on input-output datasets" in capsys.readouterr().err


def test_online_observer_converges(short_tanks, tmp_path, capsys):
    """The trained dnn as a Luenberger DNN observer from x_hat(0) = 0 on the test
    record: a gain from the data, an output error that starts large (the origin of the
    normalised state is ~1 output std away) and converges below 2 x the free-run RMS,
    the last tenth's RMS below the first's."""
    out = tmp_path / "fit"
    rc = main(["fit", str(short_tanks), "--out", str(out), "--model", "dnn", "--budget", "5",
               "--online", "observer", "--quiet"])
    cap = capsys.readouterr()
    assert rc == 0, cap.err
    on = json.loads((out / "metrics.json").read_text())["online"]
    assert on["model"] == "dnn" and np.all(np.isfinite(on["gain_L_per_s"]))
    assert on["t_converged"] is not None and on["t_converged"] < 200 * 4.0
    assert on["rms_over_time"][-1]["rms"] < on["rms_over_time"][0]["rms"]
    assert "observer from x_hat(0) = 0" in cap.out
    assert (out / "online.png").exists() and (out / "online.json").exists()
