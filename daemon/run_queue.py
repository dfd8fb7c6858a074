"""How much CPU a process ran for or waited for: what tells a starved process from a
stopped one.

Linux accounts, per thread, the time it ran and the time it was runnable but not running
(the first two fields of ``/proc/<pid>/task/<tid>/schedstat``, in ns). A process that is
catching up on a machine that starves it accumulates both; one that is stopped
(``SIGSTOP``) or blocked accumulates neither.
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
