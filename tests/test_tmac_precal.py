"""The T-Mac pre-calibration (``calibrate tmac-sensor``) against the virtual cell's truth.

The independent truth is the scenario's ``A_T_S``; the measurements are the world's (a ball
seated at the housing's reference points, the tracker's noise) -- offline for many seeds,
and once through the emScon emulator and the stationary client on loopback, the command's
own path, which also stores the result.
"""

from __future__ import annotations

import io
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from driver_streams import compensate_world
from scipy import stats
from scipy.spatial.transform import Rotation

from ftbridge.daemon.calibrate.tmac import latest_measured, run_tmac_calibration
from ftbridge.daemon.calibration import Calibration, CalibrationStore
from ftbridge.daemon.config import Config, StateConfig, TrackerSection
from ftbridge.daemon.runtime.identify_service import identified_calibration, known_frames
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.wire.messages import Flag, Message, PoseSource
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED, TOPIC_WRENCH_RAW
from ftbridge.drivers.egm import EgmConfig, EgmDriver
from ftbridge.drivers.emscon import EmsconConfig, EmsconDriver
from ftbridge.drivers.netft import NetFtConfig, NetFtDriver
from ftbridge.errors import EstimationError
from ftbridge.estimator.frames import exp_so3, log_so3, transform_error
from ftbridge.estimator.housing import HousingGeometry, fit_tmac_to_sensor, points_in_tmac
from ftbridge.estimator.identification import identify_dataset
from ftbridge.sim_devices.cell import CellAddresses, VirtualCell
from ftbridge.sim_devices.commanded import commanded_scenario
from ftbridge.sim_devices.scenario import load_scenario
from ftbridge.sim_devices.world import World

#: Seeds of the offline consistency check.
SEEDS = range(40)


