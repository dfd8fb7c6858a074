"""Pose sets for calibration runs through the robot, and what they are expected to achieve.

Pure functions: no devices, no clocks. A plan is a list of target sensor orientations and
positions, turned into flange targets ``A_B_F`` through the best known frames, chosen for
conditioning among seeded candidates, with the standard errors the linearised estimators
predict for it.

Poses (frames as in :mod:`ftbridge.estimator.frames`; ``u`` the gravity direction in the
tracker frame, nominally ``(0, 0, -1)``):

- the zero point: sensor Z along gravity (pointing down), levelled in the tracker frame;
  its heading is the start's, so the robot turns as little as it can;
- the flip: sensor Z up, the zero point turned by 180 deg about its X axis (paper Fig. 6);
- ``k >= 4`` tilted poses: the zero point tilted by ``theta_i`` about a horizontal axis at
  azimuth ``phi_i`` and turned by ``psi_i`` about the tool axis,
  ``R_i = R_zero exp(theta_i (cos phi_i, sin phi_i, 0)) Rz(psi_i)``, with
  ``theta_i <= max_tilt_deg`` and ``|psi_i| <= max_tool_rotation_deg``. Their relative
  motions rotate about many axes (hand-eye, ``AX = XB``) and they spread the gravity
  direction over the sensor frame (payload).

The excitation (modes ``payload`` and ``all``, :func:`plan_excitation`): at the zero point,
swings about the sensor's X, Y and Z axes in turn, for the payload's inertia (its torque
``I_c alpha + w x (I_c w)`` needs angular acceleration about every axis). Each swing is one
period of ``theta(t) = +-A (1 - cos(omega t)) / 2``: it starts and ends at rest where it
started, peaks at the rate ``A omega / 2`` and the angular acceleration ``A omega^2 / 2``
(within ``EXCITATION_MARGIN`` of the move limits) and turns by at most ``A`` (the tilt limit
about X and Y, the tool-rotation limit about Z). Per axis: ``+A`` and ``-A`` at ``omega``,
then ``+A/4`` and ``-A/4`` at ``2 omega`` (the same acceleration at a quarter of the turn):
at one frequency a swing's angular acceleration follows its orientation, as the gravity
torque of an error in the centre of gravity does, and the second frequency tells them apart.

The sensor origin of each pose is the start's plus an offset of at most
``max_translation_m``; the flange position must lie in the workspace box (base frame).

Flange targets from sensor targets: ``A_B_F = A_LT_B^-1 A_LT_S A_F_S^-1`` with the prior
frames. With an inexact prior ``A_F_S`` the realised sensor orientation is off by
``R_F_S,prior^T R_F_S,true`` (sensor frame), which does not spoil the hand-eye poses; the
zero point and flip are levelled again once the hand-eye solution is known.

Predicted standard errors (first order, at the prior values, noise-free poses):

- global model: parameters ``(omega_X, dt_X, omega_Y, dt_Y)`` as in
  :class:`~ftbridge.estimator.global_model.GlobalModelFit`; per pose the residual
  ``r_i = (log(R_P^T R_C), t_C - t_P)`` of ``P = Y B_i X`` against ``C_i``, covariance
  ``Sigma_i`` (:meth:`PoseNoise.residual_covariances`); ``cov = (sum J_i^T Sigma_i^-1 J_i)^-1``;
- payload: parameters ``(g, F0, x, M0)`` of :func:`~ftbridge.estimator.gravity.identify_joint`,
  ``F_i = R_i^T g + F0``, ``M_i = x x R_i^T g + M0``, each dwell mean with noise
  ``sigma / sqrt(n)``; ``cov = (J^T W J)^-1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.frames import (
    check_transform,
    exp_so3,
    invert,
    log_so3,
    make_transform,
    skew,
)
from ftbridge.estimator.global_model import PoseNoise
from ftbridge.estimator.handeye import measure_rotation_diversity, relative_motions
from ftbridge.estimator.payload import NOMINAL_GRAVITY_DIRECTION, PayloadParams

FloatArray = NDArray[np.float64]
PlanMode = Literal["handeye", "payload", "all"]

#: Minimum tilted poses (paper: k >= 4 besides the zero point and the flip).
MIN_TILTED_POSES = 4
#: The excitation's swings peak at this share of the angular speed and acceleration limits.
EXCITATION_MARGIN = 0.9
#: Seeded candidate pose sets compared for conditioning.
DEFAULT_CANDIDATES = 24
#: Scales the conditioning cost divides each predicted error by (the estimator tolerances).
REFERENCE_ERRORS = {
    "A_F_S_rotation_deg": 0.02,
    "A_F_S_translation_mm": 0.2,
    "A_LT_B_rotation_deg": 0.02,
    "A_LT_B_translation_mm": 0.5,
    "weight_N": 0.05,
    "cog_mm": 0.3,
}


@dataclass(frozen=True)
class PlanLimits:
    """Where the planner may send the robot (validated on construction).

    Attributes
    ----------
    max_tilt_deg : float
        Largest tilt of the tool axis away from the zero point's (gravity) direction.
    max_tool_rotation_deg : float
        Largest turn about the tool axis away from the zero point's heading.
    max_translation_m : float
        Largest offset of the sensor origin from where it starts.
    workspace_min_m, workspace_max_m : tuple of 3 floats
        The flange's joint-free box in the robot base frame (m).
    tilted_poses : int
        ``k``: tilted poses besides the zero point and the flip (at least 4).
    flip : bool
        Include the zero point and the Z-up flip (the paper's procedure needs them).
    """

    max_tilt_deg: float = 50.0
    max_tool_rotation_deg: float = 90.0
    max_translation_m: float = 0.05
    workspace_min_m: tuple[float, float, float] = (-3.0, -3.0, -1.0)
    workspace_max_m: tuple[float, float, float] = (3.0, 3.0, 3.0)
    tilted_poses: int = 10
    flip: bool = True

    def __post_init__(self) -> None:
        if not 5.0 <= self.max_tilt_deg <= 90.0:
            raise ValueError(f"max_tilt_deg must be in [5, 90], got {self.max_tilt_deg!r}")
        if not 0.0 <= self.max_tool_rotation_deg <= 180.0:
            raise ValueError(
                f"max_tool_rotation_deg must be in [0, 180], got {self.max_tool_rotation_deg!r}"
            )
        if not 0.0 <= self.max_translation_m <= 1.0:
            raise ValueError(f"max_translation_m must be in [0, 1], got {self.max_translation_m!r}")
        lo, hi = np.asarray(self.workspace_min_m), np.asarray(self.workspace_max_m)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            raise ValueError(
                "workspace_min_m must be below workspace_max_m on every axis, got "
                f"{self.workspace_min_m!r} and {self.workspace_max_m!r}"
            )
        if isinstance(self.tilted_poses, bool) or self.tilted_poses < MIN_TILTED_POSES:
            raise ValueError(
                f"tilted_poses must be an integer >= {MIN_TILTED_POSES}, got {self.tilted_poses!r}"
            )


@dataclass(frozen=True)
class PlanNoise:
    """Noise the predictions assume.

    Attributes
    ----------
    force_N, torque_Nm : float
        F/T noise per sample.
    ft_samples : int
        F/T samples averaged per dwell.
    tracker_samples : int
        Tracker samples averaged per dwell.
    poses : PoseNoise
        Per-sample tracker noise and per-pose robot error (the robot's model error does
        not average out over a dwell).
    """

    force_N: float = 0.3
    torque_Nm: float = 0.03
    ft_samples: int = 2000
    tracker_samples: int = 500
    poses: PoseNoise = field(default_factory=PoseNoise)

    def averaged_pose_noise(self) -> PoseNoise:
        """The pose noise of a dwell mean: tracker noise divided by ``sqrt(n)``."""
        s = 1.0 / math.sqrt(self.tracker_samples)
        p = self.poses
        return PoseNoise(
            tracker_position_std_m=np.asarray(p.tracker_position_std_m) * s,
            tracker_position_std_per_m=np.asarray(p.tracker_position_std_per_m) * s,
            tracker_rotation_std_deg=np.asarray(p.tracker_rotation_std_deg) * s,
            robot_position_std_m=p.robot_position_std_m,
            robot_rotation_std_deg=p.robot_rotation_std_deg,
        )


@dataclass(frozen=True)
class Prior:
    """What is known before the run: frames and payload from the previous calibration.

    Attributes
    ----------
    A_F_S, A_LT_B : ndarray (4, 4)
        Best known flange -> sensor and tracker -> base.
    A_T_S : ndarray (4, 4)
        The T-Mac's calibration (sensor in the T-Mac frame).
    payload : PayloadParams
        Best known payload (for the contact check and the predicted payload errors).
    gravity_dir : ndarray (3,)
        Gravity direction in the tracker frame.
    """

    A_F_S: FloatArray
    A_LT_B: FloatArray
    A_T_S: FloatArray
    payload: PayloadParams
    gravity_dir: FloatArray = field(default_factory=lambda: np.array(NOMINAL_GRAVITY_DIRECTION))


@dataclass(frozen=True)
class PlannedPose:
    """One pose of a plan.

    Attributes
    ----------
    label : str
        ``zero``, ``flip`` or ``tilt-i``.
    R_LT_S : ndarray (3, 3)
        Target sensor orientation in the tracker frame.
    offset_m : ndarray (3,)
        Sensor origin offset from the start, tracker frame.
    tilt_deg, tool_rotation_deg : float
        Tilt from the zero point's tool axis and turn about the tool axis.
    """

    label: str
    R_LT_S: FloatArray
    offset_m: FloatArray
    tilt_deg: float
    tool_rotation_deg: float


@dataclass(frozen=True)
class Swing:
    """One swing of the excitation: ``theta(t) = sign A (1 - cos(omega t)) / 2`` about a
    sensor axis for one period ``2 pi / omega``.

    Attributes
    ----------
    axis : int
        0, 1, 2: the sensor's X, Y, Z axis.
    amplitude_rad : float
        ``sign A``: the largest turn, signed.
    omega_rad_s : float
    """

    axis: int
    amplitude_rad: float
    omega_rad_s: float

    @property
    def duration_s(self) -> float:
        return 2.0 * math.pi / self.omega_rad_s

    @property
    def peak_rate_rad_s(self) -> float:
        """``A omega / 2``."""
        return abs(self.amplitude_rad) * self.omega_rad_s / 2.0

    @property
    def peak_acceleration_rad_s2(self) -> float:
        """``A omega^2 / 2``."""
        return abs(self.amplitude_rad) * self.omega_rad_s**2 / 2.0


@dataclass(frozen=True)
class Excitation:
    """Swings about the sensor axes at the zero point, one after the other (module
    docstring), for the payload's inertia."""

    swings: tuple[Swing, ...]

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.swings)

    def rotation_vector(self, t_s: float) -> FloatArray:
        """The turn from the zero point at ``t_s`` since the start, sensor axes (rad)."""
        out = np.zeros(3)
        for swing in self.swings:
            if t_s < swing.duration_s:
                cosine = math.cos(swing.omega_rad_s * t_s)
                out[swing.axis] = swing.amplitude_rad * (1.0 - cosine) / 2.0
                return out
            t_s -= swing.duration_s
        return out


