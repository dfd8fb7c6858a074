"""``[realtime]``: SCHED_FIFO for the thread that starts the daemon and those it starts; and
``ftbridge sim --realtime-priority`` for the virtual devices' threads."""

from __future__ import annotations

import io
import os
import subprocess
import threading
import time

import pytest
from sim_process import FTBRIDGE

from ftbridge.daemon.demo.sim_command import SimOptions, run_sim
from ftbridge.daemon.runtime.realtime import enter_fifo, leave_fifo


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


def test_leaving_fifo_puts_the_thread_back_under_the_normal_scheduler() -> None:
    found: dict[str, object] = {}

    def body() -> None:
        found["refused"] = enter_fifo(3)
        found["entered"] = os.sched_getscheduler(0)
        leave_fifo()
        found["left"] = os.sched_getscheduler(0)

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    if found["refused"] is not None:
        pytest.skip(f"SCHED_FIFO not allowed here: {found['refused']}")
    assert (found["entered"], found["left"]) == (os.SCHED_FIFO, os.SCHED_OTHER)


def test_priority_zero_leaves_the_normal_scheduler() -> None:
    assert _in_a_thread(0) == (None, os.SCHED_OTHER, os.SCHED_OTHER)


def test_a_refusal_is_a_line_for_the_log_that_says_what_to_do() -> None:
    refused, policy, _ = _in_a_thread(100)  # beyond SCHED_FIFO's range: the kernel refuses
    assert refused is not None
    assert "priority 100 refused (Invalid argument)" in refused
    assert "LimitRTPRIO" in refused
    assert policy == os.SCHED_OTHER


def _policy(thread: threading.Thread) -> int:
    assert thread.native_id is not None  # started
    return os.sched_getscheduler(thread.native_id)


@pytest.mark.multiprocess
def test_the_sim_puts_every_device_thread_under_fifo_or_says_why_not() -> None:
    before = set(threading.enumerate())
    out = io.StringIO()
    stop = threading.Event()
    runner = threading.Thread(
        target=run_sim, args=(SimOptions(realtime_priority=7),), kwargs={"stop": stop, "out": out}
    )
    runner.start()
    try:
        deadline = time.monotonic() + 30.0
        while "ready" not in out.getvalue():
            assert runner.is_alive(), out.getvalue()
            assert time.monotonic() < deadline, out.getvalue()
            time.sleep(0.05)
        # the cell's threads serve until stop: none ends while they are looked at
        started = [t for t in threading.enumerate() if t not in before and t is not runner]
        policies = {t.name: _policy(t) for t in started}
        runner_policy = _policy(runner)
    finally:
        stop.set()
        runner.join(timeout=30)
    assert len(started) >= 3  # Net F/T, tracker and robot emulators' threads at least
    if "realtime: SCHED_FIFO priority 7" in out.getvalue():
        assert runner_policy == os.SCHED_FIFO
        assert set(policies.values()) == {os.SCHED_FIFO}, policies
    else:  # no permission here: it says so, and the devices run as they would without
        assert "--realtime-priority 7 refused" in out.getvalue()
        assert set(policies.values()) == {os.SCHED_OTHER}, policies


def test_a_sim_priority_out_of_range_is_refused_before_anything_starts() -> None:
    done = subprocess.run(
        [FTBRIDGE, "sim", "--realtime-priority", "100", "--duration", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode != 0
    assert "--realtime-priority: expected 0 (off) to 99, got 100" in done.stderr
    assert "ready" not in done.stdout
