"""ABB EGM driver (PC side) against the controller emulator over loopback.

Everything runs on 127.0.0.1 with OS-chosen ports and real UDP sockets; the autouse leak
check in conftest.py fails any test that leaves a thread or a socket behind. Wall-time
bounds are generous sanity checks only (this runs on a loaded 2-core machine).
"""

from __future__ import annotations

import itertools
import math
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError, DriverOptions, SequenceTracker, Stamped
from ftbridge.drivers.egm import (
    REORDER_WINDOW,
    SEQNO_MODULUS,
    EgmConfig,
    EgmDriver,
    EgmSample,
    EgmSequenceTracker,
    signed_step,
    starts_new_session,
)
from ftbridge.drivers.egm_codec import (
    CartesianPose,
    EgmPoseCommand,
    EgmRobotMessage,
    MciState,
    MeasuredForceLayout,
    MotorState,
    decode_sensor,
    encode_pose_command,
    encode_robot,
)
from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import (
    exp_so3,
    log_so3,
    make_transform,
    transform_error,
)
from ftbridge.sim_devices.egm_emulator import EgmEmulator, EgmEmulatorConfig, RobotSource

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"
OTHER_LOOPBACK = "127.0.0.2"  # also the loopback interface on Linux, but another host
RATE_HZ = 250.0
PERIOD_MS = 4
FAST = DriverOptions(silence_timeout_s=0.5, backoff_initial_s=0.02, backoff_max_s=0.2)
DETERMINISTIC = settings(derandomize=True, deadline=None, max_examples=200)


# --- robot sources ---------------------------------------------------------------------


class TrajectorySource:
    """A flange moving on a circle while turning, with six joints; records what it reports."""

    def __init__(self) -> None:
        self.reported: list[tuple[float, FloatArray, FloatArray]] = []
        self.commands = 0

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, FloatArray | None]:
        w = 2.0 * math.pi * 0.5 * t_s
        rotation = exp_so3([0.1 * math.sin(w), 0.2 * math.cos(w), 0.5 * w])
        A_B_F = make_transform(rotation, [0.6 + 0.1 * math.cos(w), 0.1 * math.sin(w), 0.45])
        joints = np.array([10.0, -20.0, 30.0, -40.0, 50.0, -60.0]) + 5.0 * math.sin(w)
        self.reported.append((t_s, A_B_F, joints))
        return A_B_F, joints

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        self.commands += 1


class SpeedLimitedRobot:
    """Moves toward the commanded pose at most ``speed_m_s`` and ``angular_speed_rad_s``;
    reports no joints."""

    def __init__(self, A_start: FloatArray, speed_m_s: float, angular_speed_rad_s: float):
        self.pose = np.array(A_start, dtype=np.float64)
        self.target = self.pose.copy()
        self.speed_m_s = speed_m_s
        self.angular_speed_rad_s = angular_speed_rad_s
        self._t_s: float | None = None

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        self.target = np.array(A_B_F_target, dtype=np.float64)

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, FloatArray | None]:
        dt = 0.0 if self._t_s is None else t_s - self._t_s
        self._t_s = t_s
        R, p = self.pose[:3, :3], self.pose[:3, 3]
        # p <- p + min(1, v dt / |d|) d,  d = p_target - p
        d = self.target[:3, 3] - p
        distance = float(np.linalg.norm(d))
        linear = 1.0 if distance <= self.speed_m_s * dt else self.speed_m_s * dt / distance
        # R <- R exp(min(1, w dt / |phi|) phi),  phi = log(R^T R_target)
        phi = log_so3(R.T @ self.target[:3, :3])
        angle = float(np.linalg.norm(phi))
        limit = self.angular_speed_rad_s * dt
        angular = 1.0 if angle <= limit else limit / angle
        self.pose = make_transform(R @ exp_so3(angular * phi), p + linear * d)
        return self.pose.copy(), None


# --- helpers ---------------------------------------------------------------------------


def wait_until(condition: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.005)
    return condition()


def settle(driver: EgmDriver) -> list[Stamped[EgmSample]]:
    """Drain until nothing new has arrived for 0.1 s."""
    samples: list[Stamped[EgmSample]] = []
    while True:
        time.sleep(0.1)
        more = driver.drain()
        if not more:
            return samples
        samples += more


