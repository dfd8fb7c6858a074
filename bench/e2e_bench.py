"""The daemon end to end: throughput, per-sample latency, CPU and memory, and accuracy.

Three processes on loopback, as in production: ``ftbridge sim`` (the virtual cell of the
paper scenario, in its free rotation), ``ftbridge run`` (the daemon, with the scenario's
true calibration) and ``bench/latency_subscriber.py`` (a zenoh subscriber of
``wrench/compensated``). Per run:

- the sim logs the CLOCK_MONOTONIC send time of every RDT record (``--send-log``; the wire
  format is unchanged), the daemon publishes each wrench with the sensor's ``ft_sequence``
  (``sensor_seq``), and the subscriber notes its receive time on the same host-wide clock:
  the join on ``ft_sequence`` is the latency of each sample, sensor socket to subscriber
  callback, through the daemon's receive thread, queue, pipeline and zenoh;
- sent = the records the emulator sent between 1 s after the subscriber began listening
  and 1 s before it stopped (so nothing in flight at either edge counts as lost);
  received = those the subscriber got; dropped = sent - received; ``sim_skipped`` = the
  records due in the same window that the emulator itself never sent (it fell behind),
  from the gaps of ``ft_sequence`` in its send log;
- scheduling: the modes without a suffix run as the systemd unit runs the daemon, under
  ``SCHED_FIFO`` (``[realtime] priority = 30`` in its configuration), with the subscriber
  (a control application) at 20 and the sim (standing in for devices, whose clocks do not
  wait for this PC) at 10, all through ``chrt``; ``_normal`` modes run all three under the
  normal scheduler. Without permission for ``SCHED_FIFO`` every mode runs normal and the
  results say so (``realtime``);
- ``1000_lowlatency``: the 1000 Hz fifo run on zenoh's low-latency transport (both
  sessions), which the daemon does not use by default (``LOW_LATENCY_TOML``);
- CPU (share of one core) and RSS of the daemon from ``/proc`` once a second, next to the
  sim's and the whole machine's busy share over the same seconds (the machine is shared);
  ``cpu_pct`` (and ``floor_cpu_pct``) is the share over the whole sampled run, the
  per-second shares (``cpu_pct_daemon``, ``floor_cpu_pct_seconds``) their spread: the
  kernel counts CPU time in 10 ms ticks, 1 % of a core in a 1 s interval
  (:class:`proc_stats.CpuSampler`);
- the floor (the 1000 and 7000 Hz modes): right after the daemon's run, the bare forwarder
  of bench/floor_forwarder.py (receive, unpack, scale, one 56-byte put) against a new sim at
  the same rate and priorities, with a subscriber; ``floor_cpu_pct`` is its CPU and
  ``cpu_x_floor`` the daemon's as a multiple of it;
- accuracy (the 1000 Hz run): the compensated wrench against what an exact gravity
  compensator leaves of the true load (the inertial load of the motion, which the paper's
  model does not remove), averaged over 50 ms windows, after the filter's first 3 s and
  before the free rotation ramps down at the scenario's end (a 60 s run reaches it);
  samples flagged ``pose_stale`` are counted and left out.

Usage::

    python bench/e2e_bench.py [--duration S] [--modes 1000,7000,7000_buffered] [--json P]

60 s per mode is the full setting of the issue; ``make bench`` uses a shorter one to stay
within its time budget and says which in ``results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from proc_stats import CpuSampler

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.lifeline import child_environment
from ftbridge.estimator.payload import gravity_wrench
from ftbridge.sim_devices.scenario import ScriptedTrajectory, WaveSegment, load_scenario
from ftbridge.sim_devices.send_log import join_latencies, read_send_log
from ftbridge.sim_devices.world import World

FTBRIDGE = str(Path(sys.executable).with_name("ftbridge"))
SUBSCRIBER = Path(__file__).resolve().with_name("latency_subscriber.py")
FLOOR = Path(__file__).resolve().with_name("floor_forwarder.py")
#: Seconds into the paper scenario where the runs start: the free rotation (its Fig. 7).
START_AT_S = 93.0
SEED = 0
#: Records sent this close to either end of the listening window are not counted.
EDGE_S = 1.0
#: Leading seconds the accuracy leaves out: the paper's slow filter settling from zero.
SETTLE_S = 3.0
#: Window of the accuracy figures, s.
WINDOW_S = 0.05


#: SCHED_FIFO priorities of the realtime modes: daemon above subscriber above sim.
DAEMON_PRIORITY, SUBSCRIBER_PRIORITY, SIM_PRIORITY = 30, 20, 10


#: zenoh's low-latency transport, in the daemon's configuration and the subscriber's
#: session: no transmission thread, each put written from the pipeline thread. Not a
#: default -- a subscriber that stops reading blocks the put (README, "Performance");
#: measured beside the defaults so the trade shows in every run.
LOW_LATENCY_TOML = """
[zenoh.transport.unicast]
lowlatency = true
[zenoh.transport.unicast.qos]
enabled = false
"""


@dataclass(frozen=True)
class Mode:
    name: str
    rate_hz: int
    rdt_mode: str  # "realtime" or "buffered"
    fifo: bool  # SCHED_FIFO for the three processes (when allowed)
    low_latency_zenoh: bool = False


MODES = {
    "1000": Mode("1000", 1000, "realtime", fifo=True),
    "7000": Mode("7000", 7000, "realtime", fifo=True),
    "7000_buffered": Mode("7000_buffered", 7000, "buffered", fifo=True),
    "1000_normal": Mode("1000_normal", 1000, "realtime", fifo=False),
    "7000_normal": Mode("7000_normal", 7000, "realtime", fifo=False),
    "1000_lowlatency": Mode("1000_lowlatency", 1000, "realtime", fifo=True, low_latency_zenoh=True),
}


#: Modes whose daemon CPU is stated against the bare forwarder's, run right after them.
FLOOR_MODES = ("1000", "7000")
#: The share of the records due that the floor's subscriber must get for the ratio to count
#: (a forwarder that fell behind did less work than the daemon: no ratio then).
FLOOR_COMPLETE = 0.95


def fifo_refused() -> str | None:
    """Why this machine will not run a process under SCHED_FIFO (None: it will)."""
    if shutil.which("chrt") is None:
        return "chrt (util-linux) is not installed"
    probe = subprocess.run(
        ["chrt", "-f", str(DAEMON_PRIORITY), "true"], capture_output=True, text=True, check=False
    )
    return None if probe.returncode == 0 else probe.stderr.strip() or "chrt -f failed"


def _chrt(priority: int, fifo: bool) -> list[str]:
    return ["chrt", "-f", str(priority)] if fifo else []


def _wait_for(stream: Any, pattern: str, what: str, seen: list[str]) -> re.Match[str]:
    for line in stream:
        seen.append(line.rstrip())
        match = re.search(pattern, line)
        if match:
            return match
    raise RuntimeError(f"{what} ended before printing {pattern!r}: {seen[-20:]}")


def _stop(process: subprocess.Popen[str]) -> tuple[str, str]:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        return process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.communicate()


def start_sim(
    rate_hz: int, send_log: Path | None, duration_s: float, *, fifo: bool = False
) -> tuple[subprocess.Popen[str], World, list[str]]:
    """``ftbridge sim`` of the paper scenario's free rotation, once it is ready; the world
    rebuilt here on the sim's clock origin; the lines it printed."""
    log_args = ["--send-log", str(send_log)] if send_log is not None else []
    sim = subprocess.Popen(
        [
            *_chrt(SIM_PRIORITY, fifo), FTBRIDGE, "sim",
            "--seed", str(SEED), "--start-at", str(START_AT_S),
            "--netft-rate", str(rate_hz), "--duration", str(duration_s), *log_args,
        ],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_environment(),
    )  # fmt: skip
    try:
        lines: list[str] = []
        _wait_for(sim.stdout, r"^ready$", "ftbridge sim", lines)
        origin = re.search(r"world clock starts at monotonic ([0-9.e+]+) s", lines[0])
        if origin is None:
            raise RuntimeError(f"ftbridge sim did not print its clock: {lines}")
    except BaseException:
        _stop(sim)
        raise
    return sim, World(load_scenario("paper"), seed=SEED, start_s=float(origin.group(1))), lines


