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
  :class:`RobotSource` reports at ``t_k``, ``tm = tm_offset + k * sample_rate_ms`` (ms,
  wraps at 2^32), the wall-clock ``feedBack.time``, motors on, RAPID running and the MCI
  state: ``STOPPED`` while only streaming, ``RUNNING`` while guiding, ``ERROR`` after a
  communication timeout. In guidance, ``planned`` is the target being followed.
- A session (``EGMStreamStart`` / ``EGMRunPose`` in RAPID) numbers its messages from 0 (the
  first session from ``initial_seqno``, to exercise the wrap). :meth:`EgmController.stop_session`
  ends it; :meth:`EgmController.start_session` begins a new one, with ``tm`` running on or
  reset to 0.
- Position guidance (``mode="guidance"``): an ``EgmSensor`` planned pose from the PC is
  applied to the source at the next cycle, ``command_pose(A_B_F_target, t_k)``. With no
  command for ``comm_timeout_s`` (counted from the session's start), the controller does
  what ``EGMRunPose`` does on ``ERR_UDPUC_COMM``: the robot holds where it is (the source is
  commanded to its current pose), the MCI state becomes ``ERROR`` and later commands are
  ignored until a new session; feedback keeps streaming. The time the emulator's own thread
  was late (a backlog) does not count: it sent nothing to answer meanwhile. In
  ``mode="stream"`` commands are ignored (counted).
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
from types import TracebackType
from typing import Literal, Protocol, Self

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.egm_codec import (
    UINT32_MAX,
    CartesianPose,
    EgmCodecError,
    EgmRobotMessage,
    MciState,
    MeasuredForce,
    MeasuredForceLayout,
    MotorState,
    RapidExecState,
    decode_pose_command,
    encode_robot,
)
from ftbridge.estimator.frames import pose_from_xyz_quat, pose_to_xyz_quat
from ftbridge.sim_devices.faults import DatagramFaults

FloatArray = NDArray[np.float64]
Address = tuple[str, int]
EmulatorMode = Literal["stream", "guidance"]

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
    mode : {"stream", "guidance"}
        Feedback only, or position guidance that obeys ``EgmSensor``.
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

    def __post_init__(self) -> None:
        if not 0 < self.pc_port < 65536:
            raise ValueError(f"pc_port must be 1..65535, got {self.pc_port!r}")
        if not 0 <= self.port < 65536:
            raise ValueError(f"port must be 0..65535, got {self.port!r}")
        if self.sample_rate_ms < 4 or self.sample_rate_ms % 4:
            raise ValueError(f"sample_rate_ms must be a multiple of 4, got {self.sample_rate_ms}")
        if self.mode not in ("stream", "guidance"):
            raise ValueError(f"mode must be 'stream' or 'guidance', got {self.mode!r}")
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
    malformed_commands: int
    rejected_commands: int
    comm_timeouts: int
    send_errors: int


def _pose_to_wire(A_B_F: FloatArray) -> CartesianPose:
    position, quaternion = pose_to_xyz_quat(A_B_F)
    x, y, z = (float(v) for v in position)
    w, qx, qy, qz = (float(v) for v in quaternion)
    return CartesianPose((x, y, z), (w, qx, qy, qz))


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
        self._pending: FloatArray | None = None  # received, applied at the next cycle
        self._last_command_s = 0.0
        self.sessions = 0
        self.messages_sent = 0
        self.messages_dropped = 0
        self.late_cycles = 0
        self.commands_applied = 0
        self.commands_ignored = 0
        self.malformed_commands = 0
        self.comm_timeouts = 0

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
        self._target = None
        self._pending = None
        self._last_command_s = now_s
        guiding = self._config.mode == "guidance"
        self._mci_state = MciState.RUNNING if guiding else MciState.STOPPED
        self._running = True
        self.sessions += 1

    def stop_session(self) -> None:
        """End the session: nothing more is sent until :meth:`start_session`."""
        self._running = False
        self._mci_state = MciState.STOPPED
        self._target = None
        self._pending = None

    def drop_every(self, n: int | None) -> None:
        """Produce but do not send every ``n``-th message of the session (None: send all)."""
        if n is not None and n < 1:
            raise ValueError(f"n must be >= 1 or None, got {n}")
        self._drop_every = n

    # --- commands ----------------------------------------------------------------------

    def handle_command(self, data: bytes, now_s: float) -> None:
        """Take one ``EgmSensor`` datagram from the PC, received at ``now_s``."""
        try:
            command = decode_pose_command(data)
            pose = command.pose
            target = pose_from_xyz_quat(pose.position_m, pose.quaternion_wxyz)
        except (EgmCodecError, ValueError):
            self.malformed_commands += 1
            return
        if not self._running or self._mci_state is not MciState.RUNNING:
            self.commands_ignored += 1
            return
        self._pending = target
        self._last_command_s = now_s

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
        guiding = self._mci_state is MciState.RUNNING and c.mode == "guidance"
        if guiding and self._pending is not None:
            self._target, self._pending = self._pending, None
            self._source.command_pose(self._target, t_s)
            self.commands_applied += 1
        A_B_F, joints_deg = self._source.robot_measurement(t_s)
        if guiding and t_s - self._last_command_s > c.comm_timeout_s:
            # ERR_UDPUC_COMM: EGMRunPose stops, the robot holds where it is.
            self._source.command_pose(A_B_F, t_s)
            self._mci_state = MciState.ERROR
            self._target = None
            self.comm_timeouts += 1
        measured_force = None
        if c.send_measured_force:
            fc_active = None if c.measured_force_layout is MeasuredForceLayout.LEGACY else False
            measured_force = MeasuredForce(fc_active, (0.0,) * 6)
        message = EgmRobotMessage(
            seqno=self._seqno,
            tm_ms=(self._tm_offset_ms + k * c.sample_rate_ms) % _MODULUS,
            flange_pose=_pose_to_wire(A_B_F),
            joints_deg=() if joints_deg is None else tuple(float(j) for j in joints_deg),
            feedback_time_us=time.time_ns() // 1000,
            planned_pose=None if self._target is None else _pose_to_wire(self._target),
            motor_state=MotorState.ON,
            mci_state=self._mci_state,
            rapid_exec_state=RapidExecState.RUNNING,
            measured_force=measured_force,
        )
        self._next_k += 1
        self._seqno = (self._seqno + 1) % _MODULUS
        self._produced += 1
        if self._drop_every is not None and self._produced % self._drop_every == 0:
            self.messages_dropped += 1
            return None
        return encode_robot(message, c.measured_force_layout)


def _resolve_ip(host: str) -> str:
    info = socket.getaddrinfo(host, None, type=socket.SOCK_DGRAM)[0]
    return str(ipaddress.ip_address(str(info[4][0])))


class EgmEmulator:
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
        self.config = config
        self._source = source
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._controller: EgmController | None = None
        self._udp: socket.socket | None = None
        self._pc: Address | None = None
        self._thread: threading.Thread | None = None
        self._rejected_commands = 0
        self._send_errors = 0
        self._faults: DatagramFaults | None = None
        self._closed = False

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> Self:
        """Bind, start the first session and the server thread."""
        if self._controller is not None or self._closed:
            raise RuntimeError("an emulator starts once")
        c = self.config
        self._pc = (_resolve_ip(c.pc_host), c.pc_port)
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            udp.bind((c.host, c.port))
            udp.setblocking(False)
        except OSError:
            udp.close()
            raise
        self._udp = udp
        now_s = time.monotonic()
        controller = EgmController(c, self._source, now_s)
        controller.start_session(now_s, first_seqno=c.initial_seqno)
        self._controller = controller
        self._thread = threading.Thread(target=self._serve, name="egm-emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._udp is not None:
            self._udp.close()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    # --- state -------------------------------------------------------------------------

    @property
    def controller(self) -> EgmController:
        if self._controller is None:
            raise RuntimeError("the emulator is not started")
        return self._controller

    @property
    def address(self) -> Address:
        """The controller's own (host, port), where commands are read."""
        if self._udp is None:
            raise RuntimeError("the emulator is not started")
        host, port = self._udp.getsockname()[:2]
        return str(host), int(port)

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
                malformed_commands=s.malformed_commands,
                rejected_commands=self._rejected_commands,
                comm_timeouts=s.comm_timeouts,
                send_errors=self._send_errors,
            )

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
            raise RuntimeError("the emulator is not started")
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
