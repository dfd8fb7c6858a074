"""``ftbridge monitor``: the arrival window, the model, the rendering, and whole runs against
a fake daemon on real zenoh sessions (127.0.0.1, port 0)."""

from __future__ import annotations

import _thread
import dataclasses
import io
import json
import re
import signal
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import Any

import pytest
from message_builders import make

from ftbridge.daemon.offline.monitor import (
    ArrivalWindow,
    CellSnapshot,
    MonitorModel,
    MonitorSnapshot,
    decode_sample,
    render,
    run_monitor,
)
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.daemon.wire.messages import (
    Flag,
    MessageDecodeError,
    PayloadEncoding,
    PipelineCounts,
    PoseSource,
    RecorderStatus,
    SensorPose,
    Status,
    StreamStatus,
    WrenchSample,
    encode,
    zenoh_encoding,
)
from ftbridge.errors import ConfigError

# --- fixtures: messages and a fake daemon ----------------------------------------------


def stream(
    name: str,
    state: str = "running",
    rate_hz: float = 1000.0,
    *,
    gaps: int = 0,
    dropped: int = 0,
    malformed: int = 0,
    last_error: str | None = None,
) -> StreamStatus:
    return StreamStatus(
        name=name,
        state=state,
        rate_hz=rate_hz,
        age_s=0.001,
        received=1000,
        accepted=1000 - dropped - malformed,
        gaps=gaps,
        duplicates=0,
        reordered=0,
        resyncs=0,
        malformed=malformed,
        dropped=dropped,
        queued=0,
        reconnects=0,
        last_error=last_error,
    )


STATUS = Status(
    t_ns=5_000_000_000,
    utc_ns=1_700_000_000_000_000_000,
    state="running",
    pose_source=PoseSource.TRACKER,
    calibration_id="cal-0007",
    filter_id="kf-3",
    streams=(
        stream("netft", gaps=2, dropped=1, malformed=4),
        stream("tracker", "reconnecting", 0.0, gaps=17, last_error="connection refused"),
    ),
    recorder=make(RecorderStatus, "recording", "/var/lib/ftbridge/a.mcap", 1, 12345, 0, 4_500_000),
    pipeline=PipelineCounts(processed=5000, published=4990, no_pose_yet=10, pose_stale=3),
)


def wrench(
    seq: int, force: tuple[float, ...], flags: frozenset[Flag] = frozenset()
) -> WrenchSample:
    return make(
        WrenchSample,
        seq,
        10 * seq,
        20 * seq,
        "sensor",
        force,
        (0.25, -0.5, 0.0),
        PoseSource.TRACKER,
        flags,
    )


def pose(seq: int) -> SensorPose:
    return make(
        SensorPose,
        seq,
        0,
        0,
        "tracker",
        (0.5, -0.125, 1.25),
        (1.0, 0.0, 0.0, 0.0),
        PoseSource.TRACKER,
    )


#: The fake daemon's compensated forces alternate between these, |F| 13 and 12.5 N.
FORCES = ((3.0, 4.0, 12.0), (0.0, 0.0, -12.5))


