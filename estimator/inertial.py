"""The payload's inertial wrench on the sensor (Newton-Euler), and its inertia from motion.

Sign convention: the sensor reads the wrench the payload exerts on it (the reaction to what
it exerts on the payload). The payload (mass ``m``, centre of gravity ``c`` and inertia
``I_c`` about ``c``, sensor axes) moves rigidly with the sensor, whose origin accelerates by
``a`` and turns at ``w``, ``alpha`` (sensor axes, against an inertial frame). Newton and
Euler on the payload, with ``(F, M)`` the reading at the sensor origin::

    m a_c = m g - F,                    a_c = a + alpha x c + w x (w x c)
    I_c alpha + w x (I_c w) = -(M - c x F)        (moment about c of the sensor on it)

so the reading is the gravity load of :mod:`ftbridge.estimator.payload` plus::

    F_in = -m a_c
    M_in = c x F_in - I_c alpha - w x (I_c w)

(:func:`inertial_wrench`): the negative of the payload's rate of change of momentum and of
angular momentum about the sensor origin. Online compensation subtracts it with the gravity
load. ``M_in`` is linear in the six parameters of ``I_c`` (:func:`inertia_regressor`), which
:func:`fit_inertia` solves for by least squares from motion data.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.autocorrelation import autocorrelation_time
from ftbridge.estimator.frames import skew
from ftbridge.estimator.motion import MotionEstimator, MotionSpans

FloatArray = NDArray[np.float64]

#: Order of the six inertia parameters: ``(Ixx, Iyy, Izz, Ixy, Ixz, Iyz)``.
INERTIA_PARAMETERS = ("Ixx", "Iyy", "Izz", "Ixy", "Ixz", "Iyz")


#: The inertia's systematic error, relative, beside the residual's scatter (fit_inertia).
SYSTEMATIC_FRACTION = 0.003


def inertia_matrix(theta: ArrayLike) -> FloatArray:
    """The symmetric tensor of ``(Ixx, Iyy, Izz, Ixy, Ixz, Iyz)``."""
    xx, yy, zz, xy, xz, yz = np.asarray(theta, dtype=np.float64).tolist()
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def inertial_wrench(
    mass_kg: float,
    cog_m: ArrayLike,
    inertia_kgm2: ArrayLike,
    w: ArrayLike,
    alpha: ArrayLike,
    a: ArrayLike,
) -> FloatArray:
    """The inertial part of the sensor's reading (module docstring), sensor frame.

    Parameters
    ----------
    mass_kg : float
    cog_m : array_like, shape (3,)
        Centre of gravity in sensor axes (m).
    inertia_kgm2 : array_like, shape (3, 3)
        Inertia about the centre of gravity, sensor axes.
    w, alpha, a : array_like, shape (..., 3)
        Angular rate, angular acceleration, acceleration of the sensor origin (sensor axes).

    Returns
    -------
    ndarray, shape (..., 6)
        ``(F_in, M_in)``: ``-m a_c`` and ``c x F_in - I_c alpha - w x (I_c w)``.
    """
    c = np.asarray(cog_m, dtype=np.float64)
    J = np.asarray(inertia_kgm2, dtype=np.float64)
    w, alpha, a = (np.asarray(x, dtype=np.float64) for x in (w, alpha, a))
    a_c = a + _cross(alpha, c) + _cross(w, _cross(w, c))
    F = -mass_kg * a_c
    M = _cross(c, F) - alpha @ J.T - _cross(w, w @ J.T)
    return np.asarray(np.concatenate([F, M], axis=-1))


def _cross(u: FloatArray, v: FloatArray) -> FloatArray:
    """``u x v`` over the last axis, broadcast (``np.cross`` costs several microseconds
    more per call on 3-vectors, and this runs online)."""
    u0, u1, u2 = u[..., 0], u[..., 1], u[..., 2]
    v0, v1, v2 = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0], axis=-1)


def inertia_regressor(w: ArrayLike, alpha: ArrayLike) -> FloatArray:
    """``Y`` (N, 3, 6) with ``I_c alpha + w x (I_c w) = Y theta`` for the parameters
    :data:`INERTIA_PARAMETERS`: column ``j`` is the expression at the tensor of parameter
    ``j`` alone."""
    w = np.atleast_2d(np.asarray(w, dtype=np.float64))
    alpha = np.atleast_2d(np.asarray(alpha, dtype=np.float64))
    columns = []
    for j in range(6):
        E = inertia_matrix(np.eye(6)[j])
        columns.append(alpha @ E.T + _cross(w, w @ E.T))
    return np.stack(columns, axis=2)


@dataclass(frozen=True)
class InertiaFit:
    """The inertia from motion data, with what says whether to trust it.

    Attributes
    ----------
    inertia_kgm2 : ndarray, shape (3, 3)
        About the centre of gravity, sensor axes.
    std_errors : ndarray, shape (6,)
        One-sigma errors of :data:`INERTIA_PARAMETERS` (from the residual's scatter and
        its autocorrelation, see :func:`fit_inertia`).
    principal_kgm2 : ndarray, shape (3,)
        Principal moments, ascending.
    torque_rms_before, torque_rms_after : float
        RMS of the torque residual without and with the inertia's terms (N*m).
    samples : int
    implausible : str or None
        Why the tensor is not a rigid body's (not positive definite, or a principal moment
        above the sum of the other two), or too uncertain to use (:func:`too_uncertain`),
        or None.
    covariance : ndarray, shape (6, 6)
        Of :data:`INERTIA_PARAMETERS`.
    autocorrelation_time : ndarray, shape (3,)
        Integrated autocorrelation time of each torque channel's residual (samples).
    """

    inertia_kgm2: FloatArray
    std_errors: FloatArray
    principal_kgm2: FloatArray
    torque_rms_before: float
    torque_rms_after: float
    samples: int
    implausible: str | None
    covariance: FloatArray = field(default_factory=lambda: np.zeros((6, 6)))
    autocorrelation_time: FloatArray = field(default_factory=lambda: np.ones(3))

    def to_dict(self) -> dict[str, object]:
        """JSON form for reports."""
        return {
            "inertia_kgm2": self.inertia_kgm2.tolist(),
            "std_errors": dict(zip(INERTIA_PARAMETERS, self.std_errors.tolist(), strict=True)),
            "principal_kgm2": self.principal_kgm2.tolist(),
            "torque_rms_before_Nm": self.torque_rms_before,
            "torque_rms_after_Nm": self.torque_rms_after,
            "samples": self.samples,
            "implausible": self.implausible,
            "autocorrelation_time_samples": self.autocorrelation_time.tolist(),
        }


def plausibility(J: FloatArray, tolerance: float = 0.0) -> str | None:
    """Why ``J`` cannot be a rigid body's inertia about its centre of gravity, or None.

    A rigid body's principal moments are positive and each at most the sum of the other
    two, the triangle inequalities: in principal axes
    ``I_yy + I_zz = integral (2 x^2 + y^2 + z^2) dm >= integral (y^2 + z^2) dm = I_xx``.
    ``tolerance`` (kg*m^2) allows for the fit's error.
    """
    moments = np.linalg.eigvalsh(0.5 * (J + J.T))
    if moments[0] + tolerance <= 0.0:
        return f"not positive definite: principal moments {np.round(moments, 4).tolist()} kg*m^2"
    if moments[2] > moments[0] + moments[1] + tolerance:
        return (
            f"principal moments {np.round(moments, 4).tolist()} kg*m^2 break the triangle "
            "inequality (the largest exceeds the sum of the other two)"
        )
    return None


#: Largest standard error of an inertia parameter, as a fraction of the mean principal
#: moment, for the fit to be used: beyond it the motion did not excite the inertia enough
#: to tell it from the noise (a fit of 0.03 kg*m^2 +- 0.007 on a 0.25 kg*m^2 payload).
MAX_RELATIVE_STD = 0.2


def too_uncertain(J: FloatArray, std: FloatArray) -> str | None:
    """Why the fit ``J`` with standard errors ``std`` is too uncertain to use, or None.

    Used when ``max(std) <= MAX_RELATIVE_STD * trace(J) / 3`` (the mean principal moment).
    """
    mean_moment = float(np.trace(J)) / 3.0
    largest = float(np.max(std))
    if mean_moment <= 0.0 or largest > MAX_RELATIVE_STD * mean_moment:
        return (
            f"too uncertain: a standard error of {largest:.4f} kg*m^2 against a mean principal "
            f"moment of {mean_moment:.4f} kg*m^2 (at most {MAX_RELATIVE_STD:.0%}); the moves "
            "did not excite the inertia enough (calibrate's excitation does)"
        )
    return None


def fit_inertia(
    residual: ArrayLike,
    mass_kg: float,
    cog_m: ArrayLike,
    w: ArrayLike,
    alpha: ArrayLike,
    a: ArrayLike,
    gravity_force_N: ArrayLike | None = None,
) -> InertiaFit:
    """Least squares of the inertia from the wrench gravity compensation left in.

    With ``r = (r_F, r_M)`` the gravity-compensated wrench of a free motion (no contact)::

        r_M - c x F_in = -(I_c alpha + w x (I_c w)) = -Y theta,   F_in = -m a_c

    stacked over the samples and solved for ``theta`` (the force carries no inertia).

    With ``gravity_force_N`` (the gravity load ``F_G = R^T g`` at each sample) the static
    fit's errors of the centre of gravity and the torque offsets are fitted beside the
    inertia: they leave ``dc x F_G + dM0`` in ``r_M``, which follows the orientation, and a
    swing's angular acceleration follows its orientation too (``alpha = -omega^2 theta``
    for a sine), so without them a 0.05 mm error of ``c`` under 176 N moves the inertia by
    ``|dc| G / omega^2``, 2e-3 kg*m^2 at 2 rad/s. The columns are ``[Y, S(F_G), -I]`` for
    ``(theta, dc, dM0)`` (``dc x F = -S(F) dc``, with the target's sign flipped).

    Standard errors. The residual is not white: the sensor's noise is filtered (the
    Kalman filter, the sensor's own) and the pose derivatives are smoothed, so successive
    samples share their errors, and the white formula is several times too small. Each
    torque channel's residual gets its integrated autocorrelation time ``tau_c``
    (:func:`~ftbridge.estimator.autocorrelation.autocorrelation_time`, the drift fit's) and
    its variance ``s_c^2``; the covariance is the least-squares sandwich with those::

        cov = (X^T X)^-1 (sum_c s_c^2 tau_c X_c^T X_c) (X^T X)^-1

    (``X_c`` the rows of channel ``c``), exact when the regressors are smooth over the
    residual's correlation time (the motion against tens of milliseconds). A systematic
    part the scatter does not show is added, ``(k theta_j)^2`` on the diagonal with ``k =``
    :data:`SYSTEMATIC_FRACTION`: on ``calibrate``'s excitation of the virtual cell the
    moments came out low by 0.12-0.27 % in the mean of 20 seeds (0.6-1.2 of the errors
    without it; ``bench/excitation_accuracy.py``), of which the regressor's own noise,
    which shrinks a least-squares slope by ``var(noise) / var(alpha)``, explains 0.06 %.

    Parameters
    ----------
    residual : array_like, shape (N, 6)
    mass_kg, cog_m
        From the static identification (``weight / g``, ``x_cog``).
    w, alpha, a : array_like, shape (N, 3)
        The sensor's motion at the samples (sensor axes).
    gravity_force_N : array_like, shape (N, 3), optional
        ``F_G`` at the samples: fit the centre of gravity's and the offsets' errors too.

    Raises
    ------
    ValueError
        For fewer than 6 samples or a motion that does not excite every parameter.
    """
    r = np.asarray(residual, dtype=np.float64)
    if r.ndim != 2 or r.shape[1] != 6 or r.shape[0] < 6:
        raise ValueError(f"need a residual of shape (N >= 6, 6), got {r.shape}")
    n = r.shape[0]
    zero = np.zeros((3, 3))
    F_in = inertial_wrench(mass_kg, cog_m, zero, w, alpha, a)
    target = -(r[:, 3:] - F_in[:, 3:])  # = Y theta (+ S(F_G) dc - dM0)
    X = inertia_regressor(w, alpha)
    if gravity_force_N is not None:
        F_G = np.asarray(gravity_force_N, dtype=np.float64).reshape(n, 3)
        X = np.concatenate([X, skew(F_G), np.broadcast_to(-np.eye(3), (n, 3, 3))], axis=2)
    p = X.shape[2]
    Y = X.reshape(-1, p)
    y = target.reshape(-1)
    scale = np.linalg.norm(Y, axis=0)
    if np.any(scale[:6] == 0.0):
        raise ValueError("the motion does not excite every inertia parameter")
    Yn = Y / scale
    if np.linalg.cond(Yn) > 1e6:
        raise ValueError("the motion does not excite every inertia parameter independently")
    beta_n, *_ = np.linalg.lstsq(Yn, y, rcond=None)
    e = (y - Yn @ beta_n).reshape(n, 3)
    tau = np.array([autocorrelation_time(e[:, c], fitted=p) for c in range(3)])
    dof = max(n - p, 1)
    s2 = np.sum(e**2, axis=0) / dof  # per channel
    Xn = X / scale
    inner = np.einsum("c,nci,ncj->ij", s2 * tau, Xn, Xn)
    bread = np.linalg.inv(Yn.T @ Yn)
    cov = (bread @ inner @ bread / np.outer(scale, scale))[:6, :6]
    theta = beta_n[:6] / scale[:6]
    cov = cov + np.diag((SYSTEMATIC_FRACTION * theta) ** 2)
    J = inertia_matrix(theta)
    std = np.sqrt(np.diag(cov))
    return InertiaFit(
        inertia_kgm2=J,
        std_errors=std,
        principal_kgm2=np.asarray(np.linalg.eigvalsh(J), dtype=np.float64),
        torque_rms_before=float(np.sqrt(np.mean(np.sum(r[:, 3:] ** 2, axis=1)))),
        torque_rms_after=float(np.sqrt(np.mean(np.sum(e**2, axis=1)))),
        samples=n,
        implausible=(plausibility(J, tolerance=3.0 * float(np.max(std))) or too_uncertain(J, std)),
        covariance=cov,
        autocorrelation_time=tau,
    )


class InertialCompensator:
    """The payload's inertial wrench online, from the pose stream (causal).

    Each sample's pose goes to a :class:`~ftbridge.estimator.motion.MotionEstimator`; the
    wrench of :func:`inertial_wrench` is recomputed when the estimator refits (every
    ``fit_interval_s``) and held in between, so a sample costs a comparison of times.

    Parameters
    ----------
    mass_kg : float
    cog_m : array_like, shape (3,)
    inertia_kgm2 : array_like, shape (3, 3)
        About the centre of gravity, sensor axes.
    spans : MotionSpans, optional
    """

    def __init__(
        self,
        mass_kg: float,
        cog_m: ArrayLike,
        inertia_kgm2: ArrayLike,
        spans: MotionSpans | None = None,
    ) -> None:
        self._mass = float(mass_kg)
        self._c = np.asarray(cog_m, dtype=np.float64)
        self._J = np.asarray(inertia_kgm2, dtype=np.float64)
        self.motion = MotionEstimator(spans)
        self._fits = -1
        self._wrench = np.zeros(6)

    @property
    def valid(self) -> bool:
        """The motion estimate has its full fits (see ``MotionEstimator.valid``)."""
        return self.motion.valid

    def reset(self) -> None:
        """Forget the motion (after a calibration change, or a change of pose source)."""
        self.motion.reset()
        # the estimator counts its fits from 0 again: recompute at its next fit, not when
        # the count reaches the old one
        self._fits = -1
        self._wrench = np.zeros(6)

    def wrench(self, t_s: float, R_P_S: FloatArray, p_P_S: FloatArray) -> FloatArray:
        """The inertial wrench to subtract at the sample of time ``t_s`` with this pose."""
        m = self.motion
        m.update(t_s, R_P_S, p_P_S)
        if m.fits != self._fits:
            self._fits = m.fits
            self._wrench = inertial_wrench(self._mass, self._c, self._J, m.w, m.alpha, m.a)
        return self._wrench
