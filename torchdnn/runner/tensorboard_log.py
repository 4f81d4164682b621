"""The TensorBoard events of a run (``tb/`` of the run contract,
:mod:`torchdnn.runner.base`): the recorded signals as scalars, the metrics, the
figures."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from torchdnn.io import to_numpy


def png_size(png: bytes) -> tuple[int, int]:
    """(height, width) from a PNG's IHDR chunk."""
    return int.from_bytes(png[20:24], "big"), int.from_bytes(png[16:20], "big")


def write_tensorboard(logdir: Path, traj: Mapping[str, Any], metrics: Mapping[str, float],
                       figures: Mapping[str, Any], max_points: int = 500,
                       pngs: Mapping[str, Path] | None = None) -> None:
    """Scalars of the recorded signals (at most ``max_points`` times), the metrics and
    the figures. One event per recorded time carries all signals' values (not one event
    per value), and a figure already saved as a PNG (``pngs``) is logged from that file
    instead of being drawn a second time."""
    from torch.utils.tensorboard import SummaryWriter

    from torchdnn.threads import thread_write_errors

    with thread_write_errors() as failed:  # the writer thread's OSError: raised here
        _write_events(SummaryWriter(log_dir=str(logdir)), traj, metrics, figures,
                      max_points, pngs)
    if failed:
        raise failed[0]


def _write_events(writer, traj, metrics, figures, max_points, pngs) -> None:
    from tensorboard.compat.proto.summary_pb2 import Summary

    try:
        fw = writer._get_file_writer()
        t = to_numpy(traj["t"]) if "t" in traj else None
        if t is not None and t.size:
            stride = max(1, t.shape[0] // max_points)
            columns: list[tuple[str, np.ndarray]] = []
            for name, arr in traj.items():
                a = to_numpy(arr)
                if name == "t" or a.ndim < 1 or a.shape[0] != t.shape[0]:
                    continue
                a = a[::stride].reshape(-(-a.shape[0] // stride), -1).astype(np.float64)
                if a.shape[1] > 12:  # large weight matrices: their norm only
                    columns.append((f"{name}/norm", np.linalg.norm(a, axis=1)))
                else:
                    columns += [(f"{name}/{j}", a[:, j]) for j in range(a.shape[1])]
            if columns:
                table = np.stack([c for _, c in columns], axis=1)
                finite = np.isfinite(table)
                for row, i in enumerate(range(0, t.shape[0], stride)):
                    values = [Summary.Value(tag=label, simple_value=float(table[row, j]))
                              for j, (label, _) in enumerate(columns) if finite[row, j]]
                    if values:
                        fw.add_summary(Summary(value=values), global_step=i)
        values = [Summary.Value(tag=f"metrics/{k}", simple_value=float(v))
                  for k, v in metrics.items()
                  if isinstance(v, (int, float)) and math.isfinite(v)]
        if values:
            fw.add_summary(Summary(value=values), global_step=0)
        for k, fig in figures.items():
            png = pngs.get(k) if pngs else None
            if png is not None and Path(png).is_file():
                data = Path(png).read_bytes()
                h, w = png_size(data)
                image = Summary.Image(height=h, width=w, colorspace=4,
                                      encoded_image_string=data)
                fw.add_summary(Summary(value=[Summary.Value(tag=k, image=image)]),
                               global_step=0)
            else:
                writer.add_figure(k, fig, close=False)
    finally:
        writer.close()
