"""Outputs for force control: the unfiltered compensated wrench, the wrench at the tool
point, the sensor pose at every sample, and the calibration's bound on the compensation.

Everything here is the load the environment exerts on the tool (the payload's weight and
the sensor's offsets removed; the pipeline's ``wrench/compensated`` convention):

========================================  ==========================  =====================
topic                                     reference point, axes       ``frame``
========================================  ==========================  =====================
``wrench/compensated``                    sensor origin, sensor       ``sensor``
``wrench/compensated_unfiltered``         sensor origin, sensor       ``sensor``
``wrench/tcp``, ``wrench/tcp_unfiltered``  the TCP, ``tcp_axes``        ``tcp``, ``tcp@base`` ...
========================================  ==========================  =====================

``*_unfiltered`` is each raw sample minus offsets and gravity at that sample's pose, before
the Kalman filter: no filter lag, the sensor's full noise (a force loop filters it itself).
The TCP wrench is ``F_tcp = R_X_S F``, ``M_tcp = R_X_S (M - r x F)`` with ``r`` the TCP's
position in the sensor frame and ``R_X_S`` the sensor's orientation in the axes X
(:mod:`ftbridge.estimator.tool_point`): the tool's, the sensor's, the tracker's
(``R_LT_S``, the pose) or the robot base's (``R_B_S = R_LT_B^T R_LT_S`` with the
calibration's tracker -> base transform, or the pose itself when it is in the base frame).
Axes the calibration cannot reach (the base without ``tracker_to_base``, the tracker from a
robot-only pose) are not served: those samples are counted (``tcp_unserved``) and the
status's ``tcp_frame`` is empty.

While the pose is stale the pipeline holds its compensated estimate; the unfiltered one is
held the same way (the last sample's, flagged ``pose_stale``). ``filter_settling`` is not
set on the unfiltered topics (no filter is involved).

``pose/sensor_full`` is the sensor pose at every F/T sample. These topics are built only
while a subscriber matches (the sink's ``wants``) and are not recorded: a recording keeps
the inputs, from which a replay makes them again.

The bound (:mod:`ftbridge.estimator.uncertainty`): ``C_w = J_w Sigma J_w^T`` at the sample's
orientation from the calibration's ``payload_covariance``; about the TCP in the axes X
``C = T C_w T^T`` (:func:`~ftbridge.estimator.tool_point.transport_matrix`). The filter
passes a static error unchanged, so the same bound holds for the filtered and the
unfiltered wrench; the sensor noise is not in it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import ControlSection
from ftbridge.daemon.runtime.sync import PoseFrame, SyncedPose
from ftbridge.daemon.wire.messages import (
    Flag,
    Message,
    PoseSource,
    SensorPose,
    WrenchSample,
    require_finite,
)
from ftbridge.daemon.wire.topics import (
    TOPIC_POSE_SENSOR_FULL,
    TOPIC_WRENCH_COMPENSATED_UNFILTERED,
    TOPIC_WRENCH_TCP,
    TOPIC_WRENCH_TCP_UNFILTERED,
)
from ftbridge.estimator.frames import quat_wxyz_to_matrix
from ftbridge.estimator.rest import RestSettings
from ftbridge.estimator.tool_point import ToolPoint, transport_matrix, wrench_at_tool
from ftbridge.estimator.uncertainty import CompensationUncertainty

FloatArray = NDArray[np.float64]

TcpAxes = Literal["tool", "sensor", "tracker", "base"]

_NOT_FILTERED = frozenset({Flag.FILTER_SETTLING})
#: What a pose message (``pose/sensor``, ``pose/sensor_full``) carries of its sample's
#: flags: the pose's own state, and a clock that has not settled (the pose may have been
#: taken for the wrong time: a burst of backlogged records maps onto its receipt until the
#: clock model settles).
POSE_FLAGS = frozenset({Flag.POSE_STALE, Flag.POSE_EXTRAPOLATED, Flag.TIME_UNCERTAIN})

#: A one-sigma bound as published: (force, torque), three components each.
Sigma = tuple[tuple[float, ...], tuple[float, ...]]


class _Sink(Protocol):
    def publish(self, topic: str, sample: Message) -> None: ...

    def wants(self, topic: str) -> bool: ...


@dataclass(frozen=True)
class ControlSettings:
    """The ``[control]`` section as the pipeline uses it."""

    tool: ToolPoint = field(default_factory=ToolPoint)
    axes: TcpAxes = "tool"
    uncertainty_per_sample: bool = False
    #: When the per-sample bound goes out (at rest only).
    rest: RestSettings = field(default_factory=RestSettings)

    @classmethod
    def from_section(cls, section: ControlSection) -> ControlSettings:
        """From the configuration's ``[control]``."""
        q = np.asarray(section.tcp_quat_wxyz, dtype=np.float64)
        tool = ToolPoint(
            np.asarray(section.tcp_position_m), quat_wxyz_to_matrix(q / np.linalg.norm(q))
        )
        return cls(tool, section.tcp_axes, section.uncertainty_per_sample, section.rest())


