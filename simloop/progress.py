"""Progress bars on stderr: drawn only on a terminal and never with --quiet."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    """A one-line bar ``label [####----] done/total rate ETA h:mm:ss``, redrawn at most 10 times
    a second; the time left is the rest at the mean rate so far."""

    def __init__(self, label: str, enabled: bool, stream: TextIO | None = None) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.started = time.perf_counter()
        self.last_draw = 0.0
        self.drawn = False

    def __call__(self, done: int, total: int, note: str = "") -> None:
        """Show ``done`` of ``total`` units, and ``note`` after them."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if now - self.last_draw < 0.1 and done < total:
            return
        self.last_draw = now
        share = done / total if total else 1.0
        filled = int(share * 30)
        rate = done / max(now - self.started, 1e-9)
        left = f" ETA {clock((total - done) / rate)}" if 0 < done < total else ""
        self.stream.write(
            f"\r{self.label} [{'#' * filled}{'-' * (30 - filled)}] {done}/{total} "
            f"{_pace(rate, done)}{left}{f' ({note})' if note else ''}\x1b[K"
        )
        self.drawn = True
        if done >= total:
            self.close()
        self.stream.flush()

    def close(self) -> None:
        """End the bar's line."""
        if self.drawn:
            self.stream.write("\n")
            self.stream.flush()
            self.drawn = False


def _pace(rate: float, done: int) -> str:
    """Units a second, or seconds a unit for units slower than one a second (sweep runs)."""
    if rate >= 1 or done == 0:
        return f"{rate:,.0f}/s"
    return f"{1 / rate:,.1f} s each"


def clock(seconds: float) -> str:
    """``seconds`` as h:mm:ss."""
    whole = int(round(seconds))
    return f"{whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d}"


def progress_factory(quiet: bool, stream: TextIO | None = None):
    """A function label -> ProgressBar, enabled when stderr is a terminal and not quiet."""
    out = stream or sys.stderr
    enabled = not quiet and out.isatty()
    return lambda label: ProgressBar(label, enabled, out)
