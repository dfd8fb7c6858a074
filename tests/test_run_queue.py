"""A process's demand for a CPU (run plus waited, runnable now) while it works, not while
stopped."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ftbridge.daemon.runtime.run_queue import cpu_demand_s, has_runnable_thread


def test_a_working_process_demands_cpu_and_a_stopped_one_none() -> None:
    worker = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        first = cpu_demand_s(worker.pid)
        assert first is not None
        deadline = time.monotonic() + 30.0
        while (now := cpu_demand_s(worker.pid)) is not None and now < first + 0.05:
            assert time.monotonic() < deadline, "no CPU demand from a busy loop in 30 s"
            time.sleep(0.01)
        os.kill(worker.pid, signal.SIGSTOP)
        time.sleep(0.05)  # let the stop take effect
        stopped = cpu_demand_s(worker.pid)
        time.sleep(0.2)
        assert cpu_demand_s(worker.pid) == stopped
    finally:
        worker.kill()
        worker.wait(30)
    assert cpu_demand_s(worker.pid) is None  # gone


def test_a_busy_loop_is_runnable_and_a_stopped_process_is_not() -> None:
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        deadline = time.monotonic() + 30.0
        while not has_runnable_thread(busy.pid):
            assert time.monotonic() < deadline, "a busy loop never seen runnable in 30 s"
            time.sleep(0.01)
        os.kill(busy.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 30.0
        while has_runnable_thread(busy.pid):  # the stop takes effect at its next schedule
            assert time.monotonic() < deadline, "a stopped process still runnable after 30 s"
            time.sleep(0.01)
        assert Path(f"/proc/{busy.pid}/stat").read_text().rpartition(")")[2].split()[0] == "T"
    finally:
        busy.kill()
        busy.wait(30)
    assert not has_runnable_thread(busy.pid)  # gone
