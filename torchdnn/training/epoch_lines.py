"""Training progress off a terminal: one line per epoch instead of a redrawn bar.

On a terminal the trainer shows Lightning's tqdm bar (its description the epoch counter,
:func:`torchdnn.training.module.epoch_progress_bar`). Piped or redirected, a bar's
carriage-return redraws fill a log file (tens of kB per minute of training), so
:class:`EpochLines` takes the progress-bar slot instead and prints, at the end of each
training epoch, one line such as ``epoch 3/25: train/loss_epoch 0.00655, val/loss
0.00192`` to ``sys.stderr`` (global rank 0 only).
"""

from __future__ import annotations

import math
import sys

from lightning.pytorch.callbacks.progress.progress_bar import ProgressBar


class EpochLines(ProgressBar):
    """Lightning progress "bar" that writes one line per finished training epoch."""

    def __init__(self, file=None):
        super().__init__()
        self._enabled = True
        self._file = file

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        return self._enabled

    def line(self, trainer, pl_module) -> str:
        """``"epoch E/N: name value, ..."`` of the epoch that just ended."""
        from torchdnn.training.module import epoch_label

        parts = []
        for name, value in self.get_metrics(trainer, pl_module).items():
            if name == "v_num" or name.endswith("_step"):
                continue
            try:
                x = float(value)  # type: ignore[arg-type]  # a dict raises TypeError: skipped
            except (TypeError, ValueError):
                continue
            if math.isfinite(x) or math.isnan(x):
                parts.append(f"{name} {x:.4g}")
        label = epoch_label(trainer.current_epoch, trainer.max_epochs)
        return f"{label}: {', '.join(parts)}" if parts else label

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        if not self._enabled or trainer.sanity_checking or not trainer.is_global_zero:
            return
        print(self.line(trainer, pl_module), file=self._file or sys.stderr, flush=True)
