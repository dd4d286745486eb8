"""Progress bars that suit where the output goes.

`progress_bar(...)` takes tqdm's arguments and returns a tqdm object. On a terminal it is tqdm's
usual bar. When the stream is not a terminal (`make demo > log`, a pipe, a batch job's log), the
same object prints one plain line at most every `PLAIN_INTERVAL_S` seconds, and a last line when
it closes, instead of a carriage-return frame every tenth of a second:

    train: 45% 450/1000 [01:10<01:26, 6.41step/s, loss=1.2]

Messages written through the bar (`bar.write(...)`) pass through unchanged.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Iterable
from typing import IO, Any, Optional

from tqdm import tqdm

PLAIN_INTERVAL_S = 5.0
_PLAIN_FORMAT = "{desc}: {percentage:.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_PLAIN_FORMAT_NO_TOTAL = "{desc}: {n_fmt} [{elapsed}, {rate_fmt}{postfix}]"


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class PlainLines:
    """A file for tqdm that turns its redraws into lines, at most one per `interval` seconds.

    tqdm draws a bar by writing "\\r" + text; each such frame replaces the pending one and is
    written as a line once `interval` seconds have passed since the last line. The newline tqdm
    writes when a bar closes flushes the pending frame, so the final state is always printed.
    Anything else (messages) is written as it comes.
    """

    def __init__(self, stream: IO[str], interval: float = PLAIN_INTERVAL_S,
                 clock=time.monotonic):
        self.stream, self.interval, self.clock = stream, interval, clock
        self._pending: Optional[str] = None
        self._last_line = -float("inf")
        self._at_line_start = True

    def _emit(self, text: str) -> None:
        self.stream.write(text + "\n")
        self.stream.flush()
        self._at_line_start = True

    def write(self, s: str) -> int:
        if s.startswith("\r"):
            frame = s.strip("\r").rstrip()
            if frame:
                self._pending = frame
                now = self.clock()
                if now - self._last_line >= self.interval:
                    self._emit(frame)
                    self._pending, self._last_line = None, now
        elif s == "\n":
            if self._pending is not None:
                self._emit(self._pending)
                self._pending = None
            elif not self._at_line_start:
                self._emit("")
        elif s:
            self.stream.write(s)
            self._at_line_start = s.endswith("\n")
        return len(s)

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(iterable: Optional[Iterable] = None, *, file: Optional[IO[str]] = None,
                 interval: float = PLAIN_INTERVAL_S, **kwargs: Any) -> tqdm:
    """tqdm(iterable, **kwargs) on `file` (default stderr): a bar on a terminal, plain lines
    every `interval` seconds elsewhere (see the module docstring)."""
    stream = sys.stderr if file is None else file
    if kwargs.get("disable") or _is_terminal(stream):
        return tqdm(iterable, file=stream, **kwargs)
    kwargs.pop("dynamic_ncols", None)
    total = kwargs.get("total")
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    kwargs.setdefault("bar_format", _PLAIN_FORMAT if total is not None else _PLAIN_FORMAT_NO_TOTAL)
    kwargs.setdefault("mininterval", min(interval, 1.0))
    return tqdm(iterable, file=PlainLines(stream, interval), **kwargs)
