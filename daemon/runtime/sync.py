"""The sensor pose at each force/torque sample's acquisition time, from the pose streams.

:class:`PoseSynchroniser` keeps short buffers of recent tracker and robot poses, each stamped
with its acquisition time on the host clock (:mod:`ftbridge.daemon.runtime.clock`), and answers
:meth:`PoseSynchroniser.pose_at` for the acquisition time of an F/T sample:

1. Tracker (preferred): the sensor pose ``A_LT_S = A_LT_T @ A_T_S``, interpolated between the
   two samples that bracket ``t`` when both hold a pose and lie at most ``max_gap_s`` apart
   (a beam break, hidden LEDs or a dropout leave no such pair).
2. Robot (fallback): ``A_LT_S = A_LT_B @ A_B_F @ A_F_S`` through the global kinematic model,
   the prediction of :func:`ftbridge.estimator.global_model.sensor_pose_from_robot`,
   interpolated the same way and flagged ``source == "robot"``. (The product is written out
   here: the helper validates all three transforms per call, about 0.1-0.2 ms, and ``X``,
   ``Y`` were validated once in :class:`SyncFrames`.) With only the robot stream configured
   and no ``A_LT_B``, the pose frame is the robot base: ``A_B_S = A_B_F @ A_F_S`` (the
   calibration then gives the gravity direction in the base frame).
3. Neither: the pose served last, flagged ``stale`` with ``source == "none"``; never a
   silently reused pose.

A source serves ``t`` past its newest sample by at most ``max_extrapolation_s``, continuing
the motion of its last two samples (or holding the newest when they are too far apart);
such poses are flagged ``extrapolated``. A ``t`` before the oldest buffered sample is not
served by that source. Poses arrive in time order per source; a sample not newer than the
newest is dropped and counted.

Interpolation between samples 0 and 1 at ``u = (t - t_0) / (t_1 - t_0)``::

    p(u) = p_0 + u (p_1 - p_0)
    q(u) = (sin((1 - u) theta) q_0 + sin(u theta) q_1) / sin(theta)      (SLERP)

with ``q_1`` sign-flipped so that ``q_0 . q_1 >= 0`` (the shorter arc) and
``theta = 2 atan2(|q_1 - q_0|, |q_1 + q_0|)`` the angle between them as 4-vectors (accurate
for small angles, where ``acos(q_0 . q_1)`` is not). Below ``1e-6`` rad the normalised linear
blend is used, which differs from SLERP by ``O(theta^3)``. The same formula with ``u > 1``
extrapolates along the same geodesic.

Cost: :meth:`PoseSynchroniser.pose_at` runs per F/T sample (up to 7000 Hz). Each pushed
sample is turned into the sensor pose and its quaternion once, as Python floats; what else
does not depend on ``t`` is computed once per pair of samples and cached (consecutive F/T
samples fall between the same two pose samples): the aligned quaternions, ``theta`` and
``1 / sin(theta)``. Per call there remain two ``sin``, the blend, the quaternion-to-matrix
formula on floats and one ``(4, 4)`` array; a ``scipy.spatial.transform.Rotation`` or
``Slerp`` per call costs tens of microseconds.
"""

from __future__ import annotations

import bisect
import collections
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge import sample_core
from ftbridge.estimator.frames import check_transform, quaternion_from_matrix_floats
from ftbridge.estimator.global_model import GlobalModelFit

FloatArray = NDArray[np.float64]
PoseSource = Literal["tracker", "robot", "none"]
PoseFrame = Literal["tracker", "base"]
#: (w, x, y, z, px, py, pz): a sensor pose as Python floats.
PoseFloats = tuple[float, float, float, float, float, float, float]

_NS_PER_S = 1_000_000_000
_FLOAT64 = np.dtype(np.float64)
#: Strides of a C-contiguous (4, 4) float64 array.
_C_STRIDES = (32, 8)
#: Below this angle (rad) between two samples SLERP is replaced by the normalised blend.
SMALL_ANGLE_RAD = 1e-6


