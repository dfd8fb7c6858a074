"""The six-channel wrench Kalman filter against filterpy, its own pure functions, and the
characteristics it claims."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from ftbridge.estimator.kalman import (
    MEASUREMENT_ROW,
    N_CHANNELS,
    ContinuousKalmanParams,
    FilterParams,
    KalmanParams,
    WrenchKalmanFilter,
    _closed_loop,
    _output_transfer_function,
    closed_loop_step_response,
    filter_characteristics,
    frequency_response,
    predict,
    settling_time_within,
    steady_state_gain,
    step_response_metrics,
    update,
)

pytestmark = pytest.mark.offline

FloatArray = NDArray[np.float64]

PAPER = KalmanParams()
#: A much faster filter (larger process noise), so statistics converge in few samples.
FAST = KalmanParams(rate_hz=500.0, process_variance=(4e-4, 25.0), measurement_variance=0.04)
PER_CHANNEL = KalmanParams(
    process_variance=(1e-6, 4e-4), measurement_variance=(0.01, 0.04, 0.09, 1e-4, 4e-4, 2.5e-3)
)
#: The other reading of the paper's text: 1e-4 on the force channels, 5e-4 on the torque.
FORCE_TORQUE = KalmanParams(process_variance=((1e-4, 1e-4),) * 3 + ((5e-4, 5e-4),) * 3)
#: The paper's values as densities, run at 1000 Hz and at 7000 Hz.
CONTINUOUS = ContinuousKalmanParams()
CONTINUOUS_7K = ContinuousKalmanParams(rate_hz=7000.0)


def known(array: FloatArray | None) -> FloatArray:
    """The filter's state or covariance, which exist once it has seen a measurement."""
    assert array is not None
    return array


def steps_and_ramps(rng: np.random.Generator, n: int, params: FilterParams) -> FloatArray:
    """A wrench with random levels, two steps and one ramp per channel, plus white noise
    of the filter's measurement noise."""
    t = np.arange(n) * params.sample_period_s
    duration = n * params.sample_period_s
    signal = np.empty((n, N_CHANNELS))
    for j in range(N_CHANNELS):
        level = rng.uniform(-20.0, 20.0)
        step_times = np.sort(rng.uniform(0.1, 0.9, size=2)) * duration
        ramp_start, ramp_end = np.sort(rng.uniform(0.1, 0.9, size=2)) * duration
        slope = rng.uniform(-50.0, 50.0)
        signal[:, j] = level
        for step_time in step_times:
            signal[t >= step_time, j] += rng.uniform(-10.0, 10.0)
        signal[:, j] += slope * np.clip(t - ramp_start, 0.0, ramp_end - ramp_start)
    sm = np.sqrt(params.measurement_variances())
    noisy: FloatArray = signal + rng.normal(size=(n, N_CHANNELS)) * sm
    return noisy


def filterpy_reference(
    params: FilterParams, Z: FloatArray
) -> tuple[FloatArray, list[KalmanFilter]]:
    """Six filterpy filters, one per channel, started as WrenchKalmanFilter starts."""
    filters = []
    P0 = params.initial_covariance()
    for j in range(N_CHANNELS):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([[Z[0, j]], [0.0]])
        kf.P = P0[j].copy()
        kf.F = params.transition_matrix()
        kf.Q = params.process_covariance()[j]
        kf.H = MEASUREMENT_ROW[None, :].copy()
        kf.R = np.array([[params.measurement_variances()[j]]])
        filters.append(kf)
    out = np.empty_like(Z)
    out[0] = Z[0]
    for k in range(1, Z.shape[0]):
        for j, kf in enumerate(filters):
            kf.predict()
            kf.update(Z[k, j])
            out[k, j] = kf.x[0, 0]
    return out, filters


