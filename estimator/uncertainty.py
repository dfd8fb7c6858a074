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

import math
from collections.abc import Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import skew
from ftbridge.estimator.gravity import PayloadFit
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
    std_errors: Mapping[str, ArrayLike], payload: PayloadParams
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


def fit_covariance(fit: PayloadFit) -> FloatArray:
    """The covariance of a payload fit: its own (the joint fit's, from ``J^T J``), or a
    diagonal one from its standard errors (the paper's procedure gives only those)."""
    if fit.covariance is not None:
        return fit.covariance
    return covariance_from_std_errors(fit.std_errors, fit.payload)


def worst_force_sigma(covariance: ArrayLike) -> float:
    """An upper bound of the compensated force's one-sigma error on any axis, over every
    orientation (N).

    The force part of :func:`compensation_jacobian` is ``dF = -R^T dg - dF0``; along a unit
    vector ``e``, ``var(e^T dF) <= (sqrt(var(u^T dg)) + sqrt(var(e^T dF0)))^2`` with
    ``u = R e`` a unit vector, and ``var(u^T dg) <= lambda_max(Sigma_gg)``, so::

        sigma_F <= sqrt(lambda_max(Sigma_gg)) + sqrt(lambda_max(Sigma_F0F0))
    """
    C = check_covariance(covariance)
    g = float(np.linalg.eigvalsh(C[0:3, 0:3])[-1])
    f0 = float(np.linalg.eigvalsh(C[3:6, 3:6])[-1])
    return math.sqrt(max(g, 0.0)) + math.sqrt(max(f0, 0.0))


def worst_torque_sigma(payload: PayloadParams, covariance: ArrayLike) -> float:
    """An upper bound of the compensated torque's one-sigma error on any axis, over every
    orientation (N*m).

    The torque part of :func:`compensation_jacobian` is
    ``dM = -S(x) R^T dg + S(F_G) dx - dM0`` with ``|F_G| = W``; along a unit vector ``e``
    the three terms are projections of ``dg`` on a vector of length at most ``|x|``, of
    ``dx`` on one of length at most ``W``, and of ``dM0`` on ``e``, so as for the force::

        sigma_T <= |x| sqrt(lambda_max(Sigma_gg)) + W sqrt(lambda_max(Sigma_xx))
                   + sqrt(lambda_max(Sigma_M0M0))
    """
    C = check_covariance(covariance)
    g, x, m0 = (float(np.linalg.eigvalsh(C[k : k + 3, k : k + 3])[-1]) for k in (0, 6, 9))
    lever_m = float(np.linalg.norm(payload.cog_m))
    return (
        lever_m * math.sqrt(max(g, 0.0))
        + payload.weight_N * math.sqrt(max(x, 0.0))
        + math.sqrt(max(m0, 0.0))
    )


