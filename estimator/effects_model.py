"""The effect library of ``ftbridge analyze``: a parametric model of what a F/T cell reads.

Frames as in :mod:`ftbridge.estimator.frames`; P is the pose frame (tracker, or robot base
for a robot-only session), S the sensor. The model of the reading at force time ``t`` is
the paper's, extended by the effects of docs/dataset.md, each with its own parameters::

    d(t)   = R_P_S(t + offset_s)^T u                     gravity direction in S
    F_L    = G d - m a_c,   a_c = a_S + alpha x c + w x (w x c)        (inertial)
    M_L    = c x F_L - J alpha - w x (J w)                              (inertial)
    L      = (F_L, M_L)
    L_cr   = L - fraction (L - lowpass(L, tau_s))                       (creep)
    w_read = L_cr + dK (G d) + (F0, M0) + rate (t - t_ref or T - T_ref) (gain, drift)

``u`` is the nominal gravity direction tilted by two small angles (``gravity_tilt``);
``dK`` (6x3) is the part of a calibration-matrix error ``C = I + dC`` that gravity loading
can reveal, ``dK = dC [I; S(c)]`` (``sensor_gain``). Without an effect its terms vanish:
the baseline is the paper's model ``F = G d + F0``, ``M = c x G d + M0``.

Everything is evaluated on 50 ms window means of the F/T stream (:class:`WindowData`): the
metric of docs/dataset.md, a thousand-fold less data than the raw rate, and a mean over a
window is the model at the window's mean time to second order in the motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter, savgol_filter
from scipy.spatial.transform import Rotation, Slerp

from ftbridge.errors import DatasetError
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.frames import skew
from ftbridge.estimator.gravity import tilt_angles_deg

FloatArray = NDArray[np.float64]

#: The window of the error metric and of the analysis (s).
WINDOW_S = 0.05
#: The effects of the library, in docs/dataset.md's names.
EFFECT_NAMES = ("time_offset", "bias_drift", "inertial", "gravity_tilt", "sensor_gain", "creep")
#: A window needs at least this fraction of the F/T rows its length implies.
_MIN_WINDOW_FILL = 0.5
#: Pose streams with a gap longer than this (s) leave the windows in it out.
MAX_POSE_GAP_S = 0.2
#: Savitzky-Golay spans (s) and order of the pose derivatives used by ``inertial``: short
#: for the orientation (tracker orientation noise is small against its rates), long for
#: the position (its noise, tens of micrometres, is large against a second derivative).
_ROTATION_SPAN_S = 0.15
_POSITION_SPAN_S = 0.45
_DERIVATIVE_ORDER = 3
#: Motion evaluations a :class:`MotionSignals` keeps.
_MOTION_CACHE = 8


@dataclass(frozen=True)
class PoseStream:
    """The sensor's pose in the pose frame P over time, interpolated at any time.

    Parameters
    ----------
    name : str
        ``"tracker"`` or ``"robot"``.
    t : ndarray, shape (N,)
    A_P_S : ndarray, shape (N, 4, 4)
    nominal_gravity : ndarray, shape (3,)
        Gravity's nominal unit direction in P.
    """

    name: str
    t: FloatArray
    A_P_S: FloatArray
    nominal_gravity: FloatArray
    _slerp: Slerp = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.t.size < 2:
            raise DatasetError(f"{self.name}.csv: the analysis needs at least two poses")
        object.__setattr__(
            self, "_slerp", Slerp(self.t, Rotation.from_matrix(self.A_P_S[:, :3, :3]))
        )

    def covered(self, times: FloatArray) -> NDArray[np.bool_]:
        """Whether each time lies inside the stream and not in a gap over ``MAX_POSE_GAP_S``."""
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        i = np.clip(np.searchsorted(self.t, times), 1, self.t.size - 1)
        return np.asarray(inside & (self.t[i] - self.t[i - 1] <= MAX_POSE_GAP_S))

    def orientation(self, times: FloatArray) -> FloatArray:
        """``R_P_S`` at ``times`` (SLERP between samples, clamped at the ends), (M, 3, 3)."""
        ts = np.clip(times, self.t[0], self.t[-1])
        return np.asarray(self._slerp(ts).as_matrix(), dtype=np.float64)

    def position(self, times: FloatArray) -> FloatArray:
        """The sensor origin in P at ``times`` (linear interpolation), shape (M, 3)."""
        p = self.A_P_S[:, :3, 3]
        return np.stack([np.interp(times, self.t, p[:, k]) for k in range(3)], axis=1)


def pose_stream(dataset: Dataset, A_F_S: FloatArray | None = None) -> PoseStream:
    """The sensor pose stream of a dataset: the tracker's if it has one, else the robot's.

    ``A_P_S = A_LT_T A_T_S`` (``meta.tmac_to_sensor``, identity if absent) or
    ``A_B_F A_F_S`` (``A_F_S`` given, else ``meta.flange_to_sensor``, else identity).
    """
    if dataset.tracker is not None:
        A_T_S = dataset.meta.tmac_to_sensor
        A = dataset.tracker.transforms() @ (np.eye(4) if A_T_S is None else A_T_S)
        return PoseStream("tracker", dataset.tracker.t, A, dataset.meta.gravity_in_tracker)
    assert dataset.robot is not None
    if A_F_S is None:
        A_F_S = dataset.meta.flange_to_sensor
    A = dataset.robot.transforms() @ (np.eye(4) if A_F_S is None else A_F_S)
    return PoseStream("robot", dataset.robot.t, A, np.array([0.0, 0.0, -1.0]))


@dataclass(frozen=True)
class Motion:
    """The sensor's motion at some times, in sensor axes: what ``inertial`` needs.

    Attributes
    ----------
    R : ndarray, shape (M, 3, 3)
        ``R_P_S``.
    w, alpha, a : ndarray, shape (M, 3)
        Angular rate (rad/s), angular acceleration (rad/s^2) and the origin's linear
        acceleration (m/s^2), all in S.
    """

    R: FloatArray
    w: FloatArray
    alpha: FloatArray
    a: FloatArray


class MotionSignals:
    """Smoothed pose derivatives of a pose stream on a uniform grid, interpolated on demand.

    Poses are resampled every ``step_s`` and differentiated by Savitzky-Golay filters
    (``_ROTATION_SPAN_S``, ``_POSITION_SPAN_S``): with ``R' = R S(w)`` and
    ``R'' = R (S(w)^2 + S(alpha))``, ``w = vee(R^T R')`` and
    ``alpha = vee(skew part of R^T R'')``; ``a_S = R^T p''``.
    """

    def __init__(self, stream: PoseStream, step_s: float = 0.01) -> None:
        self._stream = stream
        grid = np.arange(stream.t[0], stream.t[-1], step_s)
        if grid.size < 8:
            grid = np.linspace(stream.t[0], stream.t[-1], 8)
            step_s = float(grid[1] - grid[0])
        R = stream.orientation(grid)
        p = stream.position(grid)
        n_rot = _savgol_length(_ROTATION_SPAN_S, step_s, grid.size)
        n_pos = _savgol_length(_POSITION_SPAN_S, step_s, grid.size)
        Rf = R.reshape(-1, 9)

        def derivative(x: FloatArray, n: int, order: int) -> FloatArray:
            return np.asarray(
                savgol_filter(x, n, _DERIVATIVE_ORDER, deriv=order, delta=step_s, axis=0)
            )

        dR = derivative(Rf, n_rot, 1).reshape(-1, 3, 3)
        ddR = derivative(Rf, n_rot, 2).reshape(-1, 3, 3)
        ddp = derivative(p, n_pos, 2)
        Rt = np.swapaxes(R, 1, 2)
        W = Rt @ dR
        A2 = Rt @ ddR
        self._grid = grid
        self._w = _vee(0.5 * (W - np.swapaxes(W, 1, 2)))
        self._alpha = _vee(0.5 * (A2 - np.swapaxes(A2, 1, 2)))
        self._a = np.einsum("nji,nj->ni", R, ddp)
        self._cache: dict[tuple[int, int], Motion] = {}

    def at(self, times: FloatArray) -> Motion:
        """The motion at ``times`` (orientation by SLERP, derivatives interpolated).

        The last few answers are kept: a fit asks for the same times again and again.
        """
        key = (times.size, hash(times.tobytes()))
        cached = self._cache.get(key)
        if cached is not None:
            return cached
        motion = self._evaluate(times)
        if len(self._cache) >= _MOTION_CACHE:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = motion
        return motion

    def _evaluate(self, times: FloatArray) -> Motion:

        def interp(x: FloatArray) -> FloatArray:
            return np.stack([np.interp(times, self._grid, x[:, k]) for k in range(3)], axis=1)

        return Motion(
            self._stream.orientation(times), interp(self._w), interp(self._alpha), interp(self._a)
        )


def _savgol_length(span_s: float, step_s: float, n_points: int) -> int:
    """An odd Savitzky-Golay window of about ``span_s`` that fits in ``n_points``."""
    n = max(round(span_s / step_s) | 1, _DERIVATIVE_ORDER + 2 | 1)
    return min(n, n_points if n_points % 2 else n_points - 1)


def _vee(S: FloatArray) -> FloatArray:
    return np.stack([S[:, 2, 1], S[:, 0, 2], S[:, 1, 0]], axis=1)


@dataclass(frozen=True)
class WindowData:
    """50 ms window means of a session's F/T stream, with the poses to go with them.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Mean F/T time of each window (s).
    wrench : ndarray, shape (K, 6)
        Mean raw wrench.
    temp_c : ndarray, shape (K,) or None
        Mean sensor temperature.
    stream : PoseStream
    motion : MotionSignals
    rows : ndarray of int, shape (K,)
        F/T rows in each window.
    skipped_windows : int
        Windows left out: too few F/T rows, or no pose (outside the pose stream or in a
        gap longer than ``MAX_POSE_GAP_S``).
    """

    t: FloatArray
    wrench: FloatArray
    temp_c: FloatArray | None
    stream: PoseStream
    motion: MotionSignals
    rows: NDArray[np.int64]
    skipped_windows: int

    def __len__(self) -> int:
        return int(self.t.size)

    def subset(self, index: NDArray[np.int64]) -> WindowData:
        """The windows ``index`` (ascending)."""
        return WindowData(
            self.t[index],
            self.wrench[index],
            None if self.temp_c is None else self.temp_c[index],
            self.stream,
            self.motion,
            self.rows[index],
            self.skipped_windows,
        )


def window_means(dataset: Dataset, stream: PoseStream, window_s: float = WINDOW_S) -> WindowData:
    """Average the F/T stream over consecutive windows of ``window_s``.

    Raises
    ------
    DatasetError
        If fewer than 50 windows have F/T rows and a pose.
    """
    ft = dataset.ft
    t0 = float(ft.t[0])
    index = np.floor((ft.t - t0) / window_s).astype(np.int64)
    n_windows = int(index[-1]) + 1
    counts = np.bincount(index, minlength=n_windows)
    sums = np.stack([np.bincount(index, ft.wrench[:, k], n_windows) for k in range(6)], axis=1)
    tsum = np.bincount(index, ft.t, n_windows)
    rate = (len(ft) - 1) / max(float(ft.t[-1] - ft.t[0]), 1e-9)
    expected = rate * window_s
    used = counts >= max(1.0, _MIN_WINDOW_FILL * expected)
    t = np.where(counts > 0, tsum / np.maximum(counts, 1), 0.0)
    used &= stream.covered(t)
    keep = np.flatnonzero(used)
    if keep.size < 50:
        raise DatasetError(
            f"only {keep.size} windows of {window_s * 1e3:.0f} ms have F/T rows and a pose: "
            "the analysis needs a session of at least a few seconds with a pose stream"
        )
    temp = None
    if ft.temp_c is not None:
        temp = np.bincount(index, ft.temp_c, n_windows)[keep] / counts[keep]
    skipped = int(np.count_nonzero(counts > 0) - keep.size)
    return WindowData(
        t[keep],
        sums[keep] / counts[keep, None],
        temp,
        stream,
        MotionSignals(stream),
        counts[keep].astype(np.int64),
        skipped,
    )


# --------------------------------------------------------------------------------------------
# The parametric model
# --------------------------------------------------------------------------------------------

#: Parameter blocks of each effect: (name, size). ``bias_drift`` is one of two variants.
_BLOCKS: dict[str, tuple[tuple[str, int], ...]] = {
    "base": (("weight_N", 1), ("F0_N", 3), ("cog_m", 3), ("M0_Nm", 3)),
    "time_offset": (("offset_s", 1),),
    "bias_drift": (("rate", 6),),
    "inertial": (("mass_kg", 1), ("inertia", 6)),
    "gravity_tilt": (("tilt_rad", 2),),
    "sensor_gain": (("dK", 18),),
    "creep": (("fraction", 1), ("log_tau_s", 1)),
}


@dataclass(frozen=True)
class Structure:
    """Which effects a model has, and the fixed references of its terms.

    Parameters
    ----------
    effects : tuple of str
        Effect names from :data:`EFFECT_NAMES`, in the order they were added.
    drift_per : {"s", "K"}
        What ``bias_drift`` is linear in: time or temperature.
    t_ref, temp_ref : float
        Time and temperature at which the drift is zero (the fit session's start).
    nominal_gravity : ndarray, shape (3,)
    """

    effects: tuple[str, ...]
    drift_per: str = "s"
    t_ref: float = 0.0
    temp_ref: float = 0.0
    nominal_gravity: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))

    def with_effect(self, name: str, drift_per: str | None = None) -> Structure:
        """This structure with one more effect."""
        return Structure(
            (*self.effects, name),
            drift_per if drift_per is not None else self.drift_per,
            self.t_ref,
            self.temp_ref,
            self.nominal_gravity,
        )

    def without(self, name: str) -> Structure:
        """This structure without effect ``name``."""
        kept = tuple(e for e in self.effects if e != name)
        return Structure(kept, self.drift_per, self.t_ref, self.temp_ref, self.nominal_gravity)

    def blocks(self) -> list[tuple[str, str, int]]:
        """``(effect, block, size)`` in parameter order: the base, then the effects."""
        return [
            (effect, name, size)
            for effect in ("base", *self.effects)
            for name, size in _BLOCKS[effect]
        ]

    def slices(self) -> dict[str, slice]:
        """Parameter-vector slice of every block, keyed ``"effect.block"``."""
        out: dict[str, slice] = {}
        i = 0
        for effect, name, size in self.blocks():
            out[f"{effect}.{name}"] = slice(i, i + size)
            i += size
        return out

    @property
    def size(self) -> int:
        """Number of parameters."""
        return sum(size for _, _, size in self.blocks())

    def has(self, name: str) -> bool:
        """Whether the model has effect ``name``."""
        return name in self.effects


def initial_block(effect: str, block: str) -> FloatArray:
    """The value a newly added block starts from (the effect switched off)."""
    if (effect, block) == ("creep", "log_tau_s"):
        return np.array([math.log(10.0)])
    return np.zeros(dict(_BLOCKS[effect])[block])


def tilted_gravity(nominal: FloatArray, tilt_rad: FloatArray) -> FloatArray:
    """``u = normalise(u0 + a e1 + b e2)``, ``e1, e2`` orthonormal to the nominal ``u0``.

    For ``u0 = (0, 0, -1)``, ``e1 = (0, 1, 0)`` and ``e2 = (-1, 0, 0)``, so that to first
    order ``u = Rx(a) Ry(b) u0``, the convention of
    :func:`ftbridge.estimator.gravity.tilt_angles_deg`.
    """
    e1, e2 = _tilt_axes(nominal)
    u = nominal + tilt_rad[0] * e1 + tilt_rad[1] * e2
    return np.asarray(u / np.linalg.norm(u))


def _tilt_axes(u0: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``e1 = Q (0, 1, 0)``, ``e2 = -Q (1, 0, 0)`` with ``Q`` the smallest rotation taking
    ``(0, 0, -1)`` onto ``u0``."""
    nominal = np.array([0.0, 0.0, -1.0])
    axis = np.cross(nominal, u0)
    sin, cos = float(np.linalg.norm(axis)), float(nominal @ u0)
    if sin < 1e-12:
        Q = np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        Q = Rotation.from_rotvec(axis / sin * math.atan2(sin, cos)).as_matrix()
    return np.asarray(Q[:, 1]), np.asarray(-Q[:, 0])


def _inertia_matrix(v: FloatArray) -> FloatArray:
    xx, yy, zz, xy, xz, yz = v
    return np.array([[xx, xy, xz], [xy, yy, yz], [xz, yz, zz]])


def lowpass(load: FloatArray, tau_s: float, step_s: float = WINDOW_S) -> FloatArray:
    """First-order low pass of consecutive windows, started settled (``y[0] = x[0]``).

    ``y[k] = beta y[k-1] + (1 - beta) x[k]``, ``beta = exp(-step_s / tau_s)``. Settled is
    right for a session that starts after a rest of a few ``tau_s``; otherwise the first
    few ``tau_s`` of it carry the unknown creep state of the load history before it.
    """
    beta = math.exp(-step_s / tau_s)
    y, _ = lfilter([1.0 - beta], [1.0, -beta], load, axis=0, zi=beta * load[:1])
    return np.asarray(y, dtype=np.float64)


class EffectModel:
    """The reading predicted by a :class:`Structure` and a parameter vector.

    Parameters
    ----------
    structure : Structure
    params : ndarray, shape (structure.size,)
    """

    def __init__(self, structure: Structure, params: FloatArray) -> None:
        if params.shape != (structure.size,):
            raise ValueError(f"expected {structure.size} parameters, got shape {params.shape}")
        self.structure = structure
        self.params = np.asarray(params, dtype=np.float64)

    def block(self, effect: str, name: str) -> FloatArray:
        """The values of one parameter block."""
        return np.asarray(self.params[self.structure.slices()[f"{effect}.{name}"]])

    # The pieces of the model ------------------------------------------------------------

    @property
    def offset_s(self) -> float:
        """The pose stream's time-stamp delay (0 without ``time_offset``)."""
        return (
            float(self.block("time_offset", "offset_s")[0])
            if self.structure.has("time_offset")
            else 0.0
        )

    @property
    def gravity_dir(self) -> FloatArray:
        """Unit gravity direction in the pose frame."""
        u0 = self.structure.nominal_gravity
        if not self.structure.has("gravity_tilt"):
            return u0
        return tilted_gravity(u0, self.block("gravity_tilt", "tilt_rad"))

    @property
    def gain_response(self) -> FloatArray:
        """``dK``, shape (6, 3): the reading's extra response to the gravity force."""
        if not self.structure.has("sensor_gain"):
            return np.zeros((6, 3))
        return self.block("sensor_gain", "dK").reshape(6, 3)

    def gain_matrix(self) -> FloatArray:
        """``C = I + dK B^+`` with ``B = [I; S(c)]``: the closest-to-identity 6x6 gain that
        produces ``dK`` (gravity loading cannot see the rest of ``C``)."""
        B = np.vstack([np.eye(3), skew(self.block("base", "cog_m"))])
        return np.asarray(np.eye(6) + self.gain_response @ np.linalg.pinv(B))

    def predict_at(
        self, t: FloatArray, temp_c: FloatArray | None, motion: MotionSignals, creep_step_s: float
    ) -> FloatArray:
        """The predicted reading at times ``t`` (windows, or raw rows), shape (M, 6)."""
        s = self.structure
        m = motion.at(t + self.offset_s)
        d = np.einsum("nji,j->ni", m.R, self.gravity_dir)  # d = R^T u
        G = float(self.block("base", "weight_N")[0])
        c = self.block("base", "cog_m")
        F_G = G * d
        F = F_G.copy()
        if s.has("inertial"):
            mass = float(self.block("inertial", "mass_kg")[0])
            J = _inertia_matrix(self.block("inertial", "inertia"))
            # a_c = a_S + alpha x c + w x (w x c); F = G d - m a_c
            a_c = m.a + np.cross(m.alpha, c) + np.cross(m.w, np.cross(m.w, c))
            F -= mass * a_c
            # M = c x F - J alpha - w x (J w)
            M = np.cross(c, F) - m.alpha @ J.T - np.cross(m.w, m.w @ J.T)
        else:
            M = np.cross(c, F)  # M = c x F_G
        load = np.concatenate([F, M], axis=1)
        if s.has("creep"):
            f = float(self.block("creep", "fraction")[0])
            tau = math.exp(float(self.block("creep", "log_tau_s")[0]))
            # w_read = L - fraction (L - lowpass(L))
            load = load - f * (load - lowpass(load, tau, creep_step_s))
        load += F_G @ self.gain_response.T
        offsets = np.concatenate([self.block("base", "F0_N"), self.block("base", "M0_Nm")])
        reading = load + offsets
        if s.has("bias_drift"):
            rate = self.block("bias_drift", "rate")
            if s.drift_per == "K":
                if temp_c is None:
                    raise DatasetError("bias_drift per kelvin needs the temp_c column of ft.csv")
                x = temp_c - s.temp_ref
            else:
                x = t - s.t_ref
            reading = reading + x[:, None] * rate
        return np.asarray(reading)

    def predict(self, data: WindowData) -> FloatArray:
        """The predicted window means, shape (K, 6)."""
        return self.predict_at(data.t, data.temp_c, data.motion, WINDOW_S)

    def compensate(self, data: WindowData) -> FloatArray:
        """Window means of the external wrench estimate: measured minus predicted."""
        return np.asarray(data.wrench - self.predict(data))

    def compensate_rows(self, dataset: Dataset, data: WindowData) -> FloatArray:
        """The external wrench estimate at every F/T row of ``dataset``, shape (N, 6).

        ``data`` are the same session's windows (they give the motion signals). Creep, a
        slow state, is the windows' creep term interpolated to the rows.
        """
        ft = dataset.ft
        plain = EffectModel(self._without_creep(), self._params_without_creep())
        predicted = plain.predict_at(ft.t, ft.temp_c, data.motion, WINDOW_S)
        if self.structure.has("creep"):
            creep_term = self.predict(data) - plain.predict(data)
            predicted += np.stack(
                [np.interp(ft.t, data.t, creep_term[:, k]) for k in range(6)], axis=1
            )
        return np.asarray(ft.wrench - predicted)

    def _without_creep(self) -> Structure:
        return self.structure.without("creep")

    def _params_without_creep(self) -> FloatArray:
        slices = self.structure.slices()
        keep = [self.params[sl] for key, sl in slices.items() if not key.startswith("creep.")]
        return np.concatenate(keep)

    # Reporting --------------------------------------------------------------------------

    def effect_params(self, name: str) -> dict[str, object]:
        """docs/dataset.md's parameters of effect ``name`` (SI units)."""
        if name == "time_offset":
            return {"offset_s": self.offset_s}
        if name == "bias_drift":
            return {
                "rate": self.block("bias_drift", "rate").tolist(),
                "per": self.structure.drift_per,
            }
        if name == "inertial":
            J = _inertia_matrix(self.block("inertial", "inertia"))
            return {
                "mass_kg": float(self.block("inertial", "mass_kg")[0]),
                "inertia_kgm2": J.tolist(),
            }
        if name == "gravity_tilt":
            return {"deg": tilt_angles_deg(self.gravity_dir).tolist()}
        if name == "sensor_gain":
            return {"matrix": self.gain_matrix().tolist(), "dK": self.gain_response.tolist()}
        if name == "creep":
            return {
                "tau_s": math.exp(float(self.block("creep", "log_tau_s")[0])),
                "fraction": float(self.block("creep", "fraction")[0]),
            }
        raise ValueError(f"unknown effect {name!r}")


def extend_params(model: EffectModel, structure: Structure) -> FloatArray:
    """``model``'s parameters laid out for another ``structure``: blocks it lacks are
    switched off, blocks ``structure`` lacks are left out."""
    old = model.structure.slices()
    parts: list[FloatArray] = []
    for effect, name, _ in structure.blocks():
        key = f"{effect}.{name}"
        parts.append(model.params[old[key]] if key in old else initial_block(effect, name))
    return np.concatenate(parts)
