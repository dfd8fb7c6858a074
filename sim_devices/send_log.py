"""When the emulated Net F/T sent each RDT record: the other half of a per-sample latency.

The RDT wire format has no room for a time stamp, and none is added. Instead the emulator,
when asked (``ftbridge sim --send-log PATH``), notes ``time.monotonic_ns()`` right before
each datagram goes to ``sendto`` and keeps the datagram; at the end the datagrams are
decoded with the shared codec and written as one ``.npz`` file of three equal-length
arrays, one entry per record:

- ``ft_sequence`` (uint32): the record's ``ft_sequence``, as on the wire;
- ``rdt_sequence`` (uint32): its ``rdt_sequence``;
- ``send_ns`` (int64): CLOCK_MONOTONIC just before its datagram was sent (all records of a
  buffered datagram share it).

The daemon publishes each compensated wrench with the sensor's counter (``sensor_seq`` =
``ft_sequence``), and a subscriber on the same host notes its own receive time on the same
clock (CLOCK_MONOTONIC is host-wide on Linux), so joining on ``ft_sequence`` gives the
latency of every sample from the sensor's send to the subscriber's receive.

Recording costs one clock read and one list append per datagram (the decoding happens in
:meth:`RdtSendLog.write`), so logging does not slow the emulator at 7000 Hz. The log is
held in memory until written, about 0.1 kB per datagram (some 50 MB a minute at 7000 Hz
real-time): it is meant for benchmark runs of minutes, not for a sim left running.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ftbridge.drivers.netft_codec import SEQUENCE_MODULUS, decode_rdt_datagram
from ftbridge.sim_devices.world import World

if TYPE_CHECKING:
    from ftbridge.sim_devices.netft_emulator import NetFtEmulatorConfig


class RdtSendLog:
    """Send times of the datagrams an emulator sent, in order (thread-safe appends)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._send_ns: list[int] = []
        self._datagrams: list[bytes] = []

    def __len__(self) -> int:
        """Datagrams logged so far."""
        return len(self._send_ns)

    def stamp(self, datagram: bytes) -> None:
        """Note that ``datagram`` is being sent now (call right before ``sendto``)."""
        now = time.monotonic_ns()
        with self._lock:
            self._send_ns.append(now)
            self._datagrams.append(datagram)

    def records(self) -> dict[str, np.ndarray]:
        """``ft_sequence``, ``rdt_sequence`` and ``send_ns``, one entry per record sent."""
        with self._lock:
            send_ns, datagrams = list(self._send_ns), list(self._datagrams)
        ft: list[int] = []
        rdt: list[int] = []
        times: list[int] = []
        for sent, datagram in zip(send_ns, datagrams, strict=True):
            for record in decode_rdt_datagram(datagram):
                ft.append(record.ft_sequence)
                rdt.append(record.rdt_sequence)
                times.append(sent)
        return {
            "ft_sequence": np.asarray(ft, dtype=np.uint32),
            "rdt_sequence": np.asarray(rdt, dtype=np.uint32),
            "send_ns": np.asarray(times, dtype=np.int64),
        }

    def write(self, path: Path) -> int:
        """Write :meth:`records` to ``path`` (``.npz``); returns the number of records."""
        records = self.records()
        with path.open("wb") as file:
            np.savez(
                file,
                ft_sequence=records["ft_sequence"],
                rdt_sequence=records["rdt_sequence"],
                send_ns=records["send_ns"],
            )
        return int(records["send_ns"].size)


