"""What the demo's zenoh subscriber receives, kept as growing series, and its service calls."""

from __future__ import annotations

import json
import threading
from array import array
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.demo.plan import DemoError
from ftbridge.daemon.wire.messages import (
    Flag,
    MessageDecodeError,
    PayloadEncoding,
    SensorPose,
    WrenchSample,
    decode,
)
from ftbridge.daemon.wire.topics import SERVICE_CALIBRATION, cell_prefix, service_key

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

SERVICE_TIMEOUT_S = 5.0


#: Bits of :attr:`Series.flags`.
STALE_POSE = 1
TIME_UNCERTAIN = 2


def flag_bits(flags: Collection[int]) -> int:
    """The :attr:`Series.flags` bits of a message's flags."""
    return (STALE_POSE if Flag.POSE_STALE in flags else 0) | (
        TIME_UNCERTAIN if Flag.TIME_UNCERTAIN in flags else 0
    )


@dataclass(frozen=True)
class Series:
    """Samples of one topic, in ``seq`` order: ``seq``, ``t_ns``, ``values`` and ``flags``."""

    seq: IntArray
    t_ns: IntArray
    values: FloatArray
    flags: NDArray[np.uint8]

    def __len__(self) -> int:
        return int(self.seq.size)

    def t_s(self, origin_s: float) -> FloatArray:
        """Sample times on the scenario's clock."""
        return np.asarray(self.t_ns * 1e-9 - origin_s, dtype=np.float64)

    def where(self, keep: BoolArray) -> Series:
        """The samples where ``keep`` holds."""
        return Series(self.seq[keep], self.t_ns[keep], self.values[keep], self.flags[keep])

    @property
    def stale(self) -> BoolArray:
        """Samples the daemon computed with a stale pose."""
        return np.asarray((self.flags & STALE_POSE) != 0)

    @property
    def time_uncertain(self) -> BoolArray:
        """Samples timed by a clock model that had not settled (``t_ns`` may be off)."""
        return np.asarray((self.flags & TIME_UNCERTAIN) != 0)


class Stream:
    """One topic's samples as flat arrays, appended by zenoh's callback threads.

    Parameters
    ----------
    width : int
        Values per sample (6 for a wrench, 7 for a pose: position and quaternion).
    """

    def __init__(self, width: int) -> None:
        self._width = width
        self._lock = threading.Lock()
        self._seq: array[int] = array("q")
        self._t_ns: array[int] = array("q")
        self._values: array[float] = array("d")
        self._flags: array[int] = array("B")
        self.decode_errors = 0

    def append(self, seq: int, t_ns: int, values: tuple[float, ...], flags: int) -> None:
        """Add one sample."""
        with self._lock:
            self._seq.append(seq)
            self._t_ns.append(t_ns)
            self._values.extend(values)
            self._flags.append(flags)

    def __len__(self) -> int:
        with self._lock:
            return len(self._seq)

    def latest(self) -> tuple[int, tuple[float, ...]] | None:
        """``t_ns`` and values of the last sample received, if any."""
        with self._lock:
            if not self._seq:
                return None
            return self._t_ns[-1], tuple(self._values[-self._width :])

    def snapshot(self, start: int = 0) -> Series:
        """Samples ``start:`` received so far, sorted by ``seq``; a repeated or
        out-of-order stamp is dropped, so ``seq`` and ``t_ns`` ascend strictly."""
        with self._lock:
            seq = np.array(self._seq[start:], dtype=np.int64)
            t_ns = np.array(self._t_ns[start:], dtype=np.int64)
            values = np.array(self._values[start * self._width :], dtype=np.float64)
            flags = np.array(self._flags[start:], dtype=np.uint8)
        order = np.argsort(seq, kind="stable")
        seq, t_ns, flags = seq[order], t_ns[order], flags[order]
        values = values.reshape(-1, self._width)[order]
        keep = np.ones(seq.size, dtype=bool)
        # keep sample k when it is later than every kept one before it, in seq and in time
        keep[1:] = (np.diff(seq) > 0) & (t_ns[1:] > np.maximum.accumulate(t_ns)[:-1])
        return Series(seq[keep], t_ns[keep], values[keep], flags[keep])


class Subscriptions:
    """The demo's zenoh subscribers to one cell's raw and compensated wrench and pose.

    Parameters
    ----------
    session : zenoh.Session
    cell : str
    encoding : {"protobuf", "json"}
    """

    def __init__(self, session: zenoh.Session, cell: str, encoding: PayloadEncoding) -> None:
        self.raw = Stream(6)
        self.compensated = Stream(6)
        self.pose = Stream(7)
        #: Every compensated sample as received, flags and pose age included (the summary
        #: judges them against the virtual cell's truth).
        self.compensated_samples: list[WrenchSample] = []
        self._encoding: PayloadEncoding = encoding
        prefix = cell_prefix(cell)
        self._subscribers = [
            session.declare_subscriber(f"{prefix}/wrench/raw", self._wrench_handler(self.raw)),
            session.declare_subscriber(
                f"{prefix}/wrench/compensated",
                self._wrench_handler(self.compensated, self.compensated_samples),
            ),
            session.declare_subscriber(f"{prefix}/pose/sensor", self._on_pose),
        ]

    def _wrench_handler(
        self, stream: Stream, keep: list[WrenchSample] | None = None
    ) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                w = decode(WrenchSample, sample.payload.to_bytes(), self._encoding, strict=True)
            except MessageDecodeError:
                stream.decode_errors += 1
                return
            stream.append(w.seq, w.t_ns, (*w.force, *w.torque), flag_bits(w.flags))
            if keep is not None:
                keep.append(w)  # list.append is atomic: zenoh's threads may call at once

        return on_sample

    def _on_pose(self, sample: zenoh.Sample) -> None:
        try:
            p = decode(SensorPose, sample.payload.to_bytes(), self._encoding, strict=True)
        except MessageDecodeError:
            self.pose.decode_errors += 1
            return
        self.pose.append(p.seq, p.t_ns, (*p.position, *p.quaternion_wxyz), flag_bits(p.flags))

    @property
    def decode_errors(self) -> int:
        """Payloads that did not decode, over all topics."""
        return sum(s.decode_errors for s in (self.raw, self.compensated, self.pose))

    def close(self) -> None:
        """Undeclare the subscribers (idempotent)."""
        while self._subscribers:
            self._subscribers.pop().undeclare()  # type: ignore[no-untyped-call]


def query_json(session: zenoh.Session, key: str, request: dict[str, Any] | None) -> Any:
    """Ask a daemon service; its JSON reply.

    Raises
    ------
    DemoError
        On an error reply or none at all.
    """
    payload = json.dumps(request).encode() if request is not None else None
    for reply in session.get(key, payload=payload, timeout=SERVICE_TIMEOUT_S):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        if reply.err is not None:
            raise DemoError(f"{key} refused: {reply.err.payload.to_string()}")
    raise DemoError(f"{key}: no reply within {SERVICE_TIMEOUT_S:g} s")


def put_calibration(session: zenoh.Session, cell: str, calibration: Calibration) -> Calibration:
    """Replace the daemon's calibration with ``srv/calibration`` (its version checked)."""
    key = service_key(cell, SERVICE_CALIBRATION)
    current = query_json(session, key, None).get("calibration")
    version = current["version"] if current else 0
    reply = query_json(session, key, {"set": calibration.content(), "expected_version": version})
    return Calibration.from_json(reply["calibration"])
