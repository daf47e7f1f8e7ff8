"""Progress of long work that reads well both on a terminal and in a log.

On a terminal a tqdm bar redraws itself in place. In CI, under ``nohup`` or
through a pipe the same redraws become thousands of carriage returns in one
line of the log; there a `LogProgress` prints one plain line every
`LOG_EVERY_S` seconds and one when the work ends. `progress_bar` picks
between them by asking whether its stream (stderr by default) is a terminal.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Iterable, Iterator
from typing import IO, Any

#: seconds between two log lines when stderr is not a terminal
LOG_EVERY_S = 10.0


def _mode(stream: IO[str]) -> str:
    try:
        return "bar" if stream.isatty() else "log"
    except (AttributeError, ValueError):  # closed or foreign streams
        return "log"


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:d}:{s % 60:02d}"


class LogProgress:
    """The part of tqdm's interface the project uses (``update``, ``n``, ``total``, ``set_postfix``,
    ``write``, ``close``, iteration, ``with``), printing whole lines at most every ``every`` seconds."""

    def __init__(
        self,
        iterable: Iterable | None = None,
        total: float | None = None,
        desc: str = "",
        unit: str = "it",
        initial: float = 0,
        file: IO[str] | None = None,
        every: float = LOG_EVERY_S,
        enabled: bool = True,
    ):
        if total is None and iterable is not None:
            try:
                total = len(iterable)  # type: ignore[arg-type]
            except TypeError:
                total = None
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n = initial
        self.disable = not enabled
        self._file = file if file is not None else sys.stderr
        self._every = float(every)
        self._start = time.monotonic()
        self._last = self._start
        self._start_n = initial
        self._postfix = ""
        self._closed = False

    def __iter__(self) -> Iterator:
        for item in self.iterable if self.iterable is not None else ():
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> LogProgress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def line(self) -> str:
        """The status line: done/total, percent, elapsed, rate, remaining."""
        el = time.monotonic() - self._start
        done = self.n - self._start_n
        rate = done / el if el > 0 else float("nan")
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            eta = (self.total - self.n) / rate if rate and rate > 0 else float("nan")
            body = f"{_num(self.n)}/{_num(self.total)} {self.unit} ({100.0 * self.n / self.total:.0f} %)"
            tail = f", {_clock(el)} elapsed, {_clock(eta)} left"
        else:
            body, tail = f"{_num(self.n)} {self.unit}", f", {_clock(el)} elapsed"
        speed = f", {rate:.3g} {self.unit}/s" if math.isfinite(rate) and rate > 0 else ""
        post = f" [{self._postfix}]" if self._postfix else ""
        return head + body + tail + speed + post

    def _emit(self) -> None:
        if self.disable:
            return
        print(self.line(), file=self._file, flush=True)
        self._last = time.monotonic()

    def update(self, k: float = 1) -> None:
        self.n += k
        if not self.disable and time.monotonic() - self._last >= self._every:
            self._emit()

    def set_postfix(self, ordered_dict: dict | None = None, refresh: bool = True, **kw: Any) -> None:
        items = {**(ordered_dict or {}), **kw}
        self._postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_description(self, desc: str = "", refresh: bool = True) -> None:
        self.desc = desc

    def write(self, s: str, file: IO[str] | None = None, end: str = "\n") -> None:
        print(s, file=file if file is not None else self._file, end=end, flush=True)

    def refresh(self) -> None:
        self._emit()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.n != self._start_n or self.total:
            self._emit()


def _num(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else f"{x:.3g}"


def progress_bar(
    iterable: Iterable | None = None,
    total: float | None = None,
    desc: str = "",
    unit: str = "it",
    initial: float = 0,
    leave: bool = False,
    file: IO[str] | None = None,
    enabled: bool = True,
) -> Any:
    """A tqdm bar on a terminal, a `LogProgress` otherwise (see the module docstring); ``enabled=False``
    gives one that prints nothing."""
    stream = file if file is not None else sys.stderr
    mode = _mode(stream) if enabled else "off"
    if mode == "bar":
        from tqdm import tqdm

        return tqdm(
            iterable, total=total, desc=desc, unit=unit, initial=initial, leave=leave, file=stream, dynamic_ncols=True
        )
    return LogProgress(iterable, total, desc, unit, initial, stream, enabled=mode != "off")
