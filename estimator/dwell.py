"""Static poses from a dataset: dwell windows in continuous streams, or a static-pose table.

The gravity identification works on static poses: at each one, the mean wrench and the mean
pose of every stream. Datasets come in two layouts (docs/dataset.md):

- continuous streams in which the robot dwells at each pose for a few seconds and then moves:
  :func:`find_dwell_windows` finds the stationary spans of a pose stream and
  :func:`static_poses` averages every stream inside them;
- a static-pose table: one averaged row per pose, pose ``k`` carrying the same ``t`` in every
  file. :func:`static_poses` recognises it by identical ``t`` columns and takes the rows as
  they are.

Stationarity test (per split point ``i`` of the detection stream, ``h`` samples each side)::

    m_before = mean(X[i-h : i]),   m_after = mean(X[i : i+h])
    still(i)  <=>  |p_after - p_before| < position_tol_m
              and  |R_after - R_before|_F / sqrt(2) < angle_tol_rad

with ``X`` the positions and the rotation matrices' entries. For two rotations
``|R_a - R_b|_F = 2 sqrt(2) sin(theta / 2) ~ sqrt(2) theta``. Averaging ``h`` samples divides
the pose noise by ``sqrt(h / 2)`` (tracker ~10 um + 5 um/m and robot ~0.05 mm become a few
micrometres at the defaults), while a move of speed ``v`` shows as ``v h dt``. A run of still
split points marks the union of their windows as a stationary span; each span is then trimmed
by a settling margin at the start (the load change excites creep and vibration) and a margin
at the end, and kept if what is left lasts long enough.

A span starts where the pose has come within tolerance of where it stops. After an abrupt
stop that is within a few samples of the stop; at the end of a smooth (minimum-jerk) move the
last fraction of a millimetre takes longer, and the span starts up to ~0.15 s before the move
ends (and ends as early after the next move starts, which ``end_margin_s`` absorbs). The
settling margin counts from the span's start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import ROBOT_FILE, TRACKER_FILE, Dataset, PoseTable
from ftbridge.estimator.frames import make_transform, mean_rotation

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

Layout = Literal["auto", "stream", "table"]


@dataclass(frozen=True)
class DwellCriteria:
    """Thresholds of the dwell-window search.

    Parameters
    ----------
    window_s : float
        Length of the two-sided window of the stationarity test (s); half of it on each side.
    position_tol_m : float
        Largest change of the mean position between the window halves (m).
    angle_tol_rad : float
        Largest change of the mean orientation between the window halves (rad).
    settle_s : float
        Time cut from the start of each stationary span (creep and ringing after a move).
    end_margin_s : float
        Time cut from the end of each span (the next move starting within the window).
    min_duration_s : float
        Shortest window kept, after trimming (s).
    gap_factor : float
        A step in ``t`` longer than this many median steps is a gap in the stream; no window
        reaches across one.
    wrench_step_N, wrench_step_Nm : float
        Largest change of the mean force (N) and torque (N*m) between a window's halves,
        beyond what the sensor's noise explains (the wrench's own stationarity test: a pose
        stream that was held or resampled while the robot moved looks still, the wrench of
        a moving payload does not).
    """

    window_s: float = 0.5
    position_tol_m: float = 2e-4
    angle_tol_rad: float = 1e-3
    settle_s: float = 0.5
    end_margin_s: float = 0.25
    min_duration_s: float = 1.0
    gap_factor: float = 10.0
    # 1 N is five times what the pose tolerances let gravity change on a 175 N payload
    # (176 N * 1 mrad = 0.18 N); a move of 1 deg changes its force by about 3 N.
    wrench_step_N: float = 1.0
    wrench_step_Nm: float = 0.1

    def __post_init__(self) -> None:
        positive = (
            "window_s",
            "position_tol_m",
            "angle_tol_rad",
            "min_duration_s",
            "wrench_step_N",
            "wrench_step_Nm",
        )
        for name in positive:
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"DwellCriteria.{name} must be positive, got {value!r}")
        for name in ("settle_s", "end_margin_s"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"DwellCriteria.{name} must be >= 0, got {value!r}")
        if not math.isfinite(self.gap_factor) or self.gap_factor <= 1.0:
            raise ValueError(f"DwellCriteria.gap_factor must be > 1, got {self.gap_factor!r}")


def _check_stream(t: ArrayLike, poses: ArrayLike) -> tuple[FloatArray, FloatArray]:
    times = np.asarray(t, dtype=np.float64)
    A = np.asarray(poses, dtype=np.float64)
    if times.ndim != 1 or times.size < 2:
        raise ValueError(f"t must have shape (N,) with N >= 2, got {times.shape}")
    if A.shape != (times.size, 4, 4):
        raise ValueError(f"poses must have shape ({times.size}, 4, 4), got {A.shape}")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(A))):
        raise ValueError("t and poses must be finite")
    if np.any(times[1:] <= times[:-1]):
        raise ValueError("t must ascend strictly")
    return times, A


def _stationary_spans(t: FloatArray, A: FloatArray, criteria: DwellCriteria) -> FloatArray:
    """Untrimmed stationary spans ``(K, 2)``: first and last time stamp of each."""
    n = t.size
    dt = float(np.median(np.diff(t)))
    h = max(2, round(0.5 * criteria.window_s / dt))
    if n < 2 * h:
        return np.zeros((0, 2))
    # Positions relative to the first sample keep the running sums small.
    X = np.concatenate([A[:, :3, 3] - A[0, :3, 3], A[:, :3, :3].reshape(n, 9)], axis=1)
    # C[i] = sum(X[:i]), so mean(X[a:b]) = (C[b] - C[a]) / (b - a)
    C = np.concatenate([np.zeros((1, 12)), np.cumsum(X, axis=0)])
    i = np.arange(h, n - h + 1)
    difference = (C[i + h] - 2.0 * C[i] + C[i - h]) / h  # m_after - m_before
    moved_m = np.linalg.norm(difference[:, :3], axis=1)
    # |R_a - R_b|_F ~ sqrt(2) theta
    turned_rad = np.linalg.norm(difference[:, 3:], axis=1) / math.sqrt(2.0)
    gap = np.concatenate([[0], np.cumsum(np.diff(t) > criteria.gap_factor * dt)])
    still = (
        (moved_m < criteria.position_tol_m)
        & (turned_rad < criteria.angle_tol_rad)
        & (gap[i - h] == gap[i + h - 1])
    )
    # runs of still split points: [first, last] indices into i
    edges = np.diff(np.concatenate([[0], still.astype(np.int8), [0]]))
    first = np.flatnonzero(edges == 1)
    last = np.flatnonzero(edges == -1) - 1
    # the run's windows cover samples i[first] - h ... i[last] + h - 1
    return np.column_stack([t[i[first] - h], t[i[last] + h - 1]])


def _trim(spans: FloatArray, criteria: DwellCriteria) -> FloatArray:
    trimmed = spans + np.array([criteria.settle_s, -criteria.end_margin_s])
    long_enough = trimmed[:, 1] - trimmed[:, 0] >= criteria.min_duration_s
    return np.asarray(trimmed[long_enough], dtype=np.float64).reshape(-1, 2)


def find_dwell_windows(
    t: ArrayLike, poses: ArrayLike, criteria: DwellCriteria | None = None
) -> FloatArray:
    """Stationary windows of a pose stream.

    Parameters
    ----------
    t : array_like, shape (N,)
        Time stamps (s), strictly ascending.
    poses : array_like, shape (N, 4, 4)
        The stream's poses (``A_LT_T`` from the tracker or ``A_B_F`` from the robot).
    criteria : DwellCriteria, optional
        Thresholds; the defaults suit a tracker or a robot at 100-1000 Hz.

    Returns
    -------
    ndarray, shape (K, 2)
        ``(t_start, t_end)`` of each window in time order, settling margin already removed.
    """
    c = DwellCriteria() if criteria is None else criteria
    times, A = _check_stream(t, poses)
    return _trim(_stationary_spans(times, A, c), c)


@dataclass(frozen=True, eq=False)
class StaticPoseSet:
    """Per static pose ``k``: time span, mean wrench and the mean pose of each stream.

    Parameters
    ----------
    t_start, t_end : ndarray, shape (K,)
        Window of each pose (s); equal for a static-pose table.
    wrench : ndarray, shape (K, 6)
        Mean wrench ``(fx, fy, fz, tx, ty, tz)`` in the sensor frame, N and N*m.
    wrench_std : ndarray, shape (K, 6) or None
        Sample standard deviation of the wrench in each window; None for a static-pose table,
        whose rows carry no spread.
    n_samples : ndarray of int, shape (K,)
        F/T samples averaged (1 for a static-pose table).
    temp_c : ndarray, shape (K,) or None
        Mean sensor temperature, when ``ft.csv`` has ``temp_c``.
    A_LT_T : ndarray, shape (K, 4, 4) or None
        Mean T-Mac pose in the tracker frame, when ``tracker.csv`` exists.
    A_B_F : ndarray, shape (K, 4, 4) or None
        Mean flange pose in the robot base frame, when ``robot.csv`` exists.
    discarded : tuple of str
        Windows found but not used, each with the reason.
    """

    t_start: FloatArray
    t_end: FloatArray
    wrench: FloatArray
    wrench_std: FloatArray | None
    n_samples: IntArray
    temp_c: FloatArray | None
    A_LT_T: FloatArray | None
    A_B_F: FloatArray | None
    discarded: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        k = self.t_start.shape[0]
        shapes: dict[str, tuple[NDArray[np.generic] | None, tuple[int, ...]]] = {
            "t_start": (self.t_start, (k,)),
            "t_end": (self.t_end, (k,)),
            "wrench": (self.wrench, (k, 6)),
            "wrench_std": (self.wrench_std, (k, 6)),
            "n_samples": (self.n_samples, (k,)),
            "temp_c": (self.temp_c, (k,)),
            "A_LT_T": (self.A_LT_T, (k, 4, 4)),
            "A_B_F": (self.A_B_F, (k, 4, 4)),
        }
        for name, (value, shape) in shapes.items():
            if value is not None and np.shape(value) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(value)}")
        if self.A_LT_T is None and self.A_B_F is None:
            raise ValueError("a static pose set needs tracker poses, robot poses or both")

    def __len__(self) -> int:
        return int(self.t_start.shape[0])


def _mean_pose(A: FloatArray) -> FloatArray:
    """Mean of poses ``(n, 4, 4)``: mean position, chordal mean rotation."""
    return make_transform(mean_rotation(A[:, :3, :3]), A[:, :3, 3].mean(axis=0))


def _is_static_table(dataset: Dataset) -> bool:
    tables = [table for table in (dataset.tracker, dataset.robot) if table is not None]
    return all(np.array_equal(table.t, dataset.ft.t) for table in tables)


def _from_table(dataset: Dataset) -> StaticPoseSet:
    if not _is_static_table(dataset):
        raise ValueError(
            "layout='table' needs the same t column in every file (one row per pose); "
            "these files have different time stamps"
        )
    ft = dataset.ft
    return StaticPoseSet(
        t_start=ft.t.copy(),
        t_end=ft.t.copy(),
        wrench=ft.wrench.copy(),
        wrench_std=None,
        n_samples=np.ones(len(ft), dtype=np.int64),
        temp_c=None if ft.temp_c is None else ft.temp_c.copy(),
        A_LT_T=None if dataset.tracker is None else dataset.tracker.transforms(),
        A_B_F=None if dataset.robot is None else dataset.robot.transforms(),
    )


def _in_window(t: FloatArray, start: float, end: float) -> slice:
    # samples with start <= t <= end
    return slice(int(np.searchsorted(t, start, "left")), int(np.searchsorted(t, end, "right")))


def _detection_stream(dataset: Dataset) -> tuple[str, PoseTable]:
    """The stream searched for dwell windows: the tracker's if there is one."""
    if dataset.tracker is not None:
        return TRACKER_FILE, dataset.tracker
    if dataset.robot is None:
        raise ValueError("the dataset has no pose stream")
    return ROBOT_FILE, dataset.robot