def write_truth_log(
    log: RdtSendLog, world: World, config: NetFtEmulatorConfig, power_up_s: float, path: Path
) -> int:
    """Write the true load at every RDT record sent to ``path`` (``.npz``).

    One entry per record, in the order sent: ``ft_sequence`` (uint32, as on the wire),
    ``t_ns`` (int64, when the sensor sampled it, CLOCK_MONOTONIC: what a daemon's ``t_ns``
    estimates), and the load then in the sensor frame, split by cause
    (:meth:`~ftbridge.sim_devices.world.World.load_truth`): ``gravity``, ``inertial``,
    ``external`` (float64, (N, 6), N and N*m) and ``angular_speed_rad_s`` (N,). A perfect
    compensation publishes ``inertial + external`` for the record of the same
    ``ft_sequence``.

    Parameters
    ----------
    log : RdtSendLog
        The records the emulator sent.
    world : World
        The world it serves.
    config : NetFtEmulatorConfig
        The emulator's: its internal rate and first ``ft_sequence``.
    power_up_s : float
        Host monotonic time of the first ``ft_sequence`` (the emulator's ``power_up_s``).

    Returns
    -------
    int
        Records written.
    """
    ft = log.records()["ft_sequence"].astype(np.int64)
    # unwrapped along the order sent: every step moves forward by less than half the wrap
    steps = np.diff(ft) % SEQUENCE_MODULUS
    unwrapped = ft[:1] + np.concatenate([np.zeros(min(ft.size, 1), np.int64), np.cumsum(steps)])
    # t = t_power_up + (f - f0) / internal_rate
    t_s = power_up_s + (unwrapped - config.initial_ft_sequence) / config.internal_rate_hz
    truth = world.load_truth(t_s - world.start_s)
    with path.open("wb") as file:
        np.savez(
            file,
            ft_sequence=ft.astype(np.uint32),
            t_ns=np.round(t_s * 1e9).astype(np.int64),
            gravity=truth.gravity,
            inertial=truth.inertial,
            external=truth.external,
            angular_speed_rad_s=truth.angular_speed_rad_s,
        )
    return int(ft.size)


def read_send_log(path: Path) -> dict[str, np.ndarray]:
    """The arrays a :meth:`RdtSendLog.write` file holds.

    Raises
    ------
    ValueError
        If the file lacks one of the three arrays or their lengths differ.
    """
    with np.load(path) as data:
        try:
            arrays = {name: data[name] for name in ("ft_sequence", "rdt_sequence", "send_ns")}
        except KeyError as err:
            raise ValueError(f"{path}: not a send log ({err})") from None
    if len({a.size for a in arrays.values()}) != 1:
        raise ValueError(f"{path}: the send log's arrays differ in length")
    return arrays


def join_latencies(
    sent_ft_sequence: np.ndarray,
    send_ns: np.ndarray,
    received_ft_sequence: np.ndarray,
    receive_ns: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample latency: each sent record matched with its first receipt.

    Parameters
    ----------
    sent_ft_sequence, send_ns : ndarray, shape (N,)
        The records sent (:meth:`RdtSendLog.records`); ``ft_sequence`` unique.
    received_ft_sequence, receive_ns : ndarray, shape (M,)
        What a subscriber received: the sensor counter of each sample and its receive
        time on the same clock.

    Returns
    -------
    received : ndarray of bool, shape (N,)
        Whether each sent record was received.
    latency_ns : ndarray of int64, shape (N,)
        ``receive_ns - send_ns`` for received records, -1 elsewhere.
    """
    sent = np.asarray(sent_ft_sequence, dtype=np.int64)
    if np.unique(sent).size != sent.size:
        raise ValueError("sent ft_sequence values must be unique (the counter wrapped?)")
    got = np.asarray(received_ft_sequence, dtype=np.int64)
    got_ns = np.asarray(receive_ns, dtype=np.int64)
    # First receipt of every sequence: sort by (sequence, time), keep the first of each run.
    order = np.lexsort((got_ns, got))
    got, got_ns = got[order], got_ns[order]
    first = np.ones(got.size, dtype=bool)
    first[1:] = got[1:] != got[:-1]
    got, got_ns = got[first], got_ns[first]
    position = np.searchsorted(got, sent)
    inside = position < got.size
    received = np.zeros(sent.size, dtype=bool)
    received[inside] = got[position[inside]] == sent[inside]
    latency = np.full(sent.size, -1, dtype=np.int64)
    latency[received] = got_ns[position[received]] - np.asarray(send_ns, dtype=np.int64)[received]
    return received, latency
