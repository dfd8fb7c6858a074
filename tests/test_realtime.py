"""``[realtime]``: SCHED_FIFO for the thread that starts the daemon and those it starts."""

from __future__ import annotations

import os
import threading

from ftbridge.daemon.runtime.realtime import enter_fifo


def _in_a_thread(priority: int) -> tuple[str | None, int, int]:
    """enter_fifo in a new thread: its answer, that thread's policy, and the policy of a
    thread it started afterwards."""
    found: dict[str, object] = {}

    def child() -> None:
        found["child"] = os.sched_getscheduler(0)

    def body() -> None:
        found["refused"] = enter_fifo(priority)
        found["policy"] = os.sched_getscheduler(0)
        started = threading.Thread(target=child)
        started.start()
        started.join()

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    refused = found["refused"]
    assert refused is None or isinstance(refused, str)
    return refused, int(found["policy"]), int(found["child"])  # type: ignore[call-overload]


def test_a_priority_puts_the_thread_and_the_threads_it_starts_under_fifo() -> None:
    refused, policy, child = _in_a_thread(5)
    if refused is None:
        assert (policy, child) == (os.SCHED_FIFO, os.SCHED_FIFO)
    else:  # no permission here: it says so and nothing changes
        assert "[realtime] priority 5 refused" in refused
        assert (policy, child) == (os.SCHED_OTHER, os.SCHED_OTHER)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this thread is untouched


def test_priority_zero_leaves_the_normal_scheduler() -> None:
    assert _in_a_thread(0) == (None, os.SCHED_OTHER, os.SCHED_OTHER)


def test_a_refusal_is_a_line_for_the_log_that_says_what_to_do() -> None:
    refused, policy, _ = _in_a_thread(100)  # beyond SCHED_FIFO's range: the kernel refuses
    assert refused is not None
    assert "priority 100 refused (Invalid argument)" in refused
    assert "LimitRTPRIO" in refused
    assert policy == os.SCHED_OTHER
