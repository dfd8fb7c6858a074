"""The calibration ``ftbridge analyze --calibration`` writes carries the joint fit's payload
covariance, and the daemon publishes the one-sigma bound from it: checked against the
virtual cell's truth on three seeds of the analysis session (``analyze_case``), as
``test_uncertainty.py`` checks ``identify``'s."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from analyze_case import analysis_scenario, fit_session, wave_s
from numpy.typing import NDArray
from test_control_outputs import A_T_S, ListSink, feed, make_pipeline, rotations

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.offline.analyze_command import calibration_of
from ftbridge.daemon.runtime.control_outputs import ControlSettings
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.estimator.analysis import analyze
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.uncertainty import CompensationUncertainty
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]
SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def analysed() -> list[tuple[World, Calibration]]:
    """Each seed's fit session analysed; its calibration through the file's JSON."""
    out = []
    scenario = analysis_scenario()
    for seed in SEEDS:
        fit = fit_session(scenario, wave_s(1.0), seed)
        calibration = calibration_of(analyze(fit), fit, Path("fit"))
        document = json.loads(json.dumps(calibration.to_json()))
        out.append((World(scenario, seed=seed, start_s=0.0), Calibration.from_json(document)))
    return out


def test_the_bound_from_an_analyze_calibration_holds_against_the_truth(
    analysed: list[tuple[World, Calibration]],
) -> None:
    z_all = []
    for world, calibration in analysed:
        assert calibration.payload_covariance is not None
        t = np.linspace(0.0, wave_s(1.0), 400, endpoint=False)
        R = np.array([world.true_sensor_pose(ti)[:3, :3] for ti in t])
        truth = world.load_truth(t)
        offsets = np.r_[world.truth.payload.F0_N, world.truth.payload.M0_Nm]
        # the noise-free reading, and what a perfect compensation leaves of it
        clean = truth.gravity + truth.inertial + truth.external + offsets
        payload = calibration.payload
        error = GravityCompensator(payload).compensate_batch(clean, R) - (
            truth.inertial + truth.external
        )
        bound = CompensationUncertainty(payload, calibration.payload_covariance)
        z_all.append(error / np.array([bound.sigma(Ri) for Ri in R]))
    z = np.concatenate(z_all)
    within = np.mean(np.abs(z) <= 3.0, axis=0)
    assert np.all(within >= 0.9), within
    assert np.median(np.abs(z)) > 0.1  # not vacuous: the errors use a good part of it


def test_the_daemon_publishes_the_bound_of_an_analyze_calibration(
    analysed: list[tuple[World, Calibration]],
) -> None:
    _, analysed_calibration = analysed[0]
    cov = analysed_calibration.payload_covariance
    assert cov is not None
    calibration = Calibration(analysed_calibration.payload, A_T_S=A_T_S, payload_covariance=cov)
    sink = ListSink({TOPIC_WRENCH_COMPENSATED})
    pipeline = make_pipeline(sink, ControlSettings(uncertainty_per_sample=True), calibration)
    # one pose held for 2.5 s: the per-sample bound is published at rest only (from 1.93 s,
    # the filter's settling within 0.1 %: estimator/rest.py)
    R = [rotations(20)[7]] * 2500
    feed(pipeline, R, [np.zeros(6)] * len(R))
    bound = CompensationUncertainty(calibration.payload, cov)
    published = sink.wrenches(TOPIC_WRENCH_COMPENSATED)
    assert len(published) == len(R)
    held = [sample for sample in published if sample.sigma_force]
    assert len(held) > 300
    for sample in held:
        np.testing.assert_allclose([*sample.sigma_force, *sample.sigma_torque], bound.sigma(R[0]))
    status = pipeline.status()
    np.testing.assert_allclose([*status.sigma_force, *status.sigma_torque], bound.sigma(R[-1]))
    assert min(status.sigma_force) > 0.0