def offline_fit(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fit on the world's own measurements at a still pose: (A_T_S, covariance, truth)."""
    world = World(load_scenario("paper"), seed, start_s=0.0)
    s, p, A = [], [], []
    for k, (_label, point) in enumerate(HousingGeometry().points()):
        t = 1.0 + 0.01 * k  # the scenario holds its start pose for its first seconds
        pose, _ = world.tracker_measurement(t)
        assert pose is not None
        world.place_reflector(point)
        ball = world.reflector_position(t)
        assert ball is not None
        s.append(point)
        p.append(ball)
        A.append(pose)
    fit = fit_tmac_to_sensor(np.stack(s), points_in_tmac(np.stack(p), np.stack(A)))
    return fit.A_T_S, fit.covariance, world.truth.A_T_S


def error_vector(A: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``(w, dt)`` as the fit's covariance has them: ``R = exp(w) R_true``, ``t = t_true + dt``."""
    return np.concatenate([log_so3(A[:3, :3] @ truth[:3, :3].T), A[:3, 3] - truth[:3, 3]])


@pytest.mark.offline
def test_the_fit_recovers_the_true_tmac_to_sensor_within_the_trackers_noise() -> None:
    A, covariance, truth = offline_fit(seed=1)
    angle, distance = transform_error(A, truth)
    # The paper cell's tracker: 10 um + 5 um/m position, 0.002 deg orientation noise per
    # record; over 16 cm of housing a few thousandths of a degree and some 10 um.
    assert math.degrees(float(angle)) < 0.05
    assert float(distance) * 1e3 < 0.1
    assert np.all(np.sqrt(np.diag(covariance)[3:]) * 1e3 < 0.1)


@pytest.mark.offline
def test_the_uncertainty_is_consistent_with_the_actual_error_over_seeds() -> None:
    # NEES = e^T C^-1 e follows 6 F(6, 18) when C is right (nees_bound): mean 6.75, sd 4.9
    # per seed, so its mean over 40 seeds lies within 6.75 +- 2.3 (3 sd); a covariance off
    # by a factor of 2 moves the mean to 3.4 or 13.5.
    nees = []
    for seed in SEEDS:
        A, covariance, truth = offline_fit(seed)
        e = error_vector(A, truth)
        nees.append(float(e @ np.linalg.solve(covariance, e)))
    assert 4.4 < float(np.mean(nees)) < 9.1, nees


def nees_bound(quantile: float, points: int) -> float:
    """The ``quantile`` of ``e^T C^-1 e`` for a fit over ``points`` reference points.

    ``C`` scales ``(J^T J)^-1`` by the residuals' variance over ``3 n - 6`` degrees of
    freedom, an estimate independent of the error to first order: the ratio follows
    ``6 F(6, 3 n - 6)`` (estimator/housing.py), not chi-square(6).
    """
    return 6.0 * float(stats.f.ppf(quantile, 6, 3 * points - 6))


@pytest.mark.offline
def test_the_normalised_error_follows_f_on_a_generator_written_from_the_equations() -> None:
    """An independent generator, not the world: a random ``A_T_S`` and T-Mac pose, every
    point and every T-Mac pose measured once, as the command measures them, with the paper
    cell's tracker noise (position 10 um + 5 um/m, 0.002 deg orientation), drawn here."""
    rng = np.random.default_rng(20261221)
    s = np.stack([point for _label, point in HousingGeometry().points()])
    nees = []
    for _ in range(3000):
        A_T_S = np.eye(4)
        A_T_S[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        A_T_S[:3, 3] = rng.uniform(-0.15, 0.15, 3)
        A_LT_T = np.eye(4)
        A_LT_T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        A_LT_T[:3, 3] = rng.uniform(1.5, 4.0) * Rotation.random(random_state=rng).apply([1, 0, 0])
        true_points = (A_LT_T @ A_T_S @ np.c_[s, np.ones(len(s))].T).T[:, :3]
        p, A = [], []
        for point in true_points:
            sigma = 10e-6 + 5e-6 * np.linalg.norm(point)
            p.append(point + sigma * rng.standard_normal(3))
            turn = Rotation.from_rotvec(math.radians(0.002) * rng.standard_normal(3))
            measured = np.eye(4)
            measured[:3, :3] = turn.as_matrix() @ A_LT_T[:3, :3]
            tmac_sigma = 10e-6 + 5e-6 * np.linalg.norm(A_LT_T[:3, 3])
            measured[:3, 3] = A_LT_T[:3, 3] + tmac_sigma * rng.standard_normal(3)
            A.append(measured)
        fit = fit_tmac_to_sensor(s, points_in_tmac(np.stack(p), np.stack(A)))
        e = error_vector(fit.A_T_S, A_T_S)
        nees.append(float(e @ np.linalg.solve(fit.covariance, e)))
    dof = 3 * len(s) - 6
    # The whole distribution, against F at p 1e-3: a covariance 20 % too large or too small
    # in variance, or scaled over 3 n degrees of freedom, fails it (each tried).
    assert stats.kstest(nees, lambda x: stats.f.cdf(np.asarray(x) / 6.0, 6, dof)).pvalue > 1e-3
    assert stats.kstest(nees, stats.chi2(6).cdf).pvalue < 1e-6  # the bound used before


@pytest.mark.offline
def test_points_on_a_line_are_refused() -> None:
    s = np.array([[0.0, 0.0, k * 0.01] for k in range(5)])
    with pytest.raises(EstimationError, match="line"):
        fit_tmac_to_sensor(s, s)


def test_the_command_measures_over_emscon_and_stores_tmac_to_sensor(tmp_path: Path) -> None:
    seed = 3
    world = World(commanded_scenario(load_scenario("paper"), seed), seed)
    store = CalibrationStore(tmp_path)
    # a calibration without tmac_to_sensor, as configs had it before
    store.replace(Calibration(world.truth.payload, world.truth.A_F_S), expected_version=0)
    out = io.StringIO()
    report = run_tmac_calibration(Config(state=StateConfig(tmp_path)), out, sim_world=world)
    stored = store.load()
    assert stored is not None
    assert stored.version == 2
    assert stored.source == "calibrate tmac-sensor"
    assert stored.A_T_S is not None
    angle, distance = transform_error(stored.A_T_S, world.truth.A_T_S)
    assert math.degrees(float(angle)) < 0.05, out.getvalue()
    assert float(distance) * 1e3 < 0.1, out.getvalue()
    assert len(report["fit"]["residuals_mm"]) == 8
    # One draw per run, whose noise depends on when the tracker measured: the bound a
    # right covariance exceeds once in 10^4 runs. A gross error (units, blocks swapped)
    # gives thousands.
    assert report["truth_errors"]["nees"] < nees_bound(0.9999, 8), out.getvalue()


class NoSink:
    def wants(self, topic: str) -> bool:
        return False

    def publish(self, topic: str, sample: Message) -> None:
        pass


@pytest.mark.offline
def test_a_tracker_without_tmac_to_sensor_is_a_loud_status_never_the_identity() -> None:
    world = World(load_scenario("paper"), 0, start_s=0.0)
    without = Calibration(world.truth.payload, world.truth.A_F_S)
    pipeline = Pipeline(
        ft=NetFtDriver(NetFtConfig(host="127.0.0.1")),  # never started: no I/O
        tracker=EmsconDriver(EmsconConfig("127.0.0.1", port=1)),
        robot=None,
        calibration=without,
        sink=NoSink(),
    )
    assert "no tmac_to_sensor" in pipeline.status().pose_warning
    pipeline.set_calibration(replace(without, A_T_S=world.truth.A_T_S))
    assert pipeline.status().pose_warning == ""


def test_on_a_real_cell_the_operator_is_prompted_to_seat_and_take_off_the_ball(
    tmp_path: Path,
) -> None:
    """The configured tracker (here the emulator on loopback) and a person answering the
    prompts: the person seats the ball where the prompt says, and takes it off again."""
    seed = 5
    world = World(commanded_scenario(load_scenario("paper"), seed), seed)
    points = dict(HousingGeometry().points())
    out = io.StringIO()
    answered: list[str] = []

    def operator() -> str:
        prompt = out.getvalue().splitlines()[-1]
        answered.append("seat" if prompt.startswith("seat") else "take")
        if prompt.startswith("seat the ball in nest "):
            world.place_reflector(points[prompt.split()[5]])
        else:
            assert "take the ball off" in prompt
            world.place_reflector(None)
        return ""

    robot = EgmDriver(EgmConfig(host="127.0.0.1", port=0))
    robot.start()
    robot.set_guidance_target(world.robot_measurement(0.0))
    try:
        with VirtualCell(world, CellAddresses(egm_to=robot.address)) as cell:
            host, port = cell.emscon.address
            config = Config(
                state=StateConfig(tmp_path), tracker=TrackerSection(host=host, port=port)
            )
            report = run_tmac_calibration(config, out, read_line=operator)
            commands = cell.emscon.stats().commands
    finally:
        robot.close()
    assert answered == ["seat", "take"] * 8
    # a T-Mac measurement, then per point the ball and the T-Mac again (the second also the
    # next point's first): 2 * 8 + 1 stationary measurements of two commands each (mode,
    # start), after at most three to set the session up (status, initialise, units)
    assert commands <= 3 + 2 * (2 * 8 + 1), commands
    A = np.array(report["fit"]["tmac_to_sensor"])
    angle, distance = transform_error(A, world.truth.A_T_S)
    assert math.degrees(float(angle)) < 0.05
    assert float(distance) * 1e3 < 0.1
    # nothing to store it in: the run's report, which calibrate handeye|payload|all reads
    assert "no calibration" in out.getvalue()
    found = latest_measured(tmp_path)
    assert found is not None
    np.testing.assert_allclose(found[0], A, atol=1e-12)


def test_a_new_tmac_to_sensor_invalidates_the_payload_identified_under_the_old_one(
    tmp_path: Path,
) -> None:
    # The payload was identified (the paper program's dwells) under an A_T_S 0.05 deg off;
    # calibrate tmac-sensor then measures the true one. The old payload under the new
    # A_T_S is off by about W * 0.05 deg (0.15 N): no compensated number may come out of
    # it unflagged -- the calibration marks the payload invalid, the daemon compensates
    # nothing (raw and filtered flagged uncalibrated) and says why, until it is identified
    # again.
    seed = 3
    world = World(commanded_scenario(load_scenario("paper"), seed), seed)
    recorded = World(load_scenario("paper"), seed, start_s=0.0)
    np.testing.assert_array_equal(recorded.truth.A_T_S, world.truth.A_T_S)
    old = world.truth.A_T_S.copy()
    old[:3, :3] = old[:3, :3] @ exp_so3(np.radians([0.05, 0.0, 0.0]))
    data = recorded.sample_dataset(end_s=94.0)
    identified = identify_dataset(replace(data, meta=replace(data.meta, tmac_to_sensor=old)))
    truth = world.truth
    store = CalibrationStore(tmp_path)
    store.replace(
        Calibration(identified.joint.payload, truth.A_F_S, truth.A_LT_B, old), expected_version=0
    )
    out = io.StringIO()
    report = run_tmac_calibration(Config(state=StateConfig(tmp_path)), out, sim_world=world)
    stored = store.load()
    assert stored is not None
    assert "identified under another tmac_to_sensor" in stored.payload_invalid
    assert report["calibration"]["payload_invalid"] == stored.payload_invalid
    assert "warning: the payload was identified under another" in out.getvalue()

    # The daemon with it, over dwells of the program: before, it published the old payload's
    # compensation unflagged, 0.12 N off in the median where the truth had been at rest 1 s.
    # Switched to at run time from a payload in use, with a covariance as identification
    # stores one: the status states no bound for a payload it does not use, nor a pose
    # source it does not compensate with.
    covariance = np.eye(12) * 1e-6
    valid = replace(stored, payload_invalid="", payload_covariance=covariance)
    invalid = replace(stored, payload_covariance=covariance)
    _, switched = compensate_world(recorded, valid, 20.0, 22.0, then=invalid)
    assert (list(switched.sigma_force), switched.pose_source) == ([], PoseSource.NONE)
    published, status = compensate_world(recorded, stored, 20.0, 40.0)
    routine = {Flag.POSE_EXTRAPOLATED}  # a pose 0-4 ms past its 250 Hz stream's newest
    unflagged = [s for s in published.get(TOPIC_WRENCH_COMPENSATED, []) if set(s.flags) <= routine]
    assert not unflagged
    assert all(Flag.UNCALIBRATED in s.flags for s in published[TOPIC_WRENCH_RAW])
    assert status.calibration_warning == stored.payload_invalid
    assert status.pipeline is not None
    assert status.pipeline.published == 0

    # Identified again under the new A_T_S (as srv/identify stores it): in use again.
    meta = replace(data.meta, tmac_to_sensor=stored.A_T_S)
    again = identified_calibration(
        identify_dataset(replace(data, meta=meta)), known_frames(stored), stored
    )
    assert again.payload_invalid == ""
    published, status = compensate_world(recorded, again, 20.0, 23.0)
    assert status.calibration_warning == ""
    assert any(set(s.flags) <= routine for s in published[TOPIC_WRENCH_COMPENSATED])
