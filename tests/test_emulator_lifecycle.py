"""The lifecycle every emulator shares (:class:`ftbridge.sim_devices.lifecycle.EmulatorBase`):
start once, close idempotently (also before start), join every thread it started, and a
failed start that leaves nothing open -- checked on the real emulators, over loopback
sockets and python-can virtual buses."""

from __future__ import annotations

import itertools
import re
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass

import can
import numpy as np
import pytest
from conftest import open_sockets
from numpy.typing import NDArray

from ftbridge.drivers.emscon_codec import RotationStatus
from ftbridge.sim_devices.canopen_ft_emulator import CanOpenFtEmulator
from ftbridge.sim_devices.egm_emulator import EgmEmulator, EgmEmulatorConfig
from ftbridge.sim_devices.emscon_emulator import ROTATION_OK, EmsconEmulator
from ftbridge.sim_devices.lifecycle import EmulatorBase, Worker
from ftbridge.sim_devices.netft_can_emulator import NetFtCanEmulator
from ftbridge.sim_devices.netft_emulator import NetFtEmulator, NetFtEmulatorConfig
from ftbridge.sim_devices.slcan_device import SlcanPtyDevice, SlcanSocketDevice
from ftbridge.sim_devices.socketcand_server import SocketcandServer

FloatArray = NDArray[np.float64]
LOOPBACK = "127.0.0.1"


class StillCell:
    """A sensor, robot and tracker at rest: what every emulator's source asks for."""

    def wrench_at(self, t_s: float) -> tuple[FloatArray, bool]:
        return np.zeros(6), False

    def robot_measurement(self, t_s: float) -> tuple[FloatArray, FloatArray | None]:
        return np.eye(4), None

    def command_pose(self, A_B_F_target: FloatArray, t_s: float) -> None:
        pass

    def tracker_measurement(self, t_s: float) -> tuple[FloatArray | None, RotationStatus]:
        return np.eye(4), ROTATION_OK


_channels = itertools.count()


def _virtual_bus(stack: ExitStack) -> can.BusABC:
    channel = f"ftbridge-lifecycle-{next(_channels)}"
    return stack.enter_context(can.Bus(interface="virtual", channel=channel))


def _client_bus() -> can.BusABC:
    """What a socketcand client's ``< open can0 >`` would get (no client opens one here)."""
    return can.Bus(interface="virtual", channel="ftbridge-lifecycle-socketcand")


def _egm(stack: ExitStack) -> EgmEmulator:
    pc = stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_DGRAM))
    pc.bind((LOOPBACK, 0))  # the PC the controller streams to
    config = EgmEmulatorConfig(pc_host=LOOPBACK, pc_port=pc.getsockname()[1])
    return EgmEmulator(StillCell(), config)


@dataclass(frozen=True)
class Kind:
    """One emulator class: how to build it and what its messages call it."""

    build: Callable[[ExitStack], EmulatorBase]
    #: "an emulator", "a server", "a device"
    called: str


KINDS = {
    "netft": Kind(lambda stack: NetFtEmulator(StillCell()), "an emulator"),
    "egm": Kind(_egm, "an emulator"),
    "emscon": Kind(lambda stack: EmsconEmulator(StillCell()), "an emulator"),
    "netft_can": Kind(
        lambda stack: NetFtCanEmulator(StillCell(), _virtual_bus(stack)), "an emulator"
    ),
    "canopen": Kind(
        lambda stack: CanOpenFtEmulator(StillCell(), _virtual_bus(stack)), "an emulator"
    ),
    "socketcand": Kind(lambda stack: SocketcandServer({"can0": _client_bus}), "a server"),
    "slcan_socket": Kind(lambda stack: SlcanSocketDevice(_virtual_bus(stack)), "a device"),
    "slcan_pty": Kind(lambda stack: SlcanPtyDevice(_virtual_bus(stack)), "a device"),
}


@pytest.fixture(params=sorted(KINDS))
def kind(request: pytest.FixtureRequest) -> Kind:
    return KINDS[request.param]


@pytest.fixture
def stack() -> Iterator[ExitStack]:
    with ExitStack() as stack:
        yield stack


def test_a_second_start_raises_and_starts_nothing(kind: Kind, stack: ExitStack) -> None:
    with kind.build(stack) as emulator:
        threads = set(threading.enumerate())
        with pytest.raises(RuntimeError, match=f"^{kind.called} starts once$"):
            emulator.start()
        assert set(threading.enumerate()) == threads  # nothing started twice


def test_a_start_after_close_raises(kind: Kind, stack: ExitStack) -> None:
    emulator = kind.build(stack).start()
    emulator.close()
    with pytest.raises(RuntimeError, match=f"^{kind.called} starts once$"):
        emulator.start()


