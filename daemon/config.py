"""Typed, validated configuration from TOML, checked whole before any I/O happens.

Each section of the file is a frozen dataclass, its type hints the schema that
:mod:`ftbridge.schema` validates the TOML table against (pydantic), its ``__post_init__``
the section's own rules. Every problem (unknown key, wrong type, value out of range) is
collected and reported together in one :class:`~ftbridge.errors.ConfigError` whose lines
each name the key, e.g. ``filter.rate_hz: expected a number, got 'fast'``.

Precedence, as in python-can: explicit arguments > environment > file > defaults; the CLI
applies its own overrides on top of :func:`load_config`'s result with
:func:`dataclasses.replace`.
"""

from __future__ import annotations

import math
import tomllib
import typing
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from ftbridge.daemon.ros2.graph import check_name, check_namespace
from ftbridge.drivers.udp_socket import DEFAULT_RECEIVE_BUFFER_BYTES
from ftbridge.errors import ConfigError
from ftbridge.estimator.calibration_plan import PlanLimits
from ftbridge.estimator.kalman import (
    PAPER_DENSITY,
    PAPER_MEASUREMENT_DENSITY,
    PAPER_MEASUREMENT_VARIANCE,
    PAPER_VARIANCE,
    ContinuousKalmanParams,
    FilterParams,
    KalmanParams,
    NoisePair,
    ProcessNoise,
)
from ftbridge.estimator.motion import MotionSpans
from ftbridge.estimator.rest import RestSettings
from ftbridge.schema import FiniteTable, PathText, Problem, SchemaError, Table, join, validate


@dataclass(frozen=True)
class CellConfig(Table):
    """``[cell]``: which cell this daemon serves."""

    name: str = "cell1"

    def __post_init__(self) -> None:
        if not self.name or any(c in self.name for c in "/*$?# "):
            raise ValueError(
                "name must be a non-empty zenoh key chunk without '/', '*', '$', '?', '#' or spaces"
            )


def _squares(value: Any) -> Any:
    """An old ``*_noise`` value (standard deviations) as the variances it meant."""
    return tuple(v * v for v in value) if isinstance(value, tuple) else value * value


@dataclass(frozen=True)
class FilterConfig(FiniteTable):
    """``[filter]``: the Kalman filter of the six F/T channels (paper section 2).

    ``model = "per_sample"`` reads the variances per sample at ``rate_hz`` (the paper's
    Eq. 9), ``"continuous"`` the spectral densities of the continuous-time model (the same
    filter at any rate; :mod:`ftbridge.estimator.kalman`). A key left out is the paper's
    value in that model; a key of the other model is an error. ``torque_*`` keys give the
    torque channels their own pair (the force channels keep ``process_*``).
    """

    rate_hz: float = 1000.0
    model: Literal["per_sample", "continuous"] = "per_sample"
    #: ``(value, rate)`` variances per sample; default the paper's (1e-4, 5e-4).
    process_variance: tuple[float, float] | None = None
    torque_process_variance: tuple[float, float] | None = None
    #: ``R`` per sample; default the paper's 0.1.
    measurement_variance: float | None = None
    #: ``(value, rate)`` densities; default the paper's at 1000 Hz, (0.1, 0.5).
    process_density: tuple[float, float] | None = None
    torque_process_density: tuple[float, float] | None = None
    #: ``r``; default the paper's at 1000 Hz, 1e-4.
    measurement_density: float | None = None
    steady_state: bool = True

    #: Keys of earlier versions, still read with a warning: old key -> (new key, value map).
    #: They held standard deviations (``Q = diag(s1^2, s2^2)``, ``R = sm^2``); read as the
    #: variances they meant, they give the filter they always gave.
    RENAMED: ClassVar[dict[str, tuple[str, Callable[[Any], Any]]]] = {
        "process_noise": ("process_variance", _squares),
        "measurement_noise": ("measurement_variance", _squares),
    }

    def __post_init__(self) -> None:
        per_sample = ("process_variance", "torque_process_variance", "measurement_variance")
        continuous = ("process_density", "torque_process_density", "measurement_density")
        other = continuous if self.model == "per_sample" else per_sample
        wrong = [key for key in other if getattr(self, key) is not None]
        if wrong:
            raise ValueError(f"{', '.join(wrong)}: not read with model = {self.model!r}")
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {self.rate_hz!r}")
        for key in per_sample + continuous:
            value = getattr(self, key)
            if isinstance(value, tuple):
                # the value's variance may be 0 (white-noise-acceleration model), the rate's not
                ok = math.isfinite(sum(value)) and value[0] >= 0 and value[1] > 0
                if not ok:
                    raise ValueError(f"{key} must be [value >= 0, rate > 0], got {list(value)}")
            elif value is not None and not (math.isfinite(value) and value > 0):
                raise ValueError(f"{key} must be positive, got {value!r}")

    def kalman_params(self) -> FilterParams:
        """The estimator's parameter object for these settings."""

        def channels(
            pair: tuple[float, float] | None, torque: tuple[float, float] | None, paper: NoisePair
        ) -> ProcessNoise:
            force = paper if pair is None else pair
            return force if torque is None else (force,) * 3 + (torque,) * 3

        if self.model == "continuous":
            return ContinuousKalmanParams(
                self.rate_hz,
                channels(self.process_density, self.torque_process_density, PAPER_DENSITY),
                PAPER_MEASUREMENT_DENSITY
                if self.measurement_density is None
                else self.measurement_density,
            )
        return KalmanParams(
            self.rate_hz,
            channels(self.process_variance, self.torque_process_variance, PAPER_VARIANCE),
            PAPER_MEASUREMENT_VARIANCE
            if self.measurement_variance is None
            else self.measurement_variance,
        )


