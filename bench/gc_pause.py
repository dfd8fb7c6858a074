"""The pause of a full garbage collection in a process set up like the daemon, before and
after ``gc.freeze()`` (which ``ftbridge run`` calls once everything is started).

Imports what the daemon imports and opens a zenoh session on loopback, then times
``gc.collect()`` (the median of 7, wall and CPU time) before and after freezing.

Usage: ``python bench/gc_pause.py``
"""

from __future__ import annotations

import gc
import time

import ftbridge.daemon.runtime.run_command  # noqa: F401  (everything `ftbridge run` imports)
from ftbridge.daemon.runtime.zenoh_session import open_session


def full_collection_ms() -> tuple[float, float]:
    """Median wall and CPU time of ``gc.collect()``, ms."""
    runs = []
    for _ in range(7):
        t0, c0 = time.perf_counter(), time.thread_time()
        gc.collect()
        runs.append(((time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3))
    return sorted(runs)[3]


def main() -> int:
    session = open_session({}, "tcp/127.0.0.1:0")
    try:
        objects = len(gc.get_objects())
        wall, cpu = full_collection_ms()
        print(f"{objects} tracked objects: full collection {wall:.1f} ms wall, {cpu:.1f} ms CPU")
        gc.freeze()
        wall, cpu = full_collection_ms()
        print(
            f"after gc.freeze() ({gc.get_freeze_count()} frozen): full collection "
            f"{wall:.3f} ms wall, {cpu:.3f} ms CPU"
        )
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
