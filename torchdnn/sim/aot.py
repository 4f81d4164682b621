"""Ahead-of-time compiled functions cached on disk: a pure tensor function (an
``nn.Module`` whose ``forward`` takes and returns tensors) is exported
(:func:`torch.export.export`), compiled by AOTInductor
(:func:`torch._inductor.aoti_compile_and_package`) into a ``.pt2`` package once, and
loaded (:func:`torch._inductor.aoti_load_package`, well under a second) by every later
run and process.

**Cache folder**: ``$TORCHDNN_CACHE_DIR/aot`` if that variable is set, else
``$XDG_CACHE_HOME/torchdnn/aot``, else ``~/.cache/torchdnn/aot``. Clear it with
:func:`clear_cache` (``python -m torchdnn.sim.aot --clear``) or by deleting the folder.

**Key**: a package is named by the SHA-256 of everything that changes the compiled code:
the TorchScript trace of ``forward`` on the example inputs (:func:`torch.jit.trace`, a
second or two; the graph's operations, its scalar constants and the bytes of its tensor
constants), the module's buffers and parameters, the inputs' shapes, dtypes and device,
the torch version and the caller's ``tag``. A changed loop (another gain, plant
coefficient, batch or step) is another key, so another package.

**Integrity**: beside each package a ``.sha256`` file holds the package's checksum,
written after the package (both atomically). A package whose checksum is missing or
differs, or that fails to load or to reproduce the eager function on the example inputs,
is deleted and rebuilt, never used.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
from torch import Tensor
from torch.overrides import TorchFunctionMode

from torchdnn.io import atomic_write_bytes

#: environment variable naming the cache folder's parent (module docstring)
CACHE_ENV = "TORCHDNN_CACHE_DIR"


def cache_dir() -> Path:
    """The folder of the compiled packages (module docstring); not created here."""
    root = os.environ.get(CACHE_ENV)
    if root:
        return Path(root) / "aot"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "torchdnn" / "aot"


def clear_cache() -> int:
    """Delete every package and checksum of :func:`cache_dir`; returns how many files."""
    d = cache_dir()
    count = 0
    if d.is_dir():
        for p in d.iterdir():
            if p.is_file() and p.suffix in (".pt2", ".sha256", ".tmp"):
                p.unlink(missing_ok=True)
                count += 1
    return count


class SmallMatmulAsSum(TorchFunctionMode):
    """While exporting: a matrix product with a 1-D or 2-D right factor of at most
    :data:`SMALL_MATMUL` elements becomes a broadcast product and sum, which inductor
    fuses into its loops instead of calling BLAS (~5 us per call of a few flops). The
    same products in another summation order: round-off."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        if func in _MATMULS and not kwargs and len(args) == 2:
            a, b = args
            if isinstance(a, Tensor) and isinstance(b, Tensor) and a.dim() >= 1 \
                    and b.dim() in (1, 2) and b.numel() <= SMALL_MATMUL:
                if b.dim() == 1:
                    return (a * b).sum(-1)
                return (a.unsqueeze(-1) * b).sum(-2)
        return func(*args, **(kwargs or {}))


#: the largest right factor (elements) that :class:`SmallMatmulAsSum` rewrites
SMALL_MATMUL = 4096
_MATMULS = (torch.matmul, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.mm, torch.mv,
            torch.Tensor.mm, torch.Tensor.mv)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _tensor_bytes(h, t: Tensor) -> None:
    t = t.detach().cpu().contiguous()
    h.update(f"{t.dtype}{tuple(t.shape)}".encode())
    h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")


def function_key(module: torch.nn.Module, args: tuple[Tensor, ...], tag: str = "") -> str:
    """The cache key of ``module`` at the example inputs ``args`` (module docstring)."""
    h = hashlib.sha256()
    h.update(f"torch {torch.__version__}|{tag}|small-matmul {SMALL_MATMUL}|".encode())
    for a in args:
        h.update(f"{a.dtype}{tuple(a.shape)}{a.device}|".encode())
    for name, t in [*module.named_parameters(), *module.named_buffers()]:
        h.update(name.encode())
        _tensor_bytes(h, t)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(module, args, check_trace=False)
    graph = traced.inlined_graph if hasattr(traced, "inlined_graph") else traced.graph
    # the operations and constants, without source locations or TorchScript's mangled
    # class names (which differ between traces of one class)
    text = re.sub(r"___torch_mangle_\d+\.", "", re.sub(r"\s+#[^\n]*", "", str(graph)))
    h.update(text.encode())
    for node in graph.nodes():
        if node.kind() == "prim::Constant" and node.hasAttribute("value") \
                and node.kindOf("value") == "t":
            _tensor_bytes(h, node.t("value"))
    return h.hexdigest()


