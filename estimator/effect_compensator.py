"""Online compensation with the effects ``ftbridge analyze`` found.

The calibration file's ``effects`` object holds, by docs/dataset.md name, what the analysis
fitted; :class:`EffectParams` validates it, :class:`EffectCompensator` applies it per sample
on top of the paper's model (:mod:`ftbridge.estimator.compensator`). It inverts the signal
chain of :mod:`ftbridge.estimator.effects_model` on the measurement, so that an external
force comes out at its size::

    offsets(t) = (F0, M0) + rate (t - t_start)        bias_drift, per = "s"
               = (F0, M0) + rate (T - temp_ref_c)     bias_drift, per = "K" (needs temp_c)
    y          = C^-1 (w - offsets(t))                 sensor_gain: the calibration error
    x          = (y - f beta lp) / (1 - f beta)        creep undone, beta = exp(-dt / tau)
    lp        += (1 - beta) (x - lp)                   creep state, settled at the first sample
    L          = [I; S(c)] F_G (+ inertial, + cable),  F_G = R_P_S^T g_P
    Lf        += (1 - exp(-dt / tau_f)) (L - Lf)       signal_filter: the model load filtered
    w_ext      = x - Lf                                (the filter is not inverted: that
                                                        would amplify the noise)

``inertial`` adds ``F = -m a_c``, ``a_c = a_S + alpha x c + w x (w x c)``,
``M = c x F - J alpha - w x (J w)`` to ``L`` (:func:`~ftbridge.estimator.inertial.inertial_wrench`),
with the motion from :class:`~ftbridge.estimator.motion.MotionEstimator`: a causal local
quadratic fit over the recent poses (its accelerations lag by half the fit's span, and it
is noisier than the offline analysis's centred derivatives). ``cable`` adds the spring of
:meth:`~ftbridge.estimator.effects_model.EffectModel` (needs the sensor position).
``time_offset`` is applied where the pose is looked up (the pipeline asks the pose
synchroniser for the pose at ``t + offset_s``); ``gravity_tilt`` is the payload's
``gravity_dir``. ``t_start`` is the first sample compensated with this calibration: a time
drift counts from when the calibration (or a tare) was put in use; the creep and filter
states start settled there (online there is no later data to estimate them from).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.estimator.frames import skew
from ftbridge.estimator.inertial import InertialCompensator
from ftbridge.estimator.motion import MotionSpans
from ftbridge.estimator.payload import PayloadParams

FloatArray = NDArray[np.float64]

#: Effects the online compensator applies.
APPLIED = (
    "time_offset",
    "bias_drift",
    "gravity_tilt",
    "sensor_gain",
    "creep",
    "inertial",
    "signal_filter",
    "cable",
)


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
    gain_matrix : ndarray, shape (6, 6) or None
        ``sensor_gain.matrix``, the calibration error ``C`` (None: from ``dK``).
    filter_tau_s : float
        ``signal_filter.tau_s`` (0: no filter).
    cable : tuple of ndarray or None
        ``cable``'s pull (3,), stiffness (3, 3), attachment point (3,), reference (3,).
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
    gain_matrix: FloatArray | None = None
    filter_tau_s: float = 0.0
    cable: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None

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
                    if "matrix" in p:
                        C = _numbers(p["matrix"], (6, 6), f"{name}.matrix")
                        if abs(np.linalg.det(C)) < 1e-6:
                            raise ValueError(f"{name}.matrix: must be invertible")
                        out["gain_matrix"] = C
                elif name == "signal_filter":
                    tau_f = float(_numbers(p["tau_s"], (), f"{name}.tau_s"))
                    if tau_f <= 0.0:
                        raise ValueError(f"{name}: need tau_s > 0")
                    out["filter_tau_s"] = tau_f
                elif name == "cable":
                    out["cable"] = (
                        _numbers(p["pull_N"], (3,), f"{name}.pull_N"),
                        _numbers(p["stiffness_N_per_m"], (3, 3), f"{name}.stiffness_N_per_m"),
                        _numbers(p["attach_m"], (3,), f"{name}.attach_m"),
                        _numbers(p["position_ref_m"], (3,), f"{name}.position_ref_m"),
                    )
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
            and self.gain_matrix is None
            and self.filter_tau_s == 0.0
            and self.cable is None
        )


class EffectCompensator:
    """The paper's compensation plus the online effects, one sample at a time.

    Parameters
    ----------
    payload : PayloadParams
    effects : EffectParams
    """

    def __init__(
        self, payload: PayloadParams, effects: EffectParams, spans: MotionSpans | None = None
    ) -> None:
        self._payload = payload
        self.effects = effects
        self._g = payload.gravity_vector
        self._B = np.vstack([np.eye(3), skew(payload.cog_m)])  # L = B F_G
        C = effects.gain_matrix
        if C is None:
            C = np.eye(6) + effects.dK @ np.linalg.pinv(self._B)  # closest to identity
        self._C_inv = np.linalg.inv(C)
        self._offsets = np.concatenate([payload.F0_N, payload.M0_Nm])
        self._t_start: float | None = None
        self._t_last = 0.0
        self._lp: FloatArray | None = None
        self._lf: FloatArray | None = None
        self._inertial = (
            InertialCompensator(effects.mass_kg, payload.cog_m, effects.inertia_kgm2, spans)
            if effects.mass_kg != 0.0
            else None
        )

    @property
    def payload(self) -> PayloadParams:
        """The payload model."""
        return self._payload

    def reset(self) -> None:
        """Start the drift clock and the creep and filter states again at the next sample."""
        self._t_start = None
        self._lp = None
        self._lf = None
        if self._inertial is not None:
            self._inertial.reset()

    def restart_motion(self) -> None:
        """Forget the motion the inertial terms are estimated from (the pose source changed),
        keeping the drift clock and the creep and filter states."""
        if self._inertial is not None:
            self._inertial.reset()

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
        ``position_m`` is the sensor origin in the pose frame, for the inertial and cable
        terms.
        """
        w = np.asarray(wrench, dtype=np.float64)
        R = np.asarray(R_P_S, dtype=np.float64)
        F_G = R.T @ self._g  # F_G = R_P_S^T g_P
        fx = self.effects
        offsets = self._offsets
        if self._t_start is None:
            self._t_start = self._t_last = t_s
        dt = max(t_s - self._t_last, 0.0)
        if fx.drift_per == "s":
            offsets = offsets + fx.drift_rate * (t_s - self._t_start)
        elif temp_c is not None:
            offsets = offsets + fx.drift_rate * (temp_c - fx.temp_ref_c)
        measured = self._C_inv @ (w - offsets)  # y = C^-1 (w - offsets)
        if fx.creep_fraction > 0.0:
            if self._lp is None:
                self._lp = measured.copy()
            # x = (y - f beta lp) / (1 - f beta);  lp += (1 - beta) (x - lp)
            beta = math.exp(-dt / fx.creep_tau_s)
            fb = fx.creep_fraction * beta
            measured = (measured - fb * self._lp) / (1.0 - fb)
            self._lp = beta * self._lp + (1.0 - beta) * measured
        load = self._B @ F_G
        if self._inertial is not None and position_m is not None:
            load = load + self._inertial.wrench(t_s, R, np.asarray(position_m, dtype=np.float64))
        if fx.cable is not None and position_m is not None:
            load = load + self._cable(R, np.asarray(position_m, dtype=np.float64))
        if fx.filter_tau_s > 0.0:
            if self._lf is None:
                self._lf = load.copy()
            self._lf += (1.0 - math.exp(-dt / fx.filter_tau_s)) * (load - self._lf)
            load = self._lf
        self._t_last = t_s
        return np.asarray(measured - load)

    def _cable(self, R: FloatArray, p: FloatArray) -> FloatArray:
        """``F_P = pull + K (p + R r - p_ref)``, ``F_S = R^T F_P``, ``M_S = r x F_S``."""
        assert self.effects.cable is not None
        pull, K, r, ref = self.effects.cable
        F_S = R.T @ (pull + K @ (p + R @ r - ref))
        return np.concatenate([F_S, np.cross(r, F_S)])

    @property
    def motion_valid(self) -> bool:
        """False while the inertial terms' motion estimate is filling its fits (after the
        start or a pose gap): the inertial wrench is then zero or from a short fit."""
        return self._inertial is None or self._inertial.valid
