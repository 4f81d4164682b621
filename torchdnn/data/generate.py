"""Generate datasets from simulated plants and load them back with integrity checks.

Layout of a dataset folder::

    manifest.json   recipe, shapes, dtypes, units, sha256 and size of every file,
                    torchdnn version, split counts
    train.npz       t (T,) s; x (N, T, n) true states; y (N, T, p) measured outputs
    val.npz         (with measurement noise); u (N, T, m) input samples; x0 (N, n)
    test.npz

Trajectories are simulated in batches of :func:`chunk_trajectories` (``torchdnn.sim.
simulate``, rk4 at the recipe's ``dt``, recorded every ``sample_period``), streamed to
disk, so memory stays bounded for large recipes. Random draws come from one
``torch.Generator`` seeded by the recipe's ``seed`` (initial states and excitations of all
trajectories first, then the measurement noise chunk by chunk; the chunking depends on the
recipe only) and the ``.npz`` zip entries carry a fixed date, so the same recipe gives
byte-identical files. A dataset appears complete or not at all: it is built in a hidden
staging folder and moved into place with its manifest last; an interrupted or diverged
generation leaves nothing that loads.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import shutil
import warnings
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchdnn.data.recipe import Recipe, as_recipe
from torchdnn.io import atomic_write_json, prepare_output_dir, staging_dir
from torchdnn.sim.signals import Chirp, RandomSteps, SignalGenerator, SumOfSines

SPLITS = ("train", "val", "test")
FORMAT_VERSION = 1
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


CHUNK_BYTES = 256 * 2**20  # working-set budget of one simulated chunk (bytes)


class DatasetError(ValueError):
    """A dataset folder is missing, corrupted or does not match its manifest."""


class GenerationFailed(DatasetError):
    """A trajectory of the recipe diverged or stopped short: nothing was written."""


class Excitation(SignalGenerator):
    """Sum of scaled signal generators: ``value = sum_k scale_k * term_k(t)`` (B, m)."""

    terms: Sequence[SignalGenerator]  # an nn.ModuleList at run time

    def __init__(self, terms: list[SignalGenerator], scales: list[Tensor]):
        super().__init__()
        self.terms = torch.nn.ModuleList(terms)  # type: ignore[assignment]  # see terms
        for k, s in enumerate(scales):
            self.register_buffer(f"scale{k}", s)

    def value(self, t: Tensor) -> Tensor:
        out: Tensor | int = 0
        for k, term in enumerate(self.terms):
            v = term.value(t)
            out = out + getattr(self, f"scale{k}").to(t.dtype) * v
        return out  # type: ignore[return-value]  # a Tensor from the first term on


def build_excitation(recipe: Recipe, batch: int, gen: torch.Generator, m: int) -> Excitation:
    """Per-trajectory random excitation of the recipe (bounds: see ``recipe`` docstring)."""
    terms: list[SignalGenerator]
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


def _x0_of(recipe: Recipe, N: int, n: int, gen: torch.Generator) -> Tensor:
    x0 = recipe["x0"]
    if "value" in x0:
        return torch.tensor(x0["value"], dtype=torch.float64).expand(N, n).clone()
    lo, hi = (torch.tensor(x0[k], dtype=torch.float64) for k in ("low", "high"))
    return lo + (hi - lo) * torch.rand(N, n, generator=gen, dtype=torch.float64)


# per-trajectory buffers of the excitation terms (first axis: trajectory)
_BATCH_BUFFERS = ("a", "f", "ph", "offset", "levels")


def _excitation_rows(exc: Excitation, sl: slice) -> Excitation:
    """The excitation of trajectories ``sl`` (a copy with per-trajectory buffers sliced)."""
    part = copy.deepcopy(exc)
    for term in part.terms:
        for name in _BATCH_BUFFERS:
            buf = getattr(term, name, None)
            if isinstance(buf, Tensor) and buf.dim() >= 2:
                setattr(term, name, buf[sl].clone())
    return part


def chunk_trajectories(recipe: Recipe, n: int, m: int, p: int) -> int:
    """Trajectories simulated together: as many as keep the recorded float64 signals of a
    chunk (about ``4 (2 n + m + p) n_samples`` numbers per trajectory, the recorder's
    copies included) under ``CHUNK_BYTES``. Depends on the recipe only, so the random
    draws per chunk, hence the bytes, are reproducible."""
    per = 8 * 4 * (2 * n + m + p + 1) * recipe.n_samples
    return max(1, min(recipe["n_trajectories"], CHUNK_BYTES // per))


def check_size(recipe: Recipe, out: Path | None = None) -> None:
    """Refuse (:class:`~torchdnn.limits.TooLargeError`, before allocating) a recipe whose
    per-trajectory draws (initial states, excitation parameters: held for all
    ``n_trajectories`` at once, twice while drawn) exceed the memory available, or whose
    dataset (float64 ``x, y, u``: staged ``.npy`` files plus their npz) cannot fit on the
    disk of ``out``."""
    from torchdnn.limits import TooLargeError, check_allocation, format_bytes
    from torchdnn.plants import make_plant

    plant = make_plant(recipe["plant"], **recipe["params"])
    n, m = plant.n, plant.m
    N = recipe["n_trajectories"]
    per = n
    for term in (recipe["excitation"] or []) if m else []:
        if term["kind"] == "sines":
            per += 3 * m * term["n_sines"]
        elif term["kind"] == "prbs":
            per += m * (math.ceil(recipe["horizon"] / term["hold"]) + 2)
        else:
            per += m
    check_allocation("n_trajectories", 2 * 8 * per * N,
                     hint=f"{N} trajectories drawn at once; lower n_trajectories")
    if out is None:
        return
    need = 2 * 8 * N * recipe.n_samples * (2 * n + m)
    probe = next((p for p in (out, *out.parents) if p.exists()), None)
    if probe is not None:
        free = shutil.disk_usage(probe).free
        if need > free:
            raise TooLargeError(f"n_trajectories: the dataset needs about {format_bytes(need)} "
                                f"of disk for {N} trajectories, {probe} has "
                                f"{format_bytes(free)} free; refused before simulating")


def _simulate_chunks(recipe: Recipe, *, progress: bool = False):
    """Yield ``(start, {t, x, y, u, x0})`` chunk by chunk (trajectories ``start...``).

    Raises :class:`GenerationFailed` when a trajectory diverges or stops short, and
    ``KeyboardInterrupt`` when the simulation was interrupted: never a partial chunk."""
    from torchdnn.plants import make_plant
    from torchdnn.sim import ClosedLoop, simulate
    from torchdnn.sim.trajectory import SimulationDiverged

    N = recipe["n_trajectories"]
    gen = torch.Generator().manual_seed(recipe["seed"])
    plant = make_plant(recipe["plant"], **recipe["params"])
    n, m = plant.n, plant.m
    X0 = _x0_of(recipe, N, n, gen)
    exc = build_excitation(recipe, N, gen, m) if m and recipe["excitation"] else None
    chunk = chunk_trajectories(recipe, n, m, n)  # p is known after simulating: take n
    noise = torch.tensor(recipe["noise_std"], dtype=torch.float64)
    T = recipe.n_samples
    for start in range(0, N, chunk):
        sl = slice(start, min(N, start + chunk))
        B = sl.stop - sl.start
        blocks: dict[str, Any] = {"plant": plant}
        wiring = {}
        if exc is not None:
            blocks["u"] = _excitation_rows(exc, sl)
            wiring["plant.u"] = "u.value"
        loop = ClosedLoop(blocks, wiring)
        try:
            tr = simulate(loop, (0.0, recipe["horizon"]), recipe["dt"], batch=B,
                          overrides={"plant.x": X0[sl]}, record_every=recipe.steps_per_sample,
                          progress=progress, dtype=torch.float64)
        except SimulationDiverged as exc_:
            raise GenerationFailed(
                f"recipe {recipe.name!r}: trajectory {start + exc_.sample} diverged at t = "
                f"{exc_.time:.6g} s ({exc_.component}.{exc_.variable} = {exc_.value:.3g}); "
                "nothing was written") from None
        if tr.status == "interrupted":
            raise KeyboardInterrupt(tr.message)
        if tr.status != "ok" or tr.t.shape[0] != T:
            raise GenerationFailed(
                f"recipe {recipe.name!r}: simulation of trajectories {sl.start}..{sl.stop - 1} "
                f"stopped with status {tr.status!r} after {tr.t.shape[0]} of {T} samples "
                f"({tr.message}); nothing was written")
        x = tr["plant.x"].transpose(0, 1)
        y = tr["plant.y"].transpose(0, 1)
        u = tr["u.value"].transpose(0, 1) if exc is not None else \
            torch.zeros(B, T, m, dtype=x.dtype)
        if bool((noise > 0).any()):
            y = y + noise * torch.randn(y.shape, generator=gen, dtype=torch.float64)
        for name, v in (("x", x), ("y", y), ("u", u)):
            if not bool(torch.isfinite(v).all()):
                raise GenerationFailed(f"recipe {recipe.name!r}: non-finite {name} in "
                                       f"trajectories {sl.start}..{sl.stop - 1}; nothing "
                                       "was written")
        yield start, {"t": tr.t.numpy(), "x": x.numpy(), "y": y.numpy(), "u": u.numpy(),
                      "x0": X0[sl].numpy()}


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """A deterministic ``.npz`` (fixed zip dates, sorted entries, deflate) in memory."""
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


def _write_npz_from_npy(path: Path, npy_files: Mapping[str, Path]) -> None:
    """A deterministic ``.npz`` at ``path`` streamed from ``.npy`` files (bounded memory)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(npy_files):
            src = npy_files[name]
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            big = src.stat().st_size > 2**31 - 2**20
            with open(src, "rb") as fin, zf.open(info, "w", force_zip64=big) as fout:
                shutil.copyfileobj(fin, fout, 1 << 20)


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def publish_staged(staging: Path, out: Path, names: list[str]) -> None:
    """Move the finished files from ``staging`` into ``out``: an old ``manifest.json`` is
    removed first and the new one moved last, so at no moment does ``out`` hold a
    manifest that does not describe its files."""
    (out / "manifest.json").unlink(missing_ok=True)
    for name in names:
        os.replace(staging / name, out / name)
    os.replace(staging / "manifest.json", out / "manifest.json")


