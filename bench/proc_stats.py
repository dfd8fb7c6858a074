"""CPU time and resident memory of a process from ``/proc`` (Linux), without psutil.

- CPU: fields 14 and 15 of ``/proc/PID/stat`` (``utime``, ``stime``, in clock ticks of
  ``SC_CLK_TCK``); the share of one core over an interval is
  ``100 * (ticks_1 - ticks_0) / CLK_TCK / (wall_1 - wall_0)``.
- Memory: ``VmRSS`` of ``/proc/PID/status`` (kB).
- Threads: the same CPU fields per thread in ``/proc/PID/task/TID/stat``, named by
  ``/proc/PID/task/TID/comm``: which thread of the daemon spends the time.
- The machine: the busy share of all cores, as the reference of how loaded the shared
  machine was during the same interval: one less the idle time of all cores (``idle`` and
  ``iowait`` of ``/proc/stat``'s first line) over the cores times the wall time. Not the
  other buckets of that line: with ``CONFIG_TICK_CPU_ACCOUNTING`` they are sampled at the
  scheduler's tick (250 Hz here), and a load that wakes on the millisecond grid, as the
  benchmarks' 1000 Hz streams do, escapes the samples -- a 1 kHz loop working 0.3 ms each
  millisecond under ``SCHED_FIFO`` showed 0.0 % of both cores there while it used 16 %
  (its own CPU time); the idle time, which the idle loop measures on entry and exit,
  gave 15.9 %.
- The host's steal: ``steal`` of that line, the time a virtual machine's cores were ready
  but the hypervisor ran something else; a part of the busy share, not beside it. Where
  the hypervisor gives the guest a steal clock (KVM, Xen) the kernel reads it from there,
  not by sampling, and adds it up at each tick, so its sum over a run is exact to a tick;
  on bare metal it stays 0. It is reported because a guest whose host steals its cores
  cannot tell the benchmark's own slowness from the host's.
"""

from __future__ import annotations

import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_ticks(stat_line: str) -> int:
    """``utime + stime`` from one ``/proc/.../stat`` line (the name may hold spaces)."""
    fields = stat_line[stat_line.rindex(")") + 2 :].split()
    # fields[0] is field 3 (state): utime and stime are fields 14 and 15
    return int(fields[11]) + int(fields[12])


def process_cpu_ticks(pid: int) -> int:
    return cpu_ticks(Path(f"/proc/{pid}/stat").read_text())


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MB (10^6 bytes)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024 / 1e6
    raise ValueError(f"/proc/{pid}/status has no VmRSS line")


def thread_cpu_ticks(pid: int) -> dict[str, int]:
    """CPU ticks per thread name (threads of one name summed)."""
    ticks: dict[str, int] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            ticks[name] = ticks.get(name, 0) + cpu_ticks((task / "stat").read_text())
        except (FileNotFoundError, ProcessLookupError):  # the thread ended meanwhile
            continue
    return ticks


def machine_busy_ticks() -> tuple[float, float]:
    """(busy, total) CPU time of all cores in ticks, whose differences between two calls
    give the machine's busy share: total is the cores times the monotonic clock, busy that
    less the cores' idle time from ``/proc/stat`` (see the module's docstring)."""
    lines = Path("/proc/stat").read_text().splitlines()
    values = [int(v) for v in lines[0].split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    cores = sum(1 for line in lines[1:] if line.startswith("cpu"))  # those the sums cover
    total = cores * time.monotonic() * CLK_TCK
    return total - idle, total


def steal_ticks(stat_line: str) -> int:
    """``steal`` from the first line of ``/proc/stat`` (all cores): its eighth value."""
    return int(stat_line.split()[8])


def machine_steal_ticks() -> int:
    """The host's steal time of all cores in ticks. Its difference between two calls, over
    the difference of :func:`machine_busy_ticks`' total, is the share of the machine the
    host took (see the module's docstring)."""
    with open("/proc/stat") as stat:
        return steal_ticks(stat.readline())


@dataclass
class CpuSampler:
    """Samples a set of processes once per ``period_s`` on a thread, between start and stop.

    Per process it keeps the CPU share of one core of each interval and the RSS at each
    sample, and the share over all of them (:attr:`mean_pct`); for the machine, the busy
    share of all its cores and the share the host took as steal.

    The kernel counts CPU time in whole ticks (``CLK_TCK``, 100 a second here), so a share
    of one second is a multiple of 1 % of a core: a process at 5 % reads 4, 5 or 6 %, and a
    median over the seconds moves by a fifth with one tick. Over the whole run the same
    tick is 0.05 % of a 20 s window: :attr:`mean_pct` is the figure to compare.
    """

    pids: dict[str, int]
    period_s: float = 1.0
    cpu_pct: dict[str, list[float]] = field(default_factory=dict)
    rss: dict[str, list[float]] = field(default_factory=dict)
    machine_pct: list[float] = field(default_factory=list)
    steal_pct: list[float] = field(default_factory=list)
    #: Per process, its share of one core from the first sample to the last (%); empty
    #: when stopped before the first period ended.
    mean_pct: dict[str, float] = field(default_factory=dict)
    #: The seconds from the first sample to the last: the window of :attr:`mean_pct`.
    window_s: float = 0.0
    threads_start: dict[str, int] = field(default_factory=dict)
    threads_end: dict[str, int] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        self.threads_start = thread_cpu_ticks(self.pids["daemon"]) if "daemon" in self.pids else {}
        self._thread = threading.Thread(target=self._run, name="cpu-sampler", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if "daemon" in self.pids:
            try:
                self.threads_end = thread_cpu_ticks(self.pids["daemon"])
            except FileNotFoundError:
                self.threads_end = {}

    def _run(self) -> None:
        last = first = {name: process_cpu_ticks(pid) for name, pid in self.pids.items()}
        last_busy, last_total = machine_busy_ticks()
        last_steal = machine_steal_ticks()
        last_wall = first_wall = time.monotonic()
        while not self._stop.wait(self.period_s):
            wall = time.monotonic()
            try:
                now = {name: process_cpu_ticks(pid) for name, pid in self.pids.items()}
                sizes = {name: rss_mb(pid) for name, pid in self.pids.items()}
            # a process ended (a zombie has no VmRSS): the measurement is over
            except (FileNotFoundError, ProcessLookupError, ValueError):
                return
            busy, total = machine_busy_ticks()
            steal = machine_steal_ticks()
            for name in self.pids:
                share = 100.0 * (now[name] - last[name]) / CLK_TCK / (wall - last_wall)
                self.cpu_pct.setdefault(name, []).append(share)
                self.rss.setdefault(name, []).append(sizes[name])
            if total > last_total:
                self.machine_pct.append(100.0 * (busy - last_busy) / (total - last_total))
                self.steal_pct.append(100.0 * (steal - last_steal) / (total - last_total))
            last, last_busy, last_total, last_steal, last_wall = now, busy, total, steal, wall
            self.window_s = wall - first_wall
            self.mean_pct = {
                name: 100.0 * (now[name] - first[name]) / CLK_TCK / self.window_s
                for name in self.pids
            }

    def thread_pct(self, seconds: float) -> dict[str, float]:
        """CPU share of one core per daemon thread over ``seconds`` between start and stop."""
        return {
            name: 100.0 * (ticks - self.threads_start.get(name, 0)) / CLK_TCK / seconds
            for name, ticks in sorted(self.threads_end.items())
            if ticks > self.threads_start.get(name, 0)
        }
