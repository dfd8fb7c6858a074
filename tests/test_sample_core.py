"""The compiled per-sample core against the Python path it twins (``ftbridge.sample_core``).

Both cores run on the same inputs -- seeded random ones with the edge values, and the
virtual cell's streams through the whole pipeline with saturated and faulted status words,
lost samples, a tracker that stops (stale poses) and a NaN -- and must give the same
results: every published message byte for byte, every float bit for bit. Equal bits, not a
tolerance: the C code does the reference's operations in its order on IEEE doubles, built
without fused multiply-add (``pyproject.toml``), so there is no rounding to allow for.
"""

from __future__ import annotations

import errno
import functools
import math
import select
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from driver_streams import BOOT_NS, driver_samples, truth_calibration

from ftbridge import sample_core
from ftbridge.daemon.config import Config
from ftbridge.daemon.runtime import sync
from ftbridge.daemon.runtime.clock import ClockConfig, StreamClock, stream_clock
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.run_command import pipeline_settings
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.wire.messages import Flag, Message, PoseSource, WrenchSample
from ftbridge.drivers import udp_socket
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.netft import NetFtReading
from ftbridge.drivers.netft_codec import (
    RDT_RECORD,
    ForceUnit,
    RdtRecord,
    RdtScaling,
    TorqueUnit,
    counts_to_si,
    decode_rdt_datagram,
)
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.kalman import KalmanParams, WrenchKalmanFilter
from ftbridge.estimator.payload import PayloadParams
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

pytestmark = [
    pytest.mark.offline,
    pytest.mark.skipif(not sample_core.available(), reason=sample_core.UNAVAILABLE_REASON),
]

NS_PER_S = 1_000_000_000
CORES: tuple[sample_core.CoreName, ...] = ("python", "compiled")


def _built(name: sample_core.CoreName, build: Callable[[], Any]) -> Any:
    with sample_core.using(name):
        return build()


def _core() -> Any:
    with sample_core.using("compiled"):
        core = sample_core.compiled()
    assert core is not None
    return core


def test_without_the_extension_the_python_path_runs_and_says_why() -> None:
    # a process in which the compiled module cannot be imported, as on a machine without
    # a C compiler (the build leaves it out)
    script = (
        "import sys; sys.modules['ftbridge._sample_core'] = None\n"
        "from ftbridge import sample_core\n"
        "from ftbridge.estimator.kalman import KalmanParams, WrenchKalmanFilter\n"
        "assert sample_core.compiled() is None and not sample_core.available()\n"
        "f = WrenchKalmanFilter(KalmanParams(), steady_state=True)\n"
        "f.step([1.0] * 6, 0); print(f.step([2.0] * 6, 1_000_000).tolist())\n"
        "print(sample_core.describe())\n"
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=60
    )
    values, line = done.stdout.splitlines()
    assert line.startswith("compiled core unavailable: ModuleNotFoundError")
    assert line.endswith("the Python path runs")
    with sample_core.using("compiled"):
        compiled = WrenchKalmanFilter(KalmanParams(), steady_state=True)
    compiled.step([1.0] * 6, 0)
    assert values == str(compiled.step([2.0] * 6, 1_000_000).tolist())


def test_the_choice_is_made_when_an_object_is_built() -> None:
    with sample_core.using("python"):
        assert sample_core.compiled() is None
        assert sample_core.active() == "python"
        python_filter = WrenchKalmanFilter(KalmanParams(), steady_state=True)
    with sample_core.using("compiled"):
        compiled_filter = WrenchKalmanFilter(KalmanParams(), steady_state=True)
    assert python_filter._core_step is None
    assert compiled_filter._core_step is not None


# --- the Kalman step --------------------------------------------------------------------


def _stream(rng: np.random.Generator, n: int) -> list[tuple[Any, int | None]]:
    """Wrenches with device times: mostly one period apart, some lost samples, a clock that
    goes back, samples without a time, and inputs of other kinds (lists, ints, float32)."""
    t = 10_000_000_000
    out: list[tuple[Any, int | None]] = []
    for k in range(n):
        roll = rng.random()
        t += 1_000_000 if roll < 0.85 else int(rng.integers(2, 40)) * 1_000_000
        if roll > 0.98:
            t -= 5_000_000  # back: the reference predicts one period
        z: Any = rng.normal(0.0, 5.0, 6)
        if k % 17 == 3:
            z = z.tolist()
        elif k % 23 == 5:
            z = [int(v) for v in rng.integers(-9, 9, 6)]
        elif k % 29 == 7:
            z = z.astype(np.float32)
        out.append((z, None if k % 31 == 11 else t))
    return out


