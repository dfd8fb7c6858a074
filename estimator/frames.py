"""Rigid transforms and rotations: the one place for SE(3) and quaternion conventions.

Conventions
-----------
- A transform is a ``(4, 4)`` float64 homogeneous matrix; a batch is ``(N, 4, 4)``.
- ``A_X_Y`` is the pose of frame Y expressed in frame X: it maps coordinates in Y to
  coordinates in X, ``p_X = A_X_Y @ p_Y``. Chains read left to right:
  ``A_X_Z = A_X_Y @ A_Y_Z``. The paper writes the same transform as ``A_X^Y``.
- Quaternions are scalar first, ``(w, x, y, z)``, at every boundary of the package (files,
  messages, public functions). scipy's scalar-last convention is used only inside this
  module.
- Rotation vectors (axis times angle, radians) are the tangent-space coordinates used by
  the solvers: ``exp_so3`` and ``log_so3`` convert.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

#: Largest deviation of a quaternion's norm from 1 that is accepted as a unit quaternion.
UNIT_QUATERNION_TOLERANCE = 1e-3


def skew(v: ArrayLike) -> FloatArray:
    """Cross-product matrix ``S(v)`` such that ``S(v) @ u == np.cross(v, u)``.

    Parameters
    ----------
    v : array_like, shape (3,) or (N, 3)

    Returns
    -------
    ndarray, shape (3, 3) or (N, 3, 3)
    """
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1] != 3:
        raise ValueError(f"skew expects vectors of length 3, got shape {a.shape}")
    out = np.zeros((*a.shape[:-1], 3, 3))
    #        [  0  -z   y ]
    # S(v) = [  z   0  -x ]
    #        [ -y   x   0 ]
    out[..., 0, 1] = -a[..., 2]
    out[..., 0, 2] = a[..., 1]
    out[..., 1, 0] = a[..., 2]
    out[..., 1, 2] = -a[..., 0]
    out[..., 2, 0] = -a[..., 1]
    out[..., 2, 1] = a[..., 0]
    return out


def make_transform(rotation: ArrayLike, translation: ArrayLike) -> FloatArray:
    """Build homogeneous transforms from rotation matrices and translations.

    Parameters
    ----------
    rotation : array_like, shape (3, 3) or (N, 3, 3)
    translation : array_like, shape (3,) or (N, 3)

    Returns
    -------
    ndarray, shape (4, 4) or (N, 4, 4)
    """
    R = np.asarray(rotation, dtype=np.float64)
    t = np.asarray(translation, dtype=np.float64)
    if R.shape[-2:] != (3, 3) or t.shape[-1] != 3 or R.shape[:-2] != t.shape[:-1]:
        raise ValueError(f"rotation {R.shape} and translation {t.shape} do not match")
    out = np.zeros((*t.shape[:-1], 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def check_transform(A: ArrayLike, name: str = "transform", tol: float = 1e-6) -> FloatArray:
    """Return ``A`` as float64 after checking it is a proper rigid transform (or a batch).

    Raises
    ------
    ValueError
        If the shape is not ``(..., 4, 4)``, the last row is not ``(0, 0, 0, 1)`` or the
        rotation block is not orthonormal with determinant +1 within ``tol``.
    """
    T = np.asarray(A, dtype=np.float64)
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected shape (..., 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: contains NaN or infinity")
    if not np.allclose(T[..., 3, :], [0.0, 0.0, 0.0, 1.0], atol=tol):
        raise ValueError(f"{name}: last row must be (0, 0, 0, 1)")
    R = T[..., :3, :3]
    orth = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(initial=0.0)
    if orth > tol or np.any(np.linalg.det(R) < 0):
        raise ValueError(f"{name}: rotation block is not a proper rotation (error {orth:.2e})")
    return T


def invert(A: ArrayLike) -> FloatArray:
    """Inverse of rigid transforms: ``A_Y_X = invert(A_X_Y)``.

    Uses ``[R t; 0 1]^-1 = [R^T  -R^T t; 0 1]`` rather than a general matrix inverse.
    """
    T = np.asarray(A, dtype=np.float64)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    t = T[..., :3, 3]
    return make_transform(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def quat_wxyz_to_matrix(q_wxyz: ArrayLike) -> FloatArray:
    """Rotation matrices from unit quaternions, scalar first.

    Parameters
    ----------
    q_wxyz : array_like, shape (4,) or (N, 4)
        Quaternions ``(w, x, y, z)``; each must have norm 1 within
        :data:`UNIT_QUATERNION_TOLERANCE` (it is then normalised).

    Returns
    -------
    ndarray, shape (3, 3) or (N, 3, 3)
    """
    q = np.asarray(q_wxyz, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternion must have 4 components (w, x, y, z), got shape {q.shape}")
    norm = np.linalg.norm(q, axis=-1)
    if not np.all(np.abs(norm - 1.0) <= UNIT_QUATERNION_TOLERANCE):
        worst = float(np.max(np.abs(norm - 1.0)))
        raise ValueError(f"quaternion is not unit length (|norm - 1| = {worst:.3g})")
    xyzw = np.roll(q, -1, axis=-1)
    return np.asarray(Rotation.from_quat(xyzw).as_matrix(), dtype=np.float64)


def matrix_to_quat_wxyz(rotation: ArrayLike) -> FloatArray:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` from rotation matrices.

    Parameters
    ----------
    rotation : array_like, shape (3, 3) or (N, 3, 3)

    Returns
    -------
    ndarray, shape (4,) or (N, 4)
    """
    xyzw = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat(canonical=True)
    return np.asarray(np.roll(xyzw, 1, axis=-1), dtype=np.float64)


