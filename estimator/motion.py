"""The sensor's angular velocity, angular acceleration and linear acceleration, causally,
from its recent poses (what online inertial compensation needs).

:class:`MotionEstimator` keeps a pose every ``step_s`` and, at each kept pose, fits
quadratics in time that end at it (least squares over the last ``span`` seconds)::

    phi_k = log(R_new^T R_k) = w tau_k + alpha tau_k^2 / 2          (sensor axes, SO(3))
    p_k   = p0 + v tau_k + a_P tau_k^2 / 2,     a_S = R_new^T a_P   (pose frame, R^3)

with ``tau_k = t_k - t_new <= 0``. The rotation term is exact to second order: with
``R' = R S(w)`` and ``R'' = R (S(w)^2 + S(alpha))``, ``R_new^T R(tau) = exp(S(w tau +
alpha tau^2 / 2)) + O(tau^3)``. The pose frame must be inertial (the tracker frame, or a
robot base that does not move).

The fits run every ``fit_interval_s`` (10 ms) and their result is held in between.

Lag. Each estimate is a fixed linear combination ``sum_k h_k y_k`` of the kept samples
(:func:`fit_weights`). The rate estimate is exact for a constant acceleration, so it has
no lag to first order. A quadratic's acceleration is exact for a constant acceleration and,
under a constant jerk ``j``, returns ``j (-d)`` instead of 0: it lags by
``d = -sum_k h_k tau_k^3 / 3`` (:func:`acceleration_lag_s`), half the span, at every
frequency of interest (:func:`acceleration_response`). A cubic does not lag to first order,
but its delay grows as ``f^2`` and its gain rises above 1 (1.15 at 0.2 Hz over 1 s): it
overshoots the start and end of a move. Defaults: 4 ms step, quadratics over 0.14 s
(orientation) and 0.45 s (position): the angular acceleration lags by 70 ms, the linear by
224 ms, plus on average half the 10 ms hold (measured on sinusoids in
``tests/test_inertial.py``). At the paper cell's 0.05-0.1 Hz swings a delay ``d`` leaves
``2 pi f d`` of a term out of phase: 4 % of the angular, 14 % of the linear terms.

Noise. Shorter spans lag less but amplify the pose noise as ``span^-2.5`` (a cubic six
times more than a quadratic over the same span): the acceleration estimate's noise gain
``2 |h_2|`` (:func:`acceleration_noise_gain`) is 216 s^-2 for the default orientation fit
and 12.4 s^-2 for the position fit, so a tracker orientation noise of 3.5e-5 rad
(0.002 deg) gives 7.6e-3 rad/s^2 (2.3e-3 N*m through an inertia of 0.3 kg*m^2, 7.5e-3 N
through ``m alpha x c`` with 18 kg at 55 mm) and a position noise of 33 um 4e-4 m/s^2
(7.4e-3 N through 18 kg).

Measured against the virtual cell's truth (the estimated inertial wrench, 50 ms window
means; fits of the orientation / position):

=================================  ============================  ===========================
fits                               paper free rotation, 98-152   analysis program at 1.5x
                                   s, tracker 1 kHz: largest     speed, tracker 100 Hz: the
                                   error F / T                   compensated RMS F / T
=================================  ============================  ===========================
none (gravity only)                0.62 N / 0.072 N*m            0.396 N / 0.081 N*m
quadratics 0.14 s / 0.45 s         0.066 N / 0.0093 N*m          0.264 N / 0.034 N*m
quadratics 0.1 s / 0.45 s          0.068 N / 0.0153 N*m          0.254 N / 0.029 N*m
cubics 0.6 s / 1.0 s, 50 ms fits   0.036 N / 0.0029 N*m          0.644 N / 0.077 N*m
=================================  ============================  ===========================

Long cubic fits suit slow, smooth motion (the paper's free rotation) and fail on a program
with ramps, whose transients they lag and overshoot; the defaults serve both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Fewest kept poses a fit takes (a cubic needs four; more for a residual).
MIN_ROTATION_POSES = 6
MIN_POSITION_POSES = 8
#: A step between poses longer than this (s) is a gap in the pose stream: the fits restart.
MAX_POSE_GAP_S = 0.05


@dataclass(frozen=True)
class MotionSpans:
    """How much recent motion the estimator fits.

    Parameters
    ----------
    step_s : float
        Spacing of the kept poses (s); poses arriving closer together are skipped.
    rotation_span_s, position_span_s : float
        Length of the orientation and position fits (s). The position's is longer: its
        noise (tens of micrometres) is large against a second derivative.
    rotation_degree, position_degree : int
        Degree of the fitted polynomials (2 or 3). A cubic's acceleration has no lag to
        first order but 6 times the noise gain of a quadratic over the same span.
    fit_interval_s : float
        How often the fits run (s); their result is held in between.
    """

    step_s: float = 0.004
    rotation_span_s: float = 0.14
    position_span_s: float = 0.45
    rotation_degree: int = 2
    position_degree: int = 2
    fit_interval_s: float = 0.01

    def __post_init__(self) -> None:
        for name, value in (("step_s", self.step_s), ("fit_interval_s", self.fit_interval_s)):
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        for degree in (self.rotation_degree, self.position_degree):
            if degree not in (2, 3):
                raise ValueError(f"a fit's degree must be 2 or 3, got {degree!r}")
        for name, span, n in (
            ("rotation_span_s", self.rotation_span_s, MIN_ROTATION_POSES),
            ("position_span_s", self.position_span_s, MIN_POSITION_POSES),
        ):
            if not (math.isfinite(span) and span >= (n - 1) * self.step_s):
                raise ValueError(
                    f"{name} must hold at least {n} poses {self.step_s} s apart, got {span!r}"
                )

    def poses(self, span_s: float) -> int:
        """Number of kept poses a fit over ``span_s`` holds."""
        return math.floor(span_s / self.step_s + 1e-9) + 1


def fit_weights(n: int, step_s: float, degree: int) -> FloatArray:
    """Weights ``h`` (degree + 1, n) of the causal polynomial fit over ``n`` samples.

    Row ``i`` gives coefficient ``c_i`` of ``y = sum_i c_i tau^i`` as ``h_i . y`` for
    samples at ``tau_k = -(n - 1 - k) step_s`` (oldest first): the pseudo-inverse of the
    design matrix.
    """
    tau = -step_s * np.arange(n - 1, -1, -1, dtype=np.float64)
    return np.asarray(np.linalg.pinv(tau[:, None] ** np.arange(degree + 1)))


def acceleration_lag_s(n: int, step_s: float, degree: int) -> float:
    """Lag of the acceleration estimate (``2 c2``) of a causal polynomial fit.

    Under a constant jerk ``j`` the true acceleration at ``tau = 0`` is ``a0``; the
    estimate is ``a0 - j d`` with (``2 c2`` applied to ``j tau^3 / 6``)::

        2 sum_k h2_k (j tau_k^3 / 6) = -j d,    d = -sum_k h2_k tau_k^3 / 3

    Half the span for a quadratic; zero for a cubic (which fits ``tau^3`` exactly).
    """
    tau = -step_s * np.arange(n - 1, -1, -1, dtype=np.float64)
    return float(-np.dot(fit_weights(n, step_s, degree)[2], tau**3) / 3.0)


def acceleration_response(n: int, step_s: float, degree: int, f_hz: float) -> tuple[float, float]:
    """Gain and delay (s) of the acceleration estimate for a sinusoid of ``f_hz``.

    The estimate of ``y = sin(omega t)`` is ``sum_k 2 h2_k exp(i omega tau_k)`` against the
    true ``-omega^2``::

        H(omega) = sum_k 2 h2_k exp(i omega tau_k) / (-omega^2),   delay = -arg(H) / omega
    """
    tau = -step_s * np.arange(n - 1, -1, -1, dtype=np.float64)
    omega = 2.0 * math.pi * f_hz
    H = np.sum(2.0 * fit_weights(n, step_s, degree)[2] * np.exp(1j * omega * tau)) / -(omega**2)
    return float(abs(H)), float(-np.angle(H) / omega)


def acceleration_noise_gain(n: int, step_s: float, degree: int) -> float:
    """``2 |h_2|`` (s^-2): the acceleration estimate's noise per unit of white pose noise."""
    return float(2.0 * np.linalg.norm(fit_weights(n, step_s, degree)[2]))


