"""Joint angles for the emulated EGM controller: a six-axis arm with a spherical wrist.

The virtual cell's world model knows the flange pose only. A controller reports six joint
angles besides it, so the EGM emulator derives them from this model: the inverse
kinematics of the reported flange pose, so that ``forward(joints)`` is the reported pose
(to rounding). The joints are those of this model, not of any calibrated robot; in joint
guidance (``EGMRunJoint``) the emulator maps commanded joints to a flange pose with
:meth:`SixAxisArm.forward`.

Geometry (ABB's usual layout; lengths in m, angles in radians here, degrees on the wire)::

    A_B_F = Rz(q1) Tz(d1) Tx(a1) Ry(q2) Tz(a2) Ry(q3) Tz(a3) Tx(d4)
            Rx(q4) Ry(q5) Rx(q6) Tx(d6) Ry(pi/2)

At zero the lower arm stands vertical, the forearm points forward along the base's x and
the flange's z axis (tool0) points forward too. Positive q2 leans the lower arm forward,
positive q3 lowers the forearm, as on ABB arms. The wrist centre is
``p_w = p_F - d6 z_F``.

Of the up to eight solutions the model gives the one with the arm in front of the base
(``q1 = atan2(y_w, x_w)``) and the elbow up; of the two wrist solutions the one nearer the
previous joints, each angle on the turn nearest its previous value (continuity along a
path; axes 4 and 6 turn beyond 180 deg); without previous joints ``q5 >= 0`` and every
angle in (-180, 180]. Joint limits are not modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

#: sin(q5) below this is the wrist singularity (axes 4 and 6 aligned): q4 is set to 0.
_WRIST_SINGULAR = 1e-9


def _rx(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> FloatArray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


_R_WRIST_TO_FLANGE = _ry(math.pi / 2)


def _wrap(angle: float) -> float:
    """``angle`` in ``(-pi, pi]``."""
    return math.pi - (math.pi - angle) % (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class SixAxisArm:
    """Link lengths of the model (m), see the module docstring.

    Parameters
    ----------
    d1 : float
        Height of axis 2 above the base.
    a1 : float
        Forward offset of axis 2 from axis 1.
    a2 : float
        Lower arm: axis 2 to axis 3.
    a3 : float
        Offset of the forearm above axis 3.
    d4 : float
        Forearm: axis 3 to the wrist centre, along the forearm.
    d6 : float
        Wrist centre to the flange.
    """

    d1: float
    a1: float
    a2: float
    a3: float
    d4: float
    d6: float

    def __post_init__(self) -> None:
        for name in ("d1", "a1", "a2", "a3", "d4", "d6"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite length >= 0, got {value!r}")
        if self.a2 <= 0.0 or math.hypot(self.a3, self.d4) <= 0.0:
            raise ValueError("the lower arm (a2) and the forearm (a3, d4) must have a length")

    def forward(self, joints_deg: ArrayLike) -> FloatArray:
        """Flange pose ``A_B_F`` (shape (4, 4), m) of six joint angles in degrees.

        Raises
        ------
        ValueError
            Unless ``joints_deg`` holds six finite values.
        """
        q = [math.radians(float(v)) for v in np.asarray(joints_deg, dtype=np.float64).ravel()]
        if len(q) != 6 or not all(math.isfinite(v) for v in q):
            raise ValueError(f"expected six finite joint angles, got {joints_deg!r}")
        R1 = _rz(q[0])
        R3 = R1 @ _ry(q[1] + q[2])
        # p_w = Rz(q1) ([a1, 0, d1] + Ry(q2) [0, 0, a2] + Ry(q2 + q3) [d4, 0, a3])
        p_w = (
            R1 @ np.array([self.a1, 0.0, self.d1])
            + R1 @ _ry(q[1]) @ np.array([0.0, 0.0, self.a2])
            + R3 @ np.array([self.d4, 0.0, self.a3])
        )
        R_w = R3 @ _rx(q[3]) @ _ry(q[4]) @ _rx(q[5])
        A = np.eye(4)
        A[:3, :3] = R_w @ _R_WRIST_TO_FLANGE
        A[:3, 3] = p_w + self.d6 * R_w[:, 0]
        return A

    def inverse(
        self, A_B_F: FloatArray, previous_deg: ArrayLike | None = None
    ) -> tuple[float, ...] | None:
        """Six joint angles in degrees that put the flange at ``A_B_F``, or None when the
        wrist centre is out of the arm's reach (or on axis 1, where q1 is undefined).

        Parameters
        ----------
        A_B_F : ndarray, shape (4, 4)
            Flange pose in the base frame, m.
        previous_deg : array_like, shape (6,), optional
            The joints of the previous pose: picks the nearer wrist solution.
        """
        R = np.asarray(A_B_F, dtype=np.float64)[:3, :3]
        p_w = np.asarray(A_B_F, dtype=np.float64)[:3, 3] - self.d6 * R[:, 2]
        if math.hypot(p_w[0], p_w[1]) < 1e-9:
            return None
        q1 = math.atan2(p_w[1], p_w[0])
        # In the arm's plane, from axis 2: r forward, s up.
        r = math.hypot(p_w[0], p_w[1]) - self.a1
        s = p_w[2] - self.d1
        L = math.hypot(self.a3, self.d4)
        beta = math.atan2(self.a3, self.d4)
        # |p|^2 = a2^2 + L^2 + 2 a2 L sin(beta - q3)
        D = (r * r + s * s - self.a2**2 - L * L) / (2.0 * self.a2 * L)
        if abs(D) > 1.0:
            return None
        q3 = beta - math.asin(D)  # elbow up
        gamma = q3 - beta
        # r = u sin q2 + v cos q2, s = u cos q2 - v sin q2
        u, v = self.a2 - L * math.sin(gamma), L * math.cos(gamma)
        q2 = math.atan2(r, s) - math.atan2(v, u)
        # Rx(q4) Ry(q5) Rx(q6) = (Rz(q1) Ry(q2 + q3))^T R_F Ry(pi/2)^T
        M = (_rz(q1) @ _ry(q2 + q3)).T @ R @ _R_WRIST_TO_FLANGE.T
        sin_q5 = math.hypot(M[1, 0], M[2, 0])
        q5 = math.atan2(sin_q5, M[0, 0])
        if sin_q5 < _WRIST_SINGULAR:
            # Axes 4 and 6 aligned: only q4 + q6 (q5 = 0) or q6 - q4 (q5 = pi) is defined.
            q4 = 0.0
            q6 = math.atan2(M[2, 1], M[1, 1]) if M[0, 0] > 0 else math.atan2(-M[2, 1], M[1, 1])
            wrists = [(q4, q5, q6)]
        else:
            q4 = math.atan2(M[1, 0], -M[2, 0])
            q6 = math.atan2(M[0, 1], M[0, 2])
            wrists = [(q4, q5, q6), (_wrap(q4 + math.pi), -q5, _wrap(q6 + math.pi))]
        arm = (q1, q2, q3)
        solutions = [tuple(math.degrees(_wrap(a)) for a in (*arm, *w)) for w in wrists]
        if previous_deg is None:
            return solutions[0]
        previous = [float(v) for v in np.asarray(previous_deg, dtype=np.float64).ravel()]

        def steps(joints: tuple[float, ...]) -> list[float]:
            return [
                math.degrees(_wrap(math.radians(j - p)))
                for j, p in zip(joints, previous, strict=True)
            ]

        nearest = min(solutions, key=lambda joints: sum(abs(d) for d in steps(joints)))
        # Each angle on the turn nearest the previous one (axes 4 and 6 turn beyond 180 deg).
        return tuple(p + d for p, d in zip(previous, steps(nearest), strict=True))


#: The nominal geometry of an ABB IRB 6640-180/2.55 (the paper cell's robot) as public robot
#: descriptions give it (ROS-Industrial's abb_irb6640 support package); not a calibration.
IRB_6640 = SixAxisArm(d1=0.780, a1=0.320, a2=1.075, a3=0.200, d4=1.1425, d6=0.200)