@pytest.mark.parametrize("steady_state", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kalman_steps_are_bit_for_bit_those_of_the_python_path(
    seed: int, steady_state: bool
) -> None:
    filters = [
        _built(name, lambda: WrenchKalmanFilter(KalmanParams(), steady_state=steady_state))
        for name in CORES
    ]
    for z, t_ns in _stream(np.random.default_rng(seed), 3000):
        a, b = (f.step(z, t_ns) for f in filters)
        assert a.tobytes() == b.tobytes()
    assert filters[0].state.tobytes() == filters[1].state.tobytes()


@pytest.mark.parametrize(
    "bad",
    [
        [1.0, 2.0, math.nan, 4.0, 5.0, 6.0],
        np.array([1.0, 2.0, 3.0, math.inf, 5.0, 6.0]),
        np.full(6, 1e308),  # each finite, their sum not: refused as by the reference
        np.zeros(5),
        np.zeros((2, 3)),
    ],
)
def test_a_refused_input_raises_the_same_error_and_leaves_the_state(bad: Any) -> None:
    filters = [
        _built(name, lambda: WrenchKalmanFilter(KalmanParams(), steady_state=True))
        for name in CORES
    ]
    errors = []
    for f in filters:
        f.step(np.arange(6.0), 1_000_000)
        f.step(np.arange(6.0) + 1.0, 2_000_000)
        before = f.state.tobytes()
        with pytest.raises(ValueError, match="z must") as caught:
            f.step(bad, 3_000_000)
        errors.append(str(caught.value))
        assert f.state.tobytes() == before
        f.step(np.arange(6.0), 3_000_000)
    assert errors[0] == errors[1]
    assert filters[0].state.tobytes() == filters[1].state.tobytes()


# --- the gravity compensation -----------------------------------------------------------


def test_compensation_is_bit_for_bit_that_of_the_python_path() -> None:
    rng = np.random.default_rng(3)
    for _ in range(40):
        payload = PayloadParams(
            weight_N=float(rng.uniform(1.0, 80.0)),
            cog_m=rng.normal(0.0, 0.1, 3),
            F0_N=rng.normal(0.0, 3.0, 3),
            M0_Nm=rng.normal(0.0, 0.3, 3),
            gravity_dir=np.array([0.0, 0.0, -1.0]) + rng.normal(0.0, 0.01, 3),
        )
        python, compiled = (
            _built(name, functools.partial(GravityCompensator, payload)) for name in CORES
        )
        for _ in range(50):
            q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
            pose = np.eye(4)
            pose[:3, :3] = q
            w = rng.normal(0.0, 20.0, 6)
            for R in (q, pose[:3, :3], q.T, q.tolist()):  # strided views and lists too
                assert python.compensate(w, R).tobytes() == compiled.compensate(w, R).tobytes()
        with pytest.raises(ValueError, match="expected wrench"):
            compiled.compensate(np.zeros(5), np.eye(3))


# --- the RDT record ---------------------------------------------------------------------


def test_an_rdt_record_decodes_and_scales_as_the_general_decoder() -> None:
    core = _core()
    rng = np.random.default_rng(4)
    scaling = RdtScaling(1_000_000, 999_983, ForceUnit.LBF, TorqueUnit.N_M)
    extremes = [0, 1, -1, 2**31 - 1, -(2**31)]
    for k in range(2000):
        header = [int(v) for v in rng.integers(0, 2**32, 3, dtype=np.uint64)]
        counts = (
            [extremes[(k + i) % 5] for i in range(6)]
            if k < 50
            else [int(v) for v in rng.integers(-(2**31), 2**31, 6)]
        )
        raw = RDT_RECORD.pack(*header, *counts)
        (reference,) = decode_rdt_datagram(raw)
        rdt_seq, ft_seq, status, got_counts, wrench = core.rdt_record(raw, scaling.si_per_count)
        assert RdtRecord(rdt_seq, ft_seq, status, got_counts) == reference
        expected = counts_to_si(reference.counts, scaling)
        assert wrench.tobytes() == expected.tobytes()
    buffered = RDT_RECORD.pack(1, 2, 0, *range(6)) * 2
    assert core.rdt_record(buffered, scaling.si_per_count) is None  # the general decode's
    assert core.rdt_record(b"\x00" * 35, scaling.si_per_count) is None


# --- WrenchSample's bytes ---------------------------------------------------------------


def _fields(rng: np.random.Generator, k: int) -> dict[str, Any]:
    flag_numbers = [f for f in Flag if f is not Flag.UNSPECIFIED]
    chosen = frozenset(f for f in flag_numbers if rng.random() < 0.3)
    sigma = rng.random() < 0.5
    big = k % 7 == 0
    return {
        "seq": 0 if k % 11 == 0 else int(rng.integers(0, 2**63)) if big else k,
        "t_ns": int(rng.integers(-(2**62), 2**62)) if big else 0 if k % 13 == 0 else k * 1000,
        "utc_ns": int(rng.integers(-(2**62), 2**62)),
        "frame": ["sensor", "", "tcp@base", "werkzeugspitze-ü"][k % 4],
        "wrench": np.array([0.0, -0.0, 1e-310, -1e300, *rng.normal(0, 10, 2)])
        if k % 5 == 0
        else rng.normal(0.0, 10.0, 6),
        "source": PoseSource(k % 3),
        "flags": chosen,
        "sensor_seq": int(rng.integers(0, 2**32)) if k % 3 else 0,
        "pose_age_ns": [None, 0, -5, int(rng.integers(0, 2**40))][k % 4],
        "sigma_force": tuple(rng.random(3).tolist()) if sigma else (),
        "sigma_torque": tuple(rng.random(3).tolist()) if sigma else (),
        "tool": ["", "gripper", "Zange ø12"][k % 3],
    }


def test_wrench_sample_bytes_are_those_protobuf_writes() -> None:
    core = _core()
    rng = np.random.default_rng(6)
    for k in range(3000):
        f = _fields(rng, k)
        fx, fy, fz, tx, ty, tz = f["wrench"].tolist()
        message = WrenchSample(
            seq=f["seq"],
            t_ns=f["t_ns"],
            utc_ns=f["utc_ns"],
            frame=f["frame"],
            force=(fx, fy, fz),
            torque=(tx, ty, tz),
            pose_source=f["source"],
            flags=sorted(f["flags"]),
            sensor_seq=f["sensor_seq"],
            pose_age_ns=f["pose_age_ns"],
            sigma_force=f["sigma_force"],
            sigma_torque=f["sigma_torque"],
            tool=f["tool"],
        )
        data = core.encode_wrench_sample(
            f["seq"],
            f["t_ns"],
            f["utc_ns"],
            f["frame"],
            f["wrench"],
            f["source"],
            f["flags"],
            f["sensor_seq"],
            f["pose_age_ns"],
            f["sigma_force"],
            f["sigma_torque"],
            f["tool"],
        )
        assert data == message.SerializeToString()


@pytest.mark.parametrize(
    ("index", "value"),
    [
        (4, np.array([1.0, math.nan, 0.0, 0.0, 0.0, 0.0])),
        (4, np.array([1.0, 0.0, 0.0, 0.0, 0.0, -math.inf])),
        (0, -1),  # seq is unsigned
        (1, 2**63),  # t_ns is an int64
        (7, 2**64),
        (3, "\udcff"),  # not UTF-8
        (6, frozenset({64})),
        (9, (1.0, 2.0, 3.0, 4.0)),
    ],
)
def test_what_the_message_refuses_is_left_to_it(index: int, value: Any) -> None:
    args: list[Any] = [1, 2, 3, "sensor", np.zeros(6), 1, frozenset(), 4, None, (), (), ""]
    args[index] = value
    assert _core().encode_wrench_sample(*args) is None


# --- the pipeline over the virtual cell's streams ---------------------------------------


class BytesSink:
    """What a pipeline publishes, as the bytes a protobuf subscriber would get."""

    protobuf = True

    def __init__(self) -> None:
        self.published: list[tuple[str, bytes]] = []
        self.encoded = 0  # of them written by the compiled core

    def wants(self, topic: str) -> bool:
        return True

    def publish(self, topic: str, sample: Message) -> None:
        self.published.append((topic, sample.SerializeToString()))

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        assert message_type is WrenchSample
        self.published.append((topic, data))
        self.encoded += 1


def _faulty(samples: list[tuple[int, Stamped[Any]]]) -> list[tuple[int, Stamped[Any]]]:
    """The streams with faults: saturated and faulted status words, lost F/T samples, the
    tracker silent for 0.3 s (stale poses, then the robot), and one NaN wrench."""
    out: list[tuple[int, Stamped[Any]]] = []
    ft_index = 0
    for rank, stamped in samples:
        if rank != 2:
            seconds = (stamped.host_ns - BOOT_NS) / 1e9
            if rank == 0 and 2.0 < seconds < 2.3:
                continue
            out.append((rank, stamped))
            continue
        ft_index += 1
        if 500 <= ft_index % 1500 < 520:
            continue  # lost: an input gap, the filters predict over it
        reading: NetFtReading = stamped.payload
        status = 0
        if 800 <= ft_index < 830:
            status = 0x00020000 | 0x80000000  # saturation with the error summary bit
        elif 900 <= ft_index < 905:
            status = 0x00010000  # a monitor condition
        wrench = reading.wrench
        if ft_index == 1234:
            wrench = wrench.copy()
            wrench[2] = math.nan
        old = reading.record
        payload = NetFtReading(
            RdtRecord(old.rdt_sequence, old.ft_sequence, status, old.counts), wrench
        )
        out.append(
            (rank, Stamped(stamped.host_ns, stamped.sequence, stamped.device_time_ns, payload))
        )
    return out


def _run(name: sample_core.CoreName, samples: list[tuple[int, Stamped[Any]]], world: World) -> Any:
    config = Config()
    sink = BytesSink()
    with sample_core.using(name):
        tracker, robot = build_pose_drivers(config)
        pipeline = Pipeline(
            ft=build_ft_driver(config),
            tracker=tracker,
            robot=robot,
            calibration=truth_calibration(world),
            sink=sink,
            settings=pipeline_settings(config),
        )
    # UTC = t + (wall clock - monotonic clock at start): the same offset for both runs
    pipeline._utc_offset_ns = 1_700_000_000 * 10**9
    refused: list[str] = []
    for rank, stamped in samples:
        if rank == 0:
            pipeline.add_tracker_sample(stamped)
        elif rank == 1:
            pipeline.add_robot_sample(stamped)
        else:
            try:
                pipeline.process_ft_sample(stamped)
            except ValueError as err:
                refused.append(str(err))
    return sink.published, refused, pipeline.status().pipeline, sink.encoded


def test_the_pipeline_publishes_the_same_bytes_with_either_core() -> None:
    world = World(load_scenario("paper"), 2, start_s=0.0)
    samples = _faulty(driver_samples(world.sample_dataset(end_s=4.0), np.random.default_rng(7)))
    python, compiled = (_run(name, samples, world) for name in CORES)
    assert python[1] == compiled[1]
    assert len(python[1]) == 1  # the NaN, refused by both
    assert python[2] == compiled[2]
    assert len(python[0]) == len(compiled[0])
    for a, b in zip(python[0], compiled[0], strict=True):
        assert a == b
    # the streams held what the comparison is for
    flags: set[int] = set()
    for topic, data in compiled[0]:
        if topic.startswith("wrench/"):
            flags.update(WrenchSample.FromString(data).flags)
    assert {Flag.SENSOR_SATURATED, Flag.SENSOR_FAULT, Flag.INPUT_GAP, Flag.POSE_STALE} <= flags
    counts = compiled[2]
    assert counts.published > 3000
    assert counts.sensor_saturated == 30
    assert python[3] == 0
    assert compiled[3] > 3 * 3000  # raw, filtered and compensated of every sample


# --- one UDP datagram with its drop count and arrival stamp -----------------------------


@pytest.fixture
def udp_pair() -> Iterator[tuple[socket.socket, socket.socket]]:
    """A receiving socket as the UDP drivers configure it (the smallest buffer they take)
    and a sender connected to it, on loopback."""
    with (
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender,
    ):
        udp_socket.configure_receive(receiver, 4096)
        receiver.bind(("127.0.0.1", 0))
        receiver.setblocking(False)
        sender.connect(receiver.getsockname())
        yield receiver, sender


def _wait_readable(sock: socket.socket) -> None:
    assert select.select([sock], [], [], 5.0)[0], "nothing arrived on loopback within 5 s"


def test_a_datagram_is_read_stamped_and_counted_as_by_the_python_path(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    receive = udp_socket.compiled_receive(_core())
    buffer = bytearray(65536)
    drops = [udp_socket.KernelDrops(), udp_socket.KernelDrops()]
    with pytest.raises(BlockingIOError):
        udp_socket.receive_into(receiver, buffer, drops[0])
    assert receive(receiver.fileno(), buffer, drops[1]) is None  # nothing waiting: no error
    rng = np.random.default_rng(8)
    for k in range(200):
        datagram = rng.bytes(int(rng.integers(1, 1500)))
        sent_ns = time.monotonic_ns()
        sender.send(datagram)
        _wait_readable(receiver)
        if k % 2:
            got = receive(receiver.fileno(), buffer, drops[1])
            assert got is not None
            size, arrival = got
        else:
            size, _, arrival = udp_socket.receive_into(receiver, buffer, drops[0])
        read_ns = time.monotonic_ns()
        assert bytes(buffer[:size]) == datagram
        # both stamp the kernel's arrival, between the send and the read (each clock pair
        # read within 50 us)
        assert arrival is not None
        assert sent_ns - 50_000 <= arrival <= read_ns + 50_000
    assert drops[0].total == drops[1].total == 0


def test_the_kernels_drop_count_and_a_wall_clock_step_are_taken_as_by_the_python_path(
    udp_pair: tuple[socket.socket, socket.socket],
) -> None:
    receiver, sender = udp_pair
    receive = udp_socket.compiled_receive(_core())
    buffer = bytearray(65536)
    dropped = 0  # the socket's count so far
    for compiled in (False, True):
        drops = udp_socket.KernelDrops()
        for k in range(400):  # a burst into a buffer of a few datagrams
            sender.send(struct.pack(">I", k))
        received = 0
        while select.select([receiver], [], [], 0.2)[0]:
            if compiled:
                assert receive(receiver.fileno(), buffer, drops) is not None
            else:
                udp_socket.receive_into(receiver, buffer, drops)
            received += 1
        # the count rides on the next datagram delivered
        sender.send(b"after")
        _wait_readable(receiver)
        if compiled:
            receive(receiver.fileno(), buffer, drops)
        else:
            udp_socket.receive_into(receiver, buffer, drops)
        assert received < 400
        dropped += 400 - received
        assert drops.total == dropped
    watch = udp_socket._WALL_CLOCK
    for compiled in (False, True):
        steps = watch.steps
        watch._offset_ns = (watch._offset_ns or 0) + 2 * NS_PER_S  # as if the clock stepped
        sender.send(b"x")
        _wait_readable(receiver)
        if compiled:
            got = receive(receiver.fileno(), buffer, udp_socket.KernelDrops())
            assert got is not None
            arrival = got[1]
        else:
            arrival = udp_socket.receive_into(receiver, buffer, udp_socket.KernelDrops())[2]
        assert arrival is None  # the stamp is not used across the step
        assert watch.steps == steps + 1


def test_a_closed_socket_raises_as_the_python_path() -> None:
    receive = udp_socket.compiled_receive(_core())
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.close()
    with pytest.raises(OSError, match="Bad file descriptor") as python:
        udp_socket.receive_into(sock, bytearray(64), udp_socket.KernelDrops())
    with pytest.raises(OSError, match="Bad file descriptor") as compiled:
        receive(sock.fileno(), bytearray(64), udp_socket.KernelDrops())
    assert python.value.errno == compiled.value.errno == errno.EBADF


# --- the synchroniser: both sources' poses and the lookup -------------------------------


def _transform(q: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The rigid transform of the unit quaternion ``q`` (w, x, y, z) and position ``p``."""
    w, x, y, z = q
    A = np.eye(4)
    A[:3, :3] = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )
    A[:3, 3] = p
    return A


def _unit(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return np.asarray(q / np.linalg.norm(q))


@pytest.mark.parametrize("sources", ["tracker", "robot", "both"])
def test_the_synchronised_pose_is_bit_for_bit_that_of_the_python_path(sources: str) -> None:
    # Both sources' streams at 250 Hz with every case of the lookup: rotations far apart,
    # close, below the small-angle limit, identical, on the longer arc; samples without a
    # pose, out of order, gaps past the largest interpolated, queries between samples, past
    # the newest (extrapolated), beyond it (the other source, or stale).
    rng = np.random.default_rng({"tracker": 1, "robot": 2, "both": 3}[sources])
    frames = sync.SyncFrames(
        A_T_S=None if sources == "robot" else _transform(_unit(rng), rng.normal(0, 0.1, 3)),
        A_F_S=None if sources == "tracker" else _transform(_unit(rng), rng.normal(0, 0.1, 3)),
        A_LT_B=None if sources != "both" else _transform(_unit(rng), rng.normal(0, 2.0, 3)),
    )
    config = sync.SyncConfig(buffer_size=16)
    reference = _built("python", lambda: sync.PoseSynchroniser(frames, config))
    twin = _built("compiled", lambda: sync.PoseSynchroniser(frames, config))
    assert twin._core is not None
    assert reference._core is None
    q = {"tracker": _unit(rng), "robot": _unit(rng)}
    t = {"tracker": 10**12, "robot": 10**12 + 1_000_000}
    served = set()
    for k in range(6000):
        name = rng.choice([n for n in ("tracker", "robot") if sources in (n, "both")])
        spread = [1.0, 1e-3, 1e-8, 0.0][int(rng.integers(4))]
        q[name] = q[name] + spread * rng.normal(size=4)
        q[name] /= np.linalg.norm(q[name])
        # 20 ms: the longest interval interpolated across, exactly
        step = int(rng.choice([4_000_000, 4_000_000, 20_000_000, 30_000_000, -1_000_000, 0]))
        t[name] += step
        sign = -1.0 if rng.random() < 0.1 else 1.0  # the same rotation, the other sign
        A = _transform(sign * q[name], rng.normal(0.0, 1.0, 3))
        hidden = rng.random() < 0.03
        for synchroniser in (reference, twin):
            if name == "tracker":
                synchroniser.add_tracker(t[name], None if hidden else A)
            else:
                synchroniser.add_robot(t[name], A)
        for _ in range(int(rng.integers(0, 5))):
            # anywhere around the newest samples, or on the edges: a sample's time, the
            # furthest extrapolated (8 ms)
            edge = int(rng.choice([0, 8_000_000, 8_000_001, -4_000_000]))
            offset = int(rng.integers(-20_000_000, 15_000_000))
            at = max(t.values()) + (edge if rng.random() < 0.2 else offset)
            want, got = reference.pose_at(at), twin.pose_at(at)
            assert want.A_P_S.tobytes() == got.A_P_S.tobytes(), k
            assert want.R_P_S.tobytes() == got.R_P_S.tobytes(), k
            assert not got.A_P_S.flags.writeable
            assert not got.R_P_S.flags.writeable
            assert type(got) is sync.SyncedPose
            # the fields after the two arrays, and the time
            assert (got.t_ns, *got[3:]) == (want.t_ns, *want[3:])
            served.add((got.source, got.stale, got.extrapolated))
    assert twin.counters() == reference.counters()
    counters = twin.counters()
    assert counters.out_of_order > 0
    assert counters.stale > 0
    assert counters.extrapolated > 0
    assert ("none", True, False) in served
    if sources == "both":
        assert counters.fallbacks > 0
        assert {"tracker", "robot"} <= {s for s, _, _ in served}


# --- the clock model -------------------------------------------------------------------------

#: What a stream does at a sample: arrive with a small jitter (``paced``), or one of the
#: model's edges, each about this many times in a run: a stall after which the samples
#: arrive in a burst (queued; some longer than the late tolerance), a delay that stays (a
#: raised floor: backlog, or a device clock that stepped back), the device clock stepping
#: back or forward, the counter restarting, an explicit restart.
CLOCK_EDGES = {"stall": 40, "long_stall": 4, "raise": 8, "back": 6, "forward": 6, "reset": 3}
CLOCK_RESTARTS = 4


def _clock_stream(seed: int, period_ns: int, duration_s: float) -> list[tuple[str, int, int]]:
    """``(event, device_ns, host_ns)`` of a stream at ``period_ns`` for ``duration_s`` with
    every edge of the model (:data:`CLOCK_EDGES`), from ``seed``."""
    rng = np.random.default_rng(seed)
    n = round(duration_s * NS_PER_S / period_ns)
    names = ["paced", *CLOCK_EDGES, "restart"]
    counts = [*CLOCK_EDGES.values(), CLOCK_RESTARTS]
    p = [1.0 - sum(counts) / n, *(c / n for c in counts)]
    device, host_base = 1_700_000_000 * NS_PER_S, 3_600 * NS_PER_S
    delay, burst_until_ns = 250_000, -1
    out = []
    for k, event in enumerate(rng.choice(names, size=n, p=p)):
        device += period_ns
        now_ns = host_base + k * period_ns
        if event == "stall":
            burst_until_ns = now_ns + int(rng.exponential(0.1 * NS_PER_S))
        elif event == "long_stall":
            burst_until_ns = now_ns + int(rng.uniform(1.2, 2.0) * NS_PER_S)
        elif event == "raise":
            delay += int(rng.integers(1, 3_000_000))
        elif event == "back":
            device -= int(rng.integers(1, 50 * period_ns))
        elif event == "forward":
            device += int(rng.integers(period_ns, 100 * period_ns))
        elif event == "reset":
            device = int(rng.integers(0, 10 * NS_PER_S))
        # a sample read in a burst arrives at its end, with every one before it
        host = max(now_ns, burst_until_ns) + delay + int(rng.exponential(80_000))
        out.append((str(event), device, host))
    return out


@pytest.mark.parametrize("seed", range(12))
def test_the_clock_model_is_bit_for_bit_that_of_the_python_path(seed: int) -> None:
    # The tracker's (4 ms) and the F/T's (1 ms, 0.14 ms) streams, on the daemon's two
    # configurations (the poses' latency), a short window and a microsecond counter,
    # through every edge.
    period_ns = (4_000_000, 1_000_000, 142_857)[seed % 3]
    config = (
        ClockConfig(),
        ClockConfig(latency_ns=-1_500_000),
        ClockConfig(block_s=0.05, window_s=0.5, settle_s=0.2, late_tolerance_s=0.1),
        ClockConfig(ticks_per_second=1e6),  # a microsecond counter: 1000 ns per tick
    )[seed // 3]
    ticks_per_ns = config.ticks_per_second / NS_PER_S
    reference = StreamClock(config)
    with sample_core.using("compiled"):
        twin = stream_clock(config)
    assert type(twin) is not StreamClock
    tracked = 0
    for k, (event, device_ns, host) in enumerate(_clock_stream(seed, period_ns, 40.0)):
        device = round(device_ns * ticks_per_ns)
        if event == "restart":
            reference.restart()
            twin.restart()
        assert twin.update(device, host) == reference.update(device, host), (k, event)
        assert twin.settled == reference.settled, k
        tracked += reference.settled
        if k % 97 == 0:
            assert twin.state() == reference.state(), k
    final = reference.state()
    assert twin.state() == final
    # the edges happened: re-acquisitions, queued and late samples, a settled model
    assert final.restarts > CLOCK_RESTARTS
    assert final.queued > 0
    assert final.late > 0
    assert tracked > 0
    assert twin.config is config


def test_the_compiled_clock_model_is_chosen_where_it_applies() -> None:
    with sample_core.using("compiled"):
        assert type(stream_clock()) is not StreamClock
        # a wrapping counter: the Python model, which unwraps it
        assert type(stream_clock(ClockConfig(ticks_per_second=7000.0, modulus=2**32))) is (
            StreamClock
        )
        with pytest.raises(OverflowError):
            stream_clock().update(2**63, 0)
        # within int64 each, but a step between them beyond it: refused, never wrapped
        clock = stream_clock()
        clock.update(-(2**63) + 1, 0)
        with pytest.raises(OverflowError):
            clock.update(2**63 - 1, 0)
    with sample_core.using("python"):
        assert type(stream_clock()) is StreamClock


def test_a_compiled_object_never_initialised_refuses_every_call() -> None:
    core = _core()
    clock = core.StreamClockCore.__new__(core.StreamClockCore)
    synchroniser = core.PoseSyncCore.__new__(core.PoseSyncCore)
    for call in (
        lambda: clock.update(0, 0),
        clock.restart,
        clock.snapshot,
        lambda: clock.settled,
        lambda: synchroniser.pose_at(0),
        lambda: synchroniser.push_tracker(0, None),
        synchroniser.counters,
    ):
        with pytest.raises(RuntimeError, match="__init__ was not called"):
            call()
