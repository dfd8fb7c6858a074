"""The virtual cell as a whole: one world, every device emulator serving it, started together.

:class:`VirtualCell` is what ``ftbridge sim`` runs (and what the demo and the cross-process
tests start): a :class:`~ftbridge.sim_devices.world.World` built from a scenario, and one
emulator per device, each on its own loopback address:

- Net F/T: RDT over UDP, the HTTP calibration pages and the TCP command port;
- Leica emScon: the tracker's TCP server;
- ABB EGM: the robot controller, sending ``EgmRobot`` to the configured PC address and
  obeying ``EgmSensor`` when the scenario's trajectory is ``commanded``;
- CAN (optional): a python-can ``virtual`` bus carrying the Net F/T CAN device (base ID
  0x1B0) and the CANopen F/T node (node 1), bridged to other processes by a socketcand
  server.

The adapters below translate between the world's clock (seconds since its start) and the
emulators' (host monotonic seconds), and between the world's tracker status and emScon's.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Protocol, Self

import can

from ftbridge.drivers.emscon_codec import RotationStatus
from ftbridge.estimator.frames import invert
from ftbridge.sim_devices.canopen_ft_emulator import CanOpenFtEmulator, CanOpenFtEmulatorConfig
from ftbridge.sim_devices.egm_emulator import EgmEmulator, EgmEmulatorConfig, EmulatorMode
from ftbridge.sim_devices.emscon_emulator import (
    ROTATION_NOT_ENOUGH_LEDS,
    ROTATION_OK,
    EmsconEmulator,
    EmsconEmulatorConfig,
)
from ftbridge.sim_devices.netft_can_emulator import NetFtCanEmulator, NetFtCanEmulatorConfig
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig
from ftbridge.sim_devices.scenario import CommandedTrajectory
from ftbridge.sim_devices.socketcand_server import SocketcandServer
from ftbridge.sim_devices.world import FloatArray, MonotonicWrenchSource, TrackerStatus, World

#: ``\\CommTimeout`` of the virtual controller's position guidance (s): the PC side of a
#: virtual cell shares its machine, which may leave it unscheduled for over the usual 1 s.
GUIDANCE_COMM_TIMEOUT_S = 5.0

Address = tuple[str, int]


class _Closable(Protocol):
    def close(self) -> None: ...


_bus_numbers = itertools.count()


class WorldTracker:
    """The world as the emScon emulator's ``TrackerMeasurementSource``."""

    def __init__(self, world: World) -> None:
        self._world = world
        self._A_S_T = invert(world.truth.A_T_S)

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        """The T-Mac pose at host time ``t_s``; with hidden LEDs the true pose, flagged."""
        return self.tracker_measurements([t_s])[0]

    def tracker_measurements(
        self, t_s: Sequence[float]
    ) -> list[tuple[FloatArray | None, RotationStatus]]:
        """:meth:`tracker_measurement` at several host times: as many of them, from the
        first, as the world can tell in advance (:meth:`World.tracker_measurements`)."""
        t = [self._world.to_world_time(s) for s in t_s]
        answers: list[tuple[FloatArray | None, RotationStatus]] = []
        for t_k, (A_LT_T, status) in zip(t, self._world.tracker_measurements(t), strict=False):
            if status is TrackerStatus.NOT_ENOUGH_LEDS:
                # The tracker still sees the probe's position: report the pose, flagged.
                pose = self._world.true_sensor_pose(t_k) @ self._A_S_T
                answers.append((pose, ROTATION_NOT_ENOUGH_LEDS))
            else:
                answers.append((A_LT_T, ROTATION_OK))
        return answers

    def reflector_position(self, t_s: float) -> FloatArray | None:
        """The loose reflector seated on the housing (:meth:`World.place_reflector`) at host
        time ``t_s``, or None."""
        return self._world.reflector_position(self._world.to_world_time(t_s))


class WorldRobot:
    """The world as the EGM emulator's ``RobotSource``."""

    def __init__(self, world: World) -> None:
        self._world = world

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, FloatArray | None]:
        """The reported flange pose at host time ``t_s``; joints are not modelled."""
        return self._world.robot_measurement(self._world.to_world_time(t_s)), None

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        """Forward an EGM planned pose to the world's commanded trajectory."""
        self._world.command_pose(A_B_F_target, self._world.to_world_time(t_s))


@dataclass(frozen=True)
class CellAddresses:
    """Ports to bind (0: the OS chooses) and where EGM sends; all on ``host``."""

    host: str = "127.0.0.1"
    netft_rdt_port: int = 0
    netft_http_port: int = 0
    netft_tcp_port: int = 0
    netft_rate_hz: int = 1000
    emscon_port: int = 0
    egm_to: Address | None = None
    socketcand_port: int | None = None


