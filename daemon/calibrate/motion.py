"""Moving the robot through a calibration plan over EGM position guidance, safely.

For every planned flange target :class:`MotionExecutor` streams setpoints of a quintic
(minimum-jerk) path within the speed and acceleration limits to the EGM driver
(:meth:`~ftbridge.drivers.egm.EgmDriver.set_guidance_target`, answered to every
``EgmRobot``), waits until the pose and the wrench are stationary, and collects a dwell
window. Path, with ``s(x) = 10 x^3 - 15 x^4 + 6 x^5`` and ``x = t / T``::

    p(t) = p0 + s (p1 - p0),      R(t) = R0 exp(s log(R0^T R1))

Every turn of the loop (every EGM cycle) checks, and on a failure holds the robot where it
is (target = the measured pose) and raises :class:`CalibrationAbortedError`:

- a stream fault: no ``EgmRobot``, tracker or F/T sample for ``stream_timeout_s`` with
  nothing left unread in the driver's socket (:meth:`MotionExecutor.stalled_stream`), or
  the controller's MCI state not ``RUNNING`` (EGM stopped);
- a beam break: the tracker's newest sample is not a valid 6DoF pose;
- an unexpected force (contact): at rest, the measured force differs from the gravity
  model's prediction ``F = G R_LT_S^T u + F0`` by more than ``contact_force_N``; moving,
  ``|F - F0|`` differs from ``G`` by more (:meth:`MotionExecutor._excess_force`); ``G`` and
  ``F0`` come from the prior and are refitted by least squares after every dwell;
- a limit violation: the measured flange leaves the workspace box (plus a margin), or the
  sensor moves further than twice ``max_translation_m`` (plus the margin) from its start:
  twice, because the prior frames the targets are computed with may be off by a lever
  arm before the hand-eye solve.

The excitation for the inertia (:meth:`MotionExecutor.excite`) streams the swings of an
:class:`~ftbridge.estimator.calibration_plan.Excitation` about the sensor axes at a flange
target ``A_B_F0``: ``A_B_F(t) = A_B_F0 A_F_S exp(S(theta(t))) A_F_S^-1`` (the sensor origin
stays where it is, through the prior ``A_F_S``), with the same checks; every sample is kept
at the full rate of its stream (:meth:`CellStreams.excitation_dataset`).

Stationary (settled), over the last ``settle_window_s``, split in two halves ``a``, ``b``:
``|mean_b(p) - mean_a(p)| < settle_position_m`` for the tracker position and the robot's,
``|mean_b(F) - mean_a(F)| < settle_force_N``, and the robot within ``settle_position_m``
of its target.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.runtime.run_queue import cpu_demand_s, has_runnable_thread
from ftbridge.drivers.base import DriverBase
from ftbridge.drivers.egm import EgmDriver
from ftbridge.drivers.egm_codec import MciState
from ftbridge.drivers.emscon import PoseStatus
from ftbridge.errors import FtBridgeError
from ftbridge.estimator.calibration_plan import Excitation, PlanLimits, move_duration_s
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    log_so3,
    make_transform,
    pose_to_xyz_quat,
)
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Extra room (m) on the workspace box and the translation limit before it is a violation.
LIMIT_MARGIN_M = 0.02
#: The robot has stopped after an abort when its pose over this window (s) stays within
#: these bounds (its pose noise is a few micrometres and thousandths of a degree).
STOPPED_WINDOW_S = 0.2
STOPPED_POSITION_M = 1e-4
STOPPED_ANGLE_DEG = 0.02
#: How often the contact check runs (s): it averages a longer window anyway.
CONTACT_CHECK_PERIOD_S = 0.05
#: How long the receive threads get to catch up before a silent stream counts as stalled.
STALL_GRACE_S = 0.1
#: A virtual cell whose threads ran or waited to run at least this share of a grace (summed
#: over its threads) is busy catching up on a machine that starves it, not stalled; it is
#: waited for, up to :data:`STARVED_CELL_MAX_S` in all.
BUSY_SHARE = 0.25
STARVED_CELL_MAX_S = 10.0
#: The contact check averages force and tracker pose over this newest window (s): long
#: enough to average out the jerks of a robot following streamed setpoints.
CONTACT_WINDOW_S = 0.2


class CalibrationAbortedError(FtBridgeError):
    """A calibration run stopped: the robot holds, nothing was written.

    Attributes
    ----------
    reason : str
        ``stream``, ``beam_break``, ``contact``, ``limit``, ``settle`` or ``interrupted``.
    pose_index : int
        The pose being approached or measured (0-based).
    """

    def __init__(self, reason: str, pose_index: int, detail: str) -> None:
        super().__init__(f"calibration aborted at pose {pose_index + 1} ({reason}): {detail}")
        self.reason = reason
        self.pose_index = pose_index


@dataclass(frozen=True)
class MotionSettings:
    """How the executor moves, settles, dwells and decides to abort."""

    speed_m_s: float = 0.1
    accel_m_s2: float = 0.3
    angular_speed_deg_s: float = 30.0
    angular_accel_deg_s2: float = 60.0
    settle_window_s: float = 0.5
    settle_timeout_s: float = 10.0
    settle_position_m: float = 2e-5
    settle_force_N: float = 0.3
    dwell_s: float = 2.0
    stream_timeout_s: float = 0.5
    contact_force_N: float = 25.0
    command_period_s: float = 0.01
    hold_s: float = 0.3


@dataclass(frozen=True)
class DwellRecord:
    """One static pose as measured: the means over its dwell window.

    Times are seconds since the run started (host monotonic clock).
    """

    label: str
    t_start: float
    t_end: float
    wrench: FloatArray
    wrench_std: FloatArray
    n_ft: int
    A_LT_T: FloatArray
    A_B_F: FloatArray
    n_tracker: int
    n_robot: int


@dataclass(frozen=True)
class ExcitationRecord:
    """The excitation as run: its span (seconds since the run started, host clock)."""

    t_start: float
    t_end: float
    duration_s: float


class _Series:
    """Time-stamped samples of one stream, all kept (they become the run's dataset).

    ``t`` is the host's receive time; ``device_t`` the device's own clock where it has one
    (else the receive time): a host that falls behind receives a burst late, but the
    device's times stay as they were measured.
    """

    def __init__(self) -> None:
        self.t: list[float] = []
        self.device_t: list[float] = []
        self.values: list[FloatArray] = []

    def add(self, t: float, value: FloatArray, device_ns: int | None = None) -> None:
        self.t.append(t)
        self.device_t.append(t if device_ns is None else device_ns / 1e9)
        self.values.append(value)

    def device_now(self) -> float:
        """The newest sample's device time (-inf before the first)."""
        return self.device_t[-1] if self.device_t else -math.inf

    def device_window(self, t0: float, t1: float) -> FloatArray:
        """The values with a device time in ``[t0, t1]``."""
        t = np.asarray(self.device_t)
        inside = np.flatnonzero((t >= t0) & (t <= t1))
        return np.stack([self.values[i] for i in inside]) if inside.size else np.zeros((0,))

    def newest_span(self, span_s: float) -> tuple[FloatArray, FloatArray]:
        """Device times and values of the newest ``span_s`` of the stream, on its own
        clock (searched from the end)."""
        if not self.t:
            return np.zeros(0), np.zeros((0,))
        t0 = self.device_t[-1] - span_s
        i = len(self.t)
        while i > 0 and self.device_t[i - 1] >= t0:
            i -= 1
        return np.asarray(self.device_t[i:]), np.stack(self.values[i:])

    def since(self, t0: float) -> tuple[FloatArray, FloatArray]:
        """Times and values at or after ``t0`` (searched from the end)."""
        i = len(self.t)
        while i > 0 and self.t[i - 1] >= t0:
            i -= 1
        if i == len(self.t):
            return np.zeros(0), np.zeros((0,))
        return np.asarray(self.t[i:]), np.stack(self.values[i:])

    def newest(self, n: int) -> FloatArray:
        return np.stack(self.values[-n:])

    def on_device_clock(self, t0: float, t1: float) -> tuple[FloatArray, FloatArray]:
        """The samples received in ``[t0, t1]`` (host), stamped with their device times
        moved onto the host clock, in order.

        A receive stamp carries the host's scheduling (a loaded machine delivers in bursts,
        milliseconds late), which the pose derivatives of an inertia fit turn into noise;
        the device's clock does not. Its offset is the smallest ``host - device`` in the
        span (the latency floor: loopback or a switch, well under a millisecond), so
        the streams share one timeline; over a span of seconds their rates agree to ppm.
        """
        host = np.asarray(self.t)
        inside = np.flatnonzero((host >= t0) & (host <= t1))
        if inside.size == 0:
            return np.zeros(0), np.zeros((0,))
        device = np.asarray(self.device_t)[inside]
        offset = float(np.min(host[inside] - device))
        t = device + offset
        order = np.argsort(t, kind="stable")
        t = t[order]
        keep = np.concatenate([[True], np.diff(t) > 0])
        values = np.stack([self.values[i] for i in inside[order][keep]])
        return t[keep], values


def _unread_input(driver: DriverBase[Any, Any]) -> bool:
    """True when the driver's socket holds input it has not read yet."""
    fd = driver.fileno()
    if fd is None:
        return False
    poller = select.poll()
    poller.register(fd, select.POLLIN)
    return any(events & select.POLLIN for _, events in poller.poll(0))


class CellStreams:
    """The three streams of the cell, drained from their drivers on every :meth:`poll`.

    Parameters
    ----------
    ft : DriverBase
        The F/T driver (samples with a ``wrench`` attribute).
    tracker : DriverBase
        The emScon driver (:class:`~ftbridge.drivers.emscon.TrackerSample`).
    robot : EgmDriver
    cell_pid : int, optional
        The process of a virtual cell serving all three (``ftbridge sim``), whose demand for
        a CPU tells a starved cell from a stalled stream (:meth:`MotionExecutor.stalled_stream`).
    """

    def __init__(
        self,
        ft: DriverBase[Any, Any],
        tracker: DriverBase[Any, Any],
        robot: EgmDriver,
        cell_pid: int | None = None,
    ):
        self.ft_driver, self.tracker_driver, self.robot = ft, tracker, robot
        self.cell_pid = cell_pid
        self.t0_ns = time.monotonic_ns()
        self.ft = _Series()
        self.tracker = _Series()
        self.robot_poses = _Series()
        self.tracker_status: PoseStatus | None = None
        self.last_tracker_s = -math.inf
        self.last_robot_s = -math.inf
        self.last_ft_s = -math.inf
        self.mci_state: MciState | None = None

    def now(self) -> float:
        """Seconds since the streams were opened."""
        return (time.monotonic_ns() - self.t0_ns) / 1e9

    def _t(self, host_ns: int) -> float:
        return (host_ns - self.t0_ns) / 1e9

    def poll(self) -> None:
        """Take every sample the drivers have received since the last call (those received
        before the streams were opened are left out: times start at 0)."""
        for s in self.ft_driver.drain():
            if s.host_ns < self.t0_ns:
                continue
            t = self._t(s.host_ns)
            self.ft.add(t, np.asarray(s.payload.wrench, dtype=np.float64), s.device_time_ns)
            self.last_ft_s = t
        for s in self.tracker_driver.drain():
            if s.host_ns < self.t0_ns:
                continue
            t = self._t(s.host_ns)
            self.tracker_status = s.payload.status
            self.last_tracker_s = t
            if s.payload.status is PoseStatus.OK and s.payload.A_LT_T is not None:
                self.tracker.add(t, s.payload.A_LT_T, s.device_time_ns)
        for s in self.robot.drain():
            if s.host_ns < self.t0_ns:
                continue
            t = self._t(s.host_ns)
            self.robot_poses.add(t, s.payload.A_B_F, s.device_time_ns)
            self.mci_state = s.payload.message.mci_state
            self.last_robot_s = t

    def wait_for_all(self, timeout_s: float) -> None:
        """Wait until every stream has delivered (a valid tracker pose included)."""
        deadline = self.now() + timeout_s
        while self.now() < deadline:
            self.poll()
            if self.ft.t and self.tracker.t and self.robot_poses.t:
                return
            time.sleep(0.01)
        missing = [
            name for name, series in (("F/T", self.ft), ("tracker", self.tracker)) if not series.t
        ]
        if not self.robot_poses.t:
            missing.append("robot (EGM)")
        raise CalibrationAbortedError(
            "stream", 0, f"no samples from {', '.join(missing)} within {timeout_s:g} s"
        )

    def wait_for_guidance(self, timeout_s: float, out: TextIO) -> None:
        """Wait until the controller runs position guidance (MCI ``RUNNING``: RAPID is in
        ``EGMRunPose``), saying so once if it does not yet."""
        deadline = self.now() + timeout_s
        said = False
        while self.now() < deadline:
            self.poll()
            if self.mci_state is MciState.RUNNING:
                return
            if not said:
                print("waiting for EGM position guidance (start EGMRunPose in RAPID)", file=out)
                said = True
            time.sleep(0.01)
        state = self.mci_state.name if self.mci_state is not None else "unknown"
        raise CalibrationAbortedError(
            "stream",
            0,
            f"EGM position guidance did not start within {timeout_s:g} s (MCI {state}); "
            "run EGMRunPose in RAPID (a controller in ERROR needs its EGM session restarted)",
        )

    def dataset(self, A_T_S: FloatArray) -> Dataset:
        """Everything received, as a docs/dataset.md session (times since the start)."""
        t_ft, w = _ascending(self.ft)
        ft = ForceTorqueTable(t_ft, w)
        tables = []
        for series in (self.tracker, self.robot_poses):
            t, A = _ascending(series)
            xyz, q = pose_to_xyz_quat(A)
            tables.append(PoseTable(t, xyz, q))
        return Dataset(ft, tables[0], tables[1], Meta(tmac_to_sensor=A_T_S))

    def excitation_dataset(self, record: ExcitationRecord, A_T_S: FloatArray) -> Dataset:
        """The excitation's samples, every stream on its device clock
        (:meth:`_Series.on_device_clock`), as a docs/dataset.md session."""
        t0, t1 = record.t_start, record.t_end
        t_ft, w = self.ft.on_device_clock(t0, t1)
        t_tr, A_tr = self.tracker.on_device_clock(t0, t1)
        t_rb, A_rb = self.robot_poses.on_device_clock(t0, t1)
        return Dataset(
            ForceTorqueTable(t_ft, w),
            _pose_table(t_tr, A_tr),
            _pose_table(t_rb, A_rb),
            Meta(tmac_to_sensor=A_T_S),
        )


def _pose_table(t: FloatArray, A: FloatArray) -> PoseTable:
    xyz, q = pose_to_xyz_quat(A)
    return PoseTable(t, xyz, q)


def _ascending(series: _Series) -> tuple[FloatArray, FloatArray]:
    """A series in the order of its host stamps, samples of a repeated stamp left out
    (docs/dataset.md times must ascend strictly). The stamps need not come in order: a UDP
    driver stamps a datagram with its kernel arrival time, or with its read time when the
    kernel's stamp cannot be used, so a late read can precede an earlier arrival."""
    t = np.asarray(series.t)
    order = np.argsort(t, kind="stable")
    t = t[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], np.stack(series.values)[order][keep]


@dataclass
class GravityCheck:
    """The gravity model of the contact check: ``F = G R^T u + F0`` (sensor frame).

    Refitted after every dwell by least squares on ``(G, F0)``:
    ``[R_j^T u, I] (G, F0) = F_j`` stacked over the dwells, once there are 3.
    """

    weight_N: float
    F0_N: FloatArray
    gravity_dir: FloatArray
    _R: list[FloatArray] = field(default_factory=list)
    _F: list[FloatArray] = field(default_factory=list)

    @classmethod
    def from_payload(cls, payload: PayloadParams) -> GravityCheck:
        u = payload.gravity_dir / np.linalg.norm(payload.gravity_dir)
        return cls(payload.weight_N, payload.F0_N.copy(), u)

    def predicted(self, R_LT_S: FloatArray) -> FloatArray:
        return np.asarray(self.weight_N * (R_LT_S.T @ self.gravity_dir) + self.F0_N)

    def add_dwell(self, R_LT_S: FloatArray, force: FloatArray) -> None:
        self._R.append(R_LT_S)
        self._F.append(force)
        if len(self._R) < 3:
            return
        rows = [
            np.concatenate([(R.T @ self.gravity_dir)[:, None], np.eye(3)], axis=1) for R in self._R
        ]
        sol, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(self._F), rcond=None)
        if sol[0] > 0:
            self.weight_N, self.F0_N = float(sol[0]), sol[1:]


