"""Shared parts of the observer experiments (book 6.2): the Van der Pol plant's input,
the book's printed DNN observer and ours in chain form, their Riccati design, and the
configuration keys of ``observer-estimation`` (``observer-tracking`` starts from them)."""

from __future__ import annotations

import torch

from torchdnn.observers.chain import chain_gains, output_bandwidth
from torchdnn.observers.dnn_observer import DNNObserver
from torchdnn.observers.law import observer_riccati
from torchdnn.plants.chaotic import ModifiedVanDerPol
from torchdnn.runner.schema_rules import Rule
from torchdnn.runner.schema_tables import GE0, GT0, INT_GE1
from torchdnn.sim import ClosedLoop, simulate
from torchdnn.sim.signals import SumOfSines

#: the config rules both observer experiments share (beside the runner's by key name)
OBSERVER_RULES = {"A": Rule(), "h": GT0, "bandwidth": GE0, "dnn_k": INT_GE1,
                  "dnn_V1_scale": GT0, "dnn_K1": GT0, "dnn_t_on": GE0}


#: observer-estimation variants: key -> (display name, colour), one colour per variant
VARIANTS = {
    "dnn_observer": ("DNN observer, chain form + 6.45 (ours)", "tab:blue"),
    "high_gain": ("high-gain observer 8.12 (no model)", "tab:orange"),
    "ekf": ("EKF with the true model (reference)", "tab:green"),
    "luenberger": ("book DNN observer 6.36, L2 = 0", "tab:red"),
    "delay_term": ("book DNN observer 6.36, delay term", "tab:purple"),
}
BOOK_VARIANTS = ("luenberger", "delay_term")


def input_signal(amplitude: list[float], frequency: list[float]) -> SumOfSines:
    """The experiments' input: per channel the sines ``amplitude`` (input units) at
    ``frequency`` (Hz) in the first channel and at ``1.3 frequency`` in the second."""
    a = torch.tensor(amplitude, dtype=torch.float64)
    f = torch.tensor(frequency, dtype=torch.float64)
    return SumOfSines(torch.stack([a, a]), torch.stack([f, 1.3 * f]))


def make_observer(cfg, *, delay: bool, noise: bool) -> DNNObserver:
    """The book's printed design: single-layer DNN observer of the Van der Pol state from
    ``y = x1`` (``C = (1, 0)``), ``A``, ``L1`` (``L2``, ``h``) of the config, input term
    ``B u`` with the known ``B = I``, ``W1(0) = 0``."""
    return DNNObserver(2, [[1.0, 0.0]], 2, A=cfg["A"], L1=cfg["L1"],
                       L2=cfg["L2"] if delay else None, h=cfg["h"] if delay else None,
                       input_mode="direct", x_hat0=cfg["x_hat0"], noise=noise)


def measured_bandwidth(cfg) -> float:
    """RMS frequency (rad/s) of the noise-free ``y = x1`` recorded over the first
    ``calibration`` s of the plant under the experiment's input (a sensor record taken
    before the observer is designed; :func:`~torchdnn.observers.chain.output_bandwidth`)."""
    loop = ClosedLoop({"plant": ModifiedVanDerPol(),
                       "u": input_signal(cfg["u_amplitude"], cfg["u_frequency"])},
                      {"plant.u": "u.value"})
    tr = simulate(loop, (0.0, cfg["calibration"]), cfg["dt"], method=cfg["method"],
                  compile=cfg["compile"], progress=False)
    return output_bandwidth(tr.t, tr["plant.x"][:, 0, 0])


def chain_observer(cfg, bandwidth: float, *, noise: bool) -> DNNObserver:
    """Ours: the DNN observer 6.36 in chain form (:mod:`torchdnn.observers.chain`) with
    poles at ``-bandwidth``, the network ``w1^T sigma(V1 x_hat)`` (``dnn_k`` hidden units,
    ``V1`` fixed, Gaussian with std ``dnn_V1_scale``, seed ``dnn_seed``) in the x2 row."""
    A, L = chain_gains(bandwidth, 2)
    g = torch.Generator().manual_seed(int(cfg["dnn_seed"]))
    V1 = cfg["dnn_V1_scale"] * torch.randn(cfg["dnn_k"], 2, generator=g, dtype=torch.float64)
    return DNNObserver(2, [[1.0, 0.0]], 2, A=A, Ly=L, k=cfg["dnn_k"], V1=V1,
                       input_mode="direct", x_hat0=cfg["x_hat0"], noise=noise,
                       network_rows=[1])


#: the config keys of the observer's Riccati design (:func:`design_riccati`)
DESIGN_KEYS = ("delta", "Q0", "Lambda4", "Lambda_d", "Lambda_f", "Lambda_xi2", "Lambda3")


def design_riccati(obs: DNNObserver, **design: float):
    """The observer's Riccati design (:func:`~torchdnn.observers.observer_riccati`) with
    the experiment's :data:`DESIGN_KEYS` as keyword arguments."""
    return observer_riccati(obs, **design)



