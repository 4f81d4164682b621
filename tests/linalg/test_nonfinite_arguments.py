"""Non-finite matrix parameters fail fast and name the parameter (identifiers, laws, the
CLI); the linear-algebra solvers name a non-finite or empty argument."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from torchdnn.linalg import check_riccati_conditions, solve_lyapunov, solve_riccati
from torchdnn.linalg.matrices import as_matrix

# ---------------------------------------------------------------- non-finite parameters

# Before the fix these hung (or crashed the process) inside LAPACK's geev, so they run
# in a child process with a deadline: a hang or a crash fails the test instead of the run.
NONFINITE_PROBES = textwrap.dedent("""
    import json, math, sys, torch
    from torchdnn.identifiers import DNNIdentifier
    from torchdnn.laws import SlidingModeLaw, RiccatiLaw
    from torchdnn.identifiers.multilayer import MultilayerDNN
    from torchdnn.linalg import solve_riccati, check_riccati_conditions
    inf, nan = float("inf"), float("nan")
    I = torch.eye(2, dtype=torch.float64)
    probes = {
        "dnn_A_inf": lambda: DNNIdentifier(3, 3, A=inf),
        "dnn_A_nan_matrix": lambda: DNNIdentifier(2, 2, A=[[-1.0, nan], [0.0, -1.0]]),
        "multilayer_A_inf": lambda: MultilayerDNN(2, 1, A=-inf),
        "sliding_P_inf": lambda: SlidingModeLaw(DNNIdentifier(3, 3), P=inf),
        "riccati_law_Q_inf": lambda: RiccatiLaw(DNNIdentifier(2, 2), Q=inf),
        "riccati_A_inf": lambda: solve_riccati(-inf * I, I, I),
        "conditions_A_inf": lambda: check_riccati_conditions(inf * I, I, I),
    }
    out = {}
    for name, f in probes.items():
        try:
            f()
            out[name] = "no error"
        except Exception as exc:
            out[name] = f"{type(exc).__name__}: {exc}"
    from torchdnn.cli import main
    out["cli_rc"] = main(["run", "lorenz-tracking", "--set", "A=.inf", "--quiet",
                          "--out", sys.argv[1]])
    print(json.dumps(out))
""")


def test_nonfinite_matrix_parameters_fail_fast_naming_the_parameter(tmp_path, capfd):
    proc = subprocess.run([sys.executable, "-c", NONFINITE_PROBES, str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    expect = {"dnn_A_inf": "A:", "dnn_A_nan_matrix": "A:", "multilayer_A_inf": "A:",
              "sliding_P_inf": "P:", "riccati_law_Q_inf": "Q:", "riccati_A_inf": "A must",
              "conditions_A_inf": "A must"}
    for name, prefix in expect.items():
        assert res[name].startswith("ValueError: " + prefix), (name, res[name])
        assert "finite" in res[name], (name, res[name])
    assert res["cli_rc"] == 2
    assert "A: expected finite entries, got inf" in proc.stderr
    assert not (tmp_path / "run").exists()  # nothing computed, no empty folder left


@pytest.mark.parametrize("value", [float("nan"), [1.0, float("inf")],
                                   [[1.0, 0.0], [float("-inf"), 1.0]]])
def test_as_matrix_rejects_nonfinite(value):
    with pytest.raises(ValueError, match=r"^K: expected finite entries"):
        as_matrix("K", value, 2)


def test_as_matrix_rejects_non_numbers():
    with pytest.raises(ValueError, match=r"^K: expected a number, vector or matrix"):
        as_matrix("K", "abc", 2)


# ------------------------------------------------------------------ Riccati / Lyapunov

I2 = torch.eye(2, dtype=torch.float64)


def _with(M, i, j, v):
    M = M.clone()
    M[i, j] = v
    return M


@pytest.mark.parametrize(("arg", "bad"), [("A", float("nan")), ("R", float("inf")),
                                          ("Q", float("nan"))])
def test_solve_riccati_names_the_nonfinite_argument(arg, bad):
    mats = {"A": -I2, "R": 0.5 * I2, "Q": I2}
    mats[arg] = _with(mats[arg], 0, 1, bad)
    # before: NaN in A was reported as "A_hurwitz failed"
    with pytest.raises(ValueError, match=rf"^{arg} must have finite entries; {arg}\[0, 1\]"):
        solve_riccati(mats["A"], mats["R"], mats["Q"])
    with pytest.raises(ValueError, match=rf"^{arg} must have finite entries"):
        check_riccati_conditions(mats["A"], mats["R"], mats["Q"])


@pytest.mark.parametrize("arg", ["A", "Q"])
def test_solve_lyapunov_names_the_nonfinite_argument(arg):
    mats = {"A": -I2, "Q": I2}
    mats[arg] = _with(mats[arg], 1, 1, float("nan"))
    # before: NaN in Q came back as an all-NaN P
    with pytest.raises(ValueError, match=rf"^{arg} must have finite entries; {arg}\[1, 1\]"):
        solve_lyapunov(mats["A"], mats["Q"])


def test_empty_matrices_are_named():
    z = torch.zeros(0, 0, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"^A must be \(\.\.\., n, n\) with n >= 1"):
        solve_lyapunov(z, z)
    with pytest.raises(ValueError, match=r"^A must be \(\.\.\., n, n\) with n >= 1"):
        solve_riccati(z, z, z)
    with pytest.raises(ValueError, match=r"^R must be \(\.\.\., n, n\) with n >= 1"):
        solve_riccati(-I2, z, I2)


def test_finite_inputs_still_solve():
    # analytic: A = -I, R = r I, Q = I: r p^2 - 2 p + 1 = 0, stabilising p = (1 - sqrt(1-r))/r
    r = 0.5
    P = solve_riccati(-I2, r * I2, I2)
    torch.testing.assert_close(P, (1 - (1 - r) ** 0.5) / r * I2, rtol=1e-10, atol=0)
    torch.testing.assert_close(solve_lyapunov(-I2, I2), 0.5 * I2, rtol=1e-12, atol=0)