def plan_excitation(
    limits: PlanLimits, angular_speed_deg_s: float, angular_accel_deg_s2: float
) -> Excitation:
    """The excitation within the limits (module docstring).

    The first swing about an axis is at both the rate and the acceleration limit (times
    :data:`EXCITATION_MARGIN`): ``A omega / 2 = v``, ``A omega^2 / 2 = a``, so
    ``omega = a / v``, ``A = 2 v^2 / a``; where that ``A`` exceeds the axis's turn limit,
    ``A`` is the limit and ``omega = sqrt(2 a / A)`` (the acceleration still at its limit).
    """
    v = EXCITATION_MARGIN * math.radians(angular_speed_deg_s)
    a = EXCITATION_MARGIN * math.radians(angular_accel_deg_s2)
    swings: list[Swing] = []
    for axis in range(3):
        limit_deg = limits.max_tool_rotation_deg if axis == 2 else limits.max_tilt_deg
        A = min(2.0 * v * v / a, math.radians(limit_deg))
        if A <= 0.0:
            continue  # no turn allowed about this axis
        omega = math.sqrt(2.0 * a / A)
        swings += [
            Swing(axis, A, omega),
            Swing(axis, -A, omega),
            Swing(axis, A / 4.0, 2.0 * omega),
            Swing(axis, -A / 4.0, 2.0 * omega),
        ]
    return Excitation(tuple(swings))