def generate_dataset(recipe: Recipe | Mapping | str | Path, out: str | Path | None = None, *,
                     progress: bool = False, force: bool = False, what: str = "--out"
                     ) -> Path:
    """Simulate ``recipe`` and write ``out`` (default ``datasets/generated/NAME``).

    The destination is checked before simulating (:func:`torchdnn.io.prepare_output_dir`):
    a non-empty folder is refused unless ``force``. Trajectories are simulated in chunks
    (:func:`chunk_trajectories`) streamed into ``.npy`` files of a hidden staging folder
    inside ``out``; only a complete, finite dataset is moved into place, manifest last.
    An interruption (``KeyboardInterrupt``, re-raised) or a divergence
    (:class:`GenerationFailed`) removes the staging folder and leaves ``out`` as it was.
    """
    from torchdnn import __version__

    recipe = as_recipe(recipe)
    out = Path(out) if out is not None else Path("datasets") / "generated" / recipe.name
    check_size(recipe, out)
    created = not out.exists()
    prepare_output_dir(out, force=force, what=what)
    staging = staging_dir(out)
    maps: dict[str, dict[str, np.memmap]] = {}
    try:
        counts = recipe.split_counts()
        bounds, start = {}, 0
        for split in SPLITS:
            bounds[split] = (start, start + counts[split])
            start += counts[split]
        t = None
        rows: dict[str, tuple] = {}  # per array: (shape of one trajectory, dtype)
        for first, arrs in _simulate_chunks(recipe, progress=progress):
            t = arrs["t"]
            rows = {k: (arrs[k].shape[1:], arrs[k].dtype) for k in ("x", "y", "u", "x0")}
            B = arrs["x"].shape[0]
            for split, (lo, hi) in bounds.items():  # rows [first, first + B) of each split
                a, b = max(lo, first), min(hi, first + B)
                if a >= b:
                    continue
                if split not in maps:
                    maps[split] = {k: np.lib.format.open_memmap(
                        staging / f"{split}.{k}.npy", mode="w+", dtype=arrs[k].dtype,
                        shape=(hi - lo, *arrs[k].shape[1:])) for k in ("x", "y", "u", "x0")}
                for k, mm in maps[split].items():
                    mm[a - lo:b - lo] = arrs[k][a - first:b - first]
        n, m, p = (int(rows[k][0][-1]) for k in ("x", "u", "y"))
        assert t is not None  # rows above: at least one chunk
        files: dict[str, Any] = {}
        for split in SPLITS:
            if split not in maps:  # an empty split (0 trajectories)
                maps[split] = {k: np.lib.format.open_memmap(
                    staging / f"{split}.{k}.npy", mode="w+", dtype=rows[k][1],
                    shape=(0, *rows[k][0])) for k in ("x", "y", "u", "x0")}
            np.save(staging / f"{split}.t.npy", t)
            shapes = {"t": (list(t.shape), str(t.dtype))}
            for k, mm in maps[split].items():
                mm.flush()
                shapes[k] = (list(mm.shape), str(mm.dtype))
            del maps[split]
            npys = {k: staging / f"{split}.{k}.npy" for k in ("t", "x", "y", "u", "x0")}
            _write_npz_from_npy(staging / f"{split}.npz", npys)
            for f in npys.values():
                f.unlink()
            files[f"{split}.npz"] = {
                "sha256": sha256_file(staging / f"{split}.npz"),
                "bytes": (staging / f"{split}.npz").stat().st_size,
                "trajectories": counts[split],
                "arrays": {k: {"shape": sh, "dtype": dt} for k, (sh, dt) in
                           sorted(shapes.items())}}
        units = {"t": "s", "x": "plant state units", "y": "plant output units",
                 "u": "plant input units", **recipe["units"]}
        manifest = {"format_version": FORMAT_VERSION, "name": recipe.name,
                    "torchdnn_version": __version__, "recipe": recipe.raw, "files": files,
                    "splits": counts, "n": n, "m": m, "p": p, "n_samples": int(t.shape[0]),
                    "sample_period": recipe["sample_period"], "units": units}
        atomic_write_json(staging / "manifest.json", manifest)
        publish_staged(staging, out, list(files))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        if created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
        raise
    shutil.rmtree(staging, ignore_errors=True)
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
    """Load a dataset folder, verifying every file's sha256, array shapes and dtypes,
    and that every float array is finite.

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
        digest = sha256_file(fpath)
        if digest != info["sha256"]:
            raise DatasetError(f"{fpath}: sha256 mismatch (file {digest[:12]}..., manifest "
                               f"{info['sha256'][:12]}...): the file is corrupted or was "
                               "changed; regenerate the dataset")
        try:
            with np.load(fpath, allow_pickle=False) as z:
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
            a = arrays[k]
            if "lengths" in arrays and a.ndim >= 2 and k != "t":
                # input-output records of unequal length: NaN pads each past its length
                a = np.concatenate([r[:n] for r, n in zip(a, arrays["lengths"], strict=True)])
            if a.dtype.kind in "fc" and a.size and not np.isfinite(a).all():
                at = tuple(int(i) for i in np.argwhere(~np.isfinite(a))[0])
                raise DatasetError(f"{fpath}: array {k!r} has a non-finite value "
                                   f"{a[at]} at index {list(at)}; the dataset must be finite "
                                   "(re-import it: the import refuses such cells)")
        splits[fname.removesuffix(".npz")] = arrays
    return LoadedDataset(path, manifest, splits)


def _recipe_diff(a: Mapping, b: Mapping) -> list[str]:
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def ensure_dataset(recipe: Recipe | Mapping | str | Path, out: str | Path, *,
                   force: bool = False) -> LoadedDataset:
    """Load ``out`` if it holds this recipe's dataset, else generate it there.

    Generates into a missing or empty folder, and regenerates over an incomplete or
    corrupted copy of *this* recipe's dataset (same recipe in its manifest), with a
    ``RuntimeWarning`` naming what was wrong. Refuses,
    with a :class:`DatasetError` naming the folder, a folder holding another dataset
    (manifest of a different recipe), an unreadable manifest, or other files, unless
    ``force``."""
    recipe = as_recipe(recipe)
    out = Path(out)
    mpath = out / "manifest.json"
    wanted = json.loads(json.dumps(recipe.raw))
    if mpath.exists():
        try:
            old = json.loads(mpath.read_text())
            old_recipe = old["recipe"]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            if not force:
                raise DatasetError(f"{out}: unreadable manifest.json ({exc}); not "
                                   "regenerating over it: delete the folder or choose "
                                   "another one (force=True overwrites)") from None
            old_recipe = None
        if old_recipe == wanted:
            try:
                return load_dataset(out)
            except DatasetError as exc:
                # repair this recipe's dataset (same recipe and seed), and say so
                warnings.warn(f"{exc}; regenerating this recipe's dataset in {out} (same "
                              "recipe and seed)", RuntimeWarning, stacklevel=2)
                generate_dataset(recipe, out, force=True, what="dataset folder")
                return load_dataset(out)
        if not force:
            diff = _recipe_diff(old_recipe, wanted) if isinstance(old_recipe, dict) else []
            raise DatasetError(
                f"{out}: holds another dataset ({old.get('name')!r}; recipe differs in "
                f"{diff}); not regenerating over it: choose another folder, delete it, or "
                "pass force=True")
    elif out.is_dir() and any(out.iterdir()) and not force:
        raise DatasetError(f"{out}: not empty and not a dataset folder (no manifest.json); "
                           "not generating into it: choose another folder or pass "
                           "force=True")
    generate_dataset(recipe, out, force=force, what="dataset folder")
    return load_dataset(out)
