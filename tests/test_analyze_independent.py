"""``ftbridge analyze`` on held-out sessions of an independent generator (``independent_cell``).

The generator is written from the equations alone and shares no code with the virtual cell
or the effect library: what the analysis finds here it finds in the physics, not in the
project's own simulator. Each session is analysed without saying what is in it.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from independent_cell import Motion, Physics, Session, simulate, static_poses

from ftbridge.daemon.cli import main
from ftbridge.daemon.offline.analysis_report import markdown_report
from ftbridge.estimator.analysis import Analysis, analyze, refit_states
from ftbridge.estimator.dataset import write_dataset
from ftbridge.estimator.effects_model import (
    EffectModel,
    Structure,
    creep_response,
    invert_creep,
    lowpass,
)
from ftbridge.estimator.plausibility import Context, judge

pytestmark = pytest.mark.offline

#: A slow program: inertial loads of the small default tool stay under the noise.
SLOW = Motion(rpy_amp_deg=(90.0, 35.0, 50.0), rpy_hz=(0.021, 0.033, 0.013))


def names(analysis: Analysis) -> set[str]:
    return {e.name for e in analysis.effects}


def params(analysis: Analysis, name: str) -> dict[str, object]:
    return next(e.params for e in analysis.effects if e.name == name)


def num(analysis: Analysis, name: str, key: str) -> float:
    return float(np.asarray(params(analysis, name)[key], dtype=np.float64))


def all_plausible(analysis: Analysis) -> None:
    context = Context(0.15)
    for e in analysis.effects:
        assert judge(e.name, analysis.final_model, context) is None, e.name


def push_error(analysis: Analysis, check: Session) -> float:
    """Largest error (N) of the compensated force over the windows inside the push."""
    data = analysis.evaluation_data
    model = refit_states(analysis.final_model, data, analysis.sigma)
    comp = model.compensate(data)
    truth = np.stack([np.interp(data.t, check.ft_t, check.push[:, k]) for k in range(6)], axis=1)
    inside = np.all(np.abs(np.diff(np.stack([truth[:-2], truth[2:]]), axis=0)[0]) < 1e-9, axis=1)
    inside &= np.linalg.norm(truth[1:-1, :3], axis=1) > 1.0
    err = comp[1:-1][inside, :3] - truth[1:-1][inside, :3]
    return float(np.max(np.linalg.norm(err, axis=1)))


def test_a_10hz_session_through_a_lowpass_is_named_signal_filter() -> None:
    # The shape of a real recording: 10 Hz rows of wrench and robot pose, a 12 N tool, the
    # wrench through a first-order low pass of 0.6 s in the logger.
    s = simulate(
        Physics(filter_tau_s=0.6), SLOW, 60.0, ft_hz=10.0, pose_hz=10.0, pose_source="robot"
    )
    analysis = analyze(s.dataset)
    assert "signal_filter" in names(analysis)
    assert num(analysis, "signal_filter", "tau_s") == pytest.approx(0.6, rel=0.05)
    assert names(analysis) <= {"signal_filter", "inertial"}
    all_plausible(analysis)
    base, final = analysis.baseline.metric, analysis.final.metric
    assert final.force_rms < 0.1 * base.force_rms
    assert final.force_rms < 1.5 * s.noise_floor_N
    text = markdown_report(analysis, fit_name="tool-10hz", check_name=None)
    assert "### `signal_filter`" in text
    assert "cut-off" in text
    implausible = analysis.report()["implausible"]
    assert isinstance(implausible, list)
    for item in implausible:  # what was set aside is not also a finding
        assert {"name", "params", "why", "likelier"} <= set(item)
        assert item["name"] not in names(analysis)


def test_a_cable_is_named_cable_not_a_gravity_tilt() -> None:
    cable = Physics(
        cable_K_N_per_m=((20.0, 4.0, 0.0), (4.0, 12.0, 0.0), (0.0, 0.0, 25.0)),
        cable_anchor_m=(1.22, 0.27, 0.98),
    )
    motion = replace(SLOW, xyz_amp_m=(0.15, 0.12, 0.08))
    fit = simulate(cable, motion, 40.0, ft_hz=200.0, pose_hz=100.0, seed=1)
    check = simulate(cable, replace(motion, phase_s=17.0), 40.0, ft_hz=200.0, pose_hz=100.0, seed=2)
    analysis = analyze(fit.dataset, check.dataset)
    assert "cable" in names(analysis)
    assert names(analysis) <= {"cable", "inertial"}
    assert not analysis.unexplained
    final = analysis.final.metric
    assert final.force_rms < 1.5 * check.noise_floor_N
    assert analysis.baseline.metric.force_rms > 5.0 * final.force_rms


def test_inertial_loads_come_without_a_spurious_gain() -> None:
    heavy = Physics(weight_N=60.0, cog_m=(0.01, 0.0, 0.08), inertia_kgm2=(0.08, 0.08, 0.04))
    fast = Motion(rpy_amp_deg=(60.0, 30.0, 40.0), rpy_hz=(0.11, 0.17, 0.07))
    fit = simulate(heavy, fast, 40.0, ft_hz=200.0, pose_hz=100.0, seed=3)
    check = simulate(heavy, replace(fast, phase_s=9.0), 40.0, ft_hz=200.0, pose_hz=100.0, seed=4)
    analysis = analyze(fit.dataset, check.dataset)
    assert names(analysis) == {"inertial"}
    assert num(analysis, "inertial", "mass_kg") == pytest.approx(60.0 / 9.80665, rel=0.1)


def test_a_gain_error_is_undone_on_the_measurement_so_a_push_comes_out_right() -> None:
    gain = (0.012, -0.008, -0.004, 0.006, -0.002, -0.004)
    cell = Physics(gain=gain)
    push = (25.0, 31.0, (7.8, -5.2, 24.2, 0.0, 0.0, 0.0))  # 26 N
    fit = simulate(cell, SLOW, 40.0, ft_hz=200.0, pose_hz=100.0, seed=5)
    check = simulate(
        replace(cell, push=push), replace(SLOW, phase_s=11.0), 40.0, ft_hz=200.0,
        pose_hz=100.0, seed=6,
    )  # fmt: skip
    analysis = analyze(fit.dataset, check.dataset)
    assert "sensor_gain" in names(analysis)
    C = np.asarray(params(analysis, "sensor_gain")["matrix"])
    np.testing.assert_allclose(np.diag(C)[:5] - 1.0, gain[:5], atol=0.0015)
    # Tz of a tool whose centre of gravity lies 7 mm off the sensor axis is a few N*mm:
    # its gain is hardly seen (and the push has no Tz).
    # 26 N read 1.2 % high in x: 0.31 N, unless the gain is undone on the measurement.
    assert push_error(analysis, check) < 0.08


def test_creep_from_an_unsettled_start_is_estimated_and_the_push_is_not_creeped() -> None:
    # A 176 N tool held upside down before each session: the creep state at the start is
    # far from settled (0.5 % of 350 N: 1.8 N decaying over tau).
    cell = Physics(
        weight_N=176.0,
        cog_m=(0.02, 0.01, 0.04),
        inertia_kgm2=(0.0, 0.0, 0.0),
        noise=(0.1, 0.1, 0.1, 0.005, 0.005, 0.005),
        creep_fraction=0.005,
        creep_tau_s=15.0,
        prior_rpy_deg=(180.0, 0.0, 0.0),
    )
    fit = simulate(cell, SLOW, 60.0, ft_hz=100.0, pose_hz=100.0, seed=7)
    push = (48.0, 53.0, (0.0, 10.0, 24.0, 0.0, 0.0, 0.0))
    check = simulate(
        replace(cell, prior_rpy_deg=(0.0, 120.0, 0.0), push=push),
        replace(SLOW, phase_s=23.0), 60.0, ft_hz=100.0, pose_hz=100.0, seed=8,
    )  # fmt: skip
    analysis = analyze(fit.dataset, check.dataset)
    assert "creep" in names(analysis)
    assert num(analysis, "creep", "tau_s") == pytest.approx(15.0, rel=0.25)
    assert num(analysis, "creep", "fraction") == pytest.approx(0.005, rel=0.2)
    all_plausible(analysis)
    data = analysis.evaluation_data
    model = refit_states(analysis.final_model, data, analysis.sigma)
    comp = model.compensate(data)
    first = (data.t - data.t[0]) < 10.0
    assert float(np.max(np.linalg.norm(comp[first, :3], axis=1))) < 6 * check.noise_floor_N
    assert push_error(analysis, check) < 0.25


def test_a_static_pose_table_is_analysed() -> None:
    gain = (0.01, -0.006, -0.004, 0.0, 0.0, 0.0)
    table = static_poses(Physics(gain=gain), 100, seed=9)
    analysis = analyze(table)
    assert analysis.data.static
    assert len(analysis.data) == 100
    assert analysis.report()["payload"]["weight_N"] == pytest.approx(12.0, rel=0.01)  # type: ignore[index]
    assert names(analysis) == {"sensor_gain"}
    C = np.asarray(params(analysis, "sensor_gain")["matrix"])
    np.testing.assert_allclose(np.diag(C)[:3] - 1.0, gain[:3], atol=0.002)
    assert analysis.final.metric.force_rms < 0.5 * analysis.baseline.metric.force_rms


def test_a_vibration_outside_the_library_is_unexplained_not_an_effect() -> None:
    shaking = Physics(periodic=(0.7, (0.4, -0.3, 0.0, 0.0, 0.0, 0.0)), inertia_kgm2=(0, 0, 0))
    session = simulate(shaking, SLOW, 40.0, ft_hz=200.0, pose_hz=100.0, seed=10)
    analysis = analyze(session.dataset)
    assert names(analysis) == set()
    assert analysis.unexplained
    assert "periodic" in analysis.unexplained[0].correlates_with
    assert "0.7" in analysis.unexplained[0].correlates_with


def test_creep_is_undone_exactly_and_the_lowpass_is_the_generators() -> None:
    t = np.arange(0.0, 30.0, 0.05)
    x = np.stack([np.sin((k + 1) * 0.3 * t) for k in range(6)], axis=1)
    y = creep_response(x, 0.01, 3.0, t)
    np.testing.assert_allclose(invert_creep(y, 0.01, 3.0, t), x, atol=1e-12)
    # tau y' = x - y for x = sin(w t), y(0) = 0: the exact solution.
    w, tau = 2.0, 0.6
    exact = (np.sin(w * t) - w * tau * np.cos(w * t) + w * tau * np.exp(-t / tau)) / (
        1 + (w * tau) ** 2
    )
    y = lowpass(np.sin(w * t)[:, None], tau, t)[:, 0]
    assert float(np.max(np.abs(y - exact))) < 2e-3  # first-order hold of a sine at 20 Hz


def _model(effects: tuple[str, ...], **blocks: list[float]) -> EffectModel:
    structure = Structure(effects)
    params = np.zeros(structure.size)
    params[structure.slices()["base.weight_N"]] = 12.0
    for key, value in blocks.items():
        params[structure.slices()[key.replace("__", ".")]] = value
    return EffectModel(structure, params)


def test_the_real_recordings_three_effects_are_implausible_with_a_filter_likelier() -> None:
    # What the loop assembled on a 10 Hz recording of a 12 N tool (issue 18).
    at_10hz = Context(0.1)
    creep = _model(("creep",), creep__fraction=[0.47], creep__log_tau_s=[np.log(0.37)])
    verdict = judge("creep", creep, at_10hz)
    assert verdict is not None
    assert "signal_filter" in verdict.likelier
    offset = judge("time_offset", _model(("time_offset",), time_offset__offset_s=[-0.232]), at_10hz)
    assert offset is not None
    assert "signal_filter" in offset.likelier
    gain = _model(("sensor_gain",), sensor_gain__gain=[0.06, -0.02, 0.0, 0.0])
    assert judge("sensor_gain", gain, at_10hz) is not None
    # and what real hardware does produce is plausible
    assert (
        judge("time_offset", _model(("time_offset",), time_offset__offset_s=[0.01]), at_10hz)
        is None
    )
    plausible = _model(("creep",), creep__fraction=[0.004], creep__log_tau_s=[np.log(8.0)])
    assert judge("creep", plausible, at_10hz) is None
    lowpass_06 = _model(("signal_filter",), signal_filter__log_tau_s=[np.log(0.6)])
    assert judge("signal_filter", lowpass_06, at_10hz) is None


def test_the_cli_analyses_a_static_pose_table_it_used_to_refuse(tmp_path: Path) -> None:
    # Before: "only 0 windows of 50 ms have F/T rows and a pose".
    write_dataset(static_poses(Physics(), 100, seed=11), tmp_path / "poses")
    report, csv = tmp_path / "r.json", tmp_path / "out.csv"
    argv = ["analyze", str(tmp_path / "poses"), "--report", str(report), "--compensated", str(csv)]
    assert main(argv) == 0
    doc = json.loads(report.read_text())
    assert doc["static_poses"] is True
    assert doc["effects"] == []
    assert doc["payload"]["weight_N"] == pytest.approx(12.0, rel=0.01)
    rows = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert rows.shape == (100, 7)
    assert float(np.max(np.abs(rows[:, 1:4]))) < 0.1  # the 0.005 N noise of an averaged row
