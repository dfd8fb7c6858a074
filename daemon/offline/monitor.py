"""``ftbridge monitor``: a live terminal view of the cells' daemons, from zenoh alone.

Three layers, each testable on its own:

- :class:`MonitorModel` holds what the zenoh callbacks deliver, per cell: the latest
  :class:`~ftbridge.daemon.wire.messages.Status`, compensated and raw wrench and sensor pose, the
  rate at which the monitor itself receives each topic, the range of the compensated force
  norm over the last seconds, and whether the cell's ``alive`` liveliness token is present.
  :meth:`MonitorModel.cells` freezes it into :class:`CellSnapshot` values.
- :func:`render` (pure) turns a :class:`MonitorSnapshot` into text lines cut to a width.
- :func:`run_monitor` opens the zenoh session, subscribes, and redraws: in place with plain
  ANSI escapes five times a second (works over ssh, no curses), or with ``plain=True`` one
  full frame per second without escapes, for logs and scripts.

Payloads are decoded by their zenoh encoding (``application/protobuf;ftbridge.<Name>`` or
``application/json;ftbridge.<Name>``, see :func:`~ftbridge.daemon.wire.messages.zenoh_encoding`),
so the monitor reads daemons configured for either ``[output] encoding``.
"""

from __future__ import annotations

import itertools
import math
import shutil
import threading
import time
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, TextIO

import zenoh

from ftbridge.daemon.config import CellConfig
from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.daemon.wire.messages import (
    Flag,
    Message,
    MessageDecodeError,
    MessageT,
    PayloadEncoding,
    PoseSource,
    SensorPose,
    Status,
    WrenchSample,
    decode,
    message_type_for_schema,
)
from ftbridge.daemon.wire.topics import (
    TOKEN_ALIVE,
    TOPIC_POSE_SENSOR,
    TOPIC_STATUS,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_RAW,
    cell_key,
    cell_prefix,
)
from ftbridge.errors import ConfigError

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: How long ``once`` listens before its single frame when no duration is given: longer than
#: the 1 s status period, so every running daemon has reported.
ONCE_LISTEN_S = 1.5
#: Seconds between frames: redrawn in place, and printed in full (``plain``).
ANSI_INTERVAL_S = 0.2
PLAIN_INTERVAL_S = 1.0
#: Lines are cut to this width in ``plain`` mode (a log has no terminal to fit).
PLAIN_WIDTH = 120
#: Windows of the monitor's own measurements and their resolution.
RATE_WINDOW_S = 2.0
RANGE_WINDOW_S = 5.0
BUCKET_S = 0.1
#: Status is published at 1 Hz: older than this and the daemon is stuck or unreachable.
STATUS_STALE_S = 3.0
#: A wrench or pose older than this is shown with its age.
SAMPLE_STALE_S = 1.0

#: Key after ``ftbridge/<cell>/`` -> the topic's short name and its message type.
TOPICS: dict[str, tuple[str, type[Message]]] = {
    TOPIC_WRENCH_COMPENSATED: ("compensated", WrenchSample),
    TOPIC_WRENCH_RAW: ("raw", WrenchSample),
    TOPIC_POSE_SENSOR: ("pose", SensorPose),
    TOPIC_STATUS: ("status", Status),
}
_MEDIA_TYPES: dict[str, PayloadEncoding] = {
    "application/protobuf": "protobuf",
    "application/json": "json",
}

# ANSI escapes: clear the screen, cursor home, erase to the end of the line / of the screen.
_CLEAR = "\x1b[2J"
_HOME = "\x1b[H"
_ERASE_LINE = "\x1b[K"
_ERASE_BELOW = "\x1b[J"


def decode_sample(message_type: type[MessageT], encoding: str, data: bytes) -> MessageT:
    """A message from a zenoh payload, read by the payload's encoding string.

    Parameters
    ----------
    message_type : type
        The message the key expression carries (:data:`TOPICS`).
    encoding : str
        ``str(sample.encoding)``: ``application/protobuf`` or ``application/json``,
        optionally with the schema after ``;`` (``ftbridge.WrenchSample``).
    data : bytes
        The payload.

    Raises
    ------
    MessageDecodeError
        If the media type is neither, the schema names another message, or the payload does
        not decode.
    """
    media_type, _, schema = encoding.partition(";")
    form = _MEDIA_TYPES.get(media_type)
    if form is None:
        raise MessageDecodeError(f"unsupported encoding {encoding!r}")
    if schema and message_type_for_schema(schema) is not message_type:
        raise MessageDecodeError(f"expected a {message_type.__name__}, got a {schema}")
    return decode(message_type, data, form, strict=True)  # the daemon writes every field