#: Changes of a window's halves beyond this many standard errors of the noise are a step.
WRENCH_STEP_SIGMAS = 5.0


def wrench_step(wrench: FloatArray) -> tuple[float, float]:
    """How far the mean force and torque of a window's halves differ beyond the noise.

    With ``a``, ``b`` the halves (``h`` and ``n - h`` samples) and the per-axis noise from
    successive differences, which a slow change or a step leaves nearly untouched
    (``sigma_k = 1.4826 median|w_k[i+1] - w_k[i]| / sqrt(2)``)::

        step_F = max(0, |mean(a_F) - mean(b_F)| - k |sigma_F| sqrt(1/h + 1/(n - h)))

    and ``step_T`` likewise, with ``k`` = :data:`WRENCH_STEP_SIGMAS`.

    Parameters
    ----------
    wrench : ndarray, shape (n, 6)
        The window's samples, ``n >= 4``.

    Returns
    -------
    tuple of float
        ``(step_F, step_T)`` in N and N*m.
    """
    n = len(wrench)
    h = n // 2
    sigma = 1.4826 * np.median(np.abs(np.diff(wrench, axis=0)), axis=0) / math.sqrt(2.0)
    change = np.abs(wrench[:h].mean(axis=0) - wrench[h:].mean(axis=0))
    spread = WRENCH_STEP_SIGMAS * math.sqrt(1.0 / h + 1.0 / (n - h))
    return (
        max(0.0, float(np.linalg.norm(change[:3]) - spread * np.linalg.norm(sigma[:3]))),
        max(0.0, float(np.linalg.norm(change[3:]) - spread * np.linalg.norm(sigma[3:]))),
    )


