"""Progress in simulated time for the adaptive and stiff drivers (issue 27).

A fixed-step run counts steps; an adaptive or stiff solver takes steps of its own size,
so its bar runs over the simulated interval ``[t0, t1]`` (s) and is moved to the latest
time the solver has reached (a right-hand-side call or an accepted step), never back.
"""

from __future__ import annotations

import sys


class SimTimeProgress:
    """A tqdm bar over ``[t0, t1]`` s; ``to(t)`` moves it to ``min(t, t1)`` when later than
    what it shows. Shown after 1 s; off a terminal it prints at most every 30 s."""

    def __init__(self, t0: float, t1: float, enabled: bool, file=None):
        from tqdm.auto import tqdm

        tty = sys.stderr.isatty() if file is None else False
        self.t0, self.t1 = t0, t1
        self.bar = tqdm(total=t1 - t0, disable=not enabled, unit="s", delay=1.0, leave=False,
                        mininterval=0.1 if tty else 30.0, file=file,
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
