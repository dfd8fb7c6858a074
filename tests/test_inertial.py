"""Online inertial compensation: the kinematics against closed-form motion, the Newton-Euler
wrench against hand-built cases, the inertia's identification, and the pipeline on the
paper cell's free rotation judged against the virtual cell's truth."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from driver_streams import BOOT_NS, driver_samples, paper_world, run_pipeline, truth_calibration
from numpy.typing import NDArray
from scipy.signal import lfilter

from ftbridge.daemon.calibration import Calibration
from ftbridge.daemon.config import Config, parse_config
from ftbridge.daemon.wire.messages import Flag, PoseSource, WrenchSample
from ftbridge.daemon.wire.topics import TOPIC_WRENCH_COMPENSATED
from ftbridge.drivers.base import Stamped
from ftbridge.errors import ConfigError, EstimationError
from ftbridge.estimator.dataset import ForceTorqueTable
from ftbridge.estimator.frames import exp_so3, random_rotation
from ftbridge.estimator.identification import identify_dataset
from ftbridge.estimator.inertia_identification import identify_inertia
from ftbridge.estimator.inertial import (
    fit_inertia,
    inertia_matrix,
    inertial_wrench,
    plausibility,
    too_uncertain,
)
from ftbridge.estimator.motion import (
    MotionEstimator,
    MotionLag,
    MotionSpans,
    acceleration_response,
)
from ftbridge.sim_devices.physics import SensorMotion, payload_wrench

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]
G0 = 9.80665


# --- Newton-Euler, from first principles ---------------------------------------------------


def test_a_spinning_point_mass_pulls_the_sensor_outward() -> None:
    # 2 kg at c = (0.1, 0, 0.05) m, the sensor spinning at 3 rad/s about its z axis. The
    # mass runs on a circle of radius 0.1 m: the sensor must pull it inward with m w^2 r,
    # so the mass pulls the sensor outward (+x) with 2 * 9 * 0.1 = 1.8 N. That force acts
    # at c: moment c x F = (0, 0.05 * 1.8, 0) about the sensor origin.
    W = inertial_wrench(2.0, [0.1, 0.0, 0.05], np.zeros((3, 3)), [0, 0, 3.0], [0, 0, 0], [0] * 3)
    np.testing.assert_allclose(W, [1.8, 0.0, 0.0, 0.0, 0.09, 0.0], atol=1e-12)


def test_an_accelerated_disc_twists_the_sensor_back() -> None:
    # A disc centred on the sensor axis, Izz = 0.2 kg m^2, spun up at 5 rad/s^2: the
    # sensor applies +1 N*m to it, so it reads -1 N*m. A linear acceleration of the
    # sensor of 2 m/s^2 along x needs 3 kg * 2 m/s^2 from the sensor: it reads -6 N.
    J = np.diag([0.1, 0.1, 0.2])
    W = inertial_wrench(3.0, np.zeros(3), J, [0, 0, 0], [0, 0, 5.0], [2.0, 0, 0])
    np.testing.assert_allclose(W, [-6.0, 0, 0, 0, 0, -1.0], atol=1e-12)


def test_a_tumbling_body_needs_the_gyroscopic_torque() -> None:
    # Spinning about a non-principal axis at a constant rate: w x (I w) != 0, which the
    # sensor supplies; it reads the negative.
    J = np.diag([0.1, 0.2, 0.3])
    w = np.array([1.0, 1.0, 0.0])
    W = inertial_wrench(1.0, np.zeros(3), J, w, np.zeros(3), np.zeros(3))
    np.testing.assert_allclose(W[3:], -np.cross(w, J @ w), atol=1e-12)
    assert abs(W[5]) > 0.09  # (1, 1, 0) x (0.1, 0.2, 0) = (0, 0, 0.1)


def test_the_wrench_is_what_the_virtual_cell_adds_beyond_gravity() -> None:
    # The sim's payload model, written separately, at random motions: its load minus its
    # load at rest (gravity alone) is the inertial wrench.
    rng = np.random.default_rng(7)
    n = 50
    R = random_rotation(rng, n)
    g_S = np.einsum("nji,j->ni", R, [0.0, 0.0, -G0])
    w, alpha, a = (rng.normal(0, s, (n, 3)) for s in (0.8, 2.0, 1.5))
    J = inertia_matrix([0.3, 0.28, 0.22, 0.01, -0.02, 0.015])
    c = np.array([0.032, 0.013, 0.043])
    moving = SensorMotion(R, np.zeros((n, 3)), g_S, a, w, alpha)
    at_rest = SensorMotion(R, np.zeros((n, 3)), g_S, *(np.zeros((n, 3)),) * 3)
    expected = payload_wrench(17.95, c, J, moving) - payload_wrench(17.95, c, J, at_rest)
    np.testing.assert_allclose(inertial_wrench(17.95, c, J, w, alpha, a), expected, atol=1e-12)


# --- kinematics against closed-form motion ---------------------------------------------------


def _run(est: MotionEstimator, t: FloatArray, R: FloatArray, p: FloatArray) -> FloatArray:
    """(w, alpha, a) after every pose, shape (N, 9)."""
    out = []
    for k in range(t.size):
        est.update(float(t[k]), R[k], p[k])
        out.append(np.concatenate([est.w, est.alpha, est.a]))
    return np.array(out)


def test_constant_rate_and_spin_up_about_a_known_axis_come_out_exact() -> None:
    # R(t) = R0 exp(S(u) theta(t)), theta = w0 t + alpha0 t^2 / 2: in sensor axes the rate
    # is u theta' and the angular acceleration u alpha0 (the axis is fixed in the body).
    # The origin accelerates steadily, p = a_P t^2 / 2: in sensor axes a_S = R^T a_P.
    u = np.array([1.0, 2.0, -2.0]) / 3.0
    R0 = exp_so3([0.3, -0.2, 1.0])
    w0, alpha0 = 0.4, 0.25
    a_P = np.array([0.3, -0.1, 0.2])
    t = np.arange(0.0, 2.0, 0.001)
    theta = w0 * t + 0.5 * alpha0 * t**2
    R = R0 @ exp_so3(theta[:, None] * u)
    p = 0.5 * t[:, None] ** 2 * a_P
    est = MotionEstimator()
    out = _run(est, t, R, p)
    assert est.valid
    k = int(np.argmin(np.abs(t - est.t_s)))  # the pose of the last fit
    assert t[-1] - est.t_s <= MotionSpans().fit_interval_s
    np.testing.assert_allclose(out[-1, :3], u * (w0 + alpha0 * t[k]), atol=1e-9)
    np.testing.assert_allclose(out[-1, 3:6], u * alpha0, atol=1e-7)
    np.testing.assert_allclose(out[-1, 6:], R[k].T @ a_P, atol=1e-7)


@pytest.mark.parametrize(
    "spans",
    [
        MotionSpans(),
        MotionSpans(rotation_span_s=0.6, rotation_degree=3, position_span_s=1.0, position_degree=3),
    ],
    ids=["default quadratics", "cubics"],
)
def test_the_stated_lag_is_the_measured_one(spans: MotionSpans) -> None:
    # A swing about a fixed axis, theta = A sin(2 pi f t), and a sway along x at 0.2 Hz:
    # each acceleration estimate matches the truth delayed by its stated delay (the fit's
    # frequency response; half the span for a quadratic), plus on average half the hold.
    lag = MotionLag.of(spans)
    if spans.rotation_degree == 2:
        assert lag.angular_acceleration_s == pytest.approx(spans.rotation_span_s / 2)
    else:
        assert lag.angular_acceleration_s == pytest.approx(0.0, abs=1e-9)
    if spans.position_degree == 2:
        assert lag.linear_acceleration_s == pytest.approx(spans.position_span_s / 2, abs=0.002)
    else:
        assert lag.linear_acceleration_s == pytest.approx(0.0, abs=1e-9)
    f, A = 0.2, 0.5
    t = np.arange(0.0, 8.0, 0.001)
    theta = A * np.sin(2 * np.pi * f * t)
    u = np.array([0.0, 0.0, 1.0])
    R = exp_so3(theta[:, None] * u)
    p = 0.1 * np.stack([np.sin(2 * np.pi * f * t), np.zeros_like(t), np.zeros_like(t)], axis=1)
    out = _run(MotionEstimator(spans), t, R, p)[2000:]
    t = t[2000:]

    def measured_delay(estimate: FloatArray, amplitude: float) -> float:
        omega = 2 * np.pi * f
        delays = np.arange(0.0, 0.3, 0.001)
        errors = [
            np.sqrt(np.mean((estimate + amplitude * omega**2 * np.sin(omega * (t - d))) ** 2))
            for d in delays
        ]
        return float(delays[int(np.argmin(errors))])

    hold = spans.fit_interval_s / 2
    n = spans.poses(spans.rotation_span_s)
    _, delay = acceleration_response(n, spans.step_s, spans.rotation_degree, f)
    assert measured_delay(out[:, 5], A) == pytest.approx(delay + hold, abs=0.004)
    # The position's acceleration, in the world x axis (the sensor turns about z).
    a_P = np.einsum("nij,nj->ni", R[2000:], out[:, 6:])
    n = spans.poses(spans.position_span_s)
    _, delay = acceleration_response(n, spans.step_s, spans.position_degree, f)
    assert delay > 0.02  # half the span for a quadratic; a cubic's second-order delay
    assert measured_delay(a_P[:, 0], 0.1) == pytest.approx(delay + hold, abs=0.004)


def test_a_pose_gap_restarts_the_fits() -> None:
    est = MotionEstimator()
    t = np.arange(0.0, 2.0, 0.001)
    R = exp_so3(0.3 * t[:, None] * np.array([0.0, 1.0, 0.0]))
    _run(est, t, R, np.zeros((t.size, 3)))
    before = est.valid
    est.update(2.2, R[-1], np.zeros(3))  # 0.2 s later: a gap
    after = est.valid
    assert before
    assert not after
    assert not np.any(est.w)


def test_spans_too_short_for_their_fits_are_refused() -> None:
    with pytest.raises(ValueError, match="rotation_span_s"):
        MotionSpans(rotation_span_s=0.01)
    with pytest.raises(ConfigError, match="inertial"):
        parse_config("[inertial]\nposition_span_ms = 5.0\n")
    assert parse_config("[inertial]\nenabled = false\n").inertial.enabled is False


# --- the inertia from motion data ----------------------------------------------------------------


def test_the_inertia_is_identified_from_a_rotation_and_checked() -> None:
    rng = np.random.default_rng(3)
    n = 3000
    J = inertia_matrix([0.30, 0.28, 0.22, 0.01, -0.02, 0.015])
    c = np.array([0.032, 0.013, 0.043])
    w, alpha, a = rng.normal(0, 0.5, (n, 3)), rng.normal(0, 1.0, (n, 3)), rng.normal(0, 0.2, (n, 3))
    residual = inertial_wrench(17.95, c, J, w, alpha, a)
    residual[:, :3] += rng.normal(0, 0.3, (n, 3))
    residual[:, 3:] += rng.normal(0, 0.03, (n, 3))
    fit = fit_inertia(residual, 17.95, c, w, alpha, a)
    np.testing.assert_allclose(fit.inertia_kgm2, J, atol=5 * float(fit.std_errors.max()))
    assert fit.std_errors.max() < 2e-3
    assert fit.implausible is None
    assert fit.torque_rms_after < 0.2 * fit.torque_rms_before


def _swing(rng: np.random.Generator, t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Rate and angular acceleration of a sine swing about each axis (0.2-0.6 Hz)."""
    f, phase, A = rng.uniform(0.2, 0.6, 3), rng.uniform(0, 2 * np.pi, 3), rng.uniform(0.2, 0.5, 3)
    arg = 2 * np.pi * f * t[:, None] + phase
    return A * 2 * np.pi * f * np.cos(arg), -A * (2 * np.pi * f) ** 2 * np.sin(arg)


