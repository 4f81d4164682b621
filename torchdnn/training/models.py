"""The model of a training config on its dataset: the measured outputs ``y = C x``, the
identifier built through :mod:`torchdnn.factory` (or an MLP / custom module), and a
trained model loaded back from its folder."""

from __future__ import annotations

import copy
import importlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from torchdnn.data.generate import LoadedDataset, ensure_dataset, load_dataset
from torchdnn.data.windows import Normalization
from torchdnn.factory import build_identifier
from torchdnn.training.settings import DEFAULTS, merge_config


def get_dataset(cfg: Mapping[str, Any], progress: bool = False) -> LoadedDataset:
    ds = cfg["dataset"]
    if ds["recipe"] is not None:
        from torchdnn.data.recipe import as_recipe

        recipe = as_recipe(ds["recipe"])
        return ensure_dataset(recipe, ds["dir"] or Path("datasets") / "generated" / recipe.name)
    if ds["dir"] is None:
        raise ValueError("dataset: give dataset.recipe (YAML or mapping) or dataset.dir")
    return load_dataset(ds["dir"])



def require_split(ds: LoadedDataset, split: str, why: str) -> None:
    """A ``ValueError`` naming the split when ``ds`` has no trajectory in it (a small
    ``n_trajectories``: the split fractions round down)."""
    counts = ds.manifest.get("splits", {})
    if not counts.get(split, len(ds[split]["y"])):
        raise ValueError(f"dataset {ds.path}: the {split} split is empty ({counts}) and {why}; "
                         f"raise the recipe's n_trajectories (each split gets floor(fraction "
                         f"x n_trajectories)) or its split.{split}")

def observation_matrix(cfg: Mapping[str, Any], ds: LoadedDataset):
    """``C`` (p, n) of a partial measurement, or ``None`` (full state, p = n)."""
    n, p = ds.manifest["n"], ds.manifest["p"]
    C = cfg["observe"]["C"]
    if C is None:
        if p != n:
            raise ValueError(f"observe.C: the dataset measures p = {p} < n = {n} outputs; give "
                             f"the output matrix C ({p}, {n}) of y = C x")
        return None
    C = torch.as_tensor(C, dtype=torch.float64)
    if C.dim() != 2 or C.shape[1] != n or C.shape[0] not in (p, *(range(1, n + 1)
                                                                  if p == n else ())):
        raise ValueError(f"observe.C: expected shape (p, {n}) with p = {p} (or p <= {n} "
                         f"outputs taken from a full-state dataset), got {tuple(C.shape)}")
    return C


def observed_dataset(ds: LoadedDataset, C) -> LoadedDataset:
    """The dataset as seen through ``y = C y_full`` (a full-state dataset, p = n, with a
    partial measurement applied); ``x`` (true states) is kept for diagnostics."""
    import numpy as np

    if ds.manifest["p"] != ds.manifest["n"] or C.shape[0] == ds.manifest["p"] and \
            torch.equal(C, torch.eye(C.shape[0], dtype=C.dtype)):
        return ds
    Cn = C.numpy()
    splits = {k: dict(v) | {"y": np.einsum("ntp,qp->ntq", v["y"], Cn)}
              for k, v in ds.splits.items()}
    manifest = copy.deepcopy(ds.manifest) | {"p": int(C.shape[0])}
    return LoadedDataset(ds.path, manifest, splits)