@pytest.mark.parametrize(
    ("params", "seed"),
    [(PAPER, 0), (PAPER, 1), (FAST, 2), (PER_CHANNEL, 3), (FORCE_TORQUE, 9), (CONTINUOUS_7K, 10)],
)
def test_full_filter_equals_filterpy_channel_by_channel(params: FilterParams, seed: int) -> None:
    Z = steps_and_ramps(np.random.default_rng(seed), 3000, params)
    expected, reference = filterpy_reference(params, Z)
    kf = WrenchKalmanFilter(params)
    got = np.array([kf.step(z) for z in Z])
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-9)
    state, covariance = known(kf.state), known(kf.covariance)
    for j, ref in enumerate(reference):
        np.testing.assert_allclose(state[j], ref.x[:, 0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(covariance[j], ref.P, rtol=1e-9, atol=1e-15)


def test_pure_functions_and_class_agree() -> None:
    params = PER_CHANNEL
    Z = steps_and_ramps(np.random.default_rng(4), 500, params)
    F, Q, R = (
        params.transition_matrix(),
        params.process_covariance(),
        params.measurement_variances(),
    )
    x = np.stack([Z[0], np.zeros(N_CHANNELS)], axis=1)
    P = params.initial_covariance()
    kf = WrenchKalmanFilter(params)
    np.testing.assert_array_equal(kf.step(Z[0]), x[:, 0])
    for z in Z[1:]:
        x, P = predict(x, P, F, Q)
        x, P = update(x, P, z, MEASUREMENT_ROW, R)
        np.testing.assert_allclose(kf.step(z), x[:, 0], rtol=0.0, atol=1e-10)
    np.testing.assert_allclose(known(kf.state), x, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(known(kf.covariance), P, rtol=1e-10, atol=0.0)


def test_pure_functions_accept_per_channel_process_noise() -> None:
    rng = np.random.default_rng(5)
    x, z = rng.normal(size=(3, 2)), rng.normal(size=3)
    P = np.stack([np.eye(2) * (k + 1.0) for k in range(3)])
    F = np.array([[1.0, 0.01], [0.0, 1.0]])
    Q = np.stack([np.eye(2) * 0.1 * (k + 1.0) for k in range(3)])
    x_prior, P_prior = predict(x, P, F, Q)
    x_post, P_post = update(x_prior, P_prior, z, [1.0, 0.0], 0.5)
    for k in range(3):
        np.testing.assert_allclose(P_prior[k], F @ P[k] @ F.T + Q[k])
        K = P_prior[k][:, 0] / (P_prior[k][0, 0] + 0.5)
        np.testing.assert_allclose(x_post[k], x_prior[k] + K * (z[k] - x_prior[k][0]))
        np.testing.assert_allclose(P_post[k], P_prior[k] - np.outer(K, P_prior[k][0]))


@pytest.mark.parametrize("steady_state", [False, True])
def test_filter_batch_equals_steps(steady_state: bool) -> None:
    Z = steps_and_ramps(np.random.default_rng(6), 800, FAST)
    stepped = WrenchKalmanFilter(FAST, steady_state=steady_state)
    expected = np.array([stepped.step(z) for z in Z])
    batched = WrenchKalmanFilter(FAST, steady_state=steady_state)
    got = np.concatenate([batched.filter_batch(Z[:300]), batched.filter_batch(Z[300:])])
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(known(batched.state), known(stepped.state))


def test_steady_state_mode_converges_to_full_mode() -> None:
    params = PAPER
    Z = steps_and_ramps(np.random.default_rng(7), 12000, params)
    full = WrenchKalmanFilter(params).filter_batch(Z)
    steady = WrenchKalmanFilter(params, steady_state=True).filter_batch(Z)
    difference = np.abs(full - steady).max(axis=1)
    # The modes really differ while the full filter's gain is still converging ...
    assert difference[:500].max() > 1e-2
    # ... and agree once it has converged and the different early states have decayed.
    assert difference[-1000:].max() < 1e-6


def test_full_filter_gain_converges_to_the_riccati_gain() -> None:
    params = PER_CHANNEL
    kf = WrenchKalmanFilter(params)
    kf.filter_batch(np.zeros((20000, N_CHANNELS)))
    P_post = known(kf.covariance)
    # K = P+ H^T / R  (equal to P- H^T / (H P- H^T + R))
    gain = P_post[:, :, 0] / params.measurement_variances()[:, None]
    np.testing.assert_allclose(gain, steady_state_gain(params), rtol=1e-8)
    steady = WrenchKalmanFilter(params, steady_state=True)
    steady.step(np.zeros(N_CHANNELS))
    np.testing.assert_allclose(known(steady.covariance), P_post, rtol=1e-8)


@pytest.mark.parametrize("steady_state", [False, True])
def test_first_measurement_initialises_and_reset_forgets(steady_state: bool) -> None:
    kf = WrenchKalmanFilter(FAST, steady_state=steady_state)
    assert kf.state is None
    assert kf.covariance is None
    z0 = np.arange(1.0, 7.0)
    np.testing.assert_array_equal(kf.step(z0), z0)
    np.testing.assert_array_equal(known(kf.state), np.stack([z0, np.zeros(6)], axis=1))
    assert not np.array_equal(kf.step(z0 + 1.0), z0 + 1.0)
    kf.reset()
    assert not kf.initialised
    np.testing.assert_array_equal(kf.step(-z0), -z0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"rate_hz": -1000.0}, "rate_hz"),
        ({"rate_hz": math.inf}, "rate_hz"),
        ({"rate_hz": "fast"}, "rate_hz"),
        ({"process_variance": (1e-4,)}, "process_variance"),
        ({"process_variance": (1e-4, -5e-4)}, r"process_variance\[1\]"),
        ({"process_variance": (1e-4, 0.0)}, r"process_variance\[1\]"),
        ({"process_variance": (-1e-4, 5e-4)}, r"process_variance\[0\]"),
        ({"process_variance": (math.nan, 5e-4)}, r"process_variance\[0\]"),
        ({"process_variance": ((1e-4, 5e-4),) * 5}, "process_variance"),
        ({"process_variance": ((1e-4, 5e-4),) * 5 + ((1e-4, -1.0),)}, r"variance\[5\]\[1\]"),
        ({"measurement_variance": 0.0}, "measurement_variance"),
        ({"measurement_variance": (0.1,) * 5}, "measurement_variance"),
        ({"measurement_variance": (0.1, 0.1, 0.1, math.inf, 0.1, 0.1)}, r"variance\[3\]"),
    ],
)
def test_bad_parameters_raise_value_error_naming_the_field(
    kwargs: dict[str, object], field: str
) -> None:
    with pytest.raises(ValueError, match=field):
        KalmanParams(**kwargs)  # type: ignore[arg-type]
    renamed = {
        k.replace("process_variance", "process_density").replace(
            "measurement_variance", "measurement_density"
        ): v
        for k, v in kwargs.items()
    }
    with pytest.raises(ValueError, match=field.replace("variance", "density")):
        ContinuousKalmanParams(**renamed)  # type: ignore[arg-type]


