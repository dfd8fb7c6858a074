"""An ABB robot controller's EGM interface on loopback: ``EgmRobot`` out, ``EgmSensor`` in,
both formatted and parsed with :mod:`ftbridge.drivers.egm_codec`.

The controller side is :class:`EgmController`, a state machine with no sockets: it says
which datagrams are due at a given time and applies the commands it is handed.
:class:`EgmEmulator` serves it from one thread.

Controller model
----------------
- Cycles are paced from a monotonic schedule: cycle ``k`` is due at
  ``t_k = power_up_s + k * sample_rate_ms / 1000`` (host monotonic seconds, so several
  in-process emulators share one clock); each wake-up sends however many are due, so the
  long-run rate is exact whatever the sleep granularity. A backlog (the thread was not
  scheduled in time) is sent at once, as a delaying network would deliver it; beyond
  ``max_burst_s`` of it the older cycles are skipped (their seqnos are used, so the PC sees
  the gap) and counted in ``late_cycles``.
- Each cycle's ``EgmRobot`` carries the flange pose and joints that the
  :class:`RobotSource` reports at ``t_k`` (six joints: a source that reports none gets
  those of :mod:`ftbridge.sim_devices.egm_kinematics`, the inverse kinematics of the
  reported pose, or none, counted in ``joints_unavailable``, where the pose is out of the
  model's reach), ``tm = tm_offset + k * sample_rate_ms`` (ms, wraps at 2^32), the
  wall-clock ``feedBack.time``, motors on, RAPID running, ``utilizationRate`` (the
  configured value: no drives are modelled), ``CollisionInfo`` (never triggered),
  ``RAPIDfromRobot`` (what :meth:`EgmEmulator.set_rapid_from_robot` set) and the MCI state:
  ``STOPPED`` while only streaming, ``RUNNING`` while guiding, ``ERROR`` after a
  communication timeout. While guiding, ``planned`` is the target being followed (pose and
  joints) and ``mciConvergenceMet`` says whether the robot is within ``convergence_m`` and
  ``convergence_deg`` of it; in path correction ``moveIndex`` is 1 (one ``EGMMoveL``).
- A session (``EGMStreamStart`` / ``EGMRunPose`` in RAPID) numbers its messages from 0 (the
  first session from ``initial_seqno``, to exercise the wrap). :meth:`EgmController.stop_session`
  ends it; :meth:`EgmController.start_session` begins a new one, with ``tm`` running on or
  reset to 0.
- Commands: the header of a datagram from the PC is optional (absent ``seqno`` / ``tm`` are
  fine). ``mtype = MSGTYPE_PATH_CORRECTION`` makes it an ``EgmSensorPathCorr``, any other
  type an ``EgmSensor``, except that an untyped datagram is a path correction in
  ``mode="path_correction"``. Undecodable ones are counted in ``malformed_commands``; those
  the running motion has no use for (a path correction during ``EGMRunPose``, a pose
  during ``EGMRunJoint``, anything while only streaming or after a timeout) in
  ``commands_ignored``; poses given as Euler angles in ``unsupported_commands`` (ABB's
  Euler convention is not modelled, and ABB gives Euler angles priority over a quaternion
  sent with them). A command is applied at the next cycle; one that replaces another not
  yet applied is counted in ``commands_overwritten``.
- ``mode="guidance"`` (``EGMRunPose``): ``planned.cartesian`` is the target,
  ``command_pose(A_B_F_target, t_k)``. ``mode="joint_guidance"`` (``EGMRunJoint``):
  ``planned.joints`` (six) are mapped to a flange pose by the kinematic model.
  ``mode="path_correction"`` (``EGMMoveL`` after ``EGMActMove``): the programmed path is
  to hold the pose of the session's first cycle, ``A_0``; a correction ``c`` (mm in the
  sensor frame, taken to be the flange frame) moves the target to
  ``p = p_0 + R_0 c``, ``R = R_0``: corrections are absolute, not summed. ``speedRef``,
  ``externalJoints``, ``RAPIDtoRobot`` and ``pathCorr.age`` are decoded and not acted on
  (the latest ``RAPIDtoRobot`` is kept for :attr:`EgmEmulator.rapid_to_robot`).
- With no command for ``comm_timeout_s`` (counted from the session's start) while
  guiding, the controller does what ``EGMRunPose`` does on ``ERR_UDPUC_COMM``: the robot
  holds where it is (the source is commanded to its current pose), the MCI state becomes
  ``ERROR`` and later commands are ignored until a new session; feedback keeps streaming.
  The time the emulator's own thread was late (a backlog) does not count: it sent nothing
  to answer meanwhile.
- Commands are read only from the address the controller sends to; others are counted and
  dropped.
- ``measuredForce`` is sent only when ``send_measured_force`` is set: six zeros in the
  configured layout (``fcActive = false`` in the newer one), as a robot without force
  control would report.

Fault hooks for tests: :meth:`EgmEmulator.stop_session` / :meth:`EgmEmulator.start_session`
(restart with a new seqno), :meth:`EgmEmulator.drop_every` (every n-th message produced but
not sent: a seqno gap) and :meth:`EgmEmulator.inject_datagram` (any bytes to the PC).
"""