def _mean_pose(A: FloatArray) -> FloatArray:
    """Mean of poses: mean position, rotation mean by one tangent step from the first."""
    R0 = A[0, :3, :3]
    mean_rotvec = np.mean(log_so3(R0.T @ A[:, :3, :3]), axis=0)
    return make_transform(R0 @ exp_so3(mean_rotvec), np.mean(A[:, :3, 3], axis=0))


class MotionExecutor:
    """Visits flange targets one by one: move, settle, dwell; aborts safely.

    Parameters
    ----------
    streams : CellStreams
        Started drivers, every stream delivering.
    settings : MotionSettings
    limits : PlanLimits
        The workspace box and the translation limit that are enforced.
    A_T_S : ndarray (4, 4)
        The T-Mac calibration (tracker pose -> sensor pose).
    gravity : GravityCheck
        The contact check's model.
    progress : callable
        Gets one line per event (``pose 3/12: moving``...).
    """

    def __init__(
        self,
        streams: CellStreams,
        settings: MotionSettings,
        limits: PlanLimits,
        A_T_S: FloatArray,
        gravity: GravityCheck,
        progress: Callable[[str], None],
    ) -> None:
        self._s = streams
        self._settings = settings
        self._limits = limits
        self._A_T_S = A_T_S
        self._gravity = gravity
        self._progress = progress
        streams.poll()
        self._setpoint = streams.robot_poses.values[-1].copy()
        self._p_S_start = (streams.tracker.values[-1] @ A_T_S)[:3, 3]
        self.motion_s = 0.0
        #: Time spent waiting for a virtual cell the machine starved (s, over the run).
        self.starved_s = 0.0
        self._last_contact_check_s = -math.inf

    # --- checks ------------------------------------------------------------------------

    def abort(self, reason: str, index: int, detail: str) -> CalibrationAbortedError:
        """Hold where the robot is until it has stopped, then return the exception to raise.

        The target becomes the newest measured pose; the robot brakes onto it. The hold
        lasts at least ``hold_s`` and until the robot's pose over the last
        :data:`STOPPED_WINDOW_S` stays within :data:`STOPPED_POSITION_M` and
        :data:`STOPPED_ANGLE_DEG` (at most ``settle_timeout_s``; without robot samples,
        as after an EGM stall, ``hold_s``).
        """
        s, c = self._s, self._settings
        if s.robot_poses.values:
            s.robot.set_guidance_target(s.robot_poses.values[-1])
        start = s.now()
        while s.now() - start < c.settle_timeout_s:
            time.sleep(c.command_period_s)
            s.poll()
            if s.now() - start < c.hold_s:
                continue
            t, A = s.robot_poses.since(s.now() - STOPPED_WINDOW_S)
            if t.size < 2:
                break  # no robot stream: nothing more to watch
            spread_m = float(np.max(np.linalg.norm(A[:, :3, 3] - A[-1, :3, 3], axis=1)))
            spread_rad = float(
                np.max(np.linalg.norm(log_so3(A[-1, :3, :3].T @ A[:, :3, :3]), axis=1))
            )
            if spread_m < STOPPED_POSITION_M and math.degrees(spread_rad) < STOPPED_ANGLE_DEG:
                break
        return CalibrationAbortedError(reason, index, detail)

    def check(self, index: int, moving: bool = False) -> None:
        """Abort on a stream fault, beam break, contact or limit violation.

        ``moving``: the robot is on its way (the contact check then ignores the orientation).
        """
        s = self._s
        s.poll()
        self._check_beam(index)
        stalled = self.stalled_stream()
        self._check_beam(index)  # it may have come while the streams were waited for
        if stalled is not None:
            name, silent_s = stalled
            raise self.abort(
                "stream", index, f"no {name} sample for {silent_s:.2f} s (stream stalled)"
            )
        if s.mci_state is not MciState.RUNNING:
            state = s.mci_state.name if s.mci_state is not None else "unknown"
            raise self.abort("stream", index, f"EGM position guidance not running (MCI {state})")
        A_LT_S = s.tracker.values[-1] @ self._A_T_S
        now = s.now()
        if now - self._last_contact_check_s >= CONTACT_CHECK_PERIOD_S:
            self._last_contact_check_s = now
            self._check_contact(index, moving)
        p_F = s.robot_poses.values[-1][:3, 3]

        lo = np.asarray(self._limits.workspace_min_m) - LIMIT_MARGIN_M
        hi = np.asarray(self._limits.workspace_max_m) + LIMIT_MARGIN_M
        if np.any(p_F < lo) or np.any(p_F > hi):
            raise self.abort("limit", index, f"flange at {p_F.round(4)} m left the workspace box")
        moved = float(np.linalg.norm(A_LT_S[:3, 3] - self._p_S_start))
        if moved > 2.0 * self._limits.max_translation_m + LIMIT_MARGIN_M:
            raise self.abort(
                "limit", index, f"sensor {moved * 1e3:.1f} mm from its start (limit exceeded)"
            )

    def _check_beam(self, index: int) -> None:
        status = self._s.tracker_status
        if status is not PoseStatus.OK:  # a beam break ends the stream: say so first
            raise self.abort("beam_break", index, f"tracker reports {status}: no valid T-Mac pose")

    def stalled_stream(self) -> tuple[str, float] | None:
        """The first stream silent for over ``stream_timeout_s`` that has stalled, and for
        how long (s); None when every stream delivers.

        Silence alone is not a stall: a process the busy machine did not run for a while
        finds its samples waiting in the sockets when it runs again, and its main thread may
        look before the receive threads have read them. A silent stream with input unread in
        its socket is late, not stalled; one still silent with an empty socket after
        :data:`STALL_GRACE_S` for the receive threads has stalled -- unless the virtual cell
        sending it (``cell_pid``) spent the grace running or waiting to run
        (:data:`BUSY_SHARE`, :func:`~ftbridge.daemon.runtime.run_queue.cpu_demand_s`), or has a
        thread waiting for a CPU at its end
        (:func:`~ftbridge.daemon.runtime.run_queue.has_runnable_thread`): then it is
        catching up on a machine too busy to run it in real time, and the run waits for it,
        up to :data:`STARVED_CELL_MAX_S`. A cell that is stopped, or blocked, demands no
        CPU: its silence is a stall at once. (A virtual cell that runs but stops one stream
        is told only after the bound.)
        """
        s = self._s
        give_up_s = s.now() + STARVED_CELL_MAX_S
        while self._silent():
            before_s = cpu_demand_s(s.cell_pid) if s.cell_pid is not None else None
            time.sleep(STALL_GRACE_S)
            silent = self._silent()
            if not silent:
                return None
            after_s = cpu_demand_s(s.cell_pid) if s.cell_pid is not None else None
            busy = (
                before_s is not None
                and after_s is not None
                and after_s - before_s >= BUSY_SHARE * STALL_GRACE_S
            ) or (s.cell_pid is not None and has_runnable_thread(s.cell_pid))
            if not busy or s.now() > give_up_s:
                return silent[0]
            self.starved_s += STALL_GRACE_S
        return None

    def _silent(self) -> list[tuple[str, float]]:
        """The streams silent for over ``stream_timeout_s`` with nothing unread, and for
        how long (s), after taking what the drivers hold."""
        s, timeout_s = self._s, self._settings.stream_timeout_s
        s.poll()
        now = s.now()
        return [
            (name, now - last)
            for name, last, driver in (
                ("EGM (robot)", s.last_robot_s, s.robot),
                ("tracker", s.last_tracker_s, s.tracker_driver),
                ("F/T", s.last_ft_s, s.ft_driver),
            )
            if now - last > timeout_s and not _unread_input(driver)
        ]

    def _check_contact(self, index: int, moving: bool) -> None:
        excess = self._excess_force(moving)
        limit = self._settings.contact_force_N
        if excess > limit:
            raise self.abort(
                "contact",
                index,
                f"unexpected force of {excess:.1f} N beyond the payload's gravity "
                f"(limit {limit:g} N)",
            )

    def _excess_force(self, moving: bool) -> float:
        """How far the force is from the gravity model, over the newest
        :data:`CONTACT_WINDOW_S` (means of force and tracker pose over one window).

        At rest: ``|F - (G R^T u + F0)|``. Moving: ``| |F - F0| - G |``, which needs no
        orientation, so a pose stream delivered late (host receive stamps of a starved
        process) cannot fake a contact; it sees a contact along gravity fully and one
        across it only in second order, until the robot stops.
        """
        s, g = self._s, self._gravity
        t_end = min(s.ft.t[-1], s.tracker.t[-1])
        t0 = t_end - CONTACT_WINDOW_S
        t_ft, w = s.ft.since(t0)
        w = w[t_ft <= t_end]
        if w.shape[0] == 0:
            w = s.ft.newest(1)
        force = np.mean(w[:, :3], axis=0)
        if moving:
            return abs(float(np.linalg.norm(force - g.F0_N)) - g.weight_N)
        t_tr, A = s.tracker.since(t0)
        A = A[t_tr <= t_end]
        if A.shape[0] == 0:
            A = s.tracker.newest(1)
        R = _mean_pose(A)[:3, :3] @ self._A_T_S[:3, :3]
        return float(np.linalg.norm(force - g.predicted(R)))

    # --- one pose ----------------------------------------------------------------------

    def visit(self, index: int, label: str, target: FloatArray, n_poses: int) -> DwellRecord:
        """Move to ``target``, settle, dwell; the dwell's means."""
        c, s = self._settings, self._s
        start = self._setpoint
        T = move_duration_s(
            start,
            target,
            speed_m_s=c.speed_m_s,
            accel_m_s2=c.accel_m_s2,
            angular_speed_deg_s=c.angular_speed_deg_s,
            angular_accel_deg_s2=c.angular_accel_deg_s2,
        )
        self._progress(f"pose {index + 1}/{n_poses} {label}: moving ({T:.1f} s)")
        phi = log_so3(start[:3, :3].T @ target[:3, :3])
        dp = target[:3, 3] - start[:3, 3]
        t0 = s.now()
        while True:
            x = (s.now() - t0) / T
            u = min(x, 1.0)
            sx = u**3 * (10.0 + u * (-15.0 + 6.0 * u))  # s(x) = 10 x^3 - 15 x^4 + 6 x^5
            # p = p0 + s (p1 - p0),  R = R0 exp(s phi)
            self._setpoint = make_transform(
                start[:3, :3] @ exp_so3(sx * phi), start[:3, 3] + sx * dp
            )
            s.robot.set_guidance_target(self._setpoint)
            self.check(index, moving=True)
            if x >= 1.0:
                break
            time.sleep(c.command_period_s)
        self._setpoint = target
        s.robot.set_guidance_target(target)
        self._progress(f"pose {index + 1}/{n_poses} {label}: settling")
        settle_start = s.now()
        starved_before_s = self.starved_s
        while not self._settled(target):
            # waits for a starved virtual cell do not count against the settling time
            if s.now() - settle_start - (self.starved_s - starved_before_s) > c.settle_timeout_s:
                raise self.abort(
                    "settle",
                    index,
                    f"pose and wrench not stationary after {c.settle_timeout_s:g} s",
                )
            time.sleep(c.command_period_s)
            self.check(index, moving=True)  # it may still be coming to rest
        dwell_start = s.now()
        self.motion_s += dwell_start - t0
        # the dwell is dwell_s of every stream's own clock from its newest sample now: a
        # host that falls behind makes it last longer, never hold fewer samples
        streams = (s.ft, s.tracker, s.robot_poses)
        starts = [series.device_now() for series in streams]
        while any(
            series.device_now() < start + c.dwell_s
            for series, start in zip(streams, starts, strict=True)
        ):
            time.sleep(c.command_period_s)
            self.check(index)
        dwell_end = s.now()
        self.motion_s += dwell_end - dwell_start
        ft, tracker, robot = (
            series.device_window(start, start + c.dwell_s)
            for series, start in zip(streams, starts, strict=True)
        )
        record = self._record(label, dwell_start, dwell_end, ft, tracker, robot)
        self._gravity.add_dwell((record.A_LT_T @ self._A_T_S)[:3, :3], record.wrench[:3])
        return record

    def excite(
        self,
        index: int,
        label: str,
        target: FloatArray,
        excitation: Excitation,
        A_F_S: FloatArray,
    ) -> ExcitationRecord:
        """Run the excitation's swings about the sensor axes at ``target`` (where the robot
        stands, settled), then settle there again (module docstring)."""
        c, s = self._settings, self._s
        X, X_inv = A_F_S, invert(A_F_S)
        self._progress(
            f"pose {index + 1} {label}: excitation for the inertia ({excitation.duration_s:.1f} s)"
        )
        t0 = s.now()
        while True:
            tau = s.now() - t0
            turn = make_transform(exp_so3(excitation.rotation_vector(tau)), np.zeros(3))
            # A_B_F = A_B_F0 A_F_S exp(S(theta)) A_F_S^-1: a turn about the sensor origin
            self._setpoint = target @ X @ turn @ X_inv
            s.robot.set_guidance_target(self._setpoint)
            self.check(index, moving=True)
            if tau >= excitation.duration_s:
                break
            time.sleep(c.command_period_s)
        self._setpoint = target
        s.robot.set_guidance_target(target)
        settle_start = s.now()
        starved_before_s = self.starved_s
        while not self._settled(target):
            if s.now() - settle_start - (self.starved_s - starved_before_s) > c.settle_timeout_s:
                raise self.abort(
                    "settle", index, f"not stationary {c.settle_timeout_s:g} s after the excitation"
                )
            time.sleep(c.command_period_s)
            self.check(index, moving=True)
        t1 = s.now()
        self.motion_s += t1 - t0
        return ExcitationRecord(t0, t1, t1 - t0)

    def _settled(self, target: FloatArray) -> bool:
        """Whether the newest ``settle_window_s`` of every stream, each on its own clock,
        is stationary (a host that fell behind judges the data as measured, not as it
        arrived in bursts), and the robot at its target."""
        c, s = self._settings, self._s
        robot = np.zeros((0,))
        for series in (s.tracker, s.robot_poses, s.ft):
            t, v = series.newest_span(c.settle_window_s)
            if t.size < 4 or t[0] > t[-1] - 0.9 * c.settle_window_s:
                return False
            mid = t[-1] - c.settle_window_s / 2.0
            first, second = v[t < mid], v[t >= mid]
            if first.size == 0 or second.size == 0:
                return False
            if series is s.robot_poses:
                robot = second
            if v.ndim == 3:
                change = np.linalg.norm(second[:, :3, 3].mean(0) - first[:, :3, 3].mean(0))
                if change > c.settle_position_m:
                    return False
            elif np.linalg.norm(second[:, :3].mean(0) - first[:, :3].mean(0)) > c.settle_force_N:
                return False
        # robot within its position tolerance of the target (its own pose noise averaged)
        return bool(
            np.linalg.norm(robot[:, :3, 3].mean(0) - target[:3, 3]) < 10.0 * c.settle_position_m
        )

    def _record(
        self,
        label: str,
        t_start: float,
        t_end: float,
        w: FloatArray,
        tracker: FloatArray,
        robot: FloatArray,
    ) -> DwellRecord:
        return DwellRecord(
            label=label,
            t_start=t_start,
            t_end=t_end,
            wrench=w.mean(axis=0),
            wrench_std=w.std(axis=0),
            n_ft=int(w.shape[0]),
            A_LT_T=_mean_pose(tracker),
            A_B_F=_mean_pose(robot),
            n_tracker=int(tracker.shape[0]),
            n_robot=int(robot.shape[0]),
        )

    def finish(self) -> None:
        """Stop answering EGM with targets (the RAPID side ends the guidance)."""
        self._s.robot.set_guidance_target(None)