def _ar1(rng: np.random.Generator, n: int, phi: float, std: float) -> FloatArray:
    """AR(1) noise of stationary standard deviation ``std`` on 3 channels."""
    drive = rng.normal(0.0, std * np.sqrt(1.0 - phi**2), (n, 3))
    start = rng.normal(0.0, std, (1, 3))
    # x_k = phi x_(k-1) + d_k, started in its stationary distribution
    out, _ = lfilter([1.0], [1.0, -phi], drive, axis=0, zi=phi * start)
    return np.asarray(out)


@pytest.mark.parametrize("phi", [0.0, 0.9])
def test_the_inertia_standard_errors_hold_for_correlated_noise(phi: float) -> None:
    # Monte Carlo: the torque noise an AR(1) (phi = 0.9: tau_int = 19 samples, what a
    # filter's output looks like); the fraction of parameters within two of their stated
    # standard errors of the truth is about 95 % (97 % on these 100 seeds at phi = 0.9).
    # With the white formula (tau = 1) it was 39 % at phi = 0.9: the errors were 4.4 =
    # sqrt(19) times too small (the rms of error / stated error, measured).
    J = inertia_matrix([0.30, 0.28, 0.22, 0.01, -0.02, 0.015])
    true = np.array([0.30, 0.28, 0.22, 0.01, -0.02, 0.015])
    c = np.array([0.032, 0.013, 0.043])
    t = np.arange(0.0, 5.0, 0.001)
    z = []
    for k in range(100):
        rng = np.random.default_rng(100 + k)
        w, alpha = _swing(rng, t)
        a = np.zeros_like(w)
        residual = inertial_wrench(17.95, c, J, w, alpha, a)
        residual[:, 3:] += _ar1(rng, t.size, phi, 0.03)
        fit = fit_inertia(residual, 17.95, c, w, alpha, a)
        est = fit.inertia_kgm2[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]
        z.append((est - true) / fit.std_errors)
    covered = float(np.mean(np.abs(np.array(z)) < 2.0))
    assert 0.91 < covered < 0.98, covered