def force_norm(force: Sequence[float]) -> float:
    """``|F| = sqrt(fx^2 + fy^2 + fz^2)`` of a force ``(3,)``, in its own unit."""
    return math.hypot(*force)


@dataclass(slots=True)
class _Bucket:
    index: int  # floor(t / bucket_s)
    count: int = 0
    low: float = math.inf
    high: float = -math.inf


class ArrivalWindow:
    """Arrivals over the last ``span_s`` seconds, counted in buckets of ``bucket_s``: their
    rate and the range of a value that came with them.

    Memory is one bucket per ``bucket_s`` whatever the arrival rate; times are seconds on
    any monotonic clock, non-decreasing up to the jitter of concurrent callers (a time
    before the newest bucket counts in that bucket).

    Raises
    ------
    ValueError
        If ``bucket_s`` is not positive or ``span_s`` is less than two buckets.
    """

    def __init__(self, span_s: float, bucket_s: float = BUCKET_S) -> None:
        if not (bucket_s > 0 and span_s >= 2 * bucket_s):
            raise ValueError(
                f"need bucket_s > 0 and span_s >= 2 * bucket_s, got {span_s!r}, {bucket_s!r}"
            )
        self._bucket_s = bucket_s
        self._buckets_kept = round(span_s / bucket_s)
        self._buckets: deque[_Bucket] = deque()
        self._first_s: float | None = None

    def add(self, now_s: float, value: float | None = None) -> None:
        """Count one arrival at ``now_s``, carrying ``value`` (for :meth:`value_range`)."""
        if self._first_s is None:
            self._first_s = now_s
        index = math.floor(now_s / self._bucket_s)
        if self._buckets and index <= self._buckets[-1].index:
            bucket = self._buckets[-1]
        else:
            bucket = _Bucket(index)
            self._buckets.append(bucket)
            self._prune(index)
        bucket.count += 1
        if value is not None:
            bucket.low = min(bucket.low, value)
            bucket.high = max(bucket.high, value)

    def rate_hz(self, now_s: float) -> float | None:
        """Arrivals per second over the window ending at ``now_s``; None until two arrivals
        have been seen (the rate decays to 0 when they stop)."""
        newest = math.floor(now_s / self._bucket_s)
        self._prune(newest)
        if self._first_s is None:
            return None
        count = sum(bucket.count for bucket in self._buckets)
        window_start_s = (newest - self._buckets_kept + 1) * self._bucket_s
        if self._first_s >= window_start_s:
            # Not a full window since the first arrival: n arrivals span n - 1 intervals.
            elapsed_s = now_s - self._first_s
            return (count - 1) / elapsed_s if count >= 2 and elapsed_s > 0 else None
        # rate = n / (now - window start); the window holds >= 1 whole bucket, so > 0.
        return count / (now_s - window_start_s)

    def value_range(self, now_s: float) -> tuple[float, float] | None:
        """``(min, max)`` of the values that came over the window, None without any."""
        self._prune(math.floor(now_s / self._bucket_s))
        low = min((bucket.low for bucket in self._buckets), default=math.inf)
        high = max((bucket.high for bucket in self._buckets), default=-math.inf)
        return None if low > high else (low, high)

    def _prune(self, newest: int) -> None:
        while self._buckets and self._buckets[0].index <= newest - self._buckets_kept:
            self._buckets.popleft()


