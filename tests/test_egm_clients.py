"""EGM against code that others wrote: abb_robot_client's EGM client run unchanged against
the emulator and the virtual robot, and the driver against a controller side written with
that package's protobuf module (compiled from ABB's egm.proto by others), so that the
emulator and the driver are never checked only against each other.

All traffic is UDP on 127.0.0.1. The client's API takes only a port, which it binds on
every interface (``''``); it is given port 0 and its socket's port read back; the
emulator sends to 127.0.0.1 only. The loops below stop on a condition, with generous
deadlines as sanity bounds, never on elapsed time.
"""

from __future__ import annotations

import importlib
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import closing, contextmanager
from typing import Any

import numpy as np
import pytest

from ftbridge.drivers.base import DriverOptions
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.egm_codec import CollisionInfo, MciState, MeasuredForce, RapidData
from ftbridge.estimator.frames import (
    exp_so3,
    make_transform,
    pose_from_xyz_quat,
    quat_wxyz_to_matrix,
)
from ftbridge.sim_devices.cell import WorldRobot
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.egm_emulator import EgmEmulator, EgmEmulatorConfig, EmulatorMode
from ftbridge.sim_devices.egm_kinematics import IRB_6640
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

egm_client: Any = importlib.import_module("abb_robot_client.egm")
client_pb2: Any = importlib.import_module("abb_robot_client._egm_protobuf.egm_pb2")

LOOPBACK = "127.0.0.1"
SEED = 16
PAPER = load_scenario("paper")
#: The virtual robot's position noise is 5 um per axis (paper.toml): a mean of this many
#: states is good to about 1 um.
SETTLED_STATES = 25
#: Within this of its target a state counts as settled: 4 sigma of the noise, and from there
#: the robot, braking at 0.6 m/s^2 (commanded_scenario), stops within 2 cycles: t = sqrt(2 d / a).
SETTLED_MM = 0.02
#: Sanity bound on any loop below (a loaded 2-core host); nothing is asserted on time.
DEADLINE_S = 30.0


# --- the third-party client against the emulator ----------------------------------------


@contextmanager
def client_and_robot(
    mode: EmulatorMode, scenario: Any = None
) -> Iterator[tuple[Any, EgmEmulator, World]]:
    """abb_robot_client's EGM on an OS-chosen port, and the emulated controller serving the
    virtual robot to it through the cell's own adapter (as ``ftbridge sim`` does)."""
    world = World(commanded_scenario(PAPER, SEED) if scenario is None else scenario, SEED)
    client = egm_client.EGM(port=0)
    try:
        port = int(client.socket.getsockname()[1])
        config = EgmEmulatorConfig(pc_host=LOOPBACK, pc_port=port, mode=mode)
        with EgmEmulator(WorldRobot(world), config) as emulator:
            yield client, emulator, world
    finally:
        client.close()


def receive(client: Any, count: int) -> list[Any]:
    """``count`` states from the client's own receive call."""
    states: list[Any] = []
    deadline = time.monotonic() + DEADLINE_S
    while len(states) < count and time.monotonic() < deadline:
        ok, state = client.receive_from_robot(timeout=0.1)
        if ok:
            states.append(state)
    assert len(states) == count, f"only {len(states)} of {count} states arrived"
    return states


def run_until_settled(
    client: Any, send: Callable[[Any], bool], settled: Callable[[Any], bool]
) -> list[Any]:
    """Answer every state with ``send`` until ``SETTLED_STATES`` states in a row are
    ``settled``; every state received, in order."""
    states: list[Any] = []
    in_a_row = 0
    deadline = time.monotonic() + DEADLINE_S
    while in_a_row < SETTLED_STATES and time.monotonic() < deadline:
        ok, state = client.receive_from_robot(timeout=0.1)
        if not ok:
            continue
        assert send(state)
        states.append(state)
        in_a_row = in_a_row + 1 if settled(state) else 0
    assert in_a_row == SETTLED_STATES, f"not settled after {len(states)} states"
    return states


def mci_states(states: list[Any]) -> set[int]:
    return {int(s.robot_message.mciState.state) for s in states}


def test_state_streaming_has_six_joints_that_fit_a_plausible_pose() -> None:
    with client_and_robot("stream", scenario=PAPER) as (client, emulator, _):
        states = receive(client, 50)
        stats = emulator.stats()
    for state in states:
        position_mm, quaternion = state.cartesian
        assert len(state.joint_angles) == 6
        # The joints are the pose's: the model's forward kinematics gives the same flange.
        A = IRB_6640.forward(state.joint_angles)
        np.testing.assert_allclose(A[:3, 3] * 1000.0, position_mm, atol=1e-6)
        np.testing.assert_allclose(A[:3, :3], quat_wxyz_to_matrix(quaternion), atol=1e-9)
        assert np.linalg.norm(quaternion) == pytest.approx(1.0, abs=1e-12)
        # The paper cell's flange: in front of the base, above it, within the arm's reach.
        assert 500.0 < position_mm[0] < 3000.0
        assert 0.0 < position_mm[2] < 3000.0
        assert state.rapid_running
        assert state.motors_on
        assert state.robot_message.HasField("utilizationRate")
        assert state.move_index is None
        assert state.rapid_from_robot is not None
    assert mci_states(states) == {client_pb2.EgmMCIState.MCI_STOPPED}
    assert (stats.joints_unavailable, stats.malformed_commands) == (0, 0)


