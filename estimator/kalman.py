"""Six-channel Kalman filter for the raw wrench (paper section 2).

Each channel ``j`` of ``(Fx, Fy, Fz, Tx, Ty, Tz)`` is filtered on its own with a constant
velocity model, state ``x = (value, rate)``, predicted over the time ``dt`` since the
previous sample::

    x_k = F(dt) x_{k-1} + w_k,   F(dt) = [[1, dt], [0, 1]],   w_k ~ N(0, Q(dt))
    z_k = H x_k + v_k,           H = [1, 0],                  v_k ~ N(0, R)

Two ways to give ``Q`` and ``R``:

* :class:`KalmanParams`, the paper's Eq. 9: variances per sample of the stream's rate,
  ``Q = diag(q_value, q_rate)`` (channel unit^2 and (channel unit / s)^2) and ``R`` (channel
  unit^2). The paper's experiment: 1000 Hz, ``Q = diag(1e-4, 5e-4)``, ``R = 0.1``. The same
  numbers at another rate are another filter: at 7000 Hz seven times the process noise per
  second and seven times the measurements.
* :class:`ContinuousKalmanParams`: spectral densities of a continuous-time model,
  discretised over each step (below). The same densities give the same filter in time at
  any rate; the paper's values as densities are its 1000 Hz equivalent.

The continuous model. The value diffuses and its rate is a random walk::

    d/dt (value, rate) = A (value, rate) + w(t),   A = [[0, 1], [0, 0]],
    E[w(t) w(s)^T] = diag(q_value, q_rate) delta(t - s)

``q_value`` in channel unit^2 / s, ``q_rate`` in channel unit^2 / s^3. Over a step ``dt``,
with ``e^(A s) = [[1, s], [0, 1]]``::

    Q(dt) = int_0^dt e^(A s) diag(q_value, q_rate) e^(A^T s) ds
          = [[q_value dt + q_rate dt^3 / 3, q_rate dt^2 / 2],
             [q_rate dt^2 / 2,              q_rate dt       ]]

(``q_value = 0`` is the white-noise-acceleration model ``q [[dt^3/3, dt^2/2], [dt^2/2,
dt]]``.) A sample is the signal averaged over one sample period ``dT = 1 / rate_hz``, its
noise white of density ``r`` (channel unit^2 s): ``R = r / dT``. As ``dT -> 0`` the filter
tends to the continuous Kalman-Bucy filter, so its response in time no longer depends on
the rate (to 0.08 % of a step between 1000 and 7000 Hz at the paper's values:
``tests/test_kalman.py``). The 1000 Hz equivalent of per-sample variances ``(Q, R)`` is
``q = diag(Q) / dT``, ``r = R dT``; :meth:`ContinuousKalmanParams.equivalent_to` makes it.
Its ``Q(dT)`` differs from the diagonal ``Q`` only by ``q_rate dT^2 / 2`` off the diagonal
and ``q_rate dT^3 / 3`` on it (2.5e-7 and 1.7e-10 at the paper's values).

Lost samples. :meth:`WrenchKalmanFilter.step` takes the sample's time on the device clock;
a step longer than one period (a sample lost in between) is predicted over its whole
length before the update: per sample, ``k = round(dt / dT)`` predictions; continuous,
``Q(dt)`` itself (equal to ``k`` predictions of ``Q(dT)`` when ``dt = k dT``).

Two layers, as in filterpy: the pure functions :func:`predict` and :func:`update` work on
arrays of channels and carry the equations; :class:`WrenchKalmanFilter` is the stateful
hot-path object, which runs the same equations on Python floats (for six 2-state channels
that is cheaper than numpy's per-call overhead: about 2.7 us per sample against 7 us for
``(6,)`` arrays with preallocated outputs on the development machine). Its steady-state mode
uses the limit gain of the discrete algebraic Riccati equation and skips the covariance
update (about 1.6 us per sample).
:func:`filter_characteristics` says what a parameter set trades: noise reduction against
rise time, settling time, overshoot and bandwidth.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple, TypeAlias

import numpy as np
import scipy.linalg
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from ftbridge import sample_core
from ftbridge.errors import EstimationError

FloatArray = NDArray[np.float64]

#: Channel names, in the order of every wrench array.
CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
N_CHANNELS = len(CHANNELS)

#: ``H = [1, 0]``: a channel measures its value, not its rate.
MEASUREMENT_ROW: FloatArray = np.array([1.0, 0.0])
MEASUREMENT_ROW.setflags(write=False)

#: Settling band of :func:`step_response_metrics`, as a fraction of the final value.
SETTLING_BAND = 0.02
#: Relative gain error within which the full filter counts as converged to steady state.
GAIN_CONVERGENCE_TOLERANCE = 0.01
#: Longest step response (samples) :func:`filter_characteristics` simulates.
MAX_CHARACTERISATION_SAMPLES = 10_000_000
#: A step this close to one sample period (relative) is one period: a device clock kept in
#: whole nanoseconds is off by up to 1 ns (7e-6 of a period at 7000 Hz).
PERIOD_TOLERANCE = 1e-3

#: ``(value, rate)`` noise of one channel.
NoisePair: TypeAlias = tuple[float, float]
#: One pair for all channels, or one per channel in :data:`CHANNELS` order.
ProcessNoise: TypeAlias = NoisePair | tuple[NoisePair, ...]
#: One value for all channels, or one per channel.
MeasurementNoise: TypeAlias = float | tuple[float, ...]

#: The paper's experiment (1000 Hz): ``Q = diag(1e-4, 5e-4)`` per sample, ``R = 0.1``.
PAPER_VARIANCE: NoisePair = (1e-4, 5e-4)
PAPER_MEASUREMENT_VARIANCE = 0.1
#: The same as densities: ``q = diag(Q) / 1 ms``, ``r = R * 1 ms``.
PAPER_DENSITY: NoisePair = (0.1, 0.5)
PAPER_MEASUREMENT_DENSITY = 1e-4


def _number(value: object, name: str, *, zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{name} must be a number, got {value!r}")
    number = float(value)
    if not math.isfinite(number) or number < 0.0 or (number == 0.0 and not zero):
        kind = "non-negative" if zero else "positive"
        raise ValueError(f"{name} must be {kind} and finite, got {value!r}")
    return number


def _items(value: object) -> list[object] | None:
    """The elements of a tuple, list or 1-d array; None for anything else."""
    if isinstance(value, tuple | list):
        return list(value)
    if isinstance(value, np.ndarray) and value.ndim >= 1:
        return list(value)
    return None


def _noise_pair(value: object, name: str) -> NoisePair:
    # The value's noise may be 0 (pure white-noise-acceleration model); the rate's may not,
    # or the rate would never be corrected and the filter would not converge.
    items = _items(value)
    if items is None or len(items) != 2:
        raise ValueError(f"{name} must be two numbers (value, rate), got {value!r}")
    return (_number(items[0], f"{name}[0]", zero=True), _number(items[1], f"{name}[1]"))


def _process_noise(value: object, name: str) -> ProcessNoise:
    items = _items(value)
    if items is not None and len(items) == N_CHANNELS:
        return tuple(_noise_pair(v, f"{name}[{j}]") for j, v in enumerate(items))
    if items is not None and len(items) == 2:
        return _noise_pair(value, name)
    raise ValueError(
        f"{name} must be two numbers (value, rate) or {N_CHANNELS} such pairs, got {value!r}"
    )


def _measurement_noise(value: object, name: str) -> MeasurementNoise:
    items = _items(value)
    if items is None:
        return _number(value, name)
    if len(items) != N_CHANNELS:
        raise ValueError(f"{name} must be one number or {N_CHANNELS}, got {value!r}")
    return tuple(_number(v, f"{name}[{j}]") for j, v in enumerate(items))


def _channel_pairs(noise: ProcessNoise) -> tuple[NoisePair, ...]:
    if len(noise) == N_CHANNELS:
        return noise  # type: ignore[return-value]
    return (noise,) * N_CHANNELS  # type: ignore[return-value]


def _channel_values(noise: MeasurementNoise) -> tuple[float, ...]:
    return noise if isinstance(noise, tuple) else (noise,) * N_CHANNELS


def _fmt_pairs(pairs: tuple[NoisePair, ...]) -> str:
    """``(a, b)`` when the channels agree, else force and torque pairs when those agree,
    else all six."""
    if len(set(pairs)) == 1:
        return "({:g}, {:g})".format(*pairs[0])
    if len(set(pairs[:3])) == 1 and len(set(pairs[3:])) == 1:
        return "force ({:g}, {:g}), torque ({:g}, {:g})".format(*pairs[0], *pairs[3])
    return ", ".join("({:g}, {:g})".format(*p) for p in pairs)


def _fmt_values(values: tuple[float, ...]) -> str:
    if len(set(values)) == 1:
        return f"{values[0]:g}"
    return "(" + ", ".join(f"{v:g}" for v in values) + ")"


class _FilterModel(ABC):
    """What the filter needs of a parameter set: ``F(dt)``, ``Q(dt)``, ``R``, ``P0``."""

    rate_hz: float

    @property
    def sample_period_s(self) -> float:
        """``dT = 1 / rate_hz`` in seconds."""
        return 1.0 / self.rate_hz

    def transition_matrix(self, dt_s: float | None = None) -> FloatArray:
        """``F(dt) = [[1, dt], [0, 1]]``, shape (2, 2); ``dt`` defaults to ``dT``."""
        dt = self.sample_period_s if dt_s is None else self.prediction_step_s(dt_s)
        return np.array([[1.0, dt], [0.0, 1.0]])

    @abstractmethod
    def prediction_step_s(self, dt_s: float) -> float:
        """The step the filter predicts over when ``dt_s`` has passed since the last sample."""

    @abstractmethod
    def process_covariance(self, dt_s: float | None = None) -> FloatArray:
        """``Q`` of each channel over a step of ``dt_s`` (default ``dT``), shape (6, 2, 2)."""

    @abstractmethod
    def measurement_variances(self) -> FloatArray:
        """``R`` of each channel, per sample, shape (6,)."""

    @abstractmethod
    def describe(self) -> str:
        """One line: the model and its numbers, with units (``u``: N or N*m)."""

    @abstractmethod
    def label(self) -> str:
        """A short id of the model and its numbers (the status's ``filter_id``)."""

    def initial_covariance(self) -> FloatArray:
        """``P0`` of each channel, shape (6, 2, 2), used when the first measurement arrives.

        The state starts at ``x = (z_0, 0)``. ``P0 = diag(R, 2 R / dT^2)``: the value is as
        uncertain as one measurement, the rate as uncertain as the difference of two
        measurements divided by ``dT``.
        """
        r = self.measurement_variances()
        P0 = np.zeros((N_CHANNELS, 2, 2))
        P0[:, 0, 0] = r
        P0[:, 1, 1] = 2.0 * r / self.sample_period_s**2
        return P0


@dataclass(frozen=True)
class KalmanParams(_FilterModel):
    """Per-sample variances (the paper's Eq. 9); validated on construction.

    Parameters
    ----------
    rate_hz : float
        Sample rate of the wrench stream; ``dT = 1 / rate_hz``.
    process_variance : (q_value, q_rate), or 6 such pairs
        ``Q = diag(q_value, q_rate)`` added per sample: the variance of the value's change
        (channel unit^2) and of the rate's change (channel unit^2 / s^2). One pair for all
        channels, or one per channel in :data:`CHANNELS` order. ``q_value`` may be 0.
    measurement_variance : float or 6 floats
        ``R`` (channel unit^2), one value for all channels or one per channel.

    Notes
    -----
    The paper's experiment (1000 Hz) sets "process noise sigma^2 = 0.0001 and 0.0005" and
    "measurement noise sigma_m^2 = 0.1" beside its Eq. 9, ``Q = diag(sigma_1^2,
    sigma_2^2)``, ``R = sigma_m^2``: variances, of the value and the rate, in that order.
    The defaults are these numbers. The other reading of its text (0.0001 for the force
    channels, 0.0005 for the torque channels) is ``process_variance = ((1e-4, 1e-4),) * 3
    + ((5e-4, 5e-4),) * 3``.

    Raises
    ------
    ValueError
        Naming the field, if a value is not a valid number or has the wrong count.
    """

    rate_hz: float = 1000.0
    process_variance: ProcessNoise = PAPER_VARIANCE
    measurement_variance: MeasurementNoise = PAPER_MEASUREMENT_VARIANCE

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", _number(self.rate_hz, "rate_hz"))
        object.__setattr__(
            self, "process_variance", _process_noise(self.process_variance, "process_variance")
        )
        object.__setattr__(
            self,
            "measurement_variance",
            _measurement_noise(self.measurement_variance, "measurement_variance"),
        )

    def channel_process_variance(self) -> tuple[NoisePair, ...]:
        """``(q_value, q_rate)`` of each channel, in :data:`CHANNELS` order (6 pairs)."""
        return _channel_pairs(self.process_variance)

    def measurement_variances(self) -> FloatArray:
        """``R`` of each channel, shape (6,)."""
        return np.array(_channel_values(self.measurement_variance), dtype=np.float64)

    def prediction_step_s(self, dt_s: float) -> float:
        """``k dT`` with ``k = round(dt_s / dT)``, at least 1: the model knows only whole
        samples."""
        return max(round(dt_s * self.rate_hz), 1) * self.sample_period_s

    def process_covariance(self, dt_s: float | None = None) -> FloatArray:
        """``Q_k`` of ``k = round(dt_s / dT)`` predictions (one by default), shape (6, 2, 2).

        ``k`` predictions with ``Q = diag(a, b)`` add ``sum_{i<k} F(i dT) Q F(i dT)^T``::

            Q_k = [[k a + b dT^2 S2, b dT S1], [b dT S1, k b]],
            S1 = k (k - 1) / 2,  S2 = (k - 1) k (2k - 1) / 6

        (``Q_1 = Q``).
        """
        dT = self.sample_period_s
        k = 1 if dt_s is None else round(self.prediction_step_s(dt_s) / dT)
        s1, s2 = k * (k - 1) / 2.0, (k - 1) * k * (2 * k - 1) / 6.0
        Q = np.zeros((N_CHANNELS, 2, 2))
        for j, (a, b) in enumerate(self.channel_process_variance()):
            Q[j] = [[k * a + b * dT * dT * s2, b * dT * s1], [b * dT * s1, k * b]]
        return Q

    def describe(self) -> str:
        """One line: the variances per sample."""
        return (
            f"per-sample variances at {self.rate_hz:g} Hz: "
            f"Q = diag(value, rate) = {_fmt_pairs(self.channel_process_variance())} "
            "(u^2, u^2/s^2), "
            f"R = {_fmt_values(_channel_values(self.measurement_variance))} u^2"
        )

    def label(self) -> str:
        """``<rate>Hz-qvar<Q>-rvar<R>``."""
        q = _fmt_pairs(self.channel_process_variance()).replace(" ", "")
        r = _fmt_values(_channel_values(self.measurement_variance)).replace(" ", "")
        return f"{self.rate_hz:g}Hz-qvar{q}-rvar{r}"


@dataclass(frozen=True)
class ContinuousKalmanParams(_FilterModel):
    """Spectral densities of the continuous-time model (module docstring), discretised
    over each step; validated on construction.

    Parameters
    ----------
    rate_hz : float
        Sample rate of the wrench stream: ``R = r / dT`` with ``dT = 1 / rate_hz``.
    process_density : (q_value, q_rate), or 6 such pairs
        ``q_value`` (channel unit^2 / s, may be 0) and ``q_rate`` (channel unit^2 / s^3),
        one pair for all channels or one per channel. Default: the paper's variances at
        1000 Hz divided by 1 ms, ``(0.1, 0.5)``.
    measurement_density : float or 6 floats
        ``r`` (channel unit^2 s = channel unit^2 / Hz). Default: the paper's 0.1 times
        1 ms, ``1e-4``.

    Raises
    ------
    ValueError
        Naming the field, if a value is not a valid number or has the wrong count.
    """

    rate_hz: float = 1000.0
    process_density: ProcessNoise = PAPER_DENSITY
    measurement_density: MeasurementNoise = PAPER_MEASUREMENT_DENSITY

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", _number(self.rate_hz, "rate_hz"))
        object.__setattr__(
            self, "process_density", _process_noise(self.process_density, "process_density")
        )
        object.__setattr__(
            self,
            "measurement_density",
            _measurement_noise(self.measurement_density, "measurement_density"),
        )

    @classmethod
    def equivalent_to(
        cls, per_sample: KalmanParams, rate_hz: float | None = None
    ) -> ContinuousKalmanParams:
        """The densities whose filter at ``per_sample.rate_hz`` is ``per_sample``'s (to the
        off-diagonal ``q_rate dT^2 / 2``): ``q = diag(Q) / dT``, ``r = R dT``; run at
        ``rate_hz`` (default the same rate)."""
        dT = per_sample.sample_period_s
        q = tuple((a / dT, b / dT) for a, b in per_sample.channel_process_variance())
        r = tuple(float(v) * dT for v in per_sample.measurement_variances())
        return cls(
            rate_hz=per_sample.rate_hz if rate_hz is None else rate_hz,
            process_density=q[0] if len(set(q)) == 1 else q,
            measurement_density=r[0] if len(set(r)) == 1 else r,
        )

    def channel_process_density(self) -> tuple[NoisePair, ...]:
        """``(q_value, q_rate)`` of each channel, in :data:`CHANNELS` order (6 pairs)."""
        return _channel_pairs(self.process_density)

    def measurement_variances(self) -> FloatArray:
        """``R = r / dT`` of each channel, shape (6,)."""
        r = np.array(_channel_values(self.measurement_density), dtype=np.float64)
        return r * self.rate_hz

    def prediction_step_s(self, dt_s: float) -> float:
        """``dt_s`` itself (positive): the model holds for any step."""
        return _number(dt_s, "dt_s")

    def process_covariance(self, dt_s: float | None = None) -> FloatArray:
        """``Q(dt)`` of each channel (module docstring), shape (6, 2, 2)."""
        dt = self.sample_period_s if dt_s is None else self.prediction_step_s(dt_s)
        Q = np.zeros((N_CHANNELS, 2, 2))
        for j, (qv, qr) in enumerate(self.channel_process_density()):
            # [[q_value dt + q_rate dt^3 / 3, q_rate dt^2 / 2], [q_rate dt^2 / 2, q_rate dt]]
            Q[j] = [[qv * dt + qr * dt**3 / 3.0, qr * dt**2 / 2.0], [qr * dt**2 / 2.0, qr * dt]]
        return Q

    def describe(self) -> str:
        """One line: the densities, and the per-sample values they give at ``rate_hz``."""
        R = tuple(self.measurement_variances().tolist())
        return (
            f"continuous model at {self.rate_hz:g} Hz: "
            f"q = (value, rate) = {_fmt_pairs(self.channel_process_density())} "
            "(u^2/s, u^2/s^3), "
            f"r = {_fmt_values(_channel_values(self.measurement_density))} u^2 s, "
            f"R = {_fmt_values(R)} u^2 per sample"
        )

    def label(self) -> str:
        """``<rate>Hz-qpsd<q>-rpsd<r>``."""
        q = _fmt_pairs(self.channel_process_density()).replace(" ", "")
        r = _fmt_values(_channel_values(self.measurement_density)).replace(" ", "")
        return f"{self.rate_hz:g}Hz-qpsd{q}-rpsd{r}"


#: Either parameter set; the filter and its characteristics take both.
FilterParams: TypeAlias = KalmanParams | ContinuousKalmanParams


def _check_state(x: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
    xa = np.asarray(x, dtype=np.float64)
    Pa = np.asarray(P, dtype=np.float64)
    if xa.ndim != 2 or xa.shape[1] != 2:
        raise ValueError(f"x must have shape (C, 2), got {xa.shape}")
    if Pa.shape != (xa.shape[0], 2, 2):
        raise ValueError(f"P must have shape ({xa.shape[0]}, 2, 2), got {Pa.shape}")
    return xa, Pa


def predict(
    x: ArrayLike, P: ArrayLike, F: ArrayLike, Q: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Kalman prediction of ``C`` independent channels.

    Parameters
    ----------
    x : array_like, shape (C, 2)
        Posterior states, one row per channel.
    P : array_like, shape (C, 2, 2)
        Posterior covariances.
    F : array_like, shape (2, 2)
        State transition matrix, shared by the channels.
    Q : array_like, shape (2, 2) or (C, 2, 2)
        Process noise covariance.

    Returns
    -------
    x_prior : ndarray, shape (C, 2)
    P_prior : ndarray, shape (C, 2, 2)
    """
    xa, Pa = _check_state(x, P)
    Fa = np.asarray(F, dtype=np.float64)
    Qa = np.asarray(Q, dtype=np.float64)
    if Fa.shape != (2, 2):
        raise ValueError(f"F must have shape (2, 2), got {Fa.shape}")
    if Qa.shape not in ((2, 2), Pa.shape):
        raise ValueError(f"Q must have shape (2, 2) or {Pa.shape}, got {Qa.shape}")
    # x- = F x
    x_prior = xa @ Fa.T
    # P- = F P F^T + Q
    P_prior = Fa @ Pa @ Fa.T + Qa
    return x_prior, P_prior


def update(
    x: ArrayLike, P: ArrayLike, z: ArrayLike, H: ArrayLike, R: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Kalman update of ``C`` independent channels with one scalar measurement each.

    Parameters
    ----------
    x : array_like, shape (C, 2)
        Prior states.
    P : array_like, shape (C, 2, 2)
        Prior covariances.
    z : array_like, shape (C,)
        Measurements.
    H : array_like, shape (2,)
        Measurement row, shared by the channels (``[1, 0]`` for the wrench filter).
    R : array_like, shape () or (C,)
        Measurement noise variances.

    Returns
    -------
    x_post : ndarray, shape (C, 2)
    P_post : ndarray, shape (C, 2, 2)
    """
    xa, Pa = _check_state(x, P)
    za = np.asarray(z, dtype=np.float64)
    Ha = np.asarray(H, dtype=np.float64)
    Ra = np.broadcast_to(np.asarray(R, dtype=np.float64), za.shape)
    if za.shape != (xa.shape[0],):
        raise ValueError(f"z must have shape ({xa.shape[0]},), got {za.shape}")
    if Ha.shape != (2,):
        raise ValueError(f"H must have shape (2,), got {Ha.shape}")
    # y = z - H x                      (innovation)
    y = za - xa @ Ha
    # S = H P H^T + R                  (innovation variance)
    PHt = Pa @ Ha
    S = PHt @ Ha + Ra
    # K = P H^T S^-1                   (gain)
    K = PHt / S[:, None]
    # x+ = x- + K y
    x_post = xa + K * y[:, None]
    # P+ = (I - K H) P- (I - K H)^T + K R K^T   (Joseph form, as filterpy)
    I_KH = np.eye(2) - K[:, :, None] * Ha[None, None, :]
    KRKt = Ra[:, None, None] * K[:, :, None] * K[:, None, :]
    P_post = I_KH @ Pa @ np.swapaxes(I_KH, -1, -2) + KRKt
    return x_post, P_post


def _steady_state(params: FilterParams) -> tuple[FloatArray, FloatArray]:
    # P- = F (P- - P- H^T (H P- H^T + R)^-1 H P-) F^T + Q   (the DARE, filter form)
    # K = P- H^T (H P- H^T + R)^-1
    F, Q = params.transition_matrix(), params.process_covariance()
    H = MEASUREMENT_ROW[None, :]
    gains = np.empty((N_CHANNELS, 2))
    priors = np.empty((N_CHANNELS, 2, 2))
    for j, r in enumerate(params.measurement_variances().tolist()):
        priors[j] = scipy.linalg.solve_discrete_are(F.T, H.T, Q[j], np.array([[r]]))
        gains[j] = priors[j, :, 0] / (priors[j, 0, 0] + r)
    return gains, priors


def steady_state_gain(params: FilterParams) -> FloatArray:
    """Limit gain of every channel, ``K = P- H^T (H P- H^T + R)^-1`` with ``P-`` from the
    discrete algebraic Riccati equation at the nominal step ``dT``.

    Returns
    -------
    ndarray, shape (6, 2)
        ``(K_value, K_rate)`` per channel; ``K_rate`` is in 1/s.
    """
    return _steady_state(params)[0]


class WrenchKalmanFilter:
    """Stateful six-channel filter: one sample in, one filtered wrench out.

    The state is set from the first measurement, ``x = (z_0, 0)`` with covariance
    ``params.initial_covariance()``, and that first output is ``z_0`` itself. Each later
    :meth:`step` predicts every channel over the time since the previous sample and
    updates it.

    Parameters
    ----------
    params : KalmanParams or ContinuousKalmanParams, optional
        Rate and noise levels; the paper's per-sample variances by default.
    steady_state : bool
        Use the constant limit gain (:func:`steady_state_gain`) and skip the covariance
        update. Its output approaches the full filter's once the full filter's gain has
        converged (see :attr:`FilterCharacteristics.gain_convergence_time_s`). After a
        longer step (lost samples) it updates with the gain of the steady posterior
        predicted over that step, and with the constant gain again from the next sample:
        the full filter would take some samples to return to it.
    """

    def __init__(self, params: FilterParams | None = None, *, steady_state: bool = False) -> None:
        self._params: FilterParams = params if params is not None else KalmanParams()
        self._steady_state = steady_state
        self._initialised = False
        p = self._params
        self._dt = p.sample_period_s
        self._period_ns = 1e9 * p.sample_period_s
        self._last_t_ns: int | None = None
        Q = p.process_covariance()
        self._q00: list[float] = Q[:, 0, 0].tolist()
        self._q01: list[float] = Q[:, 0, 1].tolist()
        self._q11: list[float] = Q[:, 1, 1].tolist()
        self._r: list[float] = p.measurement_variances().tolist()
        self._P0: FloatArray = p.initial_covariance()
        # State and covariance of each channel as Python floats.
        self._x0 = [0.0] * N_CHANNELS
        self._x1 = [0.0] * N_CHANNELS
        self._P00 = [0.0] * N_CHANNELS
        self._P01 = [0.0] * N_CHANNELS
        self._P11 = [0.0] * N_CHANNELS
        # Steady-state mode: constant gains and the constant posterior covariance.
        self._K0 = [0.0] * N_CHANNELS
        self._K1 = [0.0] * N_CHANNELS
        self._steady_posterior = np.zeros((N_CHANNELS, 2, 2))
        core = sample_core.compiled()
        # The compiled twin of the steady one-period step (ftbridge.sample_core), or None.
        self._core_step = core.kalman_steady_step if core is not None and steady_state else None
        if steady_state:
            gains, priors = _steady_state(p)
            self._K0[:] = gains[:, 0].tolist()
            self._K1[:] = gains[:, 1].tolist()
            for j in range(N_CHANNELS):
                # P+ = (I - K H) P-
                I_KH = np.eye(2) - np.outer(gains[j], MEASUREMENT_ROW)
                self._steady_posterior[j] = I_KH @ priors[j]

    @property
    def params(self) -> FilterParams:
        """The parameters the filter was built with."""
        return self._params

    @property
    def steady_state(self) -> bool:
        """Whether the filter runs with the constant limit gain."""
        return self._steady_state

    @property
    def initialised(self) -> bool:
        """Whether a first measurement has set the state."""
        return self._initialised

    @property
    def state(self) -> FloatArray | None:
        """Posterior ``(value, rate)`` of each channel, shape (6, 2); None before the first
        measurement."""
        if not self._initialised:
            return None
        return np.array([self._x0, self._x1]).T

    @property
    def covariance(self) -> FloatArray | None:
        """Posterior covariance of each channel, shape (6, 2, 2) (the constant limit in
        steady-state mode); None before the first measurement."""
        if not self._initialised:
            return None
        if self._steady_state:
            return self._steady_posterior.copy()
        P = np.empty((N_CHANNELS, 2, 2))
        P[:, 0, 0] = self._P00
        P[:, 0, 1] = P[:, 1, 0] = self._P01
        P[:, 1, 1] = self._P11
        return P

    def reset(self) -> None:
        """Forget the state; the next measurement initialises the filter again."""
        self._initialised = False
        self._last_t_ns = None

    def step(self, z: ArrayLike, t_ns: int | None = None) -> FloatArray:
        """Filter one wrench sample.

        Parameters
        ----------
        z : array_like, shape (6,)
            Raw wrench ``(Fx, Fy, Fz, Tx, Ty, Tz)``.
        t_ns : int, optional
            The sample's time on the device clock (ns). The filter predicts over the time
            since the previous sample's: one period when that is within
            :data:`PERIOD_TOLERANCE` of ``dT``, else the whole step (lost samples). Without
            it, or when the clock went back or the previous sample had none, the step is
            one period.

        Returns
        -------
        ndarray, shape (6,)
            Filtered wrench (posterior value of each channel).

        Raises
        ------
        ValueError
            If ``z`` has the wrong shape or holds NaN or infinity; the state is unchanged.
        """
        core_step = self._core_step
        if core_step is not None and self._initialised:
            # None: not the steady one-period step of six finite numbers; the path below
            # handles (or refuses) it
            out: FloatArray | None = core_step(
                self._x0,
                self._x1,
                self._K0,
                self._K1,
                self._dt,
                self._period_ns,
                PERIOD_TOLERANCE,
                z,
                t_ns,
                self._last_t_ns,
            )
            if out is not None:
                self._last_t_ns = t_ns
                return out
        za = np.asarray(z, dtype=np.float64)
        if za.shape != (N_CHANNELS,):
            raise ValueError(f"z must have shape ({N_CHANNELS},), got {za.shape}")
        zl: list[float] = za.tolist()
        # NaN and infinity survive a sum: one cheap check for all six channels.
        if not math.isfinite(sum(zl)):
            raise ValueError(f"z must be finite, got {zl}")
        return np.array(self._advance(zl, t_ns))

    def filter_batch(self, Z: ArrayLike, t_ns: ArrayLike | None = None) -> FloatArray:
        """Filter samples in order, continuing from the current state.

        Parameters
        ----------
        Z : array_like, shape (N, 6)
        t_ns : array_like of int, shape (N,), optional
            The samples' device times, as for :meth:`step`.

        Returns
        -------
        ndarray, shape (N, 6)
            The outputs :meth:`step` would give sample by sample.

        Raises
        ------
        ValueError
            If ``Z`` or ``t_ns`` has the wrong shape or ``Z`` holds NaN or infinity; the
            state is unchanged.
        """
        Za = np.asarray(Z, dtype=np.float64)
        if Za.ndim != 2 or Za.shape[1] != N_CHANNELS:
            raise ValueError(f"Z must have shape (N, {N_CHANNELS}), got {Za.shape}")
        if not np.all(np.isfinite(Za)):
            raise ValueError("Z must be finite; it holds NaN or infinity")
        times: list[int | None] = [None] * Za.shape[0]
        if t_ns is not None:
            ta = np.asarray(t_ns)
            if ta.shape != (Za.shape[0],) or not np.issubdtype(ta.dtype, np.integer):
                raise ValueError(f"t_ns must be {Za.shape[0]} integers, got {ta.dtype} {ta.shape}")
            times = [int(t) for t in ta.tolist()]
        out = np.empty_like(Za)
        for k, (row, t) in enumerate(zip(Za.tolist(), times, strict=True)):
            out[k] = self._advance(row, t)
        return out

    def _advance(self, zl: list[float], t_ns: int | None) -> list[float]:
        """Initialise, or predict over the step since the last sample and update."""
        last = self._last_t_ns
        self._last_t_ns = t_ns
        if not self._initialised:
            self._initialise(zl)
            return list(zl)
        if t_ns is not None and last is not None:
            periods = (t_ns - last) / self._period_ns
            # not one period, and not a clock that went back (nothing to predict over)
            if periods > 0.0 and abs(periods - 1.0) > PERIOD_TOLERANCE:
                return self._advance_long(zl, periods * self._dt)
        if self._steady_state:
            return self._advance_steady(zl)
        return self._advance_full(zl, self._dt, self._q00, self._q01, self._q11)

    def _advance_long(self, zl: list[float], dt_s: float) -> list[float]:
        """Predict over ``dt_s`` (lost samples) and update."""
        dt = self._params.prediction_step_s(dt_s)
        Q = self._params.process_covariance(dt)
        q00, q01, q11 = Q[:, 0, 0].tolist(), Q[:, 0, 1].tolist(), Q[:, 1, 1].tolist()
        if self._steady_state:
            return self._advance_steady_long(zl, dt, q00, q01, q11)
        return self._advance_full(zl, dt, q00, q01, q11)

    def _initialise(self, zl: list[float]) -> None:
        self._x0[:] = zl
        self._x1[:] = [0.0] * N_CHANNELS
        self._P00[:] = self._P0[:, 0, 0].tolist()
        self._P01[:] = self._P0[:, 0, 1].tolist()
        self._P11[:] = self._P0[:, 1, 1].tolist()
        self._initialised = True

    def _advance_full(
        self, zl: list[float], dt: float, q00s: list[float], q01s: list[float], q11s: list[float]
    ) -> list[float]:
        # predict() and update() written out for F = [[1, dt], [0, 1]], H = [1, 0].
        x0s, x1s, rs = self._x0, self._x1, self._r
        P00s, P01s, P11s = self._P00, self._P01, self._P11
        for j in range(N_CHANNELS):
            x1 = x1s[j]
            P01 = P01s[j]
            P11 = P11s[j]
            # x- = F x
            x0 = x0s[j] + dt * x1
            # P- = F P F^T + Q
            P00 = P00s[j] + dt * (P01 + P01 + dt * P11) + q00s[j]
            P01 += dt * P11 + q01s[j]
            P11 += q11s[j]
            # S = P-_00 + R,  K = P-[:, 0] / S
            r = rs[j]
            S = P00 + r
            K1 = P01 / S
            # x+ = x- + K (z - x-_0)
            y = zl[j] - x0
            x0s[j] = x0 + P00 / S * y
            x1s[j] = x1 + K1 * y
            # P+ = (I - K H) P-:  P+_00 = P-_00 R / S,  P+_01 = P-_01 R / S,
            #                     P+_11 = P-_11 - K_1 P-_01
            P00s[j] = P00 * r / S
            P01s[j] = P01 * r / S
            P11s[j] = P11 - K1 * P01
        return x0s

    def _advance_steady(self, zl: list[float]) -> list[float]:
        # _advance_full with the constant gain K and without the covariance.
        dt = self._dt
        x0s, x1s, K0s, K1s = self._x0, self._x1, self._K0, self._K1
        for j in range(N_CHANNELS):
            x1 = x1s[j]
            # x- = F x
            x0 = x0s[j] + dt * x1
            # x+ = x- + K (z - x-_0)
            y = zl[j] - x0
            x0s[j] = x0 + K0s[j] * y
            x1s[j] = x1 + K1s[j] * y
        return x0s

    def _advance_steady_long(
        self, zl: list[float], dt: float, q00s: list[float], q01s: list[float], q11s: list[float]
    ) -> list[float]:
        # One step of _advance_full from the steady posterior P+, for its gain:
        # P- = F(dt) P+ F(dt)^T + Q(dt),  K = P-[:, 0] / (P-_00 + R)
        x0s, x1s, rs, Ps = self._x0, self._x1, self._r, self._steady_posterior
        for j in range(N_CHANNELS):
            P00, P01, P11 = float(Ps[j, 0, 0]), float(Ps[j, 0, 1]), float(Ps[j, 1, 1])
            prior00 = P00 + dt * (P01 + P01 + dt * P11) + q00s[j]
            prior01 = P01 + dt * P11 + q01s[j]
            S = prior00 + rs[j]
            x1 = x1s[j]
            x0 = x0s[j] + dt * x1
            y = zl[j] - x0
            x0s[j] = x0 + prior00 / S * y
            x1s[j] = x1 + prior01 / S * y
        return x0s


class StepResponse(NamedTuple):
    """Figures of merit of a unit step response."""

    rise_time_s: float
    """Time from 10 % to 90 % of the final value (interpolated between samples)."""
    settling_time_s: float
    """Time after the step from which the response stays within 2 % of the final value."""
    overshoot: float
    """Peak above the final value, as a fraction of it (0 when there is none)."""


def step_response_metrics(response: ArrayLike, sample_period_s: float) -> StepResponse:
    """Rise time, settling time and overshoot of a sampled unit step response.

    Parameters
    ----------
    response : array_like, shape (N,)
        Output at samples ``k = 0 .. N-1``; the unit step is applied at sample 0 and the
        output before it was 0. The final value is taken as 1.
    sample_period_s : float

    Returns
    -------
    StepResponse

    Raises
    ------
    ValueError
        If the response never reaches 90 % or has not settled by its last sample.
    """
    y = np.concatenate([[0.0], np.asarray(response, dtype=np.float64)])
    t = (np.arange(y.size) - 1.0) * sample_period_s

    def crossing(level: float) -> float:
        above = np.flatnonzero(y >= level)
        if above.size == 0:
            raise ValueError(f"the response never reaches {level:.0%} of its final value")
        k = int(above[0])
        # linear interpolation between samples k-1 and k
        return float(t[k - 1] + (level - y[k - 1]) / (y[k] - y[k - 1]) * sample_period_s)

    rise = crossing(0.9) - crossing(0.1)
    outside = np.flatnonzero(np.abs(y - 1.0) > SETTLING_BAND)
    if outside[-1] == y.size - 1:
        raise ValueError("the response has not settled within 2 % by its last sample")
    settling = float(t[outside[-1] + 1])
    return StepResponse(rise, settling, max(float(y.max()) - 1.0, 0.0))


@dataclass(frozen=True)
class FilterCharacteristics:
    """What one channel's filter trades, in steady state.

    Attributes
    ----------
    model : str
        The parameters, one line (:meth:`KalmanParams.describe`).
    rate_hz, measurement_variance : float
        The channel's sample rate and ``R`` per sample.
    value_gain, rate_gain : float
        Steady-state gains ``K = (K_value, K_rate)``; ``K_rate`` in 1/s.
    noise_reduction : float
        Output std / input std for white measurement noise.
    rise_time_s, settling_time_s, overshoot : float
        Of the response to a unit step (see :func:`step_response_metrics`).
    bandwidth_hz : float
        Lowest frequency where the gain falls to -3 dB (``inf`` if it stays above up to
        the Nyquist frequency).
    gain_convergence_time_s : float
        Time after initialisation from which the full filter's gains stay within 1 % of
        the steady-state gains: how long the two modes differ.
    """

    model: str
    rate_hz: float
    measurement_variance: float
    value_gain: float
    rate_gain: float
    noise_reduction: float
    rise_time_s: float
    settling_time_s: float
    overshoot: float
    bandwidth_hz: float
    gain_convergence_time_s: float

    def describe(self) -> str:
        """A few aligned lines for a terminal or a log."""
        return "\n".join(
            [
                f"Kalman filter, {self.model}",
                f"  steady-state gain   K = ({self.value_gain:.4g}, {self.rate_gain:.4g} 1/s)",
                f"  noise reduction     {self.noise_reduction:.4g} (output std / input std)",
                f"  rise time 10-90 %   {self.rise_time_s * 1e3:.4g} ms",
                f"  settling time 2 %   {self.settling_time_s * 1e3:.4g} ms",
                f"  overshoot           {self.overshoot:.2%}",
                f"  bandwidth -3 dB     {self.bandwidth_hz:.4g} Hz",
                f"  gain convergence    {self.gain_convergence_time_s * 1e3:.4g} ms",
            ]
        )

    def __str__(self) -> str:
        return self.describe()


def _closed_loop(dt: float, K0: float, K1: float) -> tuple[FloatArray, FloatArray]:
    # x_k = (I - K H) F x_{k-1} + K z_k = A x_{k-1} + B z_k
    A = np.array([[1.0 - K0, (1.0 - K0) * dt], [-K1, 1.0 - K1 * dt]])
    return A, np.array([K0, K1])


def _output_transfer_function(A: FloatArray, B: FloatArray) -> tuple[FloatArray, FloatArray]:
    # Y(z) / Z(z) = H (I - A z^-1)^-1 B
    #             = (b0 + (a01 b1 - a11 b0) z^-1) / (1 - tr(A) z^-1 + det(A) z^-2)
    num = np.array([B[0], A[0, 1] * B[1] - A[1, 1] * B[0]])
    den = np.array([1.0, -np.trace(A), np.linalg.det(A)])
    return num, den


# The two functions below are numpy, not scipy.signal (freqz, lfilter): the daemon
# characterises its filter at start, and importing scipy.signal took it 2.9 s on this
# 2-core machine at a load average of 4 (python -X importtime).


def frequency_response(
    num: FloatArray, den: FloatArray, freqs_hz: ArrayLike, rate_hz: float
) -> NDArray[np.complex128]:
    """Frequency response of a discrete transfer function in powers of ``z^-1``.

    ``H(e^{jw}) = sum_k num[k] e^{-jwk} / sum_k den[k] e^{-jwk}``, ``w = 2 pi f / f_s``
    (what ``scipy.signal.freqz(num, den, worN=freqs_hz, fs=rate_hz)`` returns).

    Parameters
    ----------
    num, den : ndarray
        Coefficients of ``z^0, z^-1, ...``.
    freqs_hz : array_like
    rate_hz : float
        The sample rate.

    Returns
    -------
    ndarray of complex
    """
    z_inv = np.exp(-2j * np.pi * np.asarray(freqs_hz, dtype=np.float64) / rate_hz)
    response: NDArray[np.complex128] = np.polyval(num[::-1], z_inv) / np.polyval(den[::-1], z_inv)
    return response


#: Powers of the closed-loop matrix computed at once by :func:`closed_loop_step_response`.
_STEP_CHUNK = 4096


def closed_loop_step_response(A: FloatArray, B: FloatArray, n_samples: int) -> FloatArray:
    """Output ``y_k = x_k[0]`` of ``x_k = A x_{k-1} + B`` from ``x_{-1} = 0``, k < n_samples.

    With ``x_ss = (I - A)^-1 B`` the error obeys ``x_k - x_ss = A (x_{k-1} - x_ss)``, so
    ``x_k = x_ss - A^{k+1} x_ss``: the powers ``A^1 .. A^L`` are formed once by doubling
    and applied to ``A^{mL} x_ss`` chunk by chunk (a stable ``A``: all ``|eig| < 1``).

    Parameters
    ----------
    A : ndarray, shape (2, 2)
    B : ndarray, shape (2,)
    n_samples : int

    Returns
    -------
    ndarray, shape (n_samples,)
    """
    x_ss = np.linalg.solve(np.eye(2) - A, B)
    chunk = min(n_samples, _STEP_CHUNK)
    powers = np.empty((chunk, 2, 2))  # powers[i] = A^(i+1)
    powers[0] = A
    filled = 1
    while filled < chunk:
        take = min(filled, chunk - filled)
        powers[filled : filled + take] = powers[:take] @ powers[filled - 1]
        filled += take
    out = np.empty(n_samples)
    state = x_ss
    for start in range(0, n_samples, chunk):
        m = min(chunk, n_samples - start)
        out[start : start + m] = x_ss[0] - (powers[:m] @ state)[:, 0]
        state = powers[chunk - 1] @ state
    return out


def settling_time_within(params: FilterParams, band: float) -> float:
    """Time after a step from which every channel's output stays within ``band`` (relative)
    of the step, the slowest channel's (s): how long the filter's state carries an input's
    error down to ``band`` of it (the 2 % of :attr:`StepResponse.settling_time_s` is
    ``band = 0.02``).

    Raises
    ------
    ValueError
        If ``band`` is not in (0, 1).
    EstimationError
        If a channel does not settle within :data:`MAX_CHARACTERISATION_SAMPLES` samples,
        or its loop does not decay at all.
    """
    if not 0.0 < band < 1.0:
        raise ValueError(f"band must be in (0, 1), got {band}")
    dt = params.sample_period_s
    settled = 0.0
    for gain in steady_state_gain(params):
        A, B = _closed_loop(dt, float(gain[0]), float(gain[1]))
        rho = float(np.max(np.abs(np.linalg.eigvals(A))))
        if rho >= 1.0:  # a steady-state Kalman loop is stable; this one never settles
            raise EstimationError(f"the filter's loop does not decay (spectral radius {rho})")
        # the error decays as rho^k (times a polynomial in k): 1e-3 of band is well past it
        horizon = max(math.ceil(math.log(band * 1e-3) / math.log(rho)), 100)
        if horizon > MAX_CHARACTERISATION_SAMPLES:
            raise EstimationError(f"the filter needs {horizon} samples to settle")
        outside = np.flatnonzero(np.abs(closed_loop_step_response(A, B, horizon) - 1.0) > band)
        settled = max(settled, (int(outside[-1]) + 1) * dt if outside.size else 0.0)
    return settled


def _bandwidth_hz(num: FloatArray, den: FloatArray, rate_hz: float) -> float:
    half_power = 1.0 / math.sqrt(2.0)

    def gain(f: float) -> float:
        return float(np.abs(frequency_response(num, den, [f], rate_hz)[0]))

    freqs = np.geomspace(rate_hz * 1e-9, rate_hz / 2.0, 4000)
    magnitude = np.abs(frequency_response(num, den, freqs, rate_hz))
    below = np.flatnonzero(magnitude < half_power)
    if below.size == 0:
        return math.inf
    k = int(below[0])
    if k == 0:
        raise EstimationError(
            "the filter's gain is below -3 dB even at 1e-9 of the sample rate; "
            "raise the process noise or lower the measurement noise"
        )
    return float(scipy.optimize.brentq(lambda f: gain(f) - half_power, freqs[k - 1], freqs[k]))


def _gain_convergence_samples(
    params: FilterParams, channel: int, gain: FloatArray, horizon: int
) -> int:
    # Riccati recursion of one channel from P0, as WrenchKalmanFilter._advance_full.
    dt = params.sample_period_s
    r = float(params.measurement_variances()[channel])
    Q = params.process_covariance()[channel]
    q00, q01, q11 = float(Q[0, 0]), float(Q[0, 1]), float(Q[1, 1])
    P0 = params.initial_covariance()[channel]
    P00, P01, P11 = float(P0[0, 0]), float(P0[0, 1]), float(P0[1, 1])
    K0_ss, K1_ss = gain.tolist()
    last_outside = 0
    for k in range(1, horizon + 1):
        P00 = P00 + dt * (2.0 * P01 + dt * P11) + q00
        P01 += dt * P11 + q01
        P11 += q11
        S = P00 + r
        K0, K1 = P00 / S, P01 / S
        if abs(K0 - K0_ss) > GAIN_CONVERGENCE_TOLERANCE * abs(K0_ss) or abs(
            K1 - K1_ss
        ) > GAIN_CONVERGENCE_TOLERANCE * abs(K1_ss):
            last_outside = k
        elif max(abs(K0 / K0_ss - 1.0), abs(K1 / K1_ss - 1.0)) < 1e-12:
            break
        P11 -= K1 * P01
        P00, P01 = P00 * r / S, P01 * r / S
    return last_outside + 1


def filter_characteristics(
    params: FilterParams, channel: int | None = None
) -> FilterCharacteristics:
    """Steady-state gains, noise reduction, step response and bandwidth of one channel.

    Parameters
    ----------
    params : KalmanParams or ContinuousKalmanParams
    channel : int, optional
        Index into :data:`CHANNELS`; may be omitted when all channels share their
        process and measurement noise.

    Returns
    -------
    FilterCharacteristics

    Raises
    ------
    ValueError
        If ``channel`` is out of range, or omitted while the channels' noises differ.
    EstimationError
        If the filter is so slow that its step response does not settle within
        :data:`MAX_CHARACTERISATION_SAMPLES` samples.
    """
    R = params.measurement_variances()
    Q = params.process_covariance()
    if channel is None:
        if np.ptp(R) != 0.0 or np.ptp(Q, axis=0).any():
            raise ValueError("the channels' noises differ: pass channel=0..5")
        channel = 0
    if not 0 <= channel < N_CHANNELS:
        raise ValueError(f"channel must be in 0..{N_CHANNELS - 1}, got {channel}")
    r = float(R[channel])
    dt = params.sample_period_s
    gain = steady_state_gain(params)[channel]
    A, B = _closed_loop(dt, float(gain[0]), float(gain[1]))
    # white z of variance R: X = A X A^T + B R B^T, var(y) = H X H^T
    X = scipy.linalg.solve_discrete_lyapunov(A, r * np.outer(B, B))
    noise_reduction = math.sqrt(X[0, 0] / r)
    # the error of the closed loop decays as rho^k: simulate until rho^k < 1e-9
    rho = float(np.max(np.abs(np.linalg.eigvals(A))))
    horizon = max(math.ceil(math.log(1e-9) / math.log(rho)), 100)
    if horizon > MAX_CHARACTERISATION_SAMPLES:
        raise EstimationError(
            f"the filter needs {horizon} samples to settle; raise the process noise or "
            "lower the measurement noise"
        )
    num, den = _output_transfer_function(A, B)
    step = step_response_metrics(closed_loop_step_response(A, B, horizon), dt)
    return FilterCharacteristics(
        model=params.describe(),
        rate_hz=params.rate_hz,
        measurement_variance=r,
        value_gain=float(gain[0]),
        rate_gain=float(gain[1]),
        noise_reduction=noise_reduction,
        rise_time_s=step.rise_time_s,
        settling_time_s=step.settling_time_s,
        overshoot=step.overshoot,
        bandwidth_hz=_bandwidth_hz(num, den, params.rate_hz),
        gain_convergence_time_s=_gain_convergence_samples(params, channel, gain, horizon) * dt,
    )