@dataclass(frozen=True, slots=True)
class CellSnapshot:
    """What the monitor knows of one cell at one moment.

    Attributes
    ----------
    name : str
        The ``<cell>`` of the key expressions.
    alive : bool or None
        Whether the cell's ``alive`` liveliness token is present; None when data came but
        no token was ever seen.
    gone_for_s : float or None
        Seconds since the token was withdrawn (``alive`` False).
    status, status_age_s
        The latest :class:`Status` and seconds since it arrived.
    compensated, compensated_age_s
        The latest compensated wrench and seconds since it arrived.
    force_range_N : (float, float) or None
        ``(min, max)`` of the compensated ``|F|`` over the last :data:`RANGE_WINDOW_S`.
    raw, raw_age_s
        The latest raw wrench and seconds since it arrived.
    pose, pose_age_s
        The latest sensor pose and seconds since it arrived.
    received_hz : mapping
        Short topic name (:data:`TOPICS`) -> rate the monitor receives it at, None before
        two arrivals.
    missed : int
        Compensated samples lost between daemon and monitor (gaps in ``seq``).
    undecodable : int
        Payloads that did not decode; ``last_error`` says why the latest did not.
    """

    name: str
    alive: bool | None
    gone_for_s: float | None = None
    status: Status | None = None
    status_age_s: float | None = None
    compensated: WrenchSample | None = None
    compensated_age_s: float | None = None
    force_range_N: tuple[float, float] | None = None
    raw: WrenchSample | None = None
    raw_age_s: float | None = None
    pose: SensorPose | None = None
    pose_age_s: float | None = None
    received_hz: Mapping[str, float | None] = field(default_factory=dict)
    missed: int = 0
    undecodable: int = 0
    last_error: str | None = None


@dataclass(frozen=True, slots=True)
class MonitorSnapshot:
    """One frame's content: what is watched, through which endpoints, when, and the cells."""

    key: str
    connect: tuple[str, ...]
    utc: datetime
    cells: tuple[CellSnapshot, ...]


@dataclass
class _CellState:
    """The mutable record of one cell behind :class:`CellSnapshot`."""

    name: str
    alive: bool | None = None
    alive_changed_s: float = 0.0
    latest: dict[str, tuple[Message, float]] = field(default_factory=dict)  # topic -> (msg, t)
    received: dict[str, ArrivalWindow] = field(
        default_factory=lambda: {name: ArrivalWindow(RATE_WINDOW_S) for name, _ in TOPICS.values()}
    )
    force_window: ArrivalWindow = field(default_factory=lambda: ArrivalWindow(RANGE_WINDOW_S))
    missed: int = 0
    undecodable: int = 0
    last_error: str | None = None

    def store(self, topic: str, message: Message, now_s: float) -> None:
        if topic == "compensated" and isinstance(message, WrenchSample):
            previous = self.latest.get(topic)
            if previous is not None and isinstance(previous[0], WrenchSample):
                # seq increments by one per sample; a smaller seq is a restarted daemon.
                self.missed += max(0, message.seq - previous[0].seq - 1)
            self.force_window.add(now_s, force_norm(message.force))
        self.latest[topic] = (message, now_s)

    def snapshot(self, now_s: float) -> CellSnapshot:
        def latest(
            topic: str, message_type: type[MessageT]
        ) -> tuple[MessageT | None, float | None]:
            entry = self.latest.get(topic)
            if entry is None or not isinstance(entry[0], message_type):
                return None, None
            return entry[0], now_s - entry[1]

        status, status_age_s = latest("status", Status)
        compensated, compensated_age_s = latest("compensated", WrenchSample)
        raw, raw_age_s = latest("raw", WrenchSample)
        pose, pose_age_s = latest("pose", SensorPose)
        return CellSnapshot(
            name=self.name,
            alive=self.alive,
            gone_for_s=now_s - self.alive_changed_s if self.alive is False else None,
            status=status,
            status_age_s=status_age_s,
            compensated=compensated,
            compensated_age_s=compensated_age_s,
            force_range_N=self.force_window.value_range(now_s),
            raw=raw,
            raw_age_s=raw_age_s,
            pose=pose,
            pose_age_s=pose_age_s,
            received_hz={name: window.rate_hz(now_s) for name, window in self.received.items()},
            missed=self.missed,
            undecodable=self.undecodable,
            last_error=self.last_error,
        )


def _split_key(key_expr: str) -> tuple[str, str] | None:
    """``ftbridge/<cell>/<rest>`` -> ``(cell, rest)``; None for any other key."""
    root, _, remainder = key_expr.partition("/")
    cell, _, rest = remainder.partition("/")
    return (cell, rest) if root == "ftbridge" and cell and rest else None