def test_position_guidance_moves_the_virtual_robot_by_the_commanded_amount() -> None:
    with client_and_robot("guidance") as (client, emulator, _):
        (first,) = receive(client, 1)
        start_mm, orientation = first.cartesian
        target_mm = start_mm + np.array([0.0, 0.0, 30.0])

        def send(state: Any) -> bool:
            return bool(client.send_to_robot_cart(target_mm, orientation))

        def settled(state: Any) -> bool:
            return bool(np.linalg.norm(state.cartesian[0] - target_mm) < SETTLED_MM)

        states = run_until_settled(client, send, settled)
        stats = emulator.stats()
    moved_mm = np.mean([s.cartesian[0] for s in states[-SETTLED_STATES:]], axis=0) - start_mm
    np.testing.assert_allclose(moved_mm, [0.0, 0.0, 30.0], atol=0.01)
    assert client_pb2.EgmMCIState.MCI_ERROR not in mci_states(states)
    assert (stats.malformed_commands, stats.comm_timeouts) == (0, 0)
    assert stats.commands_applied > 0
    last = states[-1]
    assert last.robot_message.mciConvergenceMet
    np.testing.assert_allclose(last.cartesian_planned[0], target_mm, atol=1e-9)
    assert len(last.joint_angles_planned) == 6


def test_joint_guidance_turns_axis_6_by_the_commanded_angle() -> None:
    with client_and_robot("joint_guidance") as (client, emulator, _):
        (first,) = receive(client, 1)
        target = first.joint_angles + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 5.0])

        def send(state: Any) -> bool:
            return bool(client.send_to_robot(target))

        def settled(state: Any) -> bool:
            return bool(np.max(np.abs(state.joint_angles - target)) < 0.01)

        states = run_until_settled(client, send, settled)
        stats = emulator.stats()
    assert (stats.malformed_commands, stats.comm_timeouts) == (0, 0)
    # Axis 6 turns the flange about its own z axis: R_0^T R = Rz(5 deg), origin unmoved.
    R_0 = quat_wxyz_to_matrix(first.cartesian[1])
    R = quat_wxyz_to_matrix(states[-1].cartesian[1])
    np.testing.assert_allclose(R_0.T @ R, exp_so3([0.0, 0.0, np.radians(5.0)]), atol=1e-4)
    np.testing.assert_allclose(states[-1].cartesian[0], first.cartesian[0], atol=0.05)


def test_path_correction_offsets_the_virtual_robot_in_the_flange_frame() -> None:
    correction_mm = np.array([0.0, 0.0, 10.0])
    with client_and_robot("path_correction") as (client, emulator, _):
        (first,) = receive(client, 1)  # the session's first cycle: the path's pose
        start_mm = first.cartesian[0]
        R_0 = quat_wxyz_to_matrix(first.cartesian[1])
        target_mm = start_mm + R_0 @ correction_mm

        def send(state: Any) -> bool:
            return bool(client.send_to_robot_path_corr(correction_mm, age=1))

        def settled(state: Any) -> bool:
            return bool(np.linalg.norm(state.cartesian[0] - target_mm) < SETTLED_MM)

        states = run_until_settled(client, send, settled)
        stats = emulator.stats()
    mean_mm = np.mean([s.cartesian[0] for s in states[-SETTLED_STATES:]], axis=0)
    np.testing.assert_allclose(mean_mm, target_mm, atol=0.01)
    assert {s.move_index for s in states} == {1}
    assert (stats.malformed_commands, stats.commands_ignored, stats.comm_timeouts) == (0, 0, 0)
    assert stats.commands_applied > 0


# --- the driver against a controller side written with the client's protobuf module -----


@contextmanager
def driver_and_controller_socket() -> Iterator[tuple[EgmDriver, socket.socket]]:
    options = DriverOptions(silence_timeout_s=5.0)
    config = EgmConfig(host=LOOPBACK, port=0, controller_host=LOOPBACK, options=options)
    with (
        EgmDriver(config) as driver,
        closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as sock,
    ):
        sock.bind((LOOPBACK, 0))
        sock.settimeout(DEADLINE_S)
        yield driver, sock


A_TARGET = make_transform(exp_so3([0.1, 2.9, 0.2]), [1.7, -0.1, 1.1])


