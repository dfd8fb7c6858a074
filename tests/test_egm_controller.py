"""The emulated controller's EGM state machine, without sockets or a clock (deterministic).

Commands are built with abb_robot_client's own protobuf module (compiled by others from
ABB's egm.proto), and the controller's datagrams are read with it, so the emulator is
checked against a schema that is not ours.
"""

from __future__ import annotations

import importlib
import math
from typing import Any

import numpy as np
import pytest

from ftbridge.drivers.egm_codec import RapidData
from ftbridge.estimator.frames import exp_so3, make_transform, pose_to_xyz_quat
from ftbridge.sim_devices.egm_emulator import EgmController, EgmEmulatorConfig, EmulatorMode
from ftbridge.sim_devices.egm_kinematics import IRB_6640

FloatArray = np.ndarray[Any, np.dtype[np.float64]]
client_pb2: Any = importlib.import_module("abb_robot_client._egm_protobuf.egm_pb2")
PERIOD_S = 0.004
CORRECTION = client_pb2.EgmHeader.MSGTYPE_CORRECTION
PATH_CORRECTION = client_pb2.EgmHeader.MSGTYPE_PATH_CORRECTION


class TeleportingRobot:
    """Is wherever it was last commanded to be; reports no joints; records the commands."""

    def __init__(self, A_start: FloatArray) -> None:
        self.pose = np.array(A_start, dtype=np.float64)
        self.commands: list[FloatArray] = []

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, None]:
        return self.pose.copy(), None

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        self.commands.append(np.array(A_B_F_target))
        self.pose = np.array(A_B_F_target)


START = make_transform(exp_so3([0.3, 2.5, -0.2]), [1.6, 0.2, 1.2])
START_JOINTS = IRB_6640.inverse(START)


class Harness:
    """A controller in a session from t = 0, stepped by hand one cycle at a time."""

    def __init__(self, mode: EmulatorMode, start: FloatArray = START, **config: Any) -> None:
        self.robot = TeleportingRobot(start)
        self.controller = EgmController(
            EgmEmulatorConfig(mode=mode, **config), self.robot, power_up_s=0.0
        )
        self.controller.start_session(0.0)
        self.cycle = 0

    def step(self) -> Any:
        """Run one cycle; its EgmRobot, parsed with the client's module."""
        self.cycle += 1
        (datagram,) = self.controller.due(self.cycle * PERIOD_S + 1e-6)
        return client_pb2.EgmRobot.FromString(datagram)

    def send(self, message: Any) -> None:
        self.controller.handle_command(message.SerializeToString(), self.cycle * PERIOD_S)


def pose_command(A: FloatArray, *, tm: int | None = None, header: bool = True) -> Any:
    """An EgmSensor as abb_robot_client's send_to_robot_cart writes it (seqno, mtype, no tm)."""
    message = client_pb2.EgmSensor()
    if header:
        message.header.seqno = 1
        message.header.mtype = CORRECTION
        if tm is not None:
            message.header.tm = tm
    position, quaternion = pose_to_xyz_quat(A)
    pose = message.planned.cartesian
    pose.pos.x, pose.pos.y, pose.pos.z = (float(v) * 1000.0 for v in position)
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = (float(v) for v in quaternion)
    return message


def joint_command(joints: list[float]) -> Any:
    message = client_pb2.EgmSensor()
    message.header.seqno = 1
    message.header.mtype = CORRECTION
    message.planned.joints.joints.extend(joints)
    return message


def path_correction(offset_mm: tuple[float, float, float], *, typed: bool = True) -> Any:
    message = client_pb2.EgmSensorPathCorr()
    message.header.seqno = 1
    if typed:
        message.header.mtype = PATH_CORRECTION
    message.pathCorr.pos.x, message.pathCorr.pos.y, message.pathCorr.pos.z = offset_mm
    message.pathCorr.age = 1
    return message


def moved(A: FloatArray, dz_m: float) -> FloatArray:
    B = A.copy()
    B[2, 3] += dz_m
    return B


def feedback_pose(robot_message: Any) -> tuple[FloatArray, FloatArray]:
    p = robot_message.feedBack.cartesian.pos
    q = robot_message.feedBack.cartesian.orient
    return np.array([p.x, p.y, p.z]) / 1000.0, np.array([q.u0, q.u1, q.u2, q.u3])


