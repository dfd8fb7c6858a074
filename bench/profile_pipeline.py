"""Profile the daemon's per-sample path: the pipeline thread, which reads every input.

``ftbridge sim`` (paper scenario, free rotation) runs as its own process, as in
:mod:`e2e_bench`; the daemon's parts run in this process, as ``ftbridge run`` wires them: the
real ``NetFtDriver`` and ``EmsconDriver`` started without receive threads (the pipeline
waits for both sockets at once, :mod:`ftbridge.daemon.runtime.input_wait`), the ``Pipeline`` with
the scenario's true calibration, publishing through ``ZenohOutputs`` on a zenoh session
(loopback; a subscriber of ``wrench/compensated`` in this process with ``--subscribe``).
The pipeline loop runs on the main thread, first unprofiled (its CPU time per sample: the
figure the README's before/after tables quote), then as long again under pyinstrument --
or, with ``--stages``, with the CPU time of each stage of the turn measured on the thread
(:mod:`stage_timer`: the wait, each driver's read, the pose intake, the sample's
processing, the clock models, the pose lookup, the filters, the compensation, the control
outputs, the puts), which is where the time goes once the caches are cold after every
sleep.

Usage::

    pip install pyinstrument     # not a dependency of the package (not needed for --stages)
    python bench/profile_pipeline.py [--rate 7000] [--seconds 10] [--subscribe] [--html out.html]
    python bench/profile_pipeline.py --rate 1000 --subscribe --stages

Prints pyinstrument's tree or the stages' table, every thread's CPU share over the
unprofiled run, and both phases' throughput and CPU time per sample, and how many F/T
samples the unprofiled turns found waiting (how much a batched processing of them could
share).
"""

from __future__ import annotations

import argparse
import collections
import sys
import threading
import time
from pathlib import Path
from typing import Any

from e2e_bench import _stop, sim_ports, start_sim
from proc_stats import CLK_TCK, cpu_ticks
from stage_timer import StageTimer

from ftbridge import sample_core
from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.runtime.clock import stream_clock
from ftbridge.daemon.runtime.control_outputs import ControlOutputs
from ftbridge.daemon.runtime.input_wait import InputWait
from ftbridge.daemon.runtime.outputs import ZenohOutputs
from ftbridge.daemon.runtime.pipeline import Pipeline, PipelineSettings
from ftbridge.daemon.runtime.sync import PoseSynchroniser
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.kalman import KalmanParams, WrenchKalmanFilter