def test_the_static_fits_errors_are_fitted_beside_the_inertia() -> None:
    # A swing at one frequency per axis: its angular acceleration follows its orientation,
    # so a centre of gravity 0.2 mm off (under the gravity load, which turns with it)
    # passes for inertia unless fitted beside it.
    rng = np.random.default_rng(11)
    t = np.arange(0.0, 10.0, 0.001)
    J = inertia_matrix([0.30, 0.28, 0.22, 0.01, -0.02, 0.015])
    c = np.array([0.032, 0.013, 0.043])
    w, alpha = _swing(rng, t)
    # the orientation of the swing: R = exp(theta), theta the integral of w (small turns)
    theta = np.cumsum(w, axis=0) * 1e-3
    R = exp_so3(theta)
    F_G = 176.0 * np.einsum("nji,j->ni", R, [0.0, 0.0, -1.0])
    a = np.zeros_like(w)
    dc = np.array([2e-4, -2e-4, 1e-4])
    residual = inertial_wrench(17.95, c, J, w, alpha, a)
    residual[:, 3:] += np.cross(dc, F_G) + np.array([0.004, -0.002, 0.001])
    residual[:, 3:] += rng.normal(0.0, 0.03, (t.size, 3))
    plain = fit_inertia(residual, 17.95, c, w, alpha, a)
    joint = fit_inertia(residual, 17.95, c, w, alpha, a, gravity_force_N=F_G)
    # the plain fit is off by over 3 % of the largest moment (its residual, the gravity
    # error, is slow: its standard errors grow with it, to 0.0097 kg*m^2)
    assert np.max(np.abs(plain.inertia_kgm2 - J)) > 0.01
    assert float(np.max(joint.std_errors)) < 2e-3
    np.testing.assert_allclose(joint.inertia_kgm2, J, atol=3 * float(np.max(joint.std_errors)))