def test_the_value_noise_may_be_zero() -> None:
    # q_value = 0: the white-noise-acceleration model q [[dt^3/3, dt^2/2], [dt^2/2, dt]].
    Q = ContinuousKalmanParams(process_density=(0.0, 3.0)).process_covariance(0.01)
    np.testing.assert_allclose(Q[0], 3.0 * np.array([[1e-6 / 3, 1e-4 / 2], [1e-4 / 2, 1e-2]]))
    assert filter_characteristics(KalmanParams(process_variance=(0.0, 5e-4))).rise_time_s > 0


@pytest.mark.parametrize("steady_state", [False, True])
def test_wrong_measurements_raise_and_leave_the_state_unchanged(steady_state: bool) -> None:
    kf = WrenchKalmanFilter(FAST, steady_state=steady_state)
    kf.step(np.ones(6))
    before = kf.state
    for bad in (np.ones(5), np.ones((6, 1)), np.ones((1, 6))):
        with pytest.raises(ValueError, match="shape"):
            kf.step(bad)
    for bad_batch in (np.ones((10, 5)), np.ones(6), np.ones((2, 6, 1))):
        with pytest.raises(ValueError, match="shape"):
            kf.filter_batch(bad_batch)
    with pytest.raises(ValueError, match="finite"):
        kf.step([1.0, 2.0, math.nan, 4.0, 5.0, 6.0])
    with pytest.raises(ValueError, match="finite"):
        kf.filter_batch(np.where(np.eye(6) > 0, math.inf, 1.0))
    np.testing.assert_array_equal(known(kf.state), known(before))