class FakeDaemon:
    """A session that listens on a free port, holds ``ftbridge/<cell>/alive`` and publishes
    from a thread as a daemon would: a compensated and a raw wrench and a sensor pose per
    ``1 / rate_hz``, a status every 50 of them (also for ``bystander``, if given)."""

    def __init__(
        self,
        cell: str,
        encoding: PayloadEncoding,
        *,
        rate_hz: float = 200.0,
        bystander: str | None = None,
    ) -> None:
        self._cell, self._encoding, self._rate_hz = cell, encoding, rate_hz
        self._bystander = bystander
        self._session = open_session({}, listen="tcp/127.0.0.1:0")
        self.locators = listen_locators(self._session)
        self._token = self._session.liveliness().declare_token(f"ftbridge/{cell}/alive")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._publish)
        self._thread.start()

    def withdraw(self) -> None:
        """Stop publishing and withdraw the liveliness token, as a stopping daemon does."""
        self._stop.set()
        self._thread.join()
        self._token.undeclare()  # type: ignore[no-untyped-call]

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._session.close()  # type: ignore[no-untyped-call]

    def _put(self, key: str, sample: Any) -> None:
        self._session.put(
            key,
            encode(sample, self._encoding),
            encoding=zenoh_encoding(type(sample), self._encoding),
        )

    def _publish(self) -> None:
        cell, start_s, seq = self._cell, time.monotonic(), 0
        while not self._stop.is_set():
            compensated = wrench(seq, FORCES[seq % 2], frozenset({Flag.POSE_STALE}))
            self._put(f"ftbridge/{cell}/wrench/compensated", compensated)
            self._put(f"ftbridge/{cell}/wrench/raw", wrench(seq, (0.0, 0.0, -50.0)))
            self._put(f"ftbridge/{cell}/pose/sensor", pose(seq))
            if seq % 50 == 0:
                self._put(f"ftbridge/{cell}/status", STATUS)
                if self._bystander is not None:
                    self._put(f"ftbridge/{self._bystander}/status", STATUS)
            seq += 1
            # Drift-free schedule: sample k goes out at start + k / rate.
            self._stop.wait(max(0.0, start_s + seq / self._rate_hz - time.monotonic()))


@contextmanager
def fake_daemon(
    cell: str, encoding: PayloadEncoding, *, bystander: str | None = None
) -> Iterator[FakeDaemon]:
    daemon = FakeDaemon(cell, encoding, bystander=bystander)
    try:
        yield daemon
    finally:
        daemon.close()


def frames(text: str) -> list[str]:
    """The frames of plain output: each begins with the header line."""
    return [frame for frame in re.split(r"(?m)^(?=ftbridge monitor )", text) if frame]


def received_hz(frame: str, topic: str) -> float:
    match = re.search(rf"received .*\b{topic} +([0-9.]+) Hz", frame)
    assert match is not None, frame
    return float(match.group(1))


# --- the arrival window ----------------------------------------------------------------


def test_arrival_window_measures_rate_and_range_and_forgets() -> None:
    window = ArrivalWindow(span_s=2.0, bucket_s=0.1)
    assert window.rate_hz(100.0) is None
    window.add(100.0, 5.0)
    assert window.rate_hz(100.5) is None  # one arrival has no interval
    # 50 Hz for 3 s (values 0..149, the largest last), then silence.
    for k in range(1, 150):
        window.add(100.0 + k / 50.0, float(k))
    last_s = 100.0 + 149 / 50.0
    assert window.rate_hz(last_s + 0.01) == pytest.approx(50.0, rel=0.03)
    low, high = window.value_range(last_s + 0.01) or (0.0, 0.0)
    assert 45.0 <= low <= 56.0  # 2 s of 50 Hz: the values since k ~ 50
    assert high == 149.0
    assert window.rate_hz(last_s + 1.0) == pytest.approx(25.0, rel=0.1)  # half the window
    assert window.rate_hz(last_s + 2.1) == 0.0
    assert window.value_range(last_s + 2.1) is None


def test_arrival_window_rate_before_the_window_fills() -> None:
    window = ArrivalWindow(span_s=2.0)
    for k in range(11):  # 1 kHz for 10 ms: 11 arrivals, 10 intervals
        window.add(7.0 + k / 1000.0)
    assert window.rate_hz(7.010) == pytest.approx(1000.0)
    with pytest.raises(ValueError, match="span_s"):
        ArrivalWindow(span_s=0.1, bucket_s=0.1)


# --- decoding and the model ------------------------------------------------------------


@pytest.mark.parametrize("form", ["protobuf", "json"])
def test_decode_sample_by_encoding(form: PayloadEncoding) -> None:
    sample = wrench(7, (1.0, 2.0, 3.0))
    data = encode(sample, form)
    assert decode_sample(WrenchSample, zenoh_encoding(WrenchSample, form), data) == sample
    assert decode_sample(WrenchSample, f"application/{form}", data) == sample
    with pytest.raises(MessageDecodeError, match="expected a Status"):
        decode_sample(Status, zenoh_encoding(WrenchSample, form), data)
    with pytest.raises(MessageDecodeError, match="unsupported encoding"):
        decode_sample(WrenchSample, "text/plain", data)