@dataclass(frozen=True)
class CalibrationPlan:
    """A pose set with its flange targets, conditioning and predicted standard errors.

    Attributes
    ----------
    mode : {"handeye", "payload", "all"}
    poses : tuple of PlannedPose
        In the order they are visited.
    A_B_F : ndarray (N, 4, 4)
        Flange targets through the prior frames.
    axis_spread : float
        Smallest singular value of the relative motions' unit rotation axes (0 for one
        axis, 0.58 for three used equally; :func:`measure_rotation_diversity`).
    gravity_spread : float
        Smallest principal spread of the gravity directions in the sensor frame.
    predicted : dict of str to float
        Predicted standard errors (keys of :data:`REFERENCE_ERRORS` plus ``F0_N``).
    motion_time_s : float
        Estimated time of moves, settling and dwells (and the excitation).
    excitation : Excitation or None
        The swings at the zero point for the inertia (None: no excitation).
    """

    mode: PlanMode
    poses: tuple[PlannedPose, ...]
    A_B_F: FloatArray
    axis_spread: float
    gravity_spread: float
    predicted: dict[str, float]
    motion_time_s: float
    excitation: Excitation | None = None

    def __len__(self) -> int:
        return len(self.poses)


def zero_point_orientation(R_LT_S_start: ArrayLike, gravity_dir: ArrayLike) -> FloatArray:
    """The sensor orientation with Z along gravity and the heading nearest the start's.

    ``z = u``; ``x`` = the start's X axis with its component along ``u`` removed (its Y axis
    if X is nearly vertical); ``y = z x x``.
    """
    R0 = np.asarray(R_LT_S_start, dtype=np.float64)
    u = np.asarray(gravity_dir, dtype=np.float64)
    u = u / np.linalg.norm(u)
    x = R0[:, 0] - (R0[:, 0] @ u) * u
    if np.linalg.norm(x) < 0.1:
        x = R0[:, 1] - (R0[:, 1] @ u) * u
    x = x / np.linalg.norm(x)
    return np.stack([x, np.cross(u, x), u], axis=1)


