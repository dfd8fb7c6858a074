"""The effects found by ``analyze`` applied online: the calibration file and the pipeline.

The end-to-end test fits a session with a 10 ms pose latency and sensor creep, writes the
calibration ``analyze --calibration`` makes, and replays a later session through the
daemon's pipeline (``ftbridge replay``) with it and with the same calibration stripped of
its effects: the live compensated wrench must show the offline gain.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from analyze_case import analysis_scenario, sessions, with_effects
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, CalibrationError
from ftbridge.daemon.config import Config
from ftbridge.daemon.offline.analyze_command import calibration_of
from ftbridge.daemon.offline.interchange import import_dataset
from ftbridge.daemon.offline.recording_reader import Recording
from ftbridge.daemon.offline.replay import run_replay
from ftbridge.daemon.wire.messages import WrenchSample
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.estimator.analysis import analyze
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.dataset import write_dataset
from ftbridge.estimator.effect_compensator import EffectCompensator, EffectParams
from ftbridge.estimator.effects_model import pose_stream
from ftbridge.estimator.payload import PayloadParams

pytestmark = pytest.mark.offline

PAYLOAD = PayloadParams(176.0, np.array([0.03, 0.01, 0.04]), np.array([1.0, 2.0, 3.0]))


def test_no_effects_is_the_paper_compensator() -> None:
    rng = np.random.default_rng(5)
    plain = GravityCompensator(PAYLOAD)
    online = EffectCompensator(PAYLOAD, EffectParams.from_effects({}))
    for t in range(20):
        w = rng.normal(0.0, 50.0, 6)
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.linalg.det(R)
        np.testing.assert_allclose(online.compensate(w, R, 0.1 * t), plain.compensate(w, R))
    assert EffectParams.from_effects({}).empty


def test_drift_gain_and_creep_are_undone_so_a_push_comes_out_right() -> None:
    # The forward chain written out: w = C creep(L + push) + offsets + rate (t - t0), with
    # creep lp += (1 - beta) (x - lp), read = x - f (x - lp); online it must be inverted
    # on the measurement, the push coming out at its size (not scaled by C, not creeped).
    C = np.eye(6) + np.diag([0.012, -0.008, -0.004, 0.006, -0.002, -0.004])
    C[0, 1] = 0.003
    rate = np.array([0.1, 0, 0, 0, 0, 0])
    effects = EffectParams.from_effects(
        {
            "bias_drift": {"rate": rate.tolist(), "per": "s"},
            "sensor_gain": {"dK": np.zeros((6, 3)).tolist(), "matrix": C.tolist()},
            "creep": {"tau_s": 1.0, "fraction": 0.01},
        }
    )
    online = EffectCompensator(PAYLOAD, effects)
    B = np.vstack([np.eye(3), np.array([[0, -0.04, 0.01], [0.04, 0, -0.03], [-0.01, 0.03, 0]])])
    offsets = np.concatenate([PAYLOAD.F0_N, PAYLOAD.M0_Nm])
    dt, f = 0.001, 0.01
    beta = np.exp(-dt / 1.0)
    lp: NDArray[np.float64] | None = None
    worst = 0.0
    for k in range(3000):
        t = 10.0 + k * dt
        angle = 1.5 * np.sin(2.0 * t)
        R = np.array(
            [[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]]
        )
        push = np.array([7.8, -5.2, 24.2, 0.0, 0.0, 0.0]) if 1000 <= k < 2000 else np.zeros(6)
        x = B @ (R.T @ PAYLOAD.gravity_vector) + push
        lp = x.copy() if lp is None else beta * lp + (1 - beta) * x
        w = C @ (x - f * (x - lp)) + offsets + rate * (t - 10.0)
        worst = max(worst, float(np.max(np.abs(online.compensate(w, R, t) - push))))
    assert worst < 1e-9


def test_a_filter_on_the_wrench_stream_filters_the_model_load_online() -> None:
    online = EffectCompensator(
        PAYLOAD, EffectParams.from_effects({"signal_filter": {"tau_s": 0.5}})
    )
    plain = GravityCompensator(PAYLOAD)
    flipped = np.diag([1.0, -1.0, -1.0])
    online.compensate(plain.compensate(np.zeros(6), np.eye(3)) * 0.0, np.eye(3), 0.0)
    # the reading held at the upright value: half a second after the flip the filtered
    # model load has moved (1 - e^-1) of the way to the flipped one
    w_upright = -plain.compensate(np.zeros(6), np.eye(3))
    out = online.compensate(w_upright, flipped, 0.5)
    L_up = w_upright - np.concatenate([PAYLOAD.F0_N, PAYLOAD.M0_Nm])
    L_flip = -plain.compensate(np.zeros(6), flipped) - np.concatenate([PAYLOAD.F0_N, PAYLOAD.M0_Nm])
    expected = L_up - (L_up + (1 - np.exp(-1.0)) * (L_flip - L_up))
    np.testing.assert_allclose(out, expected, atol=1e-9)


@pytest.mark.parametrize(
    ("effects", "message"),
    [
        ({"time_offset": {}}, "time_offset: missing parameter 'offset_s'"),
        ({"bias_drift": {"rate": [1, 2]}}, "bias_drift.rate"),
        ({"bias_drift": {"rate": [0] * 6, "per": "K"}}, "temp_ref_c"),
        ({"creep": {"tau_s": -1, "fraction": 0.1}}, "tau_s > 0"),
        ({"wobble": {}}, "unknown effect 'wobble'"),
    ],
)
def test_bad_effects_are_refused_naming_the_key(effects: dict[str, object], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EffectParams.from_effects(effects)
    doc = Calibration(payload=PAYLOAD).to_json()
    doc["effects"] = effects
    del doc["id"]
    with pytest.raises(CalibrationError, match="effects"):
        Calibration.from_json(doc)


def test_old_calibration_files_without_effects_still_load() -> None:
    doc = Calibration(payload=PAYLOAD).to_json()
    del doc["effects"]
    del doc["id"]
    calibration = Calibration.from_json(doc)
    assert calibration.effects == {}
    assert EffectParams.from_effects(calibration.effects).empty


def _window_rms(t: NDArray[np.float64], wrench: NDArray[np.float64]) -> tuple[float, float]:
    """RMS of the force and torque norms of 50 ms window means."""
    index = np.floor((t - t[0]) / 0.05).astype(int)
    counts = np.bincount(index)
    sums = np.stack([np.bincount(index, wrench[:, k]) for k in range(6)], axis=1)
    means = sums[counts > 0] / counts[counts > 0, None]
    f = np.sqrt(np.mean(np.sum(means[:, :3] ** 2, axis=1)))
    m = np.sqrt(np.mean(np.sum(means[:, 3:] ** 2, axis=1)))
    return float(f), float(m)


def _compensated_error(path: Path, after_s: float) -> float:
    """RMS of the compensated force norm in 50 ms window means, after ``after_s``."""
    with Recording(path) as recording:
        samples = [
            r.sample
            for r in recording.samples(topics={TOPIC_WRENCH_COMPENSATED})
            if isinstance(r.sample, WrenchSample)
        ]
    t = np.array([s.t_ns for s in samples]) / 1e9
    force = np.array([s.force for s in samples])
    keep = t >= t[0] + after_s
    index = np.floor((t[keep] - t[keep][0]) / 0.05).astype(int)
    counts = np.bincount(index)
    sums = np.stack([np.bincount(index, force[keep, k]) for k in range(3)], axis=1)
    means = np.asarray(sums[counts > 0] / counts[counts > 0, None], dtype=np.float64)
    return float(np.sqrt(np.mean(np.sum(means**2, axis=1))))


def test_the_gain_holds_live_through_the_pipeline(tmp_path: Path) -> None:
    effects = {"time_offset": {"tracker_s": 0.010}, "creep": {"tau_s": 8.0, "fraction": 0.004}}
    s = sessions(with_effects(analysis_scenario(), effects))
    analysis = analyze(s.fit, s.check)
    assert {"time_offset", "creep"} <= {e.name for e in analysis.effects}
    calibration = calibration_of(analysis, s.fit, tmp_path / "fit")
    stored = Calibration.from_json(json.loads(json.dumps(calibration.to_json())))
    assert set(stored.effects) == {e.name for e in analysis.effects}
    plain = Calibration(
        payload=stored.payload, A_F_S=stored.A_F_S, A_LT_B=stored.A_LT_B, A_T_S=stored.A_T_S
    )
    write_dataset(s.check, tmp_path / "check")
    import_dataset(tmp_path / "check", tmp_path / "check.mcap")
    for name, cal in (("with.mcap", stored), ("without.mcap", plain)):
        run_replay(
            tmp_path / "check.mcap", config=Config(), calibration=cal, out_mcap=tmp_path / name
        )
    # after the Kalman filter's settling (the paper's filter rises in 0.4 s)
    with_effects_rms = _compensated_error(tmp_path / "with.mcap", 2.0)
    without_rms = _compensated_error(tmp_path / "without.mcap", 2.0)
    offline = analysis.final.metric.force_rms
    assert with_effects_rms < 0.5 * without_rms
    assert with_effects_rms < 1.5 * offline


def test_inertial_terms_online_follow_the_offline_model() -> None:
    # The payload's inertia on a fast program: the online compensator, fed sample by
    # sample with the tracker's pose, removes most of the inertial wrench. Its causal
    # derivatives lag the offline analysis's centred ones, so it is not as good offline.
    s = sessions(analysis_scenario(speed=1.5, inertia_kgm2=0.3), speed=1.5)
    analysis = analyze(s.fit, s.check)
    assert "inertial" in {e.name for e in analysis.effects}
    payload = PayloadParams.from_dict(analysis.report()["payload"])  # type: ignore[arg-type]
    effects = EffectParams.from_effects(analysis.calibration_effects())
    stream = pose_stream(s.check)
    t = s.check.ft.t
    R = stream.orientation(t)
    p = stream.position(t)
    results = {}
    for name, compensator in (
        ("with", EffectCompensator(payload, effects)),
        ("without", EffectCompensator(payload, EffectParams())),
    ):
        out = np.array(
            [
                compensator.compensate(w, R[i], float(t[i]), None, p[i])
                for i, w in enumerate(s.check.ft.wrench)
            ]
        )
        results[name] = _window_rms(t, out)
    assert results["with"][1] < 0.5 * results["without"][1]  # torque
    assert results["with"][0] < 0.7 * results["without"][0]  # force