from __future__ import annotations

import ipaddress
import logging
import math
import select
import socket
import threading
import time
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.egm_codec import (
    UINT32_MAX,
    CartesianPose,
    CollisionInfo,
    EgmCodecError,
    EgmRobotMessage,
    EgmSensorCommand,
    MciState,
    MeasuredForce,
    MeasuredForceLayout,
    MessageType,
    MotorState,
    RapidData,
    RapidExecState,
    decode_path_correction,
    decode_sensor,
    encode_robot,
    sensor_message_type,
)
from ftbridge.estimator.frames import (
    canonical_quat_wxyz_floats,
    make_transform,
    pose_from_xyz_quat,
    transform_error,
)
from ftbridge.sim_devices.egm_kinematics import IRB_6640, SixAxisArm
from ftbridge.sim_devices.faults import DatagramFaults
from ftbridge.sim_devices.lifecycle import Address, EmulatorBase, Worker

FloatArray = NDArray[np.float64]
EmulatorMode = Literal["stream", "guidance", "joint_guidance", "path_correction"]
_MODES = ("stream", "guidance", "joint_guidance", "path_correction")
#: Joints of the robot arm (EgmJoints carries six for a six-axis robot).
ROBOT_JOINTS = 6

_log = logging.getLogger(__name__)

_MODULUS = UINT32_MAX + 1
#: How long the server thread blocks before looking at the stop flag.
_POLL_S = 0.05
_US_PER_S = 1_000_000


class RobotSource(Protocol):
    """The robot behind the controller.

    The virtual cell's world model implements this; tests use small deterministic classes.
    Both methods are called from the emulator's one thread, with non-decreasing times.
    """

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, FloatArray | None]:
        """The measured flange pose and joints at ``t_s`` (host monotonic seconds).

        Returns
        -------
        A_B_F : ndarray, shape (4, 4)
            Flange pose in the EGM correction frame (the robot base), m.
        joints_deg : ndarray, shape (n,), or None
            Joint angles in degrees, or None when the robot does not report them.
        """
        ...

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        """Move toward ``A_B_F_target`` (shape (4, 4), m) from ``t_s`` on."""
        ...