def full_robot_message(seqno: int) -> Any:
    """An EgmRobot with every field of the newer egm.proto set, as a controller may send it."""
    m = client_pb2.EgmRobot()
    m.header.seqno, m.header.tm = seqno, 4 * seqno
    m.header.mtype = client_pb2.EgmHeader.MSGTYPE_DATA
    for part in (m.feedBack, m.planned):
        part.joints.joints.extend([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        part.cartesian.pos.x, part.cartesian.pos.y, part.cartesian.pos.z = 1700.0, -100.0, 1100.0
        q = part.cartesian.orient
        q.u0, q.u1, q.u2, q.u3 = 0.5, 0.5, 0.5, 0.5
        e = part.cartesian.euler  # controllers may send Euler angles beside the quaternion
        e.x, e.y, e.z = 90.0, 0.0, 90.0
        part.externalJoints.joints.extend([10.0])
        part.time.sec, part.time.usec = 1_700_000_000, 250_000
    m.motorState.state = client_pb2.EgmMotorState.MOTORS_ON
    m.mciState.state = client_pb2.EgmMCIState.MCI_RUNNING
    m.mciConvergenceMet = True
    m.testSignals.signals.extend([0.5])
    m.rapidExecState.state = client_pb2.EgmRapidCtrlExecState.RAPID_RUNNING
    m.measuredForce.fcActive = True
    m.measuredForce.force.extend([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    m.utilizationRate = 12.5
    m.moveIndex = 3
    m.CollisionInfo.collsionTriggered = False
    m.CollisionInfo.collDetQuota.extend([0.1] * 6)
    m.RAPIDfromRobot.digVal = True
    m.RAPIDfromRobot.dnum.extend([7.0, 8.0])
    return m


def test_the_driver_reads_every_field_of_the_newer_egm_proto() -> None:
    with driver_and_controller_socket() as (driver, sock):
        sock.sendto(full_robot_message(5).SerializeToString(), driver.address)
        sample = driver.recv(timeout_s=DEADLINE_S)
        health = driver.health()
    assert sample is not None
    message = sample.payload.message
    assert (message.seqno, message.tm_ms) == (5, 20)
    assert message.flange_pose.position_m == pytest.approx((1.7, -0.1, 1.1))
    assert message.flange_pose.quaternion_wxyz == (0.5, 0.5, 0.5, 0.5)
    assert message.joints_deg == message.planned_joints_deg == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert message.external_joints_deg == (10.0,)
    assert message.feedback_time_us == 1_700_000_000_250_000
    assert message.mci_state is MciState.RUNNING
    assert message.mci_convergence_met
    assert message.measured_force == MeasuredForce(True, (1.0, 2.0, 3.0, 0.1, 0.2, 0.3))
    assert message.test_signals == (0.5,)
    assert message.utilization_rate == 12.5
    assert message.move_index == 3
    assert message.collision_info == CollisionInfo(False, (0.1,) * 6)
    assert message.rapid_from_robot == RapidData(True, (7.0, 8.0))
    assert health.malformed == 0


def test_the_driver_reads_a_robot_message_with_only_what_it_needs() -> None:
    m = client_pb2.EgmRobot()
    m.header.seqno, m.header.tm = 1, 4
    m.feedBack.cartesian.pos.x, m.feedBack.cartesian.pos.y, m.feedBack.cartesian.pos.z = 1, 2, 3
    q = m.feedBack.cartesian.orient
    q.u0, q.u1, q.u2, q.u3 = 1.0, 0.0, 0.0, 0.0
    with driver_and_controller_socket() as (driver, sock):
        sock.sendto(m.SerializeToString(), driver.address)
        sample = driver.recv(timeout_s=DEADLINE_S)
    assert sample is not None
    message = sample.payload.message
    assert message.joints_deg == ()
    assert (message.utilization_rate, message.move_index, message.collision_info) == (
        None,
        None,
        None,
    )
    assert (message.measured_force, message.rapid_from_robot) == (None, None)


def test_the_drivers_guidance_reply_is_what_a_controller_reads() -> None:
    with driver_and_controller_socket() as (driver, sock):
        driver.set_guidance_target(A_TARGET)
        sock.sendto(full_robot_message(1).SerializeToString(), driver.address)
        reply, _ = sock.recvfrom(65536)
    command = client_pb2.EgmSensor.FromString(reply)
    assert command.IsInitialized()
    assert command.header.HasField("seqno")
    assert command.header.HasField("tm")
    assert command.header.mtype == client_pb2.EgmHeader.MSGTYPE_CORRECTION
    pos, orient = command.planned.cartesian.pos, command.planned.cartesian.orient
    A = pose_from_xyz_quat(
        np.array([pos.x, pos.y, pos.z]) / 1000.0, [orient.u0, orient.u1, orient.u2, orient.u3]
    )
    np.testing.assert_allclose(A, A_TARGET, atol=1e-12)
    assert not command.planned.cartesian.HasField("euler")  # it would take priority
