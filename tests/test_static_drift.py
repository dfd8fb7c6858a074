"""``ftbridge analyze`` on static holds of the independent generator (``independent_cell``).

A hold of two hours at 1 Hz: the zero drifts with time and with a temperature that warms up
exponentially and cycles slowly, under white noise and a Gauss-Markov wander (drift
residuals are not white). The generator shares no code with the effect library.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from independent_cell import Hold, Physics, static_hold
from scipy.spatial.transform import Rotation

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.cli import main
from ftbridge.errors import EstimationError
from ftbridge.estimator.analysis import analyze, analyze_session
from ftbridge.estimator.dataset import Dataset, PoseTable, write_dataset
from ftbridge.estimator.payload import PayloadParams
from ftbridge.estimator.static_drift import (
    MAX_ROTATION_DEG,
    START_S,
    HoldAnalysis,
    analyze_hold,
    fit_linear,
)
from ftbridge.estimator.static_drift import static_hold as is_hold

pytestmark = pytest.mark.offline

HOLD = Hold()


def _analyze(session_hold: Hold, seed: int) -> tuple[HoldAnalysis, object]:
    s = static_hold(Physics(), session_hold, seed=seed)
    result = analyze_session(s.dataset)
    assert isinstance(result, HoldAnalysis)
    return result, s


def test_the_rates_match_the_truth_within_their_stated_errors() -> None:
    # Held-out seeds: 16 holds, 12 rates each. Plain least-squares errors are about 5x too
    # small (measured over 15 other holds: z rms 4.7, 52 % beyond 3); with the
    # autocorrelation correction the z-scores are near unit normal (std 1.08, 0.6 % beyond
    # 3 over 30 other holds).
    z: list[np.ndarray] = []
    for seed in range(500, 516):
        s = static_hold(Physics(), HOLD, seed=seed)
        ft = s.dataset.ft
        assert ft.temp_c is not None
        hours = (ft.t - ft.t[0]) / 3600.0
        dT = ft.temp_c - ft.temp_c[ft.t <= ft.t[0] + START_S].mean()
        fit = fit_linear(hours, dT, ft.wrench, ("time", "temperature"))
        z.append((fit.rate("time") - HOLD.time_rate_per_h) / fit.rate_std("time"))
        z.append((fit.rate("temperature") - HOLD.temp_rate_per_K) / fit.rate_std("temperature"))
    zs = np.concatenate(z)
    assert float(np.mean(np.abs(zs) > 3.0)) <= 0.03
    assert 0.6 < float(np.sqrt(np.mean(zs**2))) < 1.4


def test_a_hold_is_recognised_and_its_drift_and_errors_come_out_right() -> None:
    analysis, s = _analyze(HOLD, 601)
    report = analysis.report()
    assert report["session"] == "static_hold"
    payload = report["payload"]
    assert isinstance(payload, dict)
    assert payload["identifiable"] is False
    assert analysis.separable is True
    joint = analysis.joint
    assert joint is not None
    assert joint.term_correlation is not None
    assert abs(joint.term_correlation) < 0.95
    for term, truth in (("time", HOLD.time_rate_per_h), ("temperature", HOLD.temp_rate_per_K)):
        assert np.all(np.abs(joint.rate(term) - truth) < 4.0 * joint.rate_std(term))
    assert analysis.significant
    assert not analysis.implausible
    assert analysis.unexplained == []
    # after: what is left is the generator's wander and white noise
    noise = s.wander + s.white  # type: ignore[attr-defined]
    truth_after = np.sqrt(np.mean((noise - noise.mean(axis=0)) ** 2, axis=0))
    np.testing.assert_allclose(analysis.after.channels, truth_after, rtol=0.05)
    # before: the true drift plus noise about the start (first 60 s) of the same
    t = s.dataset.ft.t  # type: ignore[attr-defined]
    total = s.drift + noise  # type: ignore[attr-defined]
    truth_before = total - total[t <= t[0] + START_S].mean(axis=0)
    np.testing.assert_allclose(
        analysis.before.channels, np.sqrt(np.mean(truth_before**2, axis=0)), rtol=1e-9
    )
    assert analysis.before.force_rms > 2.0 * analysis.after.force_rms
    # the noise floor: the white noise (successive differences see little of the wander)
    np.testing.assert_allclose(analysis.sigma, HOLD.noise, rtol=0.1)
    # held out: the drift extrapolated over the last fifth stays near the noise
    after_held = report["held_out"]["after"]  # type: ignore[index]
    assert after_held["force_rms"] < 1.2 * analysis.after.force_rms
    effects = analysis.calibration_effects()["bias_drift"]
    assert effects["per"] in ("s", "K")


def test_time_and_temperature_that_rise_together_are_reported_not_separable() -> None:
    # A warm-up slow against the hold: the temperature rises almost linearly with time.
    collinear = replace(HOLD, warm_tau_s=1e6, warm_K=2000.0, cycle_K=0.0)
    analysis, _ = _analyze(collinear, 602)
    assert analysis.separable is False
    assert analysis.joint is None
    drift = analysis.report()["drift"]
    assert isinstance(drift, dict)
    assert drift["joint"] is None
    assert set(drift["alternatives"]) == {"time", "temperature"}
    assert any("cannot be separated" in n for n in analysis.notes)
    # either alone explains the same drift: one term goes into the calibration
    assert set(analysis.calibration_effects()) == {"bias_drift"}


def test_a_step_in_the_offsets_comes_back_as_unexplained() -> None:
    stepped = replace(HOLD, step_s=4000.0, step=(0.15, 0.0, 0.0, 0.0, 0.0, 0.0))
    analysis, _ = _analyze(stepped, 603)
    steps = [u for u in analysis.unexplained if u.kind == "step"]
    assert steps, [u.kind for u in analysis.unexplained]
    step = steps[0]
    assert abs(float(str(step.detail["t_s"])) - 4000.0) < 120.0
    size = np.asarray(step.detail["size"])
    assert size[0] == pytest.approx(0.15, rel=0.3)
    assert np.all(np.abs(size[1:3]) < 0.05)


def test_a_temperature_cycle_the_time_model_misses_comes_back_as_unexplained() -> None:
    # The sensor reports no temperature: the linear time drift cannot follow the 30 min
    # cycle of the room, which is left in the residual as a period.
    unrecorded = replace(HOLD, record_temperature=False, cycle_K=2.0)
    analysis, _ = _analyze(unrecorded, 607)
    assert analysis.separable is None
    periodic = [u for u in analysis.unexplained if u.kind == "periodic"]
    assert periodic, [u.kind for u in analysis.unexplained]
    f = float(str(periodic[0].detail["frequency_hz"]))
    assert f == pytest.approx(1.0 / HOLD.cycle_s, rel=0.1)
    # and it is the temperature's: Fz drifts most per kelvin (0.04 N/K)
    assert int(np.argmax(periodic[0].explained[:3])) == 2


def test_a_drift_no_strain_gauge_has_is_implausible_and_stays_out_of_the_calibration() -> None:
    fast = replace(
        HOLD,
        time_rate_per_h=(20.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        temp_rate_per_K=(0.0,) * 6,
        record_temperature=False,
    )
    analysis, _ = _analyze(fast, 604)
    assert [i["term"] for i in analysis.implausible] == ["time"]
    assert analysis.calibration_effects() == {}


def test_analyze_itself_points_a_hold_to_the_drift_analysis() -> None:
    s = static_hold(Physics(), replace(HOLD, duration_s=600.0), seed=605)
    assert is_hold(s.dataset).static
    with pytest.raises(EstimationError, match="holds one pose"):
        analyze(s.dataset)
    assert isinstance(analyze_hold(s.dataset, is_hold(s.dataset)), HoldAnalysis)


def test_the_cli_analyses_a_hold_and_adds_its_drift_to_a_calibration(tmp_path: Path) -> None:
    # Before: "only 0 windows of 50 ms have F/T rows and a pose".
    s = static_hold(Physics(), HOLD, seed=606)
    write_dataset(s.dataset, tmp_path / "hold")
    report, cal = tmp_path / "r.json", tmp_path / "cal.json"
    argv = ["analyze", str(tmp_path / "hold"), "--report", str(report), "--calibration", str(cal)]
    # no calibration to add the drift to: refused, the report still written
    assert main(argv) != 0
    doc = json.loads(report.read_text())
    assert doc["session"] == "static_hold"
    assert doc["payload"]["identifiable"] is False
    assert "Payload" in report.with_suffix(".md").read_text()
    payload = PayloadParams(12.0, np.array([0.0, 0.0, 0.05]), np.zeros(3), np.zeros(3))
    earlier = Calibration(payload=payload, effects={"time_offset": {"offset_s": 0.01}})
    cal.write_text(json.dumps(earlier.to_json()))
    assert main(argv) == 0
    merged = Calibration.from_json(json.loads(cal.read_text()))
    assert merged.payload.weight_N == 12.0
    assert merged.effects["time_offset"] == {"offset_s": 0.01}
    assert merged.effects["bias_drift"] == doc["calibration_effects"]["bias_drift"]


def test_a_single_pose_row_is_a_hold_and_a_pose_that_moves_is_not() -> None:
    s = static_hold(Physics(), replace(HOLD, duration_s=1200.0), seed=608)
    ds = s.dataset
    robot = ds.robot
    assert robot is not None
    one = PoseTable(robot.t[:1], robot.xyz[:1], robot.q_wxyz[:1])
    single = Dataset(ds.ft, robot=one, meta=ds.meta)
    assert is_hold(single).static
    assert isinstance(analyze_session(single), HoldAnalysis)
    # every other pose turned by 0.2 deg about the sensor's X: 0.1 deg from the mean
    # orientation, twice the threshold -- not a hold
    R = Rotation.from_quat(robot.q_wxyz[:, [1, 2, 3, 0]])
    turned = R * Rotation.from_rotvec([np.radians(0.2), 0.0, 0.0])
    q = robot.q_wxyz.copy()
    q[1::2] = turned.as_quat()[1::2][:, [3, 0, 1, 2]]
    wobble = Dataset(ds.ft, robot=PoseTable(robot.t, robot.xyz, q), meta=ds.meta)
    hold = is_hold(wobble)
    assert hold.rotation_spread_deg == pytest.approx(0.1, rel=0.05)
    assert not hold.static
    assert hold.rotation_spread_deg > MAX_ROTATION_DEG
