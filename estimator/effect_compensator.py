"""Online compensation with the effects ``ftbridge analyze`` found.

The calibration file's ``effects`` object holds, by docs/dataset.md name, what the analysis
fitted; :class:`EffectParams` validates it, :class:`EffectCompensator` applies it per sample
on top of the paper's model (:mod:`ftbridge.estimator.compensator`)::

    offsets(t) = (F0, M0) + rate (t - t_start)        bias_drift, per = "s"
               = (F0, M0) + rate (T - temp_ref_c)     bias_drift, per = "K" (needs temp_c)
    L          = [I; S(c)] F_G,   F_G = R_P_S^T g_P   gravity load (tilt: in g_P's direction)
    lp        += (1 - exp(-dt / tau_s)) (L - lp)      creep state, settled at the first sample
    w_ext      = w - offsets - (L - fraction (L - lp)) - dK F_G

``inertial`` adds ``F = -m a_c``, ``a_c = a_S + alpha x c + w x (w x c)``,
``M = c x F - J alpha - w x (J w)`` to ``L``, with the motion from :class:`MotionEstimator`:
a causal local quadratic fit over the recent poses (so it lags the offline analysis's
centred derivatives a little and is noisier). ``time_offset`` is applied where the pose is
looked up (the pipeline asks the pose synchroniser for the pose at ``t + offset_s``);
``gravity_tilt`` is the payload's ``gravity_dir``. ``t_start`` is the first sample
compensated with this calibration: a time drift counts from when the calibration (or a
tare) was put in use.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import log_so3, skew
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Effects the online compensator applies.
APPLIED = ("time_offset", "bias_drift", "gravity_tilt", "sensor_gain", "creep", "inertial")
#: Spacing (s) of the poses the motion estimator keeps, and its fit spans for the
#: orientation and the position (as the offline analysis's, see effects_model).
MOTION_STEP_S = 0.01
ROTATION_SPAN_S = 0.1
POSITION_SPAN_S = 0.45


def _numbers(value: object, shape: tuple[int, ...], key: str) -> FloatArray:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{key}: expected numbers of shape {shape}: {err}") from err
    if a.shape != shape or not np.all(np.isfinite(a)):
        raise ValueError(f"{key}: expected finite numbers of shape {shape}, got {value!r}")
    return a


@dataclass(frozen=True)
class EffectParams:
    """The online part of a calibration's ``effects``.

    Attributes
    ----------
    offset_s : float
        Pose time stamps' delay against the force stream (``time_offset.offset_s``).
    drift_rate : ndarray, shape (6,)
        ``bias_drift.rate`` (zeros without the effect).
    drift_per : {"s", "K"}
    temp_ref_c : float
        Temperature at which a per-kelvin drift is zero.
    dK : ndarray, shape (6, 3)
        ``sensor_gain.dK``: the reading's extra response to the gravity force.
    creep_tau_s, creep_fraction : float
        ``creep`` (fraction 0: no creep).
    mass_kg : float
        ``inertial.mass_kg`` (0: no inertial terms).
    inertia_kgm2 : ndarray, shape (3, 3)
    """

    offset_s: float = 0.0
    drift_rate: FloatArray = field(default_factory=lambda: np.zeros(6))
    drift_per: str = "s"
    temp_ref_c: float = 0.0
    dK: FloatArray = field(default_factory=lambda: np.zeros((6, 3)))
    creep_tau_s: float = 10.0
    creep_fraction: float = 0.0
    mass_kg: float = 0.0
    inertia_kgm2: FloatArray = field(default_factory=lambda: np.zeros((3, 3)))

    @classmethod
    def from_effects(cls, effects: Mapping[str, object]) -> EffectParams:
        """Validate a calibration's ``effects`` object.

        Raises
        ------
        ValueError
            Naming the effect and key that is wrong, or an unknown effect.
        """
        out: dict[str, object] = {}
        for name, value in effects.items():
            if not isinstance(value, Mapping):
                raise ValueError(f"{name}: expected an object of parameters")
            p = value.get("params", value)
            if not isinstance(p, Mapping):
                raise ValueError(f"{name}.params: expected an object")
            try:
                if name == "time_offset":
                    out["offset_s"] = float(_numbers(p["offset_s"], (), f"{name}.offset_s"))
                elif name == "bias_drift":
                    out["drift_rate"] = _numbers(p["rate"], (6,), f"{name}.rate")
                    per = p.get("per", "s")
                    if per not in ("s", "K"):
                        raise ValueError(f"{name}.per: expected 's' or 'K', got {per!r}")
                    out["drift_per"] = per
                    if per == "K":
                        out["temp_ref_c"] = float(
                            _numbers(p["temp_ref_c"], (), f"{name}.temp_ref_c")
                        )
                elif name == "sensor_gain":
                    out["dK"] = _numbers(p["dK"], (6, 3), f"{name}.dK")
                elif name == "creep":
                    tau = float(_numbers(p["tau_s"], (), f"{name}.tau_s"))
                    fraction = float(_numbers(p["fraction"], (), f"{name}.fraction"))
                    if tau <= 0.0 or not 0.0 <= fraction <= 0.5:
                        raise ValueError(f"{name}: need tau_s > 0 and 0 <= fraction <= 0.5")
                    out["creep_tau_s"], out["creep_fraction"] = tau, fraction
                elif name == "gravity_tilt":
                    pass  # in the payload's gravity_dir
                elif name == "inertial":
                    out["mass_kg"] = float(_numbers(p["mass_kg"], (), f"{name}.mass_kg"))
                    J = _numbers(p["inertia_kgm2"], (3, 3), f"{name}.inertia_kgm2")
                    if not np.allclose(J, J.T, atol=1e-9):
                        raise ValueError(f"{name}.inertia_kgm2: must be symmetric")
                    out["inertia_kgm2"] = J
                else:
                    raise ValueError(f"unknown effect {name!r}")
            except KeyError as err:
                raise ValueError(f"{name}: missing parameter {err.args[0]!r}") from err
        return cls(**out)  # type: ignore[arg-type]

    @property
    def empty(self) -> bool:
        """True when nothing beyond the paper's model is applied."""
        return (
            self.offset_s == 0.0
            and not np.any(self.drift_rate)
            and not np.any(self.dK)
            and self.creep_fraction == 0.0
            and self.mass_kg == 0.0
        )


