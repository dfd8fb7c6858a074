"""sd_notify against a fake service manager: a real AF_UNIX datagram socket we bind ourselves."""

from __future__ import annotations

import itertools
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from ftbridge.daemon.runtime.sd_notify import (
    SdNotifier,
    Watchdog,
    notify_address,
    watchdog_timeout_ns,
)
from ftbridge.errors import ConfigError


class FakeManager:
    """The receiving end of ``$NOTIFY_SOCKET``, as systemd binds it."""

    def __init__(self, sock: socket.socket, notify_socket: str) -> None:
        self.sock = sock
        #: The value systemd would put in ``$NOTIFY_SOCKET``.
        self.notify_socket = notify_socket

    def receive(self, timeout_s: float = 2.0) -> bytes:
        self.sock.settimeout(timeout_s)
        return self.sock.recv(4096)

    def pending(self) -> list[bytes]:
        """Every datagram queued now, without waiting."""
        self.sock.setblocking(False)
        messages = []
        while True:
            try:
                messages.append(self.sock.recv(4096))
            except BlockingIOError:
                return messages

    def notifier(self) -> SdNotifier:
        return SdNotifier.from_environment({"NOTIFY_SOCKET": self.notify_socket})


@pytest.fixture
def path_manager(tmp_path: Path) -> Iterator[FakeManager]:
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)
        yield FakeManager(sock, path)


@pytest.fixture
def abstract_manager() -> Iterator[FakeManager]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("")  # autobind: the kernel picks a free name in the abstract namespace
        name = sock.getsockname()
        assert isinstance(name, bytes)
        assert name.startswith(b"\0")
        yield FakeManager(sock, "@" + name[1:].decode())


@pytest.fixture(params=["path", "abstract"])
def manager(request: pytest.FixtureRequest) -> FakeManager:
    fixture: FakeManager = request.getfixturevalue(f"{request.param}_manager")
    return fixture


def test_each_message_arrives_as_sent(manager: FakeManager) -> None:
    notifier = manager.notifier()
    assert notifier.enabled
    assert notifier.ready("serving cell1")
    assert manager.receive() == b"READY=1\nSTATUS=serving cell1"
    assert notifier.status("tracker lost; pose from robot")
    assert manager.receive() == b"STATUS=tracker lost; pose from robot"
    assert notifier.watchdog()
    assert manager.receive() == b"WATCHDOG=1"
    assert notifier.stopping()
    assert manager.receive() == b"STOPPING=1"
    assert notifier.extend_timeout(1.5)
    assert manager.receive() == b"EXTEND_TIMEOUT_USEC=1500000"
    assert (notifier.sent, notifier.send_errors, notifier.last_error) == (5, 0, None)


def test_a_status_of_several_lines_is_sent_as_one(path_manager: FakeManager) -> None:
    path_manager.notifier().stopping("SIGTERM\nclosing drivers")
    assert path_manager.receive() == b"STOPPING=1\nSTATUS=SIGTERM closing drivers"


def test_the_abstract_name_is_the_at_sign_replaced_by_nul() -> None:
    assert notify_address("@/org/freedesktop/systemd1/notify") == (
        b"\0/org/freedesktop/systemd1/notify"
    )
    assert notify_address("/run/systemd/notify") == "/run/systemd/notify"
    assert notify_address(None) is None
    assert notify_address("") is None


@pytest.mark.parametrize("value", ["run/systemd/notify", "vsock:2:1234"])
def test_an_address_that_is_not_af_unix_is_refused(value: str) -> None:
    with pytest.raises(ConfigError, match="NOTIFY_SOCKET"):
        notify_address(value)


def test_without_notify_socket_every_call_is_a_no_op() -> None:
    notifier = SdNotifier.from_environment({"WATCHDOG_USEC": "5000000"})
    assert not notifier.enabled
    assert not notifier.ready("x")
    assert not notifier.watchdog()
    watchdog = Watchdog.from_environment(notifier, {"WATCHDOG_USEC": "5000000"}, pid=1)
    assert watchdog.timeout_ns == 5_000_000_000
    assert not watchdog.enabled
    assert not watchdog.kick()
    assert (notifier.sent, notifier.send_errors, watchdog.pings) == (0, 0, 0)


@pytest.mark.parametrize("assignment", ["READY", "=1", "STATUS=a\nREADY=1"])
def test_a_malformed_assignment_raises_even_when_disabled(assignment: str) -> None:
    with pytest.raises(ValueError, match="KEY=VALUE"):
        SdNotifier(None).notify(assignment)


@pytest.mark.parametrize("seconds", [0.0, -1.0, float("inf"), float("nan")])
def test_extend_timeout_needs_a_positive_time(seconds: float) -> None:
    with pytest.raises(ValueError, match="seconds"):
        SdNotifier(None).extend_timeout(seconds)


def test_the_watchdog_timeout_is_read_for_this_process_only() -> None:
    assert watchdog_timeout_ns({"WATCHDOG_USEC": "5000000"}, pid=42) == 5_000_000_000
    both = {"WATCHDOG_USEC": "5000000", "WATCHDOG_PID": "42"}
    assert watchdog_timeout_ns(both, pid=42) == 5_000_000_000
    assert watchdog_timeout_ns(both, pid=43) is None  # meant for another process
    assert watchdog_timeout_ns({"WATCHDOG_PID": "42"}, pid=42) is None
    assert watchdog_timeout_ns({}, pid=42) is None


