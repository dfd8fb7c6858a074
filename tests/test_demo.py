"""``ftbridge demo``: a shortened run end to end, its refusals, its shutdown, and its parts.

The end-to-end run is ``--quick``: the sim starts 69 s into the paper's program, so the
demo sees the last four tilted poses and the final Z-down dwell (72-94 s), identifies the
payload from them, puts it into use, and watches 11 s of the free rotation. It checks what
the issue promises: the payload found, the compensated wrench near zero while the raw one
swings by the weight, a recording, a PNG, and no process left behind.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import socket
from pathlib import Path

import numpy as np
import pytest

from ftbridge.daemon.children import parse_sim_lines, sim_arguments
from ftbridge.daemon.config import FilterConfig, NetFtSection, TrackerSection, parse_config
from ftbridge.daemon.console import Console
from ftbridge.daemon.demo.command import run_demo
from ftbridge.daemon.demo.figures import after_stale, stale_episodes
from ftbridge.daemon.demo.plan import (
    DAEMON_PRIORITY,
    DEVICES_PRIORITY,
    QUICK_DURATION_S,
    QUICK_START_AT_S,
    DemoError,
    DemoOptions,
    config_toml,
    demo_config,
    plan_demo,
)
from ftbridge.daemon.demo.plot import WrenchTrace, plot_raw_vs_compensated
from ftbridge.daemon.demo.streams import Stream
from ftbridge.daemon.offline.recording_reader import Recording
from ftbridge.errors import ConfigError

TRUE_WEIGHT_N = 176.032  # the paper's end-effector (sim_devices/scenarios/paper.toml)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def assert_no_children() -> None:
    """This process has no child left, running or unreaped."""
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)  # real-time processes: see the marker
@pytest.mark.timeout(100)
def test_a_quick_demo_identifies_the_payload_and_compensates_the_free_rotation(
    tmp_path: Path,
) -> None:
    out_dir = tmp_path / "out"
    out = io.StringIO()
    options = DemoOptions(
        headless=True,
        start_at_s=QUICK_START_AT_S,
        duration_s=QUICK_DURATION_S,
        out_dir=out_dir,
    )
    code = run_demo(options, out=out)
    text = out.getvalue()
    assert code == 0, text
    assert_no_children()
    assert "\x1b[" not in text  # headless: no live redraw

    summary = json.loads((out_dir / "summary.json").read_text())
    identification = summary["identification"]
    assert identification["static_poses"] >= 4
    assert identification["joint"]["weight_N"] == pytest.approx(TRUE_WEIGHT_N, abs=0.5)
    assert np.allclose(identification["joint"]["cog_m"], [0.032, 0.013, 0.043], atol=1e-3)
    assert text.count("  static pose ") >= 4
    assert f"identification from the {identification['static_poses']} static poses" in text

    rotation = summary["rotation"]
    # the raw force swings by the payload's weight...
    assert max(rotation["raw_force_swing_N"]) > 0.5 * TRUE_WEIGHT_N
    # ...while the compensated stays near zero (on samples whose pose was fresh: a stale
    # pose, from a machine too busy to keep the tracker's pace, is flagged and reported)
    fresh = rotation["fresh"]
    report = json.dumps(rotation, indent=1)
    assert fresh is not None, report
    assert fresh["samples"] > 1000, report
    # What stays is the payload's inertial load, which gravity compensation does not remove
    # and the paper's filter (5.7 Hz) passes, and the noise the filter passes (0.134 of the
    # sensor's 0.03 N*m per axis). The force is judged against the truth below.
    assert fresh["torque_max_Nm"] < rotation["inertial_load_max_Nm"] + 0.1, report
    assert summary["received"]["decode_errors"] == 0
    assert text.count("compensated |F| max") >= 5  # one line a second in the rotation
    # Every compensated sample judged against the sim's truth (what gravity compensation
    # leaves: the inertial load): none wrong without a flag, and the unflagged ones within
    # the paper's +-0.5 N of it. (The "fresh" figures above leave out the stale poses and
    # the filter's settling time after each episode.) With the realtime priorities the
    # machine's load does not reach the devices, and most samples go out unflagged; without
    # them (not allowed here), a busy machine starves the devices, and the daemon flags
    # what it then has no pose for (README, The demo: 89-94 % unflagged beside two CPU hogs,
    # 40-89 % before the sim's and the recorder's CPU came down).
    judged = rotation["judged"]
    assert judged["records"] > 1000, report
    assert (judged["unflagged_outside_error"], judged["bad_windows"]) == (0, 0), report
    assert judged["unflagged"] > (0.5 if summary["realtime"] else 0.2), report
    assert judged["worst_unflagged_error_N"] < 0.5, report
    # The goal of the free rotation, with the payload's inertia identified from the moves
    # and removed online: the unflagged samples' 50 ms window means within 0.15 N of the
    # truth. The sensor's noise through the paper's filter alone leaves 0.035 N per axis in
    # a window mean (README: a static hold's windows reach 0.13-0.18 N over 1050 windows):
    # a few windows of the ~150 here may pass 0.15 N on noise, none 0.3 N.
    assert rotation["inertia_removed"], text
    means = rotation["window_means"]
    assert means["windows"] > 50, report
    assert means["over_force"] <= 0.03 * means["windows"], report
    assert means["max_force_N"] < 0.3, report
    assert means["over_torque"] <= 0.03 * means["windows"], report
    assert "judged against the virtual cell's truth" in text

    png = Path(summary["plot"])
    data = png.read_bytes()
    assert data.startswith(PNG_MAGIC)
    assert len(data) > 20_000

    recordings = [Path(p) for p in summary["recording"]]
    assert recordings
    assert all(p.parent == out_dir for p in recordings)
    with Recording(recordings) as recording:
        assert all(f.finished for f in recording.files)
        assert {"input/ft", "wrench/raw", "wrench/compensated"} <= set(recording.channels)
        assert sum(f.message_count for f in recording.files) > 100_000


class _SignalOnLine(io.StringIO):
    """Output that sends SIGTERM to this process when a line containing ``trigger`` arrives."""

    def __init__(self, trigger: str) -> None:
        super().__init__()
        self._trigger = trigger
        self.sent = False

    def write(self, s: str) -> int:
        if self._trigger in s and not self.sent:
            self.sent = True
            os.kill(os.getpid(), signal.SIGTERM)
        return super().write(s)


@pytest.mark.multiprocess
@pytest.mark.timeout(60)
def test_sigterm_stops_the_daemon_and_the_sim(tmp_path: Path) -> None:
    out = _SignalOnLine("phase 1:")
    before = signal.getsignal(signal.SIGTERM)
    code = run_demo(
        DemoOptions(headless=True, start_at_s=QUICK_START_AT_S, out_dir=tmp_path), out=out
    )
    assert out.sent
    assert code == 130, out.getvalue()
    assert "interrupted" in out.getvalue()
    assert_no_children()
    assert signal.getsignal(signal.SIGTERM) is before  # the handler is put back
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.multiprocess
@pytest.mark.timeout(60)
def test_a_daemon_that_cannot_start_stops_the_sim_and_says_why(tmp_path: Path) -> None:
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    try:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        options = DemoOptions(
            headless=True,
            start_at_s=QUICK_START_AT_S,
            listen=f"tcp/127.0.0.1:{port}",
            out_dir=tmp_path,
        )
        with pytest.raises(DemoError, match=r"ftbridge run exited with code 1.*zenoh"):
            run_demo(options, out=io.StringIO())
    finally:
        taken.close()
    assert_no_children()


@pytest.mark.offline
@pytest.mark.parametrize(
    ("start_at_s", "duration_s", "message"),
    [
        (85.0, None, r"--start-at 85 s leaves 1 static poses.*start at 74 s or earlier"),
        (69.0, 20.0, r"--duration 20 s stops before.*--duration 31 or more"),
    ],
)
def test_a_run_that_cannot_show_the_story_is_refused_before_anything_starts(
    tmp_path: Path, start_at_s: float, duration_s: float | None, message: str
) -> None:
    options = DemoOptions(
        headless=True, start_at_s=start_at_s, duration_s=duration_s, out_dir=tmp_path / "out"
    )
    with pytest.raises(ConfigError, match=message):
        run_demo(options, out=io.StringIO())
    assert not (tmp_path / "out").exists()


@pytest.mark.offline
@pytest.mark.parametrize(
    "changes",
    [
        {"duration_s": 0.0},
        {"start_at_s": -1.0},
        {"encoding": "xml"},
        {"listen": "udp/127.0.0.1:0"},
    ],
)
def test_bad_options_are_refused(changes: dict[str, object]) -> None:
    with pytest.raises(ConfigError):
        DemoOptions(**changes)  # type: ignore[arg-type]


@pytest.mark.offline
def test_the_plan_follows_the_scenario_timeline() -> None:
    plan = plan_demo(DemoOptions())
    # 18 identification poses and the return to Z-down, 3 s dwells after 2 s moves:
    # the last dwell ends at 94 s, the 60 s rotation at 154 s.
    assert plan.rotation_start_s == pytest.approx(94.0)
    assert plan.stop_at_s == pytest.approx(154.5)
    assert plan.identify_at_s > plan.rotation_start_s
    quick = plan_demo(DemoOptions(start_at_s=QUICK_START_AT_S, duration_s=QUICK_DURATION_S))
    assert quick.stop_at_s == pytest.approx(QUICK_START_AT_S + QUICK_DURATION_S)


@pytest.mark.offline
def test_the_written_configuration_reads_back_as_the_one_built(tmp_path: Path) -> None:
    config = demo_config(
        netft=NetFtSection(host="127.0.0.1", rdt_port=40001, http_port=40002, tcp_port=40003),
        tracker=TrackerSection(host="127.0.0.1", port=40004),
        state_dir=tmp_path / 'st"ate',  # a quote must survive the TOML string
        record_dir=tmp_path / "rec",
        encoding="json",
        egm_port=40005,
    )
    assert parse_config(config_toml(config)) == config
    # A [filter] key left to the paper's value is None, and not written.
    continuous = FilterConfig(model="continuous", torque_process_density=(0.5, 0.5))
    with_filter = dataclasses.replace(config, filter=continuous)
    assert parse_config(config_toml(with_filter)) == with_filter
    assert (config.robot.host, config.robot.port) == ("127.0.0.1", 40005)
    assert config.robot.controller_host == "127.0.0.1"
    assert config.services.allow_calibration_set


@pytest.mark.offline
def test_the_sim_is_asked_for_its_priority_unless_the_demo_runs_without() -> None:
    with_priorities = sim_arguments(DemoOptions(), 30.0, 40005)
    assert with_priorities[-2:] == ["--realtime-priority", str(DEVICES_PRIORITY)]
    without = sim_arguments(DemoOptions(realtime=False), 30.0, 40005)
    assert without[-2:] == ["--realtime-priority", "0"]
    assert DEVICES_PRIORITY > DAEMON_PRIORITY > 0


@pytest.mark.offline
def test_the_sims_announcement_is_parsed() -> None:
    lines = [
        "ftbridge sim: scenario 'paper', seed 0, world clock starts at monotonic 1234.5 s",
        "  netft rdt udp://127.0.0.1:40001  http://127.0.0.1:40002  tcp://127.0.0.1:40003"
        "  (1000 Hz, ft_sequence 0 at monotonic 1234.6 s, 7000 per s)",
        "  emscon tcp://127.0.0.1:40004",
        "ready",
    ]
    parsed = parse_sim_lines(lines)
    assert parsed.origin_s == 1234.5
    assert (parsed.netft.rdt_port, parsed.netft.http_port, parsed.netft.tcp_port) == (
        40001,
        40002,
        40003,
    )
    assert (parsed.tracker.host, parsed.tracker.port) == ("127.0.0.1", 40004)
    assert parsed.netft_power_up_s == 1234.6
    assert parsed.realtime_refused is None
    refused = "  --realtime-priority 40 refused (Operation not permitted): running under ..."
    assert parse_sim_lines([*lines[:-1], refused, "ready"]).realtime_refused == (
        "Operation not permitted"
    )
    with pytest.raises(DemoError, match="did not say where"):
        parse_sim_lines(lines[:1] + lines[2:])


@pytest.mark.offline
def test_a_stream_sorts_by_seq_and_drops_repeats() -> None:
    stream = Stream(2)
    for seq, t_ns in [(2, 20), (0, 0), (1, 10), (1, 10), (3, 5), (4, 40)]:
        stream.append(seq, t_ns, (float(seq), -float(seq)), flags=seq % 2)
    series = stream.snapshot()
    # seq 3 is stamped before seq 2: out of order in time, so dropped
    assert series.seq.tolist() == [0, 1, 2, 4]
    assert series.t_ns.tolist() == [0, 10, 20, 40]
    assert series.values[:, 1].tolist() == [0.0, -1.0, -2.0, -4.0]
    assert series.stale.tolist() == [False, True, False, False]
    assert stream.snapshot(4).seq.tolist() == [3, 4]
    assert stream.latest() == (40, (4.0, -4.0))


@pytest.mark.offline
def test_samples_during_and_after_a_long_stale_episode_are_marked() -> None:
    t = np.arange(0.0, 1.5, 0.1)
    stale = np.zeros(t.size, dtype=bool)
    stale[[1]] = True  # a short episode: left alone
    stale[[5, 6, 7]] = True  # 0.2 s: marked, and 0.25 s after it
    assert np.allclose(stale_episodes(t, stale), [[0.1, 0.1], [0.5, 0.7]])
    marked = after_stale(t, stale, hold_s=0.25, min_s=0.15)
    assert np.flatnonzero(marked).tolist() == [5, 6, 7, 8, 9]
    assert not after_stale(t, np.zeros(t.size, dtype=bool), hold_s=1.0, min_s=0.0).any()


@pytest.mark.offline
def test_the_console_redraws_only_when_live() -> None:
    plain, live = io.StringIO(), io.StringIO()
    for out, is_live in ((plain, False), (live, True)):
        console = Console(out, live=is_live)
        console.status("t = 1 s")
        console.line("static pose 1")
        console.clear_status()
    assert plain.getvalue() == "static pose 1\n"
    assert live.getvalue() == "\r\x1b[Kt = 1 s\r\x1b[Kstatic pose 1\nt = 1 s\r\x1b[K"


@pytest.mark.offline
def test_the_plot_is_a_png_and_checks_its_traces(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 10.0, 2000)
    raw = WrenchTrace(t, 176.0 * np.stack([np.sin(t), np.cos(t), 0 * t], 1), np.zeros((t.size, 3)))
    noise = rng.normal(0.0, 0.05, (t.size, 6))
    compensated = WrenchTrace(t, noise[:, :3], 0.1 * noise[:, 3:])
    path = plot_raw_vs_compensated(
        tmp_path / "sub" / "p.png",
        raw,
        compensated,
        dwell_windows_s=[(1.0, 2.0)],
        calibrated_at_s=3.0,
        settled_at_s=4.0,
        rotation_start_s=2.5,
    )
    assert path.read_bytes().startswith(PNG_MAGIC)
    with pytest.raises(ValueError, match="expected t_s"):
        WrenchTrace(t, np.zeros((t.size, 2)), np.zeros((t.size, 3)))