def canonical_quat_wxyz_floats(R: FloatArray) -> tuple[float, float, float, float]:
    """:func:`matrix_to_quat_wxyz` of one proper rotation matrix, on floats (about 2 us
    against scipy's 100): scipy's canonical sign, ``w >= 0``, and the first non-zero of
    ``x, y, z`` positive when ``w == 0``. For the per-record paths of the emulators.

    Parameters
    ----------
    R : ndarray, shape (3, 3)
        A rotation (orthonormal, determinant +1): the caller vouches for it, where scipy
        would orthogonalise it or refuse a reflection.

    Returns
    -------
    tuple of 4 floats
        ``(w, x, y, z)``, unit norm.
    """
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    w, x, y, z = quaternion_from_matrix_floats(r00, r01, r02, r10, r11, r12, r20, r21, r22)
    if (w, x, y, z) < (0.0, 0.0, 0.0, 0.0):  # lexicographic: the first non-zero is < 0
        return -w, -x, -y, -z
    return w, x, y, z


def quaternion_from_matrix_floats(
    r00: float,
    r01: float,
    r02: float,
    r10: float,
    r11: float,
    r12: float,
    r20: float,
    r21: float,
    r22: float,
) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of a rotation matrix given row by row, on floats.

    Shepperd's method: the square root is taken of the largest of ``4 w^2 = 1 + tr``,
    ``4 x^2 = 1 + r00 - r11 - r22`` and so on, so it never divides by a small number. The
    sign is not canonical (either of ``q``, ``-q``): :func:`canonical_quat_wxyz_floats` gives
    scipy's. For the per-sample paths (the pose synchroniser, the emulators' senders), where
    a scipy ``Rotation`` costs about 100 us a call.
    """
    trace = r00 + r11 + r22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)  # s = 4 w
        w, x, y, z = 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)  # s = 4 x
        w, x, y, z = (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)  # s = 4 y
        w, x, y, z = (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)  # s = 4 z
        w, x, y, z = (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return w * n, x * n, y * n, z * n


def pose_from_xyz_quat(xyz: ArrayLike, q_wxyz: ArrayLike) -> FloatArray:
    """Transforms from positions (m) and scalar-first unit quaternions.

    Parameters
    ----------
    xyz : array_like, shape (3,) or (N, 3)
    q_wxyz : array_like, shape (4,) or (N, 4)

    Returns
    -------
    ndarray, shape (4, 4) or (N, 4, 4)
    """
    return make_transform(quat_wxyz_to_matrix(q_wxyz), xyz)


def pose_from_xyz_quat_floats(
    xyz: tuple[float, float, float], q_wxyz: tuple[float, float, float, float]
) -> FloatArray:
    """One transform from a position and a scalar-first unit quaternion, on floats.

    The single-pose form of :func:`pose_from_xyz_quat` for the per-record path of the
    tracker driver, where scipy's ``Rotation`` and the array checks cost tens of
    microseconds a record; same checks, same result.

    Parameters
    ----------
    xyz : tuple of 3 floats
    q_wxyz : tuple of 4 floats
        Norm 1 within :data:`UNIT_QUATERNION_TOLERANCE` (it is then normalised).

    Returns
    -------
    ndarray, shape (4, 4)

    Raises
    ------
    ValueError
        If the quaternion is not unit length (or not finite).
    """
    w, x, y, z = q_wxyz
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not abs(norm - 1.0) <= UNIT_QUATERNION_TOLERANCE:  # also False for NaN
        raise ValueError(f"quaternion is not unit length (|norm - 1| = {abs(norm - 1.0):.3g})")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    px, py, pz = xyz
    #        [ 1 - 2(y^2 + z^2)   2(xy - wz)         2(xz + wy)       ]
    # R(q) = [ 2(xy + wz)         1 - 2(x^2 + z^2)   2(yz - wx)       ]
    #        [ 2(xz - wy)         2(yz + wx)         1 - 2(x^2 + y^2) ]
    # one flat tuple, then the shape: a nested list costs numpy a pass per row
    A = np.array(
        (
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            px,
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            py,
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
            pz,
            0.0,
            0.0,
            0.0,
            1.0,
        )
    )
    A.shape = (4, 4)
    return A


def pose_to_xyz_quat(A: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Positions and scalar-first quaternions (``w >= 0``) of transforms.

    Returns
    -------
    xyz : ndarray, shape (3,) or (N, 3)
    q_wxyz : ndarray, shape (4,) or (N, 4)
    """
    T = np.asarray(A, dtype=np.float64)
    return T[..., :3, 3].copy(), matrix_to_quat_wxyz(T[..., :3, :3])


