"""The pipeline's published bytes over the virtual cell's streams with their edge cases,
against a golden digest of what it published when the digest was recorded.

Every case runs the daemon's pipeline (real drivers, never started: ``driver_streams``) over
the paper cell's streams with one edge made to happen -- saturated and faulted status words,
lost samples, a device counter that restarts, poses that go stale or extrapolated or come
from the robot, clocks that have not settled, NaN in a pose and in a wrench, no calibration
or one that must not be used, the per-sample bound, the inertia, a recorder -- into a sink
that wants every topic. What is compared is each published message's protobuf bytes (taken
from the compiled core's encoder when the sink takes bytes, else encoded from the message),
every recorded message, every counter, and where processing refused a sample: any change to
any output, flag or counter shows as a different digest. The digest takes every field but
the floating-point ones exactly; those are summed into two checksums compared to 1e-12 of
their scale, because the streams come from the virtual cell through numpy, whose
transcendental functions and dot products may round the last bit differently on another
CPU. (That the two cores give identical bytes is ``test_sample_core``'s.) Each case runs
once with the compiled core's bytes and once with the Python path's messages.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from driver_streams import (
    FT,
    ROBOT,
    TRACKER,
    driver_samples,
    offline_pipeline,
    paper_world,
    truth_calibration,
)
from google.protobuf.descriptor import FieldDescriptor

from ftbridge import sample_core
from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config, ControlSection
from ftbridge.daemon.wire.messages import Message, RecorderStatus, encode_protobuf
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.netft import NetFtReading

pytestmark = pytest.mark.offline

GOLDEN = Path(__file__).parent / "golden" / "pipeline_bytes.json"
#: The floating-point checksums agree to this share of their scale (a last bit rounded
#: otherwise in each of 2e5 values moves them by about 1e-14 of it).
FLOAT_RTOL = 1e-12
_FLOATING = (FieldDescriptor.CPPTYPE_DOUBLE, FieldDescriptor.CPPTYPE_FLOAT)

Events = list[tuple[int, Stamped[Any]]]


class BytesSink:
    """Every topic wanted; each sample kept as its protobuf bytes (with ``protobuf``, the
    compiled encoder's bytes are taken as the zenoh outputs take them)."""

    def __init__(self, protobuf: bool, topics: frozenset[str] | None = None) -> None:
        self.protobuf = protobuf
        self.topics = topics  # the topics subscribed to; None: every one
        self.out: list[tuple[str, type[Message], bytes]] = []

    def wants(self, topic: str) -> bool:
        return self.topics is None or topic in self.topics

    def publish(self, topic: str, sample: Message) -> None:
        if type(sample).__name__ != "Status":  # the status carries the wall time
            self.out.append((topic, type(sample), encode_protobuf(sample)))

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        self.out.append((topic, message_type, data))


class ListRecorder:
    """The pipeline's recorder interface, keeping each record's bytes and log time."""

    def __init__(self) -> None:
        self.out: list[tuple[str, type[Message], bytes, int | None]] = []

    def record(self, topic: str, sample: Message, *, log_time_ns: int | None = None) -> bool:
        self.out.append((topic, type(sample), encode_protobuf(sample), log_time_ns))
        return True

    def status(self) -> RecorderStatus:
        return RecorderStatus()


@functools.cache
def _cell_streams() -> tuple[tuple[tuple[int, Stamped[Any]], ...], Calibration]:
    world = paper_world(11)
    data = world.sample_dataset(start_s=2.0, end_s=5.2)
    return tuple(driver_samples(data, np.random.default_rng(3))), truth_calibration(world)


def _streams() -> tuple[Events, Calibration]:
    """The cell's streams (samples are frozen: the cases replace, never change, them)."""
    events, calibration = _cell_streams()
    return list(events), calibration


class Digest:
    """Every field of a message stream: exact ones hashed, floating-point ones summed."""

    def __init__(self) -> None:
        self.exact = hashlib.sha256()
        self.floats: list[float] = []

    def add(self, label: str, message_type: type[Message], data: bytes) -> None:
        message = message_type.FromString(data)
        self._take_floats(message)
        self.exact.update(label.encode() + b"\0" + message.SerializeToString(deterministic=True))

    def _take_floats(self, message: Any) -> None:
        """Move the finite floating-point fields out of ``message`` into ``floats`` (a field
        holding a NaN or infinity stays, to be hashed exactly)."""
        for field, value in message.ListFields():
            if field.cpp_type == FieldDescriptor.CPPTYPE_MESSAGE:
                for inner in value if field.is_repeated else [value]:
                    self._take_floats(inner)
            elif field.cpp_type in _FLOATING:
                values = list(value) if field.is_repeated else [value]
                if all(map(math.isfinite, values)):
                    self.floats.extend(values)
                    message.ClearField(field.name)

    def result(self) -> dict[str, Any]:
        x = np.asarray(self.floats)
        w = 1.0 + (np.arange(x.size) % 97) / 97.0  # weights: the order shows
        return {
            "sha256": self.exact.hexdigest(),
            "floats": int(x.size),
            "checksum": float(w @ x),
            "scale": float(w @ np.abs(x)),
        }


def _with_reading(stamped: Stamped[Any], status: int = 0, scale: float = 1.0) -> Stamped[Any]:
    reading: NetFtReading = stamped.payload
    record = dataclasses.replace(reading.record, status=status)
    return dataclasses.replace(stamped, payload=NetFtReading(record, reading.wrench * scale))


def _faults(events: Events) -> Events:
    """Saturated and faulted status words, lost samples, a counter that restarts."""
    out: Events = []
    ft = 0
    for rank, stamped in events:
        if rank == FT:
            ft += 1
            if 2300 <= ft < 2310 or ft == 2700:
                continue  # lost: a gap in the device clock
            if 2400 <= ft < 2420:
                stamped = _with_reading(stamped, status=1 << 17)  # saturated
            elif 2500 <= ft < 2505:
                stamped = _with_reading(stamped, status=1)  # a fault bit
            elif ft >= 2900:  # the device restarted its counter
                device = stamped.device_time_ns
                assert device is not None
                stamped = dataclasses.replace(stamped, device_time_ns=device - 2_850_000_000)
        out.append((rank, stamped))
    return out


def _pose_outage(events: Events) -> Events:
    """Both pose streams silent for a while (stale), the tracker alone for a while (robot
    poses, then extrapolation when the robot goes too)."""
    out: Events = []
    for rank, stamped in events:
        t = stamped.host_ns
        first = events[0][1].host_ns
        if rank == TRACKER and 2_400_000_000 < t - first < 2_900_000_000:
            continue
        if rank == ROBOT and 2_600_000_000 < t - first < 2_750_000_000:
            continue
        out.append((rank, stamped))
    return out


def _no_device_clock(events: Events) -> Events:
    """Host times only (a stream without a device clock), on every stream."""
    return [(rank, dataclasses.replace(s, device_time_ns=None)) for rank, s in events]


def _nan_pose(events: Events) -> Events:
    """One robot sample's pose NaN while the tracker is out (it is served)."""
    out = _pose_outage(events)
    first = out[0][1].host_ns
    i = next(
        i for i, (rank, s) in enumerate(out) if rank == ROBOT and s.host_ns - first > 2_500_000_000
    )
    stamped = out[i][1]
    A = stamped.payload.A_B_F.copy()
    A[0, 3] = np.nan
    out[i] = (
        ROBOT,
        dataclasses.replace(stamped, payload=dataclasses.replace(stamped.payload, A_B_F=A)),
    )
    return out


def _nan_wrench(events: Events) -> Events:
    """One F/T sample NaN (the pipeline refuses it)."""
    out = list(events)
    ft = [i for i, (rank, _) in enumerate(out) if rank == FT]
    i = ft[len(ft) // 2]
    out[i] = (FT, _with_reading(out[i][1], scale=float("nan")))
    return out


def _control_config() -> Config:
    return dataclasses.replace(
        Config(),
        control=ControlSection(
            tcp_position_m=(0.01, 0.0, 0.2),
            tcp_axes="base",
            uncertainty_per_sample=True,
            rest_span_s=0.05,
            rest_rotation_deg=5.0,
            rest_translation_m=0.05,
            rest_force_N=5.0,
            rest_torque_Nm=0.5,
        ),
    )


def _covariance(calibration: Calibration) -> Calibration:
    sigmas = np.repeat([0.05, 0.02, 2e-4, 0.005], 3)
    return dataclasses.replace(calibration, payload_covariance=np.diag(sigmas**2))


def _inertia(calibration: Calibration) -> Calibration:
    effects = {"inertial": {"mass_kg": 17.95, "inertia_kgm2": np.diag([0.3, 0.28, 0.22]).tolist()}}
    return dataclasses.replace(calibration, effects=effects)


Case = tuple[
    Callable[[Events], Events], Callable[[Calibration], Calibration | None], Config | None, bool
]

CASES: dict[str, Case] = {
    "plain": (lambda e: e, lambda c: c, None, False),
    "faults": (_faults, lambda c: c, None, False),
    "pose_outage": (_pose_outage, lambda c: c, None, False),
    "no_device_clock": (_no_device_clock, lambda c: c, None, False),
    "nan_pose": (_nan_pose, lambda c: c, _control_config(), False),
    "nan_wrench": (_nan_wrench, lambda c: c, None, False),
    "uncalibrated": (_faults, lambda c: None, None, False),
    "unusable": (lambda e: e, lambda c: dataclasses.replace(c, payload_invalid="bad"), None, False),
    "control": (_pose_outage, _covariance, _control_config(), False),
    "inertia": (_pose_outage, _inertia, _control_config(), False),
    "recorder": (_faults, lambda c: c, _control_config(), True),
}


def _run(case: str, protobuf: bool) -> dict[str, Any]:
    """The case's digest, message count, counters and refused samples."""
    sink, recorder, result = _published(case, protobuf)
    digest = Digest()
    for topic, message_type, data in sink.out:
        digest.add(topic, message_type, data)
    for topic, message_type, data, log_ns in recorder.out if recorder is not None else ():
        digest.add(f"{topic}@{log_ns}", message_type, data)
    return {"messages": len(sink.out), **digest.result(), **result}


def _published(
    case: str, protobuf: bool, topics: frozenset[str] | None = None
) -> tuple[BytesSink, ListRecorder | None, dict[str, Any]]:
    """Run the case into a sink of ``topics`` (None: all): the sink, the recorder, and the
    counters and refused samples."""
    transform, calibrate, config, record = CASES[case]
    events, calibration = _streams()
    events = transform(events)
    sink = BytesSink(protobuf, topics)
    recorder = ListRecorder() if record else None
    pipeline = offline_pipeline(calibrate(calibration), sink, config, recorder)  # type: ignore[arg-type]
    # UTC is the monotonic clock plus the host's offset, looked at when the pipeline starts:
    # fixed here so that the bytes do not depend on when the test runs
    pipeline._utc_offset_ns = 1_750_000_000 * 10**9
    refused: list[int] = []
    for k, (rank, stamped) in enumerate(events):
        if rank == TRACKER:
            pipeline.add_tracker_sample(stamped)
        elif rank == ROBOT:
            pipeline.add_robot_sample(stamped)
        else:
            try:
                pipeline.process_ft_sample(stamped)
            except ValueError:
                refused.append(k)
    control = pipeline._control
    counters = dataclasses.asdict(pipeline.counters)
    counters.update(tcp_unserved=control.tcp_unserved, control_nonfinite=control.nonfinite)
    return sink, recorder, {"counters": counters, "refused": refused}


def _golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text())  # type: ignore[no-any-return]


@pytest.mark.parametrize(
    ("core", "protobuf"), [("compiled", True), ("python", False)], ids=["bytes", "messages"]
)
@pytest.mark.parametrize("case", sorted(CASES))
def test_published_bytes_and_counters_match_the_golden_digest(
    case: str, core: sample_core.CoreName, protobuf: bool
) -> None:
    if core == "compiled" and not sample_core.available():
        pytest.skip(sample_core.UNAVAILABLE_REASON)
    with sample_core.using(core):
        got = _run(case, protobuf)
    want = _golden()[case]
    floating = ("checksum", "scale")
    assert {k: v for k, v in got.items() if k not in floating} == {
        k: v for k, v in want.items() if k not in floating
    }
    for key in floating:
        assert got[key] == pytest.approx(want[key], rel=0.0, abs=FLOAT_RTOL * want["scale"]), key


@pytest.mark.parametrize("case", ["control", "faults"])
def test_what_is_published_does_not_depend_on_what_else_is_subscribed(case: str) -> None:
    # nothing is built for a topic nobody wants: the wanted topic's bytes and every
    # counter are the same as with every topic wanted
    topic = "wrench/compensated"
    every, _, counted = _published(case, True)
    one, _, counted_with_one = _published(case, True, frozenset({topic}))
    assert counted_with_one == counted
    assert one.out == [item for item in every.out if item[0] == topic]
    assert 0 < len(one.out) < len(every.out)


def test_every_case_exercises_its_edge() -> None:
    """The golden cases reach what they are named for (else a digest proves little)."""
    golden = _golden()
    assert golden["faults"]["counters"]["saturated"] == 20
    assert golden["faults"]["counters"]["sensor_fault"] == 25
    assert golden["faults"]["counters"]["input_gaps"] >= 2
    assert golden["pose_outage"]["counters"]["stale_pose"] > 0
    assert golden["pose_outage"]["counters"]["robot_pose"] > 0
    plain = golden["plain"]["counters"]
    assert 0 < plain["time_uncertain"] < plain["processed"] - 500  # the clocks settle
    assert golden["nan_pose"]["counters"]["no_pose_yet"] > plain["no_pose_yet"]
    assert golden["nan_wrench"]["refused"]
    assert (
        golden["uncalibrated"]["counters"]["uncalibrated"]
        == golden["uncalibrated"]["counters"]["processed"]
    )
    assert golden["unusable"]["counters"]["uncalibrated"] > 0


def write_golden() -> None:
    """Record the golden digests from the pipeline as it is (compiled core, bytes sink)."""
    with sample_core.using("compiled" if sample_core.available() else "python"):
        golden = {case: _run(case, True) for case in sorted(CASES)}
    GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    write_golden()
