"""Dataset recipes: which plant, how it is excited, sampled and split (YAML).

A recipe is a mapping (see ``datasets/README.md``)::

    name: van_der_pol            # dataset name (default: file stem)
    plant: van-der-pol           # torchdnn.plants.make_plant registry name
    params: {a: 0.0}             # keyword arguments of the plant
    x0: {low: [-2, -2], high: [2, 2]}   # uniform initial-state box (or {value: [...]})
    horizon: 10.0                # s, length of each trajectory
    dt: 0.01                     # s, integration step (rk4)
    sample_period: 0.05          # s, a whole multiple of dt
    noise_std: 0.0               # additive Gaussian measurement noise on y (scalar or per output)
    excitation:                  # summed terms; amplitudes are per-input bounds
      - {kind: sines, amplitude: 1.0, n_sines: 3, freq: [0.05, 0.5]}
      - {kind: prbs, amplitude: 0.5, hold: 0.5, binary: false}
      - {kind: chirp, amplitude: 0.5, f0: 0.05, f1: 1.0}
    n_trajectories: 64
    split: {train: 0.7, val: 0.15, test: 0.15}
    seed: 0

Bounds: a ``sines`` term draws, per trajectory and input, ``n_sines`` amplitudes uniform in
``[0, amplitude / n_sines]`` (so ``|term| <= amplitude``), frequencies uniform in ``freq``
(Hz) and phases uniform in ``[0, 2 pi)``; ``prbs`` holds levels uniform in
``[-amplitude, amplitude]`` (``{-amplitude, +amplitude}`` when binary) for ``hold`` s;
``chirp`` sweeps ``f0 -> f1`` Hz over the horizon with an amplitude uniform in
``[0, amplitude]``. Hence ``|u_i| <= sum of the terms' amplitude_i``.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from torchdnn import yaml_loader
from torchdnn.validation import real

KINDS = {"sines": {"amplitude", "n_sines", "freq"},
         "prbs": {"amplitude", "hold", "binary"},
         "chirp": {"amplitude", "f0", "f1"}}
TOP_KEYS = {"name", "plant", "params", "x0", "horizon", "dt", "sample_period", "noise_std",
            "excitation", "n_trajectories", "split", "seed", "units"}
REQUIRED = ("plant", "horizon", "dt", "sample_period", "n_trajectories")


class RecipeError(ValueError):
    """A recipe key is missing or has a bad value; the message names the key."""


@dataclass
class Recipe:
    """A validated recipe; ``raw`` is the normalised mapping (stored in the manifest)."""

    raw: dict[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.raw[key]

    @property
    def name(self) -> str:
        return self.raw["name"]

    @property
    def steps_per_sample(self) -> int:
        return int(round(self.raw["sample_period"] / self.raw["dt"]))

    @property
    def n_samples(self) -> int:
        """Samples per trajectory, including t = 0."""
        return int(round(self.raw["horizon"] / self.raw["sample_period"])) + 1

    def split_counts(self) -> dict[str, int]:
        """Trajectories per split: floor of the fractions, remainder to ``train``."""
        n = self.raw["n_trajectories"]
        sp = self.raw["split"]
        counts = {k: int(math.floor(sp[k] * n + 1e-9)) for k in ("val", "test")}
        counts["train"] = n - counts["val"] - counts["test"]
        return {"train": counts["train"], "val": counts["val"], "test": counts["test"]}


def _num(key: str, v: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    """:func:`~torchdnn.validation.real` raising :class:`RecipeError`."""
    return real(key, v, positive=positive or nonneg, allow_zero=nonneg, error=RecipeError)


def _vec(key: str, v: Any, size: int, *, nonneg: bool = False) -> list[float]:
    """Scalar -> [v] * size; list of length ``size`` -> floats."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return [_num(key, v, nonneg=nonneg)] * size
    if not isinstance(v, (list, tuple)) or len(v) != size:
        raise RecipeError(f"{key}: expected a number or a list of {size} numbers, got {v!r}")
    return [_num(f"{key}[{i}]", e, nonneg=nonneg) for i, e in enumerate(v)]


def _range(key: str, v: Any) -> list[float]:
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise RecipeError(f"{key}: expected [low, high], got {v!r}")
    lo, hi = _num(f"{key}[0]", v[0], nonneg=True), _num(f"{key}[1]", v[1], nonneg=True)
    if hi < lo:
        raise RecipeError(f"{key}: expected low <= high, got {v!r}")
    return [lo, hi]


