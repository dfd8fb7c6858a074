"""A datagram fault injector below the device: loss, duplication, reordering, corruption,
truncation.

An emulator passes each datagram it is about to send through :meth:`DatagramFaults.apply`,
which returns what actually goes on the wire (nothing, the datagram, the datagram twice,
or the datagram held back and sent after the next one), with every fault counted, so a
test can set what was injected against what the daemon detected. Seeded: the same seed and
the same traffic give the same faults.

Spec strings, as ``ftbridge sim --fault`` takes them (probabilities per datagram)::

    netft:loss=0.01,duplicate=0.005,reorder=0.005,corrupt=0.002,truncate=0.002
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, fields

import numpy as np

#: The streams a fault spec may name (the UDP emulators).
FAULT_STREAMS = ("netft", "egm")


@dataclass(frozen=True)
class FaultRates:
    """Probability of each fault per datagram (each in [0, 1); together at most 1)."""

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    truncate: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (math.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"{f.name} must be a probability in [0, 1), got {value!r}")
        if self.total() > 1.0:
            raise ValueError(f"the fault probabilities add up to {self.total():g}, more than 1")

    def total(self) -> float:
        """The probability that a datagram meets any fault."""
        return float(sum(getattr(self, f.name) for f in fields(self)))


def parse_fault_spec(spec: str) -> tuple[str, FaultRates]:
    """``"netft:loss=0.01,duplicate=0.005"`` -> ``("netft", FaultRates(...))``.

    Raises
    ------
    ValueError
        Naming the stream or the key that is wrong.
    """
    stream, sep, body = spec.partition(":")
    if not sep or stream not in FAULT_STREAMS:
        raise ValueError(
            f"{spec!r}: expected STREAM:KIND=P,... with STREAM one of {', '.join(FAULT_STREAMS)}"
        )
    kinds = {f.name for f in fields(FaultRates)}
    rates: dict[str, float] = {}
    for item in filter(None, body.split(",")):
        key, eq, value = item.partition("=")
        if not eq or key not in kinds:
            raise ValueError(f"{spec!r}: {item!r} is not KIND=P with KIND one of {sorted(kinds)}")
        try:
            rates[key] = float(value)
        except ValueError:
            raise ValueError(f"{spec!r}: {key}={value!r} is not a number") from None
    return stream, FaultRates(**rates)


@dataclass
class FaultCounts:
    """What was injected, per kind, and how many datagrams went through."""

    datagrams: int = 0
    loss: int = 0
    duplicate: int = 0
    reorder: int = 0
    corrupt: int = 0
    truncate: int = 0


class DatagramFaults:
    """Apply :class:`FaultRates` to a stream of datagrams (thread-safe).

    Parameters
    ----------
    rates : FaultRates
    seed : int
    """

    def __init__(self, rates: FaultRates, seed: int) -> None:
        self.rates = rates
        self._rng = np.random.default_rng(seed)
        self._held: bytes | None = None
        self._lock = threading.Lock()
        self._counts = FaultCounts()
        # Cumulative thresholds of one uniform draw per datagram.
        order = ("loss", "duplicate", "reorder", "corrupt", "truncate")
        self._kinds = order
        self._edges = np.cumsum([getattr(rates, k) for k in order])

    def counts(self) -> FaultCounts:
        """A copy of the counters."""
        with self._lock:
            return FaultCounts(**vars(self._counts))

    def apply(self, datagram: bytes) -> list[bytes]:
        """What goes on the wire instead of ``datagram``, in order.

        A datagram held back for reordering goes out right after the next one, which meets
        no fault itself: every injected fault stays one the receiver can tell apart.
        """
        with self._lock:
            self._counts.datagrams += 1
            if self._held is not None:
                held, self._held = self._held, None
                return [datagram, held]
            kind = self._draw()
            if kind == "truncate" and len(datagram) < 2:
                kind = None
            if kind is not None:
                setattr(self._counts, kind, getattr(self._counts, kind) + 1)
            if kind == "loss":
                return []
            if kind == "duplicate":
                return [datagram, datagram]
            if kind == "reorder":
                self._held = datagram
                return []
            if kind == "corrupt":
                return [self._corrupted(datagram)]
            if kind == "truncate":
                return [datagram[: int(self._rng.integers(1, len(datagram)))]]
            return [datagram]

    def _draw(self) -> str | None:
        u = float(self._rng.random())
        k = int(np.searchsorted(self._edges, u, side="right"))
        return self._kinds[k] if k < len(self._kinds) else None

    def _corrupted(self, datagram: bytes) -> bytes:
        data = bytearray(datagram)
        i = int(self._rng.integers(0, len(data)))
        data[i] ^= 1 << int(self._rng.integers(0, 8))  # one bit flipped
        return bytes(data)