def _average_windows(
    dataset: Dataset, windows: FloatArray, criteria: DwellCriteria | None = None
) -> StaticPoseSet:
    """Average every stream over each window; windows where a stream has fewer than two
    samples, or where the wrench steps (:func:`wrench_step`), are discarded (and listed)."""
    c = DwellCriteria() if criteria is None else criteria
    ft = dataset.ft
    tables = {TRACKER_FILE: dataset.tracker, ROBOT_FILE: dataset.robot}
    pose_tables = {name: table for name, table in tables.items() if table is not None}
    stamps = {"ft.csv": ft.t} | {name: table.t for name, table in pose_tables.items()}
    kept: list[int] = []
    discarded: list[str] = []
    for k, (start, end) in enumerate(windows):
        counts = {name: _in_window(t, start, end) for name, t in stamps.items()}
        short = [
            f"{name} has {s.stop - s.start}" for name, s in counts.items() if s.stop - s.start < 2
        ]
        if short:
            discarded.append(f"[{start:.3f}, {end:.3f}] s: {', '.join(short)} samples (need 2)")
            continue
        in_window = ft.wrench[counts["ft.csv"]]
        step_N, step_Nm = wrench_step(in_window) if len(in_window) >= 4 else (0.0, 0.0)
        if step_N > c.wrench_step_N or step_Nm > c.wrench_step_Nm:
            discarded.append(
                f"[{start:.3f}, {end:.3f}] s: the wrench changed between its halves by "
                f"{step_N:.2f} N / {step_Nm:.3f} N*m beyond the noise (limits "
                f"{c.wrench_step_N:g} N / {c.wrench_step_Nm:g} N*m): not static"
            )
            continue
        kept.append(k)
    mean_poses: dict[str, FloatArray] = {}
    for name, table in pose_tables.items():
        A = table.transforms()
        means = [_mean_pose(A[_in_window(table.t, *windows[k])]) for k in kept]
        mean_poses[name] = np.array(means).reshape(-1, 4, 4)
    slices = [_in_window(ft.t, *windows[k]) for k in kept]
    temp_c = ft.temp_c
    return StaticPoseSet(
        t_start=windows[kept, 0],
        t_end=windows[kept, 1],
        wrench=np.array([ft.wrench[s].mean(axis=0) for s in slices]).reshape(-1, 6),
        wrench_std=np.array([ft.wrench[s].std(axis=0, ddof=1) for s in slices]).reshape(-1, 6),
        n_samples=np.array([s.stop - s.start for s in slices], dtype=np.int64),
        temp_c=None if temp_c is None else np.array([temp_c[s].mean() for s in slices]),
        A_LT_T=mean_poses.get(TRACKER_FILE),
        A_B_F=mean_poses.get(ROBOT_FILE),
        discarded=tuple(discarded),
    )


