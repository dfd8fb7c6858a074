"""ABB EGM, PC side: a UDP server that receives ``EgmRobot`` and may answer with ``EgmSensor``.

The controller sends one ``EgmRobot`` per EGM cycle (4 ms at 250 Hz) to the PC's UDP port,
which this driver binds. Each datagram becomes a :class:`~ftbridge.drivers.base.Stamped`
:class:`EgmSample`: the decoded message (:mod:`ftbridge.drivers.egm_codec`), the flange pose
``A_B_F`` as a ``(4, 4)`` transform and the EGM session it belongs to.

- Security: only datagrams from the configured controller (``controller_host`` and, when
  set, ``controller_port``) are read; every other datagram is dropped unread and counted in
  :attr:`EgmDriverStats.rejected`. Replies only ever go to the accepted controller.
- ``header.seqno`` is the device sequence: the base counts gaps, duplicates and reordering,
  with the 32-bit wrap. ``header.tm`` (ms, uint32, wraps) is the device time:
  ``device_time_ns = 10^6 * tm_unwrapped``, where ``tm_unwrapped`` adds each step
  ``((tm_k - tm_k-1 + 2^31) mod 2^32) - 2^31`` and restarts from the raw ``tm`` at every new
  EGM session.
- EGM stop and restart: the controller numbers each EGM session from ``seqno = 0`` (ABB's
  own abb_libegm takes ``seqno == 0`` as a session's first message). A datagram starts a new
  session when its seqno steps *backward* and is 0 or lies beyond the reorder window
  (:func:`starts_new_session`). The sequence accounting then rebases (one ``resyncs``, no
  gaps, nothing dropped), the device time restarts from that datagram's ``tm`` and
  :attr:`EgmSample.session` increments, so the clock model downstream can refit. Reordering
  across a restart (a datagram of the old session arriving after the new one began) is not
  resolved: a restart implies a pause of at least one EGM cycle, far longer than any reorder.
- The receive thread drains the socket into the bounded queue (every sample is kept there
  for the recorder; :meth:`~ftbridge.drivers.base.DriverBase.drain` gives them all, newest
  last). After ``silence_timeout_s`` without a sample the socket is re-bound on the same
  port; a UDP server cannot restart the stream itself (EGM is started from RAPID).

Position guidance (``EgmSensor``)
---------------------------------
:meth:`EgmDriver.send_pose_command` sends one planned-pose command to the address the last
accepted ``EgmRobot`` came from. :meth:`EgmDriver.set_guidance_target` makes the driver
answer *every* accepted datagram with the current target, right after it is received (before
it is decoded), as a position-guidance loop must: with ``EGMRunPose`` running, the
controller expects a reply each cycle. What the controller does without one, from ABB's EGM
application manual (3HAC073318-001) as used by public RAPID programs: when nothing arrives
for the ``\\CommTimeout`` of ``EGMSetupUC`` (seconds; the default of 1 s is *unverified*),
the ``EGMRun...`` instruction stops the motion and raises ``ERR_UDPUC_COMM`` in RAPID; that
the last reference is held in the cycles before is *unverified*. Feedback-only streaming
(``EGMStreamStart``) needs no reply. The commands carry their own ``seqno`` (per driver,
from 0, wrapping) and ``tm`` (ms since the driver was created). Targets are poses of the
EGM tool frame in the EGM correction frame set up in ``EGMActPose`` (the robot base ``B``
when it is ``EGM_FRAME_BASE``), as the feedback is.
"""

from __future__ import annotations

import contextlib
import ipaddress
import math
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.drivers.base import (
    Decoded,
    DriverBase,
    DriverError,
    DriverOptions,
    SequenceTracker,
)
from ftbridge.drivers.egm_codec import (
    UINT32_MAX,
    CartesianPose,
    EgmCodecError,
    EgmPoseCommand,
    EgmRobotMessage,
    MeasuredForceLayout,
    decode_robot,
    encode_pose_command,
)
from ftbridge.drivers.udp_socket import (
    DEFAULT_RECEIVE_BUFFER_BYTES,
    KernelDrops,
    check_receive_buffer,
    configure_receive,
    receive_into,
)
from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import (
    check_transform,
    pose_from_xyz_quat,
    pose_from_xyz_quat_floats,
    pose_to_xyz_quat,
)

