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
from typing import TYPE_CHECKING, Any, TextIO

from ftbridge import sample_core
from ftbridge.daemon.calibration import (
    Calibration,
    CalibrationError,
    CalibrationStore,
    payload_unusable,
)
from ftbridge.daemon.config import Config
from ftbridge.daemon.ros2.settings import ros2_settings
from ftbridge.daemon.runtime.calibration_watch import CalibrationWatch
from ftbridge.daemon.runtime.control_outputs import ControlSettings
from ftbridge.daemon.runtime.foxglove_output import foxglove_outputs
from ftbridge.daemon.runtime.history import SampleHistory
from ftbridge.daemon.runtime.outputs import ServiceHandler, ZenohOutputs
from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings
from ftbridge.daemon.runtime.realtime import enter_fifo
from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS, Recorder, RecorderOptions
from ftbridge.daemon.runtime.services import Services
from ftbridge.daemon.runtime.sinks import compose
from ftbridge.daemon.runtime.sync import SyncConfig
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.tools import ToolLibrary, inertial_note, with_tool
from ftbridge.daemon.wire.topics import SERVICE_TARE
from ftbridge.drivers.base import DriverBase
from ftbridge.errors import ConfigError, FtBridgeError
from ftbridge.estimator.motion import MotionSpans

if TYPE_CHECKING:
    import zenoh

    from ftbridge.daemon.ros2.publisher import Ros2Outputs


def pipeline_settings(config: Config) -> PipelineSettings:
    """The pipeline's tuning from ``[filter]``, ``[sync]``, ``[inertial]``, ``[control]``
    and ``[output]``."""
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
        batch_window_ns=round(config.output.batch_window_ms * 1e6),
        inertial=config.inertial.enabled,
        motion=MotionSpans(
            rotation_span_s=config.inertial.rotation_span_ms / 1e3,
            position_span_s=config.inertial.position_span_ms / 1e3,
        ),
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


def apply_configured_tool(
    config: Config, store: CalibrationStore, calibration: Calibration | None, log: TextIO
) -> Calibration | None:
    """The calibration with ``[tool] name``'s payload, stored as the next version when it
    was another tool's; an unknown name is reported and yields None (uncalibrated: never
    another tool's payload)."""
    name = config.tool.name
    if not name or calibration is None or calibration.tool == name:
        if name and calibration is None:
            print(f"ftbridge run: [tool] name = {name!r} needs a calibration", file=log)
        return calibration
    try:
        tool = ToolLibrary(store.path.parent).load().get(name)
        stored = store.replace(
            with_tool(calibration, tool, f"[tool] name = {name}"),
            expected_version=calibration.version,
        )
    except CalibrationError as err:
        print(f"ftbridge run: [tool] name: {err}; running uncalibrated", file=log)
        return None
    print(
        f"ftbridge run: tool {name!r} in use (calibration {stored.id}); {inertial_note(tool)}",
        file=log,
    )
    return stored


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


@contextlib.contextmanager
def _ros2_outputs(
    session: zenoh.Session, config: Config, log: TextIO
) -> Iterator[Ros2Outputs | None]:
    """The ROS 2 node of ``[ros2]`` on ``session``, or None when it is off; at the end, what
    a matched subscriber did not get is reported."""
    settings = ros2_settings(config)
    if settings is None:
        yield None
        return
    try:  # rosbags is the optional [ros2] extra: imported only when the output is on
        from ftbridge.daemon.ros2.publisher import Ros2Outputs
    except ImportError as err:
        raise ConfigError(
            f"[ros2] enabled needs rosbags (pip install ftbridge[ros2]): {err}"
        ) from err
    ros2 = Ros2Outputs(session, settings)
    print(
        f"ftbridge run: ROS 2 node {ros2.node.namespace.rstrip('/')}/{ros2.node.name} "
        f"on domain {settings.domain_id} (rmw_zenoh)",
        file=log,
        flush=True,
    )
    try:
        yield ros2
    finally:
        line = ros2.report()
        ros2.close()
        if line:
            print(f"ftbridge run: {line}", file=log, flush=True)


def _as_trigger(service: ServiceHandler) -> Callable[[], tuple[bool, str]]:
    """A zenoh service that stores a calibration as a ROS 2 Trigger: success and the stored
    calibration, or failure and why it was refused."""

    def trigger() -> tuple[bool, str]:
        try:
            reply = service(b"", "")
        except (FtBridgeError, ValueError) as err:
            return False, str(err)
        stored = reply["calibration"]
        return True, f"calibration {stored['id']} (version {stored['version']}) in use"

    return trigger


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
    print(f"ftbridge run: {sample_core.describe()}", file=log, flush=True)
    store = CalibrationStore(config.state.dir)
    calibration = apply_configured_tool(config, store, load_calibration(store, log), log)
    ft = build_ft_driver(config)
    tracker, robot = build_pose_drivers(config)
    session = open_session(config.zenoh, listen)
    try:
        outputs = ZenohOutputs(session, config.cell.name, config.output.encoding)
        try:
            with (
                _ros2_outputs(session, config, log) as ros2,
                _recording(config) as recorder,
                foxglove_outputs(config.foxglove, config.cell.name, log) as foxglove,
                # The pipeline thread reads the F/T stream itself, and the pose streams
                # too when it can wait for all of them at once (daemon/runtime/input_wait.py): no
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
                    sink=compose(outputs, ros2, foxglove),
                    recorder=recorder,
                    settings=settings,
                    on_turn=on_turn,
                    history=identify_history(config, settings),
                )
                services = Services(pipeline, store, config.services)
                services.register(outputs)
                if ros2 is not None and config.ros2.tare_service:
                    ros2.serve_trigger(SERVICE_TARE, _as_trigger(services.tare))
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
                    status = pipeline.status()
                    for warning in (status.pose_warning, status.calibration_warning):
                        if warning:
                            print(f"ftbridge run: WARNING: {warning}", file=log, flush=True)
                    if on_ready is not None:
                        on_ready(locators)
                    watch = CalibrationWatch(store, log)
                    while not stop.wait(1.0):  # a timeout, so the main thread runs signal handlers
                        # what ROS 2 subscribers miss, at the status rate when it changes
                        ros2_line = ros2.report_if_changed() if ros2 is not None else None
                        if ros2_line:
                            print(f"ftbridge run: {ros2_line}", file=log, flush=True)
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
                            unusable = payload_unusable(changed)
                            if unusable:
                                print(
                                    f"ftbridge run: WARNING: {unusable}",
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