def validate_recipe(raw: Mapping[str, Any], *, name: str | None = None) -> Recipe:
    """Check a recipe mapping and fill the defaults; raises :class:`RecipeError`."""
    from torchdnn.plants import make_plant

    if not isinstance(raw, Mapping):
        raise RecipeError(f"recipe: expected a mapping, got {type(raw).__name__}")
    r = copy.deepcopy(dict(raw))
    unknown = set(r) - TOP_KEYS
    if unknown:
        raise RecipeError(f"{sorted(unknown)[0]}: unknown recipe key; valid keys: "
                          f"{sorted(TOP_KEYS)}")
    for k in REQUIRED:
        if k not in r:
            raise RecipeError(f"{k}: missing (required keys: {list(REQUIRED)})")
    r.setdefault("name", name or str(r["plant"]).replace("-", "_"))
    r.setdefault("params", {})
    if not isinstance(r["params"], Mapping):
        raise RecipeError(f"params: expected a mapping of plant parameters, got {r['params']!r}")
    try:
        plant = make_plant(r["plant"], **r["params"])
    except TypeError as exc:
        raise RecipeError(f"params: {exc}") from None
    except ValueError as exc:
        raise RecipeError(f"plant/params: {exc}") from None
    n, m = plant.n, plant.m
    p = int(plant.measure(plant.x0.reshape(1, -1)).shape[-1])
    for k in ("horizon", "dt", "sample_period"):
        r[k] = _num(k, r[k], positive=True)
    ratio = r["sample_period"] / r["dt"]
    if abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise RecipeError(f"sample_period: expected a whole multiple of dt={r['dt']}, "
                          f"got {r['sample_period']}")
    hs = r["horizon"] / r["sample_period"]
    if abs(hs - round(hs)) > 1e-9 * hs:
        raise RecipeError(f"horizon: expected a whole multiple of sample_period="
                          f"{r['sample_period']}, got {r['horizon']}")
    nt = r["n_trajectories"]
    if isinstance(nt, bool) or not isinstance(nt, int) or nt < 1:
        raise RecipeError(f"n_trajectories: expected an int >= 1, got {nt!r}")
    seed = r.setdefault("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise RecipeError(f"seed: expected an int >= 0, got {seed!r}")
    r["noise_std"] = _vec("noise_std", r.get("noise_std", 0.0), p, nonneg=True)
    x0 = r.get("x0", {"value": list(map(float, plant.x0.reshape(-1)[:n]))})
    if not isinstance(x0, Mapping) or not (set(x0) == {"value"} or set(x0) == {"low", "high"}):
        raise RecipeError(f"x0: expected {{value: [...]}} or {{low: [...], high: [...]}}, "
                          f"got {x0!r}")
    if "value" in x0:
        r["x0"] = {"value": _vec("x0.value", x0["value"], n)}
    else:
        lo, hi = _vec("x0.low", x0["low"], n), _vec("x0.high", x0["high"], n)
        if any(h < lo_ for lo_, h in zip(lo, hi, strict=True)):
            raise RecipeError(f"x0: expected low <= high componentwise, got {x0!r}")
        r["x0"] = {"low": lo, "high": hi}
    exc = r.get("excitation", [])  # type: ignore[misc]  # not the name of an except clause
    if not isinstance(exc, list):
        raise RecipeError(f"excitation: expected a list of terms, got {exc!r}")
    if exc and m == 0:
        raise RecipeError(f"excitation: plant {r['plant']!r} has no input (m = 0)")
    terms = []
    for i, term in enumerate(exc):
        key = f"excitation[{i}]"
        if not isinstance(term, Mapping) or term.get("kind") not in KINDS:
            raise RecipeError(f"{key}.kind: expected one of {sorted(KINDS)}, got "
                              f"{term.get('kind') if isinstance(term, Mapping) else term!r}")
        kind = term["kind"]
        bad = set(term) - KINDS[kind] - {"kind"}
        if bad:
            raise RecipeError(f"{key}.{sorted(bad)[0]}: unknown key for kind {kind!r}; valid: "
                              f"{sorted(KINDS[kind])}")
        t = {"kind": kind, "amplitude": _vec(f"{key}.amplitude", term.get("amplitude", 1.0), m,
                                             nonneg=True)}
        if kind == "sines":
            ns = term.get("n_sines", 3)
            if isinstance(ns, bool) or not isinstance(ns, int) or ns < 1:
                raise RecipeError(f"{key}.n_sines: expected an int >= 1, got {ns!r}")
            t["n_sines"] = ns
            t["freq"] = _range(f"{key}.freq", term.get("freq", [0.05, 0.5]))
        elif kind == "prbs":
            t["hold"] = _num(f"{key}.hold", term.get("hold", 0.5), positive=True)
            t["binary"] = bool(term.get("binary", False))
        else:
            t["f0"] = _num(f"{key}.f0", term.get("f0", 0.05), nonneg=True)
            t["f1"] = _num(f"{key}.f1", term.get("f1", 1.0), nonneg=True)
        terms.append(t)
    r["excitation"] = terms
    split = r.get("split", {"train": 0.7, "val": 0.15, "test": 0.15})
    if not isinstance(split, Mapping) or set(split) != {"train", "val", "test"}:
        raise RecipeError(f"split: expected {{train, val, test}} fractions, got {split!r}")
    split = {k: _num(f"split.{k}", float(v) if isinstance(v, int) else v, nonneg=True)
             for k, v in split.items()}
    if abs(sum(split.values()) - 1.0) > 1e-9:
        raise RecipeError(f"split: fractions must sum to 1, got {split}")
    r["split"] = split
    rec = Recipe(r)
    counts = rec.split_counts()
    if counts["train"] < 1:
        raise RecipeError(f"split: no training trajectory ({counts}); raise n_trajectories")
    r.setdefault("units", {})
    if not isinstance(r["units"], Mapping):
        raise RecipeError(f"units: expected a mapping signal -> unit, got {r['units']!r}")
    return rec


def load_recipe(path: str | Path) -> Recipe:
    """Read and validate a YAML recipe file."""
    path = Path(path)
    if not path.exists():
        raise RecipeError(f"recipe: no such file {path}")
    try:
        raw = yaml_loader.safe_load(path.read_text())
    except yaml_loader.YAMLError as exc:
        raise RecipeError(f"recipe {path}: invalid YAML: {exc}") from None
    return validate_recipe(raw, name=path.stem)


def as_recipe(obj: Recipe | Mapping[str, Any] | str | Path) -> Recipe:
    if isinstance(obj, Recipe):
        return obj
    if isinstance(obj, Mapping):
        return validate_recipe(obj)
    return load_recipe(obj)