@dataclass(frozen=True, slots=True)
class EgmEmulatorConfig:
    """The emulated controller's EGM setup (validated on construction).

    Parameters
    ----------
    pc_host, pc_port : str, int
        Where ``EgmRobot`` goes (the controller's "Remote Address" and "Remote Port").
    host, port : str, int
        The controller's own UDP address (IPv4); port 0 lets the OS choose (tests).
    sample_rate_ms : int
        EGM cycle (``\\SampleRate`` of ``EGMActPose``), a multiple of 4 ms.
    mode : {"stream", "guidance", "joint_guidance", "path_correction"}
        Feedback only (``EGMStreamStart``), pose guidance (``EGMRunPose``), joint guidance
        (``EGMRunJoint``) or path correction (``EGMMoveL``), see the module docstring.
    comm_timeout_s : float
        ``\\CommTimeout`` of ``EGMSetupUC``: guidance stops after this long without a command.
    measured_force_layout : MeasuredForceLayout
        Layout of ``measuredForce`` when it is sent.
    send_measured_force : bool
        Whether ``measuredForce`` is sent.
    initial_seqno : int
        seqno of the first session's first message (near 2^32 to exercise the wrap).
    max_burst_s : float
        Largest backlog the sender catches up on at once; older cycles are skipped.
    kinematics : SixAxisArm or None
        The arm that gives joints to a source reporting none, and poses to joint commands
        (None: no joints are derived; joint guidance then needs a model).
    utilization_rate : float
        ``utilizationRate``, sent as it is (the emulator models no drives).
    convergence_m, convergence_deg : float
        ``mciConvergenceMet`` is true within this distance and angle of the target; the
        defaults are the ``egm_minmax`` of public RAPID examples (1 mm, 2 deg).
    """

    pc_host: str = "127.0.0.1"
    pc_port: int = 6510
    host: str = "127.0.0.1"
    port: int = 0
    sample_rate_ms: int = 4
    mode: EmulatorMode = "stream"
    comm_timeout_s: float = 1.0
    measured_force_layout: MeasuredForceLayout = MeasuredForceLayout.FC_ACTIVE
    send_measured_force: bool = False
    initial_seqno: int = 0
    max_burst_s: float = 1.0
    kinematics: SixAxisArm | None = IRB_6640
    utilization_rate: float = 0.0
    convergence_m: float = 0.001
    convergence_deg: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.pc_port < 65536:
            raise ValueError(f"pc_port must be 1..65535, got {self.pc_port!r}")
        if not 0 <= self.port < 65536:
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if self.sample_rate_ms < 4 or self.sample_rate_ms % 4:
            raise ValueError(f"sample_rate_ms must be a multiple of 4, got {self.sample_rate_ms}")
        if self.mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {self.mode!r}")
        if self.mode == "joint_guidance" and self.kinematics is None:
            raise ValueError("joint_guidance maps joints to poses: it needs kinematics")
        if not math.isfinite(self.utilization_rate):
            raise ValueError(f"utilization_rate must be finite, got {self.utilization_rate}")
        for name in ("convergence_m", "convergence_deg"):
            if not 0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.comm_timeout_s < math.inf:
            raise ValueError(f"comm_timeout_s must be positive, got {self.comm_timeout_s}")
        if not 0 <= self.initial_seqno <= UINT32_MAX:
            raise ValueError(f"initial_seqno must be a uint32, got {self.initial_seqno}")
        if not 0 < self.max_burst_s < math.inf:
            raise ValueError(f"max_burst_s must be positive, got {self.max_burst_s}")

    @property
    def period_s(self) -> float:
        return self.sample_rate_ms / 1000.0


@dataclass(frozen=True, slots=True)
class EgmEmulatorStats:
    """Counters of the emulated controller."""

    messages_sent: int
    messages_dropped: int
    late_cycles: int
    sessions: int
    commands_applied: int
    commands_ignored: int
    commands_overwritten: int
    unsupported_commands: int
    malformed_commands: int
    rejected_commands: int
    comm_timeouts: int
    joints_unavailable: int
    send_errors: int


def _pose_to_wire(A_B_F: FloatArray) -> CartesianPose:
    # on floats: scipy's Rotation took half of this thread's time (114 us a call)
    x, y, z = A_B_F[:3, 3].tolist()
    return CartesianPose((x, y, z), canonical_quat_wxyz_floats(A_B_F[:3, :3]))


