"""``ftbridge sim``: run the virtual cell as a process until its duration ends or a signal."""

from __future__ import annotations

import gc
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import TextIO

from ftbridge.daemon.runtime.realtime import enter_fifo, leave_fifo
from ftbridge.errors import ConfigError
from ftbridge.sim_devices.cell import Address, CellAddresses, VirtualCell
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.faults import (
    FAULT_STREAMS,
    DatagramFaults,
    FaultRates,
    parse_fault_spec,
)
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.send_log import write_truth_log
from ftbridge.sim_devices.world import World


def parse_address(text: str, option: str) -> Address:
    """``HOST:PORT`` -> ``(host, port)``; ConfigError naming the option otherwise."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"{option}: expected HOST:PORT with a port 0..65535, got {text!r}")
    return host, int(port)


def parse_can(text: str) -> Address:
    """``socketcand:HOST:PORT`` -> the socketcand server's address."""
    kind, sep, rest = text.partition(":")
    if kind != "socketcand" or not sep:
        raise ConfigError(f"--can: expected socketcand:HOST:PORT, got {text!r}")
    return parse_address(rest, "--can")


@dataclass(frozen=True)
class SimOptions:
    """What ``ftbridge sim`` was asked to run."""

    scenario: str = "paper"
    seed: int = 0
    duration_s: float | None = None
    #: Start this many seconds into the scenario's timeline.
    start_at_s: float = 0.0
    #: Effects to switch on, with the parameters the scenario file gives them.
    effects: tuple[str, ...] = ()
    #: Datagram fault specs (:func:`~ftbridge.sim_devices.faults.parse_fault_spec`).
    faults: tuple[str, ...] = ()
    addresses: CellAddresses = field(default_factory=CellAddresses)
    #: Write the Net F/T send time of every RDT record here (``.npz``) when the sim stops.
    send_log: Path | None = None
    #: Write the true load at every RDT record here (``.npz``) when the sim stops.
    truth_log: Path | None = None
    #: The robot follows EGM position guidance from a seeded start instead of the scenario's
    #: program (:func:`~ftbridge.daemon.calibrate.command.commanded_scenario`): the cell
    #: ``ftbridge calibrate --sim`` drives.
    commanded: bool = False
    #: ``SCHED_FIFO`` priority of the devices' threads (0: the normal scheduler).
    realtime_priority: int = 0


def _parse_faults(options: SimOptions) -> dict[str, FaultRates]:
    faults: dict[str, FaultRates] = {}
    for spec in options.faults:
        try:
            stream, rates = parse_fault_spec(spec)
        except ValueError as err:
            raise ConfigError(f"--fault: {err}") from err
        if stream in faults:
            raise ConfigError(f"--fault: {stream} is given twice; give all its faults in one")
        if stream == "egm" and options.addresses.egm_to is None:
            raise ConfigError("--fault egm:...: the robot sends nothing without --egm-to")
        faults[stream] = rates
    return faults


def _inject_faults(
    cell: VirtualCell, faults: dict[str, FaultRates], seed: int
) -> dict[str, DatagramFaults]:
    """Fault injectors on the cell's UDP emulators, each seeded from ``seed`` and its name."""
    injectors: dict[str, DatagramFaults] = {}
    for stream, rates in faults.items():
        stream_seed = seed * len(FAULT_STREAMS) + FAULT_STREAMS.index(stream)
        injector = DatagramFaults(rates, seed=stream_seed)
        emulator = cell.netft if stream == "netft" else cell.egm
        assert emulator is not None
        emulator.inject_faults(injector)
        injectors[stream] = injector
    return injectors


def run_sim(
    options: SimOptions, *, stop: threading.Event | None = None, out: TextIO | None = None
) -> None:
    """Start the cell, print where each emulator listens, run until stopped.

    SIGINT and SIGTERM stop it cleanly (when called from the main thread); so do
    ``stop`` and the end of ``options.duration_s``.
    """
    out = sys.stdout if out is None else out
    stop = stop or threading.Event()
    scenario = load_scenario(options.scenario)
    try:
        for name in options.effects:
            scenario = scenario.with_effect(name)
    except ValueError as err:
        raise ConfigError(f"--effect: {err}") from err
    if options.commanded:
        if options.addresses.egm_to is None:
            raise ConfigError("--commanded: the robot follows EGM, so it needs --egm-to")
        scenario = commanded_scenario(scenario, options.seed)
    faults = _parse_faults(options)
    if not 0.0 <= options.start_at_s < 1e6:
        raise ConfigError(f"--start-at: expected seconds >= 0, got {options.start_at_s!r}")
    for flag, path in (("--send-log", options.send_log), ("--truth-log", options.truth_log)):
        if path is not None and not path.parent.is_dir():
            raise ConfigError(f"{flag}: the folder {str(path.parent)!r} does not exist")
    if not 0 <= options.realtime_priority <= 99:
        raise ConfigError(
            f"--realtime-priority: expected 0 (off) to 99, got {options.realtime_priority}"
        )
    # Before the cell starts its threads, so that every device's sender inherits it.
    refused = enter_fifo(options.realtime_priority, "--realtime-priority")
    world = World(scenario, seed=options.seed, start_s=time.monotonic() - options.start_at_s)
    if threading.current_thread() is threading.main_thread():

        def on_signal(signum: int, frame: FrameType | None) -> None:
            stop.set()

        signal.signal(signal.SIGINT, on_signal)
        signal.signal(signal.SIGTERM, on_signal)
    with VirtualCell(world, options.addresses) as cell:
        injectors = _inject_faults(cell, faults, options.seed)
        print(
            f"ftbridge sim: scenario {options.scenario!r}, seed {options.seed}, "
            f"world clock starts at monotonic {world.start_s!r} s"
            + (f", effects {', '.join(options.effects)}" if options.effects else ""),
            file=out,
        )
        for line in cell.describe():
            print(f"  {line}", file=out)
        if refused is not None:
            print(f"  {refused}", file=out)
        elif options.realtime_priority:
            print(f"  realtime: SCHED_FIFO priority {options.realtime_priority}", file=out)
        logging = options.send_log is not None or options.truth_log is not None
        send_log = cell.netft.log_sends() if logging else None
        # As in the daemon: what start-up allocated stays out of the collector's scans. A
        # full collection walked it for 28-48 ms every 10 s or so, with the interpreter
        # lock held, and the emulators' senders fell behind (README: Performance).
        gc.freeze()
        print("ready", file=out, flush=True)
        deadline = None if options.duration_s is None else time.monotonic() + options.duration_s
        while not stop.is_set():
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                break
            stop.wait(1.0 if remaining is None else min(remaining, 1.0))
        if options.realtime_priority and refused is None:
            # what is left (the statistics, the logs) must not pre-empt a daemon still
            # reading the devices
            leave_fifo()
        for line in cell.stats_lines():
            print(f"  stats {line}", file=out)
        for stream, injector in injectors.items():
            counts = " ".join(f"{k}={v}" for k, v in vars(injector.counts()).items())
            print(f"  stats faults-{stream} {counts}", file=out)
        if send_log is not None and options.truth_log is not None:
            netft = cell.netft
            records = write_truth_log(
                send_log, world, netft.config, netft.power_up_s, options.truth_log
            )
            print(f"  truth log: {records} records -> {options.truth_log}", file=out)
    if send_log is not None and options.send_log is not None:
        records = send_log.write(options.send_log)
        print(f"  send log: {records} records -> {options.send_log}", file=out)
    print("ftbridge sim: stopped", file=out, flush=True)
