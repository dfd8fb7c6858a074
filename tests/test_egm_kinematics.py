"""The kinematic model that gives the EGM emulator its six joints (pure, seeded)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ftbridge.estimator.frames import transform_error
from ftbridge.sim_devices.egm_kinematics import IRB_6640, SixAxisArm

pytestmark = pytest.mark.offline

SEED = 20261220


def test_zero_joints_put_the_flange_forward_and_up_with_tool_z_forward() -> None:
    A = IRB_6640.forward([0.0] * 6)
    # p = (a1 + d4 + d6, 0, d1 + a2 + a3): 0.32 + 1.1425 + 0.2, 0.78 + 1.075 + 0.2
    np.testing.assert_allclose(A[:3, 3], [1.6625, 0.0, 2.055], atol=1e-12)
    np.testing.assert_allclose(A[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("joint", "expected_z_axis"),
    [
        (1, [0.0, 0.0, -1.0]),  # q2 = +90: the lower arm leans forward, the tool points down
        (2, [0.0, 0.0, -1.0]),  # q3 = +90: the forearm points down
        (4, [0.0, 0.0, -1.0]),  # q5 = +90: the wrist bends the tool down
    ],
)
def test_positive_joints_turn_as_on_abb_arms(joint: int, expected_z_axis: list[float]) -> None:
    q = [0.0] * 6
    q[joint] = 90.0
    np.testing.assert_allclose(IRB_6640.forward(q)[:3, 2], expected_z_axis, atol=1e-12)


def test_inverse_reproduces_the_pose_over_the_workspace() -> None:
    rng = np.random.default_rng(SEED)
    worst_m = worst_rad = 0.0
    for _ in range(500):
        q = rng.uniform([-170, -60, -170, -300, -115, -300], [170, 80, 70, 300, 115, 300])
        A = IRB_6640.forward(q)
        joints = IRB_6640.inverse(A)
        assert joints is not None
        angle, distance = transform_error(IRB_6640.forward(joints), A)
        worst_rad, worst_m = max(worst_rad, float(angle)), max(worst_m, float(distance))
    assert worst_m < 1e-9
    assert worst_rad < 1e-9


def test_the_previous_joints_choose_the_wrist_solution() -> None:
    q = (10.0, 20.0, -30.0, 40.0, -50.0, 60.0)  # q5 < 0: the other wrist solution
    A = IRB_6640.forward(q)
    alone = IRB_6640.inverse(A)
    assert alone is not None
    assert alone[4] > 0  # without a hint: q5 >= 0
    hinted = IRB_6640.inverse(A, previous_deg=q)
    assert hinted is not None
    np.testing.assert_allclose(np.array(hinted), np.array(q), atol=1e-9)


def test_the_previous_joints_keep_axes_beyond_half_a_turn() -> None:
    q = (0.0, 10.0, 20.0, -250.0, 30.0, 270.0)  # axes 4 and 6 beyond 180 deg
    A = IRB_6640.forward(q)
    alone = IRB_6640.inverse(A)
    assert alone is not None
    assert all(-180.0 < j <= 180.0 for j in alone)
    hinted = IRB_6640.inverse(A, previous_deg=[j + 1.0 for j in q])
    assert hinted is not None
    np.testing.assert_allclose(np.array(hinted), np.array(q), atol=1e-9)


def test_the_wrist_singularity_still_gives_the_pose() -> None:
    A = IRB_6640.forward([5.0, 10.0, 15.0, 30.0, 0.0, 20.0])
    joints = IRB_6640.inverse(A)
    assert joints is not None
    assert joints[3] == 0.0  # q4 + q6 = 50 deg is all that is defined
    assert math.isclose(joints[5], 50.0, abs_tol=1e-9)
    angle, distance = transform_error(IRB_6640.forward(joints), A)
    assert float(angle) < 1e-9
    assert float(distance) < 1e-9


def test_poses_out_of_reach_have_no_joints() -> None:
    far = np.eye(4)
    far[:3, 3] = [10.0, 0.0, 1.0]
    assert IRB_6640.inverse(far) is None
    on_axis_1 = np.eye(4)
    on_axis_1[:3, 3] = [0.0, 0.0, 2.0 + IRB_6640.d6]  # wrist centre on axis 1
    assert IRB_6640.inverse(on_axis_1) is None


@pytest.mark.parametrize(
    "lengths",
    [
        {"d1": -1.0},
        {"a2": 0.0},
        {"d4": math.nan},
    ],
)
def test_arm_rejects_bad_lengths(lengths: dict[str, float]) -> None:
    fields = {"d1": 0.78, "a1": 0.32, "a2": 1.075, "a3": 0.2, "d4": 1.1425, "d6": 0.2}
    with pytest.raises(ValueError, match="length"):
        SixAxisArm(**(fields | lengths))


def test_forward_needs_six_finite_joints() -> None:
    with pytest.raises(ValueError, match="six"):
        IRB_6640.forward([0.0] * 5)
    with pytest.raises(ValueError, match="six"):
        IRB_6640.forward([0.0] * 5 + [math.inf])
