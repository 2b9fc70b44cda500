"""A one-line progress bar on stderr for long runs (studies now; design and calibrate later).

Written here rather than taken from tqdm: what the commands need is one bar, redrawn a few
times a second at most, that stays silent when stderr is not a terminal (a log file, a pipe,
CI) or under ``--quiet``. That is ~80 lines; tqdm (well kept, no dependencies of its own)
would bring notebook widgets, smoothing, nested bars and a new install step for every
environment, CI's fresh clone included, for none of which jaxcal has a use.

    with progress(total=400, label="trials") as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk), label="plane-unknown/lm level 0.01")
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Iterable, Iterator
from typing import TextIO, TypeVar

T = TypeVar("T")

# Redraws closer together than this are skipped (the final one never is): a bar updated per
# item of a fast loop must not cost more than the loop.
_MIN_INTERVAL_S = 0.1


class Progress:
    """A bar from ``initial`` to ``total`` units. ``update`` and ``close`` do nothing when it
    is quiet, so callers never test for a terminal themselves."""

    def __init__(
        self,
        total: int,
        label: str = "",
        *,
        quiet: bool = False,
        unit: str = "",
        initial: int = 0,
        stream: TextIO | None = None,
    ):
        self.total = max(int(total), 0)
        self.done = max(int(initial), 0)
        self.label = label
        self.unit = unit
        self._stream = stream if stream is not None else sys.stderr
        self.enabled = not quiet and _is_terminal(self._stream)
        self._initial = self.done
        self._started = time.perf_counter()
        self._last_draw = -math.inf
        self._drawn = False
        self._closed = False
        self._width = 0

    def update(self, n: int = 1, label: str | None = None) -> None:
        """Advance by ``n`` units; ``label`` replaces the text after the counts."""
        self.done += int(n)
        if label is not None:
            self.label = label
        if not self.enabled or self._closed:
            return
        now = time.perf_counter()
        if now - self._last_draw >= _MIN_INTERVAL_S or self.done >= self.total:
            self._draw(now)

    def close(self) -> None:
        """End the bar's line (once), so later output starts on a fresh line."""
        if self._closed:
            return
        self._closed = True
        if self.enabled and self._drawn:
            self._draw(time.perf_counter())
            self._stream.write("\n")
            self._stream.flush()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def line(self, now: float) -> str:
        """The text of the bar at time ``now`` (perf_counter seconds), fitted to the terminal."""
        width = shutil.get_terminal_size((80, 24)).columns
        fraction = min(self.done / self.total, 1.0) if self.total else 1.0
        elapsed = now - self._started
        made = self.done - self._initial  # the rate counts this run's work only (resumes)
        rate = made / elapsed if elapsed > 0 and made > 0 else 0.0
        remaining = (self.total - self.done) / rate if rate > 0 else math.nan
        unit = f" {self.unit}" if self.unit else ""
        counts = f" {self.done}/{self.total}{unit} {100 * fraction:3.0f}%"
        eta = f"  ETA {_duration(remaining)}" if self.done < self.total else ""
        tail = f"{counts}{eta}  {_duration(elapsed)} elapsed"
        label = f"  {self.label}" if self.label else ""
        if len(tail) + len(label) + 12 > width:  # a narrow terminal: the label matters more
            tail = f"{counts}{eta}"
        bar_width = max(10, min(30, width - len(tail) - len(label) - 3))
        filled = int(round(bar_width * fraction))
        text = f"[{'#' * filled}{'-' * (bar_width - filled)}]{tail}{label}"
        return text[: max(width - 1, 1)]

    def _draw(self, now: float) -> None:
        text = self.line(now)
        # Pad to the width drawn before, so a shorter label leaves no stale characters.
        self._stream.write("\r" + text.ljust(self._width))
        self._stream.flush()
        self._width = len(text)
        self._last_draw = now
        self._drawn = True


def progress(
    total: int,
    label: str = "",
    quiet: bool = False,
    *,
    unit: str = "",
    initial: int = 0,
    stream: TextIO | None = None,
) -> Progress:
    """A `Progress` bar (a context manager): silent when ``quiet`` or when the stream (stderr
    by default) is not a terminal."""
    return Progress(total, label, quiet=quiet, unit=unit, initial=initial, stream=stream)


def track(
    items: Iterable[T],
    label: str = "",
    *,
    total: int | None = None,
    quiet: bool = False,
    unit: str = "",
) -> Iterator[T]:
    """Yield ``items`` while a bar counts them (``total`` defaults to ``len(items)``)."""
    if total is None:
        total = len(items)  # type: ignore[arg-type]
    with progress(total, label, quiet, unit=unit) as bar:
        for item in items:
            yield item
            bar.update(1)


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(round(seconds))
    if seconds < 60:
        return f"{seconds}s"
    minutes, seconds = divmod(seconds, 60)
    if minutes < 60:
        return f"{minutes}m{seconds:02d}s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m"
