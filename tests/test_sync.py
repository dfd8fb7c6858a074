"""Pose synchroniser: SLERP against scipy, exact samples, the robot fallback through the
global model, staleness, extrapolation, the clock model's latency, and the counters."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from ftbridge import sample_core
from ftbridge.daemon.runtime.clock import ClockConfig, StreamClock
from ftbridge.daemon.runtime.sync import (
    PoseFloats,
    PoseSynchroniser,
    SyncConfig,
    SyncFrames,
    _pose_floats,
)
from ftbridge.estimator.frames import (
    exp_so3,
    invert,
    make_transform,
    quat_wxyz_to_matrix,
    random_rotation,
    rotation_angle,
)
from ftbridge.estimator.global_model import sensor_pose_from_robot, solve_global_model

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]
Trajectory = Callable[[float], FloatArray]

MS = 1_000_000
EXACT = 1e-12
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def random_transform(rng: np.random.Generator, reach_m: float = 1.0) -> FloatArray:
    return make_transform(random_rotation(rng), rng.uniform(-reach_m, reach_m, 3))


def constant_twist(rng: np.random.Generator) -> Trajectory:
    """Sensor pose ``S(t) = (R_0 exp(omega t), p_0 + v t)``, ``t`` in s: a geodesic in
    orientation and a line in position, so interpolating its samples reproduces it."""
    R0 = random_rotation(rng)
    p0 = rng.uniform(-1.0, 1.0, 3)
    omega = rng.normal(size=3)
    omega *= 0.8 / np.linalg.norm(omega)  # 0.8 rad/s
    v = rng.uniform(-0.2, 0.2, 3)

    def pose(t_s: float) -> FloatArray:
        return make_transform(R0 @ exp_so3(omega * t_s), p0 + v * t_s)

    return pose


class Cell:
    """The calibrated transforms and a sensor trajectory seen by both pose streams."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.A_T_S = random_transform(rng, 0.2)
        self.A_F_S = random_transform(rng, 0.3)
        self.A_LT_B = random_transform(rng, 3.0)
        self.sensor = constant_twist(rng)

    def tmac_pose(self, t_s: float) -> FloatArray:
        # A_LT_S = A_LT_T A_T_S
        return self.sensor(t_s) @ invert(self.A_T_S)

    def flange_pose(self, t_s: float) -> FloatArray:
        # A_LT_S = A_LT_B A_B_F A_F_S
        return invert(self.A_LT_B) @ self.sensor(t_s) @ invert(self.A_F_S)

    def frames(self) -> SyncFrames:
        return SyncFrames(A_T_S=self.A_T_S, A_F_S=self.A_F_S, A_LT_B=self.A_LT_B)


def ns(t_s: float) -> int:
    return round(t_s * 1e9)


def feed(
    sync: PoseSynchroniser,
    cell: Cell,
    *,
    tracker_s: list[float] | None = None,
    robot_s: list[float] | None = None,
) -> None:
    """Push the samples of both streams in time order."""
    events = [(t, "tracker") for t in tracker_s or []] + [(t, "robot") for t in robot_s or []]
    for t_s, source in sorted(events):
        if source == "tracker":
            sync.add_tracker(ns(t_s), cell.tmac_pose(t_s))
        else:
            sync.add_robot(ns(t_s), cell.flange_pose(t_s))


def grid(start_s: float, stop_s: float, step_s: float) -> list[float]:
    return [float(t) for t in np.arange(start_s, stop_s, step_s)]


# --- quaternions and SLERP -----------------------------------------------------------------


