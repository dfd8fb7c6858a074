"""The demo's child processes (``ftbridge sim``, ``ftbridge run``): start, wait until ready,
log, stop in order; and what the sim announces about itself."""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from ftbridge.daemon.config import NetFtSection, TrackerSection
from ftbridge.daemon.demo.plan import (
    DEVICES_PRIORITY,
    LOOPBACK,
    SCENARIO,
    DemoError,
    DemoOptions,
)
from ftbridge.daemon.lifeline import child_environment, signal_group

CHILD_READY_TIMEOUT_S = 30.0
CHILD_STOP_TIMEOUT_S = 15.0
SIGTERM_REPEAT_S = 1.0
#: The sim outlives the planned run by this much at most if the demo dies without
#: stopping it.
SIM_EXTRA_S = 30.0
#: Environment a child must not inherit: the daemon would notify the demo's service manager.
_PRIVATE_ENVIRONMENT = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")


class ChildProcess:
    """An ``ftbridge`` command as a child process, watched through one of its streams.

    The watched stream's lines are read by a thread: those up to the one ``ready``
    accepts are handed to :meth:`wait_ready`; later ones go to ``on_line``. The other
    stream goes to a file, for the error message should the child fail.

    Parameters
    ----------
    name : str
        For messages (``"ftbridge sim"``).
    arguments : list of str
        After ``python -m ftbridge``.
    watch : {"stdout", "stderr"}
    ready : callable
        Accepts the line that says the child is ready.
    log_path : Path
        Where the other stream goes.
    on_line : callable, optional
        Receives the watched stream's lines after ready.
    """

    def __init__(
        self,
        name: str,
        arguments: list[str],
        *,
        watch: str,
        ready: Callable[[str], bool],
        log_path: Path,
        on_line: Callable[[str], None] | None = None,
    ) -> None:
        self.name = name
        self.lines: list[str] = []
        self._is_ready_line = ready
        self._on_line = on_line
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._log = log_path.open("w+", encoding="utf-8")
        # the child dies with this process (ftbridge.daemon.lifeline): start it from the
        # thread that lives as long as the process, the main one
        environment = child_environment(
            {k: v for k, v in os.environ.items() if k not in _PRIVATE_ENVIRONMENT}
        )
        streams: dict[str, Any] = {"stdout": self._log, "stderr": self._log}
        streams[watch] = subprocess.PIPE
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "ftbridge", *arguments],
                stdin=subprocess.DEVNULL,
                text=True,
                env=environment,
                start_new_session=True,
                **streams,
            )
        except OSError as err:
            self._log.close()
            raise DemoError(f"cannot start {name}: {err}") from err
        watched = self.process.stdout if watch == "stdout" else self.process.stderr
        assert watched is not None
        self._reader = threading.Thread(
            target=self._read, args=(watched,), name=f"demo-{name}", daemon=True
        )
        self._reader.start()

    def _read(self, stream: IO[str]) -> None:
        ready = False
        for raw in stream:
            line = raw.rstrip("\n")
            if ready:
                if self._on_line is not None:
                    self._on_line(line)
                continue
            self._queue.put(line)
            ready = self._is_ready_line(line)
        self._queue.put(None)

    def wait_ready(
        self, stop: threading.Event, timeout_s: float = CHILD_READY_TIMEOUT_S
    ) -> list[str] | None:
        """The lines until (and with) the ready line; None when ``stop`` is set first.

        Raises
        ------
        DemoError
            When the child exits or stays silent first.
        """
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._queue.get(timeout=0.05)
            except queue.Empty:
                if stop.is_set():
                    return None
                if time.monotonic() > deadline:
                    raise DemoError(f"{self.name} did not start within {timeout_s:g} s") from None
                continue
            if line is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.process.wait(CHILD_STOP_TIMEOUT_S)
                raise DemoError(
                    f"{self.name} exited with code {self.process.returncode} before it was "
                    f"ready: {self.error_text(' | '.join(self.lines))}"
                )
            self.lines.append(line)
            if self._is_ready_line(line):
                return self.lines

    def exit_code(self) -> int | None:
        """The exit code if the child has ended, else None."""
        return self.process.poll()

    def error_text(self, fallback: str = "") -> str:
        """The end of what the child wrote to its log stream (and the watched lines)."""
        if self._log.closed:
            return fallback
        self._log.flush()
        self._log.seek(0)
        text = (self._log.read()[-1500:] + "\n" + "\n".join(self.lines[-10:])).strip()
        return text.replace("\n", " | ") or fallback or "no output"

    def close(self) -> None:
        """SIGTERM (repeated), wait, SIGKILL if it does not stop in time; idempotent.

        SIGTERM is sent again every :data:`SIGTERM_REPEAT_S`: the kernel hands a process's
        signal to any of its threads, and a Python main thread blocked in a wait without
        timeout only runs its handler once a signal reaches that thread itself. Whatever
        is left of the child's process group (anything it started) is killed after it.
        """
        deadline = time.monotonic() + CHILD_STOP_TIMEOUT_S
        while self.process.poll() is None and time.monotonic() < deadline:
            self.process.send_signal(signal.SIGTERM)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(SIGTERM_REPEAT_S)
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(CHILD_STOP_TIMEOUT_S)
        signal_group(self.process.pid, signal.SIGKILL)
        self._reader.join(CHILD_STOP_TIMEOUT_S)
        for stream in (self.process.stdout, self.process.stderr):
            if stream is not None:
                stream.close()
        self._log.close()