def collect_at_least(driver: EgmDriver, count: int, timeout_s: float = 3.0) -> list[Any]:
    samples: list[Stamped[EgmSample]] = []
    deadline = time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        sample = driver.recv(timeout_s=0.05)
        if sample is not None:
            samples.append(sample)
    assert len(samples) >= count, f"only {len(samples)} of {count} samples arrived"
    return samples


def driver_config(**overrides: Any) -> EgmConfig:
    fields: dict[str, Any] = {
        "host": LOOPBACK,
        "port": 0,
        "controller_host": LOOPBACK,
        "options": FAST,
    }
    fields.update(overrides)
    return EgmConfig(**fields)


@contextmanager
def running(
    source: RobotSource,
    driver_overrides: dict[str, Any] | None = None,
    **emulator_overrides: Any,
) -> Iterator[tuple[EgmDriver, EgmEmulator]]:
    """A started driver and an emulator streaming to it (closing either early is fine)."""
    with ExitStack() as stack:
        driver = stack.enter_context(EgmDriver(driver_config(**(driver_overrides or {}))))
        config = EgmEmulatorConfig(pc_host=LOOPBACK, pc_port=driver.address[1])
        emulator = EgmEmulator(source, replace(config, **emulator_overrides))
        stack.enter_context(emulator)
        yield driver, emulator


def robot_datagram(
    seqno: int, x_m: float = 0.5, quaternion: tuple[float, ...] = (1, 0, 0, 0)
) -> bytes:
    w, qx, qy, qz = (float(q) for q in quaternion)
    message = EgmRobotMessage(
        seqno=seqno,
        tm_ms=PERIOD_MS * seqno,
        flange_pose=CartesianPose((x_m, 0.0, 0.4), (w, qx, qy, qz)),
    )
    return encode_robot(message, MeasuredForceLayout.FC_ACTIVE)


def receive_rate_hz(host_s: FloatArray, edge: int = 50) -> float:
    """Receive rate from the least-delayed sample at each end of the run.

    Delays only add to a stamp: with the lag ``l_i = t_i - i T`` (nominal period ``T``),
    take ``a = argmin l_i`` among the first ``edge`` samples and ``b`` among the last, and
    ``rate = (b - a) / (t_b - t_a)``; a stall and the burst after it (a loaded test host)
    leave it alone, where they would bend a fit through every stamp.
    """
    lag_s = host_s - np.arange(len(host_s)) / RATE_HZ
    a = int(np.argmin(lag_s[:edge]))
    b = len(host_s) - edge + int(np.argmin(lag_s[-edge:]))
    return (b - a) / float(host_s[b] - host_s[a])


def pose_distance(A: FloatArray, B: FloatArray) -> tuple[float, float]:
    angle, distance = transform_error(A, B)
    return float(angle), float(distance)


# --- restart rule and sequence accounting (pure) ---------------------------------------


@pytest.mark.parametrize(
    ("previous", "seqno", "restart"),
    [
        (None, 0, False),  # the first message ever
        (41, 42, False),  # in order
        (41, 41, False),  # duplicate
        (41, 38, False),  # reordered
        (41, 0, True),  # a short session restarted at 0
        (5000, 0, True),  # a long one
        (5000, 5000 - REORDER_WINDOW, True),  # too far back to be reordering
        (5000, 5001 - REORDER_WINDOW, False),
        (SEQNO_MODULUS - 1, 0, False),  # the 32-bit wrap
        (SEQNO_MODULUS - 3, 1, False),  # the wrap with a gap
        (10, 10 + 2**30, False),  # a forward jump is never a restart
    ],
)
def test_starts_new_session(previous: int | None, seqno: int, restart: bool) -> None:
    assert starts_new_session(previous, seqno) is restart


