"""Children die with the ``ftbridge`` command that started them, however it ends.

The parent is killed with SIGKILL (no handler, no clean-up of its own), and every child it
started must be gone within :data:`EXIT_BOUND_S`; the test polls for that rather than
sleeping first.
"""

from __future__ import annotations

import contextlib
import os
import re
import selectors
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from ftbridge.daemon.demo.plan import QUICK_START_AT_S
from ftbridge.daemon.lifeline import PARENT_PID_VARIABLE, child_environment

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))
#: A child must be gone this long after its parent was killed (PDEATHSIG is immediate; the
#: rest is the child's own shutdown on a busy machine).
EXIT_BOUND_S = 20.0


def gone(pid: int) -> bool:
    """True when ``pid`` has exited (no such process, or a zombie nobody reaped yet)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return True
    return stat.rpartition(")")[2].split()[0] == "Z"


def wait_gone(pids: list[int], bound_s: float = EXIT_BOUND_S) -> list[int]:
    """Poll until every pid has exited; returns those still running at the bound."""
    deadline = time.monotonic() + bound_s
    while time.monotonic() < deadline:
        if all(gone(pid) for pid in pids):
            return []
        time.sleep(0.05)
    return [pid for pid in pids if not gone(pid)]


def kill_all(pids: list[int]) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def read_until(process: subprocess.Popen[str], pattern: str, timeout_s: float) -> list[str]:
    """Lines of ``process``'s stdout up to the first that matches ``pattern``."""
    assert process.stdout is not None
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    lines: list[str] = []
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            if not selector.select(timeout=0.2):
                continue
            line = process.stdout.readline()
            if not line:
                break
            lines.append(line.rstrip("\n"))
            if re.search(pattern, line):
                return lines
    finally:
        selector.close()
    raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s: {lines}")


def free_tcp_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def test_a_child_whose_parent_is_already_gone_stops_itself() -> None:
    # the parent named in the environment is not this child's parent: it died before the
    # child armed PR_SET_PDEATHSIG, so the child signals itself
    code = "from ftbridge.daemon.lifeline import die_with_parent; die_with_parent(); input()"
    wrong_parent = {**os.environ, PARENT_PID_VARIABLE: str(os.getpid() + 1)}
    orphan = subprocess.run(
        [sys.executable, "-c", code], env=wrong_parent, stdin=subprocess.PIPE, timeout=30
    )
    assert orphan.returncode == -signal.SIGTERM
    # with its real parent it stays (reads stdin to its end, then exits normally)
    kept = subprocess.run(
        [sys.executable, "-c", code], env=child_environment(), input=b"\n", timeout=30
    )
    assert kept.returncode == 0


def test_a_grandchild_dies_when_its_parent_is_killed() -> None:
    # a middle process starts a child the ftbridge way and prints its pid; SIGKILL of the
    # middle process must end the child, which would otherwise sleep for a minute
    middle_code = textwrap.dedent(
        """
        import subprocess, sys, time
        from ftbridge.daemon.lifeline import child_environment
        child = subprocess.Popen(
            [sys.executable, "-c",
             "from ftbridge.daemon.lifeline import die_with_parent; die_with_parent(); "
             "print('armed', flush=True); import time; time.sleep(60)"],
            env=child_environment(), stdout=subprocess.PIPE, text=True,
        )
        assert child.stdout.readline() == "armed\\n"
        print(child.pid, flush=True)
        time.sleep(60)
        """
    )
    middle = subprocess.Popen(
        [sys.executable, "-c", middle_code], stdout=subprocess.PIPE, text=True
    )
    child_pid = 0
    try:
        assert middle.stdout is not None
        child_pid = int(middle.stdout.readline())
        assert not gone(child_pid)
        middle.kill()
        middle.wait(30)
        assert wait_gone([child_pid]) == []
    finally:
        middle.kill()
        middle.wait(30)
        if middle.stdout is not None:
            middle.stdout.close()
        if child_pid:
            kill_all([child_pid])


@pytest.mark.multiprocess
@pytest.mark.timeout(120)
def test_kill_9_of_the_demo_leaves_no_process_behind(tmp_path: Path) -> None:
    demo = subprocess.Popen(
        [
            FTBRIDGE,
            "demo",
            "--headless",
            "--start-at",
            str(QUICK_START_AT_S),
            "--listen",
            f"tcp/127.0.0.1:{free_tcp_port()}",
            "--out",
            str(tmp_path / "out"),
            "--record",
            str(tmp_path / "rec"),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    children: list[int] = []
    try:
        lines = read_until(demo, r"ftbridge run \(pid \d+\)", timeout_s=90)
        children = [
            int(m.group(1))
            for line in lines
            if (m := re.search(r"ftbridge (?:sim|run) \(pid (\d+)\)", line))
        ]
        assert len(children) == 2, lines
        assert not any(gone(pid) for pid in children)
        demo.kill()
        demo.wait(30)
        assert wait_gone(children) == []
    finally:
        demo.kill()
        demo.wait(30)
        if demo.stdout is not None:
            demo.stdout.close()
        kill_all(children)