def test_tensors_no_rigid_body_has_are_named() -> None:
    assert plausibility(np.diag([0.3, 0.28, 0.22])) is None
    assert "positive definite" in str(plausibility(np.diag([0.3, -0.01, 0.22])))
    assert "triangle" in str(plausibility(np.diag([0.6, 0.2, 0.3])))
    # a thin rod is the limit: I_1 = I_2 + I_3 with I_3 -> 0
    assert plausibility(np.diag([0.2, 0.2, 1e-6])) is None


def test_a_motion_that_does_not_excite_the_inertia_is_refused() -> None:
    n = 100
    w = np.tile([0.0, 0.0, 0.5], (n, 1))  # one steady spin: Ixx, Iyy never show
    with pytest.raises(ValueError, match="excite"):
        fit_inertia(np.zeros((n, 6)), 1.0, np.zeros(3), w, np.zeros((n, 3)), np.zeros((n, 3)))


# --- the pipeline on the paper cell's free rotation ---------------------------------------------

#: 8 s of the scenario's free rotation (after its 2 s ramp in at 96 s).
START_S, END_S = 99.0, 107.0
#: The first F/T record's sequence (driver_samples numbers them from 5000, 1 ms apart).
FIRST_SEQUENCE = 5000
#: What is judged: 50 ms windows from 1.5 s in (the clocks, the filter and the motion
#: estimate's 0.45 s position fit have settled).
WINDOW_S, SETTLED_S = 0.05, 1.5