def compensation_jacobian(payload: PayloadParams, R_P_S: ArrayLike) -> FloatArray:
    """``J_w`` (6, 12): the compensated wrench's derivative w.r.t. ``(g, F0, x, M0)``.

    Column k of ``R^T`` is row k of R, and column k of ``S(x) R^T`` is ``x x r_k``.
    """
    r0, r1, r2 = np.asarray(R_P_S, dtype=np.float64).tolist()
    x0, x1, x2 = payload.cog_m.tolist()
    g0, g1, g2 = payload.gravity_vector.tolist()
    # F_G = R^T g
    f0 = r0[0] * g0 + r1[0] * g1 + r2[0] * g2
    f1 = r0[1] * g0 + r1[1] * g1 + r2[1] * g2
    f2 = r0[2] * g0 + r1[2] * g1 + r2[2] * g2
    # -(x x r_k) for k = 0, 1, 2: the columns of -S(x) R^T
    c = [
        (x2 * r[1] - x1 * r[2], x0 * r[2] - x2 * r[0], x1 * r[0] - x0 * r[1]) for r in (r0, r1, r2)
    ]
    return np.array(
        (
            # d F / d g = -R^T, d F / d F0 = -I
            (-r0[0], -r1[0], -r2[0], -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            (-r0[1], -r1[1], -r2[1], 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            (-r0[2], -r1[2], -r2[2], 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            # d M / d g = -S(x) R^T, d M / d x = S(F_G), d M / d M0 = -I
            (c[0][0], c[1][0], c[2][0], 0.0, 0.0, 0.0, 0.0, -f2, f1, -1.0, 0.0, 0.0),
            (c[0][1], c[1][1], c[2][1], 0.0, 0.0, 0.0, f2, 0.0, -f0, 0.0, -1.0, 0.0),
            (c[0][2], c[1][2], c[2][2], 0.0, 0.0, 0.0, -f1, f0, 0.0, 0.0, 0.0, -1.0),
        )
    )


class CompensationUncertainty:
    """One-sigma bound of the compensated wrench from the payload's parameter covariance.

    Parameters
    ----------
    payload : PayloadParams
        The parameters the compensation uses (the linearisation point).
    covariance : array_like, shape (12, 12)
        Covariance of ``(g, F0, x, M0)``.
    transform : array_like, shape (6, 6), optional
        A fixed linear map ``T`` of the wrench (:func:`~ftbridge.estimator.tool_point.
        transport_matrix`): the bound is then that of ``T w``, ``T C_w T^T``.
    """

    def __init__(
        self, payload: PayloadParams, covariance: ArrayLike, transform: ArrayLike | None = None
    ) -> None:
        self._payload = payload
        self._cov = check_covariance(covariance)
        # J_w is affine in the nine entries of R: J(R) = sum_k h_k A_k with h = (1, vec R),
        # A_0 = J(0), A_k = J(E_k) - J(0). So each entry of C_w is a quadratic form in h,
        # C_w[i, j] = h^T Q_ij h, and the bound at a pose costs one product with h (x) h
        # instead of building J.
        basis = np.zeros((10, 3, 3))
        basis[1:].reshape(9, 9)[:] = np.eye(9)
        J = np.array([compensation_jacobian(payload, E) for E in basis])
        A = np.concatenate([J[:1], J[1:] - J[0]])  # (10, 6, 12)
        if transform is not None:  # T J(R) = sum_k h_k T A_k
            A = np.einsum("ij,kjl->kil", np.asarray(transform, dtype=np.float64), A)
        # Q_ij[k, m] = A[k, i] Sigma A[m, j]^T
        Q = np.einsum("kia,ab,mjb->ijkm", A, self._cov, A)  # (6, 6, 10, 10)
        self._Q_full = np.ascontiguousarray(Q.reshape(36, 100))
        self._Q = np.ascontiguousarray(self._Q_full[::7])  # the diagonal's rows

    @property
    def covariance(self) -> FloatArray:
        """The parameter covariance (12, 12)."""
        return self._cov

    def wrench_covariance(self, R_P_S: ArrayLike) -> FloatArray:
        """``C_w = J_w Sigma J_w^T`` (6, 6) at the orientation ``R_P_S``."""
        return np.asarray((self._Q_full @ _hh(R_P_S)).reshape(6, 6), dtype=np.float64)

    def sigma(self, R_P_S: ArrayLike) -> FloatArray:
        """``sigma_w`` (6,): force (N) then torque (N*m), sensor frame, sensor origin."""
        variance = self._Q @ _hh(R_P_S)
        return np.asarray(np.sqrt(np.maximum(variance, 0.0)), dtype=np.float64)


def _hh(R_P_S: ArrayLike) -> FloatArray:
    """``h (x) h`` (100,) with ``h = (1, vec R)``."""
    h = np.concatenate((_ONE, np.asarray(R_P_S, dtype=np.float64).ravel()))
    return np.outer(h, h).ravel()


_ONE = np.ones(1)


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
