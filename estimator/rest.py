"""Whether the sensor has been at rest: the condition the calibration's bound holds under.

The per-sample bound of :mod:`ftbridge.estimator.uncertainty` is the gravity calibration's
part of the error. While the sensor moves, the payload's inertial wrench adds an error it
does not cover (the inertial compensation's motion estimate lags and has noise; without
the compensation the whole inertial load is left in), so the bound is published only at
rest. At rest means: every pose kept over the last ``span_s`` (one every ``step_s``) lies
within ``rotation_tol_deg`` and ``translation_tol_m`` of the newest::

    angle(R_k^T R_now) <= rotation_tol   and   |p_k - p_now| <= translation_tol   for all k

``span_s`` is at least the compensated filter's settling time, whose state carries the
motion's error that long after a stop. The defaults sit above the pose's noise at rest: on
the virtual paper cell (tracker at 250 Hz, sensor pose through ``A_T_S``) the largest
deviation over 0.6 s of a still sensor is 0.016 deg / 0.26 mm in the median, 0.024 deg /
0.40 mm at the 99th percentile. A motion gets through only while it stays that small: a
start from rest at 1 m/s^2 leaves 0.6 mm after 35 ms, so it is seen within that plus
``step_s``; a steady slow motion (no inertial load, but no rest either) goes unbounded.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class RestDetector:
    """Causal at-rest test on the pose stream (the decision is refreshed every ``step_s``).

    Parameters
    ----------
    span_s : float
        How long the poses must have stayed put (s).
    step_s : float
        Spacing of the kept poses (s).
    rotation_tol_deg, translation_tol_m : float
    """

    def __init__(
        self,
        span_s: float,
        step_s: float = 0.01,
        rotation_tol_deg: float = 0.04,
        translation_tol_m: float = 0.6e-3,
    ) -> None:
        if not (span_s > 0.0 and step_s > 0.0):
            raise ValueError(f"span_s and step_s must be positive, got {span_s}, {step_s}")
        self._n = max(2, math.ceil(span_s / step_s) + 1)
        self._step = step_s
        # angle <= tol  <=>  trace(R_k^T R) = 1 + 2 cos(angle) >= 1 + 2 cos(tol)
        self._min_trace = 1.0 + 2.0 * math.cos(math.radians(rotation_tol_deg))
        self._tol_m = translation_tol_m
        self._R = np.zeros((self._n, 3, 3))
        self._p = np.zeros((self._n, 3))
        self.reset()

    def reset(self) -> None:
        """Forget the poses (not at rest until ``span_s`` of them are kept again)."""
        self._kept = 0
        self._head = 0
        self._next_s = -math.inf
        self._at_rest = False

    def update(self, t_s: float, R: FloatArray, p: FloatArray) -> bool:
        """Take the pose of time ``t_s`` (ascending); True while at rest."""
        if t_s < self._next_s:
            return self._at_rest
        self._next_s = t_s + self._step
        self._R[self._head] = R
        self._p[self._head] = p
        self._head = (self._head + 1) % self._n
        self._kept = min(self._kept + 1, self._n)
        if self._kept < self._n:
            self._at_rest = False
            return False
        # trace(R_k^T R) = sum of the elementwise product
        traces = np.einsum("kij,ij->k", self._R, R)
        moved = np.linalg.norm(self._p - p, axis=1)
        self._at_rest = bool(traces.min() >= self._min_trace and moved.max() <= self._tol_m)
        return self._at_rest