def _with_inertia(calibration: Calibration, mass_kg: float, J: FloatArray) -> Calibration:
    return replace(
        calibration, effects={"inertial": {"mass_kg": mass_kg, "inertia_kgm2": J.tolist()}}
    )


def compensated_free_rotation(
    calibration: Calibration,
    config: Config,
    tracker_gap_s: tuple[float, float] | None = None,
    tracker_rate_hz: float = 1000.0,
) -> list[WrenchSample]:
    """The pipeline's compensated output over the free rotation; ``tracker_gap_s``: world
    times between which the tracker sends nothing (the robot stands in). ``driver_samples``
    stamps tracker records 4 ms apart on the device clock: at another rate than 250 Hz the
    tracker's clock model does not settle (samples flagged time_uncertain)."""
    world = paper_world(seed=3)
    data = world.sample_dataset(end_s=END_S, start_s=START_S, tracker_rate_hz=tracker_rate_hz)
    samples: list[tuple[int, Stamped[Any]]] = driver_samples(data, np.random.default_rng(5))
    if tracker_gap_s is not None:
        first, last = (BOOT_NS + round(t * 1e9) for t in tracker_gap_s)
        samples = [(r, s) for r, s in samples if r != 0 or not first <= s.host_ns < last]
    _, sink = run_pipeline(samples, calibration, config, topics=(TOPIC_WRENCH_COMPENSATED,))
    return sink.wrench_samples(TOPIC_WRENCH_COMPENSATED)


