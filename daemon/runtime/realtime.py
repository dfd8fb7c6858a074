"""Realtime scheduling of the daemon (``[realtime] priority``) and of the virtual devices
(``ftbridge sim --realtime-priority``).

Under ``SCHED_FIFO`` the daemon's threads run as soon as input wakes them, ahead of every
thread of the normal scheduler, instead of waiting for a turn on a busy machine. The policy
is set on the thread that starts the daemon before it starts any other, so every thread
inherits it: the pipeline thread, and zenoh's, which take each sample on to the network
(README, Performance, has the measurements). The daemon's threads sleep in ``poll`` and
``epoll`` between samples and never spin; the kernel's realtime throttling
(``/proc/sys/kernel/sched_rt_runtime_us``, 95 % by default) bounds them all the same.

The virtual devices stand for hardware that has processors of its own: under the normal
scheduler a busy host starves their senders, and the tracker emulator then loses records
as a real tracker would (the daemon flags the gaps). ``ftbridge demo`` asks for a priority
above the daemon's for them, so that the host's load reaches the daemon, not the devices.
"""

from __future__ import annotations

import os


def enter_fifo(priority: int, setting: str = "[realtime] priority") -> str | None:
    """Put the calling thread under ``SCHED_FIFO`` at ``priority`` (0: leave it as it is);
    threads it starts afterwards inherit the policy.

    Parameters
    ----------
    priority : int
        ``SCHED_FIFO`` priority, 1 to 99; 0 asks for nothing.
    setting : str
        What the user set, for the refusal's line.

    Returns
    -------
    str or None
        None when done (or nothing asked); otherwise why the kernel refused, as a line for
        the log: the daemon then runs under the normal scheduler.
    """
    if priority == 0:
        return None
    try:
        # pid 0 is the calling thread (a Linux task), not the whole process
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as err:
        return (
            f"{setting} {priority} refused ({err.strerror}): running under the normal "
            "scheduler; allow it with RLIMIT_RTPRIO (ulimit -r in a shell, LimitRTPRIO in a "
            "systemd unit: ftbridge's units set it) or ask for 0"
        )
    return None


def leave_fifo() -> None:
    """Put the calling thread back under the normal scheduler (threads it started keep
    their policy)."""
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