class MotionEstimator:
    """Angular rate, angular and linear acceleration of the sensor from recent poses.

    Keeps a pose every :data:`MOTION_STEP_S` and fits, at each new one, quadratics in
    time ending at it (least squares, causal)::

        phi_k = log(R_new^T R_k) = w tau_k + alpha tau_k^2 / 2     (sensor axes)
        p_k   = p0 + v tau_k + a_P tau_k^2 / 2,    a_S = R_new^T a_P

    with ``tau_k = t_k - t_new``. Until enough poses are in, the motion is zero.
    """

    def __init__(self) -> None:
        self._t: list[float] = []
        self._R: list[FloatArray] = []
        self._p: list[FloatArray] = []
        self.w = np.zeros(3)
        self.alpha = np.zeros(3)
        self.a = np.zeros(3)

    def update(self, t_s: float, R: FloatArray, p: FloatArray) -> None:
        """Take the pose at ``t_s`` (only one every ``MOTION_STEP_S`` is kept)."""
        if self._t and t_s - self._t[-1] < MOTION_STEP_S:
            return
        self._t.append(t_s)
        self._R.append(np.array(R, dtype=np.float64))
        self._p.append(np.array(p, dtype=np.float64))
        while self._t[-1] - self._t[0] > POSITION_SPAN_S + 1e-9:
            del self._t[0], self._R[0], self._p[0]
        tau = np.asarray(self._t) - t_s
        rot = tau >= -ROTATION_SPAN_S - 1e-9
        if np.count_nonzero(rot) >= 4:
            R_new_T = self._R[-1].T
            phi = log_so3(np.stack([R_new_T @ Rk for Rk, k in zip(self._R, rot, strict=True) if k]))
            c = _quadratic(tau[rot], phi)
            self.w, self.alpha = c[1], 2.0 * c[2]
        if tau.size >= 8:
            c = _quadratic(tau, np.stack(self._p))
            self.a = self._R[-1].T @ (2.0 * c[2])