def window_errors(published: list[WrenchSample]) -> tuple[FloatArray, FloatArray]:
    """Largest |F| and |T| error of the 50 ms window means against the truth's external
    wrench (zero in the free rotation) after ``SETTLED_S``."""
    world = paper_world(seed=3)
    t = START_S + (np.array([s.sensor_seq for s in published]) - FIRST_SEQUENCE) / 1000.0
    error = np.array([[*s.force, *s.torque] for s in published]) - world.load_truth(t).external
    keep = t >= START_S + SETTLED_S
    t, error = t[keep], error[keep]
    index = np.floor((t - t[0]) / WINDOW_S).astype(int)
    counts = np.bincount(index)
    means = np.stack([np.bincount(index, error[:, k]) for k in range(6)], axis=1) / counts[:, None]
    return np.linalg.norm(means[:, :3], axis=1), np.linalg.norm(means[:, 3:], axis=1)


def test_the_free_rotation_comes_out_within_the_goal_with_the_inertia_removed() -> None:
    world = paper_world(seed=3)
    truth = truth_calibration(world)
    mass = truth.payload.weight_N / G0
    J = np.asarray(world.scenario.payload.inertia_kgm2)
    config = Config()

    F_off, T_off = window_errors(compensated_free_rotation(truth, config))
    published = compensated_free_rotation(_with_inertia(truth, mass, J), config)
    F_on, T_on = window_errors(published)
    # Gravity alone leaves the payload's inertial load in (up to 0.31 N and 0.048 N*m in
    # this stretch); with its removal every 50 ms window is within the goal.
    assert F_off.max() > 0.25
    assert T_off.max() > 0.03
    assert F_on.max() < 0.15, F_on.max()
    assert T_on.max() < 0.02, T_on.max()
    # The motion estimate is flagged while its fits fill, then never again.
    settling = [Flag.MOTION_SETTLING in s.flags for s in published]
    assert settling[0]
    assert not any(settling[600:])

    # [inertial] enabled = false: the calibration's inertia is not used.
    off = replace(config, inertial=replace(config.inertial, enabled=False))
    F_cfg, _ = window_errors(compensated_free_rotation(_with_inertia(truth, mass, J), off))
    np.testing.assert_allclose(F_cfg, F_off)


def test_identify_finds_the_inertia_in_the_moves_and_the_pipeline_uses_it() -> None:
    # The paper's identification program (0-94 s: dwells and 2 s moves between them): the
    # static fit gives the payload, the moves its inertia; the calibration built from both
    # (as srv/identify and the demo build it) compensates the free rotation within the goal.
    world = paper_world(seed=3)
    data = world.sample_dataset(end_s=94.0)
    result = identify_dataset(data)
    fit = result.inertia
    assert fit is not None, result.inertia_unavailable
    J_true = np.asarray(world.scenario.payload.inertia_kgm2)
    np.testing.assert_allclose(fit.inertia_kgm2, J_true, atol=0.03 * float(np.max(J_true)))
    assert fit.implausible is None
    assert fit.torque_rms_after < 0.1 * fit.torque_rms_before
    effects = result.calibration_effects()
    assert set(effects) == {"inertial"}

    truth = truth_calibration(world)
    identified = replace(truth, payload=result.joint.payload, effects=effects)
    F, T = window_errors(compensated_free_rotation(identified, Config()))
    assert F.max() < 0.15, F.max()
    assert T.max() < 0.02, T.max()


def test_a_session_without_moves_leaves_the_inertia_out_saying_why() -> None:
    world = paper_world(seed=3)
    data = world.sample_dataset(end_s=94.0)
    # the first 2 s: the program's first dwell
    still = replace(data, ft=ForceTorqueTable(data.ft.t[:2000], data.ft.wrench[:2000]))
    with pytest.raises(EstimationError, match="moves"):
        identify_inertia(still, world.truth.payload)