def test_pure_functions_reject_wrong_shapes() -> None:
    x, P, F, Q = np.zeros((6, 2)), np.stack([np.eye(2)] * 6), np.eye(2), np.eye(2)
    with pytest.raises(ValueError, match="x must"):
        predict(np.zeros((6, 3)), P, F, Q)
    with pytest.raises(ValueError, match="P must"):
        predict(x, P[:5], F, Q)
    with pytest.raises(ValueError, match="F must"):
        predict(x, P, np.eye(3), Q)
    with pytest.raises(ValueError, match="Q must"):
        predict(x, P, F, np.stack([np.eye(2)] * 5))
    with pytest.raises(ValueError, match="z must"):
        update(x, P, np.zeros(5), MEASUREMENT_ROW, 1.0)
    with pytest.raises(ValueError, match="H must"):
        update(x, P, np.zeros(6), np.ones((1, 2)), 1.0)


def first_order_lag(n: int, a: float) -> FloatArray:
    """Unit step response ``y_k = 1 - a^(k+1)`` of ``y_k = a y_{k-1} + (1 - a) u_k``."""
    k = np.arange(n, dtype=np.float64)
    response: FloatArray = 1.0 - np.power(a, k + 1.0)
    return response


def test_step_response_metrics_of_a_first_order_lag() -> None:
    dt, tau = 1e-3, 0.05
    a = math.exp(-dt / tau)
    metrics = step_response_metrics(first_order_lag(5000, a), dt)
    # continuous-time 10-90 % rise time of a first-order lag: tau ln 9
    assert metrics.rise_time_s == pytest.approx(tau * math.log(9.0), abs=dt)
    # settled from the first k with a^(k+1) <= 2 %
    assert metrics.settling_time_s == pytest.approx(
        (math.ceil(math.log(0.02) / math.log(a)) - 1) * dt
    )
    assert metrics.overshoot == 0.0


def test_step_response_metrics_of_a_literal_response() -> None:
    metrics = step_response_metrics([0.5, 1.2, 1.0, 1.01, 0.99, 1.0], 0.1)
    # 10 % between y_-1 = 0 and y_0 = 0.5; 90 % between y_0 = 0.5 and y_1 = 1.2
    assert metrics.rise_time_s == pytest.approx(0.1 * (0.4 / 0.7) - (-0.1 + 0.1 * (0.1 / 0.5)))
    assert metrics.settling_time_s == pytest.approx(0.2)
    assert metrics.overshoot == pytest.approx(0.2)
    with pytest.raises(ValueError, match="90%"):
        step_response_metrics([0.2, 0.5, 0.8], 0.1)
    with pytest.raises(ValueError, match="settled"):
        step_response_metrics([0.5, 1.0, 1.5], 0.1)


