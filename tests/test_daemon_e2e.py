"""The daemon end to end: ``ftbridge sim``, ``ftbridge run`` and a zenoh subscriber, each in
its own process, talking over loopback.

The subscriber is ``examples/subscribe.py`` -- the example the README shows -- so the
example is checked too. The calibration given to the daemon is the scenario's truth (the
identification itself is tested in the estimator's tests), so what is measured here is the
pipeline: pose sync, filtering and compensation in motion, the rate, and the accounting.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sim_process import Daemon, SimLauncher, SimProcess, daemon_config, netft_records_lost

from ftbridge.daemon.calibration import CalibrationStore
from ftbridge.estimator.frames import FloatArray
from ftbridge.sim_devices.world import World

# Real-time streams between processes: a machine starved by foreign load can make a run
# miss its rates; such a run is repeated, at most twice, before it counts as failed.
pytestmark = [pytest.mark.multiprocess, pytest.mark.flaky(reruns=2, reruns_delay=2)]

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "subscribe.py"


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimProcess]]:
    launcher = SimLauncher()
    yield launcher.start
    launcher.close()


def write_config(tmp_path: Path, sim: SimProcess, *, extra: str = "", robot: bool = False) -> Path:
    """A daemon configuration for the sim's ports, with its true calibration stored."""
    return daemon_config(tmp_path, sim, cell="e2e", robot=robot, extra=extra)


def subscribe(endpoint: str, seconds: float) -> list[dict[str, Any]]:
    """Run the README's example subscriber for ``seconds``; its JSON lines, parsed."""
    result = subprocess.run(
        [sys.executable, str(EXAMPLE), endpoint, str(seconds)],
        capture_output=True,
        text=True,
        timeout=seconds + 30,
        check=True,
    )
    return [json.loads(line) for line in result.stdout.splitlines()]


