"""How much CPU a process ran for or waited for: what tells a starved process from a
stopped one.

Linux accounts, per thread, the time it ran and the time it was runnable but not running
(the first two fields of ``/proc/<pid>/task/<tid>/schedstat``, in ns). A process that is
catching up on a machine that starves it accumulates both, and has a thread in state ``R``
(running or runnable); one that is stopped (``SIGSTOP``) or blocked does neither.
"""

from __future__ import annotations

import os
from pathlib import Path

_NS_PER_S = 1e9


def cpu_demand_s(pid: int) -> float | None:
    """Seconds the live threads of process ``pid`` have run plus waited for a CPU, summed.

    Returns
    -------
    float or None
        None where ``/proc`` does not say (another system, or the process is gone).
    """
    tasks = Path(f"/proc/{pid}/task")
    try:
        names = os.listdir(tasks)
    except OSError:
        return None
    total_ns = 0
    for name in names:
        try:
            fields = (tasks / name / "schedstat").read_text().split()
        except OSError:  # the thread ended since the listing
            continue
        if len(fields) >= 2 and fields[0].isdigit() and fields[1].isdigit():
            total_ns += int(fields[0]) + int(fields[1])
    return total_ns / _NS_PER_S


def has_runnable_thread(pid: int) -> bool:
    """True when a thread of process ``pid`` is running or waiting for a CPU now (state
    ``R`` in ``/proc/<pid>/task/<tid>/stat``).

    This sees a wait still in progress, which :func:`cpu_demand_s` does not: Linux adds a
    wait to a thread's account only once the thread gets the CPU.
    """
    tasks = Path(f"/proc/{pid}/task")
    try:
        names = os.listdir(tasks)
    except OSError:
        return False
    for name in names:
        try:
            stat = (tasks / name / "stat").read_text()
        except OSError:
            continue
        # "pid (comm) state ...": comm may hold spaces and parentheses, the state follows
        # the last ")"
        if stat.rpartition(")")[2].split()[:1] == ["R"]:
            return True
    return False