@settings(derandomize=True, deadline=None, max_examples=60)
@given(seed=seeds, angle_scale=st.sampled_from([1e-9, 1e-5, 1e-2, 1.0, 10.0]))
def test_slerp_equals_scipy_slerp(seed: int, angle_scale: float) -> None:
    """Random pairs of poses, from nearly equal to nearly opposite orientations (scale 10
    gives angles up to pi, so both hemispheres of the quaternion sign occur)."""
    rng = np.random.default_rng(seed)
    A_T_S = random_transform(rng, 0.2)
    A_LT_S0 = random_transform(rng)
    A_LT_S1 = make_transform(
        A_LT_S0[:3, :3] @ exp_so3(rng.normal(size=3) * angle_scale * 0.3),
        rng.uniform(-1.0, 1.0, 3),
    )
    sync = PoseSynchroniser(SyncFrames(A_T_S=A_T_S))
    t0_ns, t1_ns = 10**15, 10**15 + 4 * MS
    sync.add_tracker(t0_ns, A_LT_S0 @ invert(A_T_S))
    sync.add_tracker(t1_ns, A_LT_S1 @ invert(A_T_S))
    R_pair = Rotation.from_matrix(np.stack([A_LT_S0[:3, :3], A_LT_S1[:3, :3]]))
    reference = Slerp([0.0, float(t1_ns - t0_ns)], R_pair)
    for t_ns in sorted(rng.integers(t0_ns, t1_ns + 1, size=20).tolist()):
        pose = sync.pose_at(t_ns)
        u = (t_ns - t0_ns) / (t1_ns - t0_ns)
        expected_R = reference([float(t_ns - t0_ns)]).as_matrix()[0]
        np.testing.assert_allclose(pose.R_P_S, expected_R, rtol=0.0, atol=EXACT)
        expected_p = A_LT_S0[:3, 3] + u * (A_LT_S1[:3, 3] - A_LT_S0[:3, 3])
        np.testing.assert_allclose(pose.position_m, expected_p, rtol=0.0, atol=EXACT)
        np.testing.assert_allclose(
            quat_wxyz_to_matrix(pose.quat_wxyz), pose.R_P_S, rtol=0.0, atol=EXACT
        )
        assert (pose.source, pose.stale, pose.extrapolated) == ("tracker", False, False)


def test_the_samples_are_returned_at_their_own_times() -> None:
    rng = np.random.default_rng(2)
    A_T_S = random_transform(rng, 0.2)
    sync = PoseSynchroniser(SyncFrames(A_T_S=A_T_S))
    times = [10**12 + k * 4 * MS for k in range(12)]
    A_LT_T = [random_transform(rng) for _ in times]
    for t_ns, A in zip(times, A_LT_T, strict=True):
        sync.add_tracker(t_ns, A)
    for t_ns, A in zip(times, A_LT_T, strict=True):
        pose = sync.pose_at(t_ns)
        np.testing.assert_allclose(pose.A_P_S, A @ A_T_S, rtol=0.0, atol=EXACT)
        assert pose.t_ns == pose.pose_time_ns == t_ns
        assert not pose.stale
        assert not pose.extrapolated


def test_interpolation_follows_a_constant_twist() -> None:
    rng = np.random.default_rng(3)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    feed(sync, cell, tracker_s=grid(0.0, 0.2, 0.004))
    for t_s in rng.uniform(0.0, 0.196, 50):
        np.testing.assert_allclose(
            sync.pose_at(ns(t_s)).A_P_S, cell.sensor(ns(t_s) / 1e9), rtol=0.0, atol=1e-12
        )


# --- fallback, staleness, extrapolation ----------------------------------------------------


def test_a_beam_break_falls_back_to_the_global_model_and_back() -> None:
    rng = np.random.default_rng(4)
    cell = Cell(rng)
    sync = PoseSynchroniser(cell.frames())
    before, after = grid(0.0, 0.4, 0.004), grid(0.6, 1.0, 0.004)
    robot = grid(0.001, 1.0, 0.004)
    feed(sync, cell, tracker_s=before + after, robot_s=robot)
    sync.add_tracker(ns(0.4), None)  # the BEAM_BROKEN event, after the last record
    queries = grid(0.0105, 0.98, 0.001)  # between the samples of both streams
    served = {"tracker": 0, "robot": 0}
    for t_s in queries:
        pose = sync.pose_at(ns(t_s))
        in_break = before[-1] < t_s < after[0]
        assert pose.source == ("robot" if in_break else "tracker")
        assert not pose.stale
        assert not pose.extrapolated
        assert pose.frame == "tracker"
        np.testing.assert_allclose(pose.A_P_S, cell.sensor(ns(t_s) / 1e9), rtol=0.0, atol=1e-9)
        served[pose.source] += 1
    counters = sync.counters()
    assert counters.served_tracker == served["tracker"]
    assert (
        counters.served_robot == served["robot"] == sum(before[-1] < t < after[0] for t in queries)
    )
    assert (counters.fallbacks, counters.stale, counters.source) == (1, 0, "tracker")