def tcp_axes_rotation(
    axes: TcpAxes, tool: ToolPoint, pose_frame: PoseFrame | None, A_LT_B: FloatArray | None
) -> tuple[FloatArray | None, bool]:
    """How to rotate a sensor-frame vector into ``axes``.

    Returns
    -------
    R : ndarray (3, 3) or None
        ``R_X_S`` itself (tool, sensor axes), or ``R_X_P`` to multiply with the pose's
        ``R_P_S`` (tracker, base axes); None when the calibration cannot reach ``axes``.
    per_pose : bool
        Whether ``R`` is to be multiplied with ``R_P_S``.
    """
    if axes == "tool":
        return tool.R_S_TCP.T.copy(), False
    if axes == "sensor":
        return np.eye(3), False
    if pose_frame is None:
        return None, True
    if axes == pose_frame:
        return np.eye(3), True
    if axes == "base" and A_LT_B is not None:  # pose frame: tracker; R_B_S = R_LT_B^T R_LT_S
        return np.asarray(A_LT_B[:3, :3].T, dtype=np.float64), True
    return None, True  # tracker axes from a base-frame pose, or base without A_LT_B


class ControlOutputs:
    """Builds and publishes the control outputs of one pipeline (see the module docstring).

    Parameters
    ----------
    sink : OutputSink
        The pipeline's sink.
    settings : ControlSettings
    """

    #: What :meth:`publish` may publish (:meth:`wanted`).
    TOPICS = (
        TOPIC_WRENCH_COMPENSATED_UNFILTERED,
        TOPIC_WRENCH_TCP,
        TOPIC_WRENCH_TCP_UNFILTERED,
        TOPIC_POSE_SENSOR_FULL,
    )

    def __init__(self, sink: _Sink, settings: ControlSettings) -> None:
        self._sink = sink
        self._settings = settings
        self._R: FloatArray | None = None
        self._per_pose = False
        self._frame = ""
        self._uncertainty: CompensationUncertainty | None = None
        #: The last external wrench (unfiltered) published for, held for the samples of a
        #: stale pose, which have none of their own.
        self.last_external: FloatArray | None = None
        #: The orientation of the sample in hand, when it gets a per-sample bound.
        self._R_bound: FloatArray | None = None
        #: The bound about the TCP: of ``T w`` with ``T`` the whole transport for axes that
        #: do not depend on the pose (tool, sensor), else ``[[I, 0], [-S(r), I]]`` alone (the
        #: moment about the TCP in sensor axes), rotated per sample.
        self._tcp_uncertainty: CompensationUncertainty | None = None
        #: Samples whose TCP wrench could not be given in the configured axes.
        self.tcp_unserved = 0
        #: Bounds and poses that came out NaN or infinite (a covariance so large its bound
        #: overflows, a pose stream's NaN): left out of the sample, never sent as numbers.
        self.nonfinite = 0

    @property
    def tcp_frame(self) -> str:
        """The ``frame`` of ``wrench/tcp*``; empty while the axes cannot be reached."""
        return self._frame

    def set_calibration(
        self, calibration: Calibration | None, pose_frame: PoseFrame | None, *, payload_used: bool
    ) -> None:
        """Take up a new calibration (its pose frame, ``A_LT_B`` and covariance); no bound
        when the pipeline does not compensate with its payload (``payload_used`` false)."""
        s = self._settings
        A_LT_B = calibration.A_LT_B if calibration is not None else None
        self._R, self._per_pose = tcp_axes_rotation(s.axes, s.tool, pose_frame, A_LT_B)
        self._frame = "" if self._R is None else ("tcp" if s.axes == "tool" else f"tcp@{s.axes}")
        self._uncertainty = self._tcp_uncertainty = None
        cov = calibration.payload_covariance if calibration is not None else None
        if calibration is not None and cov is not None and payload_used:
            self._uncertainty = CompensationUncertainty(calibration.payload, cov)
            fixed = self._R if self._R is not None and not self._per_pose else np.eye(3)
            T = transport_matrix(fixed, s.tool.position_m)
            self._tcp_uncertainty = CompensationUncertainty(calibration.payload, cov, T)
        self.last_external = None

    def status_sigma(self, pose: SyncedPose | None) -> Sigma:
        """The bound at ``pose`` (sensor origin, sensor axes); empty without a covariance
        or a pose."""
        if self._uncertainty is None or pose is None or np.isnan(pose.R_P_S[0, 0]):
            return (), ()
        s = self._uncertainty.sigma(pose.R_P_S).tolist()
        if not _finite(s):
            return (), ()
        return tuple(s[:3]), tuple(s[3:])

    def sample_sigma(self, pose: SyncedPose, at_rest: bool = True) -> Sigma | None:
        """The per-sample bound of the compensated wrench (sensor origin, sensor axes), or
        None when not configured, without a covariance, or not ``at_rest`` (the bound does
        not cover the inertial wrench: :mod:`ftbridge.estimator.rest`); keeps the
        orientation for the TCP topics' bound of the same sample."""
        if not (self._settings.uncertainty_per_sample and at_rest) or self._uncertainty is None:
            self._R_bound = None
            return None
        s = self._uncertainty.sigma(pose.R_P_S).tolist()
        if not _finite(s):
            self.nonfinite += 1
            self._R_bound = None
            return None
        self._R_bound = pose.R_P_S
        return tuple(s[:3]), tuple(s[3:])

    def wanted(self) -> bool:
        """Whether the sink wants any of :attr:`TOPICS`. When it wants none, a call of
        :meth:`publish` would only hold the sample's external wrench
        (:attr:`last_external`): the pipeline then holds it without the call, the compiled
        step as the Python path, asking the sink the same questions in the same order."""
        wants = self._sink.wants
        return any(wants(topic) for topic in self.TOPICS)  # up to the first yes, as the C

    def publish(
        self,
        seq: int,
        t_ns: int,
        utc_ns: int,
        sensor_seq: int,
        pose: SyncedPose,
        source: PoseSource,
        flags: frozenset[Flag],
        pose_age_ns: int | None,
        external: FloatArray | None,
        compensated: FloatArray,
        sigma: Sigma | None,
    ) -> None:
        """Publish one sample's control outputs (``pose/sensor_full`` included), each only
        if a subscriber wants it.

        ``external`` is the unfiltered compensated wrench, None when the pipeline held its
        estimate (stale pose): the last one is held then. ``flags`` are those of the
        compensated sample; ``sigma`` its per-sample bound (:meth:`sample_sigma`).
        """
        if external is None:
            external = self.last_external
        else:
            self.last_external = external
        wants = self._sink.wants
        want_unfiltered = external is not None and wants(TOPIC_WRENCH_COMPENSATED_UNFILTERED)
        want_tcp = wants(TOPIC_WRENCH_TCP)
        want_tcp_unfiltered = external is not None and wants(TOPIC_WRENCH_TCP_UNFILTERED)
        if want_unfiltered or want_tcp or want_tcp_unfiltered:
            self._publish_wrenches(
                seq,
                t_ns,
                utc_ns,
                sensor_seq,
                pose,
                source,
                flags,
                pose_age_ns,
                external,
                compensated,
                sigma,
                (want_unfiltered, want_tcp, want_tcp_unfiltered),
            )
        if wants(TOPIC_POSE_SENSOR_FULL):
            self._publish_pose(seq, t_ns, utc_ns, pose, source, flags)

    def _publish_wrenches(
        self,
        seq: int,
        t_ns: int,
        utc_ns: int,
        sensor_seq: int,
        pose: SyncedPose,
        source: PoseSource,
        flags: frozenset[Flag],
        pose_age_ns: int | None,
        external: FloatArray | None,
        compensated: FloatArray,
        sigma: Sigma | None,
        wanted: tuple[bool, bool, bool],
    ) -> None:
        """The wrench topics of :meth:`publish` that ``wanted`` names (unfiltered, TCP,
        TCP unfiltered), ``external`` already the held one where the pose was stale."""
        sink = self._sink
        want_unfiltered, want_tcp, want_tcp_unfiltered = wanted
        unfiltered_flags = flags - _NOT_FILTERED
        if want_unfiltered and external is not None:
            sink.publish(
                TOPIC_WRENCH_COMPENSATED_UNFILTERED,
                _sample(
                    seq,
                    t_ns,
                    utc_ns,
                    "sensor",
                    external,
                    source,
                    unfiltered_flags,
                    sensor_seq,
                    pose_age_ns,
                    sigma,
                ),
            )
        if not (want_tcp or want_tcp_unfiltered):
            return
        if self._R is None:
            self.tcp_unserved += 1
            return
        R_X_S = self._R @ pose.R_P_S if self._per_pose else self._R
        tcp_sigma = None
        unc = self._tcp_uncertainty
        if self._R_bound is not None and unc is not None:
            if self._per_pose:
                # C_tcp = blockdiag(R_X_S) C' blockdiag(R_X_S)^T, C' about the TCP in S
                C = unc.wrench_covariance(self._R_bound)
                f = ((R_X_S @ C[:3, :3]) * R_X_S).sum(axis=1)
                m = ((R_X_S @ C[3:, 3:]) * R_X_S).sum(axis=1)
                s = np.sqrt(np.maximum(np.r_[f, m], 0.0)).tolist()
            else:
                s = unc.sigma(self._R_bound).tolist()
            if _finite(s):
                tcp_sigma = (tuple(s[:3]), tuple(s[3:]))
            else:
                self.nonfinite += 1
        tool = self._settings.tool
        if want_tcp:
            w = wrench_at_tool(compensated, tool, R_X_S)
            sink.publish(
                TOPIC_WRENCH_TCP,
                _sample(
                    seq,
                    t_ns,
                    utc_ns,
                    self._frame,
                    w,
                    source,
                    flags,
                    sensor_seq,
                    pose_age_ns,
                    tcp_sigma,
                ),
            )
        if want_tcp_unfiltered and external is not None:
            w = wrench_at_tool(external, tool, R_X_S)
            sink.publish(
                TOPIC_WRENCH_TCP_UNFILTERED,
                _sample(
                    seq,
                    t_ns,
                    utc_ns,
                    self._frame,
                    w,
                    source,
                    unfiltered_flags,
                    sensor_seq,
                    pose_age_ns,
                    tcp_sigma,
                ),
            )

    def _publish_pose(
        self,
        seq: int,
        t_ns: int,
        utc_ns: int,
        pose: SyncedPose,
        source: PoseSource,
        flags: frozenset[Flag],
    ) -> None:
        """``pose/sensor_full``: the sensor pose of this sample (a subscriber wants it)."""
        if not (_finite(pose.position_m.tolist()) and _finite(pose.quat_wxyz)):
            self.nonfinite += 1
            return
        self._sink.publish(
            TOPIC_POSE_SENSOR_FULL,
            SensorPose(
                seq=seq,
                t_ns=t_ns,
                utc_ns=utc_ns,
                frame=pose.frame,
                position=tuple(pose.position_m.tolist()),
                quaternion_wxyz=tuple(pose.quat_wxyz),
                source=source,
                flags=sorted(flags & POSE_FLAGS),
            ),
        )


def _finite(values: Sequence[float]) -> bool:
    """Whether every value is finite (NaN or infinity is not sent as a number)."""
    return all(map(math.isfinite, values))


def _sample(
    seq: int,
    t_ns: int,
    utc_ns: int,
    frame: str,
    wrench: FloatArray,
    source: PoseSource,
    flags: frozenset[Flag],
    sensor_seq: int,
    pose_age_ns: int | None,
    sigma: Sigma | None,
) -> WrenchSample:
    fx, fy, fz, tx, ty, tz = wrench.tolist()
    if not math.isfinite(fx + fy + fz + tx + ty + tz):  # protobuf would carry NaN
        require_finite(frame, (fx, fy, fz, tx, ty, tz))
    sf, st = sigma if sigma is not None else ((), ())
    return WrenchSample(
        seq=seq,
        t_ns=t_ns,
        utc_ns=utc_ns,
        frame=frame,
        force=(fx, fy, fz),
        torque=(tx, ty, tz),
        pose_source=source,
        flags=sorted(flags),  # in the schema's order, so equal samples encode alike
        sensor_seq=sensor_seq,
        pose_age_ns=pose_age_ns,
        sigma_force=sf,
        sigma_torque=st,
    )
