"""The calibration's uncertainty carried to the compensated wrench at a pose.

The compensation (:mod:`ftbridge.estimator.compensator`) is, with ``F_G = R^T g`` and
``R = R_P_S``::

    F_ext = F_m - F0 - R^T g
    M_ext = M_m - M0 - x x (R^T g)

a function of the payload parameters ``p = (g, F0, x, M0)`` (12: gravity vector ``g = G u``
in the pose frame, force offsets, centre of gravity, torque offsets -- the order of
:attr:`~ftbridge.estimator.gravity.PayloadFit.covariance`). Its Jacobian at orientation R::

    J_w = [ -R^T          -I   0        0  ]       d F_ext / d p
          [ -S(x) R^T      0   S(F_G)  -I  ]       d M_ext / d p

(``-x x F_G = F_G x x``, so ``d/dx = S(F_G)``). With the parameter covariance ``Sigma``
the linearised covariance of the compensated wrench and its one-sigma bound are::

    C_w = J_w Sigma J_w^T,        sigma_w = sqrt(diag(C_w))

This is the part of the compensated wrench's error the calibration leaves; the sensor's
own noise (and what a filter does to it) comes on top. Effects beyond the paper's model
(``analyze``) carry no covariance here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import skew
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Parameters of the covariance, in order (three components each).
PARAMETERS = ("g_N", "F0_N", "cog_m", "M0_Nm")


def check_covariance(cov: ArrayLike, name: str = "covariance") -> FloatArray:
    """A (12, 12) parameter covariance, symmetrised; ValueError when it is not one.

    Raises
    ------
    ValueError
        Wrong shape, not finite, or a negative variance.
    """
    C = np.asarray(cov, dtype=np.float64)
    if C.shape != (12, 12) or not np.all(np.isfinite(C)):
        raise ValueError(f"{name} must be a finite 12 x 12 matrix, got shape {C.shape}")
    if np.any(np.diag(C) < 0.0):
        raise ValueError(f"{name} has a negative variance")
    scale = max(float(np.max(np.abs(C))), 1e-300)
    if np.max(np.abs(C - C.T)) > 1e-9 * scale:
        raise ValueError(f"{name} must be symmetric")
    return np.asarray(0.5 * (C + C.T), dtype=np.float64)


def covariance_from_std_errors(
    std_errors: dict[str, ArrayLike], payload: PayloadParams
) -> FloatArray:
    """A diagonal parameter covariance from standard errors alone (no correlations known).

    ``weight_N`` gives the variance of ``g`` along gravity (``g = G u``: ``var(g) = u
    var(G) u^T``, the direction held); ``F0_N``, ``cog_m``, ``M0_Nm`` their own. The
    bound then ignores correlations, which the joint fit's own covariance keeps.
    """
    C = np.zeros((12, 12))
    u = payload.gravity_dir
    C[0:3, 0:3] = float(np.asarray(std_errors["weight_N"])) ** 2 * np.outer(u, u)
    for block, key in ((1, "F0_N"), (2, "cog_m"), (3, "M0_Nm")):
        s = np.asarray(std_errors[key], dtype=np.float64)
        C[3 * block : 3 * block + 3, 3 * block : 3 * block + 3] = np.diag(s**2)
    return C


def compensation_jacobian(payload: PayloadParams, R_P_S: ArrayLike) -> FloatArray:
    """``J_w`` (6, 12): the compensated wrench's derivative w.r.t. ``(g, F0, x, M0)``."""
    R = np.asarray(R_P_S, dtype=np.float64)
    Rt = R.T
    F_G = Rt @ payload.gravity_vector
    J = np.zeros((6, 12))
    J[:3, 0:3] = -Rt
    J[:3, 3:6] = -np.eye(3)
    J[3:, 0:3] = -skew(payload.cog_m) @ Rt
    J[3:, 6:9] = skew(F_G)
    J[3:, 9:12] = -np.eye(3)
    return J


class CompensationUncertainty:
    """One-sigma bound of the compensated wrench from the payload's parameter covariance.

    Parameters
    ----------
    payload : PayloadParams
        The parameters the compensation uses (the linearisation point).
    covariance : array_like, shape (12, 12)
        Covariance of ``(g, F0, x, M0)``.
    """

    def __init__(self, payload: PayloadParams, covariance: ArrayLike) -> None:
        self._payload = payload
        self._cov = check_covariance(covariance)

    @property
    def covariance(self) -> FloatArray:
        """The parameter covariance (12, 12)."""
        return self._cov

    def wrench_covariance(self, R_P_S: ArrayLike) -> FloatArray:
        """``C_w = J_w Sigma J_w^T`` (6, 6) at the orientation ``R_P_S``."""
        J = compensation_jacobian(self._payload, R_P_S)
        return np.asarray(J @ self._cov @ J.T, dtype=np.float64)

    def sigma(self, R_P_S: ArrayLike) -> FloatArray:
        """``sigma_w`` (6,): force (N) then torque (N*m), sensor frame, sensor origin."""
        J = compensation_jacobian(self._payload, R_P_S)
        # diag(J S J^T) without the full product
        variance = np.einsum("ij,ij->i", J @ self._cov, J)
        return np.asarray(np.sqrt(np.maximum(variance, 0.0)), dtype=np.float64)


def tared_covariance(payload: PayloadParams, covariance: ArrayLike, R_P_S: ArrayLike) -> FloatArray:
    """The parameter covariance after a tare at the orientation ``R_P_S``.

    A tare sets the offsets to the (filtered) measured wrench less the modelled gravity
    load at that pose, ``F0' = F_m - R^T g``, ``M0' = M_m - x x R^T g``; the new offsets
    inherit the errors of ``g`` and ``x`` (and lose their own)::

        d F0' = -R^T d g,       d M0' = -S(x) R^T d g + S(F_G) d x

    so ``Sigma' = A Sigma A^T`` with ``A`` the map ``(g, F0, x, M0) -> (g, F0', x, M0')``.
    The compensated wrench at the tare pose then has no calibration error left (only the
    measurement noise of the tare, not included here).
    """
    R = np.asarray(R_P_S, dtype=np.float64)
    Rt = R.T
    F_G = Rt @ payload.gravity_vector
    A = np.zeros((12, 12))
    A[0:3, 0:3] = np.eye(3)
    A[3:6, 0:3] = -Rt
    A[6:9, 6:9] = np.eye(3)
    A[9:12, 0:3] = -skew(payload.cog_m) @ Rt
    A[9:12, 6:9] = skew(F_G)
    return np.asarray(A @ check_covariance(covariance) @ A.T, dtype=np.float64)
