"""Soak: the daemon for a long run at 1000 Hz with device faults injected every few seconds.

The virtual cell runs in this process (its emulators' fault hooks are at hand), the daemon
(``ftbridge run``) in its own, on loopback. Every ``--fault-every`` seconds one fault of a
fixed cycle is injected; the daemon's status (``srv/status``) before and after tells
whether, and how, it was detected. Every 10 s the daemon's resident memory and its queue
lengths are sampled. The summary -- faults injected against detected per kind, memory
growth (a line fitted to the second half of the run), the longest queues -- is printed and
written to ``bench/soak-results.json``.

    python bench/soak.py --duration 1800        # the full run (make soak)
    python bench/soak.py --duration 120         # a quick look
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.lifeline import child_environment
from ftbridge.daemon.runtime.zenoh_session import open_session
from ftbridge.sim_devices.cell import CellAddresses, VirtualCell
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

RESULTS = Path(__file__).resolve().parent / "soak-results.json"
CELL = "soak"
LOOPBACK = "127.0.0.1"
#: Where in the paper scenario the soak starts: its free rotation, then holding still.
START_AT_S = 96.0
MEMORY_PERIOD_S = 10.0
SETTLE_S = 1.5  # from a fault to looking at the status


@dataclass(frozen=True)
class Fault:
    """One kind of fault: how to inject it and which status counter must show it."""

    name: str
    stream: str  # the status stream whose counter shows it: "netft", "emscon", "egm"
    counter: str
    expected: int  # by how much the counter must grow
    inject: Callable[[VirtualCell], None]


def _egm_restart(cell: VirtualCell) -> None:
    assert cell.egm is not None
    cell.egm.stop_session()
    time.sleep(0.3)
    cell.egm.start_session()


FAULTS = (
    Fault("netft loss (5 records)", "netft", "gaps", 5, lambda c: c.netft.skip_next(5)),
    Fault("netft duplicates (3)", "netft", "duplicates", 3, lambda c: c.netft.duplicate_next(3)),
    Fault(
        "netft truncated datagram",
        "netft",
        "malformed",
        1,
        lambda c: c.netft.inject_datagram(b"\0"),
    ),
    Fault("egm restart", "egm", "resyncs", 1, _egm_restart),
    Fault(
        "egm garbage datagram",
        "egm",
        "malformed",
        1,
        lambda c: c.egm.inject_datagram(b"\xff" * 9) if c.egm is not None else None,
    ),
    Fault("tracker loss (20 records)", "emscon", "gaps", 20, lambda c: c.emscon.skip_next(20)),
    Fault(
        "tracker connection reset", "emscon", "reconnects", 1, lambda c: c.emscon.drop_connection()
    ),
    Fault(
        "tracker garbage bytes",
        "emscon",
        "malformed",
        1,
        lambda c: c.emscon.inject_bytes(b"\xde\xad\xbe\xef" * 4),
    ),
)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((LOOPBACK, 0))
        port: int = probe.getsockname()[1]
        return port


def _write_config(folder: Path, cell: VirtualCell, egm_port: int) -> Path:
    truth = cell.world.truth
    state = folder / "state"
    CalibrationStore(state).replace(
        Calibration(truth.payload, truth.A_F_S, truth.A_LT_B, truth.A_T_S, source="truth"),
        expected_version=0,
    )
    host, rdt = cell.netft.rdt_address
    path = folder / "ftbridge.toml"
    path.write_text(
        f"""
