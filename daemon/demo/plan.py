"""The demo's options, its plan on the scenario's timeline, and the daemon configuration
and starting calibration it gives ``ftbridge run``."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import (
    CellConfig,
    Config,
    FoxgloveSection,
    NetFtSection,
    OutputConfig,
    RealtimeSection,
    RecordSection,
    RobotSection,
    Ros2Section,
    ServicesSection,
    StateConfig,
    TrackerSection,
)
from ftbridge.daemon.wire.messages import PayloadEncoding
from ftbridge.errors import ConfigError, FtBridgeError
from ftbridge.estimator.gravity import MIN_POSES_JOINT
from ftbridge.estimator.payload import PayloadParams
from ftbridge.sim_devices.scenario import ScriptedTrajectory, WaveSegment, load_scenario
from ftbridge.sim_devices.world import CellTruth, World

SCENARIO = "paper"
LOOPBACK = "127.0.0.1"
CELL = "demo"
DEFAULT_OUT_DIR = Path("demo-out")
DEFAULT_LISTEN = "tcp/127.0.0.1:0"
#: A quick run (the tests'): start the sim before the last four tilted poses; stop 11 s into
#: the rotation.
QUICK_START_AT_S = 69.0
QUICK_DURATION_S = 36.0
#: ``SCHED_FIFO`` priorities where the kernel allows them (README: Demo): the daemon's is
#: the shipped configuration's (systemd/ftbridge.toml); the virtual devices' is above it, as
#: hardware with its own processors is beyond the host's load.
DAEMON_PRIORITY = 30
DEVICES_PRIORITY = 40
#: The daemon begins with this payload (1 N at the sensor's origin, no offsets): a
#: calibration must hold one, and without a calibration the daemon serves no pose.
PLACEHOLDER_PAYLOAD = PayloadParams(weight_N=1.0, cog_m=np.zeros(3))
#: Time from the sim's start until the daemon streams (both start-ups).
STARTUP_ALLOWANCE_S = 3.0
#: The identification runs once the pose stream is this far past the last dwell's end,
#: so that its window is complete.
IDENTIFY_AFTER_S = 1.0
#: The shortest free rotation worth showing after the identification.
MIN_ROTATION_S = 5.0


class DemoError(FtBridgeError):
    """The demo cannot start or carry on; the message says which part failed and why."""


@dataclass(frozen=True)
class DemoOptions:
    """What ``ftbridge demo`` was asked to do.

    Parameters
    ----------
    headless : bool
        Plain lines only, no live redraw (CI, tests, logs).
    duration_s : float, optional
        How long the scenario runs from the sim's start; default to the program's end.
    start_at_s : float
        Where in the scenario the sim starts (a quick run starts late in the
        identification).
    listen : str
        The daemon's zenoh listen endpoint (port 0: the OS chooses).
    encoding : {"protobuf", "json"}
        ``[output] encoding`` of the daemon.
    out_dir : Path
        Where the plot, ``summary.json`` and (by default) the recording go.
    record_dir : Path, optional
        Where the daemon records (MCAP); default ``out_dir``.
    seed : int
        The sim's seed.
    egm_port : int
        The UDP port the daemon's EGM receiver binds on 127.0.0.1 (0: a free one), so
        fault tests can aim at it from outside.
    ros2_domain : int, optional
        Publish the wrenches to ROS 2 (rmw_zenoh) on this domain (``[ros2]``); off when None.
    foxglove_port : int, optional
        Serve the live streams to Foxglove on this port of 127.0.0.1 (0: a free one).
    realtime : bool
        Ask for the ``SCHED_FIFO`` priorities :data:`DEVICES_PRIORITY` (the sim) and
        :data:`DAEMON_PRIORITY` (the daemon); False runs both under the normal scheduler.
    """

    headless: bool = False
    duration_s: float | None = None
    start_at_s: float = 0.0
    listen: str = DEFAULT_LISTEN
    encoding: PayloadEncoding = "protobuf"
    out_dir: Path = DEFAULT_OUT_DIR
    record_dir: Path | None = None
    seed: int = 0
    egm_port: int = 0
    ros2_domain: int | None = None
    foxglove_port: int | None = None
    realtime: bool = True

    def __post_init__(self) -> None:
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ConfigError(f"--duration: expected seconds > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.start_at_s) and self.start_at_s >= 0):
            raise ConfigError(f"--start-at: expected seconds >= 0, got {self.start_at_s!r}")
        if self.encoding not in ("protobuf", "json"):
            raise ConfigError(f"--encoding: expected protobuf or json, got {self.encoding!r}")
        if re.fullmatch(r"tcp/[^:\s]+:\d+", self.listen) is None:
            raise ConfigError(f"--listen: expected tcp/HOST:PORT, got {self.listen!r}")
        if not 0 <= self.seed < 2**63:
            raise ConfigError(f"--seed: expected an integer >= 0, got {self.seed!r}")
        if not 0 <= self.egm_port < 2**16:
            raise ConfigError(f"--egm-port: expected a UDP port 0..65535, got {self.egm_port!r}")
        if self.ros2_domain is not None and not 0 <= self.ros2_domain <= 232:
            raise ConfigError(f"--ros2-domain: expected 0..232, got {self.ros2_domain!r}")
        if self.foxglove_port is not None and not 0 <= self.foxglove_port < 2**16:
            raise ConfigError(f"--foxglove-port: expected 0..65535, got {self.foxglove_port!r}")

    @property
    def recording_dir(self) -> Path:
        """The folder the daemon records into."""
        return self.record_dir if self.record_dir is not None else self.out_dir


@dataclass(frozen=True)
class DemoPlan:
    """When each phase happens, in seconds of the scenario's program.

    Attributes
    ----------
    world : World
        The scenario's world (its truth; its clock is not used).
    rotation_start_s : float
        End of the last dwell: the free rotation begins.
    steady_rotation_s : (float, float)
        The rotation between its ramps in and out, where the payload's inertia does not
        dominate (the summary's window).
    identify_at_s : float
        When the identification runs (the pose stream's time).
    stop_at_s : float
        When the demo stops.
    """

    world: World
    rotation_start_s: float
    steady_rotation_s: tuple[float, float]
    identify_at_s: float
    stop_at_s: float

    @property
    def truth(self) -> CellTruth:
        """The scenario's true payload and frames."""
        return self.world.truth

    @property
    def ramps_s(self) -> tuple[tuple[float, float], ...]:
        """The free rotation's ramps in and out."""
        start, end = self.steady_rotation_s
        return ((self.rotation_start_s, start), (end, end + start - self.rotation_start_s))


def plan_demo(options: DemoOptions) -> DemoPlan:
    """The phases of a run with ``options``, checked before anything starts.

    Raises
    ------
    ConfigError
        When the run would see fewer static poses than the identification needs, or
        would stop before the free rotation.
    """
    scenario = load_scenario(SCENARIO)
    world = World(scenario, seed=options.seed)
    dwells = world.dwell_windows
    end_s = world.duration_s
    trajectory = scenario.trajectory
    # the paper's program is scripted and ends in the free rotation
    assert end_s is not None
    assert isinstance(trajectory, ScriptedTrajectory)
    wave = trajectory.segments[-1]
    assert isinstance(wave, WaveSegment)
    rotation_start = dwells[-1][1]
    steady = (rotation_start + wave.ramp_s, rotation_start + wave.duration_s - wave.ramp_s)
    identify_at = rotation_start + IDENTIFY_AFTER_S
    start = options.start_at_s
    stop_at = end_s + 0.5 if options.duration_s is None else start + options.duration_s
    stop_at = min(stop_at, end_s + 0.5)
    seen = [w for w in dwells if w[0] >= start + STARTUP_ALLOWANCE_S]
    if len(seen) < MIN_POSES_JOINT:
        latest = dwells[-MIN_POSES_JOINT][0] - STARTUP_ALLOWANCE_S
        raise ConfigError(
            f"--start-at {start:g} s leaves {len(seen)} static poses before the free rotation; "
            f"the identification needs {MIN_POSES_JOINT}: start at {latest:g} s or earlier"
        )
    if stop_at < identify_at + MIN_ROTATION_S:
        shortest = identify_at + MIN_ROTATION_S - start
        raise ConfigError(
            f"--duration {options.duration_s:g} s stops before the free rotation can be shown "
            f"(the identification runs {identify_at:g} s into the scenario): "
            f"use --duration {math.ceil(shortest)} or more with --start-at {start:g}"
        )
    return DemoPlan(world, rotation_start, steady, identify_at, stop_at)


# --- the daemon's configuration ------------------------------------------------------------


def demo_config(
    *,
    netft: NetFtSection,
    tracker: TrackerSection,
    state_dir: Path,
    record_dir: Path,
    encoding: PayloadEncoding,
    egm_port: int,
    ros2_domain: int | None = None,
    foxglove_port: int | None = None,
    realtime_priority: int = DAEMON_PRIORITY,
) -> Config:
    """The daemon's configuration for the demo: the sim's devices, the services it uses.

    The daemon binds ``egm_port`` for the robot's EGM stream, from the sim on loopback; the
    tracker gives the pose. The filter is the default (the paper's settings). With
    ``ros2_domain``, the wrenches also go to ROS 2 on that domain (node ``/demo/ftbridge``).
    ``foxglove_port`` it serves Foxglove on that port of loopback. ``realtime_priority``
    is its ``[realtime] priority`` (0: the normal scheduler).
    """
    return Config(
        cell=CellConfig(CELL),
        state=StateConfig(state_dir),
        output=OutputConfig(encoding),
        netft=netft,
        tracker=tracker,
        robot=RobotSection(host=LOOPBACK, port=egm_port, controller_host=LOOPBACK),
        record=RecordSection(dir=str(record_dir)),
        services=ServicesSection(allow_calibration_set=True),
        realtime=RealtimeSection(priority=realtime_priority),
        ros2=Ros2Section() if ros2_domain is None else Ros2Section(True, ros2_domain),
        foxglove=FoxgloveSection()
        if foxglove_port is None
        else FoxgloveSection(enabled=True, port=foxglove_port),
    )


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))  # a JSON string is a TOML basic string
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML form for {value!r}")


