"""A wrench recorded in another frame, turned into the sensor frame S the estimators use.

Some sources give the sensor's wrench expressed in the robot base frame B (a controller's
force interface) or the tracker frame, and take the moments about a point other than the
sensor origin (a tool point). With the rotation ``R_X_S(t)`` of the sensor in that frame X
at each sample, and the moment point ``p`` given in S:

    F_S = R_X_S^T F_X,        M_S(about p) = R_X_S^T M_X(about p),
    M_S(about the origin) = M_S(about p) + p x F_S

(the moment of a force about the origin is its moment about ``p`` plus ``p x F``). The
rotation between pose samples is interpolated on SO(3) (scipy's ``Slerp``) across at most
:data:`MAX_POSE_GAP_S`; a wrench sample outside the pose stream's time span or in a longer
gap cannot be turned and is reported, never extrapolated nor bridged.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation, Slerp

FloatArray = NDArray[np.float64]

#: The longest gap between two pose samples a pose is interpolated across (s); a time in a
#: longer gap has no pose (a tracker's beam was broken, a stream stalled).
MAX_POSE_GAP_S = 0.2

#: The frames a recorded wrench may be expressed in.
WrenchFrame = Literal["sensor", "base", "tracker"]
WRENCH_FRAMES: tuple[WrenchFrame, ...] = ("sensor", "base", "tracker")


def pose_gap_s(times: ArrayLike, pose_t: ArrayLike) -> FloatArray:
    """The length of the pose gap each time lies in: 0 at a pose sample, inf outside the span.

    Parameters
    ----------
    times : array_like, shape (N,)
    pose_t : array_like, shape (M,)
        Strictly ascending.

    Returns
    -------
    ndarray, shape (N,)
    """
    times = np.asarray(times, dtype=np.float64)
    pose_t = np.asarray(pose_t, dtype=np.float64)
    gap = np.full(times.shape, np.inf)
    inside = (times >= pose_t[0]) & (times <= pose_t[-1])
    if pose_t.size == 1:
        gap[inside] = 0.0
        return gap
    i = np.clip(np.searchsorted(pose_t, times[inside]), 1, pose_t.size - 1)
    at_sample = (pose_t[i] == times[inside]) | (pose_t[i - 1] == times[inside])
    gap[inside] = np.where(at_sample, 0.0, pose_t[i] - pose_t[i - 1])
    return gap


def sensor_rotations(
    t: ArrayLike, pose_t: ArrayLike, R_X_P: ArrayLike, R_P_S: ArrayLike
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """The sensor's rotation in frame X at times ``t``, from a pose stream of a frame P.

    Parameters
    ----------
    t : array_like, shape (N,)
        Where the rotation is wanted (s).
    pose_t : array_like, shape (M,)
        The pose stream's times (s), strictly ascending; one sample is a span of one instant.
    R_X_P : array_like, shape (M, 3, 3)
        The measured frame P (flange, T-Mac) in X at ``pose_t``.
    R_P_S : array_like, shape (3, 3)
        The sensor in P (``flange_to_sensor``, ``tmac_to_sensor``).

    Returns
    -------
    R_X_S : ndarray, shape (K, 3, 3)
        At the K times that have a pose: inside ``[pose_t[0], pose_t[-1]]`` and in no gap
        longer than :data:`MAX_POSE_GAP_S` (:func:`pose_gap_s`).
    inside : ndarray of bool, shape (N,)
        Which of ``t`` those are.
    """
    t = np.asarray(t, dtype=np.float64)
    pose_t = np.asarray(pose_t, dtype=np.float64)
    R_X_P = np.asarray(R_X_P, dtype=np.float64)
    inside = pose_gap_s(t, pose_t) <= MAX_POSE_GAP_S
    if pose_t.size == 1:
        R_X_P_at = np.repeat(R_X_P[:1], int(inside.sum()), axis=0)
    else:
        R_X_P_at = Slerp(pose_t, Rotation.from_matrix(R_X_P))(t[inside]).as_matrix()
    return R_X_P_at @ np.asarray(R_P_S, dtype=np.float64), inside


def wrench_in_sensor_frame(
    wrench_X: ArrayLike, R_X_S: ArrayLike, moment_point_S: ArrayLike
) -> FloatArray:
    """``(F, M)`` expressed in X about ``p`` -> expressed in S about the sensor origin.

    Parameters
    ----------
    wrench_X : array_like, shape (N, 6)
        ``(fx, fy, fz, tx, ty, tz)`` in X's axes, moments about ``moment_point_S``.
    R_X_S : array_like, shape (N, 3, 3)
    moment_point_S : array_like, shape (3,)
        The point the moments are taken about, in S (m).

    Returns
    -------
    ndarray, shape (N, 6)
    """
    w = np.asarray(wrench_X, dtype=np.float64)
    R = np.asarray(R_X_S, dtype=np.float64)
    # R^T v for every row: einsum over the rotation's first index
    force = np.einsum("nji,nj->ni", R, w[:, :3])
    moment = np.einsum("nji,nj->ni", R, w[:, 3:])
    moment = moment + np.cross(np.asarray(moment_point_S, dtype=np.float64), force)
    return np.hstack([force, moment])