@dataclass(frozen=True)
class MotionLag:
    """The estimator's stated lags (s): the rate has none to first order; holding a fit's
    result between fits adds up to ``hold_s`` to every estimate."""

    angular_acceleration_s: float
    linear_acceleration_s: float
    hold_s: float

    @classmethod
    def of(cls, spans: MotionSpans) -> MotionLag:
        """The lags of the full fits of ``spans``."""
        return cls(
            acceleration_lag_s(
                spans.poses(spans.rotation_span_s), spans.step_s, spans.rotation_degree
            ),
            acceleration_lag_s(
                spans.poses(spans.position_span_s), spans.step_s, spans.position_degree
            ),
            spans.fit_interval_s,
        )


class MotionEstimator:
    """Causal estimate of the sensor's motion from its poses (see the module docstring).

    Poses are kept in ring buffers; the fits run once every ``fit_interval_s`` and their
    result is held in between (which adds up to that interval to the lag).

    Attributes
    ----------
    w, alpha : ndarray, shape (3,)
        Angular rate (rad/s) and acceleration (rad/s^2) in sensor axes, at the pose of the
        last fit; zero until the orientation fit has its poses.
    a : ndarray, shape (3,)
        Linear acceleration of the sensor origin in sensor axes (m/s^2); zero until the
        position fit has its poses.
    t_s : float
        Time of the pose the estimates are for (the last fit's newest pose); NaN before.
    """

    def __init__(self, spans: MotionSpans | None = None) -> None:
        self.spans = spans or MotionSpans()
        s = self.spans
        self._capacity = s.poses(max(s.rotation_span_s, s.position_span_s)) + 2
        self._t = np.zeros(self._capacity)
        self._R = np.zeros((self._capacity, 3, 3))
        self._p = np.zeros((self._capacity, 3))
        self.reset()

    @property
    def valid(self) -> bool:
        """Both fits spanned their full length of poses since the start or the last gap."""
        return self._rotation_ok and self._position_ok

    def reset(self) -> None:
        """Forget every pose (the motion is zero and not valid until the fits refill)."""
        #: Fits run so far (a consumer's cue that the estimates changed).
        self.fits = 0
        self._n = 0  # poses kept
        self._head = 0  # next slot of the ring
        self._next_fit_s = -math.inf
        self.t_s = math.nan
        self.w = np.zeros(3)
        self.alpha = np.zeros(3)
        self.a = np.zeros(3)
        self._rotation_ok = self._position_ok = False

    def update(self, t_s: float, R: FloatArray, p: FloatArray) -> None:
        """Take the pose ``(R_P_S, p_P_S)`` at ``t_s`` (s, ascending).

        Only one pose every ``step_s`` is kept. A pose more than :data:`MAX_POSE_GAP_S`
        after the last kept one (a gap in the pose stream) starts the fits again: a
        polynomial through the gap would differentiate whatever the gap hid.
        """
        s = self.spans
        if self._n:
            dt = t_s - self._t[(self._head - 1) % self._capacity]
            if dt < s.step_s * (1.0 - 1e-6):
                return
            if dt > max(MAX_POSE_GAP_S, 2.0 * s.step_s):
                self.reset()
        i = self._head
        self._t[i] = t_s
        self._R[i] = R
        self._p[i] = p
        self._head = (i + 1) % self._capacity
        self._n = min(self._n + 1, self._capacity)
        if t_s >= self._next_fit_s:
            self._next_fit_s = t_s + s.fit_interval_s * (1.0 - 1e-6)
            self._fit(t_s)

    def _recent(self, span_s: float, t_s: float) -> NDArray[np.int64]:
        """Ring indices of the kept poses within ``span_s`` before ``t_s``, oldest first."""
        order = (self._head - self._n + np.arange(self._n)) % self._capacity
        return order[self._t[order] >= t_s - span_s - 1e-9]

    def _fit(self, t_s: float) -> None:
        s = self.spans
        self.fits += 1
        self.t_s = t_s
        R_new = self._R[(self._head - 1) % self._capacity]
        rot = self._recent(s.rotation_span_s, t_s)
        if rot.size >= MIN_ROTATION_POSES:
            phi = _log_small(R_new.T @ self._R[rot])  # R_new^T R_k, stacked
            c = _polynomial(self._t[rot] - t_s, phi, s.rotation_degree)
            self.w, self.alpha = c[1], 2.0 * c[2]
            self._rotation_ok = t_s - self._t[rot[0]] >= s.rotation_span_s - 2.0 * s.step_s
        pos = self._recent(s.position_span_s, t_s)
        if pos.size >= MIN_POSITION_POSES:
            c = _polynomial(self._t[pos] - t_s, self._p[pos], s.position_degree)
            self.a = R_new.T @ (2.0 * c[2])
            self._position_ok = t_s - self._t[pos[0]] >= s.position_span_s - 2.0 * s.step_s


