"""CPU time of the stages of the pipeline thread, each measured inclusive of what it calls.

A sampling profiler reports wall time: on the pipeline thread at 1000 Hz that is mostly
the wait for the next datagram, and what remains is blurred by the profiler's own cost. This
times chosen methods with ``time.thread_time_ns`` around each call on one thread (calls
from other threads go through untimed), so a stage's figure is the CPU the thread spent in
it, cold caches after each sleep included. Each timed call adds about two
``thread_time_ns`` calls (a system call each, ~1 us on this machine) to itself and to the
stages around it.

Used by ``bench/profile_pipeline.py --stages``.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


@dataclass
class StageTotal:
    """CPU time and calls of one stage."""

    cpu_ns: int = 0
    calls: int = 0


class StageTimer:
    """Measures methods of classes on the thread that creates the timer.

    The wrappers stay installed until :meth:`remove`.
    """

    def __init__(self) -> None:
        self.totals: dict[str, StageTotal] = {}
        self._thread_id = threading.get_ident()
        self._installed: list[tuple[Any, str, Any]] = []

    def measure(self, owner: Any, name: str, label: str | None = None) -> None:
        """Time ``owner.name`` (looked up through the class's bases; the wrapper goes on
        ``owner`` itself, so a sibling class that inherits the same method is untouched).
        ``owner`` is a class, or an object whose own attribute ``name`` is (a bound method
        of the compiled core)."""
        original = getattr(owner, name)
        owner_name = getattr(owner, "__name__", type(owner).__name__)
        total = self.totals.setdefault(label or f"{owner_name}.{name}", StageTotal())
        thread_id = self._thread_id

        @functools.wraps(original)
        def timed(*args: Any, **kwargs: Any) -> Any:
            if threading.get_ident() != thread_id:
                return original(*args, **kwargs)
            start = time.thread_time_ns()
            try:
                return original(*args, **kwargs)
            finally:
                total.cpu_ns += time.thread_time_ns() - start
                total.calls += 1

        self._installed.append((owner, name, owner.__dict__.get(name)))
        setattr(owner, name, timed)

    def remove(self) -> None:
        """Put every timed method back as it was."""
        for owner, name, own in reversed(self._installed):
            if own is None:
                delattr(owner, name)
            else:
                setattr(owner, name, own)
        self._installed.clear()

    def report(self, per: int, per_label: str, write: Callable[[str], object] = print) -> None:
        """One line per stage, in the order they were timed: CPU per ``per`` events and per
        call."""
        write(f"{'stage':<34}{'calls':>9}{f'us per {per_label}':>20}{'us per call':>14}")
        for label, total in self.totals.items():
            write(
                f"{label:<34}{total.calls:>9}{total.cpu_ns / 1e3 / max(per, 1):>20.1f}"
                f"{total.cpu_ns / 1e3 / max(total.calls, 1):>14.1f}"
            )