def _quadratic(tau: FloatArray, y: FloatArray) -> FloatArray:
    """Least-squares ``y = c0 + c1 tau + c2 tau^2``; returns ``c`` of shape (3, m)."""
    A = np.stack([np.ones_like(tau), tau, tau * tau], axis=1)
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    return np.asarray(c)


class EffectCompensator:
    """The paper's compensation plus the online effects, one sample at a time.

    Parameters
    ----------
    payload : PayloadParams
    effects : EffectParams
    """

    def __init__(self, payload: PayloadParams, effects: EffectParams) -> None:
        self._payload = payload
        self.effects = effects
        self._g = payload.gravity_vector
        self._B = np.vstack([np.eye(3), skew(payload.cog_m)])  # L = B F_G
        self._offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
        self._t_start: float | None = None
        self._t_last = 0.0
        self._lp: FloatArray | None = None
        self._motion = MotionEstimator() if effects.mass_kg != 0.0 else None

    @property
    def payload(self) -> PayloadParams:
        """The payload model."""
        return self._payload

    def reset(self) -> None:
        """Start the drift clock and the creep state again at the next sample."""
        self._t_start = None
        self._lp = None
        if self._motion is not None:
            self._motion = MotionEstimator()

    def compensate(
        self,
        wrench: ArrayLike,
        R_P_S: ArrayLike,
        t_s: float,
        temp_c: float | None = None,
        position_m: ArrayLike | None = None,
    ) -> FloatArray:
        """External wrench of one sample at time ``t_s`` (s, any clock, ascending).

        ``temp_c`` is the sensor temperature; a per-kelvin drift is not corrected without it.
        ``position_m`` is the sensor origin in the pose frame, for the inertial terms.
        """
        w = np.asarray(wrench, dtype=np.float64)
        R = np.asarray(R_P_S, dtype=np.float64)
        F_G = R.T @ self._g  # F_G = R_P_S^T g_P
        fx = self.effects
        offsets = self._offsets
        if self._t_start is None:
            self._t_start = self._t_last = t_s
        if fx.drift_per == "s":
            offsets = offsets + fx.drift_rate * (t_s - self._t_start)
        elif temp_c is not None:
            offsets = offsets + fx.drift_rate * (temp_c - fx.temp_ref_c)
        load = self._B @ F_G
        if self._motion is not None and position_m is not None:
            self._motion.update(t_s, R, np.asarray(position_m, dtype=np.float64))
            load = load + self._inertial()
        if fx.creep_fraction > 0.0:
            if self._lp is None:
                self._lp = load.copy()
            else:
                # lp += (1 - beta) (L - lp),  beta = exp(-dt / tau)
                beta = math.exp(-max(t_s - self._t_last, 0.0) / fx.creep_tau_s)
                self._lp += (1.0 - beta) * (load - self._lp)
            reading = load + self.effects.dK @ F_G - fx.creep_fraction * (load - self._lp)
        else:
            reading = load + self.effects.dK @ F_G
        self._t_last = t_s
        return np.asarray(w - offsets - reading)

    def _inertial(self) -> FloatArray:
        """``(-m a_c, c x (-m a_c) - J alpha - w x (J w))`` at the estimated motion."""
        assert self._motion is not None
        w, alpha, a = self._motion.w, self._motion.alpha, self._motion.a
        c = self._payload.cog_m
        J = self.effects.inertia_kgm2
        F = -self.effects.mass_kg * (a + np.cross(alpha, c) + np.cross(w, np.cross(w, c)))
        M = np.cross(c, F) - J @ alpha - np.cross(w, J @ w)
        return np.concatenate([F, M])
