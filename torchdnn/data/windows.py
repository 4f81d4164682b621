"""Trajectory windows (multiple-shooting segments) as a torch ``Dataset`` and a
``LightningDataModule``.

A window is ``length + 1`` consecutive samples of one trajectory: ``y`` (L+1, p),
``x`` (L+1, n) (true state, for diagnostics only), ``u`` (L+1, m) and ``t`` (L+1,) s.
Windows start every ``stride`` samples. Normalisation statistics (per-channel mean and
standard deviation of ``y`` and ``u``) are computed from the **training split only** and
handed to every split (the training module uses them to scale the loss and the MLP
baseline to normalise its inputs; the stored data stay in physical units).
"""

from __future__ import annotations

from dataclasses import dataclass

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from torchdnn.data.generate import LoadedDataset


@dataclass
class Normalization:
    """Per-channel statistics of the training split: ``y_mean, y_std`` (p,), ``u_mean,
    u_std`` (m,) (std floored at ``1e-8`` so constant channels stay finite)."""

    y_mean: Tensor
    y_std: Tensor
    u_mean: Tensor
    u_std: Tensor

    @classmethod
    def from_split(cls, split: dict[str, np.ndarray], eps: float = 1e-8) -> Normalization:
        y = torch.as_tensor(split["y"], dtype=torch.float64).reshape(-1, split["y"].shape[-1])
        u = torch.as_tensor(split["u"], dtype=torch.float64).reshape(-1, split["u"].shape[-1])
        return cls(y.mean(0), y.std(0).clamp_min(eps), u.mean(0),
                   u.std(0).clamp_min(eps) if u.shape[-1] else u.std(0))

    def as_dict(self) -> dict[str, list[float]]:
        return {k: getattr(self, k).tolist() for k in ("y_mean", "y_std", "u_mean", "u_std")}

    @classmethod
    def from_dict(cls, d: dict[str, list[float]]) -> Normalization:
        return cls(*(torch.tensor(d[k], dtype=torch.float64)
                     for k in ("y_mean", "y_std", "u_mean", "u_std")))


class TrajectoryWindows(Dataset):
    """Windows of ``length`` sampling intervals of every trajectory of one split."""

    def __init__(self, split: dict[str, np.ndarray], length: int, stride: int | None = None,
                 dtype: torch.dtype = torch.float64):
        T = split["y"].shape[1]
        if not 1 <= length < T:
            raise ValueError(f"length: expected 1 <= length < {T} samples, got {length}")
        stride = length if stride is None else stride
        if stride < 1:
            raise ValueError(f"stride: expected >= 1, got {stride}")
        self.length = length
        self.t = torch.as_tensor(split["t"], dtype=dtype)
        self.y = torch.as_tensor(split["y"], dtype=dtype)
        self.x = torch.as_tensor(split["x"], dtype=dtype)
        self.u = torch.as_tensor(split["u"], dtype=dtype)
        starts = range(0, T - length, stride)
        self.index = [(i, s) for i in range(self.y.shape[0]) for s in starts]
        self._index = torch.tensor(self.index, dtype=torch.long).reshape(-1, 2)

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        i, s = self.index[k]
        sl = slice(s, s + self.length + 1)
        return {"t": self.t[sl], "y": self.y[i, sl], "x": self.x[i, sl], "u": self.u[i, sl]}

    def batch(self, ks: list[int]) -> dict[str, Tensor]:
        """Windows ``ks`` stacked, (len(ks), L+1, .): the values of ``__getitem__``
        stacked by the default collate, in one gather per field."""
        i, s = self._index[torch.as_tensor(ks, dtype=torch.long)].unbind(-1)
        j = s[:, None] + torch.arange(self.length + 1)
        return {"t": self.t[j], "y": self.y[i[:, None], j], "x": self.x[i[:, None], j],
                "u": self.u[i[:, None], j]}


class _BatchedWindows(Dataset):
    """A :class:`TrajectoryWindows` whose DataLoader fetches a batch at once
    (``__getitems__``; collated already, see :func:`_collated`)."""

    def __init__(self, windows: TrajectoryWindows):
        self.windows = windows

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, k: int) -> dict[str, Tensor]:
        return self.windows[k]

    def __getitems__(self, ks: list[int]) -> dict[str, Tensor]:
        return self.windows.batch(ks)


def _collated(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    return batch


def _loader(windows: TrajectoryWindows, batch_size: int, **kw) -> DataLoader:
    """DataLoader of ``windows`` in batches of ``batch_size``, each fetched in one gather
    (the same batches as the default per-window fetch and collate)."""
    return DataLoader(_BatchedWindows(windows), batch_size=batch_size, collate_fn=_collated,  # type: ignore[arg-type]  # a dict
                      **kw)


class WindowDataModule(L.LightningDataModule):
    """Train/val/test windows of a :class:`~torchdnn.data.generate.LoadedDataset`.

    ``length``/``stride``: window size and spacing in samples; the test loader yields
    whole trajectories (one window each) for free-run evaluation.
    """

    def __init__(self, dataset: LoadedDataset, *, length: int = 20, stride: int | None = None,
                 batch_size: int = 64, dtype: torch.dtype = torch.float64, seed: int = 0):
        super().__init__()
        self.dataset, self.length, self.stride = dataset, length, stride
        self.batch_size, self.dtype, self.seed = batch_size, dtype, seed
        self.norm = Normalization.from_split(dataset["train"])
        self.sample_period = dataset.sample_period

    def _windows(self, split: str) -> TrajectoryWindows:
        return TrajectoryWindows(self.dataset[split], self.length, self.stride, self.dtype)

    def train_dataloader(self) -> DataLoader:
        g = torch.Generator().manual_seed(self.seed)
        return _loader(self._windows("train"), self.batch_size, shuffle=True, generator=g)

    def val_dataloader(self) -> DataLoader:
        return _loader(self._windows("val"), self.batch_size)

    def test_dataloader(self) -> DataLoader:
        T = self.dataset["test"]["y"].shape[1]
        return _loader(TrajectoryWindows(self.dataset["test"], T - 1, T, self.dtype),
                       self.batch_size)
