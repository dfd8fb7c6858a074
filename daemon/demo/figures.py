"""The figures the demo reports: the identification from what it received, dwell windows as
they pass, and the free rotation's compensated error beside the payload's inertial load."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.console import Console
from ftbridge.daemon.demo.streams import Series, Stream
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, Meta, PoseTable
from ftbridge.estimator.dwell import find_dwell_windows
from ftbridge.estimator.frames import mean_rotation, pose_from_xyz_quat
from ftbridge.estimator.gravity import PayloadFit
from ftbridge.estimator.identification import Identification, identify_dataset
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.sim_devices.world import World

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

#: A dwell window is reported once the pose stream is this far past its end.
DWELL_REPORT_LAG_S = 1.0
#: Spacing of the scenario-truth evaluations of the inertial load (s).
TRUTH_STEP_S = 0.1


# --- phase 1: identification ---------------------------------------------------------------


def tilt_from_down_deg(R_LT_S: FloatArray) -> float:
    """Angle between the sensor's Z axis and gravity: ``acos(z_S . (0, 0, -1))``."""
    return math.degrees(math.acos(max(-1.0, min(1.0, -float(R_LT_S[2, 2])))))


def identify_received(raw: Series, poses: Series, origin_s: float) -> Identification:
    """Identify the payload from what the subscriber received, as ``ftbridge identify`` would.

    ``pose/sensor`` is the sensor's pose already (the daemon applied ``tmac_to_sensor``),
    so it stands in as the tracker stream with an identity T-Mac -> sensor transform.
    The dwell windows are searched in every received pose; the identification then uses
    the measured ones only: a pose flagged ``pose_stale`` repeats the last measured pose
    while the robot may move, so the motion (the inertia's fit) would hold still and jump.
    (A window that a held pose stretched across a move is refused by the wrench's own
    stationarity test, :func:`~ftbridge.estimator.dwell.wrench_step`.) Nor does it use a
    pose or a wrench flagged ``time_uncertain``: timed before its clock model settled, it
    may lie hundreds of milliseconds off (a start-up burst of backlogged tracker records),
    which the inertia's fit, on the wrench against the motion, would take for a large
    inertial load.

    Raises
    ------
    EstimationError
        Too few dwell windows, or poses that do not spread gravity's direction.
    """
    t_all = poses.t_s(origin_s)
    windows = find_dwell_windows(
        t_all, pose_from_xyz_quat(poses.values[:, :3], poses.values[:, 3:])
    )
    measured = poses.where(~poses.stale & ~poses.time_uncertain)
    timed = raw.where(~raw.time_uncertain)
    dataset = Dataset(
        ft=ForceTorqueTable(timed.t_s(origin_s), timed.values),
        tracker=PoseTable(measured.t_s(origin_s), measured.values[:, :3], measured.values[:, 3:]),
        meta=Meta(tmac_to_sensor=np.eye(4)),
    )
    return identify_dataset(dataset, windows=windows)


def vector_text(v: FloatArray | tuple[float, ...], scale: float = 1.0, fmt: str = "8.3f") -> str:
    return " ".join(f"{x * scale:{fmt}}" for x in v)


def fit_lines(label: str, fit: PayloadFit, truth: PayloadParams) -> list[str]:
    """A payload fit beside the truth, for a person."""
    p, se = fit.payload, fit.std_errors
    return [
        f"  {label} ({fit.n_poses} poses, residual {fit.force_rms:.3f} N / "
        f"{fit.torque_rms:.4f} N*m rms):",
        f"    weight {p.weight_N:10.4f} N   +- {float(se['weight_N']):.4f}"
        f"               truth {truth.weight_N:10.4f}",
        f"    cog    {vector_text(p.cog_m, 1e3)} mm  +- {vector_text(se['cog_m'], 1e3, '.3f')}"
        f"  truth {vector_text(truth.cog_m, 1e3)}",
        f"    F0     {vector_text(p.F0_N)} N"
        f"                         truth {vector_text(truth.F0_N)}",
        f"    M0     {vector_text(p.M0_Nm, fmt='8.4f')} N*m"
        f"                       truth {vector_text(truth.M0_Nm, fmt='8.4f')}",
    ]