@pytest.mark.parametrize(
    ("params", "samples", "tolerance"), [(FAST, 200_000, 0.01), (PAPER, 400_000, 0.05)]
)
def test_noise_reduction_matches_a_long_white_noise_run(
    params: KalmanParams, samples: int, tolerance: float
) -> None:
    characteristics = filter_characteristics(params)
    sm = math.sqrt(characteristics.measurement_variance)
    noise = np.random.default_rng(8).normal(scale=sm, size=(samples, N_CHANNELS))
    out = WrenchKalmanFilter(params, steady_state=True).filter_batch(noise)
    settled = out[samples // 10 :]
    simulated = float(settled.std(axis=0).mean()) / sm
    assert simulated == pytest.approx(characteristics.noise_reduction, rel=tolerance)


@pytest.mark.parametrize("params", [PAPER, FAST])
def test_step_response_matches_the_filter(params: KalmanParams) -> None:
    characteristics = filter_characteristics(params)
    kf = WrenchKalmanFilter(params, steady_state=True)
    kf.step(np.zeros(N_CHANNELS))
    response = kf.filter_batch(np.ones((20_000, N_CHANNELS)))
    for j in range(N_CHANNELS):
        metrics = step_response_metrics(response[:, j], params.sample_period_s)
        assert metrics.rise_time_s == pytest.approx(characteristics.rise_time_s, rel=1e-9)
        assert metrics.settling_time_s == pytest.approx(characteristics.settling_time_s)
        assert metrics.overshoot == pytest.approx(characteristics.overshoot, rel=1e-9)
    assert characteristics.overshoot > 0.0


def sine_amplitude(y: FloatArray, t: FloatArray, frequency_hz: float) -> float:
    basis = np.stack([np.sin(2 * np.pi * frequency_hz * t), np.cos(2 * np.pi * frequency_hz * t)])
    coefficients, *_ = np.linalg.lstsq(basis.T, y, rcond=None)
    return float(np.hypot(*coefficients))


@pytest.mark.parametrize("params", [PAPER, FAST])
def test_bandwidth_is_where_a_sine_comes_out_at_minus_3_db(params: KalmanParams) -> None:
    f_bw = filter_characteristics(params).bandwidth_hz
    n = math.ceil(30.0 / f_bw * params.rate_hz)
    t = np.arange(n, dtype=np.float64) * params.sample_period_s
    amplitudes = {}
    for factor in (0.5, 1.0, 2.0):
        kf = WrenchKalmanFilter(params, steady_state=True)
        kf.step(np.zeros(N_CHANNELS))
        z = np.sin(2 * np.pi * factor * f_bw * t)
        y = kf.filter_batch(np.repeat(z[:, None], N_CHANNELS, axis=1))[:, 0]
        tail = slice(2 * n // 3, n)
        amplitudes[factor] = sine_amplitude(y[tail], t[tail], factor * f_bw)
    assert amplitudes[1.0] == pytest.approx(1.0 / math.sqrt(2.0), rel=1e-3)
    assert amplitudes[0.5] > 0.75
    assert amplitudes[2.0] < 0.65


@pytest.mark.parametrize("params", [PAPER, FAST])
def test_gain_convergence_time_matches_filterpy(params: KalmanParams) -> None:
    characteristics = filter_characteristics(params)
    r = params.measurement_variances()[0]
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.P = params.initial_covariance()[0]
    kf.F, kf.Q = params.transition_matrix(), params.process_covariance()[0]
    kf.H, kf.R = MEASUREMENT_ROW[None, :].copy(), np.array([[r]])
    limit = steady_state_gain(params)[0]
    n = 4 * round(characteristics.gain_convergence_time_s * params.rate_hz) + 10
    outside = []
    for _ in range(n):
        kf.predict()
        kf.update(0.0)
        outside.append(bool(np.any(np.abs(kf.K[:, 0] - limit) > 0.01 * np.abs(limit))))
    last_outside = len(outside) - outside[::-1].index(True)
    assert characteristics.gain_convergence_time_s == pytest.approx(
        (last_outside + 1) * params.sample_period_s, abs=1.5 * params.sample_period_s
    )


def test_characteristics_trade_noise_for_speed() -> None:
    slow, fast = filter_characteristics(PAPER), filter_characteristics(FAST)
    assert slow.noise_reduction < fast.noise_reduction
    assert slow.rise_time_s > fast.rise_time_s
    assert slow.bandwidth_hz < fast.bandwidth_hz
    np.testing.assert_allclose(
        [slow.value_gain, slow.rate_gain], steady_state_gain(PAPER)[0], rtol=1e-12
    )
    text = str(slow)
    for label in ("noise reduction", "rise time", "settling", "overshoot", "bandwidth"):
        assert label in text


def test_characteristics_need_a_channel_when_noises_differ() -> None:
    with pytest.raises(ValueError, match="channel"):
        filter_characteristics(PER_CHANNEL)
    with pytest.raises(ValueError, match="channel"):
        filter_characteristics(PER_CHANNEL, channel=6)
    quiet, noisy = (filter_characteristics(PER_CHANNEL, channel=j) for j in (3, 2))
    assert (quiet.measurement_variance, noisy.measurement_variance) == (1e-4, 0.09)
    assert quiet.bandwidth_hz > noisy.bandwidth_hz


def test_the_papers_variances_give_the_papers_filter() -> None:
    # Q = diag(1e-4, 5e-4), R = 0.1 at 1000 Hz (Eq. 9 and the experiment's numbers).
    gain = steady_state_gain(PAPER)
    np.testing.assert_allclose(gain, [[0.0332, 0.0695]] * N_CHANNELS, atol=5e-5)
    characteristics = filter_characteristics(PAPER)
    assert characteristics.rise_time_s == pytest.approx(0.056, abs=0.5e-3)
    assert characteristics.bandwidth_hz == pytest.approx(5.7, abs=0.05)
    # filterpy's filter run until its gain stops changing: the independent reference.
    kf = KalmanFilter(dim_x=2, dim_z=1)
    kf.P = PAPER.initial_covariance()[0]
    kf.F, kf.Q = PAPER.transition_matrix(), np.diag([1e-4, 5e-4])
    kf.H, kf.R = MEASUREMENT_ROW[None, :].copy(), np.array([[0.1]])
    for _ in range(20_000):
        kf.predict()
        kf.update(0.0)
    np.testing.assert_allclose(gain[0], kf.K[:, 0], rtol=1e-8)


def test_the_papers_densities_are_its_1000_hz_filter() -> None:
    # Q(1 ms) differs from diag(1e-4, 5e-4) by 2.5e-7 off the diagonal: the gains by
    # 3.6e-7 of themselves (measured), within 1e-5.
    assert ContinuousKalmanParams.equivalent_to(PAPER) == CONTINUOUS
    np.testing.assert_allclose(steady_state_gain(CONTINUOUS), steady_state_gain(PAPER), rtol=1e-5)
    np.testing.assert_allclose(CONTINUOUS.measurement_variances(), 0.1)
    np.testing.assert_allclose(CONTINUOUS_7K.measurement_variances(), 0.7)


def unit_step(params: FilterParams, duration_s: float) -> tuple[FloatArray, FloatArray]:
    """Steady-state filter at rest on 0, then a unit step from t = 0: the sample times
    ``k dT`` (k >= 1) and the Fx output at each."""
    kf = WrenchKalmanFilter(params, steady_state=True)
    kf.step(np.zeros(N_CHANNELS))
    n = round(duration_s * params.rate_hz)
    out = kf.filter_batch(np.ones((n, N_CHANNELS)))
    t: FloatArray = np.arange(1, n + 1, dtype=np.float64) * params.sample_period_s
    return t, out[:, 0]


def test_the_continuous_model_gives_the_same_step_response_at_1000_and_7000_hz() -> None:
    t1, y1 = unit_step(CONTINUOUS, 2.0)
    t7, y7 = unit_step(CONTINUOUS_7K, 2.0)
    # Both are discretisations of one Kalman-Bucy filter; they differ by O(dT) of it:
    # 7.8e-4 of the step at most, measured. The tolerance is 2e-3 of the step.
    assert np.max(np.abs(y1 - np.interp(t1, t7, y7))) < 2e-3
    slow, fast = filter_characteristics(CONTINUOUS), filter_characteristics(CONTINUOUS_7K)
    assert fast.rise_time_s == pytest.approx(slow.rise_time_s, rel=0.01)
    assert fast.bandwidth_hz == pytest.approx(slow.bandwidth_hz, rel=0.01)
    assert fast.overshoot == pytest.approx(slow.overshoot, abs=0.002)
    # The per-sample variances do not: at 7000 Hz they are another, faster filter.
    ts, ys = unit_step(KalmanParams(rate_hz=7000.0), 2.0)
    assert np.max(np.abs(y1 - np.interp(t1, ts, ys))) > 0.3
    assert filter_characteristics(KalmanParams(rate_hz=7000.0)).rise_time_s < 0.2 * slow.rise_time_s


def device_times(n: int, rate_hz: float) -> NDArray[np.int64]:
    """Sample times as a driver makes them from a counter: ``k * 1e9 // rate`` ns."""
    return np.arange(n, dtype=np.int64) * 1_000_000_000 // round(rate_hz)


#: Runs of lost samples (start, length) in the gap tests.
LOST_RUNS = ((400, 1), (900, 2), (1500, 7), (2200, 40))


def kept_samples(n: int) -> NDArray[np.bool_]:
    keep = np.ones(n, dtype=bool)
    for start, length in LOST_RUNS:
        keep[start : start + length] = False
    return keep


def filterpy_with_gaps(params: FilterParams, Z: FloatArray, t_ns: NDArray[np.int64]) -> FloatArray:
    """Six filterpy filters predicting across the gaps in ``t_ns``: per sample, one
    ``predict()`` per sample period; continuous, one prediction with ``F(dt)`` and
    ``Q(dt)`` from filterpy's ``Q_continuous_white_noise`` plus the value's diffusion."""
    P0, R = params.initial_covariance(), params.measurement_variances()
    filters = []
    for j in range(N_CHANNELS):
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.x = np.array([[Z[0, j]], [0.0]])
        kf.P = P0[j].copy()
        kf.F = params.transition_matrix()
        kf.H = MEASUREMENT_ROW[None, :].copy()
        kf.R = np.array([[R[j]]])
        filters.append(kf)
    out = np.empty_like(Z)
    out[0] = Z[0]
    dT = params.sample_period_s
    for k in range(1, Z.shape[0]):
        dt = (int(t_ns[k]) - int(t_ns[k - 1])) * 1e-9
        periods = round(dt / dT)
        for j, kf in enumerate(filters):
            if isinstance(params, KalmanParams):
                a, b = params.channel_process_variance()[j]
                for _ in range(periods):
                    kf.predict(Q=np.diag([a, b]))
            else:
                qv, qr = params.channel_process_density()[j]
                step = dT if periods == 1 else dt  # a step within 1 ns of a period is one
                F = np.array([[1.0, step], [0.0, 1.0]])
                Q = Q_continuous_white_noise(dim=2, dt=step, spectral_density=qr)
                kf.predict(F=F, Q=Q + np.diag([qv * step, 0.0]))
            kf.update(Z[k, j])
            out[k, j] = kf.x[0, 0]
    return out


@pytest.mark.parametrize(("params", "seed"), [(PAPER, 11), (FORCE_TORQUE, 12), (CONTINUOUS_7K, 13)])
def test_lost_samples_are_predicted_over_as_filterpy_does(params: FilterParams, seed: int) -> None:
    n = 3000
    Z = steps_and_ramps(np.random.default_rng(seed), n, params)
    keep = kept_samples(n)
    t_ns = device_times(n, params.rate_hz)[keep]
    expected = filterpy_with_gaps(params, Z[keep], t_ns)
    got = WrenchKalmanFilter(params).filter_batch(Z[keep], t_ns)
    np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-9)
    # Without the times the filter takes every step for one period: another output.
    assert np.abs(WrenchKalmanFilter(params).filter_batch(Z[keep]) - expected).max() > 0.1


@pytest.mark.parametrize("params", [PAPER, CONTINUOUS_7K])
@pytest.mark.parametrize("steady_state", [False, True])
def test_a_ramp_is_tracked_across_lost_samples(params: FilterParams, steady_state: bool) -> None:
    # The constant-velocity model follows a ramp without error once settled (its slow
    # pole, 0.45 s, has decayed after 10 s); predicted over the lost samples it still does,
    # taken for one period it lags.
    n = round(10.0 * params.rate_hz)
    t_ns = device_times(n, params.rate_hz)
    Z = np.repeat(50.0 * t_ns[:, None] * 1e-9, N_CHANNELS, axis=1)  # 50 N/s
    keep = np.ones(n, dtype=bool)
    keep[n - 100 : n - 60] = False  # 40 samples lost
    after = int(np.flatnonzero(~keep)[-1]) + 1 - int(np.count_nonzero(~keep))
    got = WrenchKalmanFilter(params, steady_state=steady_state).filter_batch(Z[keep], t_ns[keep])
    naive = WrenchKalmanFilter(params, steady_state=steady_state).filter_batch(Z[keep])
    truth = Z[keep][after]
    assert np.abs(got[after] - truth).max() < 1e-6
    lag = 50.0 * 40 * params.sample_period_s  # the ramp's rise over the lost samples
    assert np.abs(naive[after] - truth).min() > 0.9 * lag


@pytest.mark.parametrize("steady_state", [False, True])
def test_a_clock_that_steps_back_or_is_missing_means_one_period(steady_state: bool) -> None:
    Z = steps_and_ramps(np.random.default_rng(14), 50, FAST)
    t_ns = device_times(50, FAST.rate_hz)
    t_ns[30:] -= 10**9  # the device restarted its counter
    untimed = WrenchKalmanFilter(FAST, steady_state=steady_state).filter_batch(Z)
    timed = WrenchKalmanFilter(FAST, steady_state=steady_state)
    np.testing.assert_array_equal(timed.filter_batch(Z, t_ns), untimed)
    with pytest.raises(ValueError, match="t_ns"):
        timed.filter_batch(Z, t_ns[:-1])
    with pytest.raises(ValueError, match="t_ns"):
        timed.filter_batch(Z, t_ns * 1.0)


def test_k_per_sample_predictions_in_one_step() -> None:
    # Q_k of the closed form against k predictions of F P F^T + Q.
    params = FORCE_TORQUE
    P = np.zeros((N_CHANNELS, 2, 2))
    x = np.zeros((N_CHANNELS, 2))
    for _ in range(7):
        x, P = predict(x, P, params.transition_matrix(), params.process_covariance())
    np.testing.assert_allclose(params.process_covariance(7 * params.sample_period_s), P, rtol=1e-12)
    np.testing.assert_allclose(
        params.transition_matrix(6.6 * params.sample_period_s)[0, 1], 7 * params.sample_period_s
    )


@pytest.mark.parametrize(
    ("K0", "K1"), [(0.0332, 0.0695), (0.5, 120.0), (0.002, 0.0005), (0.9, 400.0)]
)
def test_closed_loop_responses_match_scipy_signal(K0: float, K1: float) -> None:
    """The numpy step and frequency responses equal scipy.signal's lfilter and freqz."""
    A, B = _closed_loop(1e-3, K0, K1)
    num, den = _output_transfer_function(A, B)
    n = 10_000  # more than two chunks of powers
    expected = scipy.signal.lfilter(num, den, np.ones(n))
    np.testing.assert_allclose(closed_loop_step_response(A, B, n), expected, atol=1e-12)
    freqs = np.geomspace(1e-3, 500.0, 300)
    _, h = scipy.signal.freqz(num, den, worN=freqs, fs=1000.0)
    np.testing.assert_allclose(frequency_response(num, den, freqs, 1000.0), h, rtol=1e-12)


def test_the_settling_time_within_a_band_is_the_step_responses() -> None:
    # Within 2 % it is the characteristics' settling time; within 0.1 % (the at-rest span,
    # estimator/rest.py) the slow mode, |eig| = 0.99776 per sample, takes longer: the
    # response by hand stays outside 1e-3 until 1.927 s with the paper's filter.
    params = KalmanParams(rate_hz=1000.0)
    assert settling_time_within(params, 0.02) == filter_characteristics(params, 0).settling_time_s
    gain = np.asarray(steady_state_gain(params))[0]
    A, B = _closed_loop(params.sample_period_s, float(gain[0]), float(gain[1]))
    y = closed_loop_step_response(A, B, 5000)
    last_out = int(np.flatnonzero(np.abs(y - 1.0) > 1e-3)[-1])
    assert settling_time_within(params, 1e-3) == pytest.approx((last_out + 1) / 1000.0)
    assert settling_time_within(params, 1e-3) == pytest.approx(1.927)
    with pytest.raises(ValueError, match="band"):
        settling_time_within(params, 0.0)