def build_model(mcfg: Mapping[str, Any], n: int, m: int, norm: Normalization | None = None,
                *, series_parallel: bool | None = None, seed: int = 0) -> nn.Module:
    """``kind``: ``dnn`` (:class:`DNNIdentifier`), ``multilayer`` (:class:`MultilayerDNN`,
    hidden width ``k``), ``mlp`` (:class:`MLPODE`) or ``custom`` (``target:
    "module:Class"`` built with ``kwargs`` plus ``n``, ``m``).

    Multilayer with ``V_init: random``: ``V1 = V_scale * N(0, 1) / sqrt(n) / s_x`` (k, n)
    (``s_x``: the training-split std per state, so ``V1 x`` is O(V_scale)), seeded by
    ``seed``; ``W1 = 0``. Random, because with ``V1 = I`` padded by zero rows (k > n) the
    extra units sit at a saddle (zero feature and zero gradient)."""
    mcfg = merge_config(mcfg, DEFAULTS["model"], "model.")
    sp = mcfg["series_parallel"] if series_parallel is None else series_parallel
    kind = mcfg["kind"]
    kw = {k: mcfg[k] for k in ("sigma", "phi", "input_matrix") if mcfg[k] is not None}
    if kind == "dnn":
        if mcfg["k"] not in (None, n):
            raise ValueError(f"model.k: the single-layer dnn has k = n = {n}; use "
                             "kind: multilayer for another hidden width")
        return build_identifier(dict(type="dnn", n=n, m=m, A=mcfg["A"],
                                     input_mode=mcfg["input_mode"], series_parallel=sp,
                                     **kw, **mcfg["kwargs"]))
    if kind == "multilayer":
        k = n if mcfg["k"] is None else int(mcfg["k"])
        extra = dict(mcfg["kwargs"])
        if "V1" not in extra and mcfg["V_init"] == "random":
            g = torch.Generator().manual_seed(int(seed))
            s = norm.y_std if norm is not None and norm.y_std.shape[0] == n else \
                torch.ones(n, dtype=torch.float64)
            extra["V1"] = (float(mcfg["V_scale"]) / math.sqrt(n)) * torch.randn(
                k, n, generator=g, dtype=torch.float64) / s
        elif "V1" not in extra:
            extra["V_init"] = "identity"
        return build_identifier(dict(type="multilayer", n=n, m=m, k=k, A=mcfg["A"],
                                     input_mode=mcfg["input_mode"], series_parallel=sp,
                                     **kw, **extra))
    if kind == "mlp":
        from torchdnn.training.baselines import MLPODE

        if norm is not None and norm.y_std.shape[0] != n:
            norm = None  # partial observation: the state is not measured, no statistics
        return MLPODE(n, m, mcfg["hidden"], mcfg["depth"], series_parallel=sp, norm=norm)
    if kind == "custom":
        if not mcfg["target"] or ":" not in mcfg["target"]:
            raise ValueError("model.target: expected 'package.module:ClassName'")
        return import_target(mcfg["target"], "model.target")(n, m, **mcfg["kwargs"]).double()
    raise ValueError(f"model.kind: expected dnn, multilayer, mlp or custom, got {kind!r}")


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters (the encoder of a partially observed model included)."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def import_target(target: str, what: str):
    """The object ``"package.module:Name"`` names, or a ``ValueError`` naming ``what``."""
    mod, _, cls = target.partition(":")
    try:
        return getattr(importlib.import_module(mod), cls)
    except (ImportError, AttributeError) as exc:
        raise ValueError(f"{what}: cannot import {target!r} ({exc})") from None


def build_model_for(cfg: Mapping[str, Any], ds: LoadedDataset, norm: Normalization | None,
                    C=None, *, series_parallel: bool | None = None) -> nn.Module:
    """:func:`build_model` for dataset ``ds``, wrapped in :class:`ObservedIdentifier` when
    only ``y = C x`` (p < n) is measured."""
    n, m = ds.manifest["n"], ds.manifest["m"]
    model = build_model(cfg["model"], n, m, norm, series_parallel=series_parallel,
                        seed=cfg["train"]["seed"])
    if C is None:
        return model
    from torchdnn.training.module import ObservedIdentifier

    if getattr(model, "series_parallel", False):
        raise ValueError("train.mode: series-parallel training reads the full state; with a "
                         "partial measurement (observe.C) use free-run")
    return ObservedIdentifier(model, C, cfg["observe"]["samples"], norm)


