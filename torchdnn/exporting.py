"""A trained identifier's vector field as a standalone artefact: :func:`export`.

The artefact is called as ``f(x, u) -> dx/dt`` with ``x`` (B, n) and ``u`` (B, m) (a
model without inputs ignores ``u``; pass ``torch.zeros(B, 0)``), in the model's dtype,
by plain torch without torchdnn:

* ``"torchscript"``: ``torch.jit.load(path)(x, u)`` (a trace of the vector field);
* ``"exported"``: ``torch.export.load(path).module()(x, u)`` (``torch.export``, the batch
  a dynamic dimension);
* ``"onnx"``: an ONNX graph with inputs ``x``, ``u`` and output ``dxdt``, e.g. for
  ``onnxruntime`` (needs the ``onnx`` extra: ``pip install torchdnn[onnx]``).

Each artefact carries ``torchdnn.json`` (the class, n, m, dtype and the call; as an extra
file of the TorchScript / export archive, beside the ONNX file as ``PATH.json``). The
export checks the artefact against the module on a second batch of another size before
writing it, and writes atomically; an existing ``path`` is refused unless ``force``.
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["FORMATS", "VectorField", "export"]

FORMATS = ("torchscript", "exported", "onnx")
META = "torchdnn.json"
#: how close the artefact must be to the module (float64), relative to max |dx/dt|
CHECK_TOL = 1e-12


class VectorField(nn.Module):
    """``f(x, u) = model(x, u)`` (B, n), or ``model(x)`` for a model without inputs."""

    def __init__(self, model: nn.Module, m: int):
        super().__init__()
        self.model = model
        self.m = int(m)

    def forward(self, x: Tensor, u: Tensor) -> Tensor:
        if self.m == 0:
            return self.model(x) + 0.0 * u.sum()  # keeps u an input of the graph
        return self.model(x, u)


def _sizes(model: nn.Module) -> tuple[int, int]:
    n, m = getattr(model, "n", None), getattr(model, "m", None)
    if not isinstance(n, int) or not isinstance(m, int):
        raise ValueError(f"model: expected an identifier with sizes n and m (a "
                         f"{type(model).__name__} has none); export takes the modules of "
                         "torchdnn.identifiers or a `torchdnn fit` folder")
    return n, m


def _dtype(model: nn.Module) -> torch.dtype:
    for t in (*model.parameters(), *model.buffers()):
        if t.is_floating_point():
            return t.dtype
    return torch.get_default_dtype()


def _examples(n: int, m: int, batch: int, dtype: torch.dtype, seed: int
              ) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(batch, n, generator=g, dtype=dtype),
            torch.randn(batch, m, generator=g, dtype=dtype))


def _atomic_bytes(path: Path, write) -> None:
    """Call ``write(tmp_path)`` for a temporary file beside ``path``, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _build(field: VectorField, fmt: str, x: Tensor, u: Tensor, meta: str):
    """``(write(path), call(x, u))`` for the artefact of ``fmt``."""
    if fmt == "torchscript":
        traced = torch.jit.trace(field, (x, u), check_trace=False)
        buf = io.BytesIO()
        torch.jit.save(traced, buf, _extra_files={META: meta})
        data = buf.getvalue()
        loaded = torch.jit.load(io.BytesIO(data))

        def write_ts(p: str) -> None:
            Path(p).write_bytes(data)
        return write_ts, loaded
    if fmt == "exported":
        batch = torch.export.Dim("batch", min=1)
        ep = torch.export.export(field, (x, u), dynamic_shapes={"x": {0: batch},
                                                                  "u": {0: batch}})
        buf = io.BytesIO()
        torch.export.save(ep, buf, extra_files={META: meta})
        data = buf.getvalue()
        loaded = torch.export.load(io.BytesIO(data)).module()

        def write_ep(p: str) -> None:
            Path(p).write_bytes(data)
        return write_ep, loaded
    try:
        import onnx  # noqa: F401
        import onnxruntime
    except ModuleNotFoundError as exc:
        raise ValueError(f"format='onnx': needs the optional packages onnx and onnxruntime "
                         f"(pip install torchdnn[onnx]); {exc.name} is not installed"
                         ) from None
    buf = io.BytesIO()
    torch.onnx.export(field, (x, u), buf,  # type: ignore[arg-type]  # a file object works
                      input_names=["x", "u"], output_names=["dxdt"],
                      dynamic_axes={"x": {0: "batch"}, "u": {0: "batch"},
                                    "dxdt": {0: "batch"}})
    data = buf.getvalue()
    sess = onnxruntime.InferenceSession(data)

    def call(xx: Tensor, uu: Tensor) -> Tensor:
        out = sess.run(["dxdt"], {"x": xx.numpy(), "u": uu.numpy()})[0]
        return torch.as_tensor(out)

    def write_onnx(p: str) -> None:
        Path(p).write_bytes(data)
    return write_onnx, call


