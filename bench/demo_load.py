"""What ``ftbridge demo`` leaves of the machine with a subscriber of all three wrench topics.

Issue 20's goal: the demo, with a control application subscribed to ``wrench/raw``,
``wrench/filtered`` and ``wrench/compensated``, leaves at least half of the second core of
a 2-core machine idle -- its processes together use at most 1.5 cores.

The demo runs as the user runs it (``ftbridge demo --headless``: the sim, the daemon and the
demo's own subscriber and story, each its own process), on a listen endpoint chosen here;
this process is the control application: one zenoh session connected to the daemon and a
subscriber of the three wrench topics whose callback decodes each sample's protobuf, as a
controller would. Once a second it reads from ``/proc`` the CPU time of every process of
the demo's tree and of this one (``tree``: the demo's load, whatever else the machine
runs) and the whole machine's busy share of all its cores (``machine``: only meaningful on a
quiet machine). The first ``--warmup`` seconds (imports, start-up) are left out; the
identification's solve and the free rotation both count.

Usage::

    python bench/demo_load.py [--start-at 69] [--duration 90] [--json out.json]

Prints the means (the goal's statistic: the share of the machine the run as a whole left
idle), medians, 90th percentiles and maxima, and the samples each topic received.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from proc_stats import CLK_TCK, machine_busy_ticks, machine_steal_ticks

from ftbridge.daemon.lifeline import child_environment
from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.daemon.wire.messages import MessageDecodeError, WrenchSample, decode_protobuf
from ftbridge.daemon.wire.topics import (
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))
TOPICS = (TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_COMPENSATED)
#: The goal: the demo's processes use at most this share of one core (1.5 of 2 cores).
GOAL_TREE_PCT = 150.0


def free_port() -> int:
    """A TCP port on loopback that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def descendants(root: int) -> list[int]:
    """``root`` and every process below it (from each process's parent in ``/proc``)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    found, todo = [], [root]
    while todo:
        pid = todo.pop()
        found.append(pid)
        todo.extend(children.get(pid, []))
    return found


def tree_ticks(pids: list[int], own: int) -> int:
    """CPU ticks of the processes still there, each with its reaped children's (cutime and
    cstime: a process that ended between two looks is then counted in its parent); of
    ``own`` (this process, which reaps the demo) its own time only."""
    total = 0
    for pid in pids:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):  # it ended
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            # fields 14-17 of proc(5): utime stime cutime cstime (here from field 3 on)
            ticks = [int(v) for v in fields[11:15]]
            total += sum(ticks[:2]) if pid == own else sum(ticks)
    return total


def role(pid: int, own: int) -> str:
    """Which part of the demo a process is: its ``ftbridge`` sub-command, or this one."""
    if pid == own:
        return "subscriber (this process)"
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "ended"
    names = [a.decode(errors="replace") for a in argv]
    for command in ("sim", "run", "demo"):
        if command in names:
            return f"ftbridge {command}"
    return Path(names[0]).name if names and names[0] else "?"


def own_ticks(pids: list[int]) -> dict[int, int]:
    """utime + stime of each process still there."""
    ticks = {}
    for pid in pids:
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            ticks[pid] = int(fields[11]) + int(fields[12])
    return ticks


class Subscriber:
    """The control application: every sample of the three wrench topics, decoded."""

    def __init__(self, endpoint: str) -> None:
        self.counts = dict.fromkeys(TOPICS, 0)
        self.undecodable = 0
        self._lock = threading.Lock()
        self._session = open_session(
            {"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}}
        )
        self._subscribers = [
            self._session.declare_subscriber(f"ftbridge/*/{topic}", self._callback(topic))
            for topic in TOPICS
        ]

    def _callback(self, topic: str) -> Any:
        def on_sample(sample: Any) -> None:
            try:
                decode_protobuf(WrenchSample, sample.payload.to_bytes())
            except MessageDecodeError:  # counted: the measurement goes on
                with self._lock:
                    self.undecodable += 1
                return
            with self._lock:
                self.counts[topic] += 1

        return on_sample

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()  # type: ignore[no-untyped-call]
        self._session.close()  # type: ignore[no-untyped-call]


def _summary(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=float)
    return {
        "mean": float(np.mean(a)),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(np.max(a)),
    }


class DemoRunError(RuntimeError):
    """The demo failed or ended before anything was sampled."""


def run(start_at_s: float, duration_s: float, warmup_s: float) -> dict[str, Any]:
    """Run the demo once with the subscriber; the CPU shares of its tree and the machine.

    Raises
    ------
    DemoRunError
        The demo failed, or ended before the first sample after the warm-up.
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="demo-load-") as out:
        demo = subprocess.Popen(
            [
                *(FTBRIDGE, "demo", "--headless", "--listen", endpoint),
                *("--start-at", f"{start_at_s:g}", "--duration", f"{duration_s:g}", "--out", out),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=child_environment(),
            start_new_session=True,
        )
        assert demo.stdout is not None
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(demo.stdout), daemon=True)  # type: ignore[arg-type]
        reader.start()
        subscriber: Subscriber | None = None
        tree_pct: list[float] = []
        machine_pct: list[float] = []
        steal_pct: list[float] = []
        cores = os.cpu_count() or 1
        me = os.getpid()
        first: tuple[float, dict[int, int]] | None = None  # per process, after the warm-up
        final: tuple[float, dict[int, int]] = (0.0, {})
        roles: dict[int, str] = {}
        try:
            t0 = time.monotonic()
            last = tree_ticks([*descendants(demo.pid), me], me)
            last_busy, last_total = machine_busy_ticks()
            last_steal = machine_steal_ticks()
            last_wall = t0
            while demo.poll() is None:
                time.sleep(1.0)
                if subscriber is None and any("phase 1" in line for line in lines):
                    subscriber = Subscriber(endpoint)  # the daemon listens by then
                wall = time.monotonic()
                now = tree_ticks([*descendants(demo.pid), me], me)
                busy, total = machine_busy_ticks()
                steal = machine_steal_ticks()
                if wall - t0 > warmup_s and subscriber is not None:
                    pids = [*descendants(demo.pid), me]
                    for pid in pids:
                        roles.setdefault(pid, role(pid, me))
                    if first is None:
                        first = (wall, own_ticks(pids))
                    # a process that ends keeps its last look's ticks
                    final = (wall, {**final[1], **own_ticks(pids)})
                    # a process new in this interval counts from its start, one that
                    # ended in it in its parent's cutime
                    tree_pct.append(100.0 * (now - last) / CLK_TCK / (wall - last_wall))
                    if total > last_total:
                        machine_pct.append(
                            100.0 * cores * (busy - last_busy) / (total - last_total)
                        )
                        steal_pct.append(100.0 * (steal - last_steal) / (total - last_total))
                last, last_busy, last_total, last_steal, last_wall = now, busy, total, steal, wall
        finally:
            if demo.poll() is None:
                os.killpg(demo.pid, signal.SIGINT)
                demo.wait(timeout=30)
            reader.join(timeout=5)
            if subscriber is not None:
                subscriber.close()
    if demo.returncode != 0 or not tree_pct:
        raise DemoRunError(f"the demo ended with {demo.returncode}:\n" + "".join(lines[-30:]))
    counts = {} if subscriber is None else subscriber.counts
    # each part's share of a core between the first and the last look after the warm-up
    # (one that ended before the last: its time until then, over the whole span)
    by_role: dict[str, float] = {}
    if first is not None and final[0] > first[0]:
        for pid, ticks in final[1].items():
            used = (ticks - first[1].get(pid, 0)) / CLK_TCK / (final[0] - first[0])
            name = roles.get(pid, "?")
            by_role[name] = by_role.get(name, 0.0) + 100.0 * used
    return {
        "start_at_s": start_at_s,
        "duration_s": duration_s,
        "warmup_s": warmup_s,
        "cores": cores,
        "tree_pct_of_a_core": _summary(tree_pct),
        "pct_of_a_core_by_process": {k: round(v, 1) for k, v in sorted(by_role.items())},
        "machine_busy_pct_of_a_core": _summary(machine_pct),
        "machine_steal_pct_all_cores": _summary(steal_pct),
        "goal_tree_pct": GOAL_TREE_PCT,
        "goal_met": bool(np.mean(tree_pct) <= GOAL_TREE_PCT),
        "received": counts,
        "undecodable": 0 if subscriber is None else subscriber.undecodable,
        "seconds_sampled": len(tree_pct),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--start-at", type=float, default=69.0, help="scenario seconds")
    parser.add_argument("--duration", type=float, default=90.0, help="scenario seconds")
    parser.add_argument("--warmup", type=float, default=8.0, help="seconds left out")
    parser.add_argument("--json", type=Path, help="write the result here")
    args = parser.parse_args()
    try:
        result = run(args.start_at, args.duration, args.warmup)
    except DemoRunError as err:
        raise SystemExit(str(err)) from None
    text = json.dumps(result, indent=2)
    print(text)
    if args.json is not None:
        args.json.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