#: Below this angle (rad) the series of the Rodrigues coefficients is used (error ~theta^4).
_SMALL_ANGLE = 1e-4
#: Above this cosine of the angle (about 154 deg) the closed-form logarithm is used; nearer
#: to pi it loses precision and scipy's quaternion route takes over.
_LOG_CLOSED_FORM_COS = -0.9


def exp_so3(rotvec: ArrayLike) -> FloatArray:
    """Rotation matrices from rotation vectors (axis * angle, rad): the SO(3) exponential.

    Rodrigues: ``R = I + a S(v) + b S(v)^2`` with ``a = sin(theta) / theta`` and
    ``b = (1 - cos(theta)) / theta^2``, ``theta = |v|``; near 0, ``a = 1 - theta^2 / 6``
    and ``b = 1/2 - theta^2 / 24``. Written out rather than through scipy's ``Rotation``,
    whose set-up costs tens of microseconds a call: one vector (or one row) takes a float
    path (~3 us).

    Parameters
    ----------
    rotvec : array_like, shape (3,) or (N, 3)

    Returns
    -------
    ndarray, shape (3, 3) or (N, 3, 3)
    """
    v = np.asarray(rotvec, dtype=np.float64)
    if v.shape[-1] != 3:
        raise ValueError(f"rotation vectors must have 3 components, got shape {v.shape}")
    if v.ndim == 1:
        return _exp_one(*v.tolist())
    if v.shape[:-1] == (1,):  # one row (the emulators' per-record noise): the same path
        return _exp_one(*v[0].tolist())[None]
    theta2 = np.einsum("...i,...i->...", v, v)
    theta = np.sqrt(theta2)
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)[..., None, None]
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))[..., None, None]
    S = skew(v)
    return np.asarray(np.eye(3) + a * S + b * (S @ S), dtype=np.float64)


