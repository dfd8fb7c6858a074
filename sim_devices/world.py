"""The virtual cell's world model: one physically consistent cell that emulators query by time.

Frames and symbols as in :mod:`ftbridge.estimator.frames`: LT tracker, B robot base,
F flange, S sensor, T T-Mac; ``A_X_Y`` is the pose of Y in X.

Clock
-----
Every method takes ``t``, seconds on the world clock: ``t = 0`` is :attr:`World.start_s` on
the host's ``time.monotonic()`` clock, so an emulator running in real time passes
``world.now()`` (or ``world.to_world_time(host_s)`` for a device time stamp), and offline
generation passes any ``t``. Before ``t = 0`` the cell is at rest as at ``t = 0``.

What is modelled
----------------
- Motion: the robot's nominal flange pose (what it moves to and reports) follows the
  scenario's trajectory (:mod:`ftbridge.sim_devices.trajectory`); the true flange pose is
  the nominal one with the robot's pose-dependent model error removed.
- Load on the sensor: the payload's Newton-Euler wrench under gravity and the motion's
  accelerations (:func:`ftbridge.sim_devices.physics.payload_wrench`), plus a cable wrench
  and an external contact when those effects are on.
- Sensor reading, in this order: creep of the load, gain/crosstalk matrix, the signal
  chain's low pass (``signal_filter``), plus the zero
  offsets and their drift, plus white noise; clipped to the calibrated ranges (flagged as
  saturated) and quantised to the sensor's counts. The noise-free part is computed on a
  grid of ``world.table_rate_hz`` and interpolated linearly, which is what makes
  :meth:`World.measured_wrench` cheap enough for a 7 kHz emulator.
- Tracker: the true T-Mac pose with position noise ``sigma_0 + sigma_d * distance`` and
  orientation noise, none while the beam is broken or too few LEDs are seen.
- Robot: the nominal pose with white noise.
- Time offset: pose streams stamped ``t`` report the pose of ``t - offset``.

Determinism
-----------
Everything is a function of the scenario, the seed and ``t``: noise comes from
:class:`~ftbridge.sim_devices.noise.CounterNoise` indexed by sample number (sample ``n`` of
a stream is the one at ``t = n / rate``, the same for every caller), and the reading table
is extended in order from ``t = 0``. Any thread may call any method at any time; the
answers do not depend on the order of the calls. With commanded motion they depend also on
the commands and on when they arrive: a command applies from the first control cycle not
yet evaluated, so the world never changes an answer it has given.

API for emulators (all times in world seconds)
----------------------------------------------
==========================================  =================================================
``measured_wrench(t)``                      ``(wrench (6,), saturated)``: the F/T reading;
                                            about 3.5 us a call in time order
``sensor_streaming(t)``                     False during a dropout: send nothing
``temperature_c(t)``                        the sensor's temperature
``tracker_measurement(t)``                  ``(A_LT_T or None, TrackerStatus)``
``robot_measurement(t)``                    ``A_B_F`` as the controller reports it
``command_pose(A_B_F_target, t)``           an EGM position target (commanded scenarios)
``now()``, ``to_world_time(host_s)``        the clock
``MonotonicWrenchSource(world)``            ``wrench_at(host monotonic s)`` for the Net F/T
                                            emulator's ``WrenchSource``
==========================================  =================================================

Truth for tests: :attr:`World.truth`, ``true_flange_pose``, ``true_sensor_pose``,
``true_load_wrench``, ``true_external_wrench``, ``dwell_windows``; offline data:
:meth:`World.sample_dataset`.

Counts: :meth:`World.measured_wrench` returns N and N*m, already multiples of the sensor's
own resolution (``1 / counts_per_force``, ``1 / counts_per_torque``); encoding them in a
device's counts (Net F/T ``cpf``/``cpt``, CAN counts) is the emulator's job.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.frames import exp_so3, invert, make_transform, pose_to_xyz_quat
from ftbridge.estimator.payload import NOMINAL_GRAVITY_DIRECTION, PayloadParams
from ftbridge.sim_devices import effects
from ftbridge.sim_devices.noise import CounterNoise
from ftbridge.sim_devices.physics import RobotModelError, payload_wrench, sensor_motion
from ftbridge.sim_devices.scenario import CommandedTrajectory, Scenario
from ftbridge.sim_devices.trajectory import CommandedMotion, Kinematics, ScriptedMotion

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

# Stream ids of the counter-based noise (and of the robot error's coefficients).
_FORCE_STREAM = 1
_TRACKER_STREAM = 2
_ROBOT_STREAM = 3
_ROBOT_ERROR_STREAM = 4
#: The loose reflector's measurement noise (T-Mac pre-calibration).
_REFLECTOR_STREAM = 5

_CHUNK_BITS = 10
_CHUNK = 1 << _CHUNK_BITS
_MASK = _CHUNK - 1

#: Length of the windows :meth:`World.sample_dataset` evaluates at once (s).
_DATASET_WINDOW_S = 10.0


class TrackerStatus(enum.Enum):
    """Why a tracker measurement is or is not there."""

    OK = "ok"
    BEAM_BROKEN = "beam_broken"
    NOT_ENOUGH_LEDS = "not_enough_leds"


@dataclass(frozen=True)
class LoadTruth:
    """The true load on the sensor at N instants, split by cause (sensor frame, N and N*m).

    The sensor measures the sum (then its own errors: gain, creep, offsets, noise).

    Attributes
    ----------
    gravity : ndarray, shape (N, 6)
        The payload's weight: ``F = m g_S``, ``M = c x F`` (the paper's model).
    inertial : ndarray, shape (N, 6)
        The rest of the payload's Newton-Euler wrench (acceleration, rotation).
    external : ndarray, shape (N, 6)
        Everything that is not the payload: contact, cable.
    angular_speed_rad_s : ndarray, shape (N,)
        ``|w|`` of the sensor: how fast an error in the time of a pose turns into an error of
        the gravity direction.
    """

    gravity: FloatArray
    inertial: FloatArray
    external: FloatArray
    angular_speed_rad_s: FloatArray


@dataclass(frozen=True)
class CellTruth:
    """The true parameters of a world's cell.

    Attributes
    ----------
    A_LT_B, A_F_S, A_T_S : ndarray, shape (4, 4)
        Robot base in the tracker frame, sensor in the flange and in the T-Mac frame.
    gravity_in_tracker : ndarray, shape (3,)
        Unit direction of gravity in the tracker frame (the levelling error included).
    payload : PayloadParams
        Weight, centre of gravity, zero offsets at t = 0, and ``gravity_in_tracker``.
    mass_kg : float
        ``weight_N / gravity_m_s2``.
    """

    A_LT_B: FloatArray
    A_F_S: FloatArray
    A_T_S: FloatArray
    gravity_in_tracker: FloatArray
    payload: PayloadParams
    mass_kg: float


class World:
    """One virtual cell, queried by time; deterministic for a seed and thread-safe.

    Parameters
    ----------
    scenario : Scenario
        The cell's true parameters (:func:`ftbridge.sim_devices.scenario.load_scenario`).
    seed : int
        Seeds all noise and the robot's model error (0 <= seed < 2**64).
    start_s : float, optional
        Host ``time.monotonic()`` of world time 0; default: now.

    Raises
    ------
    ValueError
        For a bad seed.
    """

    def __init__(self, scenario: Scenario, seed: int = 0, *, start_s: float | None = None) -> None:
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**64:
            raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
        self._scenario = scenario
        self._seed = seed
        self._start_s = time.monotonic() if start_s is None else float(start_s)
        fx = scenario.effects
        self._A_LT_B = scenario.robot.base_in_tracker
        self._A_F_S = scenario.mounts.A_F_S
        self._A_T_S = scenario.mounts.A_T_S
        self._A_S_T = invert(self._A_T_S)
        u = effects.gravity_direction(fx.gravity_tilt.deg) if fx.gravity_tilt.enabled else None
        self._u_LT = np.array(NOMINAL_GRAVITY_DIRECTION) if u is None else u
        self._g_LT = scenario.world.gravity_m_s2 * self._u_LT
        self._mass_kg = scenario.payload.weight_N / scenario.world.gravity_m_s2
        p, offsets = scenario.payload, scenario.sensor.offsets
        self._truth = CellTruth(
            self._A_LT_B,
            self._A_F_S,
            self._A_T_S,
            self._u_LT.copy(),
            PayloadParams(p.weight_N, p.cog_m, offsets[:3], offsets[3:], self._u_LT),
            self._mass_kg,
        )
        self._reflector_lock = threading.Lock()
        self._reflector_S: FloatArray | None = None
        self._reflector_rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(_REFLECTOR_STREAM,))
        )
        self._rate_hz = scenario.world.table_rate_hz
        self._h = 1.0 / self._rate_hz

        trajectory = scenario.trajectory
        start = self._to_flange_in_base(trajectory.start)
        self._motion: ScriptedMotion | CommandedMotion
        if isinstance(trajectory, CommandedTrajectory):
            self._motion = CommandedMotion(start, trajectory, self._h, scenario.world.history_s)
        else:
            self._motion = ScriptedMotion(start, trajectory.segments, self._to_flange_in_base)
        error_rng = np.random.default_rng(
            np.random.SeedSequence(seed, spawn_key=(_ROBOT_ERROR_STREAM,))
        )
        robot = scenario.robot
        self._robot_error = RobotModelError(
            error_rng, robot.model_error_m, math.radians(robot.model_error_deg), start[:3, 3]
        )

        sensor = scenario.sensor
        self._force_noise = CounterNoise(seed, _FORCE_STREAM, sensor.rate_hz, sensor.noise)
        self._tracker_noise = CounterNoise(
            seed, _TRACKER_STREAM, scenario.tracker.rate_hz, np.ones(6)
        )
        robot_sigma = [robot.position_noise_m] * 3 + [math.radians(robot.orientation_noise_deg)] * 3
        self._robot_noise = CounterNoise(seed, _ROBOT_STREAM, robot.rate_hz, robot_sigma)
        self._limits: list[float] = sensor.ranges.tolist()
        cpf, cpt = sensor.counts_per_force, sensor.counts_per_torque
        self._counts: list[float | None] = [cpf] * 3 + [cpt] * 3
        self._offsets = sensor.offsets.copy()

        # The reading table: rows k = 0, 1, ... at t_k = k / rate; chunk c holds rows
        # c * _CHUNK .. (c + 1) * _CHUNK inclusive (the last one repeats the next chunk's
        # first), six doubles a row in a flat array('d'): compact, and its items are read
        # as Python floats without numpy's per-call overhead.
        self._lock = threading.Lock()
        self._chunks: dict[int, array[float]] = {}
        self._n_rows = 0
        self._creep_settled: FloatArray | None = None
        self._filter_state: FloatArray | None = None
        self._keep_chunks = math.ceil(scenario.world.history_s * self._rate_hz / _CHUNK) + 1

    # ----------------------------------------------------------------------------------------
    # Clock and the scenario's truth
    # ----------------------------------------------------------------------------------------

    @property
    def scenario(self) -> Scenario:
        """The scenario the world was built from."""
        return self._scenario

    @property
    def seed(self) -> int:
        """The seed of every random quantity."""
        return self._seed

    @property
    def start_s(self) -> float:
        """Host ``time.monotonic()`` of world time 0."""
        return self._start_s

    def now(self) -> float:
        """The current world time: ``time.monotonic() - start_s``."""
        return time.monotonic() - self._start_s

    def to_world_time(self, host_monotonic_s: float) -> float:
        """World time of a host ``time.monotonic()`` stamp."""
        return host_monotonic_s - self._start_s

    @property
    def truth(self) -> CellTruth:
        """The cell's true frames, gravity and payload: what identification should find."""
        return self._truth

    @property
    def duration_s(self) -> float | None:
        """End of a scripted program (the robot then holds still); None when commanded."""
        return self._motion.end_s if isinstance(self._motion, ScriptedMotion) else None

    @property
    def dwell_windows(self) -> tuple[tuple[float, float], ...]:
        """``(start_s, end_s)`` of each dwell of a scripted program (empty when commanded)."""
        return self._motion.dwell_windows if isinstance(self._motion, ScriptedMotion) else ()

    def _to_flange_in_base(self, A: FloatArray) -> FloatArray:
        """A trajectory pose as written (in ``trajectory.frame``) as nominal ``A_B_F``."""
        if self._scenario.trajectory.frame == "sensor_in_tracker":
            # A_B_F = A_LT_B^-1 A_LT_S A_F_S^-1
            return np.asarray(invert(self._A_LT_B) @ A @ invert(self._A_F_S))
        return A

    # ----------------------------------------------------------------------------------------
    # Motion
    # ----------------------------------------------------------------------------------------

    def _true_flange(self, t: FloatArray) -> Kinematics:
        return self._robot_error.true_flange(self._motion.state(t))

    def true_flange_pose(self, t: float) -> FloatArray:
        """True flange pose ``A_B_F`` at ``t``, shape (4, 4) (the robot reports another)."""
        return np.asarray(self._true_flange(np.array([float(t)])).poses()[0])

    def true_sensor_pose(self, t: float) -> FloatArray:
        """True sensor pose ``A_LT_S = A_LT_B A_B_F A_F_S`` at ``t``, shape (4, 4)."""
        return np.asarray(self._A_LT_B @ self.true_flange_pose(t) @ self._A_F_S)

    def command_pose(self, A_B_F_target: ArrayLike, t: float | None = None) -> None:
        """Command the robot to a nominal flange pose (EGM), from ``t`` (default: now) on.

        The robot reads the target at the start of its next control cycle that has not been
        evaluated yet and moves there within the scenario's speed and acceleration limits.

        Raises
        ------
        ValueError
            If the scenario's trajectory is not ``kind = "commanded"``, or for a target that
            is not a rigid transform.
        """
        if not isinstance(self._motion, CommandedMotion):
            raise ValueError(
                "command_pose needs a scenario with trajectory.kind = 'commanded'; "
                f"{self._scenario.name!r} runs a scripted program"
            )
        self._motion.command(A_B_F_target, self.now() if t is None else t)

    # ----------------------------------------------------------------------------------------
    # Loads and the sensor
    # ----------------------------------------------------------------------------------------

    def _loads(self, t: FloatArray) -> FloatArray:
        """Load on the sensor at times ``t``: payload, cable, contact; shape (N, 6)."""
        motion = sensor_motion(self._true_flange(t), self._A_LT_B, self._A_F_S, self._g_LT)
        p = self._scenario.payload
        load = payload_wrench(self._mass_kg, p.cog_m, p.inertia_kgm2, motion)
        fx = self._scenario.effects
        if fx.cable.enabled:
            # d = R_LT_S^T u_LT, the unit gravity direction in the sensor
            d = np.einsum("nji,j->ni", motion.R_LT_S, self._u_LT)
            load += effects.cable_wrench(fx.cable, d)
        if fx.contact.enabled:
            load += effects.contact_wrench(fx.contact, t)
        return load

    def load_truth(self, t: ArrayLike) -> LoadTruth:
        """The true load at world times ``t`` (s), split into gravity, inertia and the rest:
        what a perfect gravity compensation leaves is ``inertial + external``."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        motion = sensor_motion(self._true_flange(t), self._A_LT_B, self._A_F_S, self._g_LT)
        p = self._scenario.payload
        zero = np.zeros_like(motion.w_S)
        at_rest = replace(motion, a_S=zero, w_S=zero, alpha_S=zero)
        gravity = payload_wrench(self._mass_kg, p.cog_m, p.inertia_kgm2, at_rest)
        payload = payload_wrench(self._mass_kg, p.cog_m, p.inertia_kgm2, motion)
        return LoadTruth(
            gravity=gravity,
            inertial=payload - gravity,
            external=self._loads(t) - payload,
            angular_speed_rad_s=np.linalg.norm(motion.w_S, axis=1),
        )

    def _clean_readings(self, t: FloatArray) -> FloatArray:
        """Noise-free readings at consecutive grid times, continuing the creep state."""
        reading = self._loads(t)
        fx = self._scenario.effects
        if fx.creep.enabled:
            reading, self._creep_settled = effects.creep_response(
                fx.creep, self._h, reading, self._creep_settled
            )
        if fx.sensor_gain.enabled:
            reading = reading @ fx.sensor_gain.matrix.T  # w_read = C w
        if fx.signal_filter.enabled:
            reading, self._filter_state = effects.lowpass_response(
                fx.signal_filter, self._h, reading, self._filter_state
            )
        reading = reading + self._offsets
        if fx.bias_drift.enabled:
            reading += effects.offset_drift(fx.bias_drift, self._scenario.sensor.temperature, t)
        return np.asarray(reading)

    def _extend_table(self, row: int) -> None:
        """Compute the table through ``row`` and a little beyond (lock held).

        Scripted motion fills whole chunks; commanded motion only up to the end of the
        control cycle ``row`` falls in, so as not to commit the motion further.
        """
        while self._n_rows <= row:
            first = self._n_rows
            if isinstance(self._motion, CommandedMotion):
                last = max(self._motion.last_step_committed_by(row), first)
            else:
                last = ((first >> _CHUNK_BITS) + 1) << _CHUNK_BITS
            k = np.arange(first, last + 1)
            rows = self._clean_readings(k / self._rate_hz)
            chunk_of = k >> _CHUNK_BITS
            for c in np.unique(chunk_of).tolist():
                values = rows[chunk_of == c]
                self._chunks.setdefault(c, array("d")).extend(values.ravel().tolist())
                if c > 0 and (c << _CHUNK_BITS) >= first and c - 1 in self._chunks:
                    self._chunks[c - 1].extend(values[0].tolist())  # the overlap row
            self._n_rows = last + 1
        newest = (self._n_rows - 1) >> _CHUNK_BITS
        for c in [c for c in self._chunks if c < newest - self._keep_chunks]:
            del self._chunks[c]

    def _chunk_holding(self, i: int) -> array[float]:
        """The chunk with rows ``i`` and ``i + 1``, extending the table as needed."""
        with self._lock:
            if self._n_rows <= i + 1:
                self._extend_table(i + 1)
            chunk = self._chunks.get(i >> _CHUNK_BITS)
            if chunk is None:
                raise ValueError(
                    f"t = {i / self._rate_hz!r} s is older than the history the world keeps "
                    f"(world.history_s = {self._scenario.world.history_s!r})"
                )
            return chunk

    def prepare_readings(self, t: float) -> None:
        """Compute the sensor's reading table through world time ``t`` now.

        The table is built in time order from ``t = 0`` (creep, the signal filter and the
        drift carry state), so the first reading at a late start time pays for all the rows
        before it: 0.2 s at ``t = 96`` on the reference machine.
        :meth:`~ftbridge.sim_devices.cell.VirtualCell.start` calls this before its emulators
        serve, so that their first samples are not late. Under commanded motion it commits
        the motion through the control cycle ``t`` falls in, as that first reading would.
        """
        self._chunk_holding(max(int(t * self._rate_hz), 0))

    @property
    def readings_ready_s(self) -> float:
        """The world time through which the reading table is computed (0 before any)."""
        return max(self._n_rows - 1, 0) / self._rate_hz

    def measured_wrench(self, t: float) -> tuple[FloatArray, bool]:
        """What the sensor reads at ``t``: the hot path of the F/T emulators.

        Returns
        -------
        wrench : ndarray, shape (6,)
            ``(Fx, Fy, Fz, Tx, Ty, Tz)`` in N and N*m, sensor frame: the load after creep
            and gain error, plus zero offsets and drift, plus noise; clipped to the ranges
            and quantised.
        saturated : bool
            True if a channel exceeded its calibrated range (and was clipped).
        """
        x = t * self._rate_hz
        if x > 0.0:
            i = int(x)
            f = x - i
        else:
            i, f = 0, 0.0
        chunk = self._chunks.get(i >> _CHUNK_BITS)
        j = 6 * (i & _MASK)  # row i starts here, row i + 1 six items later
        if chunk is None or j + 12 > len(chunk):
            chunk = self._chunk_holding(i)
        noise = self._force_noise.row(t)
        out = [0.0] * 6
        saturated = False
        for c in range(6):
            a = chunk[j + c]
            # linear interpolation of the table, plus the noise sample
            w = a + f * (chunk[j + 6 + c] - a) + noise[c]
            limit = self._limits[c]
            if w > limit:
                w, saturated = limit, True
            elif w < -limit:
                w, saturated = -limit, True
            counts = self._counts[c]
            if counts is not None:
                w = round(w * counts) / counts
            out[c] = w
        return np.array(out), saturated

    def _table_rows(self, i: NDArray[np.int64]) -> tuple[FloatArray, FloatArray]:
        """Rows ``i`` and ``i + 1`` of the table, shape (N, 6) each."""
        with self._lock:
            self._extend_table(int(i.max()) + 1)
            chunk_of = i >> _CHUNK_BITS
            r0, r1 = np.empty((i.size, 6)), np.empty((i.size, 6))
            for c in np.unique(chunk_of).tolist():
                chunk = self._chunks.get(c)
                if chunk is None:
                    raise ValueError(
                        f"t = {c * _CHUNK / self._rate_hz!r} s is older than the history "
                        f"the world keeps (world.history_s = {self._scenario.world.history_s!r})"
                    )
                # a view of the buffer, read (copied) while the lock keeps it from growing
                table = np.frombuffer(chunk, dtype=np.float64).reshape(-1, 6)
                mask = chunk_of == c
                j = i[mask] & _MASK
                r0[mask], r1[mask] = table[j], table[j + 1]
                del table
        return r0, r1

    def measured_wrench_many(self, t: ArrayLike) -> tuple[FloatArray, BoolArray]:
        """:meth:`measured_wrench` at many times at once, with identical results.

        Parameters
        ----------
        t : array_like, shape (N,)

        Returns
        -------
        wrench : ndarray, shape (N, 6)
        saturated : ndarray of bool, shape (N,)
        """
        ts = np.atleast_1d(np.asarray(t, dtype=np.float64))
        x = ts * self._rate_hz
        positive = x > 0.0
        i = np.where(positive, np.floor(x), 0.0).astype(np.int64)
        f = np.where(positive, x - i, 0.0)
        r0, r1 = self._table_rows(i)
        w = r0 + f[:, None] * (r1 - r0) + self._force_noise.rows(ts)
        limits = np.array(self._limits)
        over = np.abs(w) > limits
        w = np.clip(w, -limits, limits)
        for c, counts in enumerate(self._counts):
            if counts is not None:
                w[:, c] = np.round(w[:, c] * counts) / counts
        return w, np.asarray(over.any(axis=1))

    def true_load_wrench(self, t: float) -> FloatArray:
        """The load on the sensor at ``t`` (payload gravity and inertia, cable, contact),
        exact, without any sensor error: shape (6,), N and N*m, sensor frame."""
        return np.asarray(self._loads(np.array([float(t)]))[0])

    def true_external_wrench(self, t: float) -> FloatArray:
        """The external contact wrench at ``t`` (zero unless the contact effect is on):
        what a perfect compensation would output; shape (6,), sensor frame."""
        contact = self._scenario.effects.contact
        if not contact.enabled:
            return np.zeros(6)
        return np.asarray(effects.contact_wrench(contact, np.array([float(t)]))[0])

    def sensor_streaming(self, t: float) -> bool:
        """False during a dropout (the sensor sends nothing); emulators check it."""
        dropouts = self._scenario.effects.dropouts
        if not dropouts.enabled:
            return True
        return not bool(effects.in_intervals(dropouts.intervals, np.array([float(t)]))[0])

    def temperature_c(self, t: float) -> float:
        """The sensor's temperature at ``t`` (deg C), as it reports it."""
        return float(effects.temperature_c(self._scenario.sensor.temperature, np.array([t]))[0])

    # ----------------------------------------------------------------------------------------
    # Pose measurements
    # ----------------------------------------------------------------------------------------

    def _pose_stamp_offset(self, stream: str) -> float:
        offset = self._scenario.effects.time_offset
        if not offset.enabled:
            return 0.0
        return offset.tracker_s if stream == "tracker" else offset.robot_s

    def _tracker_status(self, t: FloatArray) -> list[TrackerStatus]:
        tracker = self._scenario.tracker
        broken = effects.in_intervals(tracker.beam_breaks, t)
        leds = effects.in_intervals(tracker.not_enough_leds, t)
        return [
            TrackerStatus.BEAM_BROKEN
            if b
            else (TrackerStatus.NOT_ENOUGH_LEDS if n else TrackerStatus.OK)
            for b, n in zip(broken.tolist(), leds.tolist(), strict=True)
        ]

    def _tracker_poses(self, t: FloatArray) -> FloatArray:
        """Measured ``A_LT_T`` at stamps ``t`` (status not applied), shape (N, 4, 4)."""
        flange = self._true_flange(t - self._pose_stamp_offset("tracker"))
        # A_LT_T = A_LT_B A_B_F A_F_S A_S_T
        A = self._A_LT_B @ flange.poses() @ self._A_F_S @ self._A_S_T
        tracker = self._scenario.tracker
        n = self._tracker_noise.rows(t)
        distance = np.linalg.norm(A[:, :3, 3], axis=1)
        sigma_p = tracker.position_noise_m + tracker.position_noise_per_m * distance
        sigma_r = math.radians(tracker.orientation_noise_deg)
        return make_transform(
            exp_so3(n[:, 3:] * sigma_r) @ A[:, :3, :3], A[:, :3, 3] + n[:, :3] * sigma_p[:, None]
        )

    def place_reflector(self, p_S: ArrayLike | None) -> None:
        """Seat the tracker's loose reflector (a target ball) with its centre at ``p_S``
        (sensor frame, m), e.g. in a nest on the housing; None takes it off, and stationary
        3D measurements follow the T-Mac's own reflector again."""
        with self._reflector_lock:
            self._reflector_S = None if p_S is None else np.asarray(p_S, dtype=np.float64)

    def reflector_position(self, t: float) -> FloatArray | None:
        """The seated ball's centre as the tracker measures it at stamp ``t`` (tracker frame,
        m), with the tracker's position noise; None while no ball is seated.

        ``p_LT = A_LT_B A_B_F(t) A_F_S p_S`` on the true flange pose.
        """
        with self._reflector_lock:
            p_S = self._reflector_S
            if p_S is None:
                return None
            n = self._reflector_rng.standard_normal(3)
        flange = self._true_flange(np.array([float(t)]) - self._pose_stamp_offset("tracker"))
        A_LT_S = self._A_LT_B @ flange.poses()[0] @ self._A_F_S
        p = A_LT_S[:3, :3] @ p_S + A_LT_S[:3, 3]
        tracker = self._scenario.tracker
        sigma = tracker.position_noise_m + tracker.position_noise_per_m * float(np.linalg.norm(p))
        return np.asarray(p + sigma * n)

    def tracker_measurement(self, t: float) -> tuple[FloatArray | None, TrackerStatus]:
        """What the tracker reports with stamp ``t``: the T-Mac pose ``A_LT_T`` or None.

        Returns
        -------
        A_LT_T : ndarray, shape (4, 4), or None
            None unless the status is OK.
        status : TrackerStatus
        """
        return self.tracker_measurements([t])[0]

    def tracker_measurements(
        self, t: Sequence[float]
    ) -> list[tuple[FloatArray | None, TrackerStatus]]:
        """:meth:`tracker_measurement` at several stamps, in one vectorised evaluation.

        With commanded motion only the first stamp is answered (the list has one item): a
        later one may fall in a control cycle not committed yet, which an EGM command can
        still change. The emScon emulator asks for the records ahead of the one due and
        keeps what it gets (about 30 times cheaper per record than one at a time).
        """
        if isinstance(self._motion, CommandedMotion):
            t = t[:1]
        ts = np.asarray(t, dtype=np.float64)
        statuses = self._tracker_status(ts)
        ok = [s is TrackerStatus.OK for s in statuses]
        poses = self._tracker_poses(ts[ok]) if any(ok) else np.empty((0, 4, 4))
        found = iter(poses)
        return [(next(found) if good else None, s) for good, s in zip(ok, statuses, strict=True)]

    def _robot_poses(self, t: FloatArray) -> FloatArray:
        nominal = self._motion.state(t - self._pose_stamp_offset("robot"))
        n = self._robot_noise.rows(t)
        return make_transform(exp_so3(n[:, 3:]) @ nominal.R, nominal.p + n[:, :3])

    def robot_measurement(self, t: float) -> FloatArray:
        """What the robot reports with stamp ``t``: its nominal flange pose ``A_B_F`` with
        noise, shape (4, 4). Joint angles are not modelled."""
        return np.asarray(self._robot_poses(np.array([float(t)]))[0])

    # ----------------------------------------------------------------------------------------
    # Offline generation
    # ----------------------------------------------------------------------------------------

    def sample_dataset(
        self,
        end_s: float | None = None,
        *,
        start_s: float = 0.0,
        ft_rate_hz: float = 1000.0,
        tracker_rate_hz: float | None = 250.0,
        robot_rate_hz: float | None = 250.0,
    ) -> Dataset:
        """Sample the streams as the devices would, into a docs/dataset.md :class:`Dataset`.

        Stream ``s`` has rows at ``start_s + n / rate_s`` before ``end_s``, stamped on the
        world clock; F/T rows (with ``temp_c``) are left out during dropouts, tracker rows
        while the tracker has no measurement. The values equal the single-sample methods'
        at the same times. ``meta`` carries the T-Mac calibration ``A_T_S`` (known in a
        real cell) and the nominal gravity direction; ``A_F_S`` is left to be identified.

        Parameters
        ----------
        end_s : float, optional
            Default: the end of the scripted program (required for commanded motion).
        start_s : float
        ft_rate_hz : float
        tracker_rate_hz, robot_rate_hz : float or None
            None leaves the stream out (at least one is needed).

        Raises
        ------
        ValueError
            For bad times or rates, or a window older than the history the world keeps.
        """
        if end_s is None:
            end_s = self.duration_s
            if end_s is None:
                raise ValueError("end_s is required for a commanded trajectory")
        if not (math.isfinite(start_s) and math.isfinite(end_s) and end_s > start_s):
            raise ValueError(f"need finite start_s < end_s, got {start_s!r}, {end_s!r}")
        rates = {"ft": ft_rate_hz, "tracker": tracker_rate_hz, "robot": robot_rate_hz}
        for name, rate in rates.items():
            if rate is not None and not (math.isfinite(rate) and rate > 0):
                raise ValueError(f"{name}_rate_hz must be positive, got {rate!r}")
        if tracker_rate_hz is None and robot_rate_hz is None:
            raise ValueError("a dataset needs the tracker or the robot stream (or both)")
        parts: dict[str, list[FloatArray]] = {k: [] for k in ("ft", "temp", "tracker", "robot")}
        times: dict[str, list[FloatArray]] = {k: [] for k in ("ft", "tracker", "robot")}
        window = start_s
        while window < end_s:
            window_end = min(window + _DATASET_WINDOW_S, end_s)
            for name, rate in rates.items():
                if rate is None:
                    continue
                n = np.arange(
                    math.ceil((window - start_s) * rate - 1e-9),
                    math.ceil((window_end - start_s) * rate - 1e-9),
                )
                t = start_s + n / rate
                t = t[(t >= window) & (t < window_end)]
                if t.size == 0:
                    continue
                if name == "ft":
                    dropouts = self._scenario.effects.dropouts
                    if dropouts.enabled:
                        t = t[~effects.in_intervals(dropouts.intervals, t)]
                    parts["ft"].append(self.measured_wrench_many(t)[0])
                    parts["temp"].append(
                        effects.temperature_c(self._scenario.sensor.temperature, t)
                    )
                elif name == "tracker":
                    ok = np.array([s is TrackerStatus.OK for s in self._tracker_status(t)])
                    t = t[ok]
                    if t.size:
                        parts["tracker"].append(self._tracker_poses(t))
                else:
                    parts["robot"].append(self._robot_poses(t))
                times[name].append(t)
            window = window_end
        ft = ForceTorqueTable(
            np.concatenate(times["ft"]), np.concatenate(parts["ft"]), np.concatenate(parts["temp"])
        )
        tables: dict[str, PoseTable | None] = {"tracker": None, "robot": None}
        for name in ("tracker", "robot"):
            if parts[name]:
                xyz, q = pose_to_xyz_quat(np.concatenate(parts[name]))
                tables[name] = PoseTable(np.concatenate(times[name]), xyz, q)
        return Dataset(ft, tables["tracker"], tables["robot"], Meta(tmac_to_sensor=self._A_T_S))


class MonotonicWrenchSource:
    """The world's sensor on the host clock: ``wrench_at(t_s)`` with ``t_s`` a
    ``time.monotonic()`` stamp, as :class:`ftbridge.sim_devices.netft_emulator.WrenchSource`
    expects."""

    def __init__(self, world: World) -> None:
        self._world = world

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        """:meth:`World.measured_wrench` at the world time of host time ``t_s``."""
        return self._world.measured_wrench(self._world.to_world_time(t_s))

    def temperature_at(self, t_s: float) -> float:
        """:meth:`World.temperature_c` at the world time of host time ``t_s``."""
        return self._world.temperature_c(self._world.to_world_time(t_s))
