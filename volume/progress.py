"""Progress reporting and cancellation for long steps, shared by the core and the session layer.

A long computation takes ``progress``, a callable ``progress(fraction, message)``. The session layer passes one
that also checks a :class:`CancelToken` and raises :class:`~facerecon.volume.errors.Cancelled` when it is set, so a
core loop that reports progress is also a place where it can be stopped. Loops with many short iterations call
``progress`` once per iteration (or per block): a cancel takes effect within one iteration.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from .errors import Cancelled

Progress = Callable[[float, str], None]


class CancelToken:
    """Set from any thread (a Cancel button, a signal handler); checked by the computation at its progress points."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        self._event.set()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()

    def raise_if_cancelled(self) -> None:
        if self._event.is_set():
            raise Cancelled("cancelled")


def scaled(progress: Progress | None, lo: float, hi: float) -> Progress | None:
    """A progress callback mapping [0, 1] onto [lo, hi] of `progress` (None stays None)."""
    if progress is None:
        return None
    return lambda f, msg: progress(lo + (hi - lo) * min(max(f, 0.0), 1.0), msg)


def monitor(progress: Progress | None, cancel: CancelToken | None) -> Progress:
    """One callback for the core: reports to `progress` (if any) and raises Cancelled once `cancel` is set."""

    def report(fraction: float, message: str) -> None:
        if cancel is not None:
            cancel.raise_if_cancelled()
        if progress is not None:
            progress(fraction, message)

    return report


def tick(progress: Progress | None, fraction: float, message: str) -> None:
    """Report if there is someone to report to (the core's idiom for an optional callback)."""
    if progress is not None:
        progress(fraction, message)