# --- what every EgmRobot carries --------------------------------------------------------


def test_feedback_has_six_consistent_joints_and_the_newer_fields() -> None:
    h = Harness("stream")
    robot = h.step()
    joints = list(robot.feedBack.joints.joints)
    assert len(joints) == 6
    assert START_JOINTS is not None
    np.testing.assert_allclose(joints, np.array(START_JOINTS), atol=1e-9)
    # The joints put the flange where the pose says.
    position, _ = feedback_pose(robot)
    np.testing.assert_allclose(IRB_6640.forward(joints)[:3, 3], position, atol=1e-9)
    assert robot.HasField("utilizationRate")
    assert robot.CollisionInfo.HasField("collsionTriggered")
    assert not robot.CollisionInfo.collsionTriggered
    assert robot.HasField("RAPIDfromRobot")
    assert not robot.HasField("moveIndex")  # no EGMMoveL runs
    assert robot.mciState.state == client_pb2.EgmMCIState.MCI_STOPPED


def test_a_pose_out_of_the_models_reach_has_no_joints_and_is_counted() -> None:
    h = Harness("stream", start=make_transform(np.eye(3), [9.0, 0.0, 1.0]))
    assert len(h.step().feedBack.joints.joints) == 0
    assert h.controller.joints_unavailable == 1


def test_rapid_data_travels_both_ways() -> None:
    h = Harness("guidance")
    h.controller.rapid_from_robot = RapidData(True, (1.0, 2.0))
    robot = h.step()
    assert (robot.RAPIDfromRobot.digVal, list(robot.RAPIDfromRobot.dnum)) == (True, [1.0, 2.0])
    command = pose_command(START)
    command.RAPIDtoRobot.dnum.extend([4.5])
    h.send(command)
    assert h.controller.rapid_to_robot == RapidData(None, (4.5,))


# --- position guidance (EGMRunPose) -----------------------------------------------------


@pytest.mark.parametrize(
    "command",
    [
        pose_command(moved(START, 0.03)),  # seqno and mtype, no tm: as the client sends it
        pose_command(moved(START, 0.03), header=False),  # no header at all
        pose_command(moved(START, 0.03), tm=123),
    ],
    ids=["no-tm", "no-header", "full-header"],
)
def test_pose_commands_are_applied_whatever_the_header_holds(command: Any) -> None:
    h = Harness("guidance")
    h.step()
    h.send(command)
    robot = h.step()
    assert h.controller.malformed_commands == 0
    assert h.controller.commands_applied == 1
    position, _ = feedback_pose(robot)
    np.testing.assert_allclose(position - START[:3, 3], [0.0, 0.0, 0.03], atol=1e-12)
    assert robot.planned.cartesian.pos.z == pytest.approx(START[2, 3] * 1000.0 + 30.0)
    assert len(robot.planned.joints.joints) == 6
    assert robot.mciConvergenceMet
    assert robot.mciState.state == client_pb2.EgmMCIState.MCI_RUNNING


def test_commands_within_one_cycle_overwrite_each_other_and_are_counted() -> None:
    h = Harness("guidance")
    h.step()
    for dz in (0.01, 0.02, 0.03):
        h.send(pose_command(moved(START, dz)))
    h.step()
    assert (h.controller.commands_overwritten, h.controller.commands_applied) == (2, 1)
    np.testing.assert_allclose(h.robot.commands[-1], moved(START, 0.03))


def test_euler_poses_are_counted_unsupported_but_keep_the_link_alive() -> None:
    h = Harness("guidance", comm_timeout_s=0.02)
    h.step()
    for _ in range(20):  # 80 ms: four times the timeout
        command = pose_command(moved(START, 0.03))
        command.planned.cartesian.euler.x = 1.0
        command.planned.cartesian.euler.y = 2.0
        command.planned.cartesian.euler.z = 3.0
        h.send(command)
        h.step()
    assert h.controller.unsupported_commands == 20
    assert h.controller.commands_applied == 0
    assert h.controller.comm_timeouts == 0