def _check_windows(windows: ArrayLike) -> FloatArray:
    w = np.asarray(windows, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 2:
        raise ValueError(f"windows must have shape (K, 2) of [start, end], got {w.shape}")
    bad = np.flatnonzero(~np.isfinite(w).all(axis=1) | (w[:, 1] <= w[:, 0]))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f"window {k} is {w[k].tolist()}: it needs finite start < end")
    return w


def _given_windows(dataset: Dataset, windows: FloatArray, min_poses: int) -> StaticPoseSet:
    found = _average_windows(dataset, windows)
    if len(found) < min_poses:
        discarded = "".join(f"; discarded {reason}" for reason in found.discarded)
        raise EstimationError(
            f"{len(found)} of the {len(windows)} given windows hold data of every stream, "
            f"fewer than the {min_poses} poses needed{discarded}"
        )
    return found


def static_poses(
    dataset: Dataset,
    criteria: DwellCriteria | None = None,
    *,
    min_poses: int = 3,
    layout: Layout = "auto",
    windows: ArrayLike | None = None,
) -> StaticPoseSet:
    """The static poses of a dataset, averaged over every stream.

    Parameters
    ----------
    dataset : Dataset
    criteria : DwellCriteria, optional
        Thresholds of the dwell-window search (continuous streams only).
    min_poses : int
        Fewest static poses accepted.
    layout : {"auto", "stream", "table"}
        ``"table"``: every row is a static pose (the files share their ``t`` column).
        ``"stream"``: dwell windows are searched in the tracker stream, or the robot stream
        when there is no tracker. ``"auto"``: ``"table"`` when all the files have the same
        ``t`` column, else ``"stream"`` (streams resampled onto common time stamps look like
        a table: pass ``"stream"`` for them).
    windows : array_like, shape (K, 2), optional
        Known dwell windows ``[start, end]`` (s, the dataset's clock): every stream is
        averaged over each of them and no search is made (``criteria`` and ``layout`` are
        not used). Windows in which a stream has fewer than two samples are discarded.

    Returns
    -------
    StaticPoseSet

    Raises
    ------
    EstimationError
        When fewer than ``min_poses`` static poses are found; the message says what was found.
    """
    if min_poses < 1:
        raise ValueError(f"min_poses must be >= 1, got {min_poses}")
    if layout not in ("auto", "stream", "table"):
        raise ValueError(f"layout must be 'auto', 'stream' or 'table', got {layout!r}")
    if windows is not None:
        return _given_windows(dataset, _check_windows(windows), min_poses)
    if layout == "table" or (layout == "auto" and _is_static_table(dataset)):
        result = _from_table(dataset)
        if len(result) < min_poses:
            raise EstimationError(
                f"the static-pose table has {len(result)} rows, fewer than the {min_poses} "
                "poses needed: record more poses"
            )
        return result
    c = DwellCriteria() if criteria is None else criteria
    stream, source = _detection_stream(dataset)
    spans = _stationary_spans(source.t, source.transforms(), c) if len(source) > 1 else None
    windows = np.zeros((0, 2)) if spans is None else _trim(spans, c)
    found = _average_windows(dataset, windows, c)
    if len(found) < min_poses:
        listed = [] if spans is None else [f"{b - a:.2f}" for a, b in spans]
        durations = ", ".join(listed) or "none"
        discarded = "".join(f"; discarded {reason}" for reason in found.discarded)
        raise EstimationError(
            f"found {len(found)} usable dwell windows in {stream}, fewer than the {min_poses} "
            f"needed. Stationary spans before trimming lasted [{durations}] s (kept when at "
            f"least settle_s + end_margin_s + min_duration_s = "
            f"{c.settle_s + c.end_margin_s + c.min_duration_s:.2f} s){discarded}. Dwell "
            "longer at each pose, lower DwellCriteria.min_duration_s or settle_s, or raise "
            "position_tol_m / angle_tol_rad if the pose noise is larger."
        )
    return found