def read_checkpoint(path: str | Path, what: str = "checkpoint") -> dict[str, Any]:
    """A Lightning checkpoint loaded with ``weights_only=True``; a missing, empty,
    truncated or corrupt file is a one-line ``ValueError`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what} {path}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{what} {path}: empty file")
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise ValueError(f"{what} {path}: not a readable PyTorch file (truncated or corrupt; "
                         f"{type(exc).__name__})") from None
    if not isinstance(ck, dict) or "state_dict" not in ck or "global_step" not in ck:
        raise ValueError(f"{what} {path}: not a Lightning training checkpoint (no state_dict "
                         "or global_step)")
    return ck


def load_trained(path: str | Path, *, parallel: bool = True) -> tuple[nn.Module, dict]:
    """Model + metadata from a model folder, its ``model.pt`` or a Lightning ``.ckpt`` in
    its ``checkpoints/``. ``parallel``: a series-parallel model comes back as its parallel
    twin (same weights), ready for free-run simulation. Weights load with
    ``weights_only=True``; a missing, corrupt or mismatching file is a ``ValueError``
    naming it. ``meta["weights_file"]`` says which file was loaded."""
    path = Path(path)
    if path.is_dir():
        mdir, wfile = path, path / "model.pt"
    elif path.suffix == ".ckpt":
        mdir, wfile = path.parent.parent, path
    else:
        mdir, wfile = path.parent, path
    mjson = mdir / "model.json"
    if not mjson.exists():
        raise ValueError(f"{path}: no model.json in {mdir} (expected a `torchdnn train` output)")
    try:
        meta = json.loads(mjson.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{mjson}: not valid JSON ({getattr(exc, 'msg', exc)}); the file is "
                         "corrupt") from None
    missing = [k for k in ("model", "n", "m", "norm", "series_parallel") if k not in
               (meta if isinstance(meta, dict) else {})]
    if missing:
        raise ValueError(f"{mjson}: missing {missing} (not a `torchdnn train` model.json)")
    if meta.get("status", "ok") != "ok" and wfile.suffix != ".ckpt":
        raise ValueError(f"{mjson}: training was {meta['status']} at step "
                         f"{meta.get('summary', {}).get('global_step')}; no trained model "
                         "(resume it with `torchdnn train ... --resume CKPT`)")
    try:
        norm = Normalization.from_dict(meta["norm"])
        sp = False if parallel else meta["series_parallel"]
        fake = {"model": meta["model"], "observe": meta.get("observe", DEFAULTS["observe"]),
                "train": {"seed": 0}}
        C = fake["observe"]["C"]
        model = build_model(fake["model"], meta["n"], meta["m"], norm, series_parallel=sp)
        if C is not None:
            from torchdnn.training.module import ObservedIdentifier

            model = ObservedIdentifier(model, torch.as_tensor(C, dtype=torch.float64),
                                       fake["observe"]["samples"], norm)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{mjson}: cannot rebuild the model ({exc})") from None
    if wfile.suffix == ".ckpt":
        state = {k.removeprefix("model."): v for k, v in
                 read_checkpoint(wfile)["state_dict"].items() if k.startswith("model.")}
    else:
        if not wfile.is_file():
            raise ValueError(f"{wfile}: no such file")
        try:
            state = torch.load(wfile, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise ValueError(f"{wfile}: not a readable PyTorch file (empty, truncated or "
                             f"corrupt; {type(exc).__name__})") from None
        if not isinstance(state, dict):
            raise ValueError(f"{wfile}: not a state_dict")
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).splitlines()[1].strip() if len(str(exc).splitlines()) > 1 else ""
        raise ValueError(f"{wfile}: its weights do not match the model in {mjson.name} "
                         f"({first})") from None
    for k, v in state.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point() and \
                not bool(torch.isfinite(v).all()):
            raise ValueError(f"{wfile}: weight {k!r} holds non-finite values (NaN or inf); "
                             "these weights cannot be scored")
    meta["weights_file"] = str(wfile)
    meta["weights_match_best"] = _same_as_best(state, meta)
    return model.double(), meta


def _same_as_best(state: Mapping[str, Any], meta: Mapping[str, Any]) -> bool | None:
    """Whether ``state`` equals the model weights of the best checkpoint named in
    ``meta`` (None when there is none to compare with)."""
    best = meta.get("summary", {}).get("best_checkpoint")
    if not best or not Path(best).is_file():
        return None
    try:
        ref = {k.removeprefix("model."): v for k, v in
               read_checkpoint(Path(best))["state_dict"].items() if k.startswith("model.")}
    except ValueError:
        return None
    if set(ref) != set(state):  # another layout (e.g. a wrapped model): not comparable
        return None
    return all(torch.equal(ref[k].to(state[k].dtype), state[k]) for k in ref)


def describe_weights(meta: Mapping[str, Any]) -> str:
    """Which weights ``load_trained`` returned, in words."""
    wf = Path(meta["weights_file"])
    s = meta.get("summary", {})
    if wf.suffix == ".ckpt":
        return f"checkpoint {wf}"
    if meta.get("weights_match_best") is False:
        return f"weights of {wf} (they differ from {Path(s['best_checkpoint']).name})"
    if s.get("weights") == "best" or s.get("best_checkpoint"):
        loss = s.get("best_val_loss")
        at = f", val/loss {loss:.4g}" if isinstance(loss, float) else ""
        return f"best validation checkpoint ({wf}, = {Path(s['best_checkpoint']).name}{at})"
    return f"final weights ({wf})"