class EgmController:
    """The controller's EGM state machine, without sockets or a clock of its own.

    ``due`` returns the datagrams due by ``now_s``; ``next_due_s`` says when the next one
    will be; ``handle_command`` takes an ``EgmSensor`` from the PC. Not thread-safe:
    :class:`EgmEmulator` calls it under one lock.
    """

    def __init__(self, config: EgmEmulatorConfig, source: RobotSource, power_up_s: float):
        self._config = config
        self._source = source
        self._power_up_s = power_up_s
        self._max_burst = max(1, int(config.max_burst_s / config.period_s))
        self._running = False
        self._next_k = 0  # cycle index of the next message
        self._seqno = 0
        self._tm_offset_ms = 0
        self._produced = 0  # messages produced in this session
        self._drop_every: int | None = None
        self._mci_state = MciState.UNDEFINED
        self._target: FloatArray | None = None  # being followed
        # Received, applied at the next cycle: a pose, or a path correction (m).
        self._pending: FloatArray | None = None
        self._pending_offset: tuple[float, float, float] | None = None
        # The joints a joint command asked for, kept with its pose and its target.
        self._pending_joints: tuple[float, ...] = ()
        self._target_joints: tuple[float, ...] = ()
        self._path_origin: FloatArray | None = None  # A_0 of path correction
        self._joints: tuple[float, ...] | None = None  # last derived, for continuity
        self._last_command_s = 0.0
        self.rapid_from_robot = RapidData(False)
        self.rapid_to_robot: RapidData | None = None
        self.sessions = 0
        self.messages_sent = 0
        self.messages_dropped = 0
        self.late_cycles = 0
        self.commands_applied = 0
        self.commands_ignored = 0
        self.commands_overwritten = 0
        self.unsupported_commands = 0
        self.malformed_commands = 0
        self.comm_timeouts = 0
        self.joints_unavailable = 0

    @property
    def mci_state(self) -> MciState:
        return self._mci_state

    # --- sessions ----------------------------------------------------------------------

    def cycle_time_s(self, k: int) -> float:
        """Schedule time of cycle ``k``: ``t_k = t_power_up + k * period``."""
        return self._power_up_s + k * self._config.period_s

    def start_session(self, now_s: float, first_seqno: int = 0, reset_clock: bool = False) -> None:
        """Begin a session at the first cycle after ``now_s``, numbered from ``first_seqno``."""
        # k_next = floor((t - t_power_up) / period) + 1
        self._next_k = math.floor((now_s - self._power_up_s) / self._config.period_s) + 1
        self._seqno = first_seqno % _MODULUS
        if reset_clock:
            # tm_k = tm_offset + k * period_ms, 0 at the session's first cycle
            self._tm_offset_ms = -self._next_k * self._config.sample_rate_ms
        self._produced = 0
        self._target, self._target_joints = None, ()
        self._pending, self._pending_joints = None, ()
        self._pending_offset = None
        self._path_origin = None
        self._last_command_s = now_s
        guiding = self._config.mode != "stream"
        self._mci_state = MciState.RUNNING if guiding else MciState.STOPPED
        self._running = True
        self.sessions += 1

    def stop_session(self) -> None:
        """End the session: nothing more is sent until :meth:`start_session`."""
        self._running = False
        self._mci_state = MciState.STOPPED
        self._target, self._target_joints = None, ()
        self._pending, self._pending_joints = None, ()
        self._pending_offset = None

    def drop_every(self, n: int | None) -> None:
        """Produce but do not send every ``n``-th message of the session (None: send all)."""
        if n is not None and n < 1:
            raise ValueError(f"n must be >= 1 or None, got {n}")
        self._drop_every = n

    # --- commands ----------------------------------------------------------------------

    def handle_command(self, data: bytes, now_s: float) -> None:
        """Take one ``EgmSensor`` or ``EgmSensorPathCorr`` datagram from the PC, received at
        ``now_s`` (see the module docstring for what is applied, ignored and counted)."""
        mode = self._config.mode
        try:
            mtype = sensor_message_type(data)
            is_path = mtype is MessageType.PATH_CORRECTION or (
                mtype is MessageType.UNDEFINED and mode == "path_correction"
            )
            if is_path:
                offset = decode_path_correction(data).offset_m
            else:
                command = decode_sensor(data)
        except EgmCodecError:
            self.malformed_commands += 1
            return
        if not self._running or self._mci_state is not MciState.RUNNING:
            self.commands_ignored += 1
            return
        if is_path != (mode == "path_correction"):
            self.commands_ignored += 1
            return
        self._last_command_s = now_s
        if is_path:
            self._replace_pending(None, offset)
            return
        if command.rapid_to_robot is not None:
            self.rapid_to_robot = command.rapid_to_robot
        target = self._guidance_target(command)
        if target is not None:
            joints = command.joints_deg if mode == "joint_guidance" else ()
            self._replace_pending(target, None, joints)

    def _guidance_target(self, command: EgmSensorCommand) -> FloatArray | None:
        """The flange pose an ``EgmSensor`` asks for in the running mode, or None (counted)."""
        if self._config.mode == "joint_guidance":
            kinematics = self._config.kinematics
            assert kinematics is not None  # the configuration requires it
            if not command.joints_deg:
                self.commands_ignored += 1  # no planned joints: nothing for EGMRunJoint
                return None
            if len(command.joints_deg) != ROBOT_JOINTS:
                self.malformed_commands += 1
                return None
            return kinematics.forward(command.joints_deg)
        if command.euler_deg is not None:
            self.unsupported_commands += 1
            return None
        pose = command.pose
        if pose is None:
            self.commands_ignored += 1  # no planned pose: nothing for EGMRunPose
            return None
        try:
            return pose_from_xyz_quat(pose.position_m, pose.quaternion_wxyz)
        except ValueError:  # not a unit quaternion
            self.malformed_commands += 1
            return None

    def _replace_pending(
        self,
        pose: FloatArray | None,
        offset: tuple[float, float, float] | None,
        joints: tuple[float, ...] = (),
    ) -> None:
        if self._pending is not None or self._pending_offset is not None:
            self.commands_overwritten += 1
        self._pending, self._pending_offset, self._pending_joints = pose, offset, joints

    # --- output ------------------------------------------------------------------------

    def next_due_s(self) -> float | None:
        """When the next message is due (None while no session runs)."""
        return self.cycle_time_s(self._next_k) if self._running else None

    def due(self, now_s: float) -> list[bytes]:
        """The datagrams due by ``now_s``, oldest first (dropped ones left out)."""
        if not self._running:
            return []
        latest = math.floor((now_s - self._power_up_s) / self._config.period_s)
        count = latest - self._next_k + 1
        if count <= 0:
            return []
        # While the controller itself was late (its thread not run: a busy host) it sent
        # the PC nothing to answer; that time does not count towards the CommTimeout.
        late_s = now_s - self.cycle_time_s(self._next_k) - self._config.period_s
        if late_s > 0:
            self._last_command_s += late_s
        if count > self._max_burst:
            late = count - self._max_burst
            self._next_k += late
            self._seqno = (self._seqno + late) % _MODULUS
            self.late_cycles += late
            count = self._max_burst
        datagrams = []
        for _ in range(count):
            datagram = self._produce()
            if datagram is not None:
                datagrams.append(datagram)
        self.messages_sent += len(datagrams)
        return datagrams

    def _produce(self) -> bytes | None:
        """The next cycle's datagram, or None if the drop fault eats it."""
        c = self._config
        k = self._next_k
        t_s = self.cycle_time_s(k)
        guiding = self._mci_state is MciState.RUNNING and c.mode != "stream"
        if guiding and self._pending_offset is not None and self._path_origin is not None:
            # p = p_0 + R_0 c, R = R_0
            R_0, p_0 = self._path_origin[:3, :3], self._path_origin[:3, 3]
            self._pending = make_transform(R_0, p_0 + R_0 @ np.array(self._pending_offset))
            self._pending_offset = None
        if guiding and self._pending is not None:
            self._target, self._pending = self._pending, None
            self._target_joints, self._pending_joints = self._pending_joints, ()
            if self._target_joints:
                self._joints = self._target_joints  # the wrist solution the PC asked for
            self._source.command_pose(self._target, t_s)
            self.commands_applied += 1
        A_B_F, source_joints = self._source.robot_measurement(t_s)
        if c.mode == "path_correction" and self._path_origin is None:
            self._path_origin = A_B_F
        if guiding and t_s - self._last_command_s > c.comm_timeout_s:
            # ERR_UDPUC_COMM: EGMRunPose stops, the robot holds where it is.
            self._source.command_pose(A_B_F, t_s)
            self._mci_state = MciState.ERROR
            self._target, self._target_joints = None, ()
            self.comm_timeouts += 1
        if source_joints is not None:
            joints: tuple[float, ...] = tuple(float(j) for j in source_joints)
        else:
            joints = self._derive_joints(A_B_F)
        measured_force = None
        if c.send_measured_force:
            fc_active = None if c.measured_force_layout is MeasuredForceLayout.LEGACY else False
            measured_force = MeasuredForce(fc_active, (0.0,) * 6)
        target = self._target
        planned_joints: tuple[float, ...] = ()
        converged = False
        if target is not None:
            planned_joints = self._target_joints
            if not planned_joints and c.kinematics is not None:
                near = joints if len(joints) == ROBOT_JOINTS else None
                planned_joints = c.kinematics.inverse(target, near) or ()
            angle_rad, distance_m = transform_error(A_B_F, target)
            converged = (
                float(distance_m) <= c.convergence_m
                and math.degrees(float(angle_rad)) <= c.convergence_deg
            )
        message = EgmRobotMessage(
            seqno=self._seqno,
            tm_ms=(self._tm_offset_ms + k * c.sample_rate_ms) % _MODULUS,
            flange_pose=_pose_to_wire(A_B_F),
            joints_deg=joints,
            feedback_time_us=time.time_ns() // 1000,
            planned_pose=None if target is None else _pose_to_wire(target),
            motor_state=MotorState.ON,
            mci_state=self._mci_state,
            rapid_exec_state=RapidExecState.RUNNING,
            mci_convergence_met=converged,
            measured_force=measured_force,
            planned_joints_deg=planned_joints,
            utilization_rate=c.utilization_rate,
            move_index=1 if c.mode == "path_correction" else None,
            collision_info=CollisionInfo(triggered=False),
            rapid_from_robot=self.rapid_from_robot,
        )
        self._next_k += 1
        self._seqno = (self._seqno + 1) % _MODULUS
        self._produced += 1
        if self._drop_every is not None and self._produced % self._drop_every == 0:
            self.messages_dropped += 1
            return None
        return encode_robot(message, c.measured_force_layout)

    def _derive_joints(self, A_B_F: FloatArray) -> tuple[float, ...]:
        """Joints of the kinematic model at ``A_B_F``, near the previous ones; () when the
        pose is out of reach (counted) or no model is configured."""
        kinematics = self._config.kinematics
        if kinematics is None:
            return ()
        joints = kinematics.inverse(A_B_F, self._joints)
        if joints is None:
            self.joints_unavailable += 1
            return ()
        self._joints = joints
        return joints