def test_the_fallback_pose_is_the_global_model_prediction() -> None:
    rng = np.random.default_rng(5)
    cell = Cell(rng)
    sync = PoseSynchroniser(cell.frames())
    robot = grid(0.0, 0.1, 0.004)
    feed(sync, cell, robot_s=robot)
    for t_s in robot:
        pose = sync.pose_at(ns(t_s))
        predicted = sensor_pose_from_robot((cell.A_F_S, cell.A_LT_B), cell.flange_pose(t_s))
        assert pose.source == "robot"
        np.testing.assert_allclose(pose.A_P_S, predicted, rtol=0.0, atol=EXACT)
    # no tracker sample ever arrived: one fallback, however long it lasts
    assert sync.counters().fallbacks == 1


def test_the_synchroniser_can_be_built_from_a_fitted_global_model() -> None:
    rng = np.random.default_rng(6)
    cell = Cell(rng)
    A_B_F = make_transform(random_rotation(rng, 6), rng.uniform(-1.0, 1.0, (6, 3)))
    A_LT_T = cell.A_LT_B @ A_B_F @ cell.A_F_S @ invert(cell.A_T_S)
    fit = solve_global_model(A_B_F, A_LT_T, cell.A_T_S)
    sync = PoseSynchroniser.from_global_model(fit, cell.A_T_S)
    for k, t_ns in enumerate((0, 4 * MS)):
        sync.add_robot(t_ns, A_B_F[k])
    np.testing.assert_allclose(
        sync.pose_at(0).A_P_S, sensor_pose_from_robot(fit, A_B_F[0]), rtol=0.0, atol=EXACT
    )
    np.testing.assert_allclose(sync.pose_at(0).A_P_S, A_LT_T[0] @ cell.A_T_S, atol=1e-9)


def test_a_sample_without_a_pose_is_not_interpolated_across() -> None:
    """'Not enough LEDs' for one record: the 8 ms around it are not bridged, although they
    are shorter than the largest gap."""
    rng = np.random.default_rng(7)
    cell = Cell(rng)
    tracker_only = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    both = PoseSynchroniser(cell.frames())
    tracker = grid(0.0, 0.1, 0.004)
    hidden = tracker[12]
    for t_s in tracker:
        A_LT_T = None if t_s == hidden else cell.tmac_pose(t_s)
        both.add_robot(ns(t_s + 0.002), cell.flange_pose(t_s + 0.002))
        both.add_tracker(ns(t_s), A_LT_T)
        tracker_only.add_tracker(ns(t_s), A_LT_T)
    for t_s in (hidden - 0.003, hidden - 0.001, hidden + 0.001, hidden + 0.003):
        assert tracker_only.pose_at(ns(t_s)).stale
        assert both.pose_at(ns(t_s)).source == "robot"
    assert both.pose_at(ns(hidden + 0.0045)).source == "tracker"


def test_the_largest_gap_decides_between_interpolation_and_fallback() -> None:
    rng = np.random.default_rng(8)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S), SyncConfig(tracker_max_gap_s=0.010))
    feed(sync, cell, tracker_s=[0.0, 0.010, 0.0201])
    assert sync.pose_at(ns(0.005)).source == "tracker"  # 10 ms apart: bridged
    assert sync.pose_at(ns(0.015)).stale  # 10.1 ms apart: not