@DETERMINISTIC
@given(
    st.integers(0, SEQNO_MODULUS - 1),
    st.integers(-(SEQNO_MODULUS // 2), SEQNO_MODULUS // 2 - 1),
)
def test_signed_step_inverts_the_wrap(start: int, step: int) -> None:
    assert signed_step(start, (start + step) % SEQNO_MODULUS) == step


def test_egm_tracker_rebases_where_the_base_tracker_would_drop_the_new_session() -> None:
    # A 10-message session, a restart from 0, then a long session and another restart.
    sequences = [*range(10), *range(300), *range(20)]
    base, egm = SequenceTracker(SEQNO_MODULUS), EgmSequenceTracker()
    base_accepted = [s for s in sequences if base.accept(s) is not None]
    unwrapped = [egm.accept(s) for s in sequences]
    assert None not in unwrapped
    assert unwrapped == list(range(len(sequences)))  # monotonic across sessions
    assert (egm.gaps, egm.duplicates, egm.reordered, egm.resyncs) == (0, 0, 0, 2)
    assert len(base_accepted) < len(sequences)  # what the rule is for


def test_egm_tracker_keeps_the_base_accounting_within_a_session() -> None:
    tracker = EgmSequenceTracker()
    for seqno in [SEQNO_MODULUS - 2, SEQNO_MODULUS - 1, 2, 2, 1, 3]:
        tracker.accept(seqno)
    # 0 and 1 lost at the wrap, then 2 duplicated, 1 late (it fills no gap: stays counted)
    assert (tracker.gaps, tracker.duplicates, tracker.reordered, tracker.resyncs) == (2, 1, 1, 0)


# --- configuration ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "overrides",
    [
        {"port": -1},
        {"port": 65536},
        {"port": True},
        {"controller_port": 0},
        {"host": ""},
        {"controller_host": ""},
        {"measured_force_layout": "newest"},
        {"options": {"queue_size": 10}},
    ],
)
def test_config_rejects_bad_values(overrides: dict[str, Any]) -> None:
    with pytest.raises(ConfigError, match="egm\\."):
        driver_config(**overrides)


def test_config_defaults_are_the_usual_controller_setup() -> None:
    config = EgmConfig()
    assert (config.host, config.port, config.controller_port) == (LOOPBACK, 6510, None)


# --- streaming -------------------------------------------------------------------------


def test_streams_at_250_hz_without_gaps_and_with_the_sources_poses() -> None:
    source = TrajectorySource()
    with running(source) as (driver, emulator):
        time.sleep(1.5)
        rate_window_hz = driver.health().rate_hz
        time.sleep(0.5)
        emulator.close()
        samples = settle(driver)
        health = driver.health()
    stats = emulator.stats()
    n = len(samples)
    assert n == stats.messages_sent == len(source.reported) >= 450
    assert (health.gaps, health.duplicates, health.reordered, health.resyncs) == (0, 0, 0, 0)
    assert (health.malformed, health.dropped, stats.late_cycles) == (0, 0, 0)
    host_s = np.array([s.host_ns for s in samples]) / 1e9
    assert receive_rate_hz(host_s) == pytest.approx(RATE_HZ, rel=0.02)
    assert rate_window_hz == pytest.approx(RATE_HZ, rel=0.2)  # one 1 s window, one instant
    # Device side: one seqno and 4 ms of tm per message, exactly.
    seqnos = np.array([s.sequence for s in samples])
    device_ms = np.array([s.device_time_ns for s in samples]) / 1e6
    assert np.all(np.diff(seqnos) == 1)
    assert np.all(np.diff(device_ms) == PERIOD_MS)
    for sample, (_, A_B_F, joints) in zip(samples, source.reported, strict=True):
        payload = sample.payload
        np.testing.assert_allclose(payload.A_B_F, A_B_F, rtol=0, atol=1e-12)
        np.testing.assert_allclose(payload.message.joints_deg, joints, rtol=0, atol=1e-12)
        assert payload.session == 0
        assert payload.message.motor_state is MotorState.ON
        assert payload.message.mci_state is MciState.STOPPED  # streaming, not guiding


def test_seqno_wraps_at_32_bits_without_gaps() -> None:
    with running(TrajectorySource(), initial_seqno=SEQNO_MODULUS - 40) as (driver, emulator):
        assert wait_until(lambda: emulator.stats().messages_sent >= 80)
        emulator.close()
        samples = settle(driver)
        health = driver.health()
    seqnos = [s.sequence for s in samples]
    assert SEQNO_MODULUS - 1 in seqnos
    assert 0 in seqnos
    assert all((b - a) % SEQNO_MODULUS == 1 for a, b in itertools.pairwise(seqnos))
    assert (health.gaps, health.resyncs, health.reordered) == (0, 0, 0)
    assert {s.payload.session for s in samples} == {0}


def test_dropped_datagrams_are_counted_as_gaps() -> None:
    with running(TrajectorySource()) as (driver, emulator):
        emulator.drop_every(7)
        time.sleep(0.6)
        emulator.drop_every(None)  # so the last drop is followed by a message that shows it
        time.sleep(0.05)
        emulator.close()
        samples = settle(driver)
        health = driver.health()
    stats = emulator.stats()
    assert stats.messages_dropped >= 15
    assert health.gaps == stats.messages_dropped
    assert len(samples) == health.accepted == stats.messages_sent


def test_garbage_is_counted_as_malformed_and_the_stream_continues() -> None:
    garbage = [
        b"",
        b"\xff\xfe\xfd not protobuf",
        robot_datagram(12_345)[:-5],  # truncated
        b"\x0a\x02\x08\x05",  # a header with a seqno but no tm
        robot_datagram(12_346, quaternion=(2, 0, 0, 0)),  # not a unit quaternion
    ]
    with running(TrajectorySource()) as (driver, emulator):
        collect_at_least(driver, 5)
        for payload in garbage:
            emulator.inject_datagram(payload)
        injected_ns = time.monotonic_ns()
        after = collect_at_least(driver, 25)
        emulator.close()
        settle(driver)
        health = driver.health()
    assert health.malformed == len(garbage)
    assert (health.gaps, health.duplicates, health.reordered) == (0, 0, 0)
    assert health.received == emulator.stats().messages_sent
    assert after[-1].host_ns > injected_ns  # the stream went on after the garbage


@pytest.mark.parametrize(
    ("sent_layout", "configured", "fc_active"),
    [
        (MeasuredForceLayout.LEGACY, "legacy", None),
        (MeasuredForceLayout.FC_ACTIVE, "fc_active", False),
        (MeasuredForceLayout.LEGACY, "fc_active", "malformed"),
        (MeasuredForceLayout.FC_ACTIVE, "legacy", "malformed"),
    ],
)
def test_measured_force_is_decoded_in_the_configured_layout(
    sent_layout: MeasuredForceLayout, configured: str, fc_active: bool | str | None
) -> None:
    with running(
        TrajectorySource(),
        {"measured_force_layout": configured},
        send_measured_force=True,
        measured_force_layout=sent_layout,
    ) as (driver, emulator):
        assert wait_until(lambda: emulator.stats().messages_sent >= 20)
        emulator.close()
        samples = settle(driver)
        health = driver.health()
    sent = emulator.stats().messages_sent
    if fc_active == "malformed":
        assert (len(samples), health.malformed) == (0, sent)
        return
    assert (len(samples), health.malformed) == (sent, 0)
    for sample in samples:
        force = sample.payload.message.measured_force
        assert force is not None
        assert (force.fc_active, force.values) == (fc_active, (0.0,) * 6)


@pytest.mark.parametrize(
    ("first_session_messages", "reset_clock"),
    [(3, False), (100, True)],  # a step back below / beyond the reorder window
)
def test_restart_with_a_new_seqno_rebases_without_gaps(
    first_session_messages: int, reset_clock: bool
) -> None:
    with running(TrajectorySource()) as (driver, emulator):
        collect_at_least(driver, first_session_messages)
        emulator.stop_session()
        time.sleep(0.1)
        emulator.start_session(reset_clock=reset_clock)
        assert wait_until(lambda: emulator.stats().messages_sent >= first_session_messages + 60)
        emulator.close()
        settle(driver)
        health = driver.health()
        egm_stats = driver.egm_stats()
    # collect_at_least's samples were consumed; the counters cover the whole run
    assert (health.gaps, health.duplicates, health.reordered) == (0, 0, 0)
    assert (health.resyncs, egm_stats.sessions, emulator.stats().sessions) == (1, 2, 2)
    assert health.accepted == health.received == emulator.stats().messages_sent


def test_restart_starts_a_new_session_in_the_samples() -> None:
    with running(TrajectorySource()) as (driver, emulator):
        first = collect_at_least(driver, 10)
        emulator.stop_session()
        time.sleep(0.1)
        first += settle(driver)
        emulator.start_session(reset_clock=True)
        assert wait_until(lambda: emulator.stats().messages_sent >= len(first) + 30)
        emulator.close()
        second = settle(driver)
    assert {s.payload.session for s in first} == {0}
    assert {s.payload.session for s in second} == {1}
    assert [s.sequence for s in second] == list(range(len(second)))
    # tm restarted from 0, and so did the device time; the host stamps kept going
    assert [s.device_time_ns for s in second] == [k * PERIOD_MS * 10**6 for k in range(len(second))]
    assert second[0].host_ns - first[-1].host_ns >= 0.09e9


# --- security --------------------------------------------------------------------------


@pytest.mark.parametrize("pin_port", [True, False])
def test_only_the_configured_controller_is_read_and_answered(pin_port: bool) -> None:
    with ExitStack() as stack:
        senders = []
        for host in (LOOPBACK, LOOPBACK, OTHER_LOOPBACK):
            sock = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
            try:
                sock.bind((host, 0))
            except OSError as err:
                pytest.skip(f"cannot bind {host}: {err}")
            sock.settimeout(0.5)
            senders.append(sock)
        controller, same_host, _ = senders
        port = controller.getsockname()[1] if pin_port else None
        driver = stack.enter_context(EgmDriver(driver_config(controller_port=port)))
        driver.set_guidance_target(make_transform(np.eye(3), [0.5, 0.0, 0.3]))
        for seqno in range(30):
            senders[seqno % 3].sendto(robot_datagram(seqno, x_m=0.1 * (seqno % 3)), driver.address)
            time.sleep(0.001)
        samples = settle(driver)
        stats, health = driver.egm_stats(), driver.health()
        readers = [controller, same_host] if not pin_port else [controller]
        replies = [_read_all(sock) for sock in senders]
    accepted = [s for s in range(30) if s % 3 == 0 or (s % 3 == 1 and not pin_port)]
    assert [s.sequence for s in samples] == accepted
    assert stats.rejected == 30 - len(accepted)
    assert stats.last_rejected_sender is not None
    assert stats.last_rejected_sender[0] == OTHER_LOOPBACK
    assert health.received == len(accepted)
    # every accepted datagram was answered, to its sender only
    assert [len(r) for r in replies] == [10 if s in readers else 0 for s in senders]
    assert driver.controller_address is not None
    for datagram in replies[0]:
        assert decode_sensor(datagram).position_m == (0.5, 0.0, 0.3)


def _read_all(sock: socket.socket) -> list[bytes]:
    datagrams = []
    sock.settimeout(0.2)
    while True:
        try:
            datagrams.append(sock.recv(65536))
        except TimeoutError:
            return datagrams


# --- position guidance -----------------------------------------------------------------

START = make_transform(np.eye(3), [0.5, 0.0, 0.4])
SPEED_M_S = 0.25
ANGULAR_SPEED_RAD_S = 1.0


def test_guidance_moves_the_robot_to_the_target_and_keeps_egm_running() -> None:
    robot = SpeedLimitedRobot(START, SPEED_M_S, ANGULAR_SPEED_RAD_S)
    target = make_transform(exp_so3([0.0, 0.1, 0.3]), [0.55, 0.05, 0.38])
    with running(robot, mode="guidance", comm_timeout_s=0.3) as (driver, emulator):
        samples = collect_at_least(driver, 1)
        driver.set_guidance_target(target)

        def arrived() -> bool:
            samples.extend(driver.drain())
            angle, distance = pose_distance(samples[-1].payload.A_B_F, target)
            return angle < 1e-9 and distance < 1e-9

        assert wait_until(arrived, timeout_s=3.0)
        time.sleep(0.5)  # beyond the communication timeout: the replies keep EGM alive
        samples.extend(driver.drain())
        stats = emulator.stats()
        mci_state = emulator.mci_state
        commands_sent = driver.egm_stats().commands_sent
    assert (mci_state, stats.comm_timeouts) == (MciState.RUNNING, 0)
    last = samples[-1].payload.message
    assert last.mci_state is MciState.RUNNING
    assert last.planned_pose is not None
    np.testing.assert_allclose(last.planned_pose.position_m, target[:3, 3], atol=1e-12)
    # one reply per datagram; the controller takes the newest per cycle
    assert commands_sent >= stats.commands_applied > 0
    # The robot got there at its speed limit, 4 ms at a time.
    positions = np.array([s.payload.A_B_F[:3, 3] for s in samples])
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert 0 < steps.max() <= SPEED_M_S * PERIOD_MS / 1000 * (1 + 1e-9)


def test_without_replies_the_controller_times_out_and_the_robot_holds() -> None:
    robot = SpeedLimitedRobot(START, SPEED_M_S, ANGULAR_SPEED_RAD_S)
    target = make_transform(np.eye(3), [0.5, 0.5, 0.4])  # 2 s away
    with running(robot, mode="guidance", comm_timeout_s=0.2) as (driver, emulator):
        collect_at_least(driver, 1)
        driver.send_pose_command(target)
        assert wait_until(lambda: emulator.mci_state is MciState.ERROR, timeout_s=2.0)
        time.sleep(0.1)
        driver.send_pose_command(target)  # too late: ignored
        time.sleep(0.1)
        emulator.close()
        samples = settle(driver)
        stats = emulator.stats()
    assert (stats.comm_timeouts, stats.commands_applied, stats.commands_ignored) == (1, 1, 1)
    states = [s.payload.message.mci_state for s in samples]
    first_error = states.index(MciState.ERROR)
    assert set(states[first_error:]) == {MciState.ERROR}
    assert set(states[:first_error]) <= {MciState.RUNNING}
    held = [s.payload.A_B_F for s in samples[first_error:]]
    assert all(np.array_equal(A, held[0]) for A in held)
    moved = held[0][1, 3] - START[1, 3]
    # it moved for about the timeout (0.2 s at 0.25 m/s), far short of the target
    assert 0.02 < moved < 0.2


def test_the_controller_takes_commands_from_the_pc_only() -> None:
    robot = SpeedLimitedRobot(START, SPEED_M_S, ANGULAR_SPEED_RAD_S)
    far = CartesianPose((0.9, 0.0, 0.4), (1.0, 0.0, 0.0, 0.0))
    with ExitStack() as stack:
        rogue = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
        rogue.bind((LOOPBACK, 0))  # the PC's host, another port
        driver, emulator = stack.enter_context(running(robot, mode="guidance"))
        collect_at_least(driver, 1)
        rogue.sendto(encode_pose_command(EgmPoseCommand(0, 0, far)), emulator.address)
        assert wait_until(lambda: emulator.stats().rejected_commands == 1)
        time.sleep(0.05)
        emulator.close()
        samples = settle(driver)
        stats = emulator.stats()
    assert (stats.commands_applied, stats.malformed_commands) == (0, 0)
    assert pose_distance(samples[-1].payload.A_B_F, START) == (0.0, 0.0)


# --- lifecycle -------------------------------------------------------------------------


def test_commands_need_a_controller_and_an_open_driver_and_close_is_idempotent() -> None:
    driver = EgmDriver(driver_config())
    with pytest.raises(DriverError, match="start"):
        _ = driver.address
    with pytest.raises(DriverError, match="no EgmRobot received"):
        driver.send_pose_command(START)
    with pytest.raises(ValueError, match="rotation"):
        driver.set_guidance_target(np.diag([2.0, 1.0, 1.0, 1.0]))
    with driver, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as controller:
        controller.bind((LOOPBACK, 0))
        controller.sendto(robot_datagram(0), driver.address)
        assert driver.recv(timeout_s=2.0) is not None
        driver.send_pose_command(START)
        controller.settimeout(1.0)
        command = decode_sensor(controller.recv(65536))
        assert (command.seqno, command.position_m) == (0, (0.5, 0.0, 0.4))
        assert command.tm_ms is not None
        driver.close()
        driver.close()
        assert driver.health().state == "closed"
        with pytest.raises(DriverError, match="not open"):
            driver.send_pose_command(START)