def test_a_fit_too_uncertain_to_use_is_left_out_saying_why() -> None:
    # Gentle swings (2 mrad/s about each axis in turn) under the sensor's torque noise:
    # the fit's errors are as large as its values. Used, it would add its error to every
    # moving sample; it is left out, saying why. The same swings at 1 rad/s are used.
    rng = np.random.default_rng(7)
    J_true = np.diag([0.30, 0.28, 0.22])
    t = np.arange(0.0, 6.0, 1e-3)
    fits = {}
    for amplitude in (0.002, 1.0):
        axis = np.eye(3)[np.minimum((t // 2.0).astype(int), 2)]
        phase = 2.0 * np.pi * 0.5 * t
        w = amplitude * np.sin(phase)[:, None] * axis
        alpha = amplitude * np.pi * np.cos(phase)[:, None] * axis
        torque = inertial_wrench(1e-9, np.zeros(3), J_true, w, alpha, np.zeros((t.size, 3)))[:, 3:]
        residual = np.zeros((t.size, 6))
        residual[:, 3:] = torque + rng.normal(0.0, 0.03, (t.size, 3))
        fits[amplitude] = fit_inertia(residual, 1e-9, np.zeros(3), w, alpha, np.zeros((t.size, 3)))
    assert fits[1.0].implausible is None, fits[1.0].to_dict()
    np.testing.assert_allclose(fits[1.0].inertia_kgm2, J_true, atol=0.01)
    weak = fits[0.002].implausible
    assert weak is not None, fits[0.002].to_dict()
    assert "too uncertain" in weak
    # the rule on its own
    assert too_uncertain(J_true, np.full(6, 0.004)) is None
    assert "too uncertain" in str(too_uncertain(J_true, np.full(6, 0.06)))
    assert "too uncertain" in str(too_uncertain(np.diag([0.01, -0.02, 0.005]), np.full(6, 1e-4)))


def test_a_switch_of_pose_source_restarts_the_motion_estimate() -> None:
    # The tracker drops out for 1 s of the free rotation: the robot stands in, then the
    # tracker comes back. Each source's poses are the same sensor pose only up to the
    # frames' calibration (here A_LT_B 0.5 mm off, which gravity compensation does not
    # see), so a motion fit across the switch sees a jump: up to 0.33 N off in the 0.45 s
    # after the switch, unflagged (0.12 N with the tracker throughout). Its samples must be
    # flagged motion_settling until the fit has refilled from the new source alone.
    world = paper_world(seed=3)
    truth = truth_calibration(world)
    J = np.asarray(world.scenario.payload.inertia_kgm2)
    assert truth.A_LT_B is not None
    A_LT_B = truth.A_LT_B.copy()
    A_LT_B[0, 3] += 0.5e-3
    calibration = _with_inertia(replace(truth, A_LT_B=A_LT_B), truth.payload.weight_N / G0, J)
    published = compensated_free_rotation(
        calibration, Config(), (102.0, 103.0), tracker_rate_hz=250.0
    )
    sources = [s.pose_source for s in published]
    switches = [i for i in range(1, len(sources)) if sources[i] != sources[i - 1]]
    # (driver_samples breaks the beam once at the start: a first fallback there)
    assert [sources[i] for i in switches][-2:] == [PoseSource.ROBOT, PoseSource.TRACKER]
    t = START_S + (np.array([s.sensor_seq for s in published]) - FIRST_SEQUENCE) / 1000.0
    error = np.array([s.force for s in published]) - world.load_truth(t).external[:, :3]
    suspect = {Flag.MOTION_SETTLING, Flag.FILTER_SETTLING, Flag.POSE_STALE, Flag.TIME_UNCERTAIN}
    clean = np.array([not (set(s.flags) & suspect) for s in published]) & (t >= START_S + SETTLED_S)
    after = np.zeros(len(published), dtype=bool)
    for i in switches:
        after[i : i + 450] = True  # the 0.45 s the position fit spans
    assert all(Flag.MOTION_SETTLING in published[i].flags for i in switches)
    worst = float(np.linalg.norm(error[clean & after], axis=1).max(initial=0.0))
    elsewhere = float(np.linalg.norm(error[clean & ~after], axis=1).max())
    assert worst < 0.2, (worst, elsewhere)