def test_a_json_payload_missing_a_field_without_presence_is_undecodable() -> None:
    # The daemon writes every field; a payload without ``seq`` is not its own, and read as
    # seq 0 it would count a loss that did not happen: it is counted undecodable instead.
    model = MonitorModel()
    key, form = "ftbridge/c1/wrench/compensated", zenoh_encoding(WrenchSample, "json")
    obj = json.loads(encode(wrench(5, (1.0, 2.0, 3.0)), "json"))
    del obj["seq"]
    model.receive(key, form, json.dumps(obj).encode(), 10.0)
    (c1,) = model.cells(10.5)
    assert c1.compensated is None
    assert c1.undecodable == 1
    assert c1.last_error is not None
    assert "seq: missing" in c1.last_error


def test_model_tracks_cells_losses_and_liveliness() -> None:
    model = MonitorModel()
    key, protobuf = "ftbridge/c1/wrench/compensated", zenoh_encoding(WrenchSample, "protobuf")
    for seq, force in ((1, (3.0, 4.0, 0.0)), (2, (0.0, 0.0, 2.0)), (6, (0.0, 0.0, 9.0))):
        model.receive(key, protobuf, encode(wrench(seq, force), "protobuf"), 10.0 + seq / 100)
    model.receive(key, protobuf, b"\xff\xff", 10.07)
    model.receive("ftbridge/c1/wrench/filtered", protobuf, b"", 10.07)  # not watched
    model.receive("elsewhere/c1/status", protobuf, b"", 10.07)
    model.set_alive("ftbridge/c2/alive", True, 10.0)
    model.set_alive("ftbridge/c2/alive", False, 10.5)

    c1, c2 = model.cells(11.0)
    assert (c1.name, c1.alive, c2.name, c2.alive) == ("c1", None, "c2", False)
    assert c1.compensated is not None
    assert c1.compensated.seq == 6
    assert c1.compensated_age_s == pytest.approx(11.0 - 10.06)
    assert c1.missed == 3  # seq 3, 4 and 5 never came
    assert c1.force_range_N == (2.0, 9.0)
    assert c1.undecodable == 1
    assert c1.last_error is not None
    assert "wrench/compensated" in c1.last_error
    assert c1.received_hz["compensated"] is not None  # 4 arrivals, the bad one included
    assert c1.status is None
    assert c1.received_hz["status"] is None
    assert c2.gone_for_s == pytest.approx(0.5)
    assert c2.compensated is None


# --- rendering -------------------------------------------------------------------------

UTC_TIME = datetime(2024, 5, 1, 12, 0, 1, tzinfo=UTC)


def hand_built_snapshot() -> MonitorSnapshot:
    line_a = CellSnapshot(
        name="lineA",
        alive=True,
        status=STATUS,
        status_age_s=0.42,
        compensated=wrench(
            123456, (1.0, -2.0, 12.1), frozenset({Flag.POSE_STALE, Flag.UNCALIBRATED})
        ),
        compensated_age_s=0.001,
        force_range_N=(11.002, 13.201),
        raw=wrench(123456, (0.0, 3.0, -4.0)),
        raw_age_s=0.001,
        pose=pose(123456),
        pose_age_s=2.5,
        received_hz={"compensated": 999.84, "raw": 1000.1, "pose": 1000.0, "status": 1.0},
        missed=3,
        undecodable=1,
        last_error="wrench/raw: not a valid WrenchSample: truncated",
    )
    line_b = CellSnapshot(
        name="lineB",
        alive=False,
        gone_for_s=12.34,
        received_hz={"compensated": 0.0, "raw": 0.0, "pose": None, "status": None},
    )
    return MonitorSnapshot("ftbridge/*", ("tcp/127.0.0.1:7447",), UTC_TIME, (line_a, line_b))