def test_without_a_fresh_source_the_last_pose_is_returned_marked_stale() -> None:
    rng = np.random.default_rng(9)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    never = sync.pose_at(ns(0.05))
    assert (never.stale, never.source, never.pose_time_ns, never.age_ns) == (
        True,
        "none",
        None,
        None,
    )
    assert np.all(np.isnan(never.A_P_S))
    assert np.all(np.isnan(never.quat_wxyz))
    tracker = grid(0.0, 0.1, 0.004)
    feed(sync, cell, tracker_s=tracker)
    newest_ns = ns(tracker[-1])
    between = sync.pose_at(newest_ns - 2 * MS)
    assert (between.extrapolated, between.age_ns) == (False, 0)
    last_fresh = sync.pose_at(newest_ns + 8 * MS)  # at the limit of the extrapolation
    assert last_fresh.extrapolated
    assert not last_fresh.stale
    assert last_fresh.age_ns == 8 * MS  # t minus the newest sample's time
    stale = sync.pose_at(newest_ns + 8 * MS + 1)
    assert (stale.stale, stale.source, stale.extrapolated) == (True, "none", False)
    assert stale.age_ns == 8 * MS + 1  # t minus the time of the pose served last
    assert stale.t_ns == newest_ns + 8 * MS + 1
    assert stale.pose_time_ns == last_fresh.t_ns
    np.testing.assert_array_equal(stale.A_P_S, last_fresh.A_P_S)
    assert sync.pose_at(ns(-0.001)).stale  # before the oldest buffered sample
    counters = sync.counters()
    assert (counters.stale, counters.extrapolated, counters.served_tracker) == (3, 1, 2)
    assert counters.source == "none"


def test_extrapolation_continues_the_motion_and_yields_to_new_samples() -> None:
    rng = np.random.default_rng(10)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    tracker = grid(0.0, 0.1, 0.004)
    feed(sync, cell, tracker_s=tracker)
    t_s = tracker[-1] + 0.003
    ahead = sync.pose_at(ns(t_s))
    assert ahead.extrapolated
    assert ahead.source == "tracker"
    np.testing.assert_allclose(ahead.A_P_S, cell.sensor(ns(t_s) / 1e9), rtol=0.0, atol=1e-9)
    # once the next sample arrives the same time is interpolated, no longer extrapolated
    feed(sync, cell, tracker_s=[tracker[-1] + 0.004])
    again = sync.pose_at(ns(t_s))
    assert not again.extrapolated
    np.testing.assert_allclose(again.A_P_S, ahead.A_P_S, rtol=0.0, atol=1e-9)
    assert sync.counters().extrapolated == 1


def test_after_a_gap_the_newest_sample_is_held_not_extrapolated_from_stale_motion() -> None:
    rng = np.random.default_rng(11)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    feed(sync, cell, tracker_s=[0.0, 0.004, 0.5])  # the beam came back at 0.5 s
    pose = sync.pose_at(ns(0.502))
    assert pose.extrapolated
    np.testing.assert_allclose(pose.A_P_S, cell.sensor(0.5), rtol=0.0, atol=EXACT)


def test_the_clock_latency_shifts_the_lookup() -> None:
    """The tracker reports each pose 3 ms after measuring it (on top of the receipt jitter).
    With that latency in its clock model, the pose at an F/T acquisition time is right; without
    it, it lags by 3 ms of motion."""
    rng = np.random.default_rng(12)
    cell = Cell(rng)
    latency_ns = 3 * MS
    host0 = 10**13
    errors = {}
    for configured in (0, latency_ns):
        clock = StreamClock(ClockConfig(latency_ns=configured))
        sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
        for k in range(6 * 250):
            acquired_ns = host0 + k * 4 * MS  # on the host clock
            device_ns = 5 * 10**17 + k * 4 * MS
            received_ns = acquired_ns + latency_ns + round(rng.exponential(100e3))
            t_ns = clock.update(device_ns, received_ns)
            sync.add_tracker(t_ns, cell.tmac_pose((acquired_ns - host0) / 1e9))
        worst = 0.0
        for t_ns in range(host0 + 5 * 10**9, host0 + 5 * 10**9 + 100 * MS, 1_000_003):
            truth = cell.sensor((t_ns - host0) / 1e9)
            R_rel = truth[:3, :3].T @ sync.pose_at(t_ns).R_P_S
            worst = max(worst, float(rotation_angle(R_rel)))
        errors[configured] = worst
    assert errors[latency_ns] < 1e-5  # rad: microseconds of clock error at 0.8 rad/s
    assert errors[0] > 0.8 * 0.8 * latency_ns / 1e9  # about 2.4 mrad


