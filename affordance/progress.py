"""Progress with a total and an ETA, and the library's log (``logging``, not print).

Library code reports through ``logging.getLogger("affordance")`` (or a child); a command
line calls :func:`log_to_stderr` once so those messages reach the user as plain lines.
:class:`Progress` counts units of a job of known size and prefixes each message with
``[done/total, elapsed, ETA]``.
"""

from __future__ import annotations

import logging
import math
import sys
import time

__all__ = ["LOG", "Progress", "format_auroc", "format_duration", "log_to_stderr"]

LOG = logging.getLogger("affordance")


def log_to_stderr(level: int = logging.INFO) -> None:
    """Show the library's messages on stderr as bare lines (once per process)."""
    if not any(getattr(h, "_affordance_cli", False) for h in LOG.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(message)s"))
        handler._affordance_cli = True  # type: ignore[attr-defined]
        LOG.addHandler(handler)
    LOG.setLevel(level)
    LOG.propagate = False


def format_duration(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h07m``; ``?`` when unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{(s % 3600) // 60:02d}m"


def format_auroc(value: float) -> str:
    """AUROC to 3 places, or why it is undefined (held-out labels of one class only)."""
    if value is None or not math.isfinite(value):
        return "undefined: held-out labels are all one class"
    return f"{value:.3f}"


class Progress:
    """``total`` units of work; :meth:`step` marks ``n`` done and returns the message with
    ``[done/total, elapsed, ETA]`` in front (the ETA from the mean time per unit so far).

    Args:
        total: units the job has (> 0).
        clock: seconds, monotonic (tests pass a fake one).
    """

    def __init__(self, total: int, *, clock=time.perf_counter) -> None:
        if total < 1:
            raise ValueError(f"total must be >= 1, got {total}")
        self.total = int(total)
        self.done = 0
        self._clock = clock
        self._start = clock()

    @property
    def elapsed(self) -> float:
        return self._clock() - self._start

    @property
    def eta(self) -> float:
        """Seconds left at the mean rate so far (inf before the first unit)."""
        if self.done == 0:
            return math.inf
        return self.elapsed / self.done * (self.total - self.done)

    def step(self, message: str = "", n: int = 1) -> str:
        self.done = min(self.total, self.done + n)
        head = (f"[{self.done}/{self.total}, {format_duration(self.elapsed)} elapsed, "
                f"ETA {format_duration(self.eta)}]")
        return f"{head} {message}".rstrip()
