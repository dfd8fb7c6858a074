"""What the per-sample work costs once the Python around the compiled pieces is gone.

Issue 20's goals (1000 Hz at most twice the bare forwarder's CPU, 7000 Hz at most 50 % of a
core) were not met when this was written (before the batch window), and
:mod:`process_bound` showed that a faster ``Pipeline._process`` alone cannot meet the
first: the Python around it (the wait, the drivers' reads and accounting, the pose intake,
the turn) costs about as much as the whole forwarder. This
measures the other end: the bare forwarder (:mod:`floor_forwarder`) with the compiled pieces
of the daemon's processing called from its one short loop. Per datagram, the *thin* path:

- decodes the record with the compiled RDT decoder (``rdt_record``), scaling the counts;
- filters the raw wrench (the daemon's steady-state Kalman filter, paper variances, at the
  stream's rate), stepped on the device time from ``ft_sequence``;
- looks the sensor pose up in the synchroniser (compiled), into which a tracker pose goes
  every 4 ms (the T-Mac turning at 15 deg/s), as the daemon's intake puts them;
- removes the scenario's true payload's gravity at that pose (the compiled compensator);
- filters the result (a second filter) and writes its ``WrenchSample`` (the compiled
  encoder, the daemon's fields); one ``put``, as the forwarder's.

Not included, and so not bounded here: the clock models, the flags and their counters, the
tracker's records (their reading and decoding), the accounting, the status. The thin
path's extra CPU over the forwarder is what these pieces cost when nothing but one loop
calls them, so it says whether the goals are in reach of a daemon whose per-sample Python
is that thin.

Each run is one of :func:`e2e_bench.run_floor` (the sim, the forwarder or the thin path at
the daemon's priority, a subscriber; CPU the share of one core over the run), the two
alternated in ABBA order within each mode.

Usage::

    python bench/thin_path.py [--pairs 2] [--duration 20] [--modes 1000,7000] [--json P]
    python bench/thin_path.py forward HOST RDT_PORT LISTEN_ENDPOINT SECONDS   (one thin run)
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from e2e_bench import FLOOR, MODES, run_floor
from floor_forwarder import COUNTS_PER_FORCE, COUNTS_PER_TORQUE, KEY, count, start_rdt, stop_rdt

from ftbridge import sample_core
from ftbridge.daemon.runtime.sync import PoseSynchroniser, SyncFrames
from ftbridge.daemon.runtime.zenoh_session import listen_locators, open_session
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.kalman import KalmanParams, WrenchKalmanFilter
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

#: The box's internal sample rate: ``ft_sequence`` counts these (the sim says so).
INTERNAL_RATE_HZ = 7000
#: ``PoseSource.TRACKER`` on the wire.
TRACKER = 1
#: The tracker's period, and how far the T-Mac turns in it (15 deg/s).
TRACKER_PERIOD_NS = 4_000_000
TURN_PER_PERIOD_RAD = math.radians(15.0) * TRACKER_PERIOD_NS / 1e9


def _rotation_z(angle_rad: float) -> np.ndarray:
    A = np.eye(4)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    A[:2, :2] = ((c, -s), (s, c))
    return A


def forward(host: str, port: int, listen: str, seconds: float) -> int:
    """The thin path against the sim's Net F/T for ``seconds`` (see the module docstring)."""
    core = sample_core.compiled()
    if core is None:
        raise SystemExit("the compiled per-sample core is not built")
    decode, encode = core.rdt_record, core.encode_wrench_sample
    compensator = GravityCompensator(World(load_scenario("paper"), seed=0).truth.payload)
    scale = np.array([1.0 / COUNTS_PER_FORCE] * 3 + [1.0 / COUNTS_PER_TORQUE] * 3)
    session = open_session({"listen": {"endpoints": [listen]}})
    publisher = session.declare_publisher(KEY)
    udp = start_rdt(host, port)
    # The stream's rate, for the filters, from its first two records' ft_sequence step.
    first, second = (decode(udp.recv(2048), scale)[1] for _ in range(2))
    rate_hz = INTERNAL_RATE_HZ // (second - first)
    filter_raw = WrenchKalmanFilter(KalmanParams(rate_hz), steady_state=True)
    filter_external = WrenchKalmanFilter(KalmanParams(rate_hz), steady_state=True)
    poses = PoseSynchroniser(SyncFrames(A_T_S=np.eye(4)))
    next_pose_ns, turned = 0, 0
    print(f"forwarding on {listen_locators(session)[0]}", flush=True)
    end = time.monotonic() + seconds
    forwarded = 0
    try:
        while time.monotonic() < end:
            try:
                datagram = udp.recv(2048)
            except TimeoutError:
                continue
            t_ns = time.monotonic_ns()
            if t_ns >= next_pose_ns:
                turned += 1
                poses.add_tracker(t_ns, _rotation_z(turned * TURN_PER_PERIOD_RAD))
                next_pose_ns = t_ns + TRACKER_PERIOD_NS
            _, ft_sequence, _, _, raw = decode(datagram, scale)
            device_ns = ft_sequence * 1_000_000_000 // INTERNAL_RATE_HZ
            filter_raw.step(raw, device_ns)
            pose = poses.pose_at(t_ns)
            external = compensator.compensate(raw, pose.R_P_S)
            compensated = filter_external.step(external, device_ns)
            publisher.put(
                encode(
                    forwarded, t_ns, t_ns, "sensor", compensated, TRACKER, (), ft_sequence, 0,
                    (), (), "",
                )
            )  # fmt: skip
            forwarded += 1
    finally:
        stop_rdt(udp)
        session.close()  # type: ignore[no-untyped-call]
    print(f"forwarded {forwarded}", flush=True)
    return 0