@dataclass(frozen=True)
class SyncConfig:
    """Tuning of the pose synchroniser.

    Parameters
    ----------
    tracker_max_gap_s, robot_max_gap_s : float
        Longest interval between two samples of a source that is interpolated across.
    max_extrapolation_s : float
        Furthest a source's pose is continued past its newest sample.
    buffer_size : int
        Samples kept per source (they must span the delay between a pose's acquisition and
        the query for the F/T sample of that time).
    """

    tracker_max_gap_s: float = 0.02
    robot_max_gap_s: float = 0.02
    max_extrapolation_s: float = 0.008
    buffer_size: int = 256

    def __post_init__(self) -> None:
        for name in ("tracker_max_gap_s", "robot_max_gap_s", "max_extrapolation_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not 0.0 <= value < math.inf:
                raise ValueError(f"{name} must be non-negative and finite, got {value!r}")
        size = self.buffer_size
        if isinstance(size, bool) or not isinstance(size, int) or size < 2:
            raise ValueError(f"buffer_size must be an integer >= 2, got {size!r}")


@dataclass(frozen=True)
class SyncFrames:
    """The calibrated transforms that turn the pose streams into the sensor pose.

    Parameters
    ----------
    A_T_S : array_like, shape (4, 4), or None
        Sensor in the T-Mac frame; set when the tracker stream is configured.
    A_F_S : array_like, shape (4, 4), or None
        Sensor in the flange frame (``X`` of the global model); set when the robot stream is
        configured.
    A_LT_B : array_like, shape (4, 4), or None
        Robot base in the tracker frame (``Y``); required with both streams (the fallback),
        optional with the robot alone (None: poses in the base frame).
    """

    A_T_S: FloatArray | None = None
    A_F_S: FloatArray | None = None
    A_LT_B: FloatArray | None = None

    def __post_init__(self) -> None:
        for name in ("A_T_S", "A_F_S", "A_LT_B"):
            value = getattr(self, name)
            if value is not None:
                transform = check_transform(value, name)
                if transform.shape != (4, 4):
                    raise ValueError(f"{name} must be one (4, 4) transform, got {transform.shape}")
                object.__setattr__(self, name, transform)
        if self.A_T_S is None and self.A_F_S is None:
            raise ValueError("configure a pose source: A_T_S (tracker) and/or A_F_S (robot)")
        if self.A_LT_B is not None and self.A_F_S is None:
            raise ValueError("A_LT_B maps robot poses and needs A_F_S (the robot stream)")
        if self.A_T_S is not None and self.A_F_S is not None and self.A_LT_B is None:
            raise ValueError(
                "with both pose streams the robot fallback needs A_LT_B (the global model); "
                "calibrate it or leave A_F_S unset for the tracker alone"
            )

    @property
    def frame(self) -> PoseFrame:
        """The pose frame: the tracker's, or the robot base for the robot alone without A_LT_B."""
        return "tracker" if self.A_T_S is not None or self.A_LT_B is not None else "base"


class SyncedPose(NamedTuple):
    """The sensor pose for one F/T sample.

    Attributes
    ----------
    t_ns : int
        The acquisition time asked for (host monotonic ns).
    A_P_S : ndarray, shape (4, 4)
        Sensor pose in the pose frame ``P`` (:attr:`frame`), metres; read-only. All NaN when
        no pose was ever available.
    R_P_S : ndarray, shape (3, 3)
        Its rotation block (a read-only view): the sensor orientation the compensator needs.
    quat_wxyz : tuple of 4 floats
        Orientation of :attr:`A_P_S`, scalar first.
    source : {"tracker", "robot", "none"}
        Where the pose came from; "none" for a stale pose.
    frame : {"tracker", "base"}
        The pose frame ``P``.
    stale : bool
        No source could serve ``t``: this is the pose served last, valid at
        :attr:`pose_time_ns`.
    extrapolated : bool
        ``t`` lay past the newest sample of the source.
    pose_time_ns : int or None
        The time the pose is for: ``t_ns`` when fresh, that of the last served pose when
        stale, None when no pose was ever served.
    age_ns : int or None
        How far the pose lies from a measurement of its source: 0 when interpolated
        between two samples around ``t_ns``; ``t_ns`` minus the newest sample's time when
        extrapolated (at most ``max_extrapolation_s``); when stale, the age the pose had
        when served plus ``t_ns`` minus :attr:`pose_time_ns`; None when no pose was ever
        served.
    """

    t_ns: int
    A_P_S: FloatArray
    R_P_S: FloatArray
    quat_wxyz: tuple[float, float, float, float]
    source: PoseSource
    frame: PoseFrame
    stale: bool
    extrapolated: bool
    pose_time_ns: int | None
    age_ns: int | None

    @property
    def position_m(self) -> FloatArray:
        """Sensor origin in the pose frame, shape (3,), metres."""
        return self.A_P_S[:3, 3]


@dataclass(frozen=True, slots=True)
class SyncCounters:
    """What the synchroniser did, for the status output.

    Attributes
    ----------
    served_tracker, served_robot : int
        Poses served from each source (interpolated or extrapolated).
    fallbacks : int
        Switches to the robot while the tracker is configured (each beam break once).
    stale : int
        Stale poses returned.
    extrapolated : int
        Poses served past a source's newest sample.
    out_of_order : int
        Pushed samples dropped for not being newer than their source's newest.
    source : {"tracker", "robot", "none"}
        Source of the latest answer ("none" before the first or when it was stale).
    """

    served_tracker: int
    served_robot: int
    fallbacks: int
    stale: int
    extrapolated: int
    out_of_order: int
    source: PoseSource


def _pose_floats(A_P_S: FloatArray) -> PoseFloats:
    (r00, r01, r02, px), (r10, r11, r12, py), (r20, r21, r22, pz), _ = A_P_S.tolist()
    w, x, y, z = quaternion_from_matrix_floats(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    return w, x, y, z, px, py, pz


class _Segment:
    """The part of the interpolation between two samples that does not depend on ``t``."""

    __slots__ = (
        "dpx",
        "dpy",
        "dpz",
        "hi_ns",
        "inv_dt",
        "inv_sin",
        "lo_ns",
        "p0x",
        "p0y",
        "p0z",
        "small",
        "t0_ns",
        "t1_ns",
        "theta",
        "w0",
        "w1",
        "x0",
        "x1",
        "y0",
        "y1",
        "z0",
        "z1",
    )

    def __init__(
        self,
        t0_ns: int,
        t1_ns: int,
        a: PoseFloats,
        b: PoseFloats,
        lo_ns: int,
        hi_ns: int,
    ) -> None:
        self.lo_ns, self.hi_ns = lo_ns, hi_ns
        self.t0_ns, self.t1_ns = t0_ns, t1_ns
        self.inv_dt = 1.0 / (t1_ns - t0_ns) if t1_ns > t0_ns else 0.0
        w0, x0, y0, z0, p0x, p0y, p0z = a
        w1, x1, y1, z1, p1x, p1y, p1z = b
        # Shorter arc: q_1 -> -q_1 when q_0 . q_1 < 0
        if w0 * w1 + x0 * x1 + y0 * y1 + z0 * z1 < 0.0:
            w1, x1, y1, z1 = -w1, -x1, -y1, -z1
        # theta = 2 atan2(|q_1 - q_0|, |q_1 + q_0|)
        diff = math.sqrt((w1 - w0) ** 2 + (x1 - x0) ** 2 + (y1 - y0) ** 2 + (z1 - z0) ** 2)
        total = math.sqrt((w1 + w0) ** 2 + (x1 + x0) ** 2 + (y1 + y0) ** 2 + (z1 + z0) ** 2)
        self.theta = 2.0 * math.atan2(diff, total)
        self.small = self.theta < SMALL_ANGLE_RAD
        self.inv_sin = 0.0 if self.small else 1.0 / math.sin(self.theta)
        self.w0, self.x0, self.y0, self.z0 = w0, x0, y0, z0
        self.w1, self.x1, self.y1, self.z1 = w1, x1, y1, z1
        self.p0x, self.p0y, self.p0z = p0x, p0y, p0z
        self.dpx, self.dpy, self.dpz = p1x - p0x, p1y - p0y, p1z - p0z

    def evaluate(self, t_ns: int) -> tuple[FloatArray, tuple[float, float, float, float]]:
        """Pose at ``t_ns``: the (4, 4) transform (read-only) and its quaternion."""
        u = (t_ns - self.t0_ns) * self.inv_dt
        if self.small:
            s0, s1 = 1.0 - u, u
        else:
            theta = self.theta
            s0 = math.sin((1.0 - u) * theta) * self.inv_sin
            s1 = math.sin(u * theta) * self.inv_sin
        w = s0 * self.w0 + s1 * self.w1
        x = s0 * self.x0 + s1 * self.x1
        y = s0 * self.y0 + s1 * self.y1
        z = s0 * self.z0 + s1 * self.z1
        if self.small:
            n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w * n, x * n, y * n, z * n
        # R(q) = [[1 - 2(y^2 + z^2), 2(xy - wz), 2(xz + wy)],
        #         [2(xy + wz), 1 - 2(x^2 + z^2), 2(yz - wx)],
        #         [2(xz - wy), 2(yz + wx), 1 - 2(x^2 + y^2)]]
        xx, yy, zz = x * x, y * y, z * z
        xy, xz, yz = x * y, x * z, y * z
        wx, wy, wz = w * x, w * y, w * z
        A = np.array(
            (
                1.0 - 2.0 * (yy + zz),
                2.0 * (xy - wz),
                2.0 * (xz + wy),
                self.p0x + u * self.dpx,
                2.0 * (xy + wz),
                1.0 - 2.0 * (xx + zz),
                2.0 * (yz - wx),
                self.p0y + u * self.dpy,
                2.0 * (xz - wy),
                2.0 * (yz + wx),
                1.0 - 2.0 * (xx + yy),
                self.p0z + u * self.dpz,
                0.0,
                0.0,
                0.0,
                1.0,
            )
        )
        A.shape = (4, 4)
        A.flags.writeable = False
        return A, (w, x, y, z)


class _PoseTrack:
    """Recent sensor poses of one source (None: a sample without a pose) and the segment
    last used."""

    def __init__(self, capacity: int, max_gap_s: float, max_extrapolation_s: float) -> None:
        self._times: collections.deque[int] = collections.deque(maxlen=capacity)
        self._poses: collections.deque[PoseFloats | None] = collections.deque(maxlen=capacity)
        self._max_gap_ns = round(max_gap_s * _NS_PER_S)
        self._max_extrapolation_ns = round(max_extrapolation_s * _NS_PER_S)
        self._segment: _Segment | None = None
        self.out_of_order = 0

    def push(self, t_ns: int, pose: PoseFloats | None) -> None:
        if self._times and t_ns <= self._times[-1]:
            self.out_of_order += 1
            return
        self._times.append(t_ns)
        self._poses.append(pose)
        segment = self._segment
        if segment is not None and segment.hi_ns > segment.t1_ns:
            self._segment = None  # it extrapolated past what is no longer the newest sample

    def segment(self, t_ns: int) -> _Segment | None:
        """The cached or a new segment covering ``t_ns``; None if this source cannot serve."""
        segment = self._segment
        if segment is not None and segment.lo_ns <= t_ns <= segment.hi_ns:
            return segment
        segment = self._find(t_ns)
        if segment is not None:
            self._segment = segment
        return segment

    def _find(self, t_ns: int) -> _Segment | None:
        times = self._times
        n = len(times)
        i = bisect.bisect_right(times, t_ns)  # times[i - 1] <= t < times[i]
        if i == 0:
            return None  # empty, or t before the oldest sample
        if i < n:
            if times[i] - times[i - 1] > self._max_gap_ns:
                return None
            return self._between(i - 1, i, times[i - 1], times[i])
        newest_ns = times[-1]
        horizon_ns = newest_ns + self._max_extrapolation_ns
        if t_ns > horizon_ns:
            return None
        if n >= 2 and newest_ns - times[-2] <= self._max_gap_ns:
            segment = self._between(n - 2, n - 1, newest_ns, horizon_ns)
            if segment is not None:
                return segment
        return self._between(n - 1, n - 1, newest_ns, horizon_ns)

    def _between(self, i0: int, i1: int, lo_ns: int, hi_ns: int) -> _Segment | None:
        a, b = self._poses[i0], self._poses[i1]
        if a is None or b is None:
            return None
        return _Segment(self._times[i0], self._times[i1], a, b, lo_ns, hi_ns)


def _nan_pose() -> FloatArray:
    A = np.full((4, 4), np.nan)
    A.flags.writeable = False
    return A


class PoseSynchroniser:
    """Sensor pose at F/T acquisition times from buffered tracker and robot poses.

    Parameters
    ----------
    frames : SyncFrames
        Which streams are configured and the calibrated transforms of each.
    config : SyncConfig, optional
    """

    def __init__(self, frames: SyncFrames, config: SyncConfig | None = None) -> None:
        self._frames = frames
        self._config = SyncConfig() if config is None else config
        c = self._config
        self._frame = frames.frame
        self._A_T_S_contiguous = frames.A_T_S is not None and frames.A_T_S.flags.c_contiguous
        core = sample_core.compiled()
        #: The compiled twin of _pose_floats for the tracker's samples, or None.
        self._core_pose_floats = None if core is None else core.pose_floats
        nan_pose = _nan_pose()
        self._last = SyncedPose(
            0,
            nan_pose,
            nan_pose[:3, :3],
            (math.nan, math.nan, math.nan, math.nan),
            "none",
            self._frame,
            True,
            False,
            None,
            None,
        )
        self._source: PoseSource = "none"
        self._served_tracker = 0
        self._served_robot = 0
        self._fallbacks = 0
        self._stale = 0
        self._extrapolated = 0
        # Each source's buffer: _PoseTrack, or with the compiled core its twin, which also
        # answers pose_at and keeps the counters (ftbridge.sample_core).
        self._tracker: _PoseTrack | None = None
        self._robot: _PoseTrack | None = None
        self._push_tracker: Callable[[int, PoseFloats | None], None] | None
        self._push_robot: Callable[[int, PoseFloats | None], None] | None
        self._core: Any = None
        if core is None:
            if frames.A_T_S is not None:
                self._tracker = _PoseTrack(
                    c.buffer_size, c.tracker_max_gap_s, c.max_extrapolation_s
                )
            if frames.A_F_S is not None:
                self._robot = _PoseTrack(c.buffer_size, c.robot_max_gap_s, c.max_extrapolation_s)
            self._push_tracker = None if self._tracker is None else self._tracker.push
            self._push_robot = None if self._robot is None else self._robot.push
        else:
            self._core = core.PoseSyncCore(
                c.buffer_size,
                None if frames.A_T_S is None else round(c.tracker_max_gap_s * _NS_PER_S),
                None if frames.A_F_S is None else round(c.robot_max_gap_s * _NS_PER_S),
                round(c.max_extrapolation_s * _NS_PER_S),
                SMALL_ANGLE_RAD,
                self._frame,
                SyncedPose,
                self._last,
            )
            self._push_tracker = None if frames.A_T_S is None else self._core.push_tracker
            self._push_robot = None if frames.A_F_S is None else self._core.push_robot
            self.pose_at = self._core.pose_at  # type: ignore[method-assign]

    @property
    def frames(self) -> SyncFrames:
        """The transforms this synchroniser applies."""
        return self._frames

    @classmethod
    def from_global_model(
        cls, model: GlobalModelFit, A_T_S: ArrayLike, config: SyncConfig | None = None
    ) -> PoseSynchroniser:
        """Both streams, with ``A_F_S`` and ``A_LT_B`` from a fitted global model."""
        frames = SyncFrames(
            A_T_S=np.asarray(A_T_S, dtype=np.float64), A_F_S=model.A_F_S, A_LT_B=model.A_LT_B
        )
        return cls(frames, config)

    @property
    def frame(self) -> PoseFrame:
        """The frame the poses are expressed in."""
        return self._frame

    def add_tracker(self, t_ns: int, A_LT_T: ArrayLike | None) -> None:
        """Buffer a tracker sample.

        Parameters
        ----------
        t_ns : int
            Its acquisition time (host monotonic ns, from its stream's clock model).
        A_LT_T : array_like, shape (4, 4), or None
            T-Mac pose in the tracker frame; None for a sample without a pose (hidden LEDs,
            invalid, beam-break event), which nothing is interpolated across.
        """
        A_T_S = self._frames.A_T_S
        push = self._push_tracker
        if push is None or A_T_S is None:
            raise ValueError("the tracker stream is not configured (SyncFrames.A_T_S is None)")
        if A_LT_T is None:
            push(t_ns, None)
            return
        A = A_LT_T  # a float64 (4, 4) ndarray as is: what _transform would return
        if not (type(A) is np.ndarray and A.dtype is _FLOAT64 and A.shape == (4, 4)):
            A = _transform(A_LT_T, "A_LT_T")
        # A_LT_S = A_LT_T A_T_S. On C-contiguous operands (strides (32, 8) for a (4, 4)
        # float64) ndarray.dot makes the BLAS call of @ (the same bits, tests/test_sync.py)
        # without the ufunc's dispatch.
        contiguous = self._A_T_S_contiguous and A.strides == _C_STRIDES
        A_LT_S = A.dot(A_T_S) if contiguous else A @ A_T_S
        core = self._core_pose_floats
        pose = None if core is None else core(A_LT_S)
        push(t_ns, _pose_floats(A_LT_S) if pose is None else pose)

    def add_robot(self, t_ns: int, A_B_F: ArrayLike) -> None:
        """Buffer a robot sample.

        Parameters
        ----------
        t_ns : int
            Its acquisition time (host monotonic ns, from its stream's clock model).
        A_B_F : array_like, shape (4, 4)
            Flange pose in the robot base frame.
        """
        A_F_S, A_LT_B = self._frames.A_F_S, self._frames.A_LT_B
        push = self._push_robot
        if push is None or A_F_S is None:
            raise ValueError("the robot stream is not configured (SyncFrames.A_F_S is None)")
        # A_B_S = A_B_F A_F_S;  A_LT_S = A_LT_B A_B_S
        A_P_S = _transform(A_B_F, "A_B_F") @ A_F_S
        if A_LT_B is not None:
            A_P_S = A_LT_B @ A_P_S
        push(t_ns, _pose_floats(A_P_S))

    def pose_at(self, t_ns: int) -> SyncedPose:
        """The sensor pose at ``t_ns``: tracker, else robot, else the last pose marked stale.

        Parameters
        ----------
        t_ns : int
            Acquisition time of the F/T sample (host monotonic ns).

        Returns
        -------
        SyncedPose
        """
        tracker = self._tracker
        if tracker is not None:
            segment = tracker.segment(t_ns)
            if segment is not None:
                self._served_tracker += 1
                return self._serve(segment, t_ns, "tracker")
        robot = self._robot
        if robot is not None:
            segment = robot.segment(t_ns)
            if segment is not None:
                if tracker is not None and self._source != "robot":
                    self._fallbacks += 1
                self._served_robot += 1
                return self._serve(segment, t_ns, "robot")
        self._stale += 1
        self._source = "none"
        last = self._last
        # age = the served pose's own age + the time since it was served for
        age_ns = (
            None
            if last.age_ns is None or last.pose_time_ns is None
            else last.age_ns + t_ns - last.pose_time_ns
        )
        return last._replace(
            t_ns=t_ns, source="none", stale=True, extrapolated=False, age_ns=age_ns
        )

    def counters(self) -> SyncCounters:
        """A snapshot of the counters."""
        if self._core is not None:
            return SyncCounters(*self._core.counters())
        out_of_order = sum(
            track.out_of_order for track in (self._tracker, self._robot) if track is not None
        )
        return SyncCounters(
            served_tracker=self._served_tracker,
            served_robot=self._served_robot,
            fallbacks=self._fallbacks,
            stale=self._stale,
            extrapolated=self._extrapolated,
            out_of_order=out_of_order,
            source=self._source,
        )

    def _serve(self, segment: _Segment, t_ns: int, source: PoseSource) -> SyncedPose:
        A, quat = segment.evaluate(t_ns)
        extrapolated = t_ns > segment.t1_ns
        if extrapolated:
            self._extrapolated += 1
        self._source = source
        # age = t - t_newest past the newest sample, 0 between two samples
        age_ns = t_ns - segment.t1_ns if extrapolated else 0
        pose = SyncedPose(
            t_ns, A, A[:3, :3], quat, source, self._frame, False, extrapolated, t_ns, age_ns
        )
        self._last = pose
        return pose


def _transform(A: ArrayLike, name: str) -> FloatArray:
    T = np.asarray(A, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) transform, got shape {T.shape}")
    return T
