"""Progress bars of the simulator, shown only on a terminal.

A fixed-step run counts steps; an adaptive or stiff solver takes steps of its own size,
so its bar runs over the simulated interval ``[t0, t1]`` (s) and is moved to the latest
time the solver has reached (a right-hand-side call or an accepted step), never back.
Piped or redirected (``sys.stderr`` not a TTY), no bar is drawn at all: a log file then
holds the one-line stage headers of the caller, not carriage-return redraws.
"""

from __future__ import annotations

import sys


def on_terminal() -> bool:
    """Whether ``sys.stderr`` (where the bars go) is a terminal; False when it is piped,
    redirected to a file, or closed."""
    try:
        return sys.stderr is not None and sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def step_bar(total: int, enabled: bool):
    """tqdm bar over ``total`` steps, shown after 1 s, only on a terminal."""
    from tqdm.auto import tqdm

    return tqdm(total=total, disable=not (enabled and on_terminal()), unit="step",
                delay=1.0, leave=False, mininterval=0.1)


class SimTimeProgress:
    """A tqdm bar over ``[t0, t1]`` s; ``to(t)`` moves it to ``min(t, t1)`` when later than
    what it shows. Shown after 1 s, only on a terminal (or into an explicit ``file``)."""

    def __init__(self, t0: float, t1: float, enabled: bool, file=None):
        from tqdm.auto import tqdm

        show = enabled and (file is not None or on_terminal())
        self.t0, self.t1 = t0, t1
        self.bar = tqdm(total=t1 - t0, disable=not show, unit="s", delay=1.0, leave=False,
                        mininterval=0.1, file=file,
                        bar_format="{l_bar}{bar}| t = {n:.4g}/{total:.4g} s "
                                   "[{elapsed}<{remaining}]")
        self.reached = t0

    def to(self, t: float) -> None:
        t = min(float(t), self.t1)
        if t > self.reached:
            self.bar.update(t - self.reached)
            self.reached = t

    def close(self) -> None:
        self.bar.close()
