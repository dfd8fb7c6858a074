"""Online gravity compensation: the external wrench from the measured one and the pose.

With the payload model of :mod:`ftbridge.estimator.payload`, in the sensor frame S::

    F_ext = F_m - F0 - F_G,              F_G = R_P_S^T g_P
    M_ext = M_m - M0 - x_cog x F_G

:meth:`GravityCompensator.compensate` is the per-sample path. For one sample, arithmetic on
Python floats prepared at construction is faster than numpy on 3-vectors (about 1.4 us
against 2.2 us for ``w - offsets - J @ (g @ R)`` on the development machine; ``np.cross``
alone costs several microseconds), so the equations are written out per component there.
:meth:`GravityCompensator.compensate_batch` is the vectorised form of the same equations.
Neither checks that ``R_P_S`` is a rotation: the caller's pose source guarantees it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge import sample_core
from ftbridge.estimator.frames import skew
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]


class GravityCompensator:
    """Remove a payload's weight and the sensor's zero offsets from measured wrenches.

    Parameters
    ----------
    payload : PayloadParams
        Weight, centre of gravity, zero offsets and gravity direction.
    """

    def __init__(self, payload: PayloadParams) -> None:
        self._payload = payload
        self._gx, self._gy, self._gz = payload.gravity_vector.tolist()
        self._cx, self._cy, self._cz = payload.cog_m.tolist()
        self._F0x, self._F0y, self._F0z = payload.F0_N.tolist()
        self._M0x, self._M0y, self._M0z = payload.M0_Nm.tolist()
        # (F_G, M_G) = J F_G with J = [I; S(x_cog)], shape (6, 3)
        self._gravity_to_wrench = np.vstack([np.eye(3), skew(payload.cog_m)])
        self._offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
        core = sample_core.compiled()
        # The compiled twin of compensate (ftbridge.sample_core), or None; its constants in
        # the order it reads them.
        self._core_compensate = None if core is None else core.gravity_compensate
        self._constants = (
            *payload.gravity_vector.tolist(),
            *payload.cog_m.tolist(),
            *payload.F0_N.tolist(),
            *payload.M0_Nm.tolist(),
        )

    @property
    def payload(self) -> PayloadParams:
        """The payload model the compensator removes."""
        return self._payload

    def compensate(self, wrench: ArrayLike, R_P_S: ArrayLike) -> FloatArray:
        """External wrench of one sample.

        Parameters
        ----------
        wrench : array_like, shape (6,)
            Measured ``(F_m, M_m)`` in the sensor frame, N and N*m.
        R_P_S : array_like, shape (3, 3)
            Sensor orientation in the pose frame.

        Returns
        -------
        ndarray, shape (6,)
            ``(F_ext, M_ext)`` in the sensor frame.
        """
        if self._core_compensate is not None:
            out: FloatArray | None = self._core_compensate(self._constants, wrench, R_P_S)
            if out is not None:  # None: not the shapes below (refused there)
                return out
        w = np.asarray(wrench, dtype=np.float64)
        R = np.asarray(R_P_S, dtype=np.float64)
        if w.shape != (6,) or R.shape != (3, 3):
            raise ValueError(f"expected wrench (6,) and R_P_S (3, 3), got {w.shape} and {R.shape}")
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        fx, fy, fz, mx, my, mz = w.tolist()
        gx, gy, gz = self._gx, self._gy, self._gz
        cx, cy, cz = self._cx, self._cy, self._cz
        # F_G = R_P_S^T g_P
        Gx = r00 * gx + r10 * gy + r20 * gz
        Gy = r01 * gx + r11 * gy + r21 * gz
        Gz = r02 * gx + r12 * gy + r22 * gz
        # F_ext = F_m - F0 - F_G,  M_ext = M_m - M0 - x_cog x F_G
        return np.array(
            (
                fx - self._F0x - Gx,
                fy - self._F0y - Gy,
                fz - self._F0z - Gz,
                mx - self._M0x - (cy * Gz - cz * Gy),
                my - self._M0y - (cz * Gx - cx * Gz),
                mz - self._M0z - (cx * Gy - cy * Gx),
            )
        )

    def compensate_batch(self, wrenches: ArrayLike, R_P_S: ArrayLike) -> FloatArray:
        """External wrenches of many samples.

        Parameters
        ----------
        wrenches : array_like, shape (N, 6)
            Measured ``(F_m, M_m)`` in the sensor frame.
        R_P_S : array_like, shape (N, 3, 3)
            Sensor orientation in the pose frame at each sample.

        Returns
        -------
        ndarray, shape (N, 6)
        """
        W = np.asarray(wrenches, dtype=np.float64)
        R = np.asarray(R_P_S, dtype=np.float64)
        if W.ndim != 2 or W.shape[1] != 6 or R.shape != (W.shape[0], 3, 3):
            raise ValueError(
                f"expected wrenches (N, 6) and R_P_S (N, 3, 3), got {W.shape} and {R.shape}"
            )
        # F_G = R_P_S^T g_P
        F_G = np.einsum("nji,j->ni", R, self._payload.gravity_vector)
        # (F_ext, M_ext) = (F_m, M_m) - (F0, M0) - [I; S(x_cog)] F_G
        return np.asarray(W - self._offsets - F_G @ self._gravity_to_wrench.T, dtype=np.float64)
