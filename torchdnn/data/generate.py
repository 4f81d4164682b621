"""Generate datasets from simulated plants and load them back with integrity checks.

Layout of a dataset folder::

    manifest.json   recipe, shapes, dtypes, units, sha256 and size of every file,
                    torchdnn version, split counts
    train.npz       t (T,) s; x (N, T, n) true states; y (N, T, p) measured outputs
    val.npz         (with measurement noise); u (N, T, m) input samples; x0 (N, n)
    test.npz

All trajectories are simulated in one batch (``torchdnn.sim.simulate``, rk4 at the
recipe's ``dt``, recorded every ``sample_period``). Random draws come from one
``torch.Generator`` seeded by the recipe's ``seed`` and the ``.npz`` zip entries carry a
fixed date, so the same recipe gives byte-identical files. Files are written atomically.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchdnn.data.recipe import Recipe, as_recipe
from torchdnn.io import atomic_write_bytes, atomic_write_json
from torchdnn.sim.signals import Chirp, RandomSteps, SignalGenerator, SumOfSines

SPLITS = ("train", "val", "test")
FORMAT_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


class DatasetError(ValueError):
    """A dataset folder is missing, corrupted or does not match its manifest."""


class Excitation(SignalGenerator):
    """Sum of scaled signal generators: ``value = sum_k scale_k * term_k(t)`` (B, m)."""

    def __init__(self, terms: list[SignalGenerator], scales: list[Tensor]):
        super().__init__()
        self.terms = torch.nn.ModuleList(terms)
        for k, s in enumerate(scales):
            self.register_buffer(f"scale{k}", s)

    def value(self, t: Tensor) -> Tensor:
        out = 0
        for k, term in enumerate(self.terms):
            v = term.value(t)
            out = out + getattr(self, f"scale{k}").to(t.dtype) * v
        return out


def build_excitation(recipe: Recipe, batch: int, gen: torch.Generator, m: int) -> Excitation:
    """Per-trajectory random excitation of the recipe (bounds: see ``recipe`` docstring)."""
    terms, scales = [], []
    dt = torch.float64
    for term in recipe["excitation"]:
        amp = torch.tensor(term["amplitude"], dtype=dt)
        if term["kind"] == "sines":
            K = term["n_sines"]
            a = torch.rand(batch, m, K, generator=gen, dtype=dt) * (amp / K)[:, None]
            lo, hi = term["freq"]
            f = lo + (hi - lo) * torch.rand(batch, m, K, generator=gen, dtype=dt)
            ph = 2 * math.pi * torch.rand(batch, m, K, generator=gen, dtype=dt)
            terms.append(SumOfSines(a, f, ph))
            scales.append(torch.ones(m, dtype=dt))
        elif term["kind"] == "prbs":
            seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
            terms.append(RandomSteps(m, term["hold"], recipe["horizon"], -1.0, 1.0, batch=batch,
                                     binary=term["binary"], seed=seed))
            scales.append(amp)
        else:
            a = torch.rand(batch, m, generator=gen, dtype=dt) * amp
            terms.append(Chirp(a, term["f0"], term["f1"], recipe["horizon"]))
            scales.append(torch.ones(m, dtype=dt))
    return Excitation(terms, scales)


def simulate_recipe(recipe: Recipe | Mapping | str | Path, *, progress: bool = False
                    ) -> dict[str, np.ndarray]:
    """Simulate all trajectories of a recipe; arrays ``t, x, y, u, x0`` (N first)."""
    from torchdnn.plants import make_plant
    from torchdnn.sim import ClosedLoop, simulate

    recipe = as_recipe(recipe)
    N = recipe["n_trajectories"]
    gen = torch.Generator().manual_seed(recipe["seed"])
    plant = make_plant(recipe["plant"], **recipe["params"])
    n, m = plant.n, plant.m
    x0 = recipe["x0"]
    if "value" in x0:
        X0 = torch.tensor(x0["value"], dtype=torch.float64).expand(N, n).clone()
    else:
        lo, hi = (torch.tensor(x0[k], dtype=torch.float64) for k in ("low", "high"))
        X0 = lo + (hi - lo) * torch.rand(N, n, generator=gen, dtype=torch.float64)
    blocks: dict[str, Any] = {"plant": plant}
    wiring = {}
    if m and recipe["excitation"]:
        blocks["u"] = build_excitation(recipe, N, gen, m)
        wiring["plant.u"] = "u.value"
    loop = ClosedLoop(blocks, wiring)
    tr = simulate(loop, (0.0, recipe["horizon"]), recipe["dt"], batch=N,
                  overrides={"plant.x": X0}, record_every=recipe.steps_per_sample,
                  progress=progress, dtype=torch.float64)
    x = tr["plant.x"].transpose(0, 1)
    y = tr["plant.y"].transpose(0, 1)
    u = tr["u.value"].transpose(0, 1) if "u" in blocks else torch.zeros(N, x.shape[1], m,
                                                                          dtype=x.dtype)
    noise = torch.tensor(recipe["noise_std"], dtype=torch.float64)
    if bool((noise > 0).any()):
        y = y + noise * torch.randn(y.shape, generator=gen, dtype=torch.float64)
    return {"t": tr.t.numpy(), "x": x.numpy(), "y": y.numpy(), "u": u.numpy(), "x0": X0.numpy()}


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """A deterministic ``.npz`` (fixed zip dates, sorted entries, deflate)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            arr = io.BytesIO()
            np.lib.format.write_array(arr, np.ascontiguousarray(arrays[name]),
                                      allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, arr.getvalue())
    return buf.getvalue()


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def generate_dataset(recipe: Recipe | Mapping | str | Path, out: str | Path | None = None, *,
                     progress: bool = False) -> Path:
    """Simulate ``recipe`` and write ``out`` (default ``datasets/generated/NAME``)."""
    from torchdnn import __version__

    recipe = as_recipe(recipe)
    out = Path(out) if out is not None else Path("datasets") / "generated" / recipe.name
    arrays = simulate_recipe(recipe, progress=progress)
    counts = recipe.split_counts()
    files: dict[str, Any] = {}
    start = 0
    blobs = {}
    for split in SPLITS:
        sl = slice(start, start + counts[split])
        start += counts[split]
        part = {"t": arrays["t"], **{k: arrays[k][sl] for k in ("x", "y", "u", "x0")}}
        data = npz_bytes(part)
        blobs[f"{split}.npz"] = data
        files[f"{split}.npz"] = {
            "sha256": sha256(data), "bytes": len(data), "trajectories": counts[split],
            "arrays": {k: {"shape": list(v.shape), "dtype": str(v.dtype)}
                       for k, v in sorted(part.items())}}
    units = {"t": "s", "x": "plant state units", "y": "plant output units",
             "u": "plant input units", **recipe["units"]}
    n, m = arrays["x"].shape[-1], arrays["u"].shape[-1]
    manifest = {"format_version": FORMAT_VERSION, "name": recipe.name,
                "torchdnn_version": __version__, "recipe": recipe.raw, "files": files,
                "splits": counts, "n": int(n), "m": int(m), "p": int(arrays["y"].shape[-1]),
                "n_samples": int(arrays["t"].shape[0]),
                "sample_period": recipe["sample_period"], "units": units}
    for fname, data in blobs.items():
        atomic_write_bytes(out / fname, data)
    atomic_write_json(out / "manifest.json", manifest)  # last: a dataset is complete with it
    return out