def test_close_before_start_and_close_twice_are_no_ops(kind: Kind, stack: ExitStack) -> None:
    never_started = kind.build(stack)
    never_started.close()
    never_started.close()
    with pytest.raises(RuntimeError, match="starts once"):
        never_started.start()
    emulator = kind.build(stack).start()
    emulator.close()
    emulator.close()


def test_close_joins_every_thread_start_started(kind: Kind, stack: ExitStack) -> None:
    before = set(threading.enumerate())
    emulator = kind.build(stack).start()
    started = set(threading.enumerate()) - before
    assert started  # each serves from a thread of its own (canopen: its receive thread)
    emulator.close()
    # No grace period: close() returns only when they are done.
    assert [t.name for t in started if t.is_alive()] == []


def test_addresses_raise_before_start_and_name_the_bound_port(stack: ExitStack) -> None:
    netft, egm, emscon = NetFtEmulator(StillCell()), _egm(stack), EmsconEmulator(StillCell())
    server = SocketcandServer({"can0": _client_bus})
    slcan = SlcanSocketDevice(_virtual_bus(stack))
    named: list[tuple[EmulatorBase, Callable[[], object], str]] = [
        (netft, lambda: netft.rdt_address, "the emulator"),
        (netft, lambda: netft.http_address, "the emulator"),
        (netft, lambda: netft.tcp_address, "the emulator"),
        (egm, lambda: egm.address, "the emulator"),
        (emscon, lambda: emscon.address, "the emulator"),
        (server, lambda: server.address, "the server"),
        (slcan, lambda: slcan.url, "the device"),
    ]
    for _, address, called in named:
        with pytest.raises(RuntimeError, match=f"^{called} is not started$"):
            address()
    for emulator in dict.fromkeys(e for e, _, _ in named):
        stack.enter_context(emulator)
    for _, address, _ in named:
        text = str(address())
        assert re.fullmatch(r"\('127\.0\.0\.1', [1-9]\d*\)|socket://127\.0\.0\.1:[1-9]\d*", text)


def _listening(stack: ExitStack) -> int:
    """A loopback port a listening socket holds (SO_REUSEADDR cannot take it over)."""
    blocker = stack.enter_context(socket.create_server((LOOPBACK, 0)))
    return int(blocker.getsockname()[1])


def test_a_failed_open_releases_what_it_opened_and_may_be_tried_again() -> None:
    with ExitStack() as blocked:
        # RDT and HTTP bind first, then the TCP port is taken: _open fails half way.
        config = NetFtEmulatorConfig(tcp_port=_listening(blocked))
        emulator = NetFtEmulator(StillCell(), config)
        threads, sockets = set(threading.enumerate()), open_sockets()
        with pytest.raises(OSError, match=r"(?i)address already in use"):
            emulator.start()
        assert set(threading.enumerate()) == threads
        assert open_sockets() == sockets  # the RDT and HTTP sockets are closed again
        with pytest.raises(RuntimeError, match=r"^the emulator is not started$"):
            _ = emulator.stream
        with pytest.raises(RuntimeError, match=r"^the emulator is not started$"):
            _ = emulator.rdt_address  # its socket was bound, then released
    # The port is free again: the same emulator starts now, and serves on it.
    with emulator:
        assert emulator.tcp_address == (LOOPBACK, config.tcp_port)


class _Recorder(EmulatorBase):
    """The hooks, in the order the base calls them (a worker that waits for _interrupt)."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__()
        self.fail = fail
        self.calls: list[str] = []
        self._woken = threading.Event()

    def _open(self) -> Sequence[Worker]:
        self.calls.append("open")
        if self.fail:
            raise OSError("no such device")
        return [("lifecycle-test-worker", self._work)]

    def _work(self) -> None:
        self._woken.wait()  # ignores _stop: only _interrupt ends it
        self.calls.append(f"worker ends, stop set: {self._stop.is_set()}")

    def _interrupt(self) -> None:
        self.calls.append("interrupt")
        self._woken.set()

    def _release(self) -> None:
        self.calls.append("release")


def test_close_stops_interrupts_joins_then_releases() -> None:
    emulator = _Recorder().start()
    emulator.close()
    emulator.close()
    assert emulator.calls == ["open", "interrupt", "worker ends, stop set: True", "release"]


def test_a_failed_open_is_released_once_and_never_interrupted() -> None:
    emulator = _Recorder(fail=True)
    with pytest.raises(OSError, match="no such device"):
        emulator.start()
    emulator.close()
    assert emulator.calls == ["open", "release"]


class _Unwakeable(_Recorder):
    def _interrupt(self) -> None:
        super()._interrupt()  # the worker is woken, then the hook fails
        raise OSError("shutdown failed")


def test_a_failing_interrupt_still_releases() -> None:
    emulator = _Unwakeable().start()
    with pytest.raises(OSError, match="shutdown failed"):
        emulator.close()
    emulator.close()  # nothing left to do
    assert emulator.calls[0] == "open"
    assert emulator.calls[-1] == "release"
    assert emulator.calls.count("release") == 1