def export(model_or_dir: nn.Module | str | Path, path: str | Path,
           format: str = "torchscript", *, force: bool = False,
           model: str = "dnn") -> Path:
    """Write the vector field ``f(x, u) -> dx/dt`` of a trained identifier to ``path``
    (see the module docstring for the formats and how plain torch loads them).

    ``model_or_dir``: an identifier module (``model(x, u)`` -> (B, n), with sizes ``n``
    and ``m``; it is exported in its own dtype and is not changed) or the output folder
    of ``torchdnn fit`` / a model folder, loaded by :func:`torchdnn.load_model` (float64;
    ``model`` picks ``OUT/<model>``). ``force``: replace an existing ``path``.
    Returns ``path``. The artefact equals the module to ``CHECK_TOL`` (relative to
    max |dx/dt|, float64) on a fresh batch of another size, or nothing is written.
    """
    if format not in FORMATS:
        raise ValueError(f"format: expected one of {FORMATS}, got {format!r}")
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"--out {str(path)!r}: is a folder; give a file name")
    if path.exists() and not force:
        raise ValueError(f"--out {str(path)!r}: exists; pass --force (force=True) to "
                         "replace it")
    if isinstance(model_or_dir, nn.Module):
        module = model_or_dir
        source = type(module).__name__
    elif isinstance(model_or_dir, (str, Path)):
        from torchdnn.training.fit import load_model

        module = load_model(model_or_dir, model=model)
        source = str(model_or_dir)
    else:
        raise TypeError(f"model_or_dir: expected an nn.Module or a folder, got "
                        f"{type(model_or_dir).__name__}")
    n, m = _sizes(module)
    dtype = _dtype(module)
    was_training = module.training
    module.eval()
    try:
        field = VectorField(module, m)
        meta: dict[str, Any] = {
            "class": type(module).__name__, "source": source, "n": n, "m": m,
            "dtype": str(dtype).replace("torch.", ""), "format": format,
            "call": f"f(x, u) -> dx/dt; x ({'B'}, {n}), u (B, {m}), dx/dt (B, {n})"}
        x, u = _examples(n, m, 3, dtype, 0)
        with torch.no_grad():
            write, call = _build(field, format, x, u, json.dumps(meta))
            xc, uc = _examples(n, m, 7, dtype, 1)
            want = field(xc, uc)
            got = call(xc, uc)
        scale = max(float(want.abs().max()), 1.0)
        err = float((got.to(want.dtype) - want).abs().max())
        tol = CHECK_TOL if dtype == torch.float64 else 1e-5
        if not err <= tol * scale:
            raise ValueError(f"format={format!r}: the artefact differs from the module by "
                             f"{err:.3g} (> {tol:g} x {scale:.3g}) on a batch of 7; the "
                             "model uses operations this format does not reproduce")
    finally:
        module.train(was_training)
    _atomic_bytes(path, write)
    if format == "onnx":
        _atomic_bytes(path.with_name(path.name + ".json"),
                      lambda p: Path(p).write_text(json.dumps(meta, indent=2)))
    return path