def test_a_path_correction_during_pose_guidance_is_ignored_not_malformed() -> None:
    h = Harness("guidance")
    h.step()
    h.send(path_correction((1.0, 2.0, 3.0)))
    h.step()
    assert (h.controller.commands_ignored, h.controller.malformed_commands) == (1, 0)
    assert h.robot.commands == []


def test_garbage_is_malformed() -> None:
    h = Harness("guidance")
    h.step()
    h.controller.handle_command(b"\x0a\x7f", h.cycle * PERIOD_S)
    h.controller.handle_command(pose_command(START).SerializeToString()[:-3], h.cycle * PERIOD_S)
    assert h.controller.malformed_commands == 2


# --- joint guidance (EGMRunJoint) -------------------------------------------------------


def test_joint_commands_move_the_robot_and_come_back_as_the_reported_joints() -> None:
    h = Harness("joint_guidance")
    assert START_JOINTS is not None
    target = [j + d for j, d in zip(START_JOINTS, (5.0, -3.0, 2.0, 10.0, -7.0, 30.0), strict=True)]
    h.step()
    h.send(joint_command(target))
    robot = h.step()
    np.testing.assert_allclose(list(robot.feedBack.joints.joints), target, atol=1e-9)
    np.testing.assert_allclose(h.robot.commands[-1], IRB_6640.forward(target), atol=1e-12)


def test_planned_joints_are_the_commanded_ones_even_where_the_model_would_choose_others() -> None:
    h = Harness("joint_guidance")
    assert START_JOINTS is not None
    # The other wrist solution of the start pose: the same flange, q4 and q6 turned by
    # 180 deg and q5 negated; the model alone reports q5 >= 0.
    q1, q2, q3, q4, q5, q6 = START_JOINTS
    flipped = [q1, q2, q3, q4 - 180.0, -q5, q6 - 180.0]
    h.step()
    h.send(joint_command(flipped))
    robot = h.step()
    assert list(robot.planned.joints.joints) == flipped
    np.testing.assert_allclose(list(robot.feedBack.joints.joints), flipped, atol=1e-9)


def test_joint_guidance_counts_wrong_joint_counts_and_pose_only_commands() -> None:
    h = Harness("joint_guidance")
    h.step()
    h.send(joint_command([0.0] * 5))
    h.send(pose_command(START))
    assert (h.controller.malformed_commands, h.controller.commands_ignored) == (1, 1)


# --- path correction (EGMMoveL after EGMActMove) ----------------------------------------


@pytest.mark.parametrize("typed", [True, False], ids=["mtype", "untyped"])
def test_path_corrections_offset_the_path_in_the_flange_frame(typed: bool) -> None:
    h = Harness("path_correction")
    first = h.step()
    assert first.moveIndex == 1
    h.send(path_correction((0.0, 0.0, 10.0), typed=typed))
    h.step()
    h.send(path_correction((5.0, 0.0, 10.0), typed=typed))  # absolute: replaces the first
    h.step()
    # p = p_0 + R_0 c
    expected = START[:3, 3] + START[:3, :3] @ np.array([0.005, 0.0, 0.010])
    np.testing.assert_allclose(h.robot.pose[:3, 3], expected, atol=1e-12)
    np.testing.assert_allclose(h.robot.pose[:3, :3], START[:3, :3], atol=1e-12)
    assert (h.controller.commands_applied, h.controller.malformed_commands) == (2, 0)


def test_a_pose_command_during_path_correction_is_ignored() -> None:
    h = Harness("path_correction")
    h.step()
    h.send(pose_command(moved(START, 0.03)))
    h.step()
    assert h.controller.commands_ignored == 1
    assert h.robot.commands == []


def test_without_corrections_the_path_correction_times_out_like_guidance() -> None:
    h = Harness("path_correction", comm_timeout_s=0.02)
    for _ in range(10):
        robot = h.step()
    assert robot.mciState.state == client_pb2.EgmMCIState.MCI_ERROR
    assert h.controller.comm_timeouts == 1


def test_config_rejects_joint_guidance_without_a_model() -> None:
    with pytest.raises(ValueError, match="kinematics"):
        EgmEmulatorConfig(mode="joint_guidance", kinematics=None)
    with pytest.raises(ValueError, match="mode"):
        EgmEmulatorConfig(mode="teleport")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="utilization"):
        EgmEmulatorConfig(utilization_rate=math.nan)
