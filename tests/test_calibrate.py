"""``ftbridge calibrate`` against a virtual cell started in-process: the same emulators as
``ftbridge sim`` on loopback, the drivers over real sockets, the robot following EGM.

These runs are real-time (the emulators pace themselves on the host clock, in this one
process: a loaded machine can starve a stream for a few hundred ms, hence a stream timeout
of 1 s instead of the default 0.5 s), so they use a
short plan (4 tilted poses, zero point and flip, 2 s dwells, faster moves): about 30 s of
simulated motion instead of the default plan's ~100 s. The default plan's accuracy and its
predicted errors are checked offline in ``test_calibrate_plan.py``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from ftbridge.daemon.calibrate.command import CalibrateOptions, run_calibrate
from ftbridge.daemon.calibrate.motion import CalibrationAbortedError
from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.cli import main
from ftbridge.daemon.config import Config, parse_config
from ftbridge.daemon.lifeline import child_environment
from ftbridge.daemon.offline.interchange import import_dataset
from ftbridge.estimator.frames import exp_so3, make_transform
from ftbridge.estimator.payload import PayloadParams
from ftbridge.sim_devices.cell import VirtualCell
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import Scenario, load_scenario
from ftbridge.sim_devices.world import World

PAPER = load_scenario("paper")
SEED = 3

# Tolerances of the estimator (tests/test_identify.py, tests/test_gravity.py).
TOLERANCES = {
    "weight_N": 0.05,
    "cog_mm": 0.3,
    "F0_N": 0.05,
    "M0_Nm": 0.01,
    "A_F_S_rotation_deg": 0.02,
    "A_F_S_translation_mm": 0.2,
    "A_LT_B_rotation_deg": 0.02,
    "A_LT_B_translation_mm": 0.5,
}


def _config(state: Path, extra: str = "") -> Config:
    return parse_config(
        f"""
[state]
dir = "{state}"
[calibrate]
tilted_poses = 4
dwell_s = 2.0
settle_window_s = 0.3
speed_m_s = 0.2
accel_m_s2 = 0.5
angular_speed_deg_s = 60.0
angular_accel_deg_s2 = 110.0
{extra or "stream_timeout_s = 1.0"}
"""
    )


def _old_calibration(state: Path) -> bytes:
    """An earlier calibration in the store (slightly wrong), returned as its file's bytes."""
    truth = World(PAPER, SEED, start_s=0.0).truth
    p = truth.payload
    wrong_X = make_transform(
        truth.A_F_S[:3, :3] @ exp_so3(np.radians([0.5, -0.3, 2.0])), truth.A_F_S[:3, 3] + 0.002
    )
    old = Calibration(
        PayloadParams(p.weight_N + 1.0, p.cog_m + 0.002, p.F0_N, p.M0_Nm, p.gravity_dir),
        A_F_S=wrong_X,
        A_T_S=truth.A_T_S,
        source="an older calibration",
    )
    store = CalibrationStore(state)
    store.replace(old, expected_version=0)
    return store.path.read_bytes()