def _rot_z(angle_rad: float) -> FloatArray:
    return np.asarray(exp_so3(np.array([0.0, 0.0, angle_rad])))


def candidate_poses(
    R_zero: FloatArray, limits: PlanLimits, mode: PlanMode, rng: np.random.Generator
) -> tuple[PlannedPose, ...]:
    """One seeded candidate pose set (tilted poses first, then zero point and flip).

    Azimuths ``phi_i = phi_0 + 2 pi i / k + jitter``; tilts alternate between the upper and
    the lower half of ``[0.4, 1] max_tilt``; tool turns spread over ``+-max_tool_rotation``
    in a shuffled order; offsets are drawn in the ball of ``max_translation_m``.
    """
    k = limits.tilted_poses
    max_tilt = math.radians(limits.max_tilt_deg)
    max_psi = math.radians(limits.max_tool_rotation_deg)
    phi0 = rng.uniform(0.0, 2.0 * math.pi)
    psi_grid = np.linspace(-max_psi, max_psi, k) if k > 1 else np.zeros(1)
    psi = rng.permutation(psi_grid)
    poses: list[PlannedPose] = []
    for i in range(k):
        phi = phi0 + 2.0 * math.pi * i / k + rng.uniform(-0.3, 0.3) * math.pi / k
        band = (0.7, 1.0) if i % 2 == 0 else (0.4, 0.7)
        theta = max_tilt * rng.uniform(*band)
        axis = np.array([math.cos(phi), math.sin(phi), 0.0])
        R = R_zero @ exp_so3(theta * axis) @ _rot_z(float(psi[i]))
        poses.append(
            PlannedPose(
                f"tilt-{i + 1}",
                np.asarray(R),
                _ball(rng, limits.max_translation_m),
                math.degrees(theta),
                math.degrees(float(psi[i])),
            )
        )
    if mode != "handeye" and limits.flip:
        poses.append(PlannedPose("zero", R_zero, np.zeros(3), 0.0, 0.0))
        R_up = R_zero @ exp_so3(np.array([math.pi, 0.0, 0.0]))
        poses.append(PlannedPose("flip", np.asarray(R_up), np.zeros(3), 180.0, 0.0))
    return tuple(poses)