@pytest.mark.parametrize(
    "environ",
    [{"WATCHDOG_USEC": "5s"}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "1", "WATCHDOG_PID": "x"}],
)
def test_a_malformed_watchdog_variable_is_a_config_error(environ: dict[str, str]) -> None:
    with pytest.raises(ConfigError, match=r"\$WATCHDOG_(USEC|PID) must be a positive integer"):
        watchdog_timeout_ns(environ, pid=1)


def test_a_watchdog_pid_of_another_process_disables_the_pings(path_manager: FakeManager) -> None:
    environ = {"WATCHDOG_USEC": "1000", "WATCHDOG_PID": str(os.getpid() + 1)}
    watchdog = Watchdog.from_environment(path_manager.notifier(), environ)
    assert not watchdog.enabled
    assert not watchdog.kick()
    assert path_manager.pending() == []


def test_the_watchdog_pings_at_most_every_half_timeout(path_manager: FakeManager) -> None:
    now_ns = [0]
    watchdog = Watchdog(path_manager.notifier(), 5_000_000_000, clock_ns=lambda: now_ns[0])
    assert watchdog.enabled
    assert watchdog.ping_interval_ns == 2_500_000_000
    kicks_s = [0.0, 0.001, 1.0, 2.499, 2.5, 2.6, 4.999, 5.0, 7.6, 7.7]
    pinged = []
    for t_s in kicks_s:
        now_ns[0] = round(t_s * 1e9)
        if watchdog.kick():
            pinged.append(t_s)
    assert pinged == [0.0, 2.5, 5.0, 7.6]
    assert path_manager.pending() == [b"WATCHDOG=1"] * 4
    assert watchdog.pings == 4


def test_the_watchdog_keeps_time_with_the_real_clock(path_manager: FakeManager) -> None:
    environ = {"WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())}
    watchdog = Watchdog.from_environment(path_manager.notifier(), environ)
    ping_times = []
    start = time.monotonic()
    while time.monotonic() - start < 0.55:  # a 1 kHz loop, kicking on every iteration
        if watchdog.kick():
            ping_times.append(time.monotonic())
        time.sleep(0.001)
    assert 5 <= len(ping_times) <= 6  # at 0, 0.1, ... 0.5 s
    # ~0.1 s apart (less only by the time a send takes between the clock read and ours)
    assert min(b - a for a, b in itertools.pairwise(ping_times)) >= 0.099
    assert len(path_manager.pending()) == len(ping_times)
    time.sleep(0.15)  # a stalled loop: no kicks, no pings; the next kick pings at once
    assert watchdog.kick()


def test_a_send_error_is_counted_not_raised(tmp_path: Path) -> None:
    notifier = SdNotifier.from_environment({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert not notifier.ready()
    assert not notifier.watchdog()
    assert (notifier.sent, notifier.send_errors) == (0, 2)
    assert notifier.last_error is not None
    assert notifier.last_error.startswith("FileNotFoundError")


def test_a_failed_ping_is_not_retried_on_every_iteration(tmp_path: Path) -> None:
    path = str(tmp_path / "closed")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)  # the manager went away: the path stays, nobody reads it
    notifier = SdNotifier(path)
    now_ns = [0]
    watchdog = Watchdog(notifier, 1_000_000, clock_ns=lambda: now_ns[0])
    for t_ns in range(0, 1_000_000, 1000):  # 1000 iterations over two ping intervals
        now_ns[0] = t_ns
        watchdog.kick()
    assert (watchdog.pings, notifier.sent, notifier.send_errors) == (2, 0, 2)
    assert notifier.last_error is not None
    assert notifier.last_error.startswith("ConnectionRefusedError")


def test_a_manager_that_does_not_read_never_blocks_the_sender(path_manager: FakeManager) -> None:
    notifier = path_manager.notifier()
    start = time.monotonic()
    for _ in range(100_000):  # until the receive queue is full (net.unix.max_dgram_qlen)
        if not notifier.status("busy"):
            break
    assert time.monotonic() - start < 5.0
    assert notifier.send_errors == 1
    assert notifier.sent >= 1
    assert notifier.last_error is not None
    assert notifier.last_error.startswith("BlockingIOError")
    assert len(path_manager.pending()) == notifier.sent


def test_counts_from_several_threads_match_what_arrived(path_manager: FakeManager) -> None:
    notifier = path_manager.notifier()
    threads = [
        threading.Thread(target=lambda: [notifier.status("t") for _ in range(25)]) for _ in range(4)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert notifier.sent + notifier.send_errors == 100
    assert len(path_manager.pending()) == notifier.sent


@pytest.mark.parametrize("timeout_ns", [0, -5, True])
def test_the_watchdog_needs_a_positive_timeout(timeout_ns: int) -> None:
    with pytest.raises(ValueError, match="timeout_ns"):
        Watchdog(SdNotifier(None), timeout_ns)