@dataclass
class LoadedDataset:
    """A verified dataset: ``manifest`` and ``splits[name] = {t, x, y, u, x0}`` arrays."""

    path: Path
    manifest: dict[str, Any]
    splits: dict[str, dict[str, np.ndarray]]

    def __getitem__(self, split: str) -> dict[str, np.ndarray]:
        if split not in self.splits:
            raise KeyError(f"no split {split!r}; available: {list(self.splits)}")
        return self.splits[split]

    @property
    def sample_period(self) -> float:
        return float(self.manifest["sample_period"])


def load_dataset(path: str | Path) -> LoadedDataset:
    """Load a dataset folder, verifying every file's sha256, array shapes and dtypes.

    Raises :class:`DatasetError` naming the file and what does not match.
    """
    path = Path(path)
    mpath = path / "manifest.json"
    if not mpath.exists():
        raise DatasetError(f"{path}: no manifest.json (not a dataset folder, or generation "
                           "did not finish); run `torchdnn generate RECIPE --out DIR`")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{mpath}: corrupted manifest: {exc}") from None
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{mpath}: format_version {manifest.get('format_version')!r}, "
                           f"expected {FORMAT_VERSION}")
    splits = {}
    for fname, info in manifest["files"].items():
        fpath = path / fname
        if not fpath.exists():
            raise DatasetError(f"{fpath}: missing (listed in the manifest)")
        data = fpath.read_bytes()
        digest = sha256(data)
        if digest != info["sha256"]:
            raise DatasetError(f"{fpath}: sha256 mismatch (file {digest[:12]}..., manifest "
                               f"{info['sha256'][:12]}...): the file is corrupted or was "
                               "changed; regenerate the dataset")
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise DatasetError(f"{fpath}: unreadable npz: {exc}") from None
        for k, spec in info["arrays"].items():
            if k not in arrays:
                raise DatasetError(f"{fpath}: array {k!r} missing")
            if list(arrays[k].shape) != spec["shape"] or str(arrays[k].dtype) != spec["dtype"]:
                raise DatasetError(f"{fpath}: array {k!r} has shape {list(arrays[k].shape)} "
                                   f"{arrays[k].dtype}, manifest says {spec['shape']} "
                                   f"{spec['dtype']}")
        splits[fname.removesuffix(".npz")] = arrays
    return LoadedDataset(path, manifest, splits)


def ensure_dataset(recipe: Recipe | Mapping | str | Path, out: str | Path) -> LoadedDataset:
    """Load ``out`` if it holds this recipe's dataset, else (re)generate it."""
    recipe = as_recipe(recipe)
    out = Path(out)
    if (out / "manifest.json").exists():
        try:
            ds = load_dataset(out)
            if ds.manifest["recipe"] == json.loads(json.dumps(recipe.raw)):
                return ds
        except DatasetError:
            pass
    generate_dataset(recipe, out)
    return load_dataset(out)