def _ball(rng: np.random.Generator, radius: float) -> FloatArray:
    v = rng.normal(size=3)
    n = float(np.linalg.norm(v))
    return np.zeros(3) if n == 0.0 or radius == 0.0 else v / n * radius * rng.uniform() ** (1 / 3)


def flange_targets(
    poses: tuple[PlannedPose, ...], p_LT_S_start: ArrayLike, prior: Prior
) -> FloatArray:
    """``A_B_F = A_LT_B^-1 A_LT_S A_F_S^-1`` of every pose, shape (N, 4, 4)."""
    p0 = np.asarray(p_LT_S_start, dtype=np.float64)
    A_LT_S = make_transform(
        np.stack([p.R_LT_S for p in poses]), np.stack([p0 + p.offset_m for p in poses])
    )
    return np.asarray(invert(prior.A_LT_B) @ A_LT_S @ invert(prior.A_F_S))


def check_workspace(A_B_F: FloatArray, limits: PlanLimits) -> list[int]:
    """Indices of flange targets outside the workspace box."""
    p = A_B_F[:, :3, 3]
    lo, hi = np.asarray(limits.workspace_min_m), np.asarray(limits.workspace_max_m)
    return [int(i) for i in np.flatnonzero(np.any((p < lo) | (p > hi), axis=1))]


# --------------------------------------------------------------------------------------------
# Predicted standard errors
# --------------------------------------------------------------------------------------------


def _pose_residual(X: FloatArray, Y: FloatArray, B: FloatArray, C: FloatArray) -> FloatArray:
    """``r = (log(R_P^T R_C), t_C - t_P)`` with ``P = Y B X``, shape (N, 6)."""
    P = Y @ B @ X
    rot = log_so3(np.swapaxes(P[:, :3, :3], 1, 2) @ C[:, :3, :3])
    return np.concatenate([rot, C[:, :3, 3] - P[:, :3, 3]], axis=1)


def _perturb(T: FloatArray, tangent: FloatArray) -> FloatArray:
    # T' = (exp(omega) R, t + delta_t), both in T's parent frame
    return make_transform(exp_so3(tangent[:3]) @ T[:3, :3], T[:3, 3] + tangent[3:])


