"""Which per-sample core runs: the compiled one (``ftbridge._sample_core``) or the Python path.

The compiled core is C functions, each the twin of a Python reference that stays the
behaviour (``common/_sample_core.c``): one UDP datagram read with the kernel's drop count
and arrival stamp (``udp_socket.receive_into``, for the Net F/T driver), the real-time RDT
record's decode and scaling (``NetFtDriver._decode``), the steady-state Kalman step
(``WrenchKalmanFilter.step``),
the gravity compensation at a pose (``GravityCompensator.compensate``) and a
``WrenchSample``'s protobuf bytes (as ``Pipeline._publish`` builds the message); and the
tracker samples of a continuous probe result (``EmsconDriver._on_records``) and a tracker
pose's floats in the synchroniser (``sync._pose_floats``). Each
returns None for whatever its fast case does not cover, and the caller then runs the
reference. Two twins are whole objects whose state lives in C: the clock model of a stream
whose device time does not wrap (``StreamClockCore``, ``common/_stream_clock.c``, which
:func:`ftbridge.daemon.runtime.clock.stream_clock` builds in place of ``StreamClock``) and
the synchroniser's buffers and lookup (``PoseSyncCore``, ``common/_pose_sync.c``, which
``PoseSynchroniser`` holds with the compiled core). The pipeline's per-sample processing on
its common configuration has one more (``FtStep``, ``common/_ft_step.c``): one call per F/T
sample doing what ``Pipeline._process`` does, through the same objects and on the state
where ``_process`` keeps it. The tests run both cores on the same inputs and require equal
results (``tests/test_sample_core.py``, ``tests/test_ft_step.py``).

``make install`` compiles the extension when a C compiler and the Python headers are there;
without them the package installs and runs the Python path. ``FTBRIDGE_CORE=python`` makes
a process run the Python path although the compiled core is installed (for comparison and
the benchmarks); ``compiled`` or unset, the compiled core where it is installed; any other
value every command refuses (:func:`check_environment`). Objects choose the core when they
are built (:func:`compiled`), and :func:`using` changes the choice for the objects built
inside it (the tests).
"""

from __future__ import annotations

import contextlib
import importlib
import os
from collections.abc import Iterator
from types import ModuleType
from typing import Literal

from ftbridge.errors import ConfigError

CoreName = Literal["compiled", "python"]

#: The environment variable that chooses the Python path (``python``).
CORE_ENV = "FTBRIDGE_CORE"


def _load() -> tuple[ModuleType | None, str]:
    """The compiled module, or None and why not."""
    try:
        return importlib.import_module("ftbridge._sample_core"), ""
    except ImportError as err:
        return None, f"{type(err).__name__}: {err}"


_COMPILED, UNAVAILABLE_REASON = _load()
_asked = os.environ.get(CORE_ENV, "")
_choice: CoreName = "python" if _COMPILED is None or _asked == "python" else "compiled"


def check_environment() -> None:
    """Refuse a ``FTBRIDGE_CORE`` that names no core (a typo would run the other one).

    Raises
    ------
    ConfigError
        The variable is set to anything but ``python``, ``compiled`` or nothing.
    """
    if _asked not in ("", "python", "compiled"):
        raise ConfigError(f"{CORE_ENV}={_asked!r}: use python, compiled, or leave it unset")


def compiled() -> ModuleType | None:
    """The compiled core's module when it is the one chosen, else None (the Python path)."""
    return _COMPILED if _choice == "compiled" else None


def active() -> CoreName:
    """The core objects built now use."""
    return _choice


def describe() -> str:
    """One line for the daemon's log: which core runs, and why when not the compiled one."""
    if _COMPILED is None:
        return f"compiled core unavailable: {UNAVAILABLE_REASON}; the Python path runs"
    if _choice == "python":
        return f"compiled core installed, the Python path runs ({CORE_ENV}=python)"
    return "compiled per-sample core runs (ftbridge._sample_core)"


def available() -> bool:
    """Whether the compiled core is installed."""
    return _COMPILED is not None


@contextlib.contextmanager
def using(name: CoreName) -> Iterator[None]:
    """Build objects with the named core inside the block (tests).

    Raises
    ------
    RuntimeError
        ``"compiled"`` when it is not installed.
    """
    global _choice
    if name == "compiled" and _COMPILED is None:
        raise RuntimeError(f"the compiled core is not installed: {UNAVAILABLE_REASON}")
    before, _choice = _choice, name
    try:
        yield
    finally:
        _choice = before
