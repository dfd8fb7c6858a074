"""Online compensation with the effects ``ftbridge analyze`` found.

The calibration file's ``effects`` object holds, by DATASET.md name, what the analysis
fitted; :class:`EffectParams` validates it, :class:`EffectCompensator` applies it per sample
on top of the paper's model (:mod:`ftbridge.estimator.compensator`)::

    offsets(t) = (F0, M0) + rate (t - t_start)        bias_drift, per = "s"
               = (F0, M0) + rate (T - temp_ref_c)     bias_drift, per = "K" (needs temp_c)
    L          = [I; S(c)] F_G,   F_G = R_P_S^T g_P   gravity load (tilt: in g_P's direction)
    lp        += (1 - exp(-dt / tau_s)) (L - lp)      creep state, settled at the first sample
    w_ext      = w - offsets - (L - fraction (L - lp)) - dK F_G

``time_offset`` is applied where the pose is looked up (the pipeline asks the pose
synchroniser for the pose at ``t + offset_s``); ``gravity_tilt`` is the payload's
``gravity_dir``. ``t_start`` is the first sample compensated with this calibration: a
time drift counts from when the calibration (or a tare) was put in use. The ``inertial``
effect (which needs the pose's second derivatives) is not applied online yet: it is
accepted in the file and reported by :attr:`EffectParams.not_applied`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import skew
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Effects the online compensator applies.
APPLIED = ("time_offset", "bias_drift", "gravity_tilt", "sensor_gain", "creep")
#: Effects accepted in a calibration file but not applied online.
NOT_APPLIED = ("inertial",)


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
    not_applied : tuple of str
        Effects in the file that are not applied online.
    """

    offset_s: float = 0.0
    drift_rate: FloatArray = field(default_factory=lambda: np.zeros(6))
    drift_per: str = "s"
    temp_ref_c: float = 0.0
    dK: FloatArray = field(default_factory=lambda: np.zeros((6, 3)))
    creep_tau_s: float = 10.0
    creep_fraction: float = 0.0
    not_applied: tuple[str, ...] = ()

    @classmethod
    def from_effects(cls, effects: Mapping[str, object]) -> EffectParams:
        """Validate a calibration's ``effects`` object.

        Raises
        ------
        ValueError
            Naming the effect and key that is wrong, or an unknown effect.
        """
        out: dict[str, object] = {}
        skipped: list[str] = []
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
                elif name in NOT_APPLIED:
                    skipped.append(name)
                else:
                    raise ValueError(f"unknown effect {name!r}")
            except KeyError as err:
                raise ValueError(f"{name}: missing parameter {err.args[0]!r}") from err
        return cls(not_applied=tuple(skipped), **out)  # type: ignore[arg-type]

    @property
    def empty(self) -> bool:
        """True when nothing beyond the paper's model is applied."""
        return (
            self.offset_s == 0.0
            and not np.any(self.drift_rate)
            and not np.any(self.dK)
            and self.creep_fraction == 0.0
        )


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
        self._K = self._B + effects.dK
        self._offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
        self._t_start: float | None = None
        self._t_last = 0.0
        self._lp: FloatArray | None = None

    @property
    def payload(self) -> PayloadParams:
        """The payload model."""
        return self._payload

    def reset(self) -> None:
        """Start the drift clock and the creep state again at the next sample."""
        self._t_start = None
        self._lp = None

    def compensate(
        self, wrench: ArrayLike, R_P_S: ArrayLike, t_s: float, temp_c: float | None = None
    ) -> FloatArray:
        """External wrench of one sample at time ``t_s`` (s, any clock, ascending).

        ``temp_c`` is the sensor temperature; a per-kelvin drift is not corrected without it.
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
        if fx.creep_fraction > 0.0:
            if self._lp is None:
                self._lp = load.copy()
            else:
                # lp += (1 - beta) (L - lp),  beta = exp(-dt / tau)
                beta = math.exp(-max(t_s - self._t_last, 0.0) / fx.creep_tau_s)
                self._lp += (1.0 - beta) * (load - self._lp)
            reading = (self._K @ F_G) - fx.creep_fraction * (load - self._lp)
        else:
            reading = self._K @ F_G
        self._t_last = t_s
        return np.asarray(w - offsets - reading)
