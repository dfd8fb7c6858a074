"""The pipeline's published bytes over the virtual cell's streams with their edge cases,
against a golden digest recorded from the pipeline before its per-sample path was made lean.

Every case runs the daemon's pipeline (real drivers, never started: ``driver_streams``) over
the paper cell's streams with one edge made to happen -- saturated and faulted status words,
lost samples, a device counter that restarts, poses that go stale or extrapolated or come
from the robot, clocks that have not settled, NaN in a pose and in a wrench, no calibration
or one that must not be used, the per-sample bound, the inertia, a recorder -- into a sink
that wants every topic. What is compared is each published message's protobuf bytes (taken
from the compiled core's encoder when the sink takes bytes, else encoded from the message),
every recorded message, every counter, and where processing refused a sample: any change to
any output, flag, counter or byte shows as a different digest. Both cores run each case.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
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

from ftbridge import sample_core
from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config, ControlSection
from ftbridge.daemon.wire.messages import Message, RecorderStatus, encode_protobuf
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.netft import NetFtReading

GOLDEN = Path(__file__).parent / "golden" / "pipeline_bytes.json"

Events = list[tuple[int, Stamped[Any]]]


class BytesSink:
    """Every topic wanted; each sample kept as its protobuf bytes (with ``protobuf``, the
    compiled encoder's bytes are taken as the zenoh outputs take them)."""

    def __init__(self, protobuf: bool) -> None:
        self.protobuf = protobuf
        self.out: list[tuple[str, bytes]] = []

    def wants(self, topic: str) -> bool:
        return True

    def publish(self, topic: str, sample: Message) -> None:
        if type(sample).__name__ != "Status":  # the status carries the wall time
            self.out.append((topic, encode_protobuf(sample)))

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        self.out.append((topic, data))


class ListRecorder:
    """The pipeline's recorder interface, keeping each record's bytes and log time."""

    def __init__(self) -> None:
        self.out: list[tuple[str, bytes, int | None]] = []

    def record(self, topic: str, sample: Message, *, log_time_ns: int | None = None) -> bool:
        self.out.append((topic, encode_protobuf(sample), log_time_ns))
        return True

    def status(self) -> RecorderStatus:
        return RecorderStatus()


def _streams() -> tuple[Events, Calibration]:
    world = paper_world(11)
    data = world.sample_dataset(start_s=2.0, end_s=5.2)
    return driver_samples(data, np.random.default_rng(3)), truth_calibration(world)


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
    transform, calibrate, config, record = CASES[case]
    events, calibration = _streams()
    events = transform(events)
    sink = BytesSink(protobuf)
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
    digest = hashlib.sha256()
    for topic, data in sink.out:
        digest.update(topic.encode() + b"\0" + len(data).to_bytes(4, "little") + data)
    for topic, data, log_ns in recorder.out if recorder is not None else ():
        digest.update(f"{topic}@{log_ns}".encode() + b"\0" + data)
    control = pipeline._control
    counters = dataclasses.asdict(pipeline.counters)
    counters.update(tcp_unserved=control.tcp_unserved, control_nonfinite=control.nonfinite)
    return {
        "messages": len(sink.out),
        "sha256": digest.hexdigest(),
        "counters": counters,
        "refused": refused,
    }


def _golden() -> dict[str, Any]:
    return json.loads(GOLDEN.read_text())  # type: ignore[no-any-return]


@pytest.mark.parametrize("core", ["compiled", "python"])
@pytest.mark.parametrize("protobuf", [True, False], ids=["bytes", "messages"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_published_bytes_and_counters_match_the_golden_digest(
    case: str, protobuf: bool, core: sample_core.CoreName
) -> None:
    if core == "compiled" and not sample_core.available():
        pytest.skip(sample_core.UNAVAILABLE_REASON)
    with sample_core.using(core):
        got = _run(case, protobuf)
    assert got == _golden()[case]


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