# --- configurations ------------------------------------------------------------------------


def test_robot_only_poses_are_in_the_base_frame() -> None:
    rng = np.random.default_rng(13)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_F_S=cell.A_F_S))
    assert sync.frame == "base"
    robot = grid(0.0, 0.05, 0.004)
    feed(sync, cell, robot_s=robot)
    for t_s in robot:
        pose = sync.pose_at(ns(t_s))
        assert (pose.source, pose.frame) == ("robot", "base")
        np.testing.assert_allclose(
            pose.A_P_S, cell.flange_pose(t_s) @ cell.A_F_S, rtol=0.0, atol=EXACT
        )
    counters = sync.counters()
    assert (counters.served_robot, counters.fallbacks) == (len(robot), 0)


def test_robot_alone_can_map_into_the_tracker_frame() -> None:
    rng = np.random.default_rng(14)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_F_S=cell.A_F_S, A_LT_B=cell.A_LT_B))
    assert sync.frame == "tracker"
    feed(sync, cell, robot_s=[0.0, 0.004])
    np.testing.assert_allclose(sync.pose_at(ns(0.002)).A_P_S, cell.sensor(0.002), atol=1e-12)
    assert sync.counters().fallbacks == 0


def test_samples_not_newer_than_the_newest_are_dropped() -> None:
    rng = np.random.default_rng(15)
    cell = Cell(rng)
    sync = PoseSynchroniser(cell.frames())
    feed(sync, cell, tracker_s=[0.0, 0.004], robot_s=[0.0, 0.004])
    sync.add_tracker(ns(0.004), cell.tmac_pose(0.0))
    sync.add_tracker(ns(0.002), cell.tmac_pose(0.0))
    sync.add_robot(ns(0.001), cell.flange_pose(0.0))
    assert sync.counters().out_of_order == 3
    np.testing.assert_allclose(sync.pose_at(ns(0.004)).A_P_S, cell.sensor(0.004), atol=EXACT)


def test_returned_poses_are_read_only() -> None:
    rng = np.random.default_rng(16)
    cell = Cell(rng)
    sync = PoseSynchroniser(SyncFrames(A_T_S=cell.A_T_S))
    feed(sync, cell, tracker_s=[0.0, 0.004])
    pose = sync.pose_at(ns(0.001))
    for array in (pose.A_P_S, pose.R_P_S, pose.position_m):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0.0


def test_bad_frames_are_refused() -> None:
    rng = np.random.default_rng(17)
    X, Y, A_T_S = (random_transform(rng) for _ in range(3))
    with pytest.raises(ValueError, match="configure a pose source"):
        SyncFrames()
    with pytest.raises(ValueError, match="needs A_LT_B"):
        SyncFrames(A_T_S=A_T_S, A_F_S=X)
    with pytest.raises(ValueError, match="needs A_F_S"):
        SyncFrames(A_T_S=A_T_S, A_LT_B=Y)
    sheared = A_T_S.copy()
    sheared[0, 1] += 0.1
    with pytest.raises(ValueError, match="A_T_S"):
        SyncFrames(A_T_S=sheared)
    with pytest.raises(ValueError, match=r"one \(4, 4\)"):
        SyncFrames(A_T_S=np.stack([A_T_S, A_T_S]))
    tracker_only = PoseSynchroniser(SyncFrames(A_T_S=A_T_S))
    with pytest.raises(ValueError, match="robot stream is not configured"):
        tracker_only.add_robot(0, X)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        tracker_only.add_tracker(0, np.eye(3))
    robot_only = PoseSynchroniser(SyncFrames(A_F_S=X))
    with pytest.raises(ValueError, match="tracker stream is not configured"):
        robot_only.add_tracker(0, A_T_S)


