"""``ftbridge run --config ftbridge.toml``: the bridge daemon.

Start-up, in order, each step failing with a clear error before the next one touches
anything: the configuration (validated whole by :func:`~ftbridge.daemon.config.load_config`),
the calibration file (a corrupt one is refused and the daemon runs uncalibrated, saying so),
the zenoh session, the drivers, the pipeline thread. Shutdown runs the same list backwards
on SIGINT/SIGTERM.
"""

from __future__ import annotations

import contextlib
import gc
import sys
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TextIO

from ftbridge.daemon.calibration import Calibration, CalibrationError, CalibrationStore
from ftbridge.daemon.calibration_watch import CalibrationWatch
from ftbridge.daemon.config import Config
from ftbridge.daemon.control_outputs import ControlSettings
from ftbridge.daemon.history import SampleHistory
from ftbridge.daemon.outputs import ZenohOutputs
from ftbridge.daemon.pipeline import Pipeline, PipelineSettings
from ftbridge.daemon.realtime import enter_fifo
from ftbridge.daemon.recorder import DAEMON_CHANNELS, Recorder, RecorderOptions
from ftbridge.daemon.services import Services
from ftbridge.daemon.sync import SyncConfig
from ftbridge.daemon.zenoh_session import listen_locators, open_session
from ftbridge.drivers.base import DriverBase
from ftbridge.drivers.canopen_ft import CanOpenFtConfig, CanOpenFtDriver
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.drivers.netft_can import CanBusConfig, NetFtCanConfig, NetFtCanDriver


def _can_kwargs(config: Config) -> dict[str, Any]:
    c = config.can
    return {"host": c.host, "port": c.port} if c.host else {}


def build_ft_driver(config: Config) -> DriverBase[Any, Any]:
    """The F/T driver of ``[sensor] transport`` (not started)."""
    transport = config.sensor.transport
    if transport == "netft":
        n = config.netft
        return NetFtDriver(
            NetFtConfig(
                n.host,
                rdt_port=n.rdt_port,
                http_port=n.http_port,
                tcp_port=n.tcp_port,
                mode=n.mode,
                calibration_source=n.calibration_source,
                receive_buffer_bytes=n.receive_buffer_bytes,
                ft_sequence_stride=n.ft_sequence_stride,
            )
        )
    c = config.can
    if transport == "netft_can":
        bus = CanBusConfig(c.interface, c.channel, _can_kwargs(config))
        return NetFtCanDriver(
            NetFtCanConfig(
                base_id=c.base_id,
                counts_per_force=c.counts_per_force,
                counts_per_torque=c.counts_per_torque,
                bus=bus,
                poll_rate_hz=c.poll_rate_hz,
            )
        )
    # The driver opens the bus itself, echoing its own frames as SYNC-bounded assembly needs,
    # and reopens it after a bus failure.
    return CanOpenFtDriver(
        CanOpenFtConfig(
            node_id=c.node_id,
            interface=c.interface,
            channel=c.channel,
            bus_kwargs=_can_kwargs(config),
            sync_period_s=c.sync_period_s,
        )
    )


def build_pose_drivers(
    config: Config,
) -> tuple[EmsconDriver | None, EgmDriver | None]:
    """The tracker and robot drivers that ``[tracker]`` and ``[robot]`` enable."""
    t, r = config.tracker, config.robot
    tracker = (
        EmsconDriver(EmsconConfig(t.host, port=t.port, time_separation_ms=t.time_separation_ms))
        if t.enabled
        else None
    )
    robot = (
        EgmDriver(
            EgmConfig(
                host=r.host,
                port=r.port,
                controller_host=r.controller_host,
                measured_force_layout=r.measured_force_layout,
                receive_buffer_bytes=r.receive_buffer_bytes,
            )
        )
        if r.enabled
        else None
    )
    return tracker, robot


def pipeline_settings(config: Config) -> PipelineSettings:
    """The pipeline's tuning from ``[filter]`` and ``[sync]``."""
    s = config.sync
    return PipelineSettings(
        kalman=config.filter.kalman_params(),
        steady_state=config.filter.steady_state,
        sync=SyncConfig(
            tracker_max_gap_s=s.tracker_max_gap_ms / 1e3,
            robot_max_gap_s=s.robot_max_gap_ms / 1e3,
            max_extrapolation_s=s.max_extrapolation_ms / 1e3,
        ),
        pose_latency_ns=int(s.pose_latency_ms * 1e6),
        max_pose_wait_ns=int(s.max_pose_wait_ms * 1e6),
        control=ControlSettings.from_section(config.control),
    )


def load_calibration(store: CalibrationStore, log: TextIO) -> Calibration | None:
    """The stored calibration; a missing or corrupt file is reported and yields None."""
    try:
        calibration = store.load()
    except CalibrationError as err:
        print(f"ftbridge run: calibration refused, running uncalibrated: {err}", file=log)
        return None
    if calibration is None:
        print(f"ftbridge run: no calibration at {store.path} yet: running uncalibrated", file=log)
    return calibration