def config_toml(config: Config) -> str:
    """``config`` as the TOML file ``ftbridge run --config`` reads (every key written but
    an optional one that is unset: TOML has no null, and left out it reads back unset).

    The ``[zenoh]`` pass-through table is not written: the demo leaves it empty.
    """
    if config.zenoh:
        raise ValueError("config_toml does not write a [zenoh] table")
    lines: list[str] = []
    for section in dataclasses.fields(config):
        if section.name == "zenoh":
            continue
        table = getattr(config, section.name)
        lines.append(f"[{section.name}]")
        lines += [
            f"{f.name} = {_toml_value(getattr(table, f.name))}"
            for f in dataclasses.fields(table)
            if getattr(table, f.name) is not None
        ]
        lines.append("")
    return "\n".join(lines)


def initial_calibration(truth: CellTruth) -> Calibration:
    """What the daemon starts with: the scenario's mounts and :data:`PLACEHOLDER_PAYLOAD`.

    The frames come from the scenario's known mounts; identifying them through the robot
    (hand-eye) is for a later version of the demo.
    """
    return Calibration(
        PLACEHOLDER_PAYLOAD,
        A_F_S=truth.A_F_S,
        A_T_S=truth.A_T_S,
        source="ftbridge demo: the scenario's mounts, placeholder payload",
    )