def _thread_ticks() -> dict[int, tuple[str, int]]:
    """Thread id -> (name, CPU ticks) of every thread of this process."""
    ticks = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            ticks[int(task.name)] = (
                (task / "comm").read_text().strip(),
                cpu_ticks((task / "stat").read_text()),
            )
        except FileNotFoundError:
            continue
    return ticks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--rate", type=int, default=7000, help="Net F/T RDT rate, Hz")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--mode", choices=("realtime", "buffered"), default="realtime")
    parser.add_argument("--html", type=Path, help="also write pyinstrument's HTML here")
    parser.add_argument(
        "--subscribe", action="store_true", help="a subscriber of wrench/compensated (its puts)"
    )
    parser.add_argument(
        "--stages", action="store_true", help="CPU per stage of the turn instead of pyinstrument"
    )
    args = parser.parse_args()
    profiler = None if args.stages else _pyinstrument_profiler()

    sim, world, lines = start_sim(args.rate, None, args.seconds + 60)
    ports = sim_ports(lines)
    truth = world.truth
    calibration = Calibration(truth.payload, truth.A_F_S, truth.A_LT_B, truth.A_T_S, source="truth")
    session = open_session({}, "tcp/127.0.0.1:0")
    listener = None
    if args.subscribe:  # a second session, as a subscriber process would have
        endpoint = listen_locators(session)[0]
        listener = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
        listener.declare_subscriber("ftbridge/*/wrench/compensated", lambda sample: None)
    try:
        host = ports["host"]
        ft = NetFtDriver(
            NetFtConfig(host, rdt_port=ports["rdt"], http_port=ports["http"], mode=args.mode)
        )
        tracker = EmsconDriver(EmsconConfig(host, port=ports["emscon"]))
        outputs = ZenohOutputs(session, "profile", "protobuf")
        settings = PipelineSettings(kalman=KalmanParams(rate_hz=float(args.rate)))
        tracker.start(receive_thread=False)
        ft.start(receive_thread=False)
        with tracker, ft:
            pipeline = Pipeline(
                ft=ft,
                tracker=tracker,
                robot=None,
                calibration=calibration,
                sink=outputs,
                settings=settings,
            )
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:  # warm up: first poses, filter start
                pipeline.turn(timeout_s=0.05)
            # Unprofiled first: the pipeline thread's own CPU time per sample, and every
            # thread's CPU share over the same interval.
            plain_done = 0
            per_turn: collections.Counter[int] = collections.Counter()
            threads0 = _thread_ticks()
            plain_cpu0, plain_wall0 = time.thread_time(), time.monotonic()
            while time.monotonic() < plain_wall0 + args.seconds:
                done_now = pipeline.turn(timeout_s=0.05)
                per_turn[done_now] += 1
                plain_done += done_now
            plain_cpu_s = time.thread_time() - plain_cpu0
            plain_wall_s = time.monotonic() - plain_wall0
            threads1 = _thread_ticks()
            stages = None if profiler is not None else _stage_timer(pipeline)
            done = 0
            cpu0, wall0 = time.thread_time(), time.monotonic()
            if profiler is not None:
                profiler.start()
            deadline = wall0 + args.seconds
            while time.monotonic() < deadline:
                done += pipeline.turn(timeout_s=0.05)
            if profiler is not None:
                profiler.stop()
            cpu_s, wall_s = time.thread_time() - cpu0, time.monotonic() - wall0
            if stages is not None:
                stages.remove()
            health = ft.health()
        outputs.close()
    finally:
        if listener is not None:
            listener.close()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
        _stop(sim)
    if profiler is not None:
        print(profiler.output_text(unicode=False, color=False, show_all=False))
        if args.html:
            args.html.write_text(profiler.output_html())
    print(sample_core.describe())
    if stages is not None:
        print("CPU of the pipeline thread by stage, each inclusive of what it calls:")
        stages.report(done, "F/T sample")
    names = {threading.get_native_id(): "pipeline (main)"}
    print("unprofiled CPU per thread, % of one core:")
    for tid, (comm, ticks) in sorted(threads1.items()):
        share = 100.0 * (ticks - threads0.get(tid, (comm, 0))[1]) / CLK_TCK / plain_wall_s
        if share >= 0.5:
            print(f"  {names.get(tid, comm):<40}{share:6.1f}")
    turns = sum(per_turn.values())
    print(f"unprofiled turns: {turns}; F/T samples processed per turn, share of the turns:")
    for size in sorted(per_turn):
        print(f"  {size:>4}: {100.0 * per_turn[size] / turns:6.2f} %")
    in_batches = sum(size * n for size, n in per_turn.items() if size > 1)
    shared = 100.0 * in_batches / max(plain_done, 1)
    print(f"  F/T samples processed in a turn with others: {shared:.1f} %")
    print(
        f"unprofiled pipeline thread: {plain_done / plain_wall_s:.0f} samples/s, "
        f"{plain_cpu_s / max(plain_done, 1) * 1e6:.1f} us CPU per sample"
    )
    print(
        f"profiled pipeline thread: {done} samples in {wall_s:.1f} s ({done / wall_s:.0f}/s), "
        f"{cpu_s / max(done, 1) * 1e6:.1f} us CPU per sample (the profiler's or the stage "
        "timers' cost included); "
        f"driver gaps {health.gaps}, dropped {health.dropped}"
    )
    return 0


def _pyinstrument_profiler() -> Any:
    try:
        from pyinstrument import Profiler
    except ImportError:
        sys.exit('pyinstrument is not installed: pip install ".[dev]" (or use --stages)')
    return Profiler(interval=0.0005)


def _stage_timer(pipeline: Pipeline) -> StageTimer:
    """Timers on the stages of ``pipeline``'s :meth:`Pipeline.turn`, as the daemon runs it."""
    stages = StageTimer()
    stages.measure(Pipeline, "turn", "turn (everything)")
    stages.measure(InputWait, "wait", "  wait for input (poll)")
    stages.measure(NetFtDriver, "drain", "  Net F/T read + decode")
    stages.measure(Pipeline, "_take_poses", "  poses in (read + sync)")
    stages.measure(EmsconDriver, "drain", "    emScon read + decode")
    stages.measure(Pipeline, "add_tracker_sample", "    tracker sample into sync")
    if pipeline._step is not None:
        # the compiled step (FtStep) calls the stages below through the objects it took
        # when it was built, past any timer put on their classes: the turn's processing
        # of its samples (one FtStep call each) timed as one
        stages.measure(Pipeline, "_process_ready", "  F/T sample processing (FtStep)")
        return stages
    stages.measure(Pipeline, "_process", "  F/T sample processing")
    # also called in the pose intake: its time there counts in both stages
    clock_type = type(stream_clock())  # the compiled model's, or StreamClock
    stages.measure(clock_type, "update", "    clock models (F/T, and the poses' in their intake)")
    # the compiled synchroniser's lookup is its instance's own attribute
    synchroniser = pipeline._sync
    compiled_lookup = synchroniser is not None and "pose_at" in vars(synchroniser)
    stages.measure(
        synchroniser if compiled_lookup else PoseSynchroniser, "pose_at", "    pose lookup"
    )
    stages.measure(WrenchKalmanFilter, "step", "    Kalman steps (2 per sample)")
    stages.measure(GravityCompensator, "compensate", "    gravity compensation")
    stages.measure(ControlOutputs, "publish", "    control outputs (none subscribed)")
    stages.measure(ZenohOutputs, "publish", "    encode + put")
    # the compiled core's bytes (ftbridge.sample_core): its encoding is timed in _process
    stages.measure(ZenohOutputs, "put_protobuf", "    encode + put")
    return stages


if __name__ == "__main__":
    raise SystemExit(main())