class MonitorModel:
    """Per-cell state fed by the zenoh callbacks; thread-safe, with the time passed in.

    Every method takes ``now_s``, seconds on the monotonic clock, so the model runs the same
    from zenoh's threads (``time.monotonic()``) and from a test's hand-picked times.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cells: dict[str, _CellState] = {}

    def receive(self, key_expr: str, encoding: str, payload: bytes, now_s: float) -> None:
        """Take one sample of a :data:`TOPICS` key; other keys are ignored. An undecodable
        payload counts as received and as undecodable."""
        parts = _split_key(key_expr)
        if parts is None or parts[1] not in TOPICS:
            return
        cell_name, key = parts
        topic, message_type = TOPICS[key]
        message: Message | None = None
        error: str | None = None
        try:
            message = decode_sample(message_type, encoding, payload)
        except MessageDecodeError as err:
            error = f"{key}: {err}"
        with self._lock:
            cell = self._cell(cell_name)
            cell.received[topic].add(now_s)
            if message is not None:
                cell.store(topic, message, now_s)
            else:
                cell.undecodable += 1
                cell.last_error = error

    def set_alive(self, key_expr: str, alive: bool, now_s: float) -> None:
        """A liveliness token ``ftbridge/<cell>/alive`` appeared (True) or went (False)."""
        parts = _split_key(key_expr)
        if parts is None:
            return
        with self._lock:
            cell = self._cell(parts[0])
            if cell.alive is not alive:
                cell.alive, cell.alive_changed_s = alive, now_s

    def cells(self, now_s: float) -> tuple[CellSnapshot, ...]:
        """Every cell heard of so far, by name."""
        with self._lock:
            return tuple(self._cells[name].snapshot(now_s) for name in sorted(self._cells))

    def _cell(self, name: str) -> _CellState:
        cell = self._cells.get(name)
        if cell is None:
            cell = self._cells[name] = _CellState(name)
        return cell


# --- view ------------------------------------------------------------------------------


def render(snapshot: MonitorSnapshot, width: int) -> list[str]:
    """A frame as text lines, each at most ``width`` characters.

    Raises
    ------
    ValueError
        If ``width`` is less than 1.
    """
    if width < 1:
        raise ValueError(f"width must be at least 1, got {width!r}")
    count = len(snapshot.cells)
    lines = [
        f"ftbridge monitor  {snapshot.key}  via {', '.join(snapshot.connect)}  "
        f"{count} cell{'' if count == 1 else 's'}  {snapshot.utc:%Y-%m-%d %H:%M:%S}Z"
    ]
    if not snapshot.cells:
        lines += ["", f"no cell heard yet on {snapshot.key}: is a daemon running and reachable?"]
    for cell in snapshot.cells:
        lines.append("")
        lines.extend(_cell_lines(cell))
    return [line[:width] for line in lines]


def _number(value: float | None, spec: str) -> str:
    """``value`` formatted by ``spec``, or ``--`` right-aligned to the same width."""
    if value is None:
        return "--".rjust(len(format(0.0, spec)))
    return format(value, spec)


def _vector(values: Sequence[float], spec: str) -> str:
    return "[" + " ".join(format(v, spec) for v in values) + " ]"


def _flags(flags: Iterable[int]) -> str:
    return ", ".join(sorted(Flag(flag).name.lower() for flag in flags)) or "none"


def _source(source: int) -> str:
    return PoseSource(source).name.lower()


def _age_note(age_s: float | None) -> str:
    return f"  NO DATA for {age_s:.1f} s" if age_s is not None and age_s > SAMPLE_STALE_S else ""


def _cell_lines(cell: CellSnapshot) -> list[str]:
    if cell.alive is None:
        presence = "NO TOKEN"
    elif cell.alive:
        presence = "ALIVE"
    else:
        presence = f"GONE for {cell.gone_for_s or 0.0:.1f} s"
    status = cell.status
    head = f"{cell.name}  {presence}"
    if status is not None:
        head += (
            f"  daemon {status.state}  pose {_source(status.pose_source)}  "
            f"calibration {status.calibration_id or '-'}  filter {status.filter_id or '-'}"
        )
    lines = [head]
    lines.extend(_status_lines(cell))
    hz = cell.received_hz
    lines.append(
        "  received     "
        + "  ".join(f"{name} {_number(hz.get(name), '.1f')} Hz" for name, _ in TOPICS.values())
    )
    lines.extend(_wrench_lines(cell))
    if cell.undecodable:
        lines.append(f"  undecodable  {cell.undecodable} payloads, last: {cell.last_error}")
    return lines


def _status_lines(cell: CellSnapshot) -> list[str]:
    status, age_s = cell.status, cell.status_age_s
    if status is None or age_s is None:
        return ["  status       none received yet"]
    stale = "  STALE" if age_s > STATUS_STALE_S else ""
    lines = [
        f"  status       last {age_s:.1f} s ago{stale}",
        f"  {'stream':<12} {'state':<12} {'rate Hz':>8} {'age s':>8} {'gaps':>8} "
        f"{'dropped':>8} {'malformed':>10}",
    ]
    for stream in status.streams:
        lines.append(
            f"  {stream.name:<12} {stream.state:<12} {stream.rate_hz:8.1f} "
            f"{_number(stream.age_s if stream.HasField('age_s') else None, '8.3f')} "
            f"{stream.gaps:8d} {stream.dropped:8d} "
            f"{stream.malformed:10d}"
        )
        if stream.HasField("last_error") and stream.last_error:
            lines.append(f"    {stream.name} last error: {stream.last_error}")
    if status.HasField("pipeline"):
        counts = status.pipeline
        lines.append(
            f"  pipeline     processed {counts.processed}  published {counts.published}  "
            f"stale {counts.pose_stale}  robot {counts.robot_pose}  input gaps "
            f"{counts.input_gaps}  saturated {counts.sensor_saturated}  fault "
            f"{counts.sensor_fault}  clock steps {counts.clock_steps}"
        )
    if not status.HasField("recorder"):
        lines.append("  recorder     not reported")
    else:
        recorder = status.recorder
        lines.append(
            f"  recorder     {recorder.state}  written {recorder.written}  dropped "
            f"{recorder.dropped}  files {recorder.files}  {recorder.bytes_written / 1e6:.1f} MB"
            + (f"  {recorder.file}" if recorder.file else "")
        )
        if recorder.error:
            lines.append(f"    recorder error: {recorder.error}")
    return lines


def _wrench_lines(cell: CellSnapshot) -> list[str]:
    compensated = cell.compensated
    if compensated is None:
        lines = ["  compensated  none received yet"]
    else:
        window = ""
        if cell.force_range_N is not None:
            low, high = cell.force_range_N
            window = f"  (last {RANGE_WINDOW_S:.0f} s: {low:.3f} .. {high:.3f} N)"
        lines = [
            f"  compensated  |F| {force_norm(compensated.force):9.3f} N{window}"
            f"{_age_note(cell.compensated_age_s)}",
            f"               F {_vector(compensated.force, '+9.3f')} N",
            f"               T {_vector(compensated.torque, '+9.4f')} N*m",
            f"               seq {compensated.seq}, {cell.missed} missed, "
            f"pose source {_source(compensated.pose_source)}",
            f"               flags {_flags(compensated.flags)}",
        ]
    raw = cell.raw
    lines.append(
        "  raw          none received yet"
        if raw is None
        else f"  raw          |F| {force_norm(raw.force):9.3f} N{_age_note(cell.raw_age_s)}"
    )
    pose = cell.pose
    lines.append(
        "  pose         none received yet"
        if pose is None
        else f"  pose         {_source(pose.source)} {_vector(pose.position, '+7.3f')} m, "
        f"flags {_flags(pose.flags)}{_age_note(cell.pose_age_s)}"
    )
    return lines


# --- the command -----------------------------------------------------------------------


def _check_arguments(cell: str, connect: Sequence[str], duration_s: float | None) -> None:
    if cell != "*":
        try:
            CellConfig(name=cell)
        except ValueError as err:
            raise ConfigError(f"--cell {cell!r}: {err}, or '*' for every cell") from None
    if not connect or not all(isinstance(e, str) and e for e in connect):
        raise ConfigError(f"--connect: need at least one zenoh endpoint, got {connect!r}")
    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration_s!r}")


def _frame_times(start_s: float, interval_s: float, end_s: float | None) -> Iterator[float]:
    """Frame deadlines ``start + k * interval`` (no drift), and ``end`` itself last."""
    for k in itertools.count(1):
        frame_s = start_s + k * interval_s
        if end_s is not None and frame_s >= end_s:
            yield end_s
            return
        yield frame_s


def _subscribe(session: Any, cell: str, model: MonitorModel) -> None:
    """Feed the model from the cell's topics and liveliness tokens (kept until close)."""

    def on_sample(sample: Any) -> None:
        model.receive(
            str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(), time.monotonic()
        )

    def on_token(sample: Any) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        model.set_alive(str(sample.key_expr), alive, time.monotonic())

    for key in TOPICS:
        session.declare_subscriber(cell_key(cell, key), on_sample)
    # history=True delivers the tokens present now through the same callback, ahead of
    # later changes: the initial liveliness query, without a race against a withdrawal.
    session.liveliness().declare_subscriber(cell_key(cell, TOKEN_ALIVE), on_token, history=True)


