"""CPU of the MCAP recorder fed as the daemon feeds it, with and without batched wake-ups.

A producer thread stands for the pipeline: every ``1 / rate`` s (an absolute schedule, as
the daemon wakes for each F/T sample) it records what the daemon records per sample -- the
F/T input and the three wrenches -- and every 10th sample the sensor pose. The recorder
writes real MCAP files into a temporary folder. Both threads run under ``SCHED_FIFO``
(``--priority``, as ``[realtime] priority`` puts every thread of the daemon) where the
kernel allows it, else under the normal scheduler (the output says which).

Two variants, interleaved, ``--repeats`` times each: the writer thread woken for every
message (``BATCH_INTERVAL_S = 0``: it waits on the queue alone) and the shipped interval
(:data:`ftbridge.daemon.runtime.recorder.BATCH_INTERVAL_S`). Each run's figure is the
process CPU (both threads) per F/T sample; the producer's share is the same in both, so
the difference is the recorder's wake-ups. Medians over the repeats.

Usage: ``python bench/recorder_wakeups.py [--rate HZ] [--seconds S] [--repeats K]``
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import threading
import time
from pathlib import Path

from ftbridge.daemon.runtime import recorder as recorder_module
from ftbridge.daemon.runtime.realtime import enter_fifo
from ftbridge.daemon.runtime.recorder import DAEMON_CHANNELS, Recorder, RecorderOptions
from ftbridge.daemon.wire.messages import ForceTorqueInput, PoseSource, SensorPose, WrenchSample
from ftbridge.daemon.wire.topics import (
    TOPIC_INPUT_FT,
    TOPIC_POSE_SENSOR,
    TOPIC_WRENCH_COMPENSATED,
    TOPIC_WRENCH_FILTERED,
    TOPIC_WRENCH_RAW,
)

WRENCH_TOPICS = (TOPIC_WRENCH_RAW, TOPIC_WRENCH_FILTERED, TOPIC_WRENCH_COMPENSATED)


def feed(recorder: Recorder, rate_hz: float, seconds: float) -> int:
    """Record the daemon's messages of ``rate_hz`` samples a second for ``seconds``; the
    number of samples."""
    period_ns = round(1e9 / rate_hz)
    start_ns = time.monotonic_ns()
    n = round(rate_hz * seconds)
    for k in range(n):
        due_ns = start_ns + k * period_ns
        delay_ns = due_ns - time.monotonic_ns()
        if delay_ns > 0:
            time.sleep(delay_ns / 1e9)
        t_ns = time.monotonic_ns()
        wrench = (0.1 * k % 7, -2.0, 175.0, 0.01, 0.02, -0.03)
        recorder.record(
            TOPIC_INPUT_FT,
            ForceTorqueInput(
                host_ns=t_ns, sequence=k, device_time_ns=k * period_ns, wrench=wrench, status=0
            ),
        )
        for topic in WRENCH_TOPICS:
            recorder.record(
                topic,
                WrenchSample(
                    seq=k,
                    t_ns=t_ns,
                    frame="sensor",
                    force=wrench[:3],
                    torque=wrench[3:],
                    pose_source=PoseSource.TRACKER,
                    sensor_seq=k,
                ),
            )
        if k % 10 == 0:
            recorder.record(
                TOPIC_POSE_SENSOR,
                SensorPose(
                    seq=k,
                    t_ns=t_ns,
                    frame="tracker",
                    position=(1.0, 0.2, 0.3),
                    quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
                    source=PoseSource.TRACKER,
                ),
            )
    return n


def one_run(batch_s: float, rate_hz: float, seconds: float, priority: int) -> tuple[float, str]:
    """Process CPU per sample (us) of one run, and the scheduler it ran under."""
    recorder_module.BATCH_INTERVAL_S = batch_s
    found: dict[str, object] = {}

    def body() -> None:
        refused = enter_fifo(priority)  # before the recorder starts its thread
        with (
            tempfile.TemporaryDirectory() as folder,
            Recorder(RecorderOptions(Path(folder)), DAEMON_CHANNELS) as recorder,
        ):
            cpu0 = time.process_time()
            samples = feed(recorder, rate_hz, seconds)
            cpu1 = time.process_time()
        found["us"] = (cpu1 - cpu0) / samples * 1e6
        found["scheduler"] = "normal" if refused or priority == 0 else f"fifo {priority}"

    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    return float(found["us"]), str(found["scheduler"])  # type: ignore[arg-type]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=1000.0, help="F/T samples per second")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--priority", type=int, default=30, help="SCHED_FIFO, 0: normal")
    args = parser.parse_args()
    shipped = recorder_module.BATCH_INTERVAL_S
    results: dict[float, list[float]] = {0.0: [], shipped: []}
    scheduler = ""
    for _ in range(args.repeats):
        for batch_s in results:
            us, scheduler = one_run(batch_s, args.rate, args.seconds, args.priority)
            results[batch_s].append(us)
    print(
        f"recorder fed at {args.rate:g} Hz for {args.seconds:g} s x {args.repeats}, "
        f"{scheduler} scheduler, load {os.getloadavg()[0]:.1f}:"
    )
    for batch_s, values in results.items():
        label = "woken for every message" if batch_s == 0.0 else f"every {batch_s * 1e3:g} ms"
        runs = ", ".join(f"{v:.1f}" for v in values)
        print(f"  {label:26s} {statistics.median(values):6.1f} us CPU per sample ({runs})")


if __name__ == "__main__":
    main()
