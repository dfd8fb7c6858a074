"""Child processes that die with the ``ftbridge`` command that started them.

A command that starts others (``ftbridge demo`` its sim and daemon, ``ftbridge calibrate
--sim`` its virtual cell, ``ftbridge bench`` its runner) starts them with
:func:`child_environment`: the environment names the parent's pid in
:data:`PARENT_PID_VARIABLE`. The child calls :func:`die_with_parent` first thing; on Linux
that asks the kernel for SIGTERM when the parent goes, however it goes (``kill -9``
included), with ``prctl(PR_SET_PDEATHSIG)``. The child's own SIGTERM handling then stops
it as a Ctrl-C would, so the daemon still finishes its recording.

Two properties of ``PR_SET_PDEATHSIG`` shape the use:

- the signal comes when the *thread* that forked the child ends, not the process: the
  parent starts its children from its main thread, which lives as long as it does;
- the parent may die between the fork and the ``prctl``: the child then checks that its
  parent is still the pid it was given, and stops itself if not.

On normal exit the parent still stops each child itself, in order, and signals the child's
process group (each child leads its own session, so Ctrl-C reaches the parent alone), so
whatever the child started goes too.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import signal
import sys
from collections.abc import Mapping

#: The environment variable that carries the parent's pid to the child.
PARENT_PID_VARIABLE = "FTBRIDGE_PARENT_PID"
#: ``<linux/prctl.h>``: PR_SET_PDEATHSIG (Python's standard library has no prctl).
PR_SET_PDEATHSIG = 1


def child_environment(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for a child that must die with this process.

    Parameters
    ----------
    base : mapping, optional
        The environment to start from (default: this process's).

    Returns
    -------
    dict
        ``base`` with :data:`PARENT_PID_VARIABLE` set to this process's pid.
    """
    environment = dict(os.environ if base is None else base)
    environment[PARENT_PID_VARIABLE] = str(os.getpid())
    return environment


def _set_parent_death_signal(signum: int) -> bool:
    """``prctl(PR_SET_PDEATHSIG, signum)``; False where there is no such call."""
    if not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, signum, 0, 0, 0) != 0:
        errno = ctypes.get_errno()
        raise OSError(errno, f"prctl(PR_SET_PDEATHSIG): {os.strerror(errno)}")
    return True


def die_with_parent(signum: int = signal.SIGTERM) -> bool:
    """Have ``signum`` sent to this process when the parent named in the environment ends.

    Does nothing when :data:`PARENT_PID_VARIABLE` is not set (a command started by a
    person or a service manager). The variable is removed from this process's environment,
    so its own children do not take the grandparent's pid for their parent's.

    Returns
    -------
    bool
        True when the kernel will send the signal (Linux); False without a parent to die
        with or on a system without ``PR_SET_PDEATHSIG``.
    """
    value = os.environ.pop(PARENT_PID_VARIABLE, "")
    if not value.isdigit():
        return False
    armed = _set_parent_death_signal(signum)
    # the parent died before the prctl (this process was handed to a reaper): the kernel
    # will not signal now, so do it here
    if os.getppid() != int(value):
        os.kill(os.getpid(), signum)
    return armed


def signal_group(pid: int, signum: int) -> None:
    """Send ``signum`` to the process group led by ``pid`` (a child started with its own
    session); nothing if the group is gone."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signum)