FloatArray = NDArray[np.float64]
Address = tuple[str, int]
IpAddress = ipaddress.IPv4Address | ipaddress.IPv6Address

#: The UDP port controllers are usually configured to send EGM to (6511 is the other).
DEFAULT_PORT = 6510
#: ``header.seqno`` and ``header.tm`` are uint32.
SEQNO_MODULUS = UINT32_MAX + 1
#: A backward seqno step this large (in messages) is a restart, not a reordered datagram.
REORDER_WINDOW = SequenceTracker.WINDOW
#: Receive buffer: larger than any UDP payload.
_DATAGRAM_BUFFER_BYTES = 65536
_NS_PER_MS = 1_000_000

MeasuredForceLayoutName = Literal["legacy", "fc_active"]


def _check_port(name: str, value: object, lowest: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or not lowest <= value < 65536:
        raise ConfigError(f"egm.{name} must be a port number in {lowest}..65535, got {value!r}")


@dataclass(frozen=True, slots=True)
class EgmConfig:
    """Where the driver listens and whom it listens to (validated on construction).

    Parameters
    ----------
    host : str
        Address to bind (the PC's address on the robot network).
    port : int
        UDP port to bind, as configured in the controller; 0 lets the OS choose (tests).
    controller_host : str
        The only host whose datagrams are read (a name is resolved when the driver opens).
    controller_port : int or None
        When set, datagrams must also come from this source port.
    measured_force_layout : {"legacy", "fc_active"}
        Layout of ``EgmRobot.measuredForce`` in the controller's RobotWare
        (:class:`~ftbridge.drivers.egm_codec.MeasuredForceLayout`).
    receive_buffer_bytes : int
        ``SO_RCVBUF`` requested (default
        :data:`~ftbridge.drivers.udp_socket.DEFAULT_RECEIVE_BUFFER_BYTES`): how long the
        receive thread may be starved before the kernel drops datagrams, which
        ``health().kernel_dropped`` counts.
    options : DriverOptions
        Queue, silence and backoff settings of the receive thread.
    """

    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    controller_host: str = "127.0.0.1"
    controller_port: int | None = None
    measured_force_layout: MeasuredForceLayoutName = "fc_active"
    receive_buffer_bytes: int = DEFAULT_RECEIVE_BUFFER_BYTES
    options: DriverOptions = field(default_factory=DriverOptions)

    def __post_init__(self) -> None:
        for name in ("host", "controller_host"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise ConfigError(f"egm.{name} must be a non-empty address, got {value!r}")
        _check_port("port", self.port, 0)
        if self.controller_port is not None:
            _check_port("controller_port", self.controller_port, 1)
        layouts = [layout.value for layout in MeasuredForceLayout]
        if self.measured_force_layout not in layouts:
            raise ConfigError(
                f"egm.measured_force_layout must be one of {layouts}, "
                f"got {self.measured_force_layout!r}"
            )
        check_receive_buffer("egm.receive_buffer_bytes", self.receive_buffer_bytes)
        if not isinstance(self.options, DriverOptions):
            raise ConfigError(f"egm.options must be DriverOptions, got {self.options!r}")


@dataclass(frozen=True, slots=True, eq=False)
class EgmSample:
    """One ``EgmRobot`` datagram as the pipeline sees it.

    Attributes
    ----------
    message : EgmRobotMessage
        The decoded datagram (seqno, tm, joints, states, planned pose, measured force and
        the newer RobotWare fields, each None or empty when the controller leaves it out).
    A_B_F : ndarray, shape (4, 4)
        ``message.flange_pose`` as a transform: the EGM tool frame (the flange ``F`` for
        ``tool0``) in the EGM correction frame (the base ``B`` for ``EGM_FRAME_BASE``), m.
    session : int
        EGM sessions seen by this driver before this one: 0 for the first, +1 per restart.
    """

    message: EgmRobotMessage
    A_B_F: FloatArray
    session: int


@dataclass(frozen=True, slots=True)
class EgmDriverStats:
    """EGM-specific counters (the stream's are in ``health()``).

    Attributes
    ----------
    rejected : int
        Datagrams from senders other than the configured controller, dropped unread.
    last_rejected_sender : (str, int) or None
        Where the latest of them came from.
    commands_sent : int
        ``EgmSensor`` datagrams sent (single commands and guidance replies).
    command_errors : int
        Guidance replies that could not be sent (the socket refused them).
    sessions : int
        EGM sessions seen (0 before the first datagram).
    """

    rejected: int
    last_rejected_sender: Address | None
    commands_sent: int
    command_errors: int
    sessions: int


def starts_new_session(previous: int | None, seqno: int) -> bool:
    """Whether ``seqno`` after ``previous`` is the first message of a new EGM session.

    With ``b = (previous - seqno) mod 2^32`` the backward distance, a restart is a backward
    step (``0 < b < 2^31``) to ``seqno == 0`` (EGM numbers each session from 0, so a short
    session restarting shows as a small step back to 0) or by at least
    :data:`REORDER_WINDOW` messages (too far back to be a reordered datagram). Forward
    steps, the wrap ``2^32 - 1 -> 0`` among them, never start a session.

    Parameters
    ----------
    previous : int or None
        The seqno of the previous message (None before the first one).
    seqno : int
        The new message's seqno.
    """
    if previous is None:
        return False
    backward = (previous - seqno) % SEQNO_MODULUS
    if not 0 < backward < SEQNO_MODULUS // 2:
        return False
    return seqno == 0 or backward >= REORDER_WINDOW


def signed_step(previous: int, current: int, modulus: int = SEQNO_MODULUS) -> int:
    """The step from ``previous`` to ``current`` of a counter that wraps at ``modulus``,
    in ``[-modulus/2, modulus/2)``: ``((current - previous + M/2) mod M) - M/2``."""
    half = modulus // 2
    return (current - previous + half) % modulus - half


class EgmSequenceTracker(SequenceTracker):
    """The base's sequence accounting, plus EGM's restart rule (:func:`starts_new_session`):
    a restart rebases the reference and counts one ``resyncs``, where the base alone would
    drop the new session's first messages as duplicates or late ones."""

    def __init__(self) -> None:
        super().__init__(SEQNO_MODULUS)
        self._previous_accepted: int | None = None

    def accept(self, sequence: int) -> int | None:
        """Classify ``sequence`` (see :meth:`SequenceTracker.accept`)."""
        if starts_new_session(self._previous_accepted, sequence):
            self.resyncs += 1
            self.restart()
        unwrapped = super().accept(sequence)
        if unwrapped is not None:
            self._previous_accepted = sequence
        return unwrapped


def _normalise_ip(text: str) -> IpAddress:
    # "fe80::1%eth0" -> fe80::1; "::ffff:10.0.0.1" (a dual-stack socket) -> 10.0.0.1
    address = ipaddress.ip_address(text.split("%", 1)[0])
    if isinstance(address, ipaddress.IPv6Address) and address.ipv4_mapped is not None:
        return address.ipv4_mapped
    return address


def _pose_to_wire(A_B_F_target: ArrayLike) -> CartesianPose:
    A = check_transform(A_B_F_target, "A_B_F_target")
    if A.shape != (4, 4):
        raise ValueError(f"A_B_F_target must be one (4, 4) transform, got shape {A.shape}")
    position, quaternion = pose_to_xyz_quat(A)
    x, y, z = (float(v) for v in position)
    w, qx, qy, qz = (float(v) for v in quaternion)
    return CartesianPose((x, y, z), (w, qx, qy, qz))


class EgmDriver(DriverBase[bytes, EgmSample]):
    """EGM UDP server: see the module docstring.

    Parameters
    ----------
    config : EgmConfig
        Nothing is bound before :meth:`start`.

    Examples
    --------
    >>> config = EgmConfig(host="192.168.125.10", controller_host="192.168.125.1")
    >>> with EgmDriver(config) as robot:  # doctest: +SKIP
    ...     sample = robot.recv(timeout_s=1.0)
    """

    malformed_input_errors = (EgmCodecError,)
    pollable = True

    def __init__(self, config: EgmConfig) -> None:
        super().__init__(
            f"egm@{config.host}:{config.port}",
            options=config.options,
            sequence_modulus=SEQNO_MODULUS,
        )
        # The base builds a plain SequenceTracker; EGM's one adds the restart rule.
        self._tracker = EgmSequenceTracker()
        self._config = config
        self._layout = MeasuredForceLayout(config.measured_force_layout)
        # Guards the socket, the controller's address, the target and every counter that
        # egm_stats() reads.
        self._transport_lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._poller: select.poll | None = None
        self._bound: Address | None = None
        self._allowed_hosts: frozenset[IpAddress] = frozenset()
        self._buffer = bytearray(_DATAGRAM_BUFFER_BYTES)
        self._view = memoryview(self._buffer)
        self._kernel_drops = KernelDrops()
        self._arrival: int | None = None  # the kernel's stamp of the datagram last read
        self._epoch_ns = time.monotonic_ns()
        # Session and device-time state of _decode (receive thread only).
        self._last_seqno: int | None = None
        self._last_tm_ms = 0
        self._tm_unwrapped_ms = 0
        # Under _transport_lock.
        self._sessions = 0
        self._rejected = 0
        self._last_rejected: Address | None = None
        self._controller: Address | None = None
        self._target: CartesianPose | None = None
        self._command_seqno = 0
        self._commands_sent = 0
        self._command_errors = 0

    # --- state -----------------------------------------------------------------------

    @property
    def config(self) -> EgmConfig:
        return self._config

    @property
    def address(self) -> Address:
        """The (host, port) the driver is bound to (after :meth:`start`)."""
        if self._bound is None:
            raise DriverError(f"{self._name}: the socket is bound by start()")
        return self._bound

    @property
    def controller_address(self) -> Address | None:
        """Where the last accepted ``EgmRobot`` came from (None before the first)."""
        with self._transport_lock:
            return self._controller

    def egm_stats(self) -> EgmDriverStats:
        """The EGM-specific counters."""
        with self._transport_lock:
            return EgmDriverStats(
                rejected=self._rejected,
                last_rejected_sender=self._last_rejected,
                commands_sent=self._commands_sent,
                command_errors=self._command_errors,
                sessions=self._sessions,
            )

    # --- position guidance -----------------------------------------------------------

    def send_pose_command(self, A_B_F_target: ArrayLike) -> None:
        """Send one ``EgmSensor`` planned-pose command to the controller.

        Parameters
        ----------
        A_B_F_target : array_like, shape (4, 4)
            Target pose of the EGM tool frame in the EGM correction frame, m.

        Raises
        ------
        ValueError
            If ``A_B_F_target`` is not a rigid transform.
        DriverError
            If no ``EgmRobot`` has been accepted yet (the controller's address is learnt
            from it), the driver is not open, or the send fails.
        """
        pose = _pose_to_wire(A_B_F_target)
        with self._transport_lock:
            if self._controller is None:
                raise DriverError(
                    f"{self._name}: no EgmRobot received yet, so the controller's address "
                    "is unknown; wait for the first sample"
                )
            self._send_locked(pose, self._controller)

    def set_guidance_target(self, A_B_F_target: ArrayLike | None) -> None:
        """Answer every accepted ``EgmRobot`` with this target from now on (None: stop).

        Parameters
        ----------
        A_B_F_target : array_like, shape (4, 4), or None
            Target pose of the EGM tool frame in the EGM correction frame, m.

        Raises
        ------
        ValueError
            If ``A_B_F_target`` is not a rigid transform.
        """
        pose = None if A_B_F_target is None else _pose_to_wire(A_B_F_target)
        with self._transport_lock:
            self._target = pose

    @property
    def guidance_target(self) -> FloatArray | None:
        """The pose every datagram is answered with, shape (4, 4), or None."""
        with self._transport_lock:
            pose = self._target
        if pose is None:
            return None
        return pose_from_xyz_quat(pose.position_m, pose.quaternion_wxyz)

    def _send_locked(self, pose: CartesianPose, address: Address) -> None:
        """Send one command; the caller holds ``_transport_lock``."""
        sock = self._sock
        if sock is None:
            raise DriverError(f"{self._name} is not open (not started, closed or reconnecting)")
        tm_ms = (time.monotonic_ns() - self._epoch_ns) // _NS_PER_MS % SEQNO_MODULUS
        datagram = encode_pose_command(EgmPoseCommand(self._command_seqno, tm_ms, pose))
        try:
            sock.sendto(datagram, address)
        except OSError as err:
            raise DriverError(
                f"{self._name}: sending EgmSensor to {address} failed: {err}"
            ) from err
        self._command_seqno = (self._command_seqno + 1) % SEQNO_MODULUS
        self._commands_sent += 1

    def _answer(self, controller: Address) -> None:
        """Reply to the controller's datagram with the guidance target, if one is set."""
        with self._transport_lock:
            self._controller = controller
            if self._target is None:
                return
            try:
                self._send_locked(self._target, controller)
            except DriverError:
                self._command_errors += 1  # the next cycle's reply tries again

    # --- DriverBase hooks ------------------------------------------------------------

    def _transport_fileno(self) -> int | None:
        sock = self._sock
        return None if sock is None else sock.fileno()

    def _open_transport(self) -> None:
        c = self._config
        # Re-bind the port of the first open (it matters when the OS chose it).
        port = c.port if self._bound is None else self._bound[1]
        try:
            allowed = frozenset(
                _normalise_ip(str(info[4][0]))
                for info in socket.getaddrinfo(c.controller_host, None, type=socket.SOCK_DGRAM)
            )
            family, _, _, _, address = socket.getaddrinfo(c.host, port, type=socket.SOCK_DGRAM)[0]
        except OSError as err:
            raise DriverError(
                f"{self._name}: cannot resolve egm.host {c.host!r} or egm.controller_host "
                f"{c.controller_host!r}: {err}"
            ) from err
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            configure_receive(sock, c.receive_buffer_bytes)
            sock.setblocking(False)
            sock.bind(address)
            poller = select.poll()
            poller.register(sock, select.POLLIN)
            host, bound_port = sock.getsockname()[:2]
        except OSError as err:
            sock.close()
            raise DriverError(f"{self._name}: cannot bind UDP {c.host}:{port}: {err}") from err
        self._kernel_drops.new_socket()
        with self._transport_lock:
            self._sock = sock
            self._poller = poller
            self._allowed_hosts = allowed
            self._bound = (str(host), int(bound_port))

    def _kernel_dropped(self) -> int:
        return self._kernel_drops.total

    def _allowed(self, sender: Address) -> bool:
        port = self._config.controller_port
        if port is not None and sender[1] != port:
            return False
        return _normalise_ip(sender[0]) in self._allowed_hosts

    def _last_arrival_ns(self) -> int | None:
        return self._arrival

    def _read_raw(self, timeout_s: float) -> bytes | None:
        sock, poller = self._sock, self._poller
        if sock is None or poller is None:
            raise DriverError(f"{self._name} has no open socket")
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                size, raw_sender, self._arrival = receive_into(
                    sock, self._buffer, self._kernel_drops
                )
            except BlockingIOError:
                remaining_s = deadline - time.monotonic()
                if remaining_s <= 0 or not poller.poll(math.ceil(remaining_s * 1000)):
                    return None
                continue
            sender = (str(raw_sender[0]), int(raw_sender[1]))
            if self._allowed(sender):
                self._answer(sender)
                return bytes(self._view[:size])
            with self._transport_lock:
                self._rejected += 1
                self._last_rejected = sender
            if time.monotonic() >= deadline:
                return None

    def _decode(self, raw: bytes) -> list[Decoded[EgmSample]]:
        message = decode_robot(raw, self._layout)
        pose = message.flange_pose
        try:
            A_B_F = pose_from_xyz_quat_floats(pose.position_m, pose.quaternion_wxyz)
        except ValueError as err:
            raise EgmCodecError(f"EgmRobot.feedBack.cartesian.orient: {err}") from err
        seqno, tm_ms = message.seqno, message.tm_ms
        if self._last_seqno is None or starts_new_session(self._last_seqno, seqno):
            with self._transport_lock:
                self._sessions += 1
            self._tm_unwrapped_ms = tm_ms
        else:
            # tm_unwrapped += ((tm - tm_previous + 2^31) mod 2^32) - 2^31
            self._tm_unwrapped_ms += signed_step(self._last_tm_ms, tm_ms)
        self._last_seqno, self._last_tm_ms = seqno, tm_ms
        sample = EgmSample(message, A_B_F, self._sessions - 1)
        return [Decoded(seqno, sample, self._tm_unwrapped_ms * _NS_PER_MS)]

    def _close_transport(self) -> None:
        with self._transport_lock:
            sock, self._sock, self._poller = self._sock, None, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.close()
