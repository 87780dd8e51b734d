"""Terminal progress: one rewritten status line on a TTY, nothing otherwise."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class TerminalProgress:
    """Callable ``(fraction, message)`` that draws ``[ 42%] message`` on stderr when it is a terminal."""

    def __init__(self, label: str, stream: TextIO | None = None, *, enabled: bool | None = None):
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        self.start = time.perf_counter()
        self._last = ""

    def __call__(self, fraction: float, message: str) -> None:
        if not self.enabled:
            return
        width = 30
        filled = int(round(width * min(max(fraction, 0.0), 1.0)))
        line = (f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * fraction:3.0f}% "
                f"{time.perf_counter() - self.start:5.1f}s {message}")  # fmt: skip
        pad = max(0, len(self._last) - len(line))
        self.stream.write(line + " " * pad)
        self.stream.flush()
        self._last = line

    def done(self) -> None:
        if self.enabled and self._last:
            self.stream.write("\n")
            self.stream.flush()
            self._last = ""
