"""One stress run: the virtual cell, the daemon and a subscriber, with a stress beside them,
and every compensated sample judged against the cell's truth (:mod:`ftbridge.sim_devices.judge`).

Used by ``tests/test_stress.py`` (short runs in ``make test``) and ``bench/stress.py``
(``make stress``: full-length runs and the share of samples published unflagged, flagged,
held and dropped per stress).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from sim_process import SimLauncher, daemon_config

from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.daemon.wire.messages import WrenchSample, decode_json
from ftbridge.sim_devices.judge import Verdict, judge
from ftbridge.sim_devices.stress import HoldSchedule, TcpHoldRelay, UdpHoldRelay, cpu_hogs

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))
#: The paper scenario's free rotation (15 deg/s spin with swings): the gravity direction in
#: the sensor turns all the time, so a pose timed wrong shows at once.
FREE_ROTATION_S = 96.0
CELL = "stress"

#: A subscriber that takes 50 ms over every sample (a stalled consumer).
_SLOW_SUBSCRIBER = """
import sys, time, zenoh
config = zenoh.Config()
config.insert_json5("scouting/multicast/enabled", "false")
config.insert_json5("listen/endpoints", "[]")
config.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
with zenoh.open(config) as session:
    session.declare_subscriber("ftbridge/*/wrench/**", lambda s: time.sleep(0.05))
    time.sleep(float(sys.argv[2]))
"""


@dataclass(frozen=True)
class Stress:
    """What runs beside the daemon.

    Attributes
    ----------
    name : str
    hogs : int
        CPU-bound processes beside the daemon (the machine has 2 cores).
    fifo : bool
        The daemon's threads on ``SCHED_FIFO`` (``[realtime] priority``).
    tracker_hold, ft_hold : HoldSchedule or None
        The tracker's TCP stream, the Net F/T's RDT datagrams held and released in bursts.
    starve_sim : HoldSchedule or None
        The sim process stopped (SIGSTOP) on this schedule: its emulators fall behind and
        catch up in a burst, their device clocks running on.
    slow_subscriber : bool
        A second subscriber of every wrench topic that takes 50 ms per sample.

    The daemon publishes JSON (``[output] encoding``), which the judge's subscriber decodes.
    """

    name: str
    hogs: int = 0
    fifo: bool = False
    tracker_hold: HoldSchedule | None = None
    ft_hold: HoldSchedule | None = None
    starve_sim: HoldSchedule | None = None
    slow_subscriber: bool = False


STRESSES = {
    s.name: s
    for s in (
        Stress("quiet"),
        Stress("cpu-hogs", hogs=3),
        Stress("cpu-hogs-fifo", hogs=3, fifo=True),
        Stress("tracker-held", tracker_hold=HoldSchedule(hold_s=0.8, period_s=3.0)),
        Stress("ft-bursts", ft_hold=HoldSchedule(hold_s=0.15, period_s=1.0)),
        Stress("sim-starved", starve_sim=HoldSchedule(hold_s=0.3, period_s=2.0)),
        Stress("slow-subscriber", slow_subscriber=True),
    )
}


@contextlib.contextmanager
def _daemon(config: Path) -> Iterator[str]:
    process = subprocess.Popen(
        [FTBRIDGE, "run", "--config", str(config), "--listen", "tcp/127.0.0.1:0"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    drain: threading.Thread | None = None
    try:
        assert process.stderr is not None
        log: list[str] = []
        for line in process.stderr:
            log.append(line.strip())
            match = re.search(r"on (tcp/127\.0\.0\.1:\d+)", line)
            if match:
                endpoint = match.group(1)
                break
        else:
            raise AssertionError(f"ftbridge run did not start: {log}")
        drain = threading.Thread(target=process.stderr.read, daemon=True)  # keep it drained
        drain.start()
        yield endpoint
    finally:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        if process.stderr is not None:
            if drain is not None:
                drain.join(timeout=5.0)
            process.stderr.close()


@contextlib.contextmanager
def _starving(pid: int, schedule: HoldSchedule | None) -> Iterator[None]:
    if schedule is None:
        yield
        return
    stop = threading.Event()

    def run() -> None:
        started = time.monotonic()
        stopped = False
        while not stop.wait(0.01):
            holding = schedule.holding(time.monotonic() - started)
            if holding != stopped:
                os.kill(pid, signal.SIGSTOP if holding else signal.SIGCONT)
                stopped = holding
        os.kill(pid, signal.SIGCONT)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def collect(endpoint: str, seconds: float) -> list[WrenchSample]:
    """Every compensated sample the cell publishes for ``seconds``, decoded."""
    received: list[bytes] = []
    session = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
    try:
        session.declare_subscriber(
            f"ftbridge/{CELL}/wrench/compensated",
            lambda s: received.append(s.payload.to_bytes()),
        )
        time.sleep(seconds)
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return [decode_json(WrenchSample, data) for data in list(received)]


def run_stress(stress: Stress, tmp: Path, seconds: float, seed: int = 4) -> Verdict:
    """Run the cell, the daemon and ``stress`` for ``seconds`` and judge what was published."""
    launcher = SimLauncher()
    relays: list[TcpHoldRelay | UdpHoldRelay] = []
    try:
        sim = launcher.start("--start-at", str(FREE_ROTATION_S), seed=seed)
        power_up_s = sim.value(r"ft_sequence 0 at monotonic ([0-9.e+-]+) s")
        host, emscon = sim.address(r"emscon tcp://([\d.]+):(\d+)")
        _, rdt = sim.address(r"netft rdt udp://([\d.]+):(\d+)")
        tracker_port, rdt_port = emscon, rdt
        if stress.tracker_hold is not None:
            relays.append(TcpHoldRelay((host, emscon), stress.tracker_hold))
            tracker_port = relays[-1].port
        if stress.ft_hold is not None:
            relays.append(UdpHoldRelay((host, rdt), stress.ft_hold))
            rdt_port = relays[-1].port
        config = daemon_config(
            tmp,
            sim,
            cell=CELL,
            tracker_port=tracker_port,
            rdt_port=rdt_port,
            extra=f"[realtime]\npriority = {10 if stress.fifo else 0}",
        )
        with (
            cpu_hogs(stress.hogs, seconds + 30.0),
            _daemon(config) as endpoint,
            _starving(sim.process.pid, stress.starve_sim),
            _slow_subscriber(endpoint, stress.slow_subscriber, seconds + 10.0),
        ):
            samples = collect(endpoint, seconds)
        return judge(sim.world, power_up_s, samples)
    finally:
        for relay in relays:
            relay.close()
        launcher.close()


@contextlib.contextmanager
def _slow_subscriber(endpoint: str, wanted: bool, seconds: float) -> Iterator[None]:
    if not wanted:
        yield
        return
    process = subprocess.Popen([sys.executable, "-c", _SLOW_SUBSCRIBER, endpoint, str(seconds)])
    try:
        yield
    finally:
        process.kill()
        process.wait()