def _scenario(beam_breaks: tuple[tuple[float, float], ...] = ()) -> Scenario:
    scenario = commanded_scenario(PAPER, SEED)
    tracker = dataclasses.replace(scenario.tracker, beam_breaks=beam_breaks)
    return dataclasses.replace(scenario, tracker=tracker)


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)  # real-time emulators on a shared machine
@pytest.mark.timeout(180)
def test_a_full_run_recovers_the_cell_and_replaces_the_calibration(tmp_path: Path) -> None:
    old_bytes = _old_calibration(tmp_path)
    out = io.StringIO()
    # The virtual cell as `ftbridge calibrate --sim paper` runs it: a child process, so the
    # emulators never wait for this process's interpreter, and a cell starved by a busy
    # machine is told from a stalled stream (in this process it stalled the EGM stream for
    # 1.1 s in 3 of 3 runs at load 3).
    report = run_calibrate(
        _config(tmp_path),
        CalibrateOptions(
            "all",
            execute=True,
            sim_source="paper",
            sim_seed=SEED,
            json_path=tmp_path / "out.json",
        ),
        out,
    )
    assert report["status"] == "ok"
    errors = report["truth_errors"]
    for key, tolerance in TOLERANCES.items():
        assert errors[key] < tolerance, (key, errors[key])
    assert report["motion_s"] < 180.0
    # The excitation at the zero point gives the inertia, stored with its standard errors,
    # or the report says why not. Its accuracy is judged offline over 20 seeds
    # (bench/excitation_accuracy.py: within 2.5 %); with the cell in its own process, three
    # runs of this one (`ftbridge calibrate all --sim paper --seed 3`, load average 3-4, 0-16 %
    # of the F/T samples lost in the swings) were 0.0004-0.0018 kg*m^2 off (0.6 %).
    assert "excitation for the inertia" in out.getvalue()
    if "inertia_unavailable" in report["excitation"]:
        assert "need" in report["excitation"]["inertia_unavailable"]
    else:
        assert errors["inertia_kgm2"] < 0.05 * 0.30, errors
    assert report["excitation"]["ft_samples"] > 10_000
    # progress, the levelling step and the comparison with the previous calibration
    text = out.getvalue()
    assert "pose 6/6 flip: settling" in text
    assert "levelled" in text
    assert "against version 1" in text
    stored = CalibrationStore(tmp_path).load()
    assert stored is not None
    assert stored.version == 2
    if "inertia_unavailable" in report["excitation"]:
        assert "inertial" not in stored.effects  # no inertia rather than a guessed one
    else:
        assert set(stored.effects["inertial"]["std_errors_kgm2"]) == {
            "Ixx",
            "Iyy",
            "Izz",
            "Ixy",
            "Ixz",
            "Iyz",
        }
    assert CalibrationStore(tmp_path).path.read_bytes() != old_bytes
    assert report["previous"]["changes"]["weight_N"] == pytest.approx(-1.0, abs=0.05)
    run_dir = Path(report["run_dir"])
    assert (run_dir / "residuals.png").stat().st_size > 0
    assert json.loads((tmp_path / "out.json").read_text())["calibration"]["version"] == 2
    assert len(report["solution"]["per_pose"]) == 6
    # the same solve from the run's recorded data, a dataset folder
    again = run_calibrate(
        _config(tmp_path), CalibrateOptions("all", source=run_dir / "data", plot=False), out
    )
    payload = again["solution"]["payload"]
    assert abs(payload["weight_N"] - 176.032) < TOLERANCES["weight_N"]
    assert CalibrationStore(tmp_path).load().version == 3  # type: ignore[union-attr]
    # and from a recording of it (MCAP)
    import_dataset(run_dir / "data", tmp_path / "run.mcap")
    recorded = run_calibrate(
        _config(tmp_path),
        CalibrateOptions("payload", source=tmp_path / "run.mcap", plot=False),
        out,
    )
    assert abs(recorded["solution"]["payload"]["weight_N"] - 176.032) < TOLERANCES["weight_N"]


def _aborted(tmp_path: Path, scenario: Scenario, hook: object = None) -> tuple[str, World]:
    """Run until the abort; check the old calibration file is untouched and the robot
    stopped. Returns the abort reason and the world."""
    old_bytes = _old_calibration(tmp_path)
    cells: list[VirtualCell] = []

    def on_cell(cell: VirtualCell) -> None:
        cells.append(cell)
        if callable(hook):
            hook(cell)

    with pytest.raises(CalibrationAbortedError) as caught:
        run_calibrate(
            _config(tmp_path),
            CalibrateOptions("all", execute=True, sim=scenario, sim_seed=SEED, on_sim_cell=on_cell),
            io.StringIO(),
        )
    world = cells[0].world
    # the abort held the robot: it stands still after the hold
    t = world.now()
    assert np.allclose(world.true_flange_pose(t), world.true_flange_pose(t + 0.5), atol=2e-3)
    assert CalibrationStore(tmp_path).path.read_bytes() == old_bytes
    return caught.value.reason, world


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_a_beam_break_stops_the_run_and_keeps_the_old_calibration(tmp_path: Path) -> None:
    reason, _ = _aborted(tmp_path, _scenario(beam_breaks=((6.0, 9.0),)))
    assert reason == "beam_break"


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_a_contact_stops_the_run_and_keeps_the_old_calibration(tmp_path: Path) -> None:
    scenario = _scenario().with_effect(
        "contact", start_s=6.0, end_s=12.0, ramp_s=0.2, wrench=[0.0, 0.0, -80.0, 0.0, 0.0, 0.0]
    )
    reason, _ = _aborted(tmp_path, scenario)
    assert reason == "contact"


@pytest.mark.multiprocess
@pytest.mark.flaky(reruns=2, reruns_delay=2)
def test_an_egm_stall_stops_the_run_and_keeps_the_old_calibration(tmp_path: Path) -> None:
    def stall_later(cell: VirtualCell) -> None:
        assert cell.egm is not None
        threading.Timer(3.0, cell.egm.stop_session).start()

    reason, _ = _aborted(tmp_path, _scenario(), stall_later)
    assert reason == "stream"


