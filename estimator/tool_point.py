"""The external wrench moved from the sensor origin to a tool point and into other axes.

The compensated wrench ``(F, M)`` is the load the environment puts on the tool, with the
moment taken about the sensor origin, in the sensor axes S. A tool centre point (TCP) at
``r`` (its position in S, metres) with axes ``R_S_TCP`` (its orientation in S)::

    F_tcp = F                      the same force
    M_tcp = M - r x F              the moment about the TCP

(a point force ``F`` applied at ``p`` gives ``M = p x F`` about the sensor origin and
``(p - r) x F = M - r x F`` about the TCP), then both vectors are rotated into the axes
wanted, ``v_X = R_X_S v_S``: the tool's (``R_TCP_S = R_S_TCP^T``), the sensor's (identity),
or a world frame's through the sensor pose (``R_LT_S``, or ``R_B_S = R_LT_B^T R_LT_S``).

A linear map of the wrench ``w' = T w`` with::

    T = [ R_X_S          0     ]
        [ -R_X_S S(r)    R_X_S ]

also carries a wrench covariance: ``C' = T C T^T`` (:func:`transport_matrix`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import skew

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ToolPoint:
    """A tool centre point in the sensor frame.

    Parameters
    ----------
    position_m : array_like, shape (3,)
        The TCP's position in the sensor frame, metres.
    R_S_TCP : array_like, shape (3, 3)
        The TCP axes in the sensor frame (a rotation matrix).
    """

    position_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    R_S_TCP: FloatArray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        r = np.asarray(self.position_m, dtype=np.float64)
        R = np.asarray(self.R_S_TCP, dtype=np.float64)
        if r.shape != (3,) or not np.all(np.isfinite(r)):
            raise ValueError(f"position_m must be three finite numbers, got {self.position_m!r}")
        if R.shape != (3, 3) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ValueError("R_S_TCP must be a rotation matrix")
        if np.linalg.det(R) < 0:
            raise ValueError("R_S_TCP must be a proper rotation (det +1)")
        object.__setattr__(self, "position_m", r)
        object.__setattr__(self, "R_S_TCP", R)


def moment_about(wrench: ArrayLike, point_m: ArrayLike) -> FloatArray:
    """The wrench with its moment taken about ``point_m`` instead of the origin.

    Parameters
    ----------
    wrench : array_like, shape (6,) or (N, 6)
        ``(F, M)``, the moment about the origin of the frame the vectors are in.
    point_m : array_like, shape (3,)
        The new reference point in the same frame.

    Returns
    -------
    ndarray, same shape
        ``(F, M - r x F)``.
    """
    w = np.asarray(wrench, dtype=np.float64)
    r = np.asarray(point_m, dtype=np.float64)
    F = w[..., :3]
    return np.concatenate([F, w[..., 3:] - np.cross(r, F)], axis=-1)


def transport_matrix(R_X_S: ArrayLike, point_m: ArrayLike) -> FloatArray:
    """``T`` (6, 6): the wrench about ``point_m`` (sensor frame) in the axes X, ``T w``.

    Parameters
    ----------
    R_X_S : array_like, shape (3, 3)
        The sensor's orientation in the target axes X.
    point_m : array_like, shape (3,)
        The new reference point in the sensor frame.
    """
    R = np.asarray(R_X_S, dtype=np.float64)
    T = np.zeros((6, 6))
    T[:3, :3] = R
    T[3:, 3:] = R
    # M' = R (M - r x F) = R M - R S(r) F
    T[3:, :3] = -R @ skew(np.asarray(point_m, dtype=np.float64))
    return T


def wrench_at_tool(wrench: ArrayLike, tool: ToolPoint, R_X_S: ArrayLike) -> FloatArray:
    """The external wrench about the TCP, in the axes X.

    Written out on Python floats: it runs per sample when a subscriber asks for it
    (numpy's per-call overhead on 3-vectors is several microseconds, see
    :mod:`ftbridge.estimator.compensator`).

    Parameters
    ----------
    wrench : array_like, shape (6,)
        ``(F, M)`` about the sensor origin, sensor axes.
    tool : ToolPoint
    R_X_S : array_like, shape (3, 3)
        The sensor's orientation in the target axes (``tool.R_S_TCP.T`` for the tool's own).

    Returns
    -------
    ndarray, shape (6,)
    """
    fx, fy, fz, mx, my, mz = np.asarray(wrench, dtype=np.float64).tolist()
    rx, ry, rz = tool.position_m.tolist()
    # M_tcp = M - r x F
    mx -= ry * fz - rz * fy
    my -= rz * fx - rx * fz
    mz -= rx * fy - ry * fx
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(R_X_S, dtype=np.float64).tolist()
    return np.array(
        (
            a * fx + b * fy + c * fz,
            d * fx + e * fy + f * fz,
            g * fx + h * fy + i * fz,
            a * mx + b * my + c * mz,
            d * mx + e * my + f * mz,
            g * mx + h * my + i * mz,
        )
    )