def sim_ports(sim_lines: list[str]) -> dict[str, Any]:
    """Host, RDT, HTTP and emScon ports from what ``ftbridge sim`` printed."""
    text = "\n".join(sim_lines)
    rdt = re.search(r"netft rdt udp://([\d.]+):(\d+)", text)
    http = re.search(r"http://[\d.]+:(\d+)", text)
    emscon = re.search(r"emscon tcp://[\d.]+:(\d+)", text)
    if rdt is None or http is None or emscon is None:
        raise RuntimeError(f"ftbridge sim did not print its addresses: {sim_lines}")
    return {
        "host": rdt.group(1),
        "rdt": int(rdt.group(2)),
        "http": int(http.group(1)),
        "emscon": int(emscon.group(1)),
    }


def _zenoh_toml(mode: Mode) -> str:
    """The ``[zenoh]`` table of the daemon's configuration, also given to the subscriber."""
    return LOW_LATENCY_TOML if mode.low_latency_zenoh else ""


def _config(folder: Path, world: World, sim_lines: list[str], mode: Mode) -> Path:
    """The daemon's configuration for the sim's ports, with the true calibration stored."""
    ports = sim_ports(sim_lines)
    truth = world.truth
    state = folder / "state"
    CalibrationStore(state).replace(
        Calibration(truth.payload, truth.A_F_S, truth.A_LT_B, truth.A_T_S, source="truth"),
        expected_version=0,
    )
    path = folder / "ftbridge.toml"
    path.write_text(
        f"""
[cell]
name = "bench"
[state]
dir = "{state}"
[filter]
rate_hz = {float(mode.rate_hz)}
[netft]
host = "{ports["host"]}"
rdt_port = {ports["rdt"]}
http_port = {ports["http"]}
mode = "{mode.rdt_mode}"
[tracker]
host = "{ports["host"]}"
port = {ports["emscon"]}
[robot]
enabled = false
[realtime]
priority = {DAEMON_PRIORITY if mode.fifo else 0}
"""
        + _zenoh_toml(mode)
    )
    return path