_ORIGIN = re.compile(r"world clock starts at monotonic ([0-9.e+-]+) s")
_POWER_UP = re.compile(r"ft_sequence 0 at monotonic ([0-9.e+-]+) s")
_NETFT = re.compile(r"netft rdt udp://([\d.]+):(\d+)\s+http://[\d.]+:(\d+)\s+tcp://[\d.]+:(\d+)")
_EMSCON = re.compile(r"emscon tcp://([\d.]+):(\d+)")
_REALTIME_REFUSED = re.compile(r"--realtime-priority \d+ refused \(([^)]*)\)")
LISTENING = re.compile(r"ftbridge run: cell .* on (tcp/[^\s,;]+)")


@dataclass(frozen=True)
class SimAddresses:
    """What ``ftbridge sim`` printed: its clock origin, where the devices listen, and when
    the Net F/T's ``ft_sequence`` was 0 (its records' sample times, for judging against the
    truth), and why its devices run under the normal scheduler if it was refused a realtime
    priority (None: not refused)."""

    origin_s: float
    netft: NetFtSection
    tracker: TrackerSection
    netft_power_up_s: float
    realtime_refused: str | None = None


def parse_sim_lines(lines: list[str]) -> SimAddresses:
    """The clock origin and device addresses from ``ftbridge sim``'s first lines.

    Raises
    ------
    DemoError
        When one of them is missing.
    """
    text = "\n".join(lines)
    origin, netft, emscon = _ORIGIN.search(text), _NETFT.search(text), _EMSCON.search(text)
    power_up = _POWER_UP.search(text)
    if origin is None or netft is None or emscon is None or power_up is None:
        raise DemoError(f"ftbridge sim did not say where its devices listen: {lines}")
    host, rdt, http, tcp = netft.groups()
    return SimAddresses(
        float(origin.group(1)),
        NetFtSection(host=host, rdt_port=int(rdt), http_port=int(http), tcp_port=int(tcp)),
        TrackerSection(host=emscon.group(1), port=int(emscon.group(2))),
        float(power_up.group(1)),
        refused.group(1) if (refused := _REALTIME_REFUSED.search(text)) else None,
    )


def free_udp_port() -> int:
    """A UDP port on loopback that nothing is bound to now (the OS's choice)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((LOOPBACK, 0))
        port: int = probe.getsockname()[1]
        return port


def sim_arguments(options: DemoOptions, run_s: float, egm_port: int) -> list[str]:
    """``ftbridge sim`` arguments: the paper scenario, OS-chosen ports but the daemon's EGM
    port, a bounded life, the devices' realtime priority (unless the options ask for none)."""
    return [
        "sim",
        "--scenario",
        SCENARIO,
        "--seed",
        str(options.seed),
        "--netft",
        "127.0.0.1:0",
        "--emscon",
        "127.0.0.1:0",
        "--egm-to",
        f"{LOOPBACK}:{egm_port}",
        "--start-at",
        repr(options.start_at_s),
        "--duration",
        f"{run_s + SIM_EXTRA_S:.1f}",
        "--realtime-priority",
        str(DEVICES_PRIORITY if options.realtime else 0),
    ]
