"""Whether the sensor has been at rest: the condition the calibration's bound holds under.

The per-sample bound of :mod:`ftbridge.estimator.uncertainty` is the gravity calibration's
part of the error. While the sensor moves, the payload's inertial wrench adds an error it
does not cover (the inertial compensation's motion estimate lags and has noise; without
the compensation the whole inertial load is left in), and the compensated filter's state
carries that error on after the stop; so the bound is published only at rest. At rest
means both cues have been quiet for ``span_s``:

- the pose: every pose kept over the last ``span_s`` (one every ``step_s``) lies within
  ``rotation_deg`` and ``translation_m`` of the newest, and each was measured (a held,
  stale pose restarts the test)::

      angle(R_k^T R_now) <= rotation_deg   and   |p_k - p_now| <= translation_m   for all k

- the F/T stream: the 10 ms exponential mean ``e`` of the residual ``r = w_unfiltered -
  w_filtered`` of the compensated wrench stays within ``force_N`` and ``torque_Nm`` on
  every channel (``e_k = e_{k-1} + a (r_k - e_{k-1})``, ``a = 1 / (rate * 10 ms)``). The
  inertial load of a starting move shows in the unfiltered wrench at once, before the pose
  has moved measurably (a minimum-jerk move leaves the tracker's noise only after 50-60
  ms); at rest ``r`` is the sensor's noise.

The figures below are measured on the virtual paper cell (seed 3, the program's moves at
40-94 s, the pipeline with the identified calibration; the true error from a twin world
without sensor or tracker noise, judged against 3 sigma of the bound):

- ``span_s`` defaults to the compensated filter's settling time within 0.1 % of a step
  (:func:`~ftbridge.estimator.kalman.settling_time_within`; 1.93 s with the paper's
  filter): the moves leave errors of a few N in the filter's state, the bound is a few
  mN. After a stop the share of bounds the true error exceeds was 100 % at 0.5-0.75 s,
  35 % at 1.5-1.75 s, 6 % at 2.0-2.25 s and none later; the former span, the 2 % settling
  time (0.59 s), published the bound from 0.6 s on.
- The pose thresholds sit above the pose's noise at rest: the largest deviation over 0.6 s
  of a still sensor (tracker at 250 Hz, sensor pose through ``A_T_S``) is 0.016 deg /
  0.26 mm in the median, 0.024 deg / 0.40 mm at the 99th percentile.
- The F/T thresholds: ``r`` at rest (from 2.5 s after a stop) has 0.29-0.30 N / 0.029-0.030
  N*m per sample, its 10 ms mean 0.056-0.064 N / 0.0060-0.0067 N*m; 0.3 N / 0.03 N*m is
  4.5-5 of those, and the mean reached 0.8 of them at most over the 17 s at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ftbridge.estimator.kalman import FilterParams, settling_time_within

FloatArray = NDArray[np.float64]

#: The share of a step the filter's state may still carry when the span has passed.
SPAN_BAND = 1e-3
#: Time constant of the F/T cue's mean of the residual (s).
FT_MEAN_S = 0.01


@dataclass(frozen=True)
class RestSettings:
    """The thresholds of :class:`RestDetector` (``[control]`` ``rest_*``; see the module)."""

    #: How long both cues must have been quiet (s); None: the filter's settling time
    #: within :data:`SPAN_BAND`.
    span_s: float | None = None
    rotation_deg: float = 0.04
    translation_m: float = 0.6e-3
    force_N: float = 0.3
    torque_Nm: float = 0.03

    def __post_init__(self) -> None:
        values = {
            "rotation_deg": self.rotation_deg,
            "translation_m": self.translation_m,
            "force_N": self.force_N,
            "torque_Nm": self.torque_Nm,
        }
        if self.span_s is not None:
            values["span_s"] = self.span_s
        for key, value in values.items():
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"rest_{key} must be a positive number, got {value!r}")


class RestDetector:
    """Causal at-rest test on the pose and the compensated wrench (see the module).

    Parameters
    ----------
    settings : RestSettings
    filter_params : FilterParams
        The compensated wrench's filter (its rate, and its settling time for the span).
    step_s : float
        Spacing of the kept poses (s); the pose test is refreshed this often.
    """

    def __init__(
        self, settings: RestSettings, filter_params: FilterParams, step_s: float = 0.01
    ) -> None:
        span_s = settings.span_s
        if span_s is None:
            span_s = settling_time_within(filter_params, SPAN_BAND)
        if not step_s > 0.0:
            raise ValueError(f"step_s must be positive, got {step_s}")
        self.span_s = span_s
        self._n = max(2, math.ceil(span_s / step_s) + 1)
        self._step = step_s
        # angle <= tol  <=>  trace(R_k^T R) = 1 + 2 cos(angle) >= 1 + 2 cos(tol)
        self._min_trace = 1.0 + 2.0 * math.cos(math.radians(settings.rotation_deg))
        self._tol_m = settings.translation_m
        self._band = np.array([settings.force_N] * 3 + [settings.torque_Nm] * 3)
        self._a = min(1.0, 1.0 / (filter_params.rate_hz * FT_MEAN_S))
        self._R = np.zeros((self._n, 3, 3))
        self._p = np.zeros((self._n, 3))
        self._mean = np.zeros(6)
        self.reset()

    def reset(self) -> None:
        """Forget the poses and the F/T cue (not at rest until ``span_s`` has passed)."""
        self._kept = 0
        self._head = 0
        self._next_s = -math.inf
        self._still = False
        self._mean[:] = 0.0
        self._loud_s = math.inf  # no F/T sample seen: not quiet

    def update(self, t_s: float, R: FloatArray, p: FloatArray, residual: FloatArray | None) -> bool:
        """Take the sample of time ``t_s`` (ascending); True while at rest.

        ``residual`` is the unfiltered minus the filtered compensated wrench (6,); None when
        the pose is not measured (held while stale): that is no rest, and the test starts
        again.
        """
        if residual is None:
            self.reset()
            return False
        self._mean += self._a * (residual - self._mean)
        if self._loud_s == math.inf or bool((np.abs(self._mean) > self._band).any()):
            self._loud_s = t_s
        if t_s >= self._next_s:
            self._still = self._pose_still(t_s, R, p)
        return self._still and t_s - self._loud_s >= self.span_s

    def _pose_still(self, t_s: float, R: FloatArray, p: FloatArray) -> bool:
        self._next_s = t_s + self._step
        self._R[self._head] = R
        self._p[self._head] = p
        self._head = (self._head + 1) % self._n
        self._kept = min(self._kept + 1, self._n)
        if self._kept < self._n:
            return False
        # trace(R_k^T R) = sum of the elementwise product
        traces = np.einsum("kij,ij->k", self._R, R)
        moved = np.linalg.norm(self._p - p, axis=1)
        return bool(traces.min() >= self._min_trace and moved.max() <= self._tol_m)