def _percentiles_ms(latency_ns: np.ndarray) -> dict[str, float]:
    if latency_ns.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p999": float("nan"), "max": 0.0}
    p50, p99, p999 = np.percentile(latency_ns / 1e6, [50.0, 99.0, 99.9]).tolist()
    return {"p50": p50, "p99": p99, "p999": p999, "max": float(latency_ns.max() / 1e6)}


def _summary(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    p50, p90 = np.percentile(values, [50.0, 90.0]).tolist()
    return {"median": p50, "p90": p90, "max": max(values), "mean": float(np.mean(values))}


def _steady_rotation_end_s(world: World) -> float:
    """World time where the scenario's closing free rotation starts to ramp down."""
    trajectory = world.scenario.trajectory
    if world.duration_s is None or not isinstance(trajectory, ScriptedTrajectory):
        return float("inf")
    last = trajectory.segments[-1]
    return world.duration_s - (last.ramp_s if isinstance(last, WaveSegment) else 0.0)


def accuracy(world: World, received: dict[str, np.ndarray], rate_hz: int) -> dict[str, Any]:
    """Compensated wrench against what an exact gravity compensator leaves, 50 ms windows."""
    t_ns = received["t_ns"]
    order = np.argsort(t_ns)
    t_ns = t_ns[order]
    # The free rotation is the scenario's last 60 s and ramps down over its last ramp_s:
    # the tail of a 60 s run, where the tool slows to a stop, is left out -- the paper's
    # slow filter lags the changing inertial load there by up to about 1 N, which is the
    # filter's delay, not the gravity model's error.
    end_s = _steady_rotation_end_s(world)
    in_scenario = np.array([world.to_world_time(t / 1e9) < end_s for t in t_ns], dtype=bool)
    keep = (t_ns - t_ns[0] > SETTLE_S * 1e9) & ~received["stale"][order] & in_scenario
    force = received["force"][order][keep]
    torque = received["torque"][order][keep]
    times = t_ns[keep]
    stale = int(received["stale"][order][t_ns - t_ns[0] > SETTLE_S * 1e9].sum())
    payload = world.truth.payload
    expected = np.empty((times.size, 6))
    for k, t in enumerate(times):
        tw = world.to_world_time(t / 1e9)
        expected[k] = world.true_load_wrench(tw) - gravity_wrench(
            payload, world.true_sensor_pose(tw)[:3, :3]
        )
    error = np.hstack([force, torque]) - expected
    per_window = max(1, round(WINDOW_S * rate_hz))
    windows = error.shape[0] // per_window
    means = error[: windows * per_window].reshape(windows, per_window, 6).mean(axis=1)
    f_norm = np.linalg.norm(means[:, :3], axis=1)
    t_norm = np.linalg.norm(means[:, 3:], axis=1)
    return {
        "force_rms": float(np.sqrt(np.mean(f_norm**2))),
        "force_max": float(f_norm.max()),
        "torque_rms": float(np.sqrt(np.mean(t_norm**2))),
        "torque_max": float(t_norm.max()),
        "units": "N and N*m, norm of the 3-vector error of each 50 ms window mean",
        "windows": int(windows),
        "samples": int(times.size),
        "stale_samples_left_out": stale,
        "samples_after_the_steady_rotation_left_out": int((~in_scenario).sum()),
    }


def sim_skipped(ft_sequence: np.ndarray) -> int:
    """Records missing between the first and the last ``ft_sequence`` sent, in the order
    sent (the stride is the most common step; the counter wraps at 2**32)."""
    if ft_sequence.size < 2:
        return 0
    steps = np.mod(np.diff(ft_sequence.astype(np.int64)), 1 << 32)
    values, counts = np.unique(steps, return_counts=True)
    stride = int(values[counts.argmax()]) or 1
    return int(steps.sum() // stride + 1 - ft_sequence.size)


def run_mode(
    mode: Mode,
    duration_s: float,
    folder: Path,
    with_accuracy: bool,
    daemon_environment: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """One three-process run; the measurements of :mod:`e2e_bench` for ``mode``.

    ``daemon_environment`` is the daemon's environment (default: this process's); the sim
    and the subscriber get this process's.
    """
    send_log = folder / "send.npz"
    received_path = folder / "received.npz"
    sim, world, sim_lines = start_sim(mode.rate_hz, send_log, duration_s + 120, fifo=mode.fifo)
    daemon: subprocess.Popen[str] | None = None
    try:
        config = _config(folder, world, sim_lines, mode)
        daemon = subprocess.Popen(
            [FTBRIDGE, "run", "--config", str(config), "--listen", "tcp/127.0.0.1:0"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env=child_environment(daemon_environment),
        )  # fmt: skip
        daemon_lines: list[str] = []
        endpoint = _wait_for(
            daemon.stderr, r"on (tcp/127\.0\.0\.1:\d+)", "ftbridge run", daemon_lines
        ).group(1)
        subscriber = subprocess.Popen(
            [
                *_chrt(SUBSCRIBER_PRIORITY, mode.fifo), sys.executable, str(SUBSCRIBER),
                endpoint, str(duration_s), str(received_path),
                _zenoh_toml(mode),
            ],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        _wait_for(subscriber.stdout, r"^listening", "the subscriber", [])
        sampler = CpuSampler({"daemon": daemon.pid, "sim": sim.pid, "subscriber": subscriber.pid})
        sampler.start()
        began = time.monotonic()
        _, err = subscriber.communicate(timeout=duration_s + 120)
        sampled_s = time.monotonic() - began
        sampler.stop()
        if subscriber.returncode != 0:
            raise RuntimeError(f"the subscriber failed: {err}")
    finally:
        if daemon is not None:
            _stop(daemon)
        sim_out, sim_err = _stop(sim)
    if sim.returncode != 0:
        raise RuntimeError(f"ftbridge sim failed: {sim_err}")
    sent_log = read_send_log(send_log)
    with np.load(received_path) as data:
        received = {name: data[name] for name in data.files}
    start_ns, end_ns = received["window_ns"].tolist()
    in_window = (sent_log["send_ns"] >= start_ns + EDGE_S * 1e9) & (
        sent_log["send_ns"] <= end_ns - EDGE_S * 1e9
    )
    got, latency = join_latencies(
        sent_log["ft_sequence"][in_window],
        sent_log["send_ns"][in_window],
        received["sensor_seq"],
        received["receive_ns"],
    )
    status = json.loads(str(received["status"]))
    streams: list[dict[str, Any]] = status.get("streams", [])
    netft = next((s for s in streams if s["name"].startswith("netft")), {})
    emulator = next((line for line in sim_out.splitlines() if "stats netft" in line), "")
    result: dict[str, Any] = {
        "rate_hz": mode.rate_hz,
        "rdt_mode": mode.rdt_mode,
        "duration_s": duration_s,
        "counted_s": (end_ns - start_ns) / 1e9 - 2 * EDGE_S,
        "sent": int(in_window.sum()),
        "received": int(got.sum()),
        "dropped": int(in_window.sum() - got.sum()),
        "sim_skipped": sim_skipped(sent_log["ft_sequence"][in_window]),
        "realtime": mode.fifo,
        "latency_ms": _percentiles_ms(latency[got]),
        "cpu_pct": sampler.mean_pct.get("daemon", float("nan")),
        "rss_mb": _summary(sampler.rss.get("daemon", [])).get("max", float("nan")),
        "cpu_pct_daemon": _summary(sampler.cpu_pct.get("daemon", [])),
        "cpu_pct_daemon_threads": sampler.thread_pct(sampled_s),
        "cpu_pct_sim": _summary(sampler.cpu_pct.get("sim", [])),
        "cpu_pct_subscriber": _summary(sampler.cpu_pct.get("subscriber", [])),
        "machine_busy_pct_all_cores": _summary(sampler.machine_pct),
        "machine_steal_pct_all_cores": _summary(sampler.steal_pct),
        "daemon_netft_counters": {
            k: netft.get(k) for k in ("received", "accepted", "gaps", "dropped", "malformed")
        },
        "emulator": emulator.strip(),
    }
    if with_accuracy:
        result["accuracy"] = accuracy(world, received, mode.rate_hz)
    return result


def run_floor(mode: Mode, duration_s: float, script: Path = FLOOR) -> dict[str, Any]:
    """The bare forwarder (bench/floor_forwarder.py) against the same sim, scheduled as the
    daemon is in ``mode``, with a subscriber: its CPU is the floor of the daemon's stack.

    ``script`` is run as ``forward`` and ``count`` (floor_forwarder.py's command line):
    another per-sample path measured the same way (bench/thin_path.py)."""
    sim, _, sim_lines = start_sim(mode.rate_hz, None, duration_s + 120, fifo=mode.fifo)
    forwarder: subprocess.Popen[str] | None = None
    counter: subprocess.Popen[str] | None = None
    try:
        ports = sim_ports(sim_lines)
        forwarder = subprocess.Popen(
            [
                *_chrt(DAEMON_PRIORITY, mode.fifo), sys.executable, str(script), "forward",
                ports["host"], str(ports["rdt"]), "tcp/127.0.0.1:0", str(duration_s + 60),
            ],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        locator = _wait_for(forwarder.stdout, r"on (tcp/\S+)", "the floor forwarder", []).group(1)
        counter = subprocess.Popen(
            [
                *_chrt(SUBSCRIBER_PRIORITY, mode.fifo), sys.executable, str(script), "count",
                locator, str(duration_s),
            ],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        _wait_for(counter.stdout, r"^listening", "the floor subscriber", [])
        sampler = CpuSampler({"floor": forwarder.pid})
        sampler.start()
        try:
            out, err = counter.communicate(timeout=duration_s + 120)
        finally:
            sampler.stop()
        if counter.returncode != 0:
            raise RuntimeError(f"the floor subscriber failed: {err}")
    finally:
        for process in (counter, forwarder):
            if process is not None and process.poll() is None:
                _stop(process)
        _stop(sim)
    received = re.search(r"received (\d+)", out)
    got = int(received.group(1)) if received else 0
    return {
        "floor_cpu_pct": sampler.mean_pct.get("floor", float("nan")),
        "floor_cpu_pct_seconds": _summary(sampler.cpu_pct.get("floor", [])),
        "floor_received": got,
        # the floor did the daemon's work only if it forwarded (nearly) every record
        "floor_complete": got >= FLOOR_COMPLETE * mode.rate_hz * duration_s,
    }


def run(duration_s: float, modes: list[str]) -> dict[str, Any]:
    """Every mode in ``modes``; the realtime ones run normal when SCHED_FIFO is refused."""
    refused = fifo_refused()
    if refused is not None:
        print(f"e2e: SCHED_FIFO refused ({refused}): every mode runs normal", file=sys.stderr)
    results: dict[str, Any] = {}
    for name in modes:
        mode = MODES[name]
        if refused is not None:
            mode = dataclasses.replace(mode, fifo=False)
        print(f"e2e {name}: {duration_s:g} s ...", file=sys.stderr, flush=True)
        with tempfile.TemporaryDirectory(prefix=f"ftbridge-bench-{name}-") as folder:
            results[name] = run_mode(mode, duration_s, Path(folder), name == "1000")
        if name in FLOOR_MODES:
            floor = run_floor(mode, duration_s)
            if floor["floor_complete"]:
                floor["cpu_x_floor"] = results[name]["cpu_pct"] / floor["floor_cpu_pct"]
            results[name] |= floor
        if refused is not None:
            results[name]["realtime_refused"] = refused
        r = results[name]
        print(
            f"e2e {name}: sent {r['sent']} received {r['received']} dropped {r['dropped']}, "
            f"latency p50 {r['latency_ms']['p50']:.3f} p99 {r['latency_ms']['p99']:.3f} ms, "
            f"daemon CPU {r['cpu_pct']:.1f} %"
            + (f" ({r['cpu_x_floor']:.1f} x the floor)" if "cpu_x_floor" in r else ""),
            file=sys.stderr,
            flush=True,
        )
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--duration", type=float, default=60.0, help="seconds per mode")
    parser.add_argument("--modes", default=",".join(MODES), help="comma-separated modes")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    modes = [m for m in args.modes.split(",") if m]
    unknown = [m for m in modes if m not in MODES]
    if unknown or args.duration < 3 * EDGE_S:
        parser.error(f"modes are {', '.join(MODES)}; --duration must be >= {3 * EDGE_S} s")
    results = run(args.duration, modes)
    text = json.dumps(results, indent=2)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