def _write_frame(out: TextIO, lines: list[str], plain: bool) -> None:
    if plain:
        out.write("\n".join(lines) + "\n\n")
    else:
        # Overwrite in place (home, erase each line's rest, erase below): no flicker.
        out.write(_HOME + "".join(line + _ERASE_LINE + "\n" for line in lines) + _ERASE_BELOW)
    out.flush()


def _draw_frames(
    model: MonitorModel,
    key: str,
    connect: tuple[str, ...],
    interval_s: float,
    duration_s: float | None,
    plain: bool,
    out: TextIO,
) -> None:
    """Draw the model every ``interval_s`` until ``duration_s`` has passed (or forever)."""
    start_s = time.monotonic()
    end_s = None if duration_s is None else start_s + duration_s
    if not plain:
        out.write(_CLEAR)
    for frame_s in _frame_times(start_s, interval_s, end_s):
        time.sleep(max(0.0, frame_s - time.monotonic()))
        snapshot = MonitorSnapshot(key, connect, datetime.now(UTC), model.cells(time.monotonic()))
        if plain:
            lines = render(snapshot, PLAIN_WIDTH)
        else:
            size = shutil.get_terminal_size()
            lines = _fit_height(render(snapshot, size.columns), size.lines)
        _write_frame(out, lines, plain)