@dataclass(frozen=True)
class StateConfig(Table):
    """``[state]``: where the calibration file and recordings live."""

    dir: Annotated[Path, PathText()] = Path("/var/lib/ftbridge")


@dataclass(frozen=True)
class OutputConfig(FiniteTable):
    """``[output]``: payload encoding of the zenoh outputs, and how the samples of a fast
    stream are gathered (:meth:`ftbridge.daemon.runtime.pipeline.Pipeline.turn`)."""

    encoding: Literal["protobuf", "json"] = "protobuf"
    #: When the F/T datagrams arrive less than this apart (7000 Hz: 0.14 ms), the pipeline
    #: sleeps this long after each turn and takes what arrived meanwhile together: fewer
    #: wake-ups of the daemon and of zenoh's transmission, for up to this much more
    #: latency. Slower streams (1000 Hz) are not held. 0: every datagram as it arrives.
    batch_window_ms: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 <= self.batch_window_ms <= 10.0:
            raise ValueError(f"batch_window_ms must be 0 to 10, got {self.batch_window_ms}")


@dataclass(frozen=True)
class SensorConfig(Table):
    """``[sensor]``: which transport reads the F/T sensor."""

    transport: Literal["netft", "netft_can", "canopen"] = "netft"


@dataclass(frozen=True)
class NetFtSection(FiniteTable):
    """``[netft]``: the Net F/T box over Ethernet (RDT over UDP, calibration over HTTP/TCP)."""

    host: str = "127.0.0.1"
    rdt_port: int = 49152
    http_port: int = 80
    tcp_port: int = 49151
    mode: Literal["realtime", "buffered"] = "realtime"
    calibration_source: Literal["http", "tcp"] = "http"
    #: SO_RCVBUF of the RDT socket: the burst the kernel holds while the daemon is late.
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES
    #: ``ft_sequence`` step per RDT record (internal rate / RDT rate). Unset, it comes from
    #: ``/netftapi2.xml``; READCALINFO carries no rates, so ``"tcp"`` needs it.
    ft_sequence_stride: int | None = None

    def __post_init__(self) -> None:
        stride = self.ft_sequence_stride
        if stride is not None and stride < 1:
            raise ValueError(f"ft_sequence_stride must be >= 1, got {stride}")
        if stride is None and self.calibration_source == "tcp":
            raise ValueError(
                "calibration_source = 'tcp' needs ft_sequence_stride (internal rate / RDT "
                "rate, e.g. 7 for 1000 Hz on a 7000 Hz box): READCALINFO carries no rates"
            )


