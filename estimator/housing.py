"""The T-Mac pre-calibration: ``A_T_S`` from reference points on the sensor housing.

The paper calibrates the T-Mac -> sensor transform "beforehand with the laser tracker and a
target ball". A ball (an SMR) seated in a nest at reference point ``i`` of the housing, whose
centre ``s_i`` is known in the sensor frame from the housing's geometry, is measured by the
tracker in stationary mode (``p_i``, tracker frame) while the T-Mac pose ``A_LT_T,i`` is
measured at the same instant. In the T-Mac frame::

    q_i = A_LT_T,i^-1 p_i = R s_i + t          (A_T_S = (R, t))

``(R, t)`` is the least-squares fit (Kabsch/Horn, by SVD). Its covariance comes from the
residuals: with ``R = exp(w) R0``, ``t = t0 + dt`` the model moves by
``J_i = [-[R0 s_i]x, I]`` per point, so ``cov(w, dt) = s^2 (J^T J)^-1`` with
``s^2 = sum |e_i|^2 / (3 n - 6)``.

Because ``s^2`` is estimated, the normalised error of the fit against a known truth,
``e^T cov^-1 e``, follows ``6 F(6, 3 n - 6)`` (to first order, for independent noise of one
size per point and axis), not chi-square(6): for the eight default points its 99.9 % point is
38.1, where chi-square(6)'s is 22.5.

Reference geometry
------------------
The ATI Omega160 is a cylinder with a tool-side face (the tool adapter plate) and a mounting
face (robot side). ATI's drawing gives its outside diameter and height; this module's
defaults, 156.5 mm and 55.9 mm, are the catalogue values as recalled, *not checked against
the drawing here* (no copy of it was at hand): they are configurable (``[calibrate]
housing_*``), and the points are only as good as the numbers and the nests. Sensor frame as
ATI defines it for the default: origin at the centre of the tool-side face, ``z`` out of
that face (the tool side), ``x``/``y`` in it. Points (ball centres):

- four on the tool-side face at radius ``face_point_radius`` (azimuth 0, 90, 180, 270 deg),
  ``nest_height`` above it;
- four on the side wall at half height (azimuth 45, 135, 225, 315 deg), ``nest_height``
  out from it.

``nest_height`` is the ball centre's distance from the surface its nest sits on (19.05 mm
for a 1.5 in ball in a flat nest). Points on two faces keep the fit well conditioned about
every axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.frames import invert, make_transform

FloatArray = NDArray[np.float64]

#: Omega160 outside diameter and height (m): ATI catalogue values, unverified here.
OMEGA160_DIAMETER_M = 0.1565
OMEGA160_HEIGHT_M = 0.0559
#: Ball centre above its nest's surface for a 1.5 in SMR in a flat nest (m).
SMR_15_NEST_HEIGHT_M = 0.01905


@dataclass(frozen=True)
class HousingGeometry:
    """The housing's reference points (see the module docstring); metres."""

    diameter_m: float = OMEGA160_DIAMETER_M
    height_m: float = OMEGA160_HEIGHT_M
    nest_height_m: float = SMR_15_NEST_HEIGHT_M
    face_point_radius_m: float = 0.06

    def __post_init__(self) -> None:
        for name in ("diameter_m", "height_m", "nest_height_m", "face_point_radius_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive, got {value!r}")
        if self.face_point_radius_m >= self.diameter_m / 2:
            raise ValueError("face_point_radius_m must lie within the face (< diameter / 2)")

    def points(self) -> tuple[tuple[str, FloatArray], ...]:
        """``(label, s_i)`` of every reference point, sensor frame."""
        made: list[tuple[str, FloatArray]] = []
        r, h = self.face_point_radius_m, self.nest_height_m
        for deg in (0, 90, 180, 270):
            a = math.radians(deg)
            made.append((f"face-{deg:03d}", np.array([r * math.cos(a), r * math.sin(a), h])))
        rs, z = self.diameter_m / 2 + h, -self.height_m / 2
        for deg in (45, 135, 225, 315):
            a = math.radians(deg)
            made.append((f"side-{deg:03d}", np.array([rs * math.cos(a), rs * math.sin(a), z])))
        return tuple(made)


@dataclass(frozen=True)
class HousingFit:
    """The fitted ``A_T_S`` and its uncertainty.

    Attributes
    ----------
    A_T_S : ndarray (4, 4)
    covariance : ndarray (6, 6)
        Of ``(w, dt)``: rotation vector (rad, T-Mac frame) and translation (m).
    residuals_m : ndarray (n, 3)
        ``q_i - (R s_i + t)``.
    """

    A_T_S: FloatArray
    covariance: FloatArray
    residuals_m: FloatArray

    @property
    def rotation_std_deg(self) -> FloatArray:
        """One-sigma of the rotation about each T-Mac axis, degrees."""
        return np.asarray(np.degrees(np.sqrt(np.diag(self.covariance)[:3])))

    @property
    def translation_std_mm(self) -> FloatArray:
        """One-sigma of the translation along each T-Mac axis, millimetres."""
        return np.asarray(np.sqrt(np.diag(self.covariance)[3:]) * 1e3)

    @property
    def rms_mm(self) -> float:
        """Root mean square of the residuals' lengths, millimetres."""
        return float(np.sqrt(np.mean(np.sum(self.residuals_m**2, axis=1))) * 1e3)


def skew(v: FloatArray) -> FloatArray:
    """``[v]x``, the cross-product matrix."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def points_in_tmac(points_LT: ArrayLike, A_LT_T: ArrayLike) -> FloatArray:
    """``q_i = A_LT_T,i^-1 p_i``: each measured point in the T-Mac frame of its instant."""
    p = np.asarray(points_LT, dtype=np.float64)
    A = np.asarray(A_LT_T, dtype=np.float64)
    return np.stack([(invert(Ai) @ np.append(pi, 1.0))[:3] for pi, Ai in zip(p, A, strict=True)])


def fit_tmac_to_sensor(s: ArrayLike, q: ArrayLike) -> HousingFit:
    """Fit ``q_i = R s_i + t`` (see the module docstring).

    Parameters
    ----------
    s : array_like (n, 3)
        Reference points in the sensor frame.
    q : array_like (n, 3)
        The same points measured, in the T-Mac frame.

    Raises
    ------
    EstimationError
        Fewer than three points, or points too close to a line to fix the rotation.
    """
    S = np.asarray(s, dtype=np.float64)
    Q = np.asarray(q, dtype=np.float64)
    n = len(S)
    if n < 3 or S.shape != Q.shape:
        raise EstimationError(f"the T-Mac fit needs three or more point pairs, got {n}")
    s_mean, q_mean = S.mean(axis=0), Q.mean(axis=0)
    # H = sum (s_i - s_mean)(q_i - q_mean)^T;  R = V diag(1, 1, det) U^T
    U, sv, Vt = np.linalg.svd((S - s_mean).T @ (Q - q_mean))
    if sv[1] < 1e-6 * max(sv[0], 1e-12):
        raise EstimationError("the reference points lie on a line: the rotation is not fixed")
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = q_mean - R @ s_mean
    residuals = Q - (S @ R.T + t)
    J = np.concatenate([np.concatenate([-skew(R @ si), np.eye(3)], axis=1) for si in S])
    dof = 3 * n - 6
    if dof <= 0:
        raise EstimationError("three points fix A_T_S but leave nothing to judge it by: add one")
    s2 = float(np.sum(residuals**2)) / dof
    covariance = s2 * np.linalg.inv(J.T @ J)
    return HousingFit(make_transform(R, t), covariance, residuals)