def query(
    endpoint: str, service: str, request: dict[str, Any] | None = None, timeout_s: float = 5.0
) -> dict[str, Any]:
    """Call ``srv/<service>`` of the cell over a zenoh session of this process.

    Returns the reply document; an error reply raises ``AssertionError`` with its text.
    """
    from ftbridge.daemon.runtime.zenoh_session import open_session

    session = open_session({"connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []}})
    payload = json.dumps(request).encode() if request is not None else None
    try:
        for reply in session.get(f"ftbridge/e2e/srv/{service}", payload=payload, timeout=timeout_s):
            if reply.ok is not None:
                doc: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
                return doc
            assert reply.err is not None
            raise AssertionError(reply.err.payload.to_bytes().decode())
    finally:
        session.close()  # type: ignore[no-untyped-call]
    raise AssertionError(f"no {service} reply")


def utc_minus_monotonic(status: dict[str, Any]) -> float:
    """The daemon's UTC clock minus its monotonic clock (s), from a status message."""
    return float(status["utc_ns"] - status["t_ns"]) * 1e-9


def left_by_gravity(world: World, t: FloatArray) -> FloatArray:
    """What an exact gravity compensator leaves of the sensor's load at world times ``t``:
    the inertial load of the motion and any contact, (N, 6) (:meth:`World.load_truth`, all
    times at once)."""
    truth = world.load_truth(t)
    return np.asarray(truth.inertial + truth.external)


def query_status(endpoint: str) -> dict[str, Any]:
    """``srv/status`` of the cell."""
    return query(endpoint, "status")


def test_compensated_wrench_in_free_rotation_meets_the_papers_bounds(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    # Start in the scenario's free rotation (the paper's Fig. 7): 15 deg/s spin with swings.
    sim = start_sim("--start-at", "96")
    daemon = Daemon(write_config(tmp_path, sim))
    try:
        messages = subscribe(daemon.endpoint, 22.0)
        status = query_status(daemon.endpoint)
    finally:
        daemon.stop()
    emulator = sim.stop()["netft"]

    # Leave out the first 3 s: the filter (0.6 s to settle) starts from zero.
    # Samples whose pose came too late (a starved machine) are flagged stale and hold the
    # last estimate; they are counted below, and the bounds apply to all the others.
    t0 = messages[0]["t_ns"]
    settled = [m for m in messages if m["t_ns"] - t0 > 3e9]
    steady = [m for m in settled if "pose_stale" not in m["flags"]]
    # The paper's bounds (+-0.5 N, +-0.8 N*m) on what the compensation gets wrong: the
    # compensated wrench less what an exact gravity compensator leaves, the inertial load
    # of the motion, which the paper's model does not remove (up to 0.56 N here; the
    # paper's filter, 5.7 Hz, passes most of it).
    world = sim.world
    t = np.array([world.to_world_time(m["t_ns"] / 1e9) for m in steady])
    error = np.array([m["force"] + m["torque"] for m in steady]) - left_by_gravity(world, t)
    force, torque = error[:, :3], error[:, 3:]
    assert len(steady) > 15_000
    assert np.max(np.abs(force)) < 0.5, np.max(np.abs(force), axis=0)
    assert np.max(np.abs(torque)) < 0.8, np.max(np.abs(torque), axis=0)
    # A pose the tracker could not give in time is flagged stale, never silently reused.
    assert all(m["pose_source"] == "tracker" for m in steady)
    stale = [m for m in settled if "pose_stale" in m["flags"]]
    assert all(m["pose_source"] == "none" for m in stale)
    assert len(stale) < 0.1 * len(settled)  # none on a quiet machine

    # The rate received is the sensor's. Wrench publishers drop rather than block the
    # pipeline when zenoh is congested (a real-time choice); the sequence numbers show any
    # such loss, which on a quiet machine is none and must stay below 1 %.
    seqs = [m["seq"] for m in messages]
    assert seqs == sorted(set(seqs))
    assert (seqs[-1] - seqs[0] + 1) - len(seqs) <= 0.01 * len(seqs)
    span_s = (messages[-1]["t_ns"] - t0) / 1e9
    assert (len(messages) - 1) / span_s == pytest.approx(1000.0, rel=0.01)

    # Every sample is accounted for in the status: what the driver accepted went through the
    # pipeline (but the few still queued), and every one of them was published compensated.
    netft = next(s for s in status["streams"] if s["name"].startswith("netft"))
    assert status["state"] == "running"
    pipeline = next(s for s in status["streams"] if s["name"] == "pipeline")
    assert 0 <= netft["accepted"] - pipeline["received"] <= netft["queued"] + 50
    assert pipeline["received"] == pipeline["accepted"] + pipeline["dropped"]
    # Dropped: the samples before the first tracker pose was served, as many as the
    # tracker's session set-up took on this machine (hundreds on a loaded one), all of them
    # before the first sample received.
    assert pipeline["dropped"] <= messages[0]["seq"]
    # Records the emulator lost (it was starved: records later than its burst limit, or
    # owed when a start request came again, are lost as on a late box) or the kernel
    # dropped (the daemon was): counted as gaps, and rare.
    lost_by_sim = netft_records_lost(emulator)
    assert netft["gaps"] <= lost_by_sim + 0.02 * netft["accepted"], (netft, emulator)
    assert netft["dropped"] == 0


@pytest.mark.timeout(150)
def test_a_contact_push_is_not_absorbed(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    # The scenario pushes 25 N along the sensor's -Z from 110 s to 114 s (0.2 s ramps).
    sim = start_sim("--start-at", "105", effects=("contact",))
    # 38 ms rise (filter-info), a little faster than the paper's 56 ms
    fast_filter = "[filter]\nprocess_variance = [1e-6, 2.5e-3]\nmeasurement_variance = 0.01\n"
    daemon = Daemon(write_config(tmp_path, sim, extra=fast_filter))
    try:
        messages = subscribe(daemon.endpoint, 12.0)
    finally:
        daemon.stop()
    sim.stop()
    world = sim.world
    t_first = messages[0]["t_ns"]
    started = [m for m in messages if m["t_ns"] - t_first >= 1e9]  # after the filter's start
    # held, flagged: counted, not compared
    kept = [m for m in started if "pose_stale" not in m["flags"]]
    stale = len(started) - len(kept)
    t = np.array([world.to_world_time(m["t_ns"] / 1e9) for m in kept])
    # What a gravity compensator must leave of the sensor's load: the push, and the
    # inertial load of the motion, which the paper's model does not remove (up to 0.4 N
    # in this scenario).
    error = np.array([m["force"] for m in kept]) - left_by_gravity(world, t)[:, :3]
    during = error[(t >= 111.0) & (t <= 113.8)]
    outside = error[(t < 109.8) | (t > 114.6)]
    assert len(during) > 2000
    assert len(outside) > 1000
    assert stale < 0.1 * len(messages)  # none on a quiet machine
    assert np.linalg.norm(world.true_external_wrench(112.0)[:3]) == pytest.approx(25.0)
    assert np.linalg.norm(world.true_external_wrench(108.0)[:3]) == 0.0
    assert np.max(np.abs(during)) < 0.3, np.max(np.abs(during), axis=0)
    assert np.max(np.abs(outside)) < 0.3, np.max(np.abs(outside), axis=0)


@pytest.mark.timeout(120)
def test_readiness_watchdog_and_stopping_reach_a_fake_notify_socket(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    sim = start_sim()
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    path = tmp_path / "notify.sock"
    notify.bind(str(path))
    notify.settimeout(10.0)
    env = dict(os.environ, NOTIFY_SOCKET=str(path), WATCHDOG_USEC="400000")
    try:
        daemon = Daemon(write_config(tmp_path, sim), env=env)
        received: list[str] = []
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and received.count("WATCHDOG=1") < 3:
            received.extend(notify.recv(4096).decode().splitlines())
        assert "READY=1" in received
        assert received.count("WATCHDOG=1") >= 3
        daemon.stop()
        tail: list[str] = []
        while "STOPPING=1" not in tail:
            tail.extend(notify.recv(4096).decode().splitlines())
    finally:
        notify.close()
    sim.stop()


@pytest.mark.timeout(150)
def test_the_identify_service_finds_the_payload_in_the_daemons_own_input(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    sim = start_sim("--start-at", "65.5")
    # Five of the scenario's identification poses (3 s dwells) after the daemon has started.
    dwells = [w for w in sim.world.dwell_windows if w[0] >= 66.5][:5]
    config = write_config(tmp_path, sim, extra="[services]\nallow_identify = true\n")
    state = CalibrationStore(tmp_path / "state")
    truth = sim.world.truth
    stored = state.load()
    assert stored is not None
    wrong = replace(stored, payload=replace(truth.payload, weight_N=150.0, cog_m=np.zeros(3)))
    state.replace(wrong, expected_version=1)  # the daemon starts with a wrong payload
    daemon = Daemon(config)
    try:
        time.sleep(max(0.0, sim.world.start_s + dwells[-1][1] + 0.3 - time.monotonic()))
        applied = query(daemon.endpoint, "identify", {"apply": True}, timeout_s=20.0)
        windows = applied["report"]["static_poses"]["windows_s"]
        again = query(daemon.endpoint, "identify", {"windows_utc": windows}, timeout_s=20.0)
        in_use = query(daemon.endpoint, "calibration")["calibration"]
        status = query_status(daemon.endpoint)
    finally:
        daemon.stop()
    sim.stop()

    report = applied["report"]
    offset_s = utc_minus_monotonic(status)
    found_windows = [tuple(sim.world.to_world_time(t - offset_s) for t in w) for w in windows]
    assert len(found_windows) == 5
    for (start, end), (dwell_start, dwell_end) in zip(found_windows, dwells, strict=True):
        assert dwell_start <= start < end <= dwell_end
    found = report["payload"]
    assert found["weight_N"] == pytest.approx(truth.payload.weight_N, abs=0.05)
    assert np.linalg.norm(np.subtract(found["cog_m"], truth.payload.cog_m)) < 0.5e-3
    np.testing.assert_allclose(found["F0_N"], truth.payload.F0_N, atol=0.1)
    np.testing.assert_allclose(found["M0_Nm"], truth.payload.M0_Nm, atol=0.01)
    # Applied: stored as the next version, and in use by the pipeline.
    assert applied["applied"]
    assert applied["calibration"]["version"] == 3
    assert in_use["id"] == applied["calibration"]["id"] == status["calibration_id"]
    assert state.load().source == "srv/identify"  # type: ignore[union-attr]
    # The windows the report lists repeat the identification exactly; nothing was stored.
    assert again["report"]["payload"] == found
    assert not again["applied"]


GARBAGE_SENDER = """
import random, socket, sys
port, count = int(sys.argv[1]), int(sys.argv[2])
rng = random.Random(11)
with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
    for k in range(count):
        size = (0, 1, 7, 64, 300)[k % 5]
        udp.sendto(bytes(rng.getrandbits(8) for _ in range(size)), ("127.0.0.1", port))
"""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


def test_malformed_datagrams_from_another_process_are_counted_and_change_nothing(
    start_sim: Callable[..., SimProcess], tmp_path: Path
) -> None:
    egm_port = free_udp_port()
    sim = start_sim("--start-at", "96", "--egm-to", f"127.0.0.1:{egm_port}")
    config = write_config(tmp_path, sim, robot=True, extra=f"port = {egm_port}\n")
    daemon = Daemon(config)
    try:
        time.sleep(3.0)  # the paper's slow filter settles (2.2 s) before anything is compared
        before = query_status(daemon.endpoint)
        subprocess.run(
            [sys.executable, "-c", GARBAGE_SENDER, str(egm_port), "200"], check=True, timeout=30
        )
        messages = subscribe(daemon.endpoint, 2.0)
        after = query_status(daemon.endpoint)
    finally:
        daemon.stop()
    sim.stop()

    def egm(status: dict[str, Any]) -> dict[str, Any]:
        stream: dict[str, Any] = next(s for s in status["streams"] if s["name"].startswith("egm"))
        return stream

    # Every garbage datagram is counted under "malformed"; the stream goes on around them.
    assert egm(after)["malformed"] - egm(before)["malformed"] == 200
    assert egm(after)["accepted"] - egm(before)["accepted"] > 250  # 250 Hz, > 1 s
    assert egm(after)["state"] == "streaming"
    assert len(messages) > 1500
    assert max(abs(f) for m in messages for f in m["force"]) < 0.5