@dataclass(frozen=True)
class CanSection(FiniteTable):
    """``[can]``: the CAN bus of the Net F/T CAN and CANopen transports (python-can).

    ``interface`` is any python-can interface name; ``host``/``port`` are passed to it when
    set (the socketcand interface needs them).
    """

    interface: str = "socketcan"
    channel: str = "can0"
    host: str = ""
    port: int = 0
    base_id: int = 0x100
    counts_per_force: float = 1_000_000.0
    counts_per_torque: float = 1_000_000.0
    poll_rate_hz: float = 500.0
    node_id: int = 1
    sync_period_s: float = 0.002

    def __post_init__(self) -> None:
        if self.interface == "udp_multicast":
            raise ValueError("interface 'udp_multicast' leaves loopback; it is not supported")


@dataclass(frozen=True)
class TrackerSection(FiniteTable):
    """``[tracker]``: the Leica tracker over emScon."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 700
    time_separation_ms: int = 4


@dataclass(frozen=True)
class RobotSection(FiniteTable):
    """``[robot]``: the ABB controller's EGM stream (the daemon binds ``host:port``)."""

    enabled: bool = True
    host: str = "127.0.0.1"
    port: int = 6510
    controller_host: str = "127.0.0.1"
    measured_force_layout: Literal["legacy", "fc_active"] = "fc_active"
    #: SO_RCVBUF of the EGM socket: the burst the kernel holds while the daemon is late.
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES


@dataclass(frozen=True)
class SyncSection(FiniteTable):
    """``[sync]``: pose synchronisation (milliseconds)."""

    pose_latency_ms: float = 0.0
    max_extrapolation_ms: float = 20.0
    max_pose_wait_ms: float = 50.0
    tracker_max_gap_ms: float = 20.0
    robot_max_gap_ms: float = 20.0


@dataclass(frozen=True)
class InertialSection(FiniteTable):
    """``[inertial]``: online removal of the payload's inertial wrench
    (:mod:`ftbridge.estimator.inertial`), when the calibration has the payload's inertia."""

    enabled: bool = True
    #: Spans of the causal quadratic fits of the orientation and the position (ms): the
    #: accelerations lag by half of each; longer is less noisy, shorter follows faster
    #: motion (estimator/motion.py).
    rotation_span_ms: float = 140.0
    position_span_ms: float = 450.0

    def __post_init__(self) -> None:
        MotionSpans(  # raises ValueError for spans too short for their fits
            rotation_span_s=self.rotation_span_ms / 1e3, position_span_s=self.position_span_ms / 1e3
        )


@dataclass(frozen=True)
class ControlSection(FiniteTable):
    """``[control]``: the tool point of ``wrench/tcp*`` and the per-sample uncertainty."""

    #: The tool centre point in the sensor frame, m.
    tcp_position_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: The TCP axes' orientation in the sensor frame, unit quaternion scalar first.
    tcp_quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    #: The axes ``wrench/tcp*`` are expressed in.
    tcp_axes: Literal["tool", "sensor", "tracker", "base"] = "tool"
    #: Put the calibration's one-sigma bound on every compensated sample.
    uncertainty_per_sample: bool = False
    #: The bound goes out at rest only (estimator/rest.py): pose and F/T stream quiet for
    #: ``rest_span_s`` (unset: the filter's settling time within 0.1 %), the pose within
    #: the angle and distance, the compensated wrench's residual within force and torque.
    rest_span_s: float | None = None
    rest_rotation_deg: float = RestSettings.rotation_deg
    rest_translation_m: float = RestSettings.translation_m
    rest_force_N: float = RestSettings.force_N
    rest_torque_Nm: float = RestSettings.torque_Nm

    def rest(self) -> RestSettings:
        """The at-rest test's settings (ValueError for a threshold not positive)."""
        return RestSettings(
            self.rest_span_s,
            self.rest_rotation_deg,
            self.rest_translation_m,
            self.rest_force_N,
            self.rest_torque_Nm,
        )

    def __post_init__(self) -> None:
        self.rest()
        values = (*self.tcp_position_m, *self.tcp_quat_wxyz)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("tcp_position_m and tcp_quat_wxyz must be finite")
        if abs(math.hypot(*self.tcp_quat_wxyz) - 1.0) > 1e-3:
            raise ValueError(f"tcp_quat_wxyz must be a unit quaternion, got {self.tcp_quat_wxyz}")