@pytest.mark.parametrize(
    "bad",
    [
        {"tracker_max_gap_s": -0.001},
        {"robot_max_gap_s": float("inf")},
        {"max_extrapolation_s": "5 ms"},
        {"buffer_size": 1},
        {"buffer_size": 64.0},
    ],
)
def test_bad_sync_configuration_is_refused(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        SyncConfig(**bad)  # type: ignore[arg-type]


CORES: tuple[sample_core.CoreName, ...] = (
    ("python", "compiled") if sample_core.available() else ("python",)
)


@pytest.mark.parametrize("core", CORES)
def test_the_tracker_product_has_the_bits_of_the_matrix_product(
    core: sample_core.CoreName,
) -> None:
    # add_tracker multiplies with ndarray.dot where both are C-contiguous; the pose it keeps
    # must be that of A_LT_T @ A_T_S exactly, whatever layout A_LT_T comes in, either core
    rng = np.random.default_rng(11)
    A_T_S = make_transform(exp_so3(rng.normal(size=3)), rng.normal(size=3))
    with sample_core.using(core):
        sync = PoseSynchroniser(SyncFrames(A_T_S=A_T_S), SyncConfig(buffer_size=3000))
    kept: list[PoseFloats | None] = []  # what add_tracker hands the buffer, either core's
    push = sync._push_tracker
    assert push is not None

    def keep(t_ns: int, pose: PoseFloats | None) -> None:
        kept.append(pose)
        push(t_ns, pose)

    sync._push_tracker = keep
    expected = []
    for k in range(3000):
        A = make_transform(exp_so3(rng.normal(size=3) * 2.0), rng.normal(size=3) * 3.0)
        layouts = (A, np.asfortranarray(A), np.stack([A, A], axis=-1)[..., 0], A.tolist())
        given_A = layouts[k % 4]
        sync.add_tracker(1000 * (k + 1), given_A)
        expected.append(_pose_floats(np.asarray(given_A) @ A_T_S))
    assert kept == expected


@pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON)
def test_the_compiled_pose_floats_are_the_python_ones() -> None:
    with sample_core.using("compiled"):
        core = sample_core.compiled()
    assert core is not None
    rng = np.random.default_rng(12)
    matrices = [np.eye(4)]
    for axis in np.eye(3):  # half turns: each of Shepperd's branches
        matrices.append(make_transform(exp_so3(np.pi * axis), rng.normal(size=3)))
        matrices.append(make_transform(exp_so3((np.pi - 1e-3) * axis), rng.normal(size=3)))
    matrices += [make_transform(random_rotation(rng), rng.normal(size=3)) for _ in range(2000)]
    # not rotations: whatever the reference makes of them (Shepperd's largest diagonal term
    # keeps its square root's argument at 1 or more: it never raises for these)
    matrices += [
        np.zeros((4, 4)),
        np.diag([-1.0, -1.0, -1.0, 1.0]) * 2.0,
        np.full((4, 4), np.nan),
        np.full((4, 4), np.inf),
        rng.normal(size=(4, 4)),
    ]
    for A in matrices:
        for given_A in (A, np.asfortranarray(A)):
            expected = _pose_floats(given_A)
            got = core.pose_floats(given_A)
            assert got is not None
            assert np.array(got).tobytes() == np.array(expected).tobytes()
    assert core.pose_floats(np.eye(3)) is None
    assert core.pose_floats(np.eye(4, dtype=np.float32)) is None
    assert core.pose_floats([[1.0] * 4] * 4) is None