def _exp_one(x: float, y: float, z: float) -> FloatArray:
    """:func:`exp_so3` of one vector, on Python floats."""
    theta2 = x * x + y * y + z * z
    if theta2 < _SMALL_ANGLE * _SMALL_ANGLE:
        a, b = 1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0
    else:
        theta = math.sqrt(theta2)
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / theta2
    # S^2 = v v^T - theta^2 I
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array(
        [
            [1.0 + b * (xx - theta2), -a * z + b * xy, a * y + b * xz],
            [a * z + b * xy, 1.0 + b * (yy - theta2), -a * x + b * yz],
            [-a * y + b * xz, a * x + b * yz, 1.0 + b * (zz - theta2)],
        ]
    )


def log_so3(rotation: ArrayLike) -> FloatArray:
    """Rotation vectors (axis * angle, rad, angle in [0, pi]) of rotation matrices.

    One matrix takes the closed form ``theta = acos((tr R - 1) / 2)``,
    ``v = theta / (2 sin theta) (R21 - R12, R02 - R20, R10 - R01)`` (near 0:
    ``theta / (2 sin theta) = 1/2 + theta^2 / 12``) on floats; batches and angles near pi
    go through scipy's quaternion route, which stays accurate there.

    Parameters
    ----------
    rotation : array_like, shape (3, 3) or (N, 3, 3)

    Returns
    -------
    ndarray, shape (3,) or (N, 3)
    """
    R = np.asarray(rotation, dtype=np.float64)
    if R.shape == (3, 3):
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        c = 0.5 * (r00 + r11 + r22 - 1.0)
        if c >= _LOG_CLOSED_FORM_COS:
            theta = math.acos(min(c, 1.0))
            k = (
                0.5 + theta * theta / 12.0
                if theta < _SMALL_ANGLE
                else 0.5 * theta / math.sin(theta)
            )
            return np.array([k * (r21 - r12), k * (r02 - r20), k * (r10 - r01)])
    return np.asarray(Rotation.from_matrix(R).as_rotvec(), dtype=np.float64)


def rotation_angle(rotation: ArrayLike) -> FloatArray | float:
    """Rotation angle in radians, in [0, pi], of rotation matrices.

    Computed from the rotation vector, which stays accurate near 0 and pi where
    ``arccos((trace - 1) / 2)`` loses precision.
    """
    angles = np.linalg.norm(log_so3(rotation), axis=-1)
    return float(angles) if np.ndim(angles) == 0 else angles


def project_to_so3(M: ArrayLike) -> FloatArray:
    """Closest rotation matrix to ``M`` in the Frobenius norm (SVD projection).

    ``M = U S V^T``  ->  ``R = U diag(1, 1, det(U V^T)) V^T``, which guarantees det(R) = +1.
    """
    A = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.zeros((*A.shape[:-2], 3, 3))
    D[..., 0, 0] = 1.0
    D[..., 1, 1] = 1.0
    D[..., 2, 2] = d
    return np.asarray(U @ D @ Vt, dtype=np.float64)


def transform_error(A: ArrayLike, B: ArrayLike) -> tuple[FloatArray | float, FloatArray | float]:
    """Rotation (rad) and translation (m) difference between transforms ``A`` and ``B``.

    The rotation error is the angle of ``R_A^T R_B``; the translation error is
    ``|t_A - t_B|``.
    """
    TA = np.asarray(A, dtype=np.float64)
    TB = np.asarray(B, dtype=np.float64)
    R_rel = np.swapaxes(TA[..., :3, :3], -1, -2) @ TB[..., :3, :3]
    dt = np.linalg.norm(TA[..., :3, 3] - TB[..., :3, 3], axis=-1)
    return rotation_angle(R_rel), (float(dt) if np.ndim(dt) == 0 else dt)


def random_rotation(rng: np.random.Generator, size: int | None = None) -> FloatArray:
    """Uniformly distributed random rotation matrices drawn from ``rng``."""
    return np.asarray(Rotation.random(size, rng=rng).as_matrix(), dtype=np.float64)


def mean_rotation(rotations: ArrayLike) -> FloatArray:
    """Chordal L2 mean of rotation matrices: the SO(3) projection of their average."""
    R = np.asarray(rotations, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or R.shape[0] == 0:
        raise ValueError(f"mean_rotation expects shape (N, 3, 3) with N >= 1, got {R.shape}")
    return project_to_so3(R.mean(axis=0))
