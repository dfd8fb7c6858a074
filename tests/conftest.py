"""Shared test fixtures: every test must leave no thread and no socket behind.

After each test (and a short grace period for threads and sockets that are already on their
way out: a library's own runtime, the Foxglove SDK's, closes a stopped server's connections
on its threads) the fixture compares the live threads and the process's open socket descriptors
(``/proc/self/fd``) with what was there before, and fails the test on any difference, as
python-can's and pymodbus's suites do.
"""

from __future__ import annotations

import gc
import os
import sys
import threading
import time
from collections.abc import Iterator

import pytest

#: How long threads started by a test may take to finish after it returns, and sockets it
#: opened to close.
THREAD_GRACE_S = 2.0
_FD_DIR = "/proc/self/fd"


def open_sockets() -> set[tuple[int, str]]:
    """(descriptor, ``socket:[inode]``) of every open socket of this process (empty where
    ``/proc`` is unavailable)."""
    sockets: set[tuple[int, str]] = set()
    try:
        names = os.listdir(_FD_DIR)
    except OSError:
        return sockets
    for name in names:
        try:
            target = os.readlink(f"{_FD_DIR}/{name}")
        except OSError:  # closed between listdir and readlink (or the listing itself)
            continue
        if target.startswith("socket:"):
            sockets.add((int(name), target))
    return sockets


def _threads_still_alive(before: set[threading.Thread], grace_s: float) -> list[threading.Thread]:
    deadline = time.monotonic() + grace_s
    alive = []
    for thread in threading.enumerate():
        if thread in before or thread is threading.current_thread():
            continue
        thread.join(max(0.0, deadline - time.monotonic()))
        if thread.is_alive():
            alive.append(thread)
    return alive


def _sockets_still_open(before: set[tuple[int, str]], grace_s: float) -> list[tuple[int, str]]:
    deadline = time.monotonic() + grace_s
    while (opened := open_sockets() - before) and time.monotonic() < deadline:
        time.sleep(0.01)
    return sorted(opened)


@pytest.fixture(autouse=True, scope="module")
def release_cached_sessions() -> Iterator[None]:
    """After each module, drop the virtual-cell sessions ``analyze_case`` caches for it:
    kept, they would make every later test's ``gc.collect()`` walk them (seconds per test)."""
    yield
    cases = sys.modules.get("analyze_case")
    if cases is not None:
        cases.clear_caches()
    # what the module's tests froze (below) is collected once, here
    gc.unfreeze()
    gc.collect()


@pytest.fixture(autouse=True)
def no_leaked_threads_or_sockets() -> Iterator[None]:
    """Fail a test that leaves threads running or sockets open."""
    # What exists before the test is moved out of the collector's sight, so that the
    # collection after it walks only what the test made (a full one walks the whole heap:
    # 0.11 s a test in tests/test_netft.py, 0.4 ms frozen). A cycle of the test's own
    # objects is collected as before; one through an older object stays, and a socket in it
    # fails the test as open (loud, never a pass).
    gc.freeze()
    threads_before = set(threading.enumerate())
    sockets_before = open_sockets()
    yield
    gc.collect()  # objects in reference cycles close their sockets (and warn) now
    threads = _threads_still_alive(threads_before, THREAD_GRACE_S)
    sockets = _sockets_still_open(sockets_before, THREAD_GRACE_S)
    problems = []
    if threads:
        problems.append(f"threads still running: {[t.name for t in threads]}")
    if sockets:
        problems.append(f"sockets still open (fd, inode): {sockets}")
    if problems:
        pytest.fail("test leaked resources: " + "; ".join(problems))