[cell]
name = "{CELL}"
[state]
dir = "{state}"
[output]
encoding = "json"
[netft]
host = "{host}"
rdt_port = {rdt}
http_port = {cell.netft.http_address[1]}
tcp_port = {cell.netft.tcp_address[1]}
[tracker]
host = "{host}"
port = {cell.emscon.address[1]}
[robot]
host = "{LOOPBACK}"
port = {egm_port}
controller_host = "{LOOPBACK}"
"""
    )
    return path


class Daemon:
    """``ftbridge run`` as a child process, and its status over zenoh."""

    def __init__(self, config: Path) -> None:
        self.process = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ftbridge",
                "run",
                "--config",
                str(config),
                "--listen",
                f"tcp/{LOOPBACK}:0",
            ],
            stderr=subprocess.PIPE,
            text=True,
            env=child_environment(),
        )
        assert self.process.stderr is not None
        for line in self.process.stderr:
            match = re.search(r"on (tcp/127\.0\.0\.1:\d+)", line)
            if match:
                self.endpoint = match.group(1)
                break
        else:
            raise SystemExit("ftbridge run did not start")
        self.session = open_session(
            {"connect": {"endpoints": [self.endpoint]}, "listen": {"endpoints": []}}
        )

    def status(self) -> dict[str, Any]:
        for reply in self.session.get(f"ftbridge/{CELL}/srv/status", timeout=5.0):
            if reply.ok is not None:
                doc: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                return doc
        raise RuntimeError("no status reply")

    def rss_mb(self) -> float:
        text = Path(f"/proc/{self.process.pid}/status").read_text()
        match = re.search(r"VmRSS:\s+(\d+) kB", text)
        return int(match.group(1)) / 1024 if match else float("nan")

    def stop(self) -> int:
        self.session.close()  # type: ignore[no-untyped-call]
        self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


def _stream(status: dict[str, Any], prefix: str) -> dict[str, Any]:
    stream: dict[str, Any] = next(s for s in status["streams"] if s["name"].startswith(prefix))
    return stream


def run_soak(duration_s: float, fault_every_s: float, seed: int) -> dict[str, Any]:
    """Run the soak and return its summary."""
    world = World(load_scenario("paper"), seed=seed, start_s=time.monotonic() - START_AT_S)
    egm_port = _free_udp_port()
    addresses = CellAddresses(host=LOOPBACK, egm_to=(LOOPBACK, egm_port))
    injected = {f.name: 0 for f in FAULTS}
    detected = {f.name: 0 for f in FAULTS}
    memory: list[tuple[float, float]] = []
    queued_max: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as folder, VirtualCell(world, addresses) as cell:
        daemon = Daemon(_write_config(Path(folder), cell, egm_port))
        start = time.monotonic()
        next_fault = start + fault_every_s
        next_memory = start
        k = 0
        try:
            while (now := time.monotonic()) < start + duration_s:
                if now >= next_memory:
                    next_memory += MEMORY_PERIOD_S
                    memory.append((now - start, daemon.rss_mb()))
                    for s in daemon.status()["streams"]:
                        queued_max[s["name"]] = max(queued_max.get(s["name"], 0), s["queued"])
                    print(
                        f"soak: {now - start:6.0f} s of {duration_s:g}; "
                        f"rss {memory[-1][1]:.1f} MB; "
                        f"faults {sum(injected.values())} injected, "
                        f"{sum(detected.values())} detected",
                        flush=True,
                    )
                if now >= next_fault:
                    fault = FAULTS[k % len(FAULTS)]
                    k += 1
                    before = _stream(daemon.status(), fault.stream)[fault.counter]
                    fault.inject(cell)
                    injected[fault.name] += 1
                    time.sleep(SETTLE_S)
                    after = _stream(daemon.status(), fault.stream)[fault.counter]
                    if after - before >= fault.expected:
                        detected[fault.name] += 1
                    next_fault = time.monotonic() + fault_every_s - SETTLE_S
                time.sleep(0.05)
            final = daemon.status()
        finally:
            code = daemon.stop()
    t = np.array([m[0] for m in memory])
    rss = np.array([m[1] for m in memory])
    half = t >= t[-1] / 2
    slope = float(np.polyfit(t[half], rss[half], 1)[0]) * 3600 if half.sum() >= 2 else None
    pipeline = final.get("pipeline") or {}
    return {
        "duration_s": duration_s,
        "fault_every_s": fault_every_s,
        "faults": {
            name: {"injected": injected[name], "detected": detected[name]} for name in injected
        },
        "rss_mb": {"first": float(rss[0]), "last": float(rss[-1]), "max": float(rss.max())},
        "rss_growth_mb_per_hour_second_half": slope,
        "queued_max": queued_max,
        "pipeline": pipeline,
        "daemon_exit_code": code,
        "machine": "shared 2-core machine, other work running",
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=1800.0, metavar="S")
    parser.add_argument("--fault-every", type=float, default=4.0, metavar="S")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.fault_every <= SETTLE_S:
        parser.error(f"--fault-every must be longer than the {SETTLE_S} s a fault settles")
    summary = run_soak(args.duration, args.fault_every, args.seed)
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    missed = {n: v for n, v in summary["faults"].items() if v["detected"] < v["injected"]}
    print(f"soak: written {args.out}; faults missed: {missed or 'none'}")
    return 0 if not missed and summary["daemon_exit_code"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
