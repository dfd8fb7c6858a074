"""``ftbridge analyze`` on sessions of the virtual cell with an undeclared effect in them.

Each test switches on one effect of the world (or two, or none), samples a fit session and
a later check session (``analyze_case``), runs the analysis without saying which effect,
and checks that it names the effect, recovers its parameter, and that the final error on
the check session is within 1.3x of the noise-only floor while the baseline's is several
times larger.

The analysis program moves the tool at up to about 0.25 rad/s, so the payload's inertia is
physically there in every moving session, at about the noise level: ``inertial`` may then
be found beside the switched-on effect. Its own test runs a faster program and checks the
mass and inertia; a slower program (``test_clean_session``) makes it negligible.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from analyze_case import (
    FT_RATE_HZ,
    analysis_scenario,
    fit_session,
    noise_floor,
    sessions,
    warming,
    with_effects,
)
from numpy.typing import NDArray

from ftbridge.daemon.cli import main
from ftbridge.daemon.offline.analyze_command import load_session
from ftbridge.daemon.offline.interchange import import_dataset
from ftbridge.errors import DatasetError
from ftbridge.estimator.analysis import Analysis, ErrorMetric, analyze
from ftbridge.estimator.dataset import Dataset, Meta, write_dataset
from ftbridge.estimator.effects_model import (
    EFFECT_NAMES,
    EffectModel,
    Structure,
    lowpass,
    pose_stream,
    tilted_gravity,
    window_means,
)
from ftbridge.estimator.gravity import tilt_angles_deg
from ftbridge.estimator.residual_tests import whiteness
from ftbridge.sim_devices.effects import gravity_direction
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

TRUE_MASS_KG = 176.032 / 9.80665
DRIFT_PER_S = [0.01, -0.008, 0.012, 0.001, -0.0008, 0.0005]


def names(analysis: Analysis) -> set[str]:
    return {e.name for e in analysis.effects}


def params(analysis: Analysis, name: str) -> dict[str, object]:
    return next(e.params for e in analysis.effects if e.name == name)


def num(analysis: Analysis, name: str, key: str) -> float:
    return float(np.asarray(params(analysis, name)[key], dtype=np.float64))


def vec(analysis: Analysis, name: str, key: str) -> NDArray[np.float64]:
    return np.asarray(params(analysis, name)[key], dtype=np.float64)


def check_found(analysis: Analysis, expected: set[str], floor: ErrorMetric) -> None:
    """The expected effects and at most the (real) inertial one; final error near the floor,
    the baseline's several times above it."""
    found = names(analysis)
    assert expected <= found, f"expected {expected}, found {found}"
    assert found <= expected | {"inertial"}, f"false effects: {found - expected}"
    final, base = analysis.final.metric, analysis.baseline.metric
    assert analysis.evaluated_on == "check"
    assert final.force_rms <= 1.3 * floor.force_rms
    assert final.torque_rms <= 1.3 * floor.torque_rms
    assert base.force_rms >= 3.0 * floor.force_rms
    assert analysis.unexplained == []


def test_clean_session_comes_back_without_effects() -> None:
    scenario = analysis_scenario(speed=0.25)
    analysis = analyze(fit_session(scenario, 60.0))
    assert analysis.effects == []
    assert analysis.unexplained == []
    assert analysis.evaluated_on == "held_out"
    assert len(analysis.stages) == 1
    assert analysis.final.metric == analysis.baseline.metric
    report = analysis.report()
    assert report["effects"] == []
    assert report["unexplained"] == []
    payload = report["payload"]
    assert isinstance(payload, dict)
    assert payload["weight_N"] == pytest.approx(176.032, abs=0.05)


def test_robot_only_session_estimates_the_base_tilt_in_the_baseline() -> None:
    scenario = analysis_scenario(speed=0.25)
    world = World(scenario, seed=1, start_s=0.0)
    session = fit_session(scenario, 60.0)
    robot_only = Dataset(session.ft, None, session.robot, Meta(flange_to_sensor=world.truth.A_F_S))
    analysis = analyze(robot_only)
    assert analysis.pose_source == "robot"
    assert analysis.effects == []
    u_base = world.truth.A_LT_B[:3, :3].T @ np.array([0.0, 0.0, -1.0])
    np.testing.assert_allclose(
        tilt_angles_deg(analysis.final_model.gravity_dir), tilt_angles_deg(u_base), atol=0.02
    )


