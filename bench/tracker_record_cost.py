"""CPU cost of one tracker record on the pipeline thread, over recorded stream bytes.

The bytes are the emScon stream as the tracker (and ``ftbridge sim``) sends it: one
``ProbeContinuousResultT`` of one 6DoF record per packet, the T-Mac turning. Each record
goes through what the pipeline thread does once ``recv`` returned it: the driver's decode
and accounting (``EmsconDriver._decode`` from ``DriverBase._process``), then the pose intake
(the tracker's ``StreamClock.update`` and ``PoseSynchroniser.add_tracker``, as
``Pipeline.add_tracker_sample`` does). Both cores run (``ftbridge.sample_core``: compiled
and ``python``), interleaved, on the same bytes.

Everything runs in this thread, so ``time.thread_time`` is the work alone; each figure is
the median over repeats of the mean over a batch (the machine is shared). With
``--gap-ms`` the thread sleeps that long before each record, as the daemon's does between
records, and each record is timed alone: the same work on caches the sleep left cold.

Usage: ``python bench/tracker_record_cost.py [--records N] [--repeats K] [--gap-ms MS]``
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from ftbridge import sample_core
from ftbridge.daemon.runtime.clock import ClockConfig, stream_clock
from ftbridge.daemon.runtime.sync import PoseSynchroniser, SyncFrames
from ftbridge.drivers.base import Stamped
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver, TrackerSample
from ftbridge.drivers.emscon_codec import (
    ContinuousProbeResult,
    MeasMode,
    ProbeMeasValue,
    encode_reply,
)

PERIOD_US = 4000  # the tracker's time separation, 4 ms


def record(k: int) -> ProbeMeasValue:
    """The ``k``-th record: the T-Mac turning about y at 0.25 rad/s, 6D valid."""
    angle = 0.3 + 1e-3 * k
    t_us = 1_000_000_000 + k * PERIOD_US
    return ProbeMeasValue(
        status=0,
        trigger_status=0,
        rotation_status=1,
        time_s=t_us // 1_000_000,
        time_us=t_us % 1_000_000,
        position=(1.2 + 1e-4 * k, -0.4, 0.9),
        position_std_dev=(1e-5, 1e-5, 1e-5),
        position_std_dev_total=1.7e-5,
        position_covariance=(0.0, 0.0, 0.0),
        quaternion_wxyz=(math.cos(angle / 2), 0.0, math.sin(angle / 2), 0.0),
        rotation_angles=(0.0, angle, 0.0),
        rotation_angle_std_dev=(1e-4, 1e-4, 1e-4),
        rotation_angle_std_dev_total=1.7e-4,
        rotation_angle_covariance=(0.0, 0.0, 0.0),
    )


def stream(n: int) -> list[bytes]:
    """``n`` packets of one record each, as ``recv`` returns them."""
    return [
        encode_reply(
            ContinuousProbeResult(
                0,
                MeasMode.SIX_D_CONTINUOUS_TIME,
                False,
                1,
                0,
                0,
                0,
                0,
                20.0,
                1013.0,
                50.0,
                (record(k),),
            )
        )
        for k in range(n)
    ]


class Thread:
    """The pipeline thread's tracker path, with the core chosen when it is built."""

    def __init__(self, core: sample_core.CoreName) -> None:
        with sample_core.using(core):
            self.driver = EmsconDriver(EmsconConfig("127.0.0.1"))
            A_T_S = np.eye(4)
            A_T_S[:3, 3] = (0.01, 0.02, 0.15)
            self.sync = PoseSynchroniser(SyncFrames(A_T_S=A_T_S))
            self.clock = stream_clock(ClockConfig())
        self.host_ns = 10**12

    def decode(self, chunk: bytes) -> list[Stamped[TrackerSample]]:
        self.host_ns += PERIOD_US * 1000
        return self.driver._process([(chunk, self.host_ns)], queue=False)[1]

    def intake(self, samples: list[Stamped[TrackerSample]]) -> None:
        for s in samples:
            assert s.device_time_ns is not None  # a record, not a beam-break event
            t = self.clock.update(s.device_time_ns, s.host_ns)
            self.sync.add_tracker(t, s.payload.A_LT_T)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--records", type=int, default=2000, help="records per repeat")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--gap-ms", type=float, default=0.0, help="sleep before each record")
    args = parser.parse_args()
    cores: list[sample_core.CoreName] = ["python"]
    if sample_core.available():
        cores.append("compiled")
    chunks = stream(args.records * args.repeats)
    threads = {core: Thread(core) for core in cores}
    results: dict[str, dict[str, list[float]]] = {
        core: {"decode": [], "intake": []} for core in cores
    }
    for r in range(args.repeats):
        batch = chunks[r * args.records : (r + 1) * args.records]
        for core in cores:  # interleaved
            thread = threads[core]
            decode_ns = intake_ns = 0
            for chunk in batch:
                if args.gap_ms > 0:
                    time.sleep(args.gap_ms / 1e3)
                t0 = time.thread_time_ns()
                samples = thread.decode(chunk)
                t1 = time.thread_time_ns()
                thread.intake(samples)
                t2 = time.thread_time_ns()
                decode_ns += t1 - t0
                intake_ns += t2 - t1
            results[core]["decode"].append(decode_ns / len(batch) / 1e3)
            results[core]["intake"].append(intake_ns / len(batch) / 1e3)
    print(f"us CPU per record, median of {args.repeats} x {args.records} (gap {args.gap_ms} ms):")
    print(f"{'core':<10}{'decode':>10}{'into sync':>12}{'total':>10}")
    for core in cores:
        d = statistics.median(results[core]["decode"])
        i = statistics.median(results[core]["intake"])
        print(f"{core:<10}{d:>10.1f}{i:>12.1f}{d + i:>10.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