GOLDEN = [
    "ftbridge monitor  ftbridge/*  via tcp/127.0.0.1:7447  2 cells  2024-05-01 12:00:01Z",
    "",
    "lineA  ALIVE  daemon running  pose tracker  calibration cal-0007  filter kf-3",
    "  status       last 0.4 s ago",
    "  stream       state         rate Hz    age s     gaps  dropped  malformed",
    "  netft        running        1000.0    0.001        2        1          4",
    "  tracker      reconnecting      0.0    0.001       17        0          0",
    "    tracker last error: connection refused",
    "  pipeline     processed 5000  published 4990  stale 3  robot 0  input gaps 0  saturated 0"
    "  fault 0  clock steps 0",
    "  recorder     recording  written 12345  dropped 0  files 1  4.5 MB  /var/lib/ftbridge/a.mcap",
    "  received     compensated 999.8 Hz  raw 1000.1 Hz  pose 1000.0 Hz  status 1.0 Hz",
    "  compensated  |F|    12.305 N  (last 5 s: 11.002 .. 13.201 N)",
    "               F [   +1.000    -2.000   +12.100 ] N",
    "               T [  +0.2500   -0.5000   +0.0000 ] N*m",
    "               seq 123456, 3 missed, pose source tracker",
    "               flags pose_stale, uncalibrated",
    "  raw          |F|     5.000 N",
    "  pose         tracker [ +0.500  -0.125  +1.250 ] m, flags none  NO DATA for 2.5 s",
    "  undecodable  1 payloads, last: wrench/raw: not a valid WrenchSample: truncated",
    "",
    "lineB  GONE for 12.3 s",
    "  status       none received yet",
    "  received     compensated 0.0 Hz  raw 0.0 Hz  pose  -- Hz  status  -- Hz",
    "  compensated  none received yet",
    "  raw          none received yet",
    "  pose         none received yet",
]


def test_render_golden() -> None:
    assert render(hand_built_snapshot(), 120) == GOLDEN


def test_render_cuts_lines_to_the_width() -> None:
    lines = render(hand_built_snapshot(), 40)
    assert lines == [line[:40] for line in GOLDEN]
    assert max(len(line) for line in lines) == 40
    with pytest.raises(ValueError, match="width"):
        render(hand_built_snapshot(), 0)


def test_render_marks_stale_status_and_a_cell_without_token() -> None:
    snapshot = hand_built_snapshot()
    quiet = dataclasses.replace(snapshot.cells[0], alive=None, status_age_s=4.0)
    lines = render(dataclasses.replace(snapshot, cells=(quiet,)), 120)
    assert lines[2].startswith("lineA  NO TOKEN  daemon running")
    assert lines[3] == "  status       last 4.0 s ago  STALE"


# --- whole runs over zenoh -------------------------------------------------------------


def test_monitor_shows_a_protobuf_daemon_and_only_the_chosen_cell() -> None:
    out = io.StringIO()
    with fake_daemon("lineA", "protobuf", bystander="lineB") as daemon:
        code = run_monitor(
            cell="lineA", connect=daemon.locators, duration_s=2.0, plain=True, out=out
        )
    assert code == 0
    text = out.getvalue()
    assert "\x1b" not in text
    shown = frames(text)
    assert len(shown) == 2  # one per second
    last = shown[-1]
    assert "lineA  ALIVE  daemon running  pose tracker  calibration cal-0007" in last
    assert "lineB" not in text
    # The daemon's own view of its streams, from Status.
    assert re.search(r"netft +running +1000\.0 +0\.001 +2 +1 +4", last)
    assert re.search(r"tracker +reconnecting +0\.0 .* 17 ", last)
    # The latest compensated wrench and its range over the last seconds.
    assert re.search(r"\|F\| +1(3\.000|2\.500) N  \(last 5 s: 12\.500 \.\. 13\.000 N\)", last)
    assert "flags pose_stale" in last
    assert "raw          |F|    50.000 N" in last
    # The rates the monitor measured itself: the daemon publishes at 200 Hz.
    for topic in ("compensated", "raw", "pose"):
        assert 160.0 < received_hz(last, topic) < 240.0
    assert "0 missed" in last


