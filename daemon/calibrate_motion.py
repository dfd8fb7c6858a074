"""Moving the robot through a calibration plan over EGM position guidance, safely.

For every planned flange target :class:`MotionExecutor` streams setpoints of a quintic
(minimum-jerk) path within the speed and acceleration limits to the EGM driver
(:meth:`~ftbridge.drivers.egm.EgmDriver.set_guidance_target`, answered to every
``EgmRobot``), waits until the pose and the wrench are stationary, and collects a dwell
window. Path, with ``s(x) = 10 x^3 - 15 x^4 + 6 x^5`` and ``x = t / T``::

    p(t) = p0 + s (p1 - p0),      R(t) = R0 exp(s log(R0^T R1))

Every turn of the loop (every EGM cycle) checks, and on a failure holds the robot where it
is (target = the measured pose) and raises :class:`CalibrationAbortedError`:

- a stream fault: no ``EgmRobot``, tracker or F/T sample for ``stream_timeout_s``, or the
  controller's MCI state not ``RUNNING`` (EGM stopped);
- a beam break: the tracker's newest sample is not a valid 6DoF pose;
- an unexpected force (contact): at rest, the measured force differs from the gravity
  model's prediction ``F = G R_LT_S^T u + F0`` by more than ``contact_force_N``; moving,
  ``|F - F0|`` differs from ``G`` by more (:meth:`MotionExecutor._excess_force`); ``G`` and
  ``F0`` come from the prior and are refitted by least squares after every dwell;
- a limit violation: the measured flange leaves the workspace box (plus a margin), or the
  sensor moves further than twice ``max_translation_m`` (plus the margin) from its start:
  twice, because the prior frames the targets are computed with may be off by a lever
  arm before the hand-eye solve.

Stationary (settled), over the last ``settle_window_s``, split in two halves ``a``, ``b``:
``|mean_b(p) - mean_a(p)| < settle_position_m`` for the tracker position and the robot's,
``|mean_b(F) - mean_a(F)| < settle_force_N``, and the robot within ``settle_position_m``
of its target.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverBase
from ftbridge.drivers.egm import EgmDriver
from ftbridge.drivers.egm_codec import MciState
from ftbridge.drivers.emscon import PoseStatus
from ftbridge.errors import FtBridgeError
from ftbridge.estimator.calibration_plan import PlanLimits, move_duration_s
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.frames import exp_so3, log_so3, make_transform, pose_to_xyz_quat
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


class _Series:
    """Time-stamped samples of one stream, all kept (they become the run's dataset)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.values: list[FloatArray] = []

    def add(self, t: float, value: FloatArray) -> None:
        self.t.append(t)
        self.values.append(value)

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


class CellStreams:
    """The three streams of the cell, drained from their drivers on every :meth:`poll`.

    Parameters
    ----------
    ft : DriverBase
        The F/T driver (samples with a ``wrench`` attribute).
    tracker : DriverBase
        The emScon driver (:class:`~ftbridge.drivers.emscon.TrackerSample`).
    robot : EgmDriver
    """

    def __init__(self, ft: DriverBase[Any, Any], tracker: DriverBase[Any, Any], robot: EgmDriver):
        self.ft_driver, self.tracker_driver, self.robot = ft, tracker, robot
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
            self.ft.add(t, np.asarray(s.payload.wrench, dtype=np.float64))
            self.last_ft_s = t
        for s in self.tracker_driver.drain():
            if s.host_ns < self.t0_ns:
                continue
            t = self._t(s.host_ns)
            self.tracker_status = s.payload.status
            self.last_tracker_s = t
            if s.payload.status is PoseStatus.OK and s.payload.A_LT_T is not None:
                self.tracker.add(t, s.payload.A_LT_T)
        for s in self.robot.drain():
            if s.host_ns < self.t0_ns:
                continue
            t = self._t(s.host_ns)
            self.robot_poses.add(t, s.payload.A_B_F)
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


def _ascending(series: _Series) -> tuple[FloatArray, FloatArray]:
    """A series with samples of a repeated host stamp left out (one read delivered
    several; docs/dataset.md times must ascend strictly)."""
    t = np.asarray(series.t)
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], np.stack(series.values)[keep]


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
        s, c = self._s, self._settings
        s.poll()
        now = s.now()
        if s.tracker_status is not PoseStatus.OK:  # a beam break ends the stream: say so first
            raise self.abort(
                "beam_break", index, f"tracker reports {s.tracker_status}: no valid T-Mac pose"
            )
        for name, last in (
            ("EGM (robot)", s.last_robot_s),
            ("tracker", s.last_tracker_s),
            ("F/T", s.last_ft_s),
        ):
            if now - last > c.stream_timeout_s:
                raise self.abort(
                    "stream", index, f"no {name} sample for {now - last:.2f} s (stream stalled)"
                )
        if s.mci_state is not MciState.RUNNING:
            state = s.mci_state.name if s.mci_state is not None else "unknown"
            raise self.abort("stream", index, f"EGM position guidance not running (MCI {state})")
        A_LT_S = s.tracker.values[-1] @ self._A_T_S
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
        while not self._settled(target):
            if s.now() - settle_start > c.settle_timeout_s:
                raise self.abort(
                    "settle",
                    index,
                    f"pose and wrench not stationary after {c.settle_timeout_s:g} s",
                )
            time.sleep(c.command_period_s)
            self.check(index, moving=True)  # it may still be coming to rest
        dwell_start = s.now()
        self.motion_s += dwell_start - t0
        while s.now() - dwell_start < c.dwell_s:
            time.sleep(c.command_period_s)
            self.check(index)
        dwell_end = s.now()
        self.motion_s += dwell_end - dwell_start
        record = self._record(label, dwell_start, dwell_end)
        self._gravity.add_dwell((record.A_LT_T @ self._A_T_S)[:3, :3], record.wrench[:3])
        return record

    def _settled(self, target: FloatArray) -> bool:
        c, s = self._settings, self._s
        t0 = s.now() - c.settle_window_s
        mid = t0 + c.settle_window_s / 2.0
        for series in (s.tracker, s.robot_poses, s.ft):
            t, v = series.since(t0)
            if t.size < 4 or t[0] > t0 + 0.1 * c.settle_window_s:
                return False
            first, second = v[t < mid], v[t >= mid]
            if first.size == 0 or second.size == 0:
                return False
            if v.ndim == 3:
                change = np.linalg.norm(second[:, :3, 3].mean(0) - first[:, :3, 3].mean(0))
                if change > c.settle_position_m:
                    return False
            elif np.linalg.norm(second[:, :3].mean(0) - first[:, :3].mean(0)) > c.settle_force_N:
                return False
        # robot within its position tolerance of the target (its own pose noise averaged)
        _, robot = s.robot_poses.since(mid)
        return bool(
            np.linalg.norm(robot[:, :3, 3].mean(0) - target[:3, 3]) < 10.0 * c.settle_position_m
        )

    def _record(self, label: str, t_start: float, t_end: float) -> DwellRecord:
        s = self._s
        _, w = s.ft.since(t_start)
        _, tracker = s.tracker.since(t_start)
        _, robot = s.robot_poses.since(t_start)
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