def predict_global_model_std(
    A_B_F: ArrayLike, prior: Prior, noise: PoseNoise
) -> dict[str, FloatArray]:
    """First-order standard errors of the refined ``A_F_S`` and ``A_LT_B`` for these poses.

    The Jacobian of the residuals in the 12 tangent parameters is taken by central
    differences (step 1e-7) at the prior frames, with noise-free poses
    ``C_i = Y B_i X``.

    Returns
    -------
    dict
        ``A_F_S_rotation_deg``, ``A_F_S_translation_mm``, ``A_LT_B_rotation_deg``,
        ``A_LT_B_translation_mm``: per axis, shape (3,); ``covariance`` (12, 12).

    Raises
    ------
    EstimationError
        If the poses leave the model unobservable (singular information matrix).
    """
    B = check_transform(A_B_F, "A_B_F")
    X, Y = prior.A_F_S, prior.A_LT_B
    C = Y @ B @ X
    A_LT_T = C @ invert(prior.A_T_S)
    sigma = noise.residual_covariances(A_LT_T, prior.A_T_S, B, X, Y)
    W = np.linalg.inv(sigma)
    h = 1e-7
    J = np.zeros((B.shape[0], 6, 12))
    for j in range(12):
        d = np.zeros(12)
        d[j] = h
        r_plus = _pose_residual(_perturb(X, d[:6]), _perturb(Y, d[6:]), B, C)
        r_minus = _pose_residual(_perturb(X, -d[:6]), _perturb(Y, -d[6:]), B, C)
        J[:, :, j] = (r_plus - r_minus) / (2.0 * h)
    info = np.einsum("nij,njk,nkl->il", np.swapaxes(J, 1, 2), W, J)
    cov = _inverse(info, "the hand-eye poses")
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return {
        "A_F_S_rotation_deg": np.degrees(std[0:3]),
        "A_F_S_translation_mm": std[3:6] * 1e3,
        "A_LT_B_rotation_deg": np.degrees(std[6:9]),
        "A_LT_B_translation_mm": std[9:12] * 1e3,
        "covariance": cov,
    }


def predict_payload_std(
    R_P_S: ArrayLike, payload: PayloadParams, noise: PlanNoise
) -> dict[str, Any]:
    """First-order standard errors of the joint payload fit for these sensor orientations.

    Jacobian per pose (``F_G = R^T g``)::

        dF/dg = R^T, dF/dF0 = I;  dM/dg = S(x) R^T, dM/dx = -S(F_G), dM/dM0 = I

    whitened by ``sigma_F / sqrt(n)`` and ``sigma_M / sqrt(n)``.

    Returns
    -------
    dict
        ``weight_N`` (float), ``cog_mm``, ``F0_N``, ``M0_Nm`` (shape (3,)), ``covariance``.
    """
    R = np.asarray(R_P_S, dtype=np.float64)
    k = R.shape[0]
    g = payload.weight_N * payload.gravity_dir / np.linalg.norm(payload.gravity_dir)
    Rt = np.swapaxes(R, 1, 2)
    sf = noise.force_N / math.sqrt(noise.ft_samples)
    sm = noise.torque_Nm / math.sqrt(noise.ft_samples)
    J = np.zeros((k, 6, 12))
    eye = np.broadcast_to(np.eye(3), (k, 3, 3))
    J[:, :3, 0:3] = Rt / sf
    J[:, :3, 3:6] = eye / sf
    J[:, 3:, 0:3] = skew(payload.cog_m) @ Rt / sm
    J[:, 3:, 6:9] = -skew(Rt @ g) / sm
    J[:, 3:, 9:12] = eye / sm
    Jf = J.reshape(6 * k, 12)
    cov = _inverse(Jf.T @ Jf, "the payload poses")
    u = g / np.linalg.norm(g)
    diag = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return {
        "weight_N": float(np.sqrt(max(float(u @ cov[0:3, 0:3] @ u), 0.0))),
        "F0_N": diag[3:6],
        "cog_mm": diag[6:9] * 1e3,
        "M0_Nm": diag[9:12],
        "covariance": cov,
    }


def _inverse(info: FloatArray, what: str) -> FloatArray:
    if np.linalg.cond(info) > 1e14:
        raise EstimationError(f"{what} leave the model unobservable (singular information)")
    return np.asarray(np.linalg.inv(info))


