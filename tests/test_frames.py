"""SE(3) and quaternion conventions: properties on random transforms, and literal cases."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from ftbridge.estimator.frames import (
    canonical_quat_wxyz_floats,
    check_transform,
    exp_so3,
    invert,
    log_so3,
    make_transform,
    matrix_to_quat_wxyz,
    mean_rotation,
    pose_from_xyz_quat,
    pose_from_xyz_quat_floats,
    pose_to_xyz_quat,
    project_to_so3,
    quat_wxyz_to_matrix,
    quaternion_from_matrix_floats,
    random_rotation,
    rotation_angle,
    skew,
    transform_error,
)

pytestmark = pytest.mark.offline

PROPERTY = settings(derandomize=True, deadline=None, max_examples=200)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


def _random_transform(seed: int, n: int | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    shape = (3,) if n is None else (n, 3)
    return make_transform(random_rotation(rng, n), rng.uniform(-3.0, 3.0, shape))


@PROPERTY
@given(seeds)
def test_inverse_composes_to_identity(seed: int) -> None:
    A = _random_transform(seed, 5)
    np.testing.assert_allclose(invert(A) @ A, np.broadcast_to(np.eye(4), (5, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(invert(A), np.linalg.inv(A), atol=1e-12)


@PROPERTY
@given(seeds)
def test_chains_read_left_to_right(seed: int) -> None:
    # p_X = A_X_Y p_Y and p_Y = A_Y_Z p_Z give p_X = (A_X_Y A_Y_Z) p_Z
    A_X_Y, A_Y_Z = _random_transform(seed), _random_transform(seed + 1)
    p_Z = np.append(np.random.default_rng(seed).normal(size=3), 1.0)
    np.testing.assert_allclose(A_X_Y @ (A_Y_Z @ p_Z), (A_X_Y @ A_Y_Z) @ p_Z, atol=1e-12)


def _scipy_wxyz(R: np.ndarray) -> np.ndarray:
    return np.roll(Rotation.from_matrix(R).as_quat(canonical=True), 1)


def test_the_float_quaternion_of_one_matrix_is_scipys() -> None:
    rng = np.random.default_rng(1)
    near_half_turns = [
        exp_so3((np.pi - 1e-9) * axis / np.linalg.norm(axis)) for axis in rng.normal(size=(5, 3))
    ]
    for R in [*random_rotation(rng, 300), np.eye(3), *near_half_turns]:
        np.testing.assert_allclose(
            canonical_quat_wxyz_floats(R), _scipy_wxyz(R), rtol=0.0, atol=1e-14
        )
        floats = quaternion_from_matrix_floats(*R.ravel().tolist())  # the sign is either
        np.testing.assert_allclose(quat_wxyz_to_matrix(np.array(floats)), R, rtol=0.0, atol=1e-14)
    # exact half turns (w = 0): scipy's canonical sign, the first non-zero of x, y, z positive
    for R in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        q = np.array(canonical_quat_wxyz_floats(R))
        np.testing.assert_array_equal(q, _scipy_wxyz(R))
        assert q[0] == 0.0
        assert q[1:].max() == 1.0
    # about (0, 1, -1) / sqrt(2): x = 0, y > 0 first
    R = exp_so3(np.pi * np.array([0.0, 1.0, -1.0]) / np.sqrt(2.0))
    R = np.round(R, 12)  # exact zeros where the half turn has them
    np.testing.assert_allclose(canonical_quat_wxyz_floats(R), _scipy_wxyz(R), atol=1e-12)
    assert canonical_quat_wxyz_floats(R)[2] > 0.0


@PROPERTY
@given(seeds)
def test_quaternion_round_trip_is_scalar_first_and_canonical(seed: int) -> None:
    R = random_rotation(np.random.default_rng(seed), 4)
    q = matrix_to_quat_wxyz(R)
    assert np.all(q[:, 0] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), R, atol=1e-12)
    # q and -q are the same rotation
    np.testing.assert_allclose(quat_wxyz_to_matrix(-q), R, atol=1e-12)


@PROPERTY
@given(seeds)
def test_pose_round_trip(seed: int) -> None:
    A = _random_transform(seed, 3)
    xyz, q = pose_to_xyz_quat(A)
    np.testing.assert_allclose(pose_from_xyz_quat(xyz, q), A, atol=1e-12)


@PROPERTY
@given(seeds, st.floats(-9e-4, 9e-4))
def test_pose_from_floats_equals_the_array_form(seed: int, norm_error: float) -> None:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q *= (1.0 + norm_error) / np.linalg.norm(q)  # within the unit tolerance, not exactly 1
    xyz = rng.normal(size=3)
    np.testing.assert_allclose(
        pose_from_xyz_quat_floats(tuple(xyz.tolist()), tuple(q.tolist())),
        pose_from_xyz_quat(xyz, q),
        atol=1e-14,
    )


@pytest.mark.parametrize("q", [(1.01, 0.0, 0.0, 0.0), (float("nan"), 0.0, 0.0, 0.0)])
def test_pose_from_floats_rejects_what_the_array_form_rejects(q: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="not unit length"):
        pose_from_xyz_quat(np.zeros(3), q)
    with pytest.raises(ValueError, match="not unit length"):
        pose_from_xyz_quat_floats((0.0, 0.0, 0.0), (q[0], q[1], q[2], q[3]))


@PROPERTY
@given(st.lists(st.floats(-3.1, 3.1), min_size=3, max_size=3))
def test_exp_log_round_trip(v: list[float]) -> None:
    rotvec = np.array(v)
    if np.linalg.norm(rotvec) >= np.pi - 1e-6:
        rotvec *= (np.pi - 1e-3) / np.linalg.norm(rotvec)
    np.testing.assert_allclose(log_so3(exp_so3(rotvec)), rotvec, atol=1e-9)
    assert rotation_angle(exp_so3(rotvec)) == pytest.approx(np.linalg.norm(rotvec), abs=1e-9)


@PROPERTY
@given(seeds)
def test_skew_is_the_cross_product(seed: int) -> None:
    u, v = np.random.default_rng(seed).normal(size=(2, 3))
    np.testing.assert_allclose(skew(u) @ v, np.cross(u, v), atol=1e-12)
    np.testing.assert_allclose(skew(u), -skew(u).T)


@PROPERTY
@given(seeds)
def test_projection_recovers_a_perturbed_rotation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = random_rotation(rng)
    R_hat = project_to_so3(R + rng.normal(0.0, 1e-3, (3, 3)))
    check_transform(make_transform(R_hat, np.zeros(3)), tol=1e-12)
    assert rotation_angle(R.T @ R_hat) < 5e-3


@PROPERTY
@given(seeds)
def test_exp_and_log_equal_scipy_including_tiny_and_near_half_turn_angles(seed: int) -> None:
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(40, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v *= np.concatenate(
        [rng.uniform(0, 1e-6, 10), rng.uniform(0, 3.0, 20), np.pi - rng.uniform(1e-4, 0.3, 10)]
    )[:, None]
    reference = Rotation.from_rotvec(v)
    np.testing.assert_allclose(exp_so3(v), reference.as_matrix(), atol=1e-14)
    for i in range(v.shape[0]):
        np.testing.assert_allclose(exp_so3(v[i]), reference[i].as_matrix(), atol=1e-14)
        one_row = exp_so3(v[i : i + 1])  # a batch of one: the single vector's path
        assert one_row.shape == (1, 3, 3)
        np.testing.assert_allclose(one_row[0], reference[i].as_matrix(), atol=1e-14)
        np.testing.assert_allclose(log_so3(reference[i].as_matrix()), v[i], atol=1e-9)


def test_projection_never_returns_a_reflection() -> None:
    reflection = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(project_to_so3(reflection)) == pytest.approx(1.0)


def test_literal_rotation_about_z() -> None:
    # 90 deg about Z: q = (cos 45, 0, 0, sin 45); x axis goes to y
    q = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
    R = quat_wxyz_to_matrix(q)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-15)
    A = make_transform(R, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(A @ [1.0, 0.0, 0.0, 1.0], [1.0, 3.0, 3.0, 1.0], atol=1e-15)


def test_transform_error_and_mean() -> None:
    A = _random_transform(3)
    B = A @ make_transform(exp_so3([0.0, 0.01, 0.0]), [0.0, 0.0, 0.0])
    B[:3, 3] += [0.003, 0.0, 0.004]
    rot, trans = transform_error(A, B)
    assert rot == pytest.approx(0.01)
    assert trans == pytest.approx(0.005)
    R = exp_so3([[0.0, 0.0, 0.1], [0.0, 0.0, -0.1]])
    np.testing.assert_allclose(mean_rotation(R), np.eye(3), atol=1e-12)


@pytest.mark.parametrize(
    ("q", "message"),
    [([1.0, 0.0, 0.0], "4 components"), ([1.01, 0.0, 0.0, 0.0], "not unit length")],
)
def test_bad_quaternions(q: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        quat_wxyz_to_matrix(q)


def test_check_transform_rejects_non_rigid_matrices() -> None:
    with pytest.raises(ValueError, match="last row"):
        check_transform(np.ones((4, 4)))
    with pytest.raises(ValueError, match="not a proper rotation"):
        check_transform(make_transform(np.diag([1.0, 1.0, -1.0]), np.zeros(3)))
    with pytest.raises(ValueError, match="NaN"):
        check_transform(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="shape"):
        check_transform(np.eye(3))
    with pytest.raises(ValueError, match="do not match"):
        make_transform(np.eye(3), np.zeros(2))