def _log_small(R: FloatArray) -> FloatArray:
    """``log`` of rotations (N, 3, 3) by less than pi/2 (the fits' spans turn the sensor
    far less): ``v = vee(R - R^T) / 2 = sin(theta) u``, ``theta = atan2(|v|, (tr R - 1) / 2)``,
    ``phi = theta u``. Cheaper than the general :func:`~ftbridge.estimator.frames.log_so3`
    and accurate at small angles."""
    v = 0.5 * np.stack(
        [R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1
    )
    sin = np.linalg.norm(v, axis=1)
    cos = 0.5 * (R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2] - 1.0)
    theta = np.arctan2(sin, cos)
    # theta / sin(theta) -> 1 as theta -> 0
    scale = np.where(sin > 1e-12, theta / np.maximum(sin, 1e-300), 1.0)
    return np.asarray(v * scale[:, None])


def _polynomial(tau: FloatArray, y: FloatArray, degree: int) -> FloatArray:
    """Least-squares ``y = sum_i c_i tau^i`` up to ``degree``; ``c`` of shape (degree + 1, m).

    By the normal equations on ``tau`` scaled to its span (well conditioned for the
    degrees used)."""
    scale = max(float(-tau[0]), 1e-9)
    A = np.vander(tau / scale, degree + 1, increasing=True)
    c = np.linalg.solve(A.T @ A, A.T @ y)
    return np.asarray(c / np.vander([scale], degree + 1, increasing=True).T)