def gravity_spread(R_P_S: FloatArray, gravity_dir: FloatArray) -> float:
    """Smallest eigenvalue of the second moment of the gravity directions in the sensor
    frame, ``d_i = R_i^T u`` (0 when they lie in a plane; 1/3 when spread evenly)."""
    d = np.swapaxes(R_P_S, 1, 2) @ (gravity_dir / np.linalg.norm(gravity_dir))
    return float(np.linalg.eigvalsh(d.T @ d / d.shape[0])[0])


def motion_time_s(
    A_B_F: FloatArray,
    start: FloatArray,
    *,
    speed_m_s: float,
    accel_m_s2: float,
    angular_speed_deg_s: float,
    angular_accel_deg_s2: float,
    per_pose_s: float,
) -> float:
    """Moves (:func:`move_duration_s`) from ``start`` through every target, plus
    ``per_pose_s`` (settling and dwell) at each."""
    total, current = 0.0, start
    for target in A_B_F:
        total += move_duration_s(
            current,
            target,
            speed_m_s=speed_m_s,
            accel_m_s2=accel_m_s2,
            angular_speed_deg_s=angular_speed_deg_s,
            angular_accel_deg_s2=angular_accel_deg_s2,
        )
        total += per_pose_s
        current = target
    return total


def move_duration_s(
    A0: FloatArray,
    A1: FloatArray,
    *,
    speed_m_s: float,
    accel_m_s2: float,
    angular_speed_deg_s: float,
    angular_accel_deg_s2: float,
) -> float:
    """Duration of a quintic (minimum-jerk) move within speed and acceleration limits.

    A quintic over distance ``d`` in time ``T`` peaks at speed ``15 d / (8 T)`` and at
    acceleration ``10 d / (sqrt(3) T^2)``, so ``T = max(15 d / (8 v), sqrt(10 d / (sqrt(3) a)))``
    for translation and rotation alike (the longer one sets it).
    """
    d = float(np.linalg.norm(A1[:3, 3] - A0[:3, 3]))
    angle = float(np.linalg.norm(log_so3(A0[:3, :3].T @ A1[:3, :3])))
    w, alpha = math.radians(angular_speed_deg_s), math.radians(angular_accel_deg_s2)
    peak_accel = 10.0 / math.sqrt(3.0)
    return max(
        15.0 * d / (8.0 * speed_m_s),
        math.sqrt(peak_accel * d / accel_m_s2),
        15.0 * angle / (8.0 * w),
        math.sqrt(peak_accel * angle / alpha),
        0.1,
    )


@dataclass(frozen=True)
class MotionBudget:
    """Speed and acceleration limits and per-pose times the plan's time estimate uses."""

    speed_m_s: float = 0.1
    accel_m_s2: float = 0.3
    angular_speed_deg_s: float = 30.0
    angular_accel_deg_s2: float = 60.0
    settle_s: float = 1.0
    dwell_s: float = 2.0


def predictions(
    mode: PlanMode, A_B_F: FloatArray, R_LT_S: FloatArray, prior: Prior, noise: PlanNoise
) -> dict[str, float]:
    """The largest per-axis predicted standard error of each quantity the mode solves."""
    out: dict[str, float] = {}
    if mode in ("handeye", "all"):
        gm = predict_global_model_std(A_B_F, prior, noise.averaged_pose_noise())
        for key in (
            "A_F_S_rotation_deg",
            "A_F_S_translation_mm",
            "A_LT_B_rotation_deg",
            "A_LT_B_translation_mm",
        ):
            out[key] = float(np.max(gm[key]))
    if mode in ("payload", "all"):
        pl = predict_payload_std(R_LT_S, prior.payload, noise)
        out["weight_N"] = float(pl["weight_N"])
        out["cog_mm"] = float(np.max(pl["cog_mm"]))
        out["F0_N"] = float(np.max(pl["F0_N"]))
    return out