def compare(pairs: int, duration_s: float, modes: list[str]) -> list[dict[str, Any]]:
    """The forwarder and the thin path alternated, ``pairs`` of each per mode."""
    runs = []
    for pair in range(pairs):
        for mode in modes:
            order = [("floor", FLOOR), ("thin", Path(__file__))]
            for name, script in order if pair % 2 == 0 else order[::-1]:
                result = run_floor(MODES[mode], duration_s, script=script)
                run = {
                    "path": name,
                    "mode": mode,
                    "pair": pair,
                    "at_utc": time.strftime("%H:%M:%S", time.gmtime()),
                    "cpu_pct": result["floor_cpu_pct"],
                    "received": result["floor_received"],
                    "complete": result["floor_complete"],
                }
                print(json.dumps(run), flush=True)
                runs.append(run)
    return runs


def main() -> int:
    if sys.argv[1:2] == ["forward"]:
        host, port, listen, seconds = sys.argv[2:6]
        return forward(host, int(port), listen, float(seconds))
    if sys.argv[1:2] == ["count"]:
        return count(sys.argv[2], float(sys.argv[3]))
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per run")
    parser.add_argument("--modes", default="1000,7000")
    parser.add_argument("--json", type=Path, help="write the runs here")
    args = parser.parse_args()
    runs = compare(args.pairs, args.duration, args.modes.split(","))
    if args.json is not None:
        args.json.write_text(json.dumps(runs, indent=2) + "\n")
    for mode in args.modes.split(","):
        cpu = {
            path: [r["cpu_pct"] for r in runs if r["mode"] == mode and r["path"] == path]
            for path in ("floor", "thin")
        }
        ratios = [t / f for f, t in zip(cpu["floor"], cpu["thin"], strict=True)]
        print(
            f"{mode} Hz: forwarder {statistics.median(cpu['floor']):.1f} %, thin path "
            f"{statistics.median(cpu['thin']):.1f} % of a core (medians); thin / forwarder "
            f"per pair {', '.join(f'{r:.2f}' for r in ratios)}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
