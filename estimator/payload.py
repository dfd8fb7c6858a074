"""The payload model shared by identification and compensation.

Measurement model (paper section 3, with zero offsets), all in the sensor frame S::

    F_m = F_G + F0
    M_m = S(x_cog) F_G + M0 = x_cog x F_G + M0
    F_G = R_P_S^T g_P,   g_P = G * u_P

where ``R_P_S`` is the sensor's orientation in the pose frame P (the tracker frame, or the
robot base frame for a robot-only pose source), ``G`` the payload weight (N) and ``u_P`` the
unit direction of gravity in P (nominally ``(0, 0, -1)``; a tilted robot base or a residual
tracker levelling error moves it).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Nominal direction of gravity in a levelled frame whose Z axis points up.
NOMINAL_GRAVITY_DIRECTION = (0.0, 0.0, -1.0)


def _vector3(value: object, name: str) -> FloatArray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be three finite numbers, got {value!r}")
    return v


@dataclass(frozen=True)
class PayloadParams:
    """Weight, centre of gravity and sensor zero offsets of an end-effector.

    Parameters
    ----------
    weight_N : float
        Payload weight ``G`` in newtons (> 0).
    cog_m : array_like, shape (3,)
        Centre of gravity ``x_cog`` in the sensor frame, metres.
    F0_N, M0_Nm : array_like, shape (3,)
        Zero offsets of the force (N) and torque (N*m) channels.
    gravity_dir : array_like, shape (3,)
        Unit direction of gravity in the pose frame; normalised on construction.
    """

    weight_N: float
    cog_m: FloatArray
    F0_N: FloatArray = field(default_factory=lambda: np.zeros(3))
    M0_Nm: FloatArray = field(default_factory=lambda: np.zeros(3))
    gravity_dir: FloatArray = field(default_factory=lambda: np.array(NOMINAL_GRAVITY_DIRECTION))

    def __post_init__(self) -> None:
        if not np.isfinite(self.weight_N) or self.weight_N <= 0.0:
            raise ValueError(f"weight_N must be a positive number, got {self.weight_N!r}")
        object.__setattr__(self, "weight_N", float(self.weight_N))
        object.__setattr__(self, "cog_m", _vector3(self.cog_m, "cog_m"))
        object.__setattr__(self, "F0_N", _vector3(self.F0_N, "F0_N"))
        object.__setattr__(self, "M0_Nm", _vector3(self.M0_Nm, "M0_Nm"))
        u = _vector3(self.gravity_dir, "gravity_dir")
        norm = float(np.linalg.norm(u))
        if norm < 0.5:
            raise ValueError(f"gravity_dir must be a direction (norm near 1), got {u.tolist()}")
        object.__setattr__(self, "gravity_dir", u / norm)

    @property
    def gravity_vector(self) -> FloatArray:
        """``g_P = G * u_P``: the payload's weight as a vector in the pose frame (N)."""
        return self.weight_N * self.gravity_dir

    #: The keys of :meth:`to_dict`'s form.
    KEYS: ClassVar[tuple[str, ...]] = ("weight_N", "cog_m", "F0_N", "M0_Nm", "gravity_dir")

    def to_dict(self) -> dict[str, object]:
        """The docs/dataset.md report form: ``weight_N``, ``cog_m``, ``F0_N``, ``M0_Nm``, and
        ``gravity_dir``."""
        return {
            "weight_N": self.weight_N,
            "cog_m": self.cog_m.tolist(),
            "F0_N": self.F0_N.tolist(),
            "M0_Nm": self.M0_Nm.tolist(),
            "gravity_dir": self.gravity_dir.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, object]) -> PayloadParams:
        """Inverse of :meth:`to_dict`; ``gravity_dir`` is optional."""
        try:
            return cls(
                weight_N=float(data["weight_N"]),  # type: ignore[arg-type]
                cog_m=np.asarray(data["cog_m"], dtype=np.float64),
                F0_N=np.asarray(data.get("F0_N", (0.0, 0.0, 0.0)), dtype=np.float64),
                M0_Nm=np.asarray(data.get("M0_Nm", (0.0, 0.0, 0.0)), dtype=np.float64),
                gravity_dir=np.asarray(
                    data.get("gravity_dir", NOMINAL_GRAVITY_DIRECTION), dtype=np.float64
                ),
            )
        except KeyError as err:
            raise ValueError(f"payload is missing the key {err.args[0]!r}") from err


def gravity_wrench(payload: PayloadParams, R_P_S: FloatArray) -> FloatArray:
    """Wrench the payload's weight puts on the sensor, without zero offsets.

    Parameters
    ----------
    payload : PayloadParams
    R_P_S : ndarray, shape (3, 3) or (N, 3, 3)
        Sensor orientation in the pose frame.

    Returns
    -------
    ndarray, shape (6,) or (N, 6)
        ``(F_G, x_cog x F_G)`` in the sensor frame.
    """
    R = np.asarray(R_P_S, dtype=np.float64)
    # F_G = R_P_S^T g_P
    F_G = np.einsum("...ji,j->...i", R, payload.gravity_vector)
    # M_G = x_cog x F_G
    M_G = np.cross(payload.cog_m, F_G)
    return np.concatenate([F_G, M_G], axis=-1)