def plan_calibration(
    mode: PlanMode,
    A_B_F_start: ArrayLike,
    A_LT_S_start: ArrayLike,
    prior: Prior,
    limits: PlanLimits,
    *,
    noise: PlanNoise | None = None,
    budget: MotionBudget | None = None,
    seed: int = 0,
    candidates: int = DEFAULT_CANDIDATES,
    excitation: bool = False,
) -> CalibrationPlan:
    """Plan the pose set of a calibration run around the current pose.

    Among ``candidates`` seeded pose sets (:func:`candidate_poses`) whose flange targets lie
    in the workspace, the one with the smallest conditioning cost is kept: the largest
    predicted standard error divided by its :data:`REFERENCE_ERRORS` scale.

    Parameters
    ----------
    mode : {"handeye", "payload", "all"}
    A_B_F_start : array_like (4, 4)
        The flange pose the robot reports now.
    A_LT_S_start : array_like (4, 4)
        The sensor pose the tracker sees now (``A_LT_T A_T_S``).
    prior : Prior
    limits : PlanLimits
    noise : PlanNoise, optional
    budget : MotionBudget, optional
    seed : int
    candidates : int
    excitation : bool
        Add the excitation for the inertia at the zero point (modes with the flip only:
        ``payload`` and ``all``).

    Raises
    ------
    EstimationError
        When no candidate fits the workspace, or all leave the model unobservable.
    """
    noise = noise or PlanNoise()
    budget = budget or MotionBudget()
    start = check_transform(A_B_F_start, "A_B_F_start")
    S0 = check_transform(A_LT_S_start, "A_LT_S_start")
    R_zero = zero_point_orientation(S0[:3, :3], prior.gravity_dir)
    rng = np.random.default_rng(seed)
    best: tuple[float, tuple[PlannedPose, ...], FloatArray, dict[str, float]] | None = None
    rejected = 0
    for _ in range(candidates):
        poses = candidate_poses(R_zero, limits, mode, rng)
        A = flange_targets(poses, S0[:3, 3], prior)
        if check_workspace(A, limits):
            rejected += 1
            continue
        R = np.stack([p.R_LT_S for p in poses])
        try:
            predicted = predictions(mode, A, R, prior, noise)
        except EstimationError:
            rejected += 1
            continue
        cost = max(v / REFERENCE_ERRORS[k] for k, v in predicted.items() if k in REFERENCE_ERRORS)
        if best is None or cost < best[0]:
            best = (cost, poses, A, predicted)
    if best is None:
        raise EstimationError(
            f"none of {candidates} candidate pose sets fits the workspace box "
            f"{limits.workspace_min_m} .. {limits.workspace_max_m} m around the start; "
            "move the robot to the middle of its free space or widen [calibrate] workspace_*"
        )
    _, poses, A, predicted = best
    R = np.stack([p.R_LT_S for p in poses])
    diversity = measure_rotation_diversity(relative_motions(A, A @ prior.A_F_S)[0])
    swings = (
        plan_excitation(limits, budget.angular_speed_deg_s, budget.angular_accel_deg_s2)
        if excitation and any(p.label == "zero" for p in poses)
        else None
    )
    return CalibrationPlan(
        mode=mode,
        poses=poses,
        A_B_F=A,
        axis_spread=float(np.min(diversity.axis_spread)),
        gravity_spread=gravity_spread(R, prior.gravity_dir),
        predicted=predicted,
        motion_time_s=motion_time_s(
            A,
            start,
            speed_m_s=budget.speed_m_s,
            accel_m_s2=budget.accel_m_s2,
            angular_speed_deg_s=budget.angular_speed_deg_s,
            angular_accel_deg_s2=budget.angular_accel_deg_s2,
            per_pose_s=budget.settle_s + budget.dwell_s,
        )
        + (swings.duration_s + budget.settle_s if swings is not None else 0.0),
        excitation=swings,
    )