class DwellReporter:
    """Reports each dwell window of the pose stream once it has ended."""

    def __init__(self, console: Console, origin_s: float) -> None:
        self._console = console
        self._origin_s = origin_s
        self._reported: list[float] = []

    def update(self, raw: Stream, poses: Series) -> None:
        """Print the windows that ended since the last call, with their mean raw force."""
        if len(poses) < 100:
            return
        t = poses.t_s(self._origin_s)
        A = pose_from_xyz_quat(poses.values[:, :3], poses.values[:, 3:])
        new = [
            (start, end)
            for start, end in find_dwell_windows(t, A)
            if end < t[-1] - DWELL_REPORT_LAG_S
            and not any(abs(start - s) < 0.5 for s in self._reported)
        ]
        if not new:
            return
        wrench = raw.snapshot()
        t_raw = wrench.t_s(self._origin_s)
        for start, end in new:
            self._reported.append(start)
            R = mean_rotation(A[(t >= start) & (t <= end), :3, :3])
            force = wrench.values[(t_raw >= start) & (t_raw <= end), :3].mean(axis=0)
            self._console.line(
                f"  static pose {len(self._reported):2d} at {start:6.1f}-{end:6.1f} s: "
                f"sensor Z {tilt_from_down_deg(R):5.1f} deg from down, "
                f"raw F = ({vector_text(force, fmt='8.2f')}) N"
            )


# --- phase 2: free rotation ----------------------------------------------------------------


def stale_episodes(t_s: FloatArray, stale: BoolArray) -> FloatArray:
    """``(start, end)`` times of each run of consecutive stale-pose samples, shape (K, 2)."""
    edges = np.diff(np.concatenate([[0], stale.astype(np.int8), [0]]))
    first, last = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return np.column_stack([t_s[first], t_s[last]]).reshape(-1, 2)


def after_stale(t_s: FloatArray, stale: BoolArray, *, hold_s: float, min_s: float) -> BoolArray:
    """Samples during or up to ``hold_s`` after a stale-pose episode of ``min_s`` or more.

    While the pose is stale the daemon holds its last compensated estimate, which the
    sensor's turning makes older the longer the episode lasts; after it the filter resumes
    from that state, predicted over the gap, and takes up to its settling time
    (``hold_s``) to settle again. These figures leave all of that out (the daemon flags
    the samples it holds and those of the recovery). Episodes shorter than ``min_s`` are
    left alone: the hold and the recovery are then a few samples.
    """
    marked = np.zeros(t_s.size, dtype=bool)
    for start, end in stale_episodes(t_s, stale):
        if end - start >= min_s:
            marked |= (t_s >= start) & (t_s <= end + hold_s)
    return marked


def compensated_figures(compensated: Series) -> dict[str, float]:
    """RMS and maximum of the compensated force and torque norms (N, N*m)."""
    F = np.linalg.norm(compensated.values[:, :3], axis=1)
    T = np.linalg.norm(compensated.values[:, 3:], axis=1)
    # rms = sqrt(mean(|F|^2))
    return {
        "force_rms_N": float(np.sqrt(np.mean(F**2))),
        "force_max_N": float(np.max(F)),
        "torque_rms_Nm": float(np.sqrt(np.mean(T**2))),
        "torque_max_Nm": float(np.max(T)),
    }


def inertial_load_max(world: World, start_s: float, end_s: float) -> tuple[float, float]:
    """Largest inertial force and torque of the payload in ``[start_s, end_s]`` (N, N*m).

    ``load - gravity(R)`` from the scenario's truth, every :data:`TRUTH_STEP_S`: what the
    motion adds to the weight, and gravity compensation does not remove.
    """
    payload = world.truth.payload
    times = np.arange(start_s, end_s + 0.5 * TRUTH_STEP_S, TRUTH_STEP_S)
    inertial = np.array(
        [
            world.true_load_wrench(t) - gravity_wrench(payload, world.true_sensor_pose(t)[:3, :3])
            for t in times
        ]
    ).reshape(-1, 6)
    if not len(inertial):
        return 0.0, 0.0
    return (
        float(np.max(np.linalg.norm(inertial[:, :3], axis=1))),
        float(np.max(np.linalg.norm(inertial[:, 3:], axis=1))),
    )


@dataclass
class RawSwing:
    """The range of each raw force component over the free rotation so far."""

    low: FloatArray = field(default_factory=lambda: np.full(3, np.inf))
    high: FloatArray = field(default_factory=lambda: np.full(3, -np.inf))

    def add(self, force: FloatArray) -> None:
        """Extend the range with samples ``(N, 3)``."""
        if len(force):
            self.low = np.minimum(self.low, force.min(axis=0))
            self.high = np.maximum(self.high, force.max(axis=0))

    @property
    def largest(self) -> float:
        """The largest ``max - min`` of the three components (N)."""
        return float(np.max(self.high - self.low)) if np.all(np.isfinite(self.low)) else 0.0
