"""Low-level file writing shared by the library: atomic writes with the user's umask and
output folders that are never silently reused.

Every file the library writes goes through :func:`atomic_write_bytes`: the data lands in
a temporary file next to the destination, is flushed to disk and renamed over it, so an
interrupted write never leaves a truncated file under the final name. The temporary file
of :func:`tempfile.mkstemp` is ``-rw-------``; the final file gets the permissions a plain
``open(path, "w")`` would give (``0o666 & ~umask``).
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch


class OutputExistsError(FileExistsError):
    """An output folder already holds files and ``force`` was not given."""


class OutputDirError(OSError):
    """An output folder cannot be created or written (checked before any computing)."""


def umask() -> int:
    """The process's file-creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


_umask = umask


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def jsonable(v: Any) -> Any:
    """``json.dumps`` fallback for tensors, arrays, numpy scalars, dtypes and paths."""
    if isinstance(v, (torch.Tensor, np.ndarray)):
        return v.tolist()
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    if isinstance(v, (torch.dtype, torch.device, Path)):
        return str(v)
    return repr(v)


def to_numpy(v: Any) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().cpu().numpy()
    return np.asarray(v)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True, default=jsonable)
                              + "\n").encode())


def atomic_save_npz(path: str | Path, arrays: Mapping[str, Any]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **{k: to_numpy(v) for k, v in arrays.items()})  # type: ignore[arg-type]  # arrays, not allow_pickle
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_figure(path: str | Path, fig, dpi: int = 110) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def prepare_output_dir(path: str | Path, *, force: bool = False, what: str = "--out") -> Path:
    """Check (before any computing) that ``path`` can receive outputs, and create it.

    Refuses, with an error naming ``what``, a path that is a file, a folder that cannot
    be created or written, and a non-empty folder unless ``force`` (then files of the
    same names are replaced; other files are left alone)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{what} {str(path)!r}: exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not force:
        raise OutputExistsError(
            f"{what} {str(path)!r}: folder is not empty; choose another folder or pass "
            "--force (force=True from Python) to write into it")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check."):
            pass
    except OSError as exc:
        raise OutputDirError(f"{what} {str(path)!r}: cannot write there "
                             f"({exc.strerror or exc})") from None
    return path