def _same(got, want) -> bool:
    got = got if isinstance(got, (tuple, list)) else (got,)
    want = want if isinstance(want, (tuple, list)) else (want,)
    if len(got) != len(want):
        return False
    for a, b in zip(got, want, strict=True):
        if a.shape != b.shape or a.dtype != b.dtype:
            return False
        tol = 1e-9 if a.dtype == torch.float64 else 1e-4
        if not torch.allclose(a, b, rtol=tol, atol=tol, equal_nan=True):
            return False
    return True


class _Flat:
    """A loaded package called with flat tensor inputs, returning its flat outputs (a
    list): the package's own ``__call__`` parses its input and output specs on every
    call (~15 us)."""

    def __init__(self, package):
        self.package = package
        self.run = getattr(getattr(package, "loader", None), "boxed_run", None)

    def __call__(self, *args: Tensor):
        if self.run is None:
            out = self.package(*args)
            return list(out) if isinstance(out, (tuple, list)) else [out]
        return self.run(list(args))


def _load(path: Path, args: tuple[Tensor, ...], want):
    """The loaded package, or None when its checksum, load or check fails."""
    sidecar = path.with_suffix(".sha256")
    try:
        if sidecar.read_text().strip() != _sha256_file(path):
            return None
        fn = _Flat(torch._inductor.aoti_load_package(str(path)))
        with torch.no_grad():
            return fn if _same(fn(*args), want) else None
    except Exception:  # noqa: BLE001 - any failure: rebuild
        return None


def aot_compiled(module: torch.nn.Module, args: tuple[Tensor, ...], *, name: str,
                 tag: str = "", timings: dict | None = None):
    """``module``'s forward compiled ahead of time, from the cache when a valid package
    of its key exists, else built (minutes on a small CPU) and stored there (module
    docstring). Returns a callable of the same tensor inputs returning the outputs as a
    flat list (one entry for a single tensor). ``timings`` gets
    ``aot_key_s``, ``aot_load_s`` or ``aot_compile_s`` and ``aot_hit`` (1/0)."""
    timings = {} if timings is None else timings
    start = time.perf_counter()
    key = function_key(module, args, tag)
    with torch.no_grad():
        want = module(*args)
    timings["aot_key_s"] = time.perf_counter() - start
    d = cache_dir()
    path = d / f"{name}-{key[:40]}.pt2"
    if path.exists():
        start = time.perf_counter()
        fn = _load(path, args, want)
        timings["aot_load_s"] = time.perf_counter() - start
        if fn is not None:
            timings["aot_hit"] = 1.0
            return fn
        path.unlink(missing_ok=True)  # stale or corrupt: rebuilt below
        path.with_suffix(".sha256").unlink(missing_ok=True)
    timings["aot_hit"] = 0.0
    start = time.perf_counter()
    d.mkdir(parents=True, exist_ok=True)
    with torch.no_grad(), SmallMatmulAsSum():
        ep = torch.export.export(module, args, strict=False)
    fd, tmp = tempfile.mkstemp(suffix=".pt2", dir=d)
    os.close(fd)
    try:
        torch._inductor.aoti_compile_and_package(ep, package_path=tmp)
        digest = _sha256_file(Path(tmp))
        fn = _Flat(torch._inductor.aoti_load_package(tmp))  # checked before it is published
        with torch.no_grad():
            if not _same(fn(*args), want):
                raise RuntimeError(f"aot_compiled({name}): the compiled package does not "
                                   "reproduce the eager function")
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)
    atomic_write_bytes(path.with_suffix(".sha256"), (digest + "\n").encode())
    timings["aot_compile_s"] = time.perf_counter() - start
    return fn


def main(argv: list[str] | None = None) -> int:
    """``python -m torchdnn.sim.aot [--clear]``: print the cache folder and its size, or
    clear it."""
    argv = sys.argv[1:] if argv is None else argv
    if argv == ["--clear"]:
        print(f"removed {clear_cache()} files from {cache_dir()}")
        return 0
    if argv:
        print("usage: python -m torchdnn.sim.aot [--clear]", file=sys.stderr)
        return 2
    d = cache_dir()
    files = [p for p in d.iterdir() if p.suffix == ".pt2"] if d.is_dir() else []
    size = sum(p.stat().st_size for p in files)
    print(f"{d}: {len(files)} packages, {size / 1e6:.1f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
