"""Write tests/data/message_fixtures.jsonl with the hand-written message mirror, once.

Each line is one message: its type, its protobuf bytes (hex) and the JSON text the mirror
(``daemon/wire/messages.py`` as of commit bb5c9ac) wrote for it. The generic JSON codec that
replaced the mirror is tested against these lines (tests/test_message_json.py). Values are
drawn with a seeded generator, over each field's whole range and with every optional field
both absent and present; run from the repository root with the mirror installed.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

from ftbridge.daemon.wire.messages import (
    Flag,
    ForceTorqueInput,
    PipelineCounts,
    PoseSource,
    RecorderStatus,
    RobotInput,
    SensorPose,
    Status,
    StreamStatus,
    TrackerInput,
    WrenchSample,
    encode_json,
    encode_protobuf,
)
from ftbridge.drivers.emscon import PoseStatus

OUT = Path(__file__).with_name("message_fixtures.jsonl")
PER_TYPE = 40

_EDGE_FLOATS = (0.0, -0.0, 1.0, -1.5, 1e-300, 5e-324, 1.7976931348623157e308, 0.1, 123456.789)


class Draw:
    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def float(self) -> float:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(_EDGE_FLOATS)
        if r < 0.6:
            return self.rng.uniform(-100.0, 100.0)
        return self.rng.choice((-1, 1)) * 10 ** self.rng.uniform(-30, 30)

    def vector(self, n: int) -> tuple[float, ...]:
        return tuple(self.float() for _ in range(n))

    def int(self, low: int, high: int) -> int:
        r = self.rng.random()
        if r < 0.2:
            return self.rng.choice((low, high, max(low, 0), min(high, 1)))
        if r < 0.5:
            return self.rng.randint(max(low, -1000), min(high, 1000))
        return self.rng.randint(low, high)

    def time(self) -> int:
        return self.int(-(2**63), 2**63 - 1)

    def u64(self) -> int:
        return self.int(0, 2**64 - 1)

    def u32(self) -> int:
        return self.int(0, 2**32 - 1)

    def i32(self) -> int:
        return self.int(-(2**31), 2**31 - 1)

    def text(self) -> str:
        alphabet = 'abcxyz_@/.- 0189\u00e9\u00fc\u4e2d\u2603"\\\n\t\u0001\U0001f600'
        return "".join(self.rng.choice(alphabet) for _ in range(self.rng.randint(0, 12)))

    def maybe(self, value: Any) -> Any:
        return value if self.rng.random() < 0.5 else None

    def flags(self) -> frozenset[Flag]:
        return frozenset(f for f in Flag if self.rng.random() < 0.25)

    def source(self) -> PoseSource:
        return self.rng.choice(list(PoseSource))

    def sigma(self) -> tuple[float, ...]:
        return self.vector(3) if self.rng.random() < 0.5 else ()


def wrench(d: Draw) -> WrenchSample:
    return WrenchSample(
        seq=d.u64(),
        t_ns=d.time(),
        utc_ns=d.time(),
        frame=d.rng.choice(("sensor", "tcp", "tcp@base", d.text())),
        force=d.vector(3),
        torque=d.vector(3),
        pose_source=d.source(),
        flags=d.flags(),
        sensor_seq=d.u64(),
        pose_age_ns=d.maybe(d.time()),
        sigma_force=d.sigma(),
        sigma_torque=d.sigma(),
        tool=d.text(),
    )


def pose(d: Draw) -> SensorPose:
    return SensorPose(
        seq=d.u64(),
        t_ns=d.time(),
        utc_ns=d.time(),
        frame=d.text(),
        position=d.vector(3),
        quaternion_wxyz=d.vector(4),
        source=d.source(),
        flags=d.flags(),
    )


def stream(d: Draw) -> StreamStatus:
    counters = [d.u64() for _ in range(10)]
    return StreamStatus(
        d.text(),
        d.text(),
        d.float(),
        d.maybe(d.float()),
        *counters,
        last_error=d.maybe(d.text()),
        kernel_dropped=d.u64(),
    )


def status(d: Draw) -> Status:
    recorder = RecorderStatus(
        d.text(), d.maybe(d.text()), d.u64(), d.u64(), d.u64(), d.u64(), d.maybe(d.text())
    )
    counts = PipelineCounts(*(d.u64() for _ in range(12)))
    return Status(
        t_ns=d.time(),
        utc_ns=d.time(),
        state=d.text(),
        pose_source=d.source(),
        calibration_id=d.text(),
        filter_id=d.text(),
        streams=tuple(stream(d) for _ in range(d.rng.randint(0, 3))),
        recorder=d.maybe(recorder),
        pipeline=d.maybe(counts),
        sigma_force=d.sigma(),
        sigma_torque=d.sigma(),
        tcp_frame=d.text(),
        tool=d.text(),
        pose_warning=d.text(),
    )


def ft_input(d: Draw) -> ForceTorqueInput:
    return ForceTorqueInput(
        host_ns=d.time(),
        sequence=d.u64(),
        device_time_ns=d.maybe(d.time()),
        wrench=d.vector(6),
        counts=tuple(d.i32() for _ in range(6)) if d.rng.random() < 0.5 else (),
        status=d.u32(),
        temp_c=d.maybe(d.float()),
    )


def tracker(d: Draw) -> TrackerInput:
    pose_status = d.rng.choice(list(PoseStatus))
    with_pose = pose_status is PoseStatus.OK or d.rng.random() < 0.5
    return TrackerInput(
        host_ns=d.time(),
        sequence=d.u64(),
        device_time_ns=d.maybe(d.time()),
        status=pose_status,
        position=d.vector(3) if with_pose else (),
        quaternion_wxyz=d.vector(4) if with_pose else (),
        measurement_status=d.i32(),
        rotation_status=d.i32(),
    )


def robot(d: Draw) -> RobotInput:
    return RobotInput(
        host_ns=d.time(),
        sequence=d.u64(),
        tm_ms=d.u32(),
        device_time_ns=d.maybe(d.time()),
        position=d.vector(3),
        quaternion_wxyz=d.vector(4),
        joints_deg=d.vector(d.rng.randint(0, 7)),
        session=d.u32(),
    )


def main() -> None:
    d = Draw(19)
    lines = []
    for make in (wrench, pose, status, ft_input, tracker, robot):
        for _ in range(PER_TYPE):
            sample = make(d)
            lines.append(
                json.dumps(
                    {
                        "type": type(sample).__name__,
                        "protobuf": encode_protobuf(sample).hex(),
                        "json": encode_json(sample).decode(),
                    },
                    ensure_ascii=True,
                )
            )
    OUT.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
