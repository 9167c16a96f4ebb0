"""Progress of long work: a rich bar on a terminal, plain lines every few seconds in a file or a CI log.

A bar drawn into a file is cut to the width of no terminal; a line such as
``random-policy steps on mattar/Navigation-0-v0: 4,000/8,000 (50%), 3 s elapsed, ~3 s left`` reads anywhere.
"""

from __future__ import annotations

import sys
import time
import warnings
from typing import Any, TextIO

from stable_baselines3.common.callbacks import BaseCallback

LINE_INTERVAL_S = 5.0


def is_terminal(stream: TextIO | None = None) -> bool:
    """Whether ``stream`` (default: stdout) is an interactive terminal."""
    isatty = getattr(stream or sys.stdout, "isatty", None)
    return bool(isatty and isatty())


class ProgressLines:
    """The part of tqdm's interface the library uses, printed as a plain line at most every ``interval_s`` seconds.

    :param total: units of work in all.
    :param desc: what is counted.
    :param interval_s: seconds between lines (the first and the last line are always printed).
    :param stream: where the lines go (default: stdout).
    """

    def __init__(self, total: int, desc: str, interval_s: float = LINE_INTERVAL_S, stream: TextIO | None = None) -> None:
        self.total, self.desc, self.interval_s, self.stream = int(total), desc, interval_s, stream
        self.n, self.postfix = 0, ""
        self._start = self._last = time.perf_counter()
        self._printed: int | None = None

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        reached_total = self.n >= self.total > (self._printed or 0)
        if self._printed is None or now - self._last >= self.interval_s or reached_total:
            self._print(now)

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text

    def close(self) -> None:
        if self._printed != self.n:
            self._print(time.perf_counter())

    def _print(self, now: float) -> None:
        elapsed = now - self._start
        line = f"{self.desc}: {self.n:,}/{self.total:,}"
        if self.total > 0:
            line += f" ({100 * self.n / self.total:.0f}%)"
        line += f", {elapsed:.0f} s elapsed"
        if 0 < self.n < self.total:
            line += f", ~{elapsed * (self.total - self.n) / self.n:.0f} s left"
        if self.postfix:
            line += f", {self.postfix}"
        print(line, file=self.stream or sys.stdout, flush=True)
        self._last, self._printed = now, self.n


def progress(total: int, enabled: bool, desc: str) -> Any:
    """A progress display for ``total`` units: tqdm's rich bar on a terminal (as SB3's ``progress_bar=True``),
    :class:`ProgressLines` elsewhere, None when disabled."""
    if not enabled:
        return None
    if not is_terminal():
        return ProgressLines(total, desc)
    try:
        from tqdm import TqdmExperimentalWarning
        from tqdm.rich import tqdm

        warnings.filterwarnings("ignore", category=TqdmExperimentalWarning)
    except ImportError:
        from tqdm import tqdm
    return tqdm(total=total, desc=desc)


class ProgressLinesCallback(BaseCallback):
    """``learn(progress_bar=True)`` off a terminal: a plain line of env steps every few seconds."""

    def __init__(self, desc: str = "env steps") -> None:
        super().__init__()
        self.desc = desc
        self.lines: ProgressLines | None = None

    def _on_training_start(self) -> None:
        self.lines = ProgressLines(self.locals["total_timesteps"] - self.model.num_timesteps, self.desc)
        self._seen = self.model.num_timesteps

    def _on_step(self) -> bool:
        assert self.lines is not None
        self.lines.update(self.model.num_timesteps - self._seen)
        self._seen = self.model.num_timesteps
        return True

    def _on_training_end(self) -> None:
        if self.lines is not None:
            self.lines.close()
