"""ABB EGM codec: ``EgmRobot``, ``EgmSensor`` and ``EgmSensorPathCorr`` datagrams to and
from frozen dataclasses.

Pure functions over bytes (no sockets, no clocks); the only module that touches the
protobuf classes of :mod:`ftbridge.drivers.egm_pb2`, so the driver and the emulator above it
see plain dataclasses. The schema is ``proto/egm.proto``; docs/egm.md says what each side
models.

What is required
----------------
Every field of ABB's egm.proto outside ``EgmCartesian``, ``EgmQuaternion``, ``EgmEuler``,
``EgmClock`` and ``EgmPathCorr`` is optional, and senders leave fields out:

- ``EgmRobot`` (controller -> PC) must carry ``header.seqno``, ``header.tm`` and
  ``feedBack.cartesian``: a controller always sends them, and the driver cannot place or
  sequence a sample without them. Everything else may be absent, the newer fields
  (``utilizationRate``, ``moveIndex``, ``CollisionInfo``, ``RAPIDfromRobot``) included.
- ``EgmSensor`` and ``EgmSensorPathCorr`` (PC -> controller) need no header field at all
  (third-party clients send ``seqno`` and ``mtype`` but no ``tm``): absent ones decode as
  ``None`` / ``MessageType.UNDEFINED``. An ``EgmSensor`` may carry a pose, joints, both or
  neither; what a controller makes of that is the emulator's business.

Units, wire -> dataclass
------------------------
- position: ``EgmCartesian`` is in mm; the dataclasses hold metres, ``p_m = p_mm / 1000``
  (and ``p_mm = 1000 p_m`` when encoding).
- orientation: ``EgmQuaternion (u0, u1, u2, u3)`` with ``u0`` the scalar is the package's
  scalar-first ``(w, x, y, z)`` as it stands; it is neither normalised nor checked for unit
  norm here (:func:`ftbridge.estimator.frames.quat_wxyz_to_matrix` checks it). Poses sent
  with Euler angles only are rejected: the codec does not guess ABB's Euler convention.
- joints: degrees on the wire and in the dataclasses.
- ``header.tm``: the controller's send time in ms, an unsigned 32-bit counter that wraps.
- ``EgmClock (sec, usec)``: one integer of microseconds since 1970-01-01,
  ``t_us = 10^6 sec + usec``.
- measured force: the six values as the controller sends them; the layout of field 9 depends
  on the RobotWare version and is chosen by :class:`MeasuredForceLayout`.

Every failure to decode (bytes that are not protobuf, a missing required field, a
non-finite value, a measured force that does not match the configured layout) and every
value that the wire format cannot carry raises :class:`EgmCodecError`.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable
from dataclasses import dataclass

from google.protobuf.message import DecodeError

from ftbridge.drivers import egm_pb2
from ftbridge.errors import FtBridgeError

#: Largest value of the ``uint32`` header fields (``seqno``, ``tm``).
UINT32_MAX = 2**32 - 1
#: Largest value of ``EgmClock.sec`` (uint64).
UINT64_MAX = 2**64 - 1
#: Number of values in a measured force: Fx, Fy, Fz, Tx, Ty, Tz.
MEASURED_FORCE_LENGTH = 6
_MM_PER_M = 1000.0
_US_PER_S = 1_000_000


class EgmCodecError(FtBridgeError, ValueError):
    """An EGM datagram cannot be decoded, or a value cannot be encoded.

    The message names the field (``EgmRobot.feedBack.cartesian.pos``) and what is wrong.
    """


class MeasuredForceLayout(enum.Enum):
    """The two layouts of ``EgmRobot.measuredForce`` (field 9); a configuration choice."""

    #: Older RobotWare egm.proto: ``repeated double force = 1``.
    LEGACY = "legacy"
    #: Newer RobotWare egm.proto: ``optional bool fcActive = 1; repeated double force = 2``.
    FC_ACTIVE = "fc_active"


class MessageType(enum.IntEnum):
    """``EgmHeader.MessageType``."""

    UNDEFINED = 0
    COMMAND = 1
    DATA = 2
    CORRECTION = 3
    PATH_CORRECTION = 4


class MotorState(enum.IntEnum):
    """``EgmMotorState.MotorStateType``; ``UNDEFINED`` also when the robot does not report it."""

    UNDEFINED = 0
    ON = 1
    OFF = 2


class MciState(enum.IntEnum):
    """``EgmMCIState.MCIStateType``, the state of the EGM motion interface."""

    UNDEFINED = 0
    ERROR = 1
    STOPPED = 2
    RUNNING = 3


class RapidExecState(enum.IntEnum):
    """``EgmRapidCtrlExecState.RapidCtrlExecStateType``, RAPID program execution."""

    UNDEFINED = 0
    STOPPED = 1
    RUNNING = 2


@dataclass(frozen=True)
class CartesianPose:
    """A pose as EGM carries it, in SI units.

    Attributes
    ----------
    position_m : tuple of 3 float
        Position in metres.
    quaternion_wxyz : tuple of 4 float
        Orientation, scalar first.
    """

    position_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]

    def __post_init__(self) -> None:
        _check_length(_finite(self.position_m, "position_m"), 3, "position_m")
        _check_length(_finite(self.quaternion_wxyz, "quaternion_wxyz"), 4, "quaternion_wxyz")


@dataclass(frozen=True)
class MeasuredForce:
    """``EgmRobot.measuredForce``.

    Attributes
    ----------
    fc_active : bool or None
        Whether force control is active; ``None`` in the legacy layout or when not sent.
    values : tuple of float
        Fx, Fy, Fz, Tx, Ty, Tz as the controller sends them (six values), or empty.
    """

    fc_active: bool | None
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if _finite(self.values, "measured force values"):
            _check_length(self.values, MEASURED_FORCE_LENGTH, "measured force values")


@dataclass(frozen=True)
class CollisionInfo:
    """``EgmRobot.CollisionInfo`` (newer RobotWare).

    Attributes
    ----------
    triggered : bool or None
        ``collsionTriggered`` (ABB's spelling), None when not sent.
    quota : tuple of float
        ``collDetQuota``, one value per axis as the controller sends them.
    """

    triggered: bool | None
    quota: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _finite(self.quota, "CollisionInfo.collDetQuota")


@dataclass(frozen=True)
class RapidData:
    """``EgmRAPIDdata``: what RAPID and the sensor exchange (``RAPIDfromRobot``,
    ``RAPIDtoRobot``; newer RobotWare).

    Attributes
    ----------
    digital : bool or None
        ``digVal``, None when not sent.
    numbers : tuple of float
        ``dnum``.
    """

    digital: bool | None
    numbers: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _finite(self.numbers, "EgmRAPIDdata.dnum")


@dataclass(frozen=True)
class EgmRobotMessage:
    """One decoded ``EgmRobot`` datagram (controller -> PC).

    Attributes
    ----------
    seqno : int
        ``header.seqno``, uint32; gaps reveal lost datagrams.
    tm_ms : int
        ``header.tm``, the controller's send time in ms, uint32, wraps.
    flange_pose : CartesianPose
        ``feedBack.cartesian``: the measured pose of the tool frame EGM was set up with
        (the flange for ``tool0``), in the EGM correction frame.
    joints_deg : tuple of float
        ``feedBack.joints``, measured joint angles in degrees; empty when not sent.
    message_type : MessageType
        ``header.mtype`` (``DATA`` from a controller).
    feedback_time_us : int or None
        ``feedBack.time`` in microseconds since 1970-01-01, when sent.
    planned_pose : CartesianPose or None
        ``planned.cartesian``, when sent.
    motor_state, mci_state, rapid_exec_state
        The controller's states; ``UNDEFINED`` when not sent.
    mci_convergence_met : bool
        ``mciConvergenceMet``; ``False`` when not sent.
    measured_force : MeasuredForce or None
        ``measuredForce``, when sent.
    planned_joints_deg : tuple of float
        ``planned.joints``; empty when not sent.
    external_joints_deg : tuple of float
        ``feedBack.externalJoints`` (degrees, or mm for linear axes); empty when not sent.
    test_signals : tuple of float
        ``testSignals.signals``; empty when not sent.
    utilization_rate : float or None
        ``utilizationRate`` as the controller sends it, when sent.
    move_index : int or None
        ``moveIndex`` (uint32), when sent.
    collision_info : CollisionInfo or None
        ``CollisionInfo``, when sent.
    rapid_from_robot : RapidData or None
        ``RAPIDfromRobot``, when sent.
    """

    seqno: int
    tm_ms: int
    flange_pose: CartesianPose
    joints_deg: tuple[float, ...] = ()
    message_type: MessageType = MessageType.DATA
    feedback_time_us: int | None = None
    planned_pose: CartesianPose | None = None
    motor_state: MotorState = MotorState.UNDEFINED
    mci_state: MciState = MciState.UNDEFINED
    rapid_exec_state: RapidExecState = RapidExecState.UNDEFINED
    mci_convergence_met: bool = False
    measured_force: MeasuredForce | None = None
    planned_joints_deg: tuple[float, ...] = ()
    external_joints_deg: tuple[float, ...] = ()
    test_signals: tuple[float, ...] = ()
    utilization_rate: float | None = None
    move_index: int | None = None
    collision_info: CollisionInfo | None = None
    rapid_from_robot: RapidData | None = None

    def __post_init__(self) -> None:
        _check_uint32(self.seqno, "seqno")
        _check_uint32(self.tm_ms, "tm_ms")
        for name in ("joints_deg", "planned_joints_deg", "external_joints_deg", "test_signals"):
            _finite(getattr(self, name), name)
        if self.utilization_rate is not None:
            _finite((self.utilization_rate,), "utilization_rate")
        if self.move_index is not None:
            _check_uint32(self.move_index, "move_index")
        time_us = self.feedback_time_us
        if time_us is not None and not 0 <= time_us // _US_PER_S <= UINT64_MAX:
            raise EgmCodecError(f"feedback_time_us must fit EgmClock (uint64 s), got {time_us}")


@dataclass(frozen=True)
class EgmPoseCommand:
    """An ``EgmSensor`` datagram (PC -> controller) commanding a planned pose.

    Attributes
    ----------
    seqno : int
        ``header.seqno``, uint32, incremented by the sender per datagram.
    tm_ms : int
        ``header.tm``, the sender's time in ms, uint32.
    pose : CartesianPose
        ``planned.cartesian``: target pose of the EGM tool frame in the correction frame.
    """

    seqno: int
    tm_ms: int
    pose: CartesianPose

    def __post_init__(self) -> None:
        _check_uint32(self.seqno, "seqno")
        _check_uint32(self.tm_ms, "tm_ms")


@dataclass(frozen=True)
class EgmSensorCommand:
    """An ``EgmSensor`` datagram (PC -> controller) as any sender may write it.

    Attributes
    ----------
    seqno, tm_ms : int or None
        ``header.seqno`` and ``header.tm``, None when not sent.
    message_type : MessageType
        ``header.mtype``; ``UNDEFINED`` when not sent.
    position_m : tuple of 3 float or None
        ``planned.cartesian.pos``, m.
    quaternion_wxyz : tuple of 4 float or None
        ``planned.cartesian.orient``, scalar first.
    euler_deg : tuple of 3 float or None
        ``planned.cartesian.euler``, degrees; ABB gives it priority over the quaternion.
    joints_deg : tuple of float
        ``planned.joints``; empty when not sent.
    external_joints_deg : tuple of float
        ``planned.externalJoints``.
    speed_joints_deg_s, speed_cartesian, speed_external : tuple of float
        ``speedRef.joints`` (deg/s), ``speedRef.cartesians`` (mm/s and deg/s, as sent),
        ``speedRef.externalJoints``.
    rapid_to_robot : RapidData or None
        ``RAPIDtoRobot``, when sent.
    """

    seqno: int | None = None
    tm_ms: int | None = None
    message_type: MessageType = MessageType.UNDEFINED
    position_m: tuple[float, float, float] | None = None
    quaternion_wxyz: tuple[float, float, float, float] | None = None
    euler_deg: tuple[float, float, float] | None = None
    joints_deg: tuple[float, ...] = ()
    external_joints_deg: tuple[float, ...] = ()
    speed_joints_deg_s: tuple[float, ...] = ()
    speed_cartesian: tuple[float, ...] = ()
    speed_external: tuple[float, ...] = ()
    rapid_to_robot: RapidData | None = None

    @property
    def pose(self) -> CartesianPose | None:
        """``planned.cartesian`` as a pose when it has a position and a quaternion."""
        if self.position_m is None or self.quaternion_wxyz is None:
            return None
        return CartesianPose(self.position_m, self.quaternion_wxyz)


@dataclass(frozen=True)
class EgmPathCorrection:
    """An ``EgmSensorPathCorr`` datagram (PC -> controller).

    Attributes
    ----------
    seqno, tm_ms : int or None
        ``header.seqno`` and ``header.tm``, None when not sent.
    message_type : MessageType
        ``header.mtype`` (``PATH_CORRECTION`` from a well-behaved sender).
    offset_m : tuple of 3 float
        ``pathCorr.pos``: the correction in the sensor frame of ``EGMActMove``, m.
    age_ms : int
        ``pathCorr.age``: the measurement's age, ms (uint32).
    """

    offset_m: tuple[float, float, float]
    age_ms: int
    seqno: int | None = None
    tm_ms: int | None = None
    message_type: MessageType = MessageType.PATH_CORRECTION

    def __post_init__(self) -> None:
        _check_length(_finite(self.offset_m, "offset_m"), 3, "offset_m")
        _check_uint32(self.age_ms, "age_ms")
        for name in ("seqno", "tm_ms"):
            value = getattr(self, name)
            if value is not None:
                _check_uint32(value, name)


def decode_robot(data: bytes, layout: MeasuredForceLayout) -> EgmRobotMessage:
    """Decode an ``EgmRobot`` datagram.

    Parameters
    ----------
    data : bytes
        One UDP payload from the controller.
    layout : MeasuredForceLayout
        The layout of field 9 (``measuredForce``) that the controller's RobotWare uses.

    Returns
    -------
    EgmRobotMessage

    Raises
    ------
    EgmCodecError
        If ``data`` is not an ``EgmRobot``, lacks ``header.seqno``, ``header.tm`` or
        ``feedBack.cartesian`` (position and quaternion), or carries a non-finite value or a
        measured force that does not fit ``layout``.
    """
    robot = egm_pb2.EgmRobot()
    _parse(robot, data, "EgmRobot")
    header, feedback, planned = robot.header, robot.feedBack, robot.planned
    if not (robot.HasField("header") and header.HasField("seqno") and header.HasField("tm")):
        raise EgmCodecError("EgmRobot.header lacks seqno or tm")
    if not (robot.HasField("feedBack") and feedback.HasField("cartesian")):
        raise EgmCodecError("EgmRobot lacks feedBack.cartesian")
    planned_pose = None
    if planned.HasField("cartesian"):
        planned_pose = _pose_from_wire(planned.cartesian, "EgmRobot.planned.cartesian")
    measured_force = None
    if robot.HasField("measuredForce"):
        measured_force = _measured_force_from_wire(robot.measuredForce, layout)
    utilization_rate = None
    if robot.HasField("utilizationRate"):
        (utilization_rate,) = _finite((robot.utilizationRate,), "EgmRobot.utilizationRate")
    collision_info = None
    if robot.HasField("CollisionInfo"):
        info = robot.CollisionInfo
        collision_info = CollisionInfo(
            info.collsionTriggered if info.HasField("collsionTriggered") else None,
            _finite(info.collDetQuota, "EgmRobot.CollisionInfo.collDetQuota"),
        )
    return EgmRobotMessage(
        seqno=header.seqno,
        tm_ms=header.tm,
        flange_pose=_pose_from_wire(feedback.cartesian, "EgmRobot.feedBack.cartesian"),
        joints_deg=_finite(feedback.joints.joints, "EgmRobot.feedBack.joints"),
        message_type=MessageType(header.mtype),
        feedback_time_us=_clock_from_wire(feedback.time) if feedback.HasField("time") else None,
        planned_pose=planned_pose,
        motor_state=MotorState(robot.motorState.state),
        mci_state=MciState(robot.mciState.state),
        rapid_exec_state=RapidExecState(robot.rapidExecState.state),
        mci_convergence_met=robot.mciConvergenceMet,
        measured_force=measured_force,
        planned_joints_deg=_finite(planned.joints.joints, "EgmRobot.planned.joints"),
        external_joints_deg=_finite(
            feedback.externalJoints.joints, "EgmRobot.feedBack.externalJoints"
        ),
        test_signals=_finite(robot.testSignals.signals, "EgmRobot.testSignals"),
        utilization_rate=utilization_rate,
        move_index=robot.moveIndex if robot.HasField("moveIndex") else None,
        collision_info=collision_info,
        rapid_from_robot=_rapid_from_wire(
            robot.RAPIDfromRobot, robot.HasField("RAPIDfromRobot"), "EgmRobot.RAPIDfromRobot"
        ),
    )


def encode_robot(message: EgmRobotMessage, layout: MeasuredForceLayout) -> bytes:
    """Encode an ``EgmRobot`` datagram, as the controller (here: its emulator) sends it.

    States that are ``UNDEFINED`` and values that are ``None`` or empty are left out, so
    ``decode_robot(encode_robot(m, layout), layout) == m`` up to the mm <-> m rounding.

    Parameters
    ----------
    message : EgmRobotMessage
    layout : MeasuredForceLayout
        The layout to write ``measuredForce`` in.

    Returns
    -------
    bytes

    Raises
    ------
    EgmCodecError
        If ``message.measured_force.fc_active`` is set but ``layout`` is ``LEGACY``.
    """
    robot = egm_pb2.EgmRobot()
    _header_to_wire(robot.header, message.seqno, message.tm_ms, message.message_type)
    _pose_to_wire(robot.feedBack.cartesian, message.flange_pose)
    if message.joints_deg:
        robot.feedBack.joints.joints.extend(message.joints_deg)
    if message.feedback_time_us is not None:
        # t_us = 10^6 sec + usec
        seconds, microseconds = divmod(message.feedback_time_us, _US_PER_S)
        robot.feedBack.time.sec = seconds
        robot.feedBack.time.usec = microseconds
    if message.planned_pose is not None:
        _pose_to_wire(robot.planned.cartesian, message.planned_pose)
    if message.motor_state is not MotorState.UNDEFINED:
        robot.motorState.state = int(message.motor_state)
    if message.mci_state is not MciState.UNDEFINED:
        robot.mciState.state = int(message.mci_state)
    if message.rapid_exec_state is not RapidExecState.UNDEFINED:
        robot.rapidExecState.state = int(message.rapid_exec_state)
    robot.mciConvergenceMet = message.mci_convergence_met
    if message.measured_force is not None:
        robot.measuredForce = _measured_force_to_wire(message.measured_force, layout)
    # extend() marks a message present even with nothing to add: only non-empty lists.
    if message.planned_joints_deg:
        robot.planned.joints.joints.extend(message.planned_joints_deg)
    if message.external_joints_deg:
        robot.feedBack.externalJoints.joints.extend(message.external_joints_deg)
    if message.test_signals:
        robot.testSignals.signals.extend(message.test_signals)
    if message.utilization_rate is not None:
        robot.utilizationRate = message.utilization_rate
    if message.move_index is not None:
        robot.moveIndex = message.move_index
    if message.collision_info is not None:
        info = message.collision_info
        robot.CollisionInfo.CopyFrom(egm_pb2.EgmCollisionInfo(collDetQuota=info.quota))
        if info.triggered is not None:
            robot.CollisionInfo.collsionTriggered = info.triggered
    if message.rapid_from_robot is not None:
        _rapid_to_wire(robot.RAPIDfromRobot, message.rapid_from_robot)
    return robot.SerializeToString()


def encode_pose_command(command: EgmPoseCommand) -> bytes:
    """Encode an ``EgmSensor`` datagram that commands ``planned.cartesian``.

    The header's message type is ``CORRECTION`` (position guidance).

    Parameters
    ----------
    command : EgmPoseCommand

    Returns
    -------
    bytes
    """
    sensor = egm_pb2.EgmSensor()
    _header_to_wire(sensor.header, command.seqno, command.tm_ms, MessageType.CORRECTION)
    _pose_to_wire(sensor.planned.cartesian, command.pose)
    return sensor.SerializeToString()


def sensor_message_type(data: bytes) -> MessageType:
    """``header.mtype`` of a datagram from the PC, read without deciding its message.

    ``EgmSensor`` and ``EgmSensorPathCorr`` share field 1 (the header), so this reads either;
    what the rest is depends on this type and on the motion the controller runs.

    Raises
    ------
    EgmCodecError
        If ``data`` is not protobuf or the header is malformed.
    """
    probe = egm_pb2.EgmSensorPathCorr()
    try:
        probe.ParseFromString(data)
    except DecodeError as err:
        raise EgmCodecError(f"EgmSensor: not a valid protobuf message ({err})") from err
    mtype = probe.header.mtype
    return MessageType(mtype)


def decode_sensor(data: bytes) -> EgmSensorCommand:
    """Decode an ``EgmSensor`` datagram (position guidance) as any sender writes it.

    Parameters
    ----------
    data : bytes
        One UDP payload from the PC.

    Returns
    -------
    EgmSensorCommand

    Raises
    ------
    EgmCodecError
        If ``data`` is not an ``EgmSensor``, a required field of a sub-message is missing,
        ``planned.cartesian`` has a position but no orientation (or the reverse), or a
        value is not finite.
    """
    sensor = egm_pb2.EgmSensor()
    _parse(sensor, data, "EgmSensor")
    header, planned, speed = sensor.header, sensor.planned, sensor.speedRef
    name = "EgmSensor.planned.cartesian"
    position = quaternion = euler = None
    if planned.HasField("cartesian"):
        pose = planned.cartesian
        if pose.HasField("pos"):
            pos = pose.pos
            # p_m = p_mm / 1000
            position = _triple(_finite((pos.x, pos.y, pos.z), f"{name}.pos"), _MM_PER_M)
        if pose.HasField("orient"):
            q = pose.orient
            w, qx, qy, qz = _finite((q.u0, q.u1, q.u2, q.u3), f"{name}.orient")
            quaternion = (w, qx, qy, qz)
        if pose.HasField("euler"):
            e = pose.euler
            euler = _triple(_finite((e.x, e.y, e.z), f"{name}.euler"), 1.0)
        if position is None:
            raise EgmCodecError(f"{name} has an orientation but no pos")
        if quaternion is None and euler is None:
            raise EgmCodecError(f"{name} has a pos but no orientation (orient or euler)")
    mtype = header.mtype
    return EgmSensorCommand(
        seqno=header.seqno if header.HasField("seqno") else None,
        tm_ms=header.tm if header.HasField("tm") else None,
        message_type=MessageType(mtype),
        position_m=position,
        quaternion_wxyz=quaternion,
        euler_deg=euler,
        joints_deg=_finite(planned.joints.joints, "EgmSensor.planned.joints"),
        external_joints_deg=_finite(
            planned.externalJoints.joints, "EgmSensor.planned.externalJoints"
        ),
        speed_joints_deg_s=_finite(speed.joints.joints, "EgmSensor.speedRef.joints"),
        speed_cartesian=_finite(speed.cartesians.value, "EgmSensor.speedRef.cartesians"),
        speed_external=_finite(speed.externalJoints.joints, "EgmSensor.speedRef.externalJoints"),
        rapid_to_robot=_rapid_from_wire(
            sensor.RAPIDtoRobot, sensor.HasField("RAPIDtoRobot"), "EgmSensor.RAPIDtoRobot"
        ),
    )


def encode_sensor(command: EgmSensorCommand) -> bytes:
    """Encode an ``EgmSensor`` datagram; fields that are None or empty are left out.

    Parameters
    ----------
    command : EgmSensorCommand

    Returns
    -------
    bytes
    """
    sensor = egm_pb2.EgmSensor()
    header = sensor.header
    if command.seqno is not None:
        header.seqno = command.seqno
    if command.tm_ms is not None:
        header.tm = command.tm_ms
    if command.message_type is not MessageType.UNDEFINED:
        header.mtype = int(command.message_type)
    planned, speed = sensor.planned, sensor.speedRef
    if command.position_m is not None:
        # p_mm = 1000 p_m
        x, y, z = _finite(tuple(p * _MM_PER_M for p in command.position_m), "position in mm")
        planned.cartesian.pos.x, planned.cartesian.pos.y, planned.cartesian.pos.z = x, y, z
    if command.quaternion_wxyz is not None:
        q = planned.cartesian.orient
        q.u0, q.u1, q.u2, q.u3 = command.quaternion_wxyz
    if command.euler_deg is not None:
        e = planned.cartesian.euler
        e.x, e.y, e.z = command.euler_deg
    # extend() marks a message present even with nothing to add: only non-empty lists.
    for values, target in (
        (command.joints_deg, planned.joints.joints),
        (command.external_joints_deg, planned.externalJoints.joints),
        (command.speed_joints_deg_s, speed.joints.joints),
        (command.speed_cartesian, speed.cartesians.value),
        (command.speed_external, speed.externalJoints.joints),
    ):
        if values:
            target.extend(values)
    if command.rapid_to_robot is not None:
        _rapid_to_wire(sensor.RAPIDtoRobot, command.rapid_to_robot)
    return sensor.SerializeToString()


def decode_path_correction(data: bytes) -> EgmPathCorrection:
    """Decode an ``EgmSensorPathCorr`` datagram.

    Raises
    ------
    EgmCodecError
        If ``data`` is not an ``EgmSensorPathCorr``, lacks ``pathCorr`` (or its ``pos`` or
        ``age``), or carries a non-finite value.
    """
    message = egm_pb2.EgmSensorPathCorr()
    _parse(message, data, "EgmSensorPathCorr")
    if not message.HasField("pathCorr"):
        raise EgmCodecError("EgmSensorPathCorr lacks pathCorr")
    header, correction = message.header, message.pathCorr
    pos = correction.pos
    mtype = header.mtype
    return EgmPathCorrection(
        # p_m = p_mm / 1000
        offset_m=_triple(
            _finite((pos.x, pos.y, pos.z), "EgmSensorPathCorr.pathCorr.pos"), _MM_PER_M
        ),
        age_ms=correction.age,
        seqno=header.seqno if header.HasField("seqno") else None,
        tm_ms=header.tm if header.HasField("tm") else None,
        message_type=MessageType(mtype),
    )


def encode_path_correction(correction: EgmPathCorrection) -> bytes:
    """Encode an ``EgmSensorPathCorr`` datagram (header fields that are None left out)."""
    message = egm_pb2.EgmSensorPathCorr()
    header = message.header
    if correction.seqno is not None:
        header.seqno = correction.seqno
    if correction.tm_ms is not None:
        header.tm = correction.tm_ms
    header.mtype = int(correction.message_type)
    # p_mm = 1000 p_m
    x, y, z = _finite(tuple(p * _MM_PER_M for p in correction.offset_m), "offset in mm")
    message.pathCorr.pos.x, message.pathCorr.pos.y, message.pathCorr.pos.z = x, y, z
    message.pathCorr.age = correction.age_ms
    return message.SerializeToString()


_ProtobufMessage = (
    egm_pb2.EgmRobot
    | egm_pb2.EgmSensor
    | egm_pb2.EgmSensorPathCorr
    | egm_pb2.EgmMeasuredForceLegacy
    | egm_pb2.EgmMeasuredForceFcActive
)


def _parse(message: _ProtobufMessage, data: bytes, name: str) -> None:
    try:
        message.ParseFromString(data)
    except DecodeError as err:
        raise EgmCodecError(f"{name}: not a valid protobuf message ({err})") from err
    # ParseFromString leaves proto2 `required` fields unchecked.
    missing = message.FindInitializationErrors()
    if missing:
        raise EgmCodecError(f"{name} lacks required fields: {', '.join(missing)}")


def _pose_from_wire(pose: egm_pb2.EgmPose, name: str) -> CartesianPose:
    if not pose.HasField("pos"):
        raise EgmCodecError(f"{name}.pos is missing")
    if not pose.HasField("orient"):
        raise EgmCodecError(f"{name}.orient is missing (Euler-only poses are not supported)")
    pos, q = pose.pos, pose.orient
    try:
        # p_m = p_mm / 1000;  (w, x, y, z) = (u0, u1, u2, u3)
        return CartesianPose(
            position_m=(pos.x / _MM_PER_M, pos.y / _MM_PER_M, pos.z / _MM_PER_M),
            quaternion_wxyz=(q.u0, q.u1, q.u2, q.u3),
        )
    except EgmCodecError as err:
        raise EgmCodecError(f"{name}: {err}") from err


def _pose_to_wire(pose: egm_pb2.EgmPose, value: CartesianPose) -> None:
    # p_mm = 1000 p_m
    x, y, z = _finite(tuple(p * _MM_PER_M for p in value.position_m), "position in mm")
    pose.pos.x, pose.pos.y, pose.pos.z = x, y, z
    w, qx, qy, qz = value.quaternion_wxyz
    pose.orient.u0, pose.orient.u1, pose.orient.u2, pose.orient.u3 = w, qx, qy, qz


def _header_to_wire(
    header: egm_pb2.EgmHeader, seqno: int, tm_ms: int, message_type: MessageType
) -> None:
    header.seqno = seqno
    header.tm = tm_ms
    header.mtype = int(message_type)


def _clock_from_wire(clock: egm_pb2.EgmClock) -> int:
    if clock.usec >= _US_PER_S:
        raise EgmCodecError(f"EgmRobot.feedBack.time.usec = {clock.usec} is not below 10^6")
    # t_us = 10^6 sec + usec
    return clock.sec * _US_PER_S + clock.usec


def _measured_force_from_wire(data: bytes, layout: MeasuredForceLayout) -> MeasuredForce:
    name = f"EgmRobot.measuredForce ({layout.value} layout)"
    fc_active: bool | None = None
    if layout is MeasuredForceLayout.LEGACY:
        legacy = egm_pb2.EgmMeasuredForceLegacy()
        _parse(legacy, data, name)
        values = _finite(legacy.force, name)
    else:
        newer = egm_pb2.EgmMeasuredForceFcActive()
        _parse(newer, data, name)
        values = _finite(newer.force, name)
        if newer.HasField("fcActive"):
            fc_active = newer.fcActive
    # The layouts share no (field number, wire type) pair: bytes written in the other layout
    # parse into unknown fields only and leave the message empty.
    if data and not values and fc_active is None:
        raise EgmCodecError(
            f"{name}: {len(data)} bytes hold no field of this layout; "
            "check the configured RobotWare measured-force layout"
        )
    if values and len(values) != MEASURED_FORCE_LENGTH:
        raise EgmCodecError(f"{name}: expected {MEASURED_FORCE_LENGTH} values, got {len(values)}")
    return MeasuredForce(fc_active=fc_active, values=values)


def _measured_force_to_wire(value: MeasuredForce, layout: MeasuredForceLayout) -> bytes:
    if layout is MeasuredForceLayout.LEGACY:
        if value.fc_active is not None:
            raise EgmCodecError("the legacy measured-force layout has no fcActive field")
        return egm_pb2.EgmMeasuredForceLegacy(force=value.values).SerializeToString()
    newer = egm_pb2.EgmMeasuredForceFcActive(force=value.values)
    if value.fc_active is not None:
        newer.fcActive = value.fc_active
    return newer.SerializeToString()


def _triple(values: tuple[float, ...], divisor: float) -> tuple[float, float, float]:
    x, y, z = values
    return (x / divisor, y / divisor, z / divisor)


def _rapid_from_wire(data: egm_pb2.EgmRAPIDdata, present: bool, name: str) -> RapidData | None:
    if not present:
        return None
    digital = data.digVal if data.HasField("digVal") else None
    return RapidData(digital, _finite(data.dnum, f"{name}.dnum"))


def _rapid_to_wire(target: egm_pb2.EgmRAPIDdata, value: RapidData) -> None:
    target.CopyFrom(egm_pb2.EgmRAPIDdata(dnum=value.numbers))
    if value.digital is not None:
        target.digVal = value.digital


def _finite(values: Iterable[float], name: str) -> tuple[float, ...]:
    result = tuple(values)
    if not all(math.isfinite(v) for v in result):
        raise EgmCodecError(f"{name} must be finite, got {result}")
    return result


def _check_length(values: tuple[float, ...], length: int, name: str) -> None:
    if len(values) != length:
        raise EgmCodecError(f"{name} must have {length} values, got {len(values)}")


def _check_uint32(value: int, name: str) -> None:
    if not 0 <= value <= UINT32_MAX:
        raise EgmCodecError(f"{name} must be a uint32 (0 .. 2^32 - 1), got {value}")
