"""Scenario files: the virtual cell's true parameters, typed and validated before use.

A scenario is a TOML file (``sim_devices/scenarios/<name>.toml`` in the package, or any
path) read into the frozen dataclasses below; :func:`load_scenario` takes a packaged name
(``"paper"``) or a path. The dataclasses' type hints are the file's schema
(:mod:`ftbridge.schema`: unknown keys are errors, ``kind`` and ``type`` choose a class);
every field is converted and checked on construction (``__post_init__``), in code as from
a file. Every bad value of a file is reported in one
:class:`~ftbridge.sim_devices.fields.ScenarioError` (a ``ConfigError``, hence a
``ValueError``) naming its key, e.g.
``sensor.noise: expected a list of 6 numbers, got [0.3, 0.3]``.

Sections (units in the key names; defaults in the dataclasses):

``[world]``
    local gravity, the rate of the world's internal tables, how much history it keeps.
``[robot]``
    ``base_in_tracker`` (``A_LT_B``, the installation tilt included), noise of the reported
    pose and the scale of the pose-dependent robot model error.
``[mounts]``
    ``flange_to_sensor`` (``A_F_S``) and one of ``tmac_to_sensor`` (``A_T_S``) or
    ``flange_to_tmac`` (``A_F_T``).
``[payload]``
    weight, centre of gravity (sensor frame), inertia about the centre of gravity.
``[sensor]``, ``[sensor.temperature]``
    zero offsets, white noise, counts resolution, calibrated ranges, temperature profile.
``[tracker]``
    pose noise (``10 um + 5 um/m``-style), orientation noise, beam breaks, LED losses.
``[trajectory]``, ``[[trajectory.segments]]``
    ``kind = "scripted"``: a start pose and segments (``type = "waypoints"``: dwell and
    move; ``type = "wave"``: continuous sinusoidal motion); ``kind = "commanded"``: a start
    pose and the speed/acceleration limits with which the robot follows ``command_pose``.
``[effects.<name>]``
    switchable effects, each with ``enabled = false`` by default: ``time_offset``,
    ``bias_drift``, ``sensor_gain``, ``gravity_tilt`` (tracker levelling error), ``creep``,
    ``signal_filter``, ``cable``, ``dropouts``, ``contact``. Their names and parameters
    follow the effect library of docs/dataset.md where it has them.

Poses are written as in :mod:`ftbridge.sim_devices.fields`. ``trajectory.frame`` says what
the trajectory's poses are: ``"flange_in_base"`` (``A_B_F``, as a robot program gives them)
or ``"sensor_in_tracker"`` (``A_LT_S``, levelled in the tracker frame; the world turns them
into flange poses through the true ``A_LT_B`` and ``A_F_S``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import invert
from ftbridge.schema import Choice, SchemaError, Table, Unchecked, validate
from ftbridge.sim_devices.fields import (
    Interval,
    ScenarioError,
    as_array,
    as_bool,
    as_choice,
    as_finite_array,
    as_float,
    as_intervals,
    as_optional_float,
    as_pose,
    as_text,
)

FloatArray = NDArray[np.float64]

# Fields the schema passes through to ``__post_init__``, which converts and checks them (an
# array of a shape, a pose, intervals) for a scenario built in code as for one read from TOML.
Array = Annotated[FloatArray, Unchecked()]
Poses = Annotated[tuple[FloatArray, ...], Unchecked()]
Intervals = Annotated[tuple[Interval, ...], Unchecked()]

#: Standard gravity (m/s^2), the default local gravity.
STANDARD_GRAVITY = 9.80665


def _set(obj: object, name: str, value: object) -> None:
    object.__setattr__(obj, name, value)


def _no_limit() -> FloatArray:
    return np.full(6, math.inf)


# --------------------------------------------------------------------------------------------
# The cell
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorldSettings(Table):
    """``[world]``.

    Parameters
    ----------
    gravity_m_s2 : float
        Local gravity ``g0``; the payload's mass is ``weight_N / g0``.
    table_rate_hz : float
        Rate of the world's grid: the sensor reading is computed on it and interpolated
        linearly in between (error about ``h^2/8`` times the wrench's second derivative,
        2e-5 N for 1 rad/s at 1 kHz), and commanded motion is integrated with its step.
    history_s : float
        How far back (s) before the newest evaluated time the world can still be queried;
        older tables are dropped so a long run uses bounded memory.
    """

    gravity_m_s2: float = STANDARD_GRAVITY
    table_rate_hz: float = 1000.0
    history_s: float = 600.0

    def __post_init__(self) -> None:
        _set(self, "gravity_m_s2", as_float(self.gravity_m_s2, "gravity_m_s2", above=0.0))
        _set(
            self,
            "table_rate_hz",
            as_float(self.table_rate_hz, "table_rate_hz", minimum=10.0, maximum=1e5),
        )
        _set(self, "history_s", as_float(self.history_s, "history_s", minimum=1.0))


@dataclass(frozen=True)
class RobotSpec(Table):
    """``[robot]``: where the robot stands and how well it knows its own pose.

    Parameters
    ----------
    base_in_tracker : ndarray, shape (4, 4)
        ``A_LT_B``, the robot base in the tracker frame, installation tilt included.
    model : str
        Informational (``"ABB IRB 6640"``).
    rate_hz : float
        Sample grid of the reported pose's noise: queries within one period share a noise
        sample. Set it to the fastest rate an emulator reads the robot at.
    position_noise_m, orientation_noise_deg : float
        White noise (one sigma per axis) of the reported pose.
    model_error_m, model_error_deg : float
        Scale (about one sigma per component over the workspace) of the robot's model
        error: a smooth function of the pose, so a repeated pose repeats its error.
    """

    base_in_tracker: Array
    model: str = ""
    rate_hz: float = 250.0
    position_noise_m: float = 0.0
    orientation_noise_deg: float = 0.0
    model_error_m: float = 0.0
    model_error_deg: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "base_in_tracker", as_pose(self.base_in_tracker, "base_in_tracker"))
        _set(self, "model", as_text(self.model, "model"))
        _set(self, "rate_hz", as_float(self.rate_hz, "rate_hz", above=0.0))
        for name in ("position_noise_m", "orientation_noise_deg", "model_error_m"):
            _set(self, name, as_float(getattr(self, name), name, minimum=0.0))
        _set(
            self,
            "model_error_deg",
            as_float(self.model_error_deg, "model_error_deg", minimum=0.0, maximum=1.0),
        )


@dataclass(frozen=True)
class MountSpec(Table):
    """``[mounts]``: the sensor and the T-Mac on the flange.

    Exactly one of ``tmac_to_sensor`` and ``flange_to_tmac`` is given; the other follows
    from ``A_T_S = A_F_T^-1 A_F_S``. The three transforms in use are set on construction
    as :attr:`A_F_S`, :attr:`A_T_S` and :attr:`A_F_T`.

    Parameters
    ----------
    flange_to_sensor : ndarray, shape (4, 4)
        ``A_F_S``.
    tmac_to_sensor : ndarray, shape (4, 4), optional
        ``A_T_S`` (the T-Mac's pre-calibration, as ``meta.toml`` gives it).
    flange_to_tmac : ndarray, shape (4, 4), optional
        ``A_F_T``.
    """

    flange_to_sensor: Array
    tmac_to_sensor: Array | None = None
    flange_to_tmac: Array | None = None
    A_F_S: Array = field(init=False, repr=False)
    A_T_S: Array = field(init=False, repr=False)
    A_F_T: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        A_F_S = as_pose(self.flange_to_sensor, "flange_to_sensor")
        _set(self, "flange_to_sensor", A_F_S)
        if (self.tmac_to_sensor is None) == (self.flange_to_tmac is None):
            raise ScenarioError(
                "tmac_to_sensor",
                "give exactly one of tmac_to_sensor (A_T_S) and flange_to_tmac (A_F_T)",
            )
        if self.tmac_to_sensor is not None:
            A_T_S = as_pose(self.tmac_to_sensor, "tmac_to_sensor")
            _set(self, "tmac_to_sensor", A_T_S)
            A_F_T = A_F_S @ invert(A_T_S)  # A_F_T = A_F_S A_T_S^-1
        else:
            A_F_T = as_pose(self.flange_to_tmac, "flange_to_tmac")
            _set(self, "flange_to_tmac", A_F_T)
            A_T_S = invert(A_F_T) @ A_F_S  # A_T_S = A_F_T^-1 A_F_S
        for name, value in (("A_F_S", A_F_S), ("A_T_S", A_T_S), ("A_F_T", A_F_T)):
            A = np.array(value)
            A.flags.writeable = False
            _set(self, name, A)


@dataclass(frozen=True)
class PayloadSpec(Table):
    """``[payload]``: the end-effector behind the sensor.

    Parameters
    ----------
    weight_N : float
        Weight ``G`` (N) in the local gravity.
    cog_m : ndarray, shape (3,)
        Centre of gravity in the sensor frame (m).
    inertia_kgm2 : ndarray, shape (3, 3)
        Inertia tensor about the centre of gravity, sensor axes; in a file also three
        numbers (the diagonal). Symmetric, positive semi-definite.
    """

    weight_N: float
    cog_m: Array
    inertia_kgm2: Array = field(default_factory=lambda: np.zeros((3, 3)))

    def __post_init__(self) -> None:
        _set(self, "weight_N", as_float(self.weight_N, "weight_N", above=0.0))
        _set(self, "cog_m", as_finite_array(self.cog_m, "cog_m", (3,)))
        inertia = self.inertia_kgm2
        if np.shape(inertia) == (3,):
            inertia = np.diag(as_finite_array(inertia, "inertia_kgm2", (3,), minimum=0.0))
        J = np.array(as_finite_array(inertia, "inertia_kgm2", (3, 3)))
        if not np.allclose(J, J.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.abs(J).max()))):
            raise ScenarioError("inertia_kgm2", "must be symmetric")
        if np.linalg.eigvalsh(J).min() < -1e-12:
            raise ScenarioError("inertia_kgm2", "must be positive semi-definite")
        J.flags.writeable = False
        _set(self, "inertia_kgm2", J)


@dataclass(frozen=True)
class TemperatureProfile(Table):
    """``[sensor.temperature]``: ``T(t) = end + (start - end) exp(-t / tau) + ripple``.

    ``ripple = ripple_c * sin(2 pi t / ripple_period_s)``. The sensor reports ``T(t)``
    always; it moves the zero offsets only with the ``bias_drift`` effect, which counts
    from ``start_c``.
    """

    start_c: float = 22.0
    end_c: float = 22.0
    tau_s: float = 600.0
    ripple_c: float = 0.0
    ripple_period_s: float = 600.0

    def __post_init__(self) -> None:
        for name in ("start_c", "end_c"):
            _set(self, name, as_float(getattr(self, name), name, minimum=-100.0, maximum=200.0))
        _set(self, "tau_s", as_float(self.tau_s, "tau_s", above=0.0))
        _set(self, "ripple_c", as_float(self.ripple_c, "ripple_c", minimum=0.0))
        _set(self, "ripple_period_s", as_float(self.ripple_period_s, "ripple_period_s", above=0.0))


@dataclass(frozen=True)
class SensorSpec(Table):
    """``[sensor]``: the six-axis force/torque sensor.

    Parameters
    ----------
    model : str
        Informational (``"ATI Omega160"``).
    rate_hz : float
        The sensor's internal sample rate: its white noise has one sample per period.
    offsets : ndarray, shape (6,)
        Zero offsets ``(F0, M0)`` in N and N*m.
    noise : ndarray, shape (6,)
        White noise, one sigma per channel (N, N*m).
    counts_per_force, counts_per_torque : float, optional
        Resolution of the gauges: readings are multiples of ``1 / cpf`` N and ``1 / cpt``
        N*m. None: not quantised.
    ranges : ndarray, shape (6,)
        Calibrated ranges (N, N*m); a reading beyond one is clipped to it and flagged
        saturated. Infinity: no limit.
    temperature : TemperatureProfile
    """

    model: str = ""
    rate_hz: float = 7000.0
    offsets: Array = field(default_factory=lambda: np.zeros(6))
    noise: Array = field(default_factory=lambda: np.zeros(6))
    counts_per_force: float | None = None
    counts_per_torque: float | None = None
    ranges: Array = field(default_factory=_no_limit)
    temperature: TemperatureProfile = field(default_factory=TemperatureProfile)

    def __post_init__(self) -> None:
        _set(self, "model", as_text(self.model, "model"))
        _set(self, "rate_hz", as_float(self.rate_hz, "rate_hz", above=0.0))
        _set(self, "offsets", as_finite_array(self.offsets, "offsets", (6,)))
        _set(self, "noise", as_finite_array(self.noise, "noise", (6,), minimum=0.0))
        for name in ("counts_per_force", "counts_per_torque"):
            _set(self, name, as_optional_float(getattr(self, name), name, above=0.0))
        ranges = as_array(self.ranges, "ranges", (6,))
        if np.any(ranges <= 0.0):
            raise ScenarioError("ranges", f"every range must be > 0, got {ranges.tolist()}")
        _set(self, "ranges", ranges)
        if not isinstance(self.temperature, TemperatureProfile):
            raise ScenarioError("temperature", "expected a TemperatureProfile")


@dataclass(frozen=True)
class TrackerSpec(Table):
    """``[tracker]``: the laser tracker following the T-Mac.

    Parameters
    ----------
    model : str
        Informational (``"Leica AT960 + T-Mac"``).
    rate_hz : float
        Sample grid of the measurement noise (as :attr:`RobotSpec.rate_hz`).
    position_noise_m, position_noise_per_m : float
        Position noise, one sigma per axis: ``position_noise_m + position_noise_per_m * d``
        with ``d`` the T-Mac's distance from the tracker (m).
    orientation_noise_deg : float
        Orientation noise, one sigma per axis.
    beam_breaks : tuple of (start_s, end_s)
        Intervals in which the beam is broken: no measurement.
    not_enough_leds : tuple of (start_s, end_s)
        Intervals in which the T-Mac's camera sees too few LEDs: no 6DoF measurement.
    """

    model: str = ""
    rate_hz: float = 1000.0
    position_noise_m: float = 0.0
    position_noise_per_m: float = 0.0
    orientation_noise_deg: float = 0.0
    beam_breaks: Intervals = ()
    not_enough_leds: Intervals = ()

    def __post_init__(self) -> None:
        _set(self, "model", as_text(self.model, "model"))
        _set(self, "rate_hz", as_float(self.rate_hz, "rate_hz", above=0.0))
        for name in ("position_noise_m", "position_noise_per_m", "orientation_noise_deg"):
            _set(self, name, as_float(getattr(self, name), name, minimum=0.0))
        for name in ("beam_breaks", "not_enough_leds"):
            _set(self, name, as_intervals(getattr(self, name), name))


# --------------------------------------------------------------------------------------------
# The trajectory
# --------------------------------------------------------------------------------------------

FRAMES = ("flange_in_base", "sensor_in_tracker")


@dataclass(frozen=True)
class WaypointsSegment(Table):
    """``type = "waypoints"``: for each pose, a smooth move to it, then a dwell.

    Each move takes ``move_s`` with a quintic (minimum-jerk) time law: zero velocity and
    acceleration at both ends, straight in position, about one fixed axis in orientation.
    A move from a pose to itself is a rest of ``move_s``.

    Parameters
    ----------
    poses : tuple of ndarray, shape (4, 4)
        The waypoints, in the trajectory's frame.
    dwell_s, move_s : float
    """

    poses: Poses
    dwell_s: float = 2.0
    move_s: float = 2.0
    #: The segment's ``type`` in a file.
    type: Literal["waypoints"] = "waypoints"

    def __post_init__(self) -> None:
        if not isinstance(self.poses, list | tuple) or not self.poses:
            raise ScenarioError("poses", "expected a non-empty list of poses")
        _set(self, "poses", tuple(as_pose(p, f"poses[{i}]") for i, p in enumerate(self.poses)))
        _set(self, "dwell_s", as_float(self.dwell_s, "dwell_s", minimum=0.0))
        _set(self, "move_s", as_float(self.move_s, "move_s", above=0.0))


@dataclass(frozen=True)
class WaveSegment(Table):
    """``type = "wave"``: continuous motion from the pose where the segment starts.

    With ``A_s = (R_s, p_s)`` that start pose (flange in base) and ``tau`` the time since
    the segment began::

        R(tau) = R_s Rz(q_z) Ry(q_y) Rx(q_x)       (about the start pose's own axes)
        p(tau) = p_s + (q_x', q_y', q_z')          (base axes)
        q(tau) = e(tau) A sin(2 pi f tau + phi) + r E(tau)

    per channel, with amplitude ``A``, frequency ``f``, phase ``phi``, a constant rate ``r``
    (rotations only: a steady spin), the envelope ``e`` rising from 0 to 1 over ``ramp_s``
    and falling back over the last ``ramp_s`` (quintic smoothstep) and ``E`` its integral.
    So the motion starts and ends at rest with zero acceleration. Rotation lists are in
    the order ``(z, y, x)``, translation lists ``(x, y, z)``.
    """

    duration_s: float
    ramp_s: float = 1.0
    rotation_rate_deg_s: Array = field(default_factory=lambda: np.zeros(3))
    rotation_amplitude_deg: Array = field(default_factory=lambda: np.zeros(3))
    rotation_frequency_hz: Array = field(default_factory=lambda: np.zeros(3))
    rotation_phase_deg: Array = field(default_factory=lambda: np.zeros(3))
    translation_amplitude_m: Array = field(default_factory=lambda: np.zeros(3))
    translation_frequency_hz: Array = field(default_factory=lambda: np.zeros(3))
    translation_phase_deg: Array = field(default_factory=lambda: np.zeros(3))
    #: The segment's ``type`` in a file.
    type: Literal["wave"] = "wave"

    _VECTORS: ClassVar[tuple[str, ...]] = (
        "rotation_rate_deg_s",
        "rotation_amplitude_deg",
        "rotation_frequency_hz",
        "rotation_phase_deg",
        "translation_amplitude_m",
        "translation_frequency_hz",
        "translation_phase_deg",
    )

    def __post_init__(self) -> None:
        _set(self, "duration_s", as_float(self.duration_s, "duration_s", above=0.0))
        _set(self, "ramp_s", as_float(self.ramp_s, "ramp_s", above=0.0))
        if self.duration_s < 2.0 * self.ramp_s:
            raise ScenarioError(
                "duration_s",
                f"must be at least twice ramp_s ({2.0 * self.ramp_s!r}), got {self.duration_s!r}",
            )
        for name in self._VECTORS:
            minimum = 0.0 if "amplitude" in name or "frequency" in name else -math.inf
            _set(self, name, as_finite_array(getattr(self, name), name, (3,), minimum=minimum))


Segment = WaypointsSegment | WaveSegment
#: A segment in a file: its ``type`` names its class.
SegmentTable = Annotated[
    Segment, Choice("type", {"waypoints": WaypointsSegment, "wave": WaveSegment})
]


@dataclass(frozen=True)
class ScriptedTrajectory(Table):
    """``kind = "scripted"``: the robot runs a program of segments from ``start``.

    After the last segment the robot holds its final pose.

    Parameters
    ----------
    start : ndarray, shape (4, 4)
        Where the robot stands at t = 0, in ``frame``.
    segments : tuple of WaypointsSegment or WaveSegment
    frame : {"flange_in_base", "sensor_in_tracker"}
    """

    start: Array
    segments: tuple[SegmentTable, ...] = ()
    frame: str = "flange_in_base"
    #: The trajectory's ``kind`` in a file.
    kind: Literal["scripted"] = "scripted"

    def __post_init__(self) -> None:
        _set(self, "frame", as_choice(self.frame, "frame", FRAMES))
        _set(self, "start", as_pose(self.start, "start"))
        if not isinstance(self.segments, list | tuple) or not all(
            isinstance(s, WaypointsSegment | WaveSegment) for s in self.segments
        ):
            raise ScenarioError("segments", "expected a list of waypoints or wave segments")
        _set(self, "segments", tuple(self.segments))


@dataclass(frozen=True)
class CommandedTrajectory(Table):
    """``kind = "commanded"``: the robot follows ``World.command_pose`` targets (EGM).

    The robot reads the newest target at the start of each control cycle and moves its
    flange towards it, translation and rotation each at most at the given speed and
    acceleration, slowing down so as to stop on the target.

    Parameters
    ----------
    start : ndarray, shape (4, 4)
        Where the robot stands at t = 0, in ``frame``; also the first target.
    max_speed_m_s, max_accel_m_s2 : float
    max_angular_speed_deg_s, max_angular_accel_deg_s2 : float
    cycle_s : float
        The robot's control cycle (EGM: 4 ms); a multiple of ``1 / world.table_rate_hz``.
    frame : {"flange_in_base", "sensor_in_tracker"}
        Frame of ``start``; commanded targets are always ``A_B_F``.
    """

    start: Array
    max_speed_m_s: float = 0.5
    max_accel_m_s2: float = 2.0
    max_angular_speed_deg_s: float = 60.0
    max_angular_accel_deg_s2: float = 240.0
    cycle_s: float = 0.004
    frame: str = "flange_in_base"
    #: The trajectory's ``kind`` in a file.
    kind: Literal["commanded"] = "commanded"

    def __post_init__(self) -> None:
        _set(self, "frame", as_choice(self.frame, "frame", FRAMES))
        _set(self, "start", as_pose(self.start, "start"))
        for name in (
            "max_speed_m_s",
            "max_accel_m_s2",
            "max_angular_speed_deg_s",
            "max_angular_accel_deg_s2",
        ):
            _set(self, name, as_float(getattr(self, name), name, above=0.0))
        _set(self, "cycle_s", as_float(self.cycle_s, "cycle_s", above=0.0, maximum=1.0))


Trajectory = ScriptedTrajectory | CommandedTrajectory
#: A trajectory in a file: its ``kind`` (``"scripted"`` when absent) names its class.
TrajectoryTable = Annotated[
    Trajectory,
    Choice("kind", {"scripted": ScriptedTrajectory, "commanded": CommandedTrajectory}, "scripted"),
]


# --------------------------------------------------------------------------------------------
# Effects
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TimeOffset(Table):
    """``[effects.time_offset]``: pose time stamps late against the force stream.

    A pose stamped ``t`` was taken at ``t - tracker_s`` (tracker) or ``t - robot_s``
    (robot). Positive: the pose stream's stamps are late, as docs/dataset.md's ``offset_s``.
    """

    enabled: bool = False
    tracker_s: float = 0.0
    robot_s: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        for name in ("tracker_s", "robot_s"):
            _set(self, name, as_float(getattr(self, name), name, minimum=-1.0, maximum=1.0))


@dataclass(frozen=True)
class BiasDrift(Table):
    """``[effects.bias_drift]``: zero offsets drifting with temperature and time.

    ``offsets(t) = offsets + per_K (T(t) - temperature.start_c) + per_s t``.
    """

    enabled: bool = False
    per_K: Array = field(default_factory=lambda: np.zeros(6))
    per_s: Array = field(default_factory=lambda: np.zeros(6))

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "per_K", as_finite_array(self.per_K, "per_K", (6,)))
        _set(self, "per_s", as_finite_array(self.per_s, "per_s", (6,)))


@dataclass(frozen=True)
class SensorGain(Table):
    """``[effects.sensor_gain]``: a calibration-matrix error, ``w_read = matrix @ w_true``.

    Applied to the load on the sensor (not to the zero offsets); identity is no error.
    """

    enabled: bool = False
    matrix: Array = field(default_factory=lambda: np.eye(6))

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "matrix", as_finite_array(self.matrix, "matrix", (6, 6)))


@dataclass(frozen=True)
class GravityTilt(Table):
    """``[effects.gravity_tilt]``: the tracker's levelling error.

    Gravity in the tracker frame is ``Rx(a) Ry(b) (0, 0, -1)`` with ``deg = (a, b)``, the
    convention of :func:`ftbridge.estimator.gravity.tilt_angles_deg`.
    """

    enabled: bool = False
    deg: Array = field(default_factory=lambda: np.zeros(2))

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        deg = as_finite_array(self.deg, "deg", (2,))
        if np.any(np.abs(deg) > 10.0):
            raise ScenarioError("deg", f"a levelling error is small: |angle| <= 10, got {deg}")
        _set(self, "deg", deg)


@dataclass(frozen=True)
class Creep(Table):
    """``[effects.creep]``: first-order viscoelastic settling after load changes.

    ``w_read = w - fraction (w - w_lp)`` with ``tau_s dw_lp/dt = w - w_lp``: after a step
    of the load the reading jumps by ``(1 - fraction)`` of it and settles on the rest with
    the time constant ``tau_s``.
    """

    enabled: bool = False
    tau_s: float = 10.0
    fraction: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "tau_s", as_float(self.tau_s, "tau_s", above=0.0))
        _set(self, "fraction", as_float(self.fraction, "fraction", minimum=0.0, maximum=0.5))


@dataclass(frozen=True)
class SignalFilter(Table):
    """``[effects.signal_filter]``: a first-order low pass in the sensor's signal chain.

    ``tau_s dy/dt = C w - y`` on the load after creep and gain, before the zero offsets
    (constant offsets pass a low pass unchanged) and the read-out noise.
    """

    enabled: bool = False
    tau_s: float = 0.1

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "tau_s", as_float(self.tau_s, "tau_s", above=0.0))


@dataclass(frozen=True)
class Cable(Table):
    """``[effects.cable]``: a pose-dependent cable wrench no other effect explains.

    ``w_cable = wrench (d_x^2 - d_y^2)`` with ``d`` the unit direction of gravity in the
    sensor frame: quadratic in the orientation, so neither the payload, a gravity tilt
    nor a gain error (all linear in ``d``) can absorb it.
    """

    enabled: bool = False
    wrench: Array = field(default_factory=lambda: np.zeros(6))

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "wrench", as_finite_array(self.wrench, "wrench", (6,)))


@dataclass(frozen=True)
class Dropouts(Table):
    """``[effects.dropouts]``: intervals in which the sensor stream stops."""

    enabled: bool = False
    intervals: Intervals = ()

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "intervals", as_intervals(self.intervals, "intervals"))


@dataclass(frozen=True)
class Contact(Table):
    """``[effects.contact]``: a known external push on the tool in a time window.

    ``wrench`` (sensor frame, N and N*m) ramps in over ``ramp_s`` from ``start_s`` and out
    over ``ramp_s`` before ``end_s`` (quintic smoothstep; ``ramp_s = 0``: a step).
    """

    enabled: bool = False
    start_s: float = 0.0
    end_s: float = 1.0
    ramp_s: float = 0.05
    wrench: Array = field(default_factory=lambda: np.zeros(6))

    def __post_init__(self) -> None:
        _set(self, "enabled", as_bool(self.enabled, "enabled"))
        _set(self, "start_s", as_float(self.start_s, "start_s"))
        _set(self, "end_s", as_float(self.end_s, "end_s"))
        _set(self, "ramp_s", as_float(self.ramp_s, "ramp_s", minimum=0.0))
        _set(self, "wrench", as_finite_array(self.wrench, "wrench", (6,)))
        if self.end_s - self.start_s < 2.0 * self.ramp_s or self.end_s <= self.start_s:
            raise ScenarioError(
                "end_s", "must exceed start_s by at least twice ramp_s (and by more than 0)"
            )


@dataclass(frozen=True)
class Effects(Table):
    """``[effects]``: every switchable effect; each is off unless ``enabled = true``."""

    time_offset: TimeOffset = field(default_factory=TimeOffset)
    bias_drift: BiasDrift = field(default_factory=BiasDrift)
    sensor_gain: SensorGain = field(default_factory=SensorGain)
    gravity_tilt: GravityTilt = field(default_factory=GravityTilt)
    creep: Creep = field(default_factory=Creep)
    signal_filter: SignalFilter = field(default_factory=SignalFilter)
    cable: Cable = field(default_factory=Cable)
    dropouts: Dropouts = field(default_factory=Dropouts)
    contact: Contact = field(default_factory=Contact)

    def enabled(self) -> tuple[str, ...]:
        """Names of the effects that are switched on."""
        return tuple(
            f.name for f in dataclasses.fields(self) if getattr(self, f.name).enabled is True
        )


# --------------------------------------------------------------------------------------------
# The scenario
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Scenario(Table):
    """One virtual cell: every true parameter the world model needs.

    Build one with :func:`load_scenario` (or :func:`parse_scenario`), or in code; modify a
    copy with :func:`dataclasses.replace` or :meth:`with_effect`.
    """

    robot: RobotSpec
    mounts: MountSpec
    payload: PayloadSpec
    trajectory: TrajectoryTable
    sensor: SensorSpec = field(default_factory=SensorSpec)
    tracker: TrackerSpec = field(default_factory=TrackerSpec)
    effects: Effects = field(default_factory=Effects)
    world: WorldSettings = field(default_factory=WorldSettings)
    name: str = "unnamed"
    description: str = ""

    def __post_init__(self) -> None:
        _set(self, "name", as_text(self.name, "name"))
        _set(self, "description", as_text(self.description, "description"))
        expected: dict[str, type | tuple[type, ...]] = {
            "robot": RobotSpec,
            "mounts": MountSpec,
            "payload": PayloadSpec,
            "trajectory": (ScriptedTrajectory, CommandedTrajectory),
            "sensor": SensorSpec,
            "tracker": TrackerSpec,
            "effects": Effects,
            "world": WorldSettings,
        }
        for name, kind in expected.items():
            if not isinstance(getattr(self, name), kind):
                raise ScenarioError(name, f"expected {kind}, got {type(getattr(self, name))}")
        if isinstance(self.trajectory, CommandedTrajectory):
            steps = self.trajectory.cycle_s * self.world.table_rate_hz
            if abs(steps - round(steps)) > 1e-6 or round(steps) < 1:
                raise ScenarioError(
                    "trajectory.cycle_s",
                    f"must be a whole number of world steps (1 / {self.world.table_rate_hz:g} s),"
                    f" got {self.trajectory.cycle_s!r}",
                )

    def with_effect(self, name: str, **changes: Any) -> Scenario:
        """A copy with effect ``name`` switched on (unless ``enabled=False`` is passed) and
        its parameters replaced by ``changes``.

        Raises
        ------
        ValueError
            For an unknown effect or parameter name.
        """
        names = [f.name for f in dataclasses.fields(Effects)]
        if name not in names:
            raise ValueError(f"unknown effect {name!r}; the effects are {', '.join(names)}")
        current = getattr(self.effects, name)
        allowed = {f.name for f in dataclasses.fields(current)}
        unknown = sorted(set(changes) - allowed)
        if unknown:
            raise ValueError(f"effects.{name} has no parameter {', '.join(unknown)}")
        changes.setdefault("enabled", True)
        try:
            effect = dataclasses.replace(current, **changes)
        except ScenarioError as err:
            raise err.within(f"effects.{name}") from None
        return dataclasses.replace(
            self, effects=dataclasses.replace(self.effects, **{name: effect})
        )


# --------------------------------------------------------------------------------------------
# Reading TOML
# --------------------------------------------------------------------------------------------


def scenario_from_dict(document: Mapping[str, Any], *, name: str = "unnamed") -> Scenario:
    """A scenario from a parsed TOML document (``name`` unless the document has one).

    Raises
    ------
    ScenarioError
        Naming the key of every bad, missing or unknown value.
    """
    try:
        return validate(Scenario, {"name": name, **document})
    except SchemaError as err:
        raise ScenarioError.of([(p.key, p.reason) for p in err.problems]) from None


def parse_scenario(text: str, *, name: str = "unnamed", source: str = "<string>") -> Scenario:
    """A scenario from TOML text.

    Raises
    ------
    ConfigError
        ``source`` and the TOML syntax error, or (as :class:`ScenarioError`) the key of a bad
        value.
    """
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{source}: invalid TOML: {err}") from None
    return scenario_from_dict(document, name=name)


def packaged_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped in the package."""
    folder = resources.files("ftbridge.sim_devices") / "scenarios"
    return tuple(
        sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))
    )


def load_scenario(source: str | os.PathLike[str]) -> Scenario:
    """A scenario by packaged name (``"paper"``) or from a TOML file.

    A string without a path separator and without the ``.toml`` suffix is a packaged
    name; anything else is a path.

    Raises
    ------
    ValueError
        An unknown packaged name.
    OSError
        A file that cannot be read.
    ConfigError
        Invalid TOML or (as :class:`ScenarioError`) a bad value, naming its key.
    """
    text_source = os.fspath(source)
    is_name = (
        isinstance(source, str)
        and "/" not in text_source
        and os.sep not in text_source
        and not text_source.endswith(".toml")
    )
    if is_name:
        resource = resources.files("ftbridge.sim_devices") / "scenarios" / f"{text_source}.toml"
        if not resource.is_file():
            available = ", ".join(packaged_scenarios())
            raise ValueError(f"no packaged scenario {text_source!r}; available: {available}")
        text = resource.read_text(encoding="utf-8")
        return parse_scenario(text, name=text_source, source=f"scenario {text_source!r}")
    path = Path(text_source)
    return parse_scenario(path.read_text(encoding="utf-8"), name=path.stem, source=str(path))