ESTIMATION_DEFAULTS = {
    "t_end": 20.0, "dt": 0.02, "method": "heun", "compile": "trace", "record_every": 2,
    "transient": 10.0,
    "calibration": 10.0, "bandwidth": 0.0, "bandwidth_factor": 12.0,
    "dnn_k": 20, "dnn_V1_scale": 0.5, "dnn_seed": 0, "dnn_K1": 2.0, "dnn_t_on": 1.0,
    "dnn_robust": False, "dnn_state_term": False,
    "hg_K1": 2.0, "hg_K2": 1.0, "ekf_Q": 1e-3, "ekf_R": 1e-2, "ekf_P0": 0.1,
    "A": [[-1.0, 1.0], [-1.0, -1.0]], "L1": [4.0, 2.0], "L2": [0.0, 0.2], "h": 0.2,
    "K1": 0.3, "delta": 0.01, "Q0": 0.1, "Lambda4": 30.0, "Lambda_d": 3.0,
    "Lambda_f": 1e4, "Lambda_xi2": 1e4, "Lambda3": 0.01, "state_term": True,
    "robust": True, "x_hat0": [0.5, 0.0],
    "u_amplitude": [0.5, 0.3], "u_frequency": [0.1, 0.37],
    "noise": 0.05, "noise_hold": 0.05, "noise_tf": 0.02, "seed": 0,
}


# --show-config: one line per key, with its unit (see ``experiment(key_help=...)``);
# the modified Van der Pol (Ricalde eq. 32) is dimensionless: "state units" for x, y.
ESTIMATION_HELP = {
    "calibration": "length of the noise-free y record whose RMS frequency sets the "
                   "bandwidth (s)",
    "bandwidth": "poles of the chain-form DNN and high-gain observers (all at -bandwidth); "
                 "0: bandwidth_factor x the measured RMS frequency of y (rad/s)",
    "bandwidth_factor": "bandwidth / measured RMS frequency of y when bandwidth = 0 (-)",
    "dnn_k": "hidden units of the chain-form DNN observer (fixed random V1) (-)",
    "dnn_V1_scale": "standard deviation of the fixed random hidden weights V1 (-)",
    "dnn_seed": "random seed of V1 (-)",
    "dnn_K1": "learning gain K1 of law 6.45 for the chain-form DNN observer (-)",
    "dnn_t_on": "the chain-form DNN observer's weights learn from t = dnn_t_on on (after "
                "the observer's own transient, ~4 / bandwidth) (s)",
    "dnn_robust": "robustness term of 6.45 in the chain-form DNN observer's law (bool)",
    "dnn_state_term": "P2 x_hat sigma^T term of 6.45 in the chain-form DNN observer's law "
                      "(bool)",
    "hg_K1": "K1 of the high-gain observer 8.12 (eps = 1 / bandwidth) (-)",
    "hg_K2": "K2 of the high-gain observer 8.12 (-)",
    "ekf_Q": "process-noise intensity Q of the EKF (reference), scalar x I (state^2 s)",
    "ekf_R": "measurement-noise intensity R of the EKF (state^2 s)",
    "ekf_P0": "initial covariance P(0) of the EKF, scalar x I (state^2)",
    "A": "Hurwitz matrix A of the book's observer 6.36, 2 x 2 (1/s)",
    "L1": "Luenberger gain of the book's observer on y - y_hat, (2,) (1/s)",
    "L2": "gain of the delay term L2/h of the delay_term variant, (2,) (-)",
    "h": "delay of the delay term y(t) - y(t - h) (s)",
    "K1": "learning gain K1 of the W1 law 6.45 of the book's design, scalar x I (-)",
    "delta": "regularisation delta of C+ = (C^T C + delta I)^-1 C^T (6.39) (-)",
    "Q0": "Q0 of the Riccati pair 6.43-6.44, scalar x I (-)",
    "Lambda4": "Lambda4 splitting the x_hat^T P2 Lh C Delta cross term, scalar x I (-)",
    "Lambda_d": "Lambda_d splitting C Delta(t - h) (Krasovskii weight), scalar x I (-)",
    "Lambda_f": "normaliser Lambda_f of the unmodelled dynamics, scalar x I (-)",
    "Lambda_xi2": "normaliser Lambda_xi2 of the output noise, scalar x I (-)",
    "Lambda3": "Lambda3 of the delta N_delta Delta part of 6.39, scalar x I (-)",
    "state_term": "include the P2 x_hat sigma^T term of law 6.45 in the book's design "
                  "(bool)",
    "robust": "include the robustness term of law 6.45 in the book's design (bool)",
    "x_hat0": "initial estimate x_hat(0) of every observer, (2,) (state units)",
    "u_amplitude": "amplitudes of the sum-of-sines input, per sine (input units)",
    "u_frequency": "frequencies of the first input's sines; the second input uses 1.3 x "
                   "(Hz)",
    "noise": "bound of the measurement noise |xi| <= noise on y = x1; 0: no noisy "
             "observers (state units)",
    "noise_hold": "hold time of the random noise levels (s)",
    "noise_tf": "time constant of the first-order noise filter (s)",
    "seed": "random seed of the noise levels (-)",
}



__all__ = ["VARIANTS", "BOOK_VARIANTS", "make_observer", "measured_bandwidth", "chain_observer",
           "ESTIMATION_DEFAULTS", "ESTIMATION_HELP"]
