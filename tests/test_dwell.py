"""Dwell windows and static poses on synthetic streams with known dwell times."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray
from paper_case import identification_poses, paper_cell, sample_streams

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Dataset, ForceTorqueTable, PoseTable
from ftbridge.estimator.dwell import (
    DwellCriteria,
    StaticPoseSet,
    find_dwell_windows,
    static_poses,
    wrench_step,
)
from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    log_so3,
    make_transform,
    matrix_to_quat_wxyz,
    random_rotation,
    transform_error,
)
from ftbridge.estimator.payload import PayloadParams, gravity_wrench

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]

FT_RATE_HZ = 1000.0
POSE_RATE_HZ = 250.0
FORCE_NOISE_N = 0.3
TORQUE_NOISE_NM = 0.03
PAYLOAD = PayloadParams(
    weight_N=176.0, cog_m=np.array([0.03, 0.01, 0.04]), F0_N=np.array([3.0, -2.0, 5.0])
)
A_T_S = make_transform(exp_so3([0.0, np.pi / 2, 0.0]), [0.15, 0.05, -0.1])  # sensor in T-Mac
A_B_LT = make_transform(exp_so3([0.0, 0.0, 0.6]), [-3.0, 1.0, 0.8])  # tracker in robot base
DEFAULT = DwellCriteria()


@dataclass(frozen=True)
class Session:
    dataset: Dataset
    dwell: FloatArray  # (K, 2) true dwell spans
    A_LT_T: FloatArray  # (K, 4, 4) true T-Mac pose at each dwell
    wrench: FloatArray  # (K, 6) true static wrench at each dwell


def _min_jerk(tau: FloatArray) -> FloatArray:
    # s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5: zero velocity and acceleration at both ends
    return np.asarray(10 * tau**3 - 15 * tau**4 + 6 * tau**5)


def _trajectory(t: FloatArray, dwell: FloatArray, poses: FloatArray) -> FloatArray:
    """Poses (N, 4, 4) holding ``poses[k]`` over ``dwell[k]``, min-jerk moves in between."""
    k = np.clip(np.searchsorted(dwell[:, 0], t, side="right") - 1, 0, len(poses) - 1)
    tau = np.zeros_like(t)
    moving = (t > dwell[k, 1]) & (k + 1 < len(poses))
    nxt = np.minimum(k + 1, len(poses) - 1)
    tau[moving] = (t[moving] - dwell[k[moving], 1]) / (dwell[nxt[moving], 0] - dwell[k[moving], 1])
    s = _min_jerk(np.clip(tau, 0.0, 1.0))
    R0, R1 = poses[k, :3, :3], poses[nxt, :3, :3]
    # R(s) = R0 exp(s log(R0^T R1)); p(s) = p0 + s (p1 - p0)
    step = log_so3(np.swapaxes(R0, 1, 2) @ R1)
    R = R0 @ exp_so3(s[:, None] * step)
    p = poses[k, :3, 3] + s[:, None] * (poses[nxt, :3, 3] - poses[k, :3, 3])
    return make_transform(R, p)


def _pose_table(t: FloatArray, A: FloatArray) -> PoseTable:
    return PoseTable(t, A[:, :3, 3], matrix_to_quat_wxyz(A[:, :3, :3]))


def smooth_session(
    rng: np.random.Generator,
    *,
    n_poses: int = 8,
    dwell_s: float = 3.0,
    move_s: float = 2.0,
    creep_N: float = 5.0,
    with_tracker: bool = True,
    with_temperature: bool = False,
) -> Session:
    """Dwell at ``n_poses`` poses; every third move turns about the T-Mac without moving it.

    After each stop the force creeps back by ``creep_N`` with a 50 ms time constant, and the
    moves add an inertial-like load, so samples from a badly placed window bias the means.
    """
    period = dwell_s + move_s
    dwell = np.column_stack([np.arange(n_poses) * period, np.arange(n_poses) * period + dwell_s])
    R = random_rotation(rng, n_poses)
    p = np.array([2.0, 0.5, 1.0]) + rng.uniform(-0.3, 0.3, (n_poses, 3))
    p[3::3] = p[2::3][: len(p[3::3])]  # rotation-only moves
    true_A = make_transform(R, p)
    end = dwell[-1, 1]

    pose_t = np.arange(0.0, end, 1.0 / POSE_RATE_HZ)
    A_LT_T = _trajectory(pose_t, dwell, true_A)
    # tracker: 10 um + 5 um/m position noise, 2 mdeg orientation noise
    tracker = A_LT_T.copy()
    sigma = 10e-6 + 5e-6 * np.linalg.norm(tracker[:, :3, 3], axis=1)
    tracker[:, :3, 3] += rng.normal(size=(pose_t.size, 3)) * sigma[:, None]
    tracker[:, :3, :3] = exp_so3(rng.normal(0, 3.5e-5, (pose_t.size, 3))) @ tracker[:, :3, :3]
    # robot: flange in base, 0.05 mm and 5 mdeg noise
    A_T_F = make_transform(exp_so3([0.1, -0.2, 0.3]), [0.0, -0.1, 0.05])
    robot = A_B_LT @ A_LT_T @ A_T_F
    robot[:, :3, 3] += rng.normal(0, 0.05e-3, (pose_t.size, 3))
    robot[:, :3, :3] = robot[:, :3, :3] @ exp_so3(rng.normal(0, 8.7e-5, (pose_t.size, 3)))

    ft_t = np.arange(0.0, end, 1.0 / FT_RATE_HZ)
    R_LT_S = (_trajectory(ft_t, dwell, true_A) @ A_T_S)[:, :3, :3]
    wrench = gravity_wrench(PAYLOAD, R_LT_S) + np.concatenate([PAYLOAD.F0_N, PAYLOAD.M0_Nm])
    k = np.clip(np.searchsorted(dwell[:, 0], ft_t, side="right") - 1, 0, n_poses - 1)
    since_stop = ft_t - dwell[k, 0]
    wrench[:, 2] += creep_N * np.exp(-since_stop / 0.05) * (k > 0)
    moving = ft_t > dwell[k, 1]
    wrench[moving, :3] += (
        20.0 * np.sin(np.pi * (ft_t[moving] - dwell[k[moving], 1]) / move_s)[:, None]
    )
    wrench[:, :3] += rng.normal(0, FORCE_NOISE_N, (ft_t.size, 3))
    wrench[:, 3:] += rng.normal(0, TORQUE_NOISE_NM, (ft_t.size, 3))
    temp = 25.0 + 0.01 * ft_t if with_temperature else None

    true_wrench = gravity_wrench(PAYLOAD, (true_A @ A_T_S)[:, :3, :3])
    true_wrench += np.concatenate([PAYLOAD.F0_N, PAYLOAD.M0_Nm])
    dataset = Dataset(
        ForceTorqueTable(ft_t, wrench, temp),
        tracker=_pose_table(pose_t, tracker) if with_tracker else None,
        robot=_pose_table(pose_t, robot),
    )
    return Session(dataset, dwell, true_A, true_wrench)


def assert_windows_match(windows: FloatArray, dwell: FloatArray, tol_s: float) -> None:
    """Each window lies inside its dwell, within ``tol_s`` of the trimmed dwell's ends.

    The pose comes within tolerance of its final value shortly before a move ends, so a
    window may start (and end) early, never late, by up to ``tol_s``.
    """
    assert windows.shape == dwell.shape
    assert np.all(windows[:, 0] >= dwell[:, 0])
    assert np.all(windows[:, 1] <= dwell[:, 1])
    start_lead = dwell[:, 0] + DEFAULT.settle_s - windows[:, 0]
    end_lag = windows[:, 1] - (dwell[:, 1] - DEFAULT.end_margin_s)
    assert np.all((start_lead > -0.01) & (start_lead < tol_s)), start_lead
    assert np.all((end_lag > -0.01) & (end_lag < tol_s)), end_lag


# ---------------------------------------------------------------------------------------------
# find_dwell_windows
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("stream", ["tracker", "robot"])
def test_finds_every_dwell_between_smooth_moves(stream: str) -> None:
    session = smooth_session(np.random.default_rng(11))
    table = getattr(session.dataset, stream)
    windows = find_dwell_windows(table.t, table.transforms())
    assert_windows_match(windows, session.dwell, tol_s=0.2)


def test_paper_cell_streams_give_every_dwell() -> None:
    rng = np.random.default_rng(5)
    cell = paper_cell()
    streams = sample_streams(cell, identification_poses(cell, rng, n_tilted=6), rng, dwell_s=3.0)
    dwell = np.array(streams.dwell)
    for t, A in ((streams.tracker_t, streams.A_LT_T), (streams.robot_t, streams.A_B_F)):
        assert_windows_match(find_dwell_windows(t, A), dwell, tol_s=0.05)


def test_steady_slow_motion_is_not_a_dwell() -> None:
    t = np.arange(0.0, 20.0, 1.0 / POSE_RATE_HZ)
    slide = make_transform(np.broadcast_to(np.eye(3), (t.size, 3, 3)), np.outer(t, [2e-3, 0, 0]))
    turn = make_transform(exp_so3(np.outer(t, [0.0, 0.0, np.radians(0.5)])), np.zeros((t.size, 3)))
    assert find_dwell_windows(t, slide).shape == (0, 2)  # 2 mm/s
    assert find_dwell_windows(t, turn).shape == (0, 2)  # 0.5 deg/s
    still = make_transform(np.broadcast_to(np.eye(3), (t.size, 3, 3)), np.zeros((t.size, 3)))
    expected = [[DEFAULT.settle_s, t[-1] - DEFAULT.end_margin_s]]
    np.testing.assert_allclose(find_dwell_windows(t, still), expected)


def test_no_window_reaches_across_a_gap_in_the_stream() -> None:
    session = smooth_session(np.random.default_rng(2), n_poses=3)
    tracker = session.dataset.tracker
    assert tracker is not None
    gap_start, gap_end = 2.5, 2.8  # the tracker loses the T-Mac during the first dwell
    keep = (tracker.t < gap_start) | (tracker.t > gap_end)
    windows = find_dwell_windows(tracker.t[keep], tracker.transforms()[keep])
    assert windows.shape == (3, 2)
    assert windows[0, 1] < gap_start
    assert windows[0, 0] == pytest.approx(DEFAULT.settle_s, abs=0.1)


def test_criteria_change_the_windows() -> None:
    session = smooth_session(np.random.default_rng(4), n_poses=3)
    tracker = session.dataset.tracker
    assert tracker is not None
    late = find_dwell_windows(tracker.t, tracker.transforms(), DwellCriteria(settle_s=1.5))
    lead = session.dwell[:, 0] + 1.5 - late[:, 0]
    assert np.all((lead > -0.01) & (lead < 0.2))
    # windows shorter than min_duration_s are dropped
    none = DwellCriteria(min_duration_s=3.0)
    assert find_dwell_windows(tracker.t, tracker.transforms(), none).shape == (0, 2)
    # a tolerance below the tracker noise finds nothing still
    strict = DwellCriteria(position_tol_m=1e-7)
    assert find_dwell_windows(tracker.t, tracker.transforms(), strict).shape == (0, 2)


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="window_s must be positive"):
        DwellCriteria(window_s=0.0)
    with pytest.raises(ValueError, match="settle_s must be >= 0"):
        DwellCriteria(settle_s=-1.0)
    with pytest.raises(ValueError, match="gap_factor must be > 1"):
        DwellCriteria(gap_factor=1.0)
    eye = np.broadcast_to(np.eye(4), (5, 4, 4))
    with pytest.raises(ValueError, match=r"poses must have shape \(4, 4, 4\)"):
        find_dwell_windows(np.arange(4.0), eye)
    with pytest.raises(ValueError, match="ascend strictly"):
        find_dwell_windows(np.array([0.0, 1.0, 1.0, 2.0, 3.0]), eye)
    with pytest.raises(ValueError, match="N >= 2"):
        find_dwell_windows(np.zeros(1), eye[:1])


# ---------------------------------------------------------------------------------------------
# static_poses on streams
# ---------------------------------------------------------------------------------------------


def test_static_poses_average_within_the_noise() -> None:
    session = smooth_session(np.random.default_rng(21), with_temperature=True)
    poses = static_poses(session.dataset)
    assert len(poses) == 8
    assert_windows_match(np.column_stack([poses.t_start, poses.t_end]), session.dwell, 0.2)
    n = poses.n_samples
    np.testing.assert_allclose(n, (poses.t_end - poses.t_start) * FT_RATE_HZ, atol=2)
    # creep and motion are outside the windows: the means are unbiased to noise / sqrt(n)
    sigma = np.array([FORCE_NOISE_N] * 3 + [TORQUE_NOISE_NM] * 3)
    error = (poses.wrench - session.wrench) / (sigma / np.sqrt(n[:, None]))
    assert np.max(np.abs(error)) < 4.5
    assert poses.wrench_std is not None
    np.testing.assert_allclose(poses.wrench_std / sigma, 1.0, atol=0.1)
    # the tracker poses average to the true poses within their noise
    assert poses.A_LT_T is not None
    angle, distance = transform_error(poses.A_LT_T, session.A_LT_T)
    assert np.max(angle) < 1e-5
    assert np.max(distance) < 5e-6
    # the robot poses map to the same poses through the fixed frames
    assert poses.A_B_F is not None
    angle, distance = transform_error(invert(A_B_LT) @ poses.A_B_F, session.A_LT_T)
    assert np.ptp(distance) < 5e-5  # A_T_F is a constant offset: the same at every pose
    assert poses.temp_c is not None
    np.testing.assert_allclose(poses.temp_c, 25.0 + 0.01 * (poses.t_start + poses.t_end) / 2)


def test_without_the_settling_margin_creep_biases_the_mean() -> None:
    session = smooth_session(np.random.default_rng(21))
    poses = static_poses(session.dataset, DwellCriteria(settle_s=0.0))
    bias = poses.wrench[1:, 2] - session.wrench[1:, 2]  # pose 0 starts at rest
    assert np.all(bias > 0.03)  # 5 N * 50 ms / ~2.7 s ~ 0.09 N, noise / sqrt(n) ~ 0.006 N


def test_static_poses_from_the_robot_stream_alone() -> None:
    session = smooth_session(np.random.default_rng(8), with_tracker=False)
    poses = static_poses(session.dataset, min_poses=8)
    assert poses.A_LT_T is None
    assert poses.A_B_F is not None
    assert_windows_match(np.column_stack([poses.t_start, poses.t_end]), session.dwell, 0.2)


def test_paper_cell_static_poses() -> None:
    rng = np.random.default_rng(6)
    cell = paper_cell()
    A_B_F = identification_poses(cell, rng, n_tilted=6)
    streams = sample_streams(cell, A_B_F, rng, dwell_s=3.0)
    dataset = Dataset(
        ForceTorqueTable(streams.ft_t, streams.wrench),
        tracker=_pose_table(streams.tracker_t, streams.A_LT_T),
        robot=_pose_table(streams.robot_t, streams.A_B_F),
    )
    poses = static_poses(dataset, min_poses=8)
    assert poses.A_B_F is not None
    assert poses.A_LT_T is not None
    # the robot's reported pose is constant within a dwell (a systematic pose error)
    mid = np.searchsorted(streams.robot_t, (poses.t_start + poses.t_end) / 2)
    angle, distance = transform_error(poses.A_B_F, streams.A_B_F[mid])
    assert np.max(angle) < 1e-9
    assert np.max(distance) < 1e-9
    # the wrench means match the gravity model at the true sensor poses
    R_LT_S = (cell.A_LT_B @ A_B_F @ cell.A_F_S)[:, :3, :3]
    truth = gravity_wrench(cell.payload, R_LT_S)
    truth += np.concatenate([cell.payload.F0_N, cell.payload.M0_Nm])
    sigma = np.array([0.3] * 3 + [0.03] * 3) / np.sqrt(poses.n_samples[:, None])
    assert np.max(np.abs(poses.wrench - truth) / sigma) < 4.5


def test_a_window_without_samples_of_a_stream_is_discarded() -> None:
    session = smooth_session(np.random.default_rng(9), n_poses=5)
    ds = session.dataset
    assert ds.robot is not None
    # the robot stream stops after the third dwell
    keep = ds.robot.t < session.dwell[2, 1] + 0.5
    robot = PoseTable(ds.robot.t[keep], ds.robot.xyz[keep], ds.robot.q_wxyz[keep])
    poses = static_poses(Dataset(ds.ft, ds.tracker, robot))
    assert len(poses) == 3
    assert len(poses.discarded) == 2
    assert "robot.csv has 0 samples (need 2)" in poses.discarded[0]


def test_a_held_pose_over_a_move_is_not_static_by_the_wrench() -> None:
    # A pose stream held at its last value while the robot moved (a publisher that repeats
    # a stale pose) looks still across the move; the wrench tells it is not.
    session = smooth_session(np.random.default_rng(12), n_poses=4)
    ds = session.dataset
    assert ds.tracker is not None
    t = ds.tracker.t
    held = (t > session.dwell[1, 1]) & (t < session.dwell[2, 0] + 1.0)
    last = int(np.flatnonzero(t <= session.dwell[1, 1])[-1])
    xyz, q = ds.tracker.xyz.copy(), ds.tracker.q_wxyz.copy()
    xyz[held], q[held] = xyz[last], q[last]
    tracker = PoseTable(t, xyz, q)
    poses = static_poses(Dataset(ds.ft, tracker, None))
    assert len(poses) == 3
    assert any("not static" in reason for reason in poses.discarded), poses.discarded
    sigma = np.array([FORCE_NOISE_N] * 3 + [TORQUE_NOISE_NM] * 3)
    kept = [0, 2, 3]
    error = (poses.wrench - session.wrench[kept]) / (sigma / np.sqrt(poses.n_samples[:, None]))
    assert np.max(np.abs(error)) < 4.5
    # without the wrench's test the window over the move is kept, and its mean is off
    blind = static_poses(
        Dataset(ds.ft, tracker, None), DwellCriteria(wrench_step_N=1e9, wrench_step_Nm=1e9)
    )
    assert len(blind) == 4
    assert np.max(np.abs(blind.wrench[1, :3] - session.wrench[1, :3])) > 1.0


def test_the_wrench_step_is_beyond_the_noise() -> None:
    rng = np.random.default_rng(4)
    sigma = np.array([FORCE_NOISE_N] * 3 + [TORQUE_NOISE_NM] * 3)
    still = rng.normal(0.0, 1.0, (2000, 6)) * sigma
    assert wrench_step(still) == (0.0, 0.0)
    stepped = still.copy()
    stepped[1000:, 0] += 2.0
    stepped[1000:, 4] += 0.3
    step_N, step_Nm = wrench_step(stepped)
    # 2 N less five standard errors of the halves' difference (5 * 0.52 * 0.045 = 0.12 N)
    assert step_N == pytest.approx(2.0 - 5 * np.sqrt(3) * 0.3 * np.sqrt(2 / 1000), abs=0.06)
    assert step_Nm == pytest.approx(0.3 - 5 * np.sqrt(3) * 0.03 * np.sqrt(2 / 1000), abs=0.006)


def test_too_few_windows_raise_saying_what_was_found() -> None:
    session = smooth_session(np.random.default_rng(3), n_poses=2)
    with pytest.raises(EstimationError) as excinfo:
        static_poses(session.dataset, min_poses=3)
    message = str(excinfo.value)
    assert "found 2 usable dwell windows in tracker.csv, fewer than the 3 needed" in message
    assert re.search(r"lasted \[3\.\d\d, 3\.\d\d\] s", message)  # the spans found
    short = smooth_session(np.random.default_rng(3), n_poses=4, dwell_s=1.2)
    with pytest.raises(EstimationError, match=r"found 0 usable dwell windows") as excinfo:
        static_poses(short.dataset)
    durations = str(excinfo.value).split("lasted [")[1].split("]")[0].split(", ")
    assert len(durations) == 4
    assert all(1.2 <= float(d) < 1.5 for d in durations)


# ---------------------------------------------------------------------------------------------
# static-pose tables
# ---------------------------------------------------------------------------------------------


def _table_dataset(rng: np.random.Generator, k: int) -> tuple[Dataset, FloatArray, FloatArray]:
    t = np.arange(0.0, 10.0 * k, 10.0)
    A_LT_T = make_transform(random_rotation(rng, k), rng.normal(size=(k, 3)))
    A_B_F = make_transform(random_rotation(rng, k), rng.normal(size=(k, 3)))
    ft = ForceTorqueTable(t, rng.normal(size=(k, 6)), 20.0 + rng.normal(size=k))
    dataset = Dataset(ft, _pose_table(t, A_LT_T), _pose_table(t, A_B_F))
    return dataset, A_LT_T, A_B_F


def test_a_static_pose_table_gives_its_rows() -> None:
    dataset, A_LT_T, A_B_F = _table_dataset(np.random.default_rng(12), 6)
    poses = static_poses(dataset)
    assert isinstance(poses, StaticPoseSet)
    assert len(poses) == 6
    np.testing.assert_array_equal(poses.wrench, dataset.ft.wrench)
    np.testing.assert_array_equal(poses.t_start, dataset.ft.t)
    np.testing.assert_array_equal(poses.t_end, dataset.ft.t)
    np.testing.assert_array_equal(poses.n_samples, np.ones(6))
    np.testing.assert_array_equal(poses.temp_c, dataset.ft.temp_c)
    assert poses.wrench_std is None
    assert poses.A_LT_T is not None
    assert poses.A_B_F is not None
    np.testing.assert_allclose(poses.A_LT_T, A_LT_T, atol=1e-14)
    np.testing.assert_allclose(poses.A_B_F, A_B_F, atol=1e-14)


def test_static_pose_table_layout_choices() -> None:
    dataset, _, _ = _table_dataset(np.random.default_rng(13), 4)
    with pytest.raises(EstimationError, match="the static-pose table has 4 rows, fewer than"):
        static_poses(dataset, min_poses=5)
    with pytest.raises(EstimationError, match="found 0 usable dwell windows"):
        static_poses(dataset, layout="stream")
    streams = smooth_session(np.random.default_rng(1), n_poses=3).dataset
    with pytest.raises(ValueError, match="same t column in every file"):
        static_poses(streams, layout="table")
    with pytest.raises(ValueError, match="layout must be"):
        static_poses(streams, layout="tables")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="min_poses must be >= 1"):
        static_poses(streams, min_poses=0)


def test_static_pose_set_checks_shapes() -> None:
    k = np.zeros(2)
    with pytest.raises(ValueError, match=r"wrench must have shape \(2, 6\)"):
        StaticPoseSet(
            k, k, np.zeros((3, 6)), None, np.ones(2, np.int64), None, np.zeros((2, 4, 4)), None
        )
    with pytest.raises(ValueError, match="needs tracker poses, robot poses or both"):
        StaticPoseSet(k, k, np.zeros((2, 6)), None, np.ones(2, np.int64), None, None, None)