@contextlib.contextmanager
def _recording(config: Config) -> Iterator[Recorder | None]:
    """The MCAP recorder of ``[record]``, started, or None when recording is off."""
    r = config.record
    if not r.dir:
        yield None
        return
    options = RecorderOptions(
        Path(r.dir),
        prefix=config.cell.name,
        max_file_bytes=int(r.rotate_mb * 1e6),
        max_file_duration_s=r.rotate_s,
    )
    with Recorder(options, DAEMON_CHANNELS, metadata={"cell": config.cell.name}) as recorder:
        yield recorder


def identify_history(config: Config, settings: PipelineSettings) -> SampleHistory | None:
    """The input history ``srv/identify`` works on; None when the service is off."""
    services = config.services
    if not services.allow_identify:
        return None
    return SampleHistory(services.identify_history_s, settings.kalman.rate_hz)


def _pulled_with(driver: DriverBase[Any, Any] | None, ft: DriverBase[Any, Any]) -> bool:
    """Whether the pipeline thread reads ``driver`` beside the F/T stream (both pollable)."""
    return driver is not None and driver.pollable and ft.pollable


@contextlib.contextmanager
def _started(driver: DriverBase[Any, Any] | None, *, receive_thread: bool = True) -> Iterator[None]:
    if driver is None:
        yield
        return
    driver.start(receive_thread=receive_thread)
    try:
        yield
    finally:
        driver.close()


def run_daemon(
    config: Config,
    stop: threading.Event,
    *,
    listen: str | None = None,
    on_ready: Callable[[list[str]], object] | None = None,
    on_turn: Callable[[], object] | None = None,
    log: TextIO | None = None,
) -> None:
    """Run the daemon until ``stop`` is set.

    Parameters
    ----------
    config : Config
    stop : threading.Event
    listen : str, optional
        Zenoh listen endpoint (default ``tcp/127.0.0.1:7447`` unless ``[zenoh]`` says).
    on_ready : callable, optional
        Called with the zenoh locators once everything runs (sd_notify READY, the demo).
    on_turn : callable, optional
        Called every turn of the pipeline loop (the systemd watchdog).
    log : TextIO, optional
        Where one-line events go (stderr by default).
    """
    log = sys.stderr if log is None else log
    # Before any thread starts, so that every thread of the daemon inherits it.
    refused = enter_fifo(config.realtime.priority)
    if refused is not None:
        print(f"ftbridge run: {refused}", file=log, flush=True)
    store = CalibrationStore(config.state.dir)
    calibration = load_calibration(store, log)
    ft = build_ft_driver(config)
    tracker, robot = build_pose_drivers(config)
    session = open_session(config.zenoh, listen)
    try:
        outputs = ZenohOutputs(session, config.cell.name, config.output.encoding)
        try:
            with (
                _recording(config) as recorder,
                # The pipeline thread reads the F/T stream itself, and the pose streams
                # too when it can wait for all of them at once (daemon/input_wait.py): no
                # hand-off between threads per sample.
                _started(robot, receive_thread=not _pulled_with(robot, ft)),
                _started(tracker, receive_thread=not _pulled_with(tracker, ft)),
                _started(ft, receive_thread=False),
            ):
                settings = pipeline_settings(config)
                pipeline = Pipeline(
                    ft=ft,
                    tracker=tracker,
                    robot=robot,
                    calibration=calibration,
                    sink=outputs,
                    recorder=recorder,
                    settings=settings,
                    on_turn=on_turn,
                    history=identify_history(config, settings),
                )
                Services(pipeline, store, config.services).register(outputs)
                # Everything allocated so far (modules, drivers, sessions) lives as long as
                # the daemon: keep it out of the collector's scans, so a full collection
                # walks only what the running pipeline allocates (README: Performance).
                gc.freeze()
                worker = threading.Thread(target=pipeline.run, args=(stop,), name="pipeline")
                worker.start()
                try:
                    locators = listen_locators(session) or [listen or "configured endpoints"]
                    print(
                        f"ftbridge run: cell {config.cell.name!r} on {', '.join(locators)}; "
                        f"calibration {calibration.id if calibration else 'none'}",
                        file=log,
                        flush=True,
                    )
                    if on_ready is not None:
                        on_ready(locators)
                    watch = CalibrationWatch(store, log)
                    while not stop.wait(1.0):  # a timeout, so the main thread runs signal handlers
                        in_use = pipeline.calibration
                        changed = watch.poll(in_use.id if in_use is not None else None)
                        if changed is not None:
                            pipeline.set_calibration(changed)
                            print(
                                f"ftbridge run: calibration {changed.id} (version "
                                f"{changed.version}) from {store.path} in use",
                                file=log,
                                flush=True,
                            )
                finally:
                    stop.set()
                    worker.join()
        finally:
            outputs.close()
    finally:
        session.close()  # type: ignore[no-untyped-call]
