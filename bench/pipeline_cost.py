"""CPU cost of the daemon's per-sample Python path, without sockets, threads or wake-ups.

What one Net F/T sample costs the pipeline thread once its datagram is read: the driver's
decode and accounting (``NetFtDriver._decode``, ``DriverBase._process``: sequence check,
stamping, queue), then :meth:`Pipeline.process_ft_sample` (clock model, flags, two Kalman
filters, pose sync, gravity compensation) and the outputs as the daemon publishes them when
one subscriber reads ``wrench/compensated``: each message built and protobuf-encoded, no
put (``bench/e2e_bench.py`` measures the put, the wake-ups and the wire). A tracker sample
(pose in the synchroniser) comes with every F/T sample, as the paper cell's 1000 Hz
tracker does at Net F/T 1000 Hz.

Everything runs in this thread, so ``time.thread_time`` per sample is the work alone; the
numbers are medians over batches (the machine is shared). With ``--gap-ms`` the thread
sleeps that long before each sample, as the daemon's does between datagrams at 1000 Hz,
and each sample is timed alone: the same work on caches the sleep left cold.

With ``--inertia`` the calibration carries the payload's inertia, so the pipeline also
removes its inertial wrench (the motion estimator's fits, every 20 ms, included).
With ``--control`` the subscriber also reads the outputs for control
(``wrench/compensated_unfiltered``, ``wrench/tcp``, ``wrench/tcp_unfiltered`` in tracker
axes, ``pose/sensor_full``); with ``--uncertainty`` every compensated sample carries the
calibration's one-sigma bound (``[control] uncertainty_per_sample``).

Usage: ``python bench/pipeline_cost.py [--samples N] [--repeats K] [--gap-ms MS]
[--inertia] [--control] [--uncertainty]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any

import numpy as np

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.runtime.control_outputs import ControlSettings
from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings
from ftbridge.daemon.wire.messages import Message, encode_protobuf
from ftbridge.daemon.wire.topics import (
    TOPIC_POSE_SENSOR_FULL,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_COMPENSATED_UNFILTERED,
    TOPIC_WRENCH_TCP,
    TOPIC_WRENCH_TCP_UNFILTERED,
)
from ftbridge.drivers.base import DriverBase, Stamped
from ftbridge.drivers.emscon import PoseStatus, TrackerSample
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.drivers.netft_codec import (
    ForceUnit,
    RdtRecord,
    RdtScaling,
    TorqueUnit,
    encode_rdt_datagram,
    si_to_counts,
)
from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.estimator.kalman import KalmanParams
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.estimator.tool_point import ToolPoint

RATE_HZ = 1000
PERIOD_NS = 1_000_000_000 // RATE_HZ


CONTROL_TOPICS = frozenset(
    {
        TOPIC_WRENCH_COMPENSATED_UNFILTERED,
        TOPIC_WRENCH_TCP,
        TOPIC_WRENCH_TCP_UNFILTERED,
        TOPIC_POSE_SENSOR_FULL,
    }
)


class EncodingSink:
    """Encodes what a subscriber of ``wrench/compensated`` (and, with ``control``, of the
    outputs for control) gets; the 1 Hz status is not encoded. As the zenoh outputs, it
    takes the bytes the compiled core writes (:mod:`ftbridge.sample_core`), already
    encoded."""

    protobuf = True

    def __init__(self, control: bool = False) -> None:
        self.encoded = 0
        self._topics = {TOPIC_WRENCH_COMPENSATED} | (CONTROL_TOPICS if control else set())

    def wants(self, topic: str) -> bool:
        return topic in self._topics

    def publish(self, topic: str, sample: Message) -> None:
        if topic in self._topics:
            encode_protobuf(sample)
            self.encoded += 1

    def put_protobuf(self, topic: str, message_type: type[Message], data: bytes) -> None:
        if topic in self._topics:
            self.encoded += 1


class _Idle(DriverBase[bytes, Any]):
    """A driver that is never read (the pipeline is fed directly)."""

    def _open_transport(self) -> None: ...
    def _read_raw(self, timeout_s: float) -> bytes | None:
        return None

    def _decode(self, raw: bytes) -> list[Any]:
        return []

    def _close_transport(self) -> None: ...


def inputs(
    samples: int, inertia: bool = False
) -> tuple[list[bytes], list[TrackerSample], Calibration]:
    """Datagrams and tracker samples of a payload rotating at 15 deg/s (with ``inertia``,
    a calibration that knows the payload's inertia)."""
    rng = np.random.default_rng(0)
    payload = PayloadParams(176.0, np.array([0.03, 0.01, 0.04]), np.zeros(3), np.zeros(3))
    A_T_S = make_transform(exp_so3(np.array([0.1, 0.2, 0.3])), np.array([0.1, 0.0, 0.05]))
    effects = {"inertial": {"mass_kg": 17.95, "inertia_kgm2": np.diag([0.3, 0.28, 0.22]).tolist()}}
    calibration = Calibration(
        payload, A_T_S, None, A_T_S, source="bench", effects=effects if inertia else {}
    )
    scaling = RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
    datagrams, tracker = [], []
    for k in range(samples):
        angle = np.radians(15.0) * k / RATE_HZ
        R = exp_so3(np.array([angle, 0.3 * angle, 0.0]))
        A_LT_S = make_transform(R, np.array([4.0, 0.0, 0.2]))
        A_LT_T = A_LT_S @ np.linalg.inv(A_T_S)
        tracker.append(TrackerSample(PoseStatus.OK, A_LT_T, A_LT_T[:3, 3], None))
        wrench = gravity_wrench(payload, R) + rng.normal(0, 0.3, 6)
        record = RdtRecord(k + 1, 10 * k, 0, si_to_counts(wrench, scaling))
        datagrams.append(encode_rdt_datagram([record]))
    return datagrams, tracker, calibration


def run(
    samples: int,
    repeats: int,
    batch: int = 100,
    gap_s: float = 0.0,
    *,
    inertia: bool = False,
    control: bool = False,
    uncertainty: bool = False,
) -> list[float]:
    """Per-sample CPU time (us) of each batch of ``batch`` samples, over ``repeats`` runs;
    with ``gap_s`` a sleep before each sample, each timed alone (batches of one)."""
    if gap_s > 0:
        batch = 1
    datagrams, tracker, calibration = inputs(samples, inertia)
    if uncertainty:  # a diagonal covariance of the size a joint fit gives
        sigmas = np.repeat([0.05, 0.02, 2e-4, 0.005], 3)
        calibration = dataclasses.replace(calibration, payload_covariance=np.diag(sigmas**2))
    settings = PipelineSettings(
        kalman=KalmanParams(rate_hz=float(RATE_HZ)),
        control=ControlSettings(
            ToolPoint(np.array([0.0, 0.0, 0.2])), "tracker", uncertainty_per_sample=uncertainty
        ),
    )
    per_sample: list[float] = []
    for _ in range(repeats):
        ft = NetFtDriver(NetFtConfig("127.0.0.1", ft_sequence_stride=10, calibration_source="tcp"))
        ft._scaling = RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
        ft._configure_sequence(stride=10, counter_rate_hz=RATE_HZ * 10)
        pipeline = Pipeline(
            ft=ft,
            tracker=_Idle("tracker", options=ft.config.options),
            robot=None,
            calibration=calibration,
            sink=EncodingSink(control),
            settings=settings,
        )
        host_ns = time.monotonic_ns()
        for start in range(0, samples, batch):
            if gap_s > 0:
                time.sleep(gap_s)
            cpu0 = time.thread_time_ns()
            for k in range(start, min(start + batch, samples)):
                t_ns = host_ns + k * PERIOD_NS
                pipeline.add_tracker_sample(Stamped(t_ns, k, None, tracker[k]))
                ft._process([(datagrams[k], t_ns)])
                for stamped in ft.drain():
                    pipeline.process_ft_sample(stamped)
            per_sample.append((time.thread_time_ns() - cpu0) / 1e3 / batch)
    return per_sample


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--samples", type=int, default=20000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gap-ms", type=float, default=0.0, help="sleep before each sample")
    parser.add_argument("--inertia", action="store_true", help="remove the inertial wrench too")
    parser.add_argument("--control", action="store_true", help="subscribe to the control topics")
    parser.add_argument("--uncertainty", action="store_true", help="per-sample bound on")
    args = parser.parse_args()
    result = measure(
        args.samples,
        args.repeats,
        args.gap_ms / 1e3,
        inertia=args.inertia,
        control=args.control,
        uncertainty=args.uncertainty,
    )
    print(
        f"pipeline per sample (decode .. encode): median {result['median_us']:.1f} us, "
        f"p90 {result['p90_us']:.1f} us CPU"
    )
    return 0


def measure(
    samples: int,
    repeats: int,
    gap_s: float = 0.0,
    *,
    inertia: bool = False,
    control: bool = False,
    uncertainty: bool = False,
) -> dict[str, float]:
    """Median and p90 of :func:`run`, in microseconds of CPU per sample."""
    per_sample = run(
        samples, repeats, gap_s=gap_s, inertia=inertia, control=control, uncertainty=uncertainty
    )
    p50, p90 = np.percentile(per_sample, [50, 90]).tolist()
    return {"median_us": p50, "p90_us": p90, "samples": samples, "repeats": repeats}


if __name__ == "__main__":
    raise SystemExit(main())
