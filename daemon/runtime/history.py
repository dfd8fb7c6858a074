"""The last seconds of raw input, kept for the ``identify`` service.

The pipeline appends every raw F/T sample and every tracker and robot pose, each on its
stream's clock model (the time base the pose sync uses), to bounded rings: appending is a
tuple into a ``deque``, a fraction of a microsecond, and nothing is converted until the
service asks. :func:`history_dataset` then turns a snapshot into a docs/dataset.md
:class:`~ftbridge.estimator.dataset.Dataset` whose ``t`` is UTC seconds, the clock the
published samples carry (``utc_ns``), so the windows a client names and the windows a
report lists are on the clock the client sees.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.frames import pose_to_xyz_quat

FloatArray = NDArray[np.float64]

#: Fastest pose stream the rings are sized for (the AT960 streams up to 1000 Hz).
MAX_POSE_RATE_HZ = 1000.0


@dataclass(frozen=True)
class HistorySnapshot:
    """Copies of the rings at one moment: ``(t_ns, value)`` pairs, oldest first.

    ``ft`` holds wrenches (6,), ``tracker`` the T-Mac poses ``A_LT_T`` and ``robot`` the
    flange poses ``A_B_F`` (4, 4).
    """

    ft: list[tuple[int, FloatArray]]
    tracker: list[tuple[int, FloatArray]]
    robot: list[tuple[int, FloatArray]]


class SampleHistory:
    """Bounded rings of the raw inputs (not thread-safe: the pipeline's lock guards it).

    Parameters
    ----------
    seconds : float
        How much history to keep.
    ft_rate_hz : float
        The F/T stream's rate: the F/T ring holds ``seconds * ft_rate_hz`` samples, each
        pose ring ``seconds * MAX_POSE_RATE_HZ``.
    """

    def __init__(self, seconds: float, ft_rate_hz: float) -> None:
        if not (math.isfinite(seconds) and seconds > 0.0):
            raise ValueError(f"seconds must be positive, got {seconds!r}")
        if not (math.isfinite(ft_rate_hz) and ft_rate_hz > 0.0):
            raise ValueError(f"ft_rate_hz must be positive, got {ft_rate_hz!r}")
        self.seconds = seconds
        pose_capacity = math.ceil(seconds * MAX_POSE_RATE_HZ)
        self._ft: collections.deque[tuple[int, FloatArray]] = collections.deque(
            maxlen=math.ceil(seconds * ft_rate_hz)
        )
        self._tracker: collections.deque[tuple[int, FloatArray]] = collections.deque(
            maxlen=pose_capacity
        )
        self._robot: collections.deque[tuple[int, FloatArray]] = collections.deque(
            maxlen=pose_capacity
        )

    def add_ft(self, t_ns: int, wrench: FloatArray) -> None:
        """Keep one raw wrench (the array is kept, not copied: it must not change)."""
        self._ft.append((t_ns, wrench))

    def add_tracker(self, t_ns: int, A_LT_T: FloatArray) -> None:
        """Keep one T-Mac pose in the tracker frame."""
        self._tracker.append((t_ns, A_LT_T))

    def add_robot(self, t_ns: int, A_B_F: FloatArray) -> None:
        """Keep one flange pose in the robot base frame."""
        self._robot.append((t_ns, A_B_F))

    def snapshot(self) -> HistorySnapshot:
        """Copies of the three rings (a few milliseconds for a full two-minute ring)."""
        return HistorySnapshot(list(self._ft), list(self._tracker), list(self._robot))


@dataclass(frozen=True)
class HistoryDataset:
    """A dataset made from a snapshot, with what had to be left out of it.

    Attributes
    ----------
    dataset : Dataset
        ``t`` in UTC seconds.
    out_of_order : dict
        Samples per stream left out because their time stamp did not advance (a clock
        model step); every other sample of the chosen span is in the dataset.
    """

    dataset: Dataset
    out_of_order: dict[str, int]


def _ascending(pairs: list[tuple[int, FloatArray]], since_ns: int) -> tuple[list[int], int]:
    """Indices of the samples at or after ``since_ns`` whose time advances; the rest count."""
    kept: list[int] = []
    last = -(2**63)
    dropped = 0
    for i, (t_ns, _) in enumerate(pairs):
        if t_ns < since_ns:
            continue
        if t_ns <= last:
            dropped += 1
            continue
        kept.append(i)
        last = t_ns
    return kept, dropped


def _pose_table(
    pairs: list[tuple[int, FloatArray]], since_ns: int, utc_offset_ns: int
) -> tuple[PoseTable | None, int]:
    kept, dropped = _ascending(pairs, since_ns)
    if len(kept) < 2:
        return None, dropped
    t = np.array([pairs[i][0] + utc_offset_ns for i in kept], dtype=np.float64) * 1e-9
    xyz, q = pose_to_xyz_quat(np.stack([pairs[i][1] for i in kept]))
    return PoseTable(t, xyz, q), dropped


def history_dataset(
    snapshot: HistorySnapshot,
    *,
    utc_offset_ns: int,
    meta: Meta,
    last_s: float | None = None,
) -> HistoryDataset:
    """The snapshot as a dataset on the UTC clock, optionally only its last seconds.

    Parameters
    ----------
    snapshot : HistorySnapshot
    utc_offset_ns : int
        UTC minus the pipeline's monotonic clock (ns).
    meta : Meta
        The known transforms (from the calibration in use).
    last_s : float, optional
        Keep only the last ``last_s`` seconds before the newest F/T sample.

    Returns
    -------
    HistoryDataset

    Raises
    ------
    EstimationError
        When the span holds too little F/T data or no pose stream.
    """
    if not snapshot.ft:
        raise EstimationError("no F/T samples received yet: nothing to identify from")
    newest_ns = snapshot.ft[-1][0]
    since_ns = -(2**63) if last_s is None else newest_ns - int(last_s * 1e9)
    kept, ft_dropped = _ascending(snapshot.ft, since_ns)
    if len(kept) < 2:
        raise EstimationError(f"the last {last_s} s hold fewer than two F/T samples")
    t = np.array([snapshot.ft[i][0] + utc_offset_ns for i in kept], dtype=np.float64) * 1e-9
    wrench = np.stack([snapshot.ft[i][1] for i in kept])
    tracker, tracker_dropped = _pose_table(snapshot.tracker, since_ns, utc_offset_ns)
    robot, robot_dropped = _pose_table(snapshot.robot, since_ns, utc_offset_ns)
    if tracker is None and robot is None:
        raise EstimationError(
            "no tracker or robot poses in the history: identification needs a pose stream"
        )
    try:
        dataset = Dataset(ForceTorqueTable(t, wrench), tracker, robot, meta)
    except ValueError as err:
        raise EstimationError(f"the history does not form a dataset: {err}") from err
    return HistoryDataset(
        dataset, {"ft": ft_dropped, "tracker": tracker_dropped, "robot": robot_dropped}
    )