def test_monitor_reads_json_and_shows_a_cell_that_goes() -> None:
    out = io.StringIO()
    codes: list[int] = []
    with fake_daemon("cellJ", "json") as daemon:
        monitor = threading.Thread(
            target=lambda: codes.append(
                run_monitor(cell="*", connect=daemon.locators, duration_s=2.0, plain=True, out=out)
            )
        )
        monitor.start()
        deadline_s = time.monotonic() + 5.0
        while not frames(out.getvalue()) and time.monotonic() < deadline_s:
            time.sleep(0.01)
        daemon.withdraw()  # after the first frame, about 1 s before the last
        monitor.join()
    assert codes == [0]
    first, last = frames(out.getvalue())
    assert "cellJ  ALIVE  daemon running" in first
    assert re.search(r"\|F\| +1(3\.000|2\.500) N", first)
    assert 160.0 < received_hz(first, "compensated") < 240.0
    assert re.search(r"cellJ  GONE for [0-9.]+ s", last)
    assert "undecodable" not in out.getvalue()


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
    return port


def test_monitor_once_without_a_daemon_says_so_and_fails() -> None:
    out = io.StringIO()
    endpoint = f"tcp/127.0.0.1:{_closed_port()}"
    code = run_monitor(
        cell="cell1", connect=[endpoint], duration_s=0.3, plain=False, out=out, once=True
    )
    assert code == 1
    (frame,) = frames(out.getvalue())
    assert "\x1b" not in frame
    assert f"ftbridge monitor  ftbridge/cell1  via {endpoint}  0 cells" in frame
    assert "no cell heard yet on ftbridge/cell1" in frame


@dataclasses.dataclass(frozen=True)
class BadArguments:
    cell: str = "*"
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    duration_s: float | None = 1.0


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (BadArguments(cell="a/b"), "--cell 'a/b'"),
        (BadArguments(cell="line*"), "--cell 'line\\*'"),
        (BadArguments(connect=()), "--connect"),
        (BadArguments(duration_s=0.0), "--duration"),
        (BadArguments(duration_s=float("nan")), "--duration"),
    ],
)
def test_bad_arguments_are_refused_before_any_io(arguments: BadArguments, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        run_monitor(
            cell=arguments.cell,
            connect=list(arguments.connect),
            duration_s=arguments.duration_s,
            plain=True,
            out=io.StringIO(),
        )


def test_monitor_redraws_in_place_until_ctrl_c() -> None:
    out = io.StringIO()
    endpoint = f"tcp/127.0.0.1:{_closed_port()}"
    running = threading.Event()  # cleared when run_monitor has returned

    def redraws() -> list[str]:
        return out.getvalue().split("\x1b[H")[1:]

    def press_ctrl_c_after_three_redraws() -> None:
        deadline_s = time.monotonic() + 5.0
        while running.is_set() and len(redraws()) < 3 and time.monotonic() < deadline_s:
            time.sleep(0.01)
        if running.is_set():
            _thread.interrupt_main()  # KeyboardInterrupt in the main thread, as Ctrl-C

    # Python turns SIGINT into KeyboardInterrupt only if it was not ignored when it started,
    # and a shell starts background jobs with SIGINT ignored: interrupt_main() would then
    # do nothing. Ctrl-C as in a terminal, however pytest was started:
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    running.set()
    ctrl_c = threading.Thread(target=press_ctrl_c_after_three_redraws)
    ctrl_c.start()
    try:
        code = run_monitor(cell="*", connect=[endpoint], duration_s=None, plain=False, out=out)
    finally:
        running.clear()
        ctrl_c.join()
        signal.signal(signal.SIGINT, inherited)
    assert code == 1  # nothing heard
    assert out.getvalue().startswith("\x1b[2J")
    assert len(redraws()) in (3, 4)  # five a second: Ctrl-C came within 0.2 s of the third
    for redraw in redraws():
        assert redraw.startswith("ftbridge monitor  ftbridge/*  via ")
        assert "no cell heard yet on ftbridge/*" in redraw
        assert redraw.endswith("\x1b[K\n\x1b[J")