class VirtualCell:
    """A world and its emulators; a context manager that starts and stops them in order.

    Parameters
    ----------
    world : World
    addresses : CellAddresses
    """

    def __init__(self, world: World, addresses: CellAddresses | None = None) -> None:
        self.world = world
        self.addresses = addresses or CellAddresses()
        a = self.addresses
        self.netft = NetFtEmulator(
            MonotonicWrenchSource(world),
            NetFtEmulatorConfig(
                host=a.host,
                rdt_port=a.netft_rdt_port,
                http_port=a.netft_http_port,
                tcp_port=a.netft_tcp_port,
                rdt_rate_hz=a.netft_rate_hz,
            ),
        )
        self.emscon = EmsconEmulator(
            WorldTracker(world), EmsconEmulatorConfig(host=a.host, port=a.emscon_port)
        )
        self.egm: EgmEmulator | None = None
        if a.egm_to is not None:
            commanded = isinstance(world.scenario.trajectory, CommandedTrajectory)
            mode: EmulatorMode = "guidance" if commanded else "stream"
            self.egm = EgmEmulator(
                WorldRobot(world),
                EgmEmulatorConfig(
                    pc_host=a.egm_to[0],
                    pc_port=a.egm_to[1],
                    host=a.host,
                    mode=mode,
                    comm_timeout_s=GUIDANCE_COMM_TIMEOUT_S,
                ),
            )
        self._buses: list[can.BusABC] = []
        self.netft_can: NetFtCanEmulator | None = None
        self.canopen: CanOpenFtEmulator | None = None
        self.socketcand: SocketcandServer | None = None
        self._started: list[_Closable] = []

    def start(self) -> Self:
        """Start every emulator; on a failure the ones already started are closed again."""
        # A box streams at once on a start request; without this, the first one waits for
        # the table of every reading before the world's present, longer than a client's
        # silence timeout on a loaded machine.
        self.world.prepare_readings(self.world.now())
        try:
            for emulator in (self.netft, self.emscon, self.egm):
                if emulator is not None:
                    emulator.start()
                    self._started.append(emulator)
            if self.addresses.socketcand_port is not None:
                self._start_can()
        except BaseException:
            self.close()
            raise
        return self

    def _start_can(self) -> None:
        channel = f"ftbridge-sim-{os.getpid()}-{next(_bus_numbers)}"
        source = MonotonicWrenchSource(self.world)
        self.netft_can = NetFtCanEmulator(source, self._new_bus(channel), NetFtCanEmulatorConfig())
        self.netft_can.start()
        self._started.append(self.netft_can)
        self.canopen = CanOpenFtEmulator(
            source, self._new_bus(channel), CanOpenFtEmulatorConfig(), temperature=source
        )
        self.canopen.start()
        self._started.append(self.canopen)
        self.socketcand = SocketcandServer(
            {"can0": lambda: can.Bus(interface="virtual", channel=channel)},
            host=self.addresses.host,
            port=self.addresses.socketcand_port or 0,
        )
        self.socketcand.start()
        self._started.append(self.socketcand)

    def _new_bus(self, channel: str) -> can.BusABC:
        """A bus on the cell's channel for one emulator; the cell shuts it down on close."""
        bus = can.Bus(interface="virtual", channel=channel)
        self._buses.append(bus)
        return bus

    def close(self) -> None:
        """Stop the emulators in reverse order of starting, then their buses; idempotent."""
        while self._started:
            self._started.pop().close()
        while self._buses:
            self._buses.pop().shutdown()

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def stats_lines(self) -> list[str]:
        """One line per emulator with its counters (what was sent, skipped, refused)."""
        lines = [
            f"netft {_counters(self.netft.stats())}",
            f"emscon {_counters(self.emscon.stats())}",
        ]
        if self.egm is not None:
            lines.append(f"egm {_counters(self.egm.stats())}")
        return lines

    def describe(self) -> list[str]:
        """One line per emulator: what it is and where it listens."""
        lines = [
            f"netft rdt udp://{_fmt(self.netft.rdt_address)}"
            f"  http://{_fmt(self.netft.http_address)}"
            f"  tcp://{_fmt(self.netft.tcp_address)}  ({self.addresses.netft_rate_hz} Hz,"
            f" ft_sequence 0 at monotonic {self.netft.power_up_s!r} s, 7000 per s)",
            f"emscon tcp://{_fmt(self.emscon.address)}",
        ]
        if self.egm is not None and self.addresses.egm_to is not None:
            lines.append(
                f"egm udp://{_fmt(self.egm.address)} -> udp://{_fmt(self.addresses.egm_to)}"
                f" ({self.egm.config.mode})"
            )
        if self.socketcand is not None:
            assert self.netft_can is not None
            assert self.canopen is not None
            lines.append(
                f"can socketcand:{_fmt(self.socketcand.address)} channel can0 "
                f"(netft-can base {self.netft_can.config.base_id:#x}, canopen node "
                f"{self.canopen.config.node_id})"
            )
        return lines


def _counters(stats: Any) -> str:
    """``name=value`` pairs of a stats dataclass, for one log line."""
    return " ".join(f"{f.name}={getattr(stats, f.name)}" for f in dataclasses.fields(stats))


def _fmt(address: Address) -> str:
    return f"{address[0]}:{address[1]}"