def _fit_height(lines: list[str], rows: int) -> list[str]:
    """Lines that fit ``rows - 1`` terminal rows (a full screen would scroll)."""
    if len(lines) < rows:
        return lines
    kept = max(1, rows - 2)
    return [
        *lines[:kept],
        f"... {len(lines) - kept} more lines: enlarge the terminal or use --cell",
    ]


def run_monitor(
    *,
    cell: str,
    connect: list[str],
    duration_s: float | None,
    plain: bool,
    out: TextIO,
    once: bool = False,
) -> int:
    """Watch cells' daemons over zenoh and draw what they publish until Ctrl-C or the end.

    Parameters
    ----------
    cell : str
        The cell to watch, or ``"*"`` for every cell.
    connect : list of str
        Zenoh endpoints to connect to (a daemon's listen endpoint or a router).
    duration_s : float or None
        Stop after this many seconds; None: run until Ctrl-C (or :data:`ONCE_LISTEN_S` with
        ``once``).
    plain : bool
        One full frame per second without escapes, lines cut at :data:`PLAIN_WIDTH`;
        otherwise redrawn in place with ANSI escapes five times a second, fitted to the
        terminal.
    out : text stream
        Where frames are written (``sys.stdout``).
    once : bool
        Listen for ``duration_s`` and write one plain frame at the end.

    Returns
    -------
    int
        0 if at least one cell was heard of, 1 otherwise (exit code for scripts).

    Raises
    ------
    ConfigError
        For a bad argument, or when the zenoh session cannot be opened.
    """
    _check_arguments(cell, connect, duration_s)
    if once:
        plain = True
        duration_s = ONCE_LISTEN_S if duration_s is None else duration_s
        interval_s = duration_s  # the first frame is the last
    else:
        interval_s = PLAIN_INTERVAL_S if plain else ANSI_INTERVAL_S
    model = MonitorModel()
    try:
        session = open_session(
            {"connect": {"endpoints": list(connect)}, "listen": {"endpoints": []}}
        )
    except KeyboardInterrupt:
        return 1  # Ctrl-C while connecting: nothing heard
    try:
        _subscribe(session, cell, model)
        _draw_frames(model, cell_prefix(cell), tuple(connect), interval_s, duration_s, plain, out)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()  # type: ignore[no-untyped-call]
    return 0 if model.cells(time.monotonic()) else 1