@pytest.mark.multiprocess
def test_plan_only_is_the_default_and_moves_nothing(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        [
            "calibrate",
            "all",
            "--sim",
            "paper",
            "--state",
            str(tmp_path),
            "--json",
            str(tmp_path / "plan.json"),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "expected standard errors" in text
    assert "nothing moved" in text
    report = json.loads((tmp_path / "plan.json").read_text())
    assert report["status"] == "planned"
    assert len(report["plan"]["poses"]) == 12
    assert not (tmp_path / "calibration.json").exists()


def test_moving_a_real_robot_needs_allow_motion(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = tmp_path / "ftbridge.toml"
    config.write_text(f'[state]\ndir = "{tmp_path}"\n')
    assert main(["calibrate", "payload", "--config", str(config), "--execute"]) == 1
    assert "allow_motion = true" in capsys.readouterr().err


#: CPU-bound processes beside the run: one per core of the 2-core machine.
HOGS = 2
HOG = "from ftbridge.daemon.lifeline import die_with_parent\ndie_with_parent()\nwhile True: pass"


@pytest.mark.multiprocess
@pytest.mark.timeout(240)
def test_a_simulated_run_completes_on_a_busy_machine(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # --sim runs the virtual cell as a process of its own: CPU hogs slow the emulators and
    # the run alike, and the default stream timeout (0.5 s) still holds
    config = tmp_path / "ftbridge.toml"
    config.write_text(
        f"""
[state]
dir = "{tmp_path}"
[calibrate]
tilted_poses = 4
flip = false
dwell_s = 1.0
settle_window_s = 0.3
speed_m_s = 0.2
accel_m_s2 = 0.5
angular_speed_deg_s = 60.0
angular_accel_deg_s2 = 110.0
"""
    )
    hogs = [
        subprocess.Popen([sys.executable, "-c", HOG], env=child_environment()) for _ in range(HOGS)
    ]
    try:
        code = main(
            [
                "calibrate", "payload", "--sim", "paper", "--seed", str(SEED), "--execute",
                "--config", str(config), "--no-plot", "--json", str(tmp_path / "report.json"),
            ]
        )  # fmt: skip
        assert all(hog.poll() is None for hog in hogs)  # busy all along
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(30)
    captured = capsys.readouterr()
    assert code == 0, captured.out + captured.err
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["status"] == "ok"
    assert len(report["dwells"]) == 4
    assert report["truth_errors"]["weight_N"] < TOLERANCES["weight_N"]


def _sim_children() -> list[int]:
    """Pids of this process's ``ftbridge sim --commanded`` children."""
    pids = []
    for task in Path("/proc/self/task").iterdir():
        for pid in (task / "children").read_text().split():
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            if b"sim" in cmdline and b"--commanded" in cmdline:
                pids.append(int(pid))
    return pids


class _StopTheCellWhenMoving(io.StringIO):
    """Stops (SIGSTOP) the virtual cell's process when the first move begins, and lets it
    go on (SIGCONT) ``hold_s`` later: a cell that sends nothing and waits for no CPU."""

    def __init__(self, hold_s: float) -> None:
        super().__init__()
        self.hold_s = hold_s
        self.resume: threading.Timer | None = None

    def write(self, s: str) -> int:
        if "moving (" in s and self.resume is None:
            (pid,) = _sim_children()
            os.kill(pid, signal.SIGSTOP)
            self.resume = threading.Timer(self.hold_s, os.kill, (pid, signal.SIGCONT))
            self.resume.start()
        return super().write(s)


@pytest.mark.multiprocess
@pytest.mark.timeout(120)
def test_a_stopped_cell_process_still_aborts_the_run_as_a_stall(tmp_path: Path) -> None:
    old_bytes = _old_calibration(tmp_path)
    out = _StopTheCellWhenMoving(hold_s=3.0)
    try:
        with pytest.raises(CalibrationAbortedError) as caught:
            run_calibrate(
                _config(tmp_path, "stream_timeout_s = 0.5"),
                CalibrateOptions("all", execute=True, sim_source="paper", sim_seed=SEED),
                out,
            )
    finally:
        if out.resume is not None:
            out.resume.join()
    assert caught.value.reason == "stream"
    assert "stream stalled" in str(caught.value)
    assert CalibrationStore(tmp_path).path.read_bytes() == old_bytes