def _resolve_ip(host: str) -> str:
    info = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)[0]
    return str(ipaddress.ip_address(str(info[4][0])))


class EgmEmulator(EmulatorBase):
    """A robot controller serving :class:`EgmController` over UDP.

    Parameters
    ----------
    source : RobotSource
        The robot.
    config : EgmEmulatorConfig

    :meth:`start` binds, starts the first session and the server thread; use as a context
    manager, or call :meth:`start` and :meth:`close`.
    """

    def __init__(self, source: RobotSource, config: EgmEmulatorConfig) -> None:
        super().__init__()
        self.config = config
        self._source = source
        self._lock = threading.Lock()
        self._controller: EgmController | None = None
        self._udp: socket.socket | None = None
        self._pc: Address | None = None
        self._rejected_commands = 0
        self._send_errors = 0
        self._faults: DatagramFaults | None = None

    # --- lifecycle ---------------------------------------------------------------------

    def _open(self) -> list[Worker]:
        """Bind and start the first session; the server thread."""
        c = self.config
        self._pc = (_resolve_ip(c.pc_host), c.pc_port)
        udp = self._udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind((c.host, c.port))
        udp.setblocking(False)
        now_s = time.monotonic()
        controller = EgmController(c, self._source, now_s)
        controller.start_session(now_s, first_seqno=c.initial_seqno)
        self._controller = controller
        return [("egm-emulator", self._serve)]

    def _release(self) -> None:
        if self._udp is not None:
            self._udp.close()

    # --- state -------------------------------------------------------------------------

    @property
    def controller(self) -> EgmController:
        if self._controller is None:
            raise self._not_started()
        return self._controller

    @property
    def address(self) -> Address:
        """The controller's own (host, port), where commands are read."""
        return self._address_of(self._udp)

    @property
    def mci_state(self) -> MciState:
        with self._lock:
            return self.controller.mci_state

    def stats(self) -> EgmEmulatorStats:
        with self._lock:
            s = self.controller
            return EgmEmulatorStats(
                messages_sent=s.messages_sent,
                messages_dropped=s.messages_dropped,
                late_cycles=s.late_cycles,
                sessions=s.sessions,
                commands_applied=s.commands_applied,
                commands_ignored=s.commands_ignored,
                commands_overwritten=s.commands_overwritten,
                unsupported_commands=s.unsupported_commands,
                malformed_commands=s.malformed_commands,
                rejected_commands=self._rejected_commands,
                comm_timeouts=s.comm_timeouts,
                joints_unavailable=s.joints_unavailable,
                send_errors=self._send_errors,
            )

    @property
    def rapid_to_robot(self) -> RapidData | None:
        """The latest ``RAPIDtoRobot`` the PC sent (what RAPID would read), or None."""
        with self._lock:
            return self.controller.rapid_to_robot

    def set_rapid_from_robot(self, data: RapidData) -> None:
        """What RAPID sends from now on in ``RAPIDfromRobot``."""
        with self._lock:
            self.controller.rapid_from_robot = data

    # --- fault hooks -------------------------------------------------------------------

    def stop_session(self) -> None:
        """EGM stops: no more ``EgmRobot`` until :meth:`start_session`."""
        with self._lock:
            self.controller.stop_session()

    def start_session(self, reset_clock: bool = False) -> None:
        """EGM starts again: a new session numbered from 0 (``tm`` from 0 if ``reset_clock``)."""
        with self._lock:
            self.controller.start_session(time.monotonic(), reset_clock=reset_clock)

    def drop_every(self, n: int | None) -> None:
        """Every ``n``-th message is produced (its seqno used) but not sent; None: all sent."""
        with self._lock:
            self.controller.drop_every(n)

    def inject_faults(self, faults: DatagramFaults | None) -> None:
        """Pass every ``EgmRobot`` datagram sent from now on through ``faults``."""
        self._faults = faults

    def inject_datagram(self, payload: bytes) -> None:
        """Send ``payload`` as it is to the PC, from the controller's port."""
        if self._udp is None or self._pc is None:
            raise self._not_started()
        self._udp.sendto(payload, self._pc)

    # --- server thread -----------------------------------------------------------------

    def _serve(self) -> None:
        udp, pc = self._udp, self._pc
        assert udp is not None
        assert pc is not None
        while not self._stop.is_set():
            with self._lock:
                datagrams = self.controller.due(time.monotonic())
                next_due_s = self.controller.next_due_s()
            faults = self._faults
            if faults is not None:
                datagrams = [out for d in datagrams for out in faults.apply(d)]
            for datagram in datagrams:
                try:
                    udp.sendto(datagram, pc)
                except OSError as err:  # a full socket buffer or a vanished route
                    with self._lock:
                        self._send_errors += 1
                    _log.debug("egm emulator: send to %s failed: %s", pc, err)
            timeout_s = _POLL_S
            if next_due_s is not None:
                timeout_s = min(_POLL_S, max(0.0, next_due_s - time.monotonic()))
            readable, _, _ = select.select([udp], [], [], timeout_s)
            if readable:
                self._read_commands(udp, pc)

    def _read_commands(self, udp: socket.socket, pc: Address) -> None:
        while True:
            try:
                data, sender = udp.recvfrom(65536)
            except BlockingIOError:
                return
            except OSError as err:  # e.g. an ICMP error reported for an earlier send
                _log.debug("egm emulator: receive failed: %s", err)
                return
            with self._lock:
                if (str(ipaddress.ip_address(sender[0])), int(sender[1])) != pc:
                    self._rejected_commands += 1
                    continue
                self.controller.handle_command(data, time.monotonic())
