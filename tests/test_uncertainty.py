"""The calibration's uncertainty carried to the compensated wrench, checked against
independent truths.

- Monte Carlo: parameters drawn from the identification's covariance, the compensation
  recomputed with each draw by the production compensator; the spread of the result
  against the linearised bound ``sqrt(diag(J_w Sigma J_w^T))``.
- The virtual paper cell: the payload identified from a sampled session of the simulator,
  whose own physics gives the true gravity load; the compensation's error against it,
  in units of the bound, over the session's poses and several seeds.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from driver_streams import compensate_world
from numpy.typing import NDArray

from ftbridge.daemon.calibrate.command import new_calibration
from ftbridge.daemon.calibration import Calibration, CalibrationError, payload_unusable
from ftbridge.daemon.config import Config, ControlSection
from ftbridge.daemon.runtime.identify_service import identified_calibration, known_frames
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.runtime.run_command import pipeline_settings
from ftbridge.daemon.runtime.transports import build_ft_driver, build_pose_drivers
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.estimator.calibration_solve import CalibrationSolution
from ftbridge.estimator.compensator import GravityCompensator
from ftbridge.estimator.frames import exp_so3, random_rotation
from ftbridge.estimator.gravity import identify_joint, identify_paper
from ftbridge.estimator.identification import identify_dataset
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.estimator.uncertainty import (
    CompensationUncertainty,
    compensation_jacobian,
    covariance_from_std_errors,
    fit_covariance,
    tared_covariance,
    worst_force_sigma,
    worst_torque_sigma,
)
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]

TRUE = PayloadParams(
    weight_N=176.032,
    cog_m=np.array([0.032, 0.013, 0.043]),
    F0_N=np.array([3.1, -2.4, 5.6]),
    M0_Nm=np.array([0.21, -0.35, 0.12]),
)


def identified(seed: int, n_poses: int = 12) -> tuple[PayloadParams, FloatArray]:
    """A joint fit on ``n_poses`` static poses with the mean noise of 1 s at 1000 Hz of a
    0.3 N / 0.03 N*m sensor."""
    rng = np.random.default_rng(seed)
    R = random_rotation(rng, n_poses)
    W = gravity_wrench(TRUE, R) + np.r_[TRUE.F0_N, TRUE.M0_Nm]
    W = W + rng.normal(0.0, 1.0, W.shape) * np.array([0.3] * 3 + [0.03] * 3) / np.sqrt(1000)
    fit = identify_joint(W, R)
    assert fit.covariance is not None
    return fit.payload, fit.covariance


def draw_payloads(
    payload: PayloadParams, cov: FloatArray, rng: np.random.Generator, n: int
) -> list[PayloadParams]:
    p0 = np.concatenate([payload.gravity_vector, payload.F0_N, payload.cog_m, payload.M0_Nm])
    out = []
    for p in rng.multivariate_normal(p0, cov, size=n):
        g = p[0:3]
        out.append(PayloadParams(float(np.linalg.norm(g)), p[6:9], p[3:6], p[9:12], g))
    return out


def test_the_jacobian_is_the_compensations_derivative() -> None:
    payload, _ = identified(0)
    R = exp_so3(np.array([0.4, -1.1, 0.3]))
    w = np.arange(6.0)
    p0 = np.concatenate([payload.gravity_vector, payload.F0_N, payload.cog_m, payload.M0_Nm])

    def comp(p: FloatArray) -> FloatArray:
        g = p[0:3]
        q = PayloadParams(float(np.linalg.norm(g)), p[6:9], p[3:6], p[9:12], g)
        return GravityCompensator(q).compensate(w, R)

    numeric = np.zeros((6, 12))
    for i in range(12):
        h = np.zeros(12)
        h[i] = 1e-6
        numeric[:, i] = (comp(p0 + h) - comp(p0 - h)) / 2e-6
    np.testing.assert_allclose(compensation_jacobian(payload, R), numeric, atol=1e-6)


def test_monte_carlo_spread_agrees_with_the_linearised_bound() -> None:
    payload, cov = identified(3)
    bound = CompensationUncertainty(payload, cov)
    rng = np.random.default_rng(7)
    draws = draw_payloads(payload, cov, rng, 20000)
    w = np.array([10.0, -20.0, 150.0, 1.0, -2.0, 0.5])
    for R in random_rotation(np.random.default_rng(11), 3):
        out = np.array([GravityCompensator(p).compensate(w, R) for p in draws])
        spread = out.std(axis=0)
        sigma = bound.sigma(R)
        # 20000 draws: the spread's own sampling error is 1/sqrt(2 n) = 0.5 %
        np.testing.assert_allclose(spread, sigma, rtol=0.03)


def test_after_a_tare_the_bound_vanishes_at_the_tare_pose_and_matches_monte_carlo() -> None:
    payload, cov = identified(5)
    R0, R1 = random_rotation(np.random.default_rng(2), 2)
    tared = tared_covariance(payload, cov, R0)
    bound = CompensationUncertainty(payload, tared)
    untared = CompensationUncertainty(payload, cov).sigma(R0)
    assert np.all(bound.sigma(R0) < 1e-5 * untared)  # zero to rounding
    # Monte Carlo: each drawn payload tared at R0 on the exact wrench there, then used at R1.
    w0 = gravity_wrench(TRUE, R0) + np.r_[TRUE.F0_N, TRUE.M0_Nm]
    w1 = gravity_wrench(TRUE, R1) + np.r_[TRUE.F0_N, TRUE.M0_Nm]
    out = []
    for p in draw_payloads(payload, cov, np.random.default_rng(8), 20000):
        offsets = w0 - gravity_wrench(p, R0)  # what srv/tare computes
        q = PayloadParams(p.weight_N, p.cog_m, offsets[:3], offsets[3:], p.gravity_dir)
        out.append(GravityCompensator(q).compensate(w1, R1))
    np.testing.assert_allclose(np.std(out, axis=0), bound.sigma(R1), rtol=0.03)


def test_std_errors_alone_give_a_diagonal_covariance() -> None:
    payload, _ = identified(4)
    std = {
        "weight_N": np.array(2.0),
        "F0_N": np.full(3, 0.1),
        "cog_m": np.full(3, 1e-3),
        "M0_Nm": np.full(3, 0.01),
    }
    C = covariance_from_std_errors(std, payload)
    u = payload.gravity_dir
    assert float(u @ C[0:3, 0:3] @ u) == pytest.approx(4.0)
    np.testing.assert_allclose(np.diag(C)[3:], np.repeat([0.01, 1e-6, 1e-4], 3))


def test_a_fit_gives_its_own_covariance_or_one_from_its_standard_errors() -> None:
    rng = np.random.default_rng(9)
    R = np.concatenate([[np.diag([1.0, -1.0, -1.0]), np.eye(3)], random_rotation(rng, 8)])
    W = gravity_wrench(TRUE, R) + np.r_[TRUE.F0_N, TRUE.M0_Nm] + rng.normal(0, 0.01, (10, 6))
    joint, paper = identify_joint(W, R), identify_paper(W, R)
    assert joint.covariance is not None
    np.testing.assert_array_equal(fit_covariance(joint), joint.covariance)
    assert paper.covariance is None  # the paper's procedure gives standard errors only
    C = fit_covariance(paper)
    np.testing.assert_allclose(np.sqrt(np.diag(C)[6:9]), paper.std_errors["cog_m"])


def test_the_covariance_round_trips_through_the_calibration_file_and_is_validated() -> None:
    payload, cov = identified(1)
    plain = Calibration(payload, source="test")
    with_cov = Calibration(payload, source="test", payload_covariance=cov)
    assert "payload_covariance" not in plain.to_json()
    back = Calibration.from_json(with_cov.to_json())
    assert back.payload_covariance is not None
    assert with_cov.payload_covariance is not None
    np.testing.assert_array_equal(back.payload_covariance, with_cov.payload_covariance)
    np.testing.assert_allclose(back.payload_covariance, cov, rtol=1e-8)  # symmetrised
    assert back.id == with_cov.id != plain.id
    doc = with_cov.to_json()
    doc.pop("id")
    doc["payload_covariance"]["matrix"][0][0] = -1.0
    with pytest.raises(CalibrationError, match="payload_covariance"):
        Calibration.from_json(doc)


@pytest.fixture(scope="module")
def paper_sessions() -> list[tuple[World, PayloadParams, FloatArray]]:
    """Three seeds of the paper scenario, each sampled as the devices would (tracker at
    250 Hz) and identified on its dwell windows."""
    out = []
    for seed in (1, 2, 3):
        world = World(load_scenario("paper"), seed=seed, start_s=0.0)
        dataset = world.sample_dataset(tracker_rate_hz=250.0, robot_rate_hz=None)
        fit = identify_dataset(dataset, windows=np.array(world.dwell_windows)).joint
        assert fit.covariance is not None
        out.append((world, fit.payload, fit.covariance))
    return out


def test_on_the_virtual_cell_the_compensation_error_stays_within_three_sigma(
    paper_sessions: list[tuple[World, PayloadParams, FloatArray]],
) -> None:
    z_all = []
    for world, payload, cov in paper_sessions:
        t = np.linspace(0.0, float(world.duration_s or 0.0), 600, endpoint=False)
        R = np.array([world.true_sensor_pose(ti)[:3, :3] for ti in t])
        truth = world.load_truth(t)
        offsets = np.r_[world.truth.payload.F0_N, world.truth.payload.M0_Nm]
        # the sensor's noise-free reading; what a perfect compensation leaves of it
        clean = truth.gravity + truth.inertial + truth.external + offsets
        error = GravityCompensator(payload).compensate_batch(clean, R) - (
            truth.inertial + truth.external
        )
        bound = CompensationUncertainty(payload, cov)
        sigma = np.array([bound.sigma(Ri) for Ri in R])
        z_all.append(error / sigma)
    z = np.concatenate(z_all)
    within = np.mean(np.abs(z) <= 3.0, axis=0)
    assert np.all(within >= 0.9), within
    # and the bound is not vacuous: the errors use a good part of it
    assert np.median(np.abs(z)) > 0.1


def test_the_stored_calibrations_carry_the_fits_covariance() -> None:
    rng = np.random.default_rng(12)
    R = random_rotation(rng, 10)
    W = gravity_wrench(TRUE, R) + np.r_[TRUE.F0_N, TRUE.M0_Nm] + rng.normal(0, 0.01, (10, 6))
    fit = identify_joint(W, R)
    assert fit.covariance is not None
    A_T_S = np.eye(4)
    solved = new_calibration(CalibrationSolution(None, fit, None, None), None, A_T_S, W, R, "t")
    assert solved.payload_covariance is not None
    np.testing.assert_allclose(solved.payload_covariance, fit.covariance, rtol=1e-8)
    # A hand-eye run keeps the previous payload and its covariance.
    kept = new_calibration(CalibrationSolution(None, None, None, None), solved, A_T_S, W, R, "t")
    assert kept.payload_covariance is not None
    np.testing.assert_array_equal(kept.payload_covariance, solved.payload_covariance)


def _published(
    world: World, calibration: Calibration, config: Config
) -> tuple[NDArray[np.int64], FloatArray, FloatArray]:
    """The compensated samples of the pipeline over 40-75 s (seven dwells and moves):
    sensor_seq, wrench, bound (NaN where none was published)."""
    published, _ = compensate_world(world, calibration, 40.0, 75.0, config)
    samples = published[TOPIC_WRENCH_COMPENSATED]
    seq = np.array([s.sensor_seq for s in samples])
    wrench = np.array([(*s.force, *s.torque) for s in samples])
    sigma = np.array(
        [(*s.sigma_force, *s.sigma_torque) if s.sigma_force else (np.nan,) * 6 for s in samples]
    )
    return seq, wrench, sigma


@pytest.mark.timeout(400)  # two pipelines over 35 s at 1 kHz: 40 s of CPU, 130 s loaded
def test_the_per_sample_bound_is_published_at_rest_only_and_holds_there() -> None:
    # The bound is the gravity calibration's part of the error (2 mN here); while the sensor
    # moves, the inertial compensation's error comes on top (the paper program's moves:
    # 2.7 N in the median), and the compensated filter carries it for about 2 s after the
    # stop. The live pipeline on the program's dwells and moves is judged by the truth: the
    # error of its compensated wrench less the part the sensor's and the tracker's noise put
    # in, i.e. the same pipeline on a twin world without noise (the pipeline is linear in
    # its inputs). Failing before: 2.9 % of the moving samples carried a bound their error
    # exceeded by more than 3 sigma, up to 60-80 ms into each move (the pose had to leave
    # the tracker's noise first), and the bound went out from 0.6 s after each stop while
    # the error exceeded it 5-30 times (10453 samples). Now the F/T residual stops it within
    # 10-20 ms of a start (the rest of the first 2 ms-52 ms of each move: its error exceeds
    # 6 mN at once, the sensor's noise is 0.3 N), and it comes back 2.2 s after the stop.
    scenario = load_scenario("paper")
    world = World(scenario, seed=3, start_s=0.0)
    truth = world.truth
    base = Calibration(truth.payload, truth.A_F_S, truth.A_LT_B, truth.A_T_S)
    identified = identify_dataset(world.sample_dataset(end_s=94.0))
    calibration = identified_calibration(identified, known_frames(base), base)
    assert calibration.payload_covariance is not None
    config = replace(Config(), control=replace(ControlSection(), uncertainty_per_sample=True))
    seq, _, sigma = _published(world, calibration, config)
    quiet = replace(
        scenario,
        sensor=replace(
            scenario.sensor, noise=np.zeros(6), counts_per_force=None, counts_per_torque=None
        ),
        tracker=replace(
            scenario.tracker,
            position_noise_m=0.0,
            position_noise_per_m=0.0,
            orientation_noise_deg=0.0,
        ),
    )
    twin_seq, twin_wrench, _ = _published(World(quiet, seed=3, start_s=0.0), calibration, config)
    np.testing.assert_array_equal(twin_seq, seq)  # the same samples (the same losses)
    t = 40.0 + (seq - 5000) / 1000.0
    load = world.load_truth(t)
    error = twin_wrench - load.external
    bounded = ~np.isnan(sigma[:, 0])
    with np.errstate(invalid="ignore"):
        z = np.max(np.abs(error) / np.where(bounded[:, None], sigma, np.inf), axis=1)
    exceeded = bounded & (z > 3.0)
    moving = np.linalg.norm(load.inertial[:, :3], axis=1) > 0.02
    start = moving & ~np.r_[False, moving[:-1]]
    into_move = np.arange(len(t)) - _last_true(start)  # samples (ms) since a move began
    assert moving.sum() > 10_000
    assert start.sum() >= 6
    assert not exceeded[~moving].any(), np.flatnonzero(exceeded[~moving])[:10]
    assert exceeded[moving].mean() < 0.01, exceeded[moving].mean()  # 0.69 % measured
    assert into_move[exceeded].max() < 60, into_move[exceeded].max()
    # at rest, settled (from 2.5 s after a move), the bound is published
    settled = np.arange(len(t)) - _last_true(moving) >= 2500
    assert settled.sum() > 2000
    assert bounded[settled].mean() > 0.9, bounded[settled].mean()


def _last_true(mask: NDArray[np.bool_]) -> NDArray[np.int64]:
    """For each index, the last index up to it where ``mask`` holds (-10**9: none yet)."""
    idx = np.where(mask, np.arange(len(mask)), -(10**9))
    return np.maximum.accumulate(idx)


def test_the_worst_bounds_cover_every_orientation_tightly() -> None:
    # The bounds against the largest per-axis sigma over 2000 random orientations: never
    # below it, and within the triangle inequality's slack (at most three times it).
    rng = np.random.default_rng(8)
    for seed in range(3):
        payload, cov = identified(seed, n_poses=6)
        bound = CompensationUncertainty(payload, cov)
        sigmas = np.array([bound.sigma(R) for R in random_rotation(rng, 2000)])
        largest_F, largest_T = float(sigmas[:, :3].max()), float(sigmas[:, 3:].max())
        worst_F, worst_T = worst_force_sigma(cov), worst_torque_sigma(payload, cov)
        assert largest_F <= worst_F <= 2.0 * largest_F, (largest_F, worst_F)
        assert largest_T <= worst_T <= 3.0 * largest_T, (largest_T, worst_T)


def test_a_payload_too_uncertain_to_compensate_with_is_marked_not_used() -> None:
    # A fit whose covariance allows more than the paper's 0.5 N (a window over a move gave
    # 154 N +- 23 N): the pipeline takes it as invalid -- nothing compensated, the status
    # says why -- while an identified one (0.005 N) is used.
    payload, cov = identified(1)
    good = Calibration(payload, np.eye(4), payload_covariance=cov)
    assert worst_force_sigma(cov) < 0.02
    assert payload_unusable(good) == ""
    # one sigma of 0.2 N on the force at some orientation: 0.6 N at three, over 0.5 N
    wide = replace(good, payload_covariance=cov * (0.2 / worst_force_sigma(cov)) ** 2)
    assert "covariance allows a compensated error of 0.6 N" in payload_unusable(wide)
    # the centre of gravity uncertain by 2 mm: 0.35 N*m at some orientation, 1.06 at three
    cog_only = np.zeros((12, 12))
    cog_only[6:9, 6:9] = np.eye(3) * 0.002**2
    loose = replace(good, payload_covariance=cov + cog_only)
    assert 0.34 < worst_torque_sigma(payload, cov + cog_only) < 0.36
    assert "N and 1.06 N*m" in payload_unusable(loose)
    # 1 mm: 0.53 N*m at three sigma, within the 0.8 N*m
    cog_only[6:9, 6:9] = np.eye(3) * 0.001**2
    assert payload_unusable(replace(good, payload_covariance=cov + cog_only)) == ""
    config = Config()
    tracker, robot = build_pose_drivers(config)
    for calibration, warned in ((good, False), (wide, True), (loose, True)):
        pipeline = Pipeline(
            ft=build_ft_driver(config),
            tracker=tracker,
            robot=robot,
            calibration=calibration,
            sink=_NoSink(),
            settings=pipeline_settings(config),
        )
        assert bool(pipeline.status().calibration_warning) is warned
        # the verdict is the pipeline's, never written into the calibration (its id and
        # file stay as stored; a new covariance of the same payload is judged afresh)
        assert pipeline.calibration is calibration
    # a later, tighter covariance of the same payload is used again
    pipeline.set_calibration(good)
    assert pipeline.status().calibration_warning == ""


class _NoSink:
    def wants(self, topic: str) -> bool:
        return False

    def publish(self, topic: str, sample: object) -> None:
        raise AssertionError("nothing asked for")