def test_time_offset_is_found_and_measured() -> None:
    s = sessions(with_effects(analysis_scenario(), {"time_offset": {"tracker_s": 0.010}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"time_offset"}, s.floor)
    offset = num(analysis, "time_offset", "offset_s")
    assert offset == pytest.approx(0.010, abs=0.001)


def test_bias_drift_with_time() -> None:
    s = sessions(with_effects(analysis_scenario(), {"bias_drift": {"per_s": DRIFT_PER_S}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"bias_drift"}, s.floor)
    p = params(analysis, "bias_drift")
    assert p["per"] == "s"
    np.testing.assert_allclose(vec(analysis, "bias_drift", "rate"), DRIFT_PER_S, atol=0.001)


def test_bias_drift_with_temperature() -> None:
    per_K = [0.05, -0.04, 0.08, 0.004, -0.003, 0.002]
    scenario = warming(with_effects(analysis_scenario(), {"bias_drift": {"per_K": per_K}}))
    s = sessions(scenario)
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"bias_drift"}, s.floor)
    p = params(analysis, "bias_drift")
    assert p["per"] == "K"
    np.testing.assert_allclose(vec(analysis, "bias_drift", "rate"), per_K, atol=0.01)


def test_gravity_tilt() -> None:
    s = sessions(with_effects(analysis_scenario(), {"gravity_tilt": {"deg": [0.1, -0.06]}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"gravity_tilt"}, s.floor)
    np.testing.assert_allclose(vec(analysis, "gravity_tilt", "deg"), [0.1, -0.06], atol=0.01)


def test_sensor_gain() -> None:
    scenario = analysis_scenario()
    s = sessions(with_effects(scenario, {"sensor_gain": {}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"sensor_gain"}, s.floor)
    C = vec(analysis, "sensor_gain", "matrix")
    truth = scenario.effects.sensor_gain.matrix
    # Gravity loading fixes the gain up to one scale shared with the weight: compare the
    # force block's ratios to its Fx gain.
    np.testing.assert_allclose(C[:3, :3] / C[0, 0], truth[:3, :3] / truth[0, 0], atol=1e-3)


def test_creep() -> None:
    s = sessions(with_effects(analysis_scenario(), {"creep": {"tau_s": 8.0, "fraction": 0.004}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"creep"}, s.floor)
    assert num(analysis, "creep", "tau_s") == pytest.approx(8.0, rel=0.15)
    assert num(analysis, "creep", "fraction") == pytest.approx(0.004, rel=0.1)


def test_signal_filter() -> None:
    s = sessions(with_effects(analysis_scenario(), {"signal_filter": {"tau_s": 0.3}}))
    analysis = analyze(s.fit, s.check)
    check_found(analysis, {"signal_filter"}, s.floor)
    assert num(analysis, "signal_filter", "tau_s") == pytest.approx(0.3, rel=0.1)


def test_inertial_loads_of_a_moving_payload() -> None:
    # No switched effect: the payload's own inertia under the program's accelerations.
    s = sessions(analysis_scenario(speed=1.5, inertia_kgm2=0.3), speed=1.5)
    analysis = analyze(s.fit, s.check)
    assert names(analysis) == {"inertial"}
    # The smoothed pose derivatives are a little low at the ramps: the mass comes out high.
    assert num(analysis, "inertial", "mass_kg") == pytest.approx(TRUE_MASS_KG, rel=0.1)
    J = vec(analysis, "inertial", "inertia_kgm2")
    np.testing.assert_allclose(np.diag(J), [0.3, 0.3, 0.24], atol=0.08)
    final, base = analysis.final.metric, analysis.baseline.metric
    assert final.force_rms <= 1.3 * s.floor.force_rms
    assert final.torque_rms <= 1.3 * s.floor.torque_rms
    assert base.force_rms >= 2.0 * s.floor.force_rms


def test_cable_force_is_unexplained_not_forced_into_an_effect() -> None:
    s = sessions(with_effects(analysis_scenario(), {"cable": {}}))
    analysis = analyze(s.fit, s.check)
    assert names(analysis) <= {"inertial"}
    assert analysis.unexplained, "the cable's pose-dependent wrench must be reported"
    top = analysis.unexplained[0]
    assert "quadratic terms of the gravity direction" in top.correlates_with
    assert top.strength > 0.2


def test_cli_two_effects_at_once_report_csv_markdown_plots(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    effects: dict[str, dict[str, Any]] = {
        "time_offset": {"tracker_s": 0.010},
        "bias_drift": {"per_s": DRIFT_PER_S},
    }
    s = sessions(with_effects(analysis_scenario(), effects))
    write_dataset(s.fit, tmp_path / "fit")
    write_dataset(s.check, tmp_path / "check")
    report_path, csv_path, plots = tmp_path / "r.json", tmp_path / "out.csv", tmp_path / "plots"
    argv = [
        "analyze",
        str(tmp_path / "fit"),
        "--apply",
        str(tmp_path / "check"),
        "--report",
        str(report_path),
        "--compensated",
        str(csv_path),
        "--plots",
        str(plots),
    ]
    assert main(argv) == 0
    report = json.loads(report_path.read_text())
    for key in ("baseline", "final", "evaluated_on", "payload", "frames", "effects", "unexplained"):
        assert key in report
    for key in ("force_rms", "force_max", "torque_rms", "torque_max"):
        assert report["final"][key] < report["baseline"][key]
    assert report["evaluated_on"] == "check"
    assert set(report["payload"]) >= {"weight_N", "cog_m", "F0_N", "M0_Nm"}
    assert set(report["frames"]) >= {"flange_to_sensor", "tracker_to_base"}
    found = {e["name"] for e in report["effects"]}
    assert {"time_offset", "bias_drift"} <= found <= {"time_offset", "bias_drift", "inertial"}
    for e in report["effects"]:
        assert e["name"] in EFFECT_NAMES
        assert {"name", "params", "evidence", "error_drop"} <= set(e)
    offset = next(e for e in report["effects"] if e["name"] == "time_offset")
    assert offset["params"]["offset_s"] == pytest.approx(0.010, abs=0.001)
    assert report["final"]["force_rms"] <= 1.3 * s.floor.force_rms

    rows = np.loadtxt(csv_path, delimiter=",", skiprows=1)
    assert csv_path.read_text().splitlines()[0] == "t,fx,fy,fz,tx,ty,tz"
    assert rows.shape == (len(s.check.ft), 7)
    np.testing.assert_array_equal(rows[:, 0], s.check.ft.t)
    # The raw-rate output, averaged in windows, has the report's error.
    index = np.floor((rows[:, 0] - rows[0, 0]) / 0.05).astype(int)
    sums = np.stack([np.bincount(index, rows[:, k]) for k in range(1, 7)], axis=1)
    means = np.asarray(sums / np.bincount(index)[:, None], dtype=np.float64)
    assert ErrorMetric.of(means).force_rms == pytest.approx(report["final"]["force_rms"], rel=0.05)

    markdown = (tmp_path / "r.md").read_text()
    assert "## Effects found" in markdown
    assert "What to do" in markdown
    assert "Re-tare every" in markdown
    assert "ms late" in markdown
    for name in ("residual_before_after.png", "residual_vs_effects.png", "error_per_effect.png"):
        assert (plots / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_mcap_recording_is_analysed_like_its_dataset_folder(tmp_path: Path) -> None:
    s = sessions(with_effects(analysis_scenario(), {"time_offset": {"tracker_s": 0.010}}))
    write_dataset(s.fit, tmp_path / "fit")
    import_dataset(tmp_path / "fit", tmp_path / "fit.mcap")
    from_mcap = load_session(tmp_path / "fit.mcap")
    from_folder = load_session(tmp_path / "fit")
    np.testing.assert_allclose(from_mcap.ft.t, from_folder.ft.t, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(from_mcap.ft.wrench, from_folder.ft.wrench)
    assert from_mcap.tracker is not None
    assert from_folder.tracker is not None
    np.testing.assert_array_equal(from_mcap.tracker.xyz, from_folder.tracker.xyz)
    report = tmp_path / "mcap.json"
    assert main(["analyze", str(tmp_path / "fit.mcap"), "--report", str(report)]) == 0
    doc = json.loads(report.read_text())
    assert doc["evaluated_on"] == "held_out"
    assert "time_offset" in {e["name"] for e in doc["effects"]}
    for key in ("force_rms", "torque_rms"):
        assert doc["final"][key] < 0.5 * doc["baseline"][key]


def test_bad_input_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nothing"
    assert main(["analyze", str(missing), "--report", str(tmp_path / "r.json")]) == 1
    assert "no such dataset folder or recording" in capsys.readouterr().err
    scenario = analysis_scenario()
    short = fit_session(scenario, 1.0)
    write_dataset(short, tmp_path / "short")
    assert main(["analyze", str(tmp_path / "short"), "--report", str(tmp_path / "r.json")]) == 1
    assert "windows" in capsys.readouterr().err
    with pytest.raises(DatasetError):
        analyze(short)


# --------------------------------------------------------------------------------------------
# The model's pieces
# --------------------------------------------------------------------------------------------


def test_tilt_convention_is_the_virtual_cells() -> None:
    for deg in ([0.1, -0.05], [-0.3, 0.2], [0.0, 0.0]):
        u = tilted_gravity(np.array([0.0, 0.0, -1.0]), np.radians(deg))
        np.testing.assert_allclose(u, gravity_direction(deg), atol=1e-6)


def test_model_with_the_truth_reproduces_the_noise_free_world() -> None:
    # The library's inertial, creep, gain and drift terms against the world's own physics.
    scenario = with_effects(
        analysis_scenario(speed=1.5, inertia_kgm2=0.3),
        {"creep": {"tau_s": 5.0, "fraction": 0.01}, "bias_drift": {"per_s": DRIFT_PER_S}},
    )
    quiet = replace(
        scenario,
        sensor=replace(scenario.sensor, noise=np.zeros(6), counts_per_force=None),
        tracker=replace(scenario.tracker, position_noise_m=0.0, position_noise_per_m=0.0),
        robot=replace(scenario.robot, model_error_m=0.0, model_error_deg=0.0),
    )
    quiet = replace(quiet, sensor=replace(quiet.sensor, counts_per_torque=None))
    quiet = replace(quiet, tracker=replace(quiet.tracker, orientation_noise_deg=0.0))
    dataset = fit_session(quiet, 30.0)
    data = window_means(dataset, pose_stream(dataset))
    structure = Structure(("inertial", "creep", "bias_drift"), "s", 0.0, 22.0)
    p = quiet.payload
    J = p.inertia_kgm2
    truth = np.concatenate(
        [
            [p.weight_N],
            quiet.sensor.offsets[:3],
            p.cog_m,
            quiet.sensor.offsets[3:],
            [TRUE_MASS_KG, J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]],
            [0.01, np.log(5.0)],
            np.zeros(6),  # the creep state at the start: settled, as the world starts
            DRIFT_PER_S,
        ]
    )
    residual = EffectModel(structure, truth).compensate(data)
    without = EffectModel(Structure((), "s", 0.0, 22.0), truth[:10]).compensate(data)

    def rms(x: NDArray[np.float64]) -> float:
        return float(np.sqrt(np.mean(np.sum(x**2, axis=1))))

    # What is left is the smoothing of the pose derivatives at the program's ramps.
    assert rms(residual[:, :3]) < 0.2 * rms(without[:, :3])
    assert rms(residual[:, 3:]) < 0.2 * rms(without[:, 3:])
    assert rms(residual[:, :3]) < 0.03


def test_lowpass_is_exact_for_a_ramp_on_uniform_steps_and_across_gaps() -> None:
    # tau y' = x - y with x = t and y(0) = 0: y = t - tau (1 - exp(-t / tau)). A filter that
    # held each sample over its step would lag by half a step (the tau of a fit 50 ms off
    # at 10 Hz).
    tau = 0.6
    for t in (np.arange(0.0, 20.0, 0.1), np.cumsum(np.r_[0.0, np.tile([0.1, 0.1, 0.1, 0.4], 40)])):
        x = np.repeat(t[:, None], 6, axis=1)
        y = lowpass(x, tau, t)
        exact = t - tau * (1.0 - np.exp(-t / tau))
        np.testing.assert_allclose(y[:, 0], exact, atol=1e-12)
    steady = lowpass(np.ones((50, 6)), tau, 0.05)
    np.testing.assert_allclose(steady, 1.0, atol=1e-12)


def test_whiteness_tells_white_noise_from_a_random_walk() -> None:
    rng = np.random.default_rng(3)
    white = rng.standard_normal((1000, 6))
    assert whiteness(white).white
    assert not whiteness(np.cumsum(white, axis=0) * 0.1 + white).white


def test_error_metric_uses_vector_norms() -> None:
    comp = np.zeros((4, 6))
    comp[:, 0], comp[:, 1] = 3.0, 4.0
    comp[0, 5] = 2.0
    m = ErrorMetric.of(comp)
    assert (m.force_rms, m.force_max) == (5.0, 5.0)
    assert (m.torque_rms, m.torque_max) == (1.0, 2.0)


def test_noise_floor_is_the_sensor_noise() -> None:
    floor = noise_floor()
    # 0.3 N per channel, FT_RATE_HZ * 50 ms samples a window, three channels in the norm
    per_window = FT_RATE_HZ * 0.05
    assert floor.force_rms == pytest.approx(0.3 / np.sqrt(per_window) * np.sqrt(3), rel=0.1)