@dataclass(frozen=True)
class RealtimeSection(FiniteTable):
    """``[realtime]``: how the daemon's threads are scheduled
    (:mod:`ftbridge.daemon.runtime.realtime`)."""

    #: ``SCHED_FIFO`` priority of every thread of the daemon, 1 to 99; 0 keeps the normal
    #: scheduler. The systemd units allow up to 50 (``LimitRTPRIO=50``).
    priority: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= 99:
            raise ValueError(f"priority must be 0 (off) to 99, got {self.priority}")


@dataclass(frozen=True)
class RecordSection(FiniteTable):
    """``[record]``: MCAP recording of every input and output; off while ``dir`` is empty."""

    dir: str = ""
    rotate_mb: float = 512.0
    rotate_s: float = 3600.0


@dataclass(frozen=True)
class FoxgloveSection(FiniteTable):
    """``[foxglove]``: the live streams over the Foxglove WebSocket protocol; off by default.

    Loopback unless ``host`` says otherwise: the server has no authentication.
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    #: TCP port of the WebSocket server (0: the OS chooses; the daemon logs the one bound).
    port: int = 8765

    def __post_init__(self) -> None:
        if not 0 <= self.port < 2**16:
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if not self.host:
            raise ValueError("host must be an address to bind, e.g. 127.0.0.1")


@dataclass(frozen=True)
class ServicesSection(FiniteTable):
    """``[services]``: which zenoh services may run, and what ``identify`` keeps."""

    allow_tare: bool = False
    allow_calibration_set: bool = False
    allow_identify: bool = False
    #: ``srv/tool``: switch to a named payload of the tool library, or store one.
    allow_tool: bool = False
    #: Seconds of raw input kept for ``srv/identify`` (kept only when it is allowed).
    identify_history_s: float = 120.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.identify_history_s) and self.identify_history_s > 0.0):
            raise ValueError(
                f"identify_history_s must be a positive number of seconds, "
                f"got {self.identify_history_s!r}"
            )


@dataclass(frozen=True)
class Ros2Section(FiniteTable):
    """``[ros2]``: the wrenches as ROS 2 WrenchStamped through rmw_zenoh (docs/ros2.md)."""

    enabled: bool = False
    #: ``ROS_DOMAIN_ID`` of the ROS 2 hosts.
    domain_id: int = 0
    node: str = "ftbridge"
    #: The node's namespace; empty: ``/<cell name>``.
    namespace: str = ""
    #: ``header.frame_id`` of wrenches in the sensor frame.
    frame_id: str = "ft_sensor"
    #: Publish samples flagged as possibly wrong too (WrenchStamped cannot carry flags).
    publish_flagged: bool = False
    #: Serve ``<namespace>/tare`` (std_srvs/srv/Trigger): srv/tare for ROS 2 clients, still
    #: refused unless ``[services] allow_tare``; access control must name its key too.
    tare_service: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"domain_id must be 0 to 232, got {self.domain_id}")
        check_name("node", self.node)
        if self.namespace:
            check_namespace(self.namespace)
        if not self.frame_id:
            raise ValueError("frame_id must not be empty")


@dataclass(frozen=True)
class ToolSection(Table):
    """``[tool]``: the named payload of the tool library (``tools.json``) to start with.

    Empty: the payload the calibration file holds, named or not. A name the library does
    not hold leaves the daemon uncalibrated, saying so (never another tool's payload).
    """

    name: str = ""

    def __post_init__(self) -> None:
        if self.name and (not self.name.isprintable() or "/" in self.name):
            raise ValueError(f"name must be printable, without '/', got {self.name!r}")


@dataclass(frozen=True)
class CalibrateSection(FiniteTable):
    """``[calibrate]``: calibration runs through the robot (``ftbridge calibrate``).

    Limits of the planned poses (``max_*``, ``workspace_*``, base frame, m), motion limits
    of the executor, settling and dwell times, abort thresholds, and the noise the predicted
    standard errors assume. Nothing moves unless ``allow_motion`` is true.
    """

    allow_motion: bool = False
    # The planner's limits; their defaults are the planner's own.
    max_tilt_deg: float = PlanLimits.max_tilt_deg
    max_tool_rotation_deg: float = PlanLimits.max_tool_rotation_deg
    max_translation_m: float = PlanLimits.max_translation_m
    workspace_min_m: tuple[float, float, float] = PlanLimits.workspace_min_m
    workspace_max_m: tuple[float, float, float] = PlanLimits.workspace_max_m
    tilted_poses: int = PlanLimits.tilted_poses
    flip: bool = PlanLimits.flip
    #: Swing the wrist about each sensor axis at the zero point for the payload's inertia
    #: (modes payload and all), within the angular speed and acceleration limits.
    excitation: bool = True
    speed_m_s: float = 0.1
    accel_m_s2: float = 0.3
    angular_speed_deg_s: float = 30.0
    angular_accel_deg_s2: float = 60.0
    settle_window_s: float = 0.5
    settle_timeout_s: float = 10.0
    dwell_s: float = 2.0
    stream_timeout_s: float = 0.5
    contact_force_N: float = 25.0
    force_noise_N: float = 0.3
    torque_noise_Nm: float = 0.03
    ft_rate_hz: float = 1000.0
    tracker_rate_hz: float = 250.0
    robot_position_std_mm: float = 0.05
    robot_rotation_std_deg: float = 0.005
    seed: int = 0
    #: ``calibrate tmac-sensor``: the housing's reference geometry (ftbridge.estimator.housing;
    #: the Omega160's catalogue diameter and height, unverified against ATI's drawing).
    housing_diameter_mm: float = 156.5
    housing_height_mm: float = 55.9
    housing_nest_height_mm: float = 19.05
    housing_face_point_radius_mm: float = 60.0

    def __post_init__(self) -> None:
        positive = (
            "speed_m_s",
            "accel_m_s2",
            "angular_speed_deg_s",
            "angular_accel_deg_s2",
            "settle_window_s",
            "settle_timeout_s",
            "dwell_s",
            "stream_timeout_s",
            "contact_force_N",
            "force_noise_N",
            "torque_noise_Nm",
            "ft_rate_hz",
            "tracker_rate_hz",
            "housing_diameter_mm",
            "housing_height_mm",
            "housing_nest_height_mm",
            "housing_face_point_radius_mm",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        for name in ("robot_position_std_mm", "robot_rotation_std_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {value!r}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed!r}")
        self.limits()  # its own checks name the key

    def limits(self) -> PlanLimits:
        """The planner's limits of these settings."""
        return PlanLimits(
            max_tilt_deg=self.max_tilt_deg,
            max_tool_rotation_deg=self.max_tool_rotation_deg,
            max_translation_m=self.max_translation_m,
            workspace_min_m=self.workspace_min_m,
            workspace_max_m=self.workspace_max_m,
            tilted_poses=self.tilted_poses,
            flip=self.flip,
        )


@dataclass(frozen=True)
class Config(Table):
    """The whole configuration file."""

    cell: CellConfig = field(default_factory=CellConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    state: StateConfig = field(default_factory=StateConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    netft: NetFtSection = field(default_factory=NetFtSection)
    can: CanSection = field(default_factory=CanSection)
    tracker: TrackerSection = field(default_factory=TrackerSection)
    robot: RobotSection = field(default_factory=RobotSection)
    sync: SyncSection = field(default_factory=SyncSection)
    inertial: InertialSection = field(default_factory=InertialSection)
    control: ControlSection = field(default_factory=ControlSection)
    realtime: RealtimeSection = field(default_factory=RealtimeSection)
    record: RecordSection = field(default_factory=RecordSection)
    services: ServicesSection = field(default_factory=ServicesSection)
    tool: ToolSection = field(default_factory=ToolSection)
    foxglove: FoxgloveSection = field(default_factory=FoxgloveSection)
    calibrate: CalibrateSection = field(default_factory=CalibrateSection)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    #: ``[zenoh]`` is passed through to zenoh's own configuration unchanged.
    zenoh: dict[str, Any] = field(default_factory=dict)


def _read_renamed(table: dict[str, Any], source: str) -> tuple[dict[str, Any], list[Problem]]:
    """``table`` with each key of a section's ``RENAMED`` table read as its new key.

    The old key's value is checked against the new key's type, converted, and announced
    with a :class:`FutureWarning` naming ``source``, both keys and the value it was read as;
    both keys at once are a problem.
    """
    table = dict(table)
    problems: list[Problem] = []
    for name, hint in typing.get_type_hints(Config).items():
        renamed: dict[str, tuple[str, Callable[[Any], Any]]] = getattr(hint, "RENAMED", {})
        section = table.get(name)
        if not renamed or not isinstance(section, dict):
            continue
        section = table[name] = dict(section)
        hints = typing.get_type_hints(hint)
        for key, (new_key, convert) in renamed.items():
            if key not in section:
                continue
            value = section.pop(key)
            full, new_full = f"{name}.{key}", f"{name}.{new_key}"
            if new_key in section:
                problems.append(Problem(full, f"replaced by {new_full}; remove {key}"))
                continue
            try:
                read = section[new_key] = convert(validate(hints[new_key], value))
            except SchemaError as err:
                problems += [Problem(join(full, p.key), p.reason) for p in err.problems]
                continue
            shown = ", ".join(f"{v:.12g}" for v in (read if isinstance(read, tuple) else (read,)))
            warnings.warn(
                f"{source}: {full} is deprecated: it held standard deviations and is read as "
                f"{new_full} = {f'[{shown}]' if isinstance(read, tuple) else shown}, the same "
                "filter; write that instead, or remove the key for the paper's value (README, "
                "Configuration)",
                FutureWarning,
                stacklevel=3,
            )
    return table, problems


def config_from_dict(table: dict[str, Any], source: str = "<table>") -> Config:
    """The configuration of a parsed TOML document, validated whole.

    Raises
    ------
    ConfigError
        With every problem found, each on its own line naming its key.
    """
    table, problems = _read_renamed(table, source)
    try:
        config = validate(Config, table)
    except SchemaError as err:
        problems += err.problems
    if problems:
        lines = (f"{p.key or 'config'}: {p.reason}" for p in problems)
        raise ConfigError(f"{source}: invalid configuration:\n  " + "\n  ".join(lines))
    return config


def parse_config(text: str, source: str = "<string>") -> Config:
    """Parse and validate configuration text (TOML).

    A deprecated key is read as its replacement with a :class:`FutureWarning` naming
    ``source``, the key and the value it was read as.

    Raises
    ------
    ConfigError
        With every problem found, each naming its key, or the TOML syntax error's position.
    """
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: not valid TOML: {err}") from err
    return config_from_dict(table, source)


def load_config(path: Path) -> Config:
    """Read and validate a configuration file; nothing else is opened before this returns."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read configuration file {path}: {err.strerror}") from err
    return parse_config(text, str(path))
