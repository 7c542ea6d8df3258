"""Progress bars that suit where the output goes.

On a terminal: a tqdm bar. Anywhere else (a file, a pipe, Docker, CI) a bar's carriage
returns fill the log with hundreds of KB of half lines, so the same calls print one
flushed line every ``every`` seconds and one at the end instead.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Self


def progress_bar(iterable: Iterable | None = None, *, total: int | None = None, desc: str = "",
             unit: str = "it", enabled: bool = True, every: float = 10.0, leave: bool = True):
    """A tqdm bar on a terminal, periodic lines elsewhere, nothing when not ``enabled``.

    Either wraps ``iterable`` or, without one, is updated by hand (``update``,
    ``set_postfix``, ``close``), as tqdm is."""
    stream = sys.stderr
    if enabled and stream.isatty():
        try:
            from tqdm import tqdm  # lazy: an optional dependency, needed on a terminal only
        except ImportError:  # the build extra brings tqdm; the lines below do without it
            pass
        else:
            return tqdm(iterable, total=total, desc=desc, unit=unit, leave=leave,
                        mininterval=0.5, file=stream)
    return LineProgress(iterable, total=total, desc=desc, unit=unit, enabled=enabled,
                        every=every)


class LineProgress:
    """tqdm's small surface that phasematch uses, as whole lines: "desc: n/total unit
    (p%), t s, postfix"."""

    def __init__(self, iterable: Iterable | None = None, *, total: int | None = None,
                 desc: str = "", unit: str = "it", enabled: bool = True, every: float = 10.0):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit = total, desc, unit
        self.enabled, self.every = enabled, every
        self.n = 0
        self.postfix = ""
        self.started = self.last = time.monotonic()
        self.closed = False

    def __iter__(self) -> Iterator:
        try:
            for item in self.iterable:
                yield item
                self.update(1)
        finally:
            self.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.every:
            self.last = now
            self._line()

    def set_postfix(self, values: dict | None = None, **kw) -> None:
        items = {**(values or {}), **kw}
        self.postfix = ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                                 for k, v in items.items())

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self.n:
                self._line()

    def _line(self) -> None:
        if not self.enabled:
            return
        count = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        share = f" ({100 * self.n / self.total:.0f}%)" if self.total else ""
        extra = f", {self.postfix}" if self.postfix else ""
        elapsed = time.monotonic() - self.started
        print(f"{self.desc}: {count} {self.unit}{share}, {elapsed:.0f} s{extra}",
              file=sys.stderr, flush=True)
