"""The effect library of ``ftbridge analyze``: a parametric model of what a F/T cell reads.

Frames as in :mod:`ftbridge.estimator.frames`; P is the pose frame (tracker, or robot base
for a robot-only session), S the sensor. The model of the reading at force time ``t``
follows the signal chain (:class:`EffectModel`): the load the sensor carries (gravity,
inertial, a cable; an external contact is what is left), then creep, the calibration
error and the signal chain's low-pass filter acting on that total, then the zero offsets
and their drift added::

    d(t)   = R_P_S(t + offset_s)^T u                     gravity direction in S
    F_L    = G d - m a_c,   a_c = a_S + alpha x c + w x (w x c)        (inertial)
    M_L    = c x F_L - J alpha - w x (J w)                              (inertial)
    L      = (F_L, M_L) + cable(p, R)                                   (cable)
    w_read = Hf[C Hc[L]] + (F0, M0) + rate (t - t_ref or T - T_ref) + initial states

``u`` is the nominal gravity direction tilted by two small angles (``gravity_tilt``),
``C`` the calibration error (``sensor_gain``), ``Hc`` the creep
(``L - fraction (L - lowpass(L, tau))``), ``Hf`` a first-order low pass (``signal_filter``);
``time_offset`` is a pure delay of the pose stream, kept apart from the filter. Without an
effect its terms vanish: the baseline is the paper's model ``F = G d + F0``,
``M = c x G d + M0``. The plausible range of every parameter is in
:mod:`ftbridge.estimator.plausibility`.

Continuous sessions are evaluated on 50 ms window means of the F/T stream
(:class:`WindowData`): the metric of docs/dataset.md, far less data than the raw rate, and a
mean over a window is the model at the window's mean time to second order in the motion.
A static-pose table (one averaged row per pose) is used row by row, without motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter, lfilter_zi, savgol_coeffs, savgol_filter
from scipy.spatial.transform import Rotation, Slerp

from ftbridge.errors import DatasetError
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.frames import skew
from ftbridge.estimator.gravity import tilt_angles_deg
from ftbridge.estimator.wrench_frames import MAX_POSE_GAP_S, pose_gap_s

FloatArray = NDArray[np.float64]

#: The window of the error metric and of the analysis (s).
WINDOW_S = 0.05
#: The effects of the library, in docs/dataset.md's names.
EFFECT_NAMES = (
    "time_offset",
    "bias_drift",
    "inertial",
    "gravity_tilt",
    "sensor_gain",
    "creep",
    "signal_filter",
    "cable",
)
#: A window needs at least this fraction of the F/T rows its length implies.
_MIN_WINDOW_FILL = 0.5
#: A static-pose table needs this many poses (the baseline has 10 parameters).
MIN_STATIC_POSES = 12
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
        return np.asarray(pose_gap_s(times, self.t) <= MAX_POSE_GAP_S)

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
        self._n_rot = n_rot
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

    @property
    def grid(self) -> FloatArray:
        """The uniform times the derivatives are taken on (s)."""
        return self._grid

    def acceleration_kernel(self) -> FloatArray:
        """The smoothing the angular acceleration has undergone, as a kernel on the grid.

        The estimate is ``h * theta`` with ``h`` the Savitzky-Golay second-derivative
        filter; as a filter of the true acceleration it is ``g * theta''`` with ``g`` the
        second antiderivative of ``h`` (``h`` annihilates constants and ramps, so ``g``
        has finite support and ``sum g = 1``): ``g = step^2 cumsum(cumsum(h))``, its last
        two (zero) taps dropped so that it is centred. Applying ``g`` to a signal that is
        linear in the true acceleration (the inertial torque) makes it comparable with
        the estimate: a fit of one on the other is not biased by the smoothing, which
        lowers a 1 Hz acceleration by 1.5 % over the default 0.15 s.
        """
        step = float(self._grid[1] - self._grid[0])
        h = savgol_coeffs(self._n_rot, _DERIVATIVE_ORDER, deriv=2, delta=step, use="conv")
        return np.asarray((np.cumsum(np.cumsum(h)) * step * step)[:-2], dtype=np.float64)

    def position(self, times: FloatArray) -> FloatArray:
        """The sensor origin in P at ``times``, shape (M, 3)."""
        return self._stream.position(times)

    def _evaluate(self, times: FloatArray) -> Motion:

        def interp(x: FloatArray) -> FloatArray:
            return np.stack([np.interp(times, self._grid, x[:, k]) for k in range(3)], axis=1)

        return Motion(
            self._stream.orientation(times), interp(self._w), interp(self._alpha), interp(self._a)
        )


class StaticMotion(MotionSignals):
    """The motion of a static-pose table: each row is a pose held still (no rates)."""

    def __init__(self, stream: PoseStream) -> None:
        """No grid of derivatives: a held pose has none."""
        self._stream = stream

    def at(self, times: FloatArray) -> Motion:
        """The poses at ``times``, at rest."""
        zeros = np.zeros((times.size, 3))
        return Motion(self._stream.orientation(times), zeros, zeros, zeros)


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
    static : bool
        A static-pose table: one row per pose held still, no motion, ``t`` perhaps only
        the recording order.
    t0 : float or None
        The session's first window time, where the initial states of creep and filter
        are (None: ``t[0]``); a subset keeps its session's.
    """

    t: FloatArray
    wrench: FloatArray
    temp_c: FloatArray | None
    stream: PoseStream
    motion: MotionSignals
    rows: NDArray[np.int64]
    skipped_windows: int
    static: bool = False
    t0: float | None = None

    def __len__(self) -> int:
        return int(self.t.size)

    @property
    def start(self) -> float:
        """The session's first window time."""
        return float(self.t[0]) if self.t0 is None else self.t0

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
            self.static,
            self.start,
        )


def is_static_table(dataset: Dataset, stream: PoseStream) -> bool:
    """Whether a session is a static-pose table: the F/T rows and the poses carry the same
    ``t`` row for row (docs/dataset.md), further apart than a continuous stream's samples."""
    t = dataset.ft.t
    if t.size != stream.t.size or t.size < 2:
        return False
    same = bool(np.allclose(t, stream.t, rtol=0.0, atol=1e-9 * max(1.0, float(np.abs(t).max()))))
    return same and float(np.median(np.diff(t))) > MAX_POSE_GAP_S


def window_means(dataset: Dataset, stream: PoseStream, window_s: float = WINDOW_S) -> WindowData:
    """Average the F/T stream over consecutive windows of ``window_s``.

    A static-pose table (:func:`is_static_table`) gives one "window" per row instead.

    Raises
    ------
    DatasetError
        If fewer than 50 windows (or 12 static poses) have F/T rows and a pose.
    """
    ft = dataset.ft
    if is_static_table(dataset, stream):
        if len(ft) < MIN_STATIC_POSES:
            raise DatasetError(
                f"a static-pose table of {len(ft)} poses: the analysis needs at least "
                f"{MIN_STATIC_POSES} (the baseline alone has 10 parameters)"
            )
        return WindowData(
            np.array(ft.t),
            np.array(ft.wrench),
            None if ft.temp_c is None else np.array(ft.temp_c),
            stream,
            StaticMotion(stream),
            np.ones(len(ft), dtype=np.int64),
            0,
            static=True,
        )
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

#: Parameter blocks of each effect: (name, size). ``sensor_gain`` has two forms (below).
_BLOCKS: dict[str, tuple[tuple[str, int], ...]] = {
    "base": (("weight_N", 1), ("F0_N", 3), ("cog_m", 3), ("M0_Nm", 3)),
    "time_offset": (("offset_s", 1),),
    "bias_drift": (("rate", 6),),
    "inertial": (("mass_kg", 1), ("inertia", 6)),
    "gravity_tilt": (("tilt_rad", 2),),
    "sensor_gain": (("gain", 4),),
    "creep": (("fraction", 1), ("log_tau_s", 1), ("initial", 6)),
    "signal_filter": (("log_tau_s", 1), ("initial", 6)),
    "cable": (("pull_N", 3), ("stiffness", 6), ("attach_m", 3)),
}
#: A step this much (relative) off the median is a gap, stepped explicitly by the filters.
_ODD_STEP = 0.5
#: Bounds of a time constant's logarithm (1 ms, 1e5 s).
_LOG_TAU_MIN, _LOG_TAU_MAX = math.log(1e-3), math.log(1e5)
#: The full form of ``sensor_gain``: the 6x3 response ``dK`` gravity loading can reveal.
_FULL_GAIN_BLOCKS = (("dK", 18),)
#: Blocks that are initial states of a session, not properties of the cell: they are
#: estimated again on every session the model is applied to.
STATE_BLOCKS = ("creep.initial", "signal_filter.initial")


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
    gain_form : {"diagonal", "full"}
        ``sensor_gain`` as four free diagonal gains, or as the full gravity-visible 6x3
        response (cross-talk too). The diagonal comes first: 4 parameters, not 18.
    position_ref : ndarray, shape (3,)
        Where the cable's stiffness term is zero (the fit session's mean sensor position).
    """

    effects: tuple[str, ...]
    drift_per: str = "s"
    t_ref: float = 0.0
    temp_ref: float = 0.0
    nominal_gravity: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    gain_form: str = "diagonal"
    position_ref: FloatArray = field(default_factory=lambda: np.zeros(3))

    def _replace(self, effects: tuple[str, ...], drift_per: str, gain_form: str) -> Structure:
        return Structure(
            effects,
            drift_per,
            self.t_ref,
            self.temp_ref,
            self.nominal_gravity,
            gain_form,
            self.position_ref,
        )

    def with_effect(self, name: str, variant: str | None = None) -> Structure:
        """This structure with one more effect; ``variant`` is ``bias_drift``'s ``per`` or
        ``sensor_gain``'s form (a gain already there is replaced by the new form)."""
        drift_per = variant if name == "bias_drift" and variant is not None else self.drift_per
        gain_form = variant if name == "sensor_gain" and variant is not None else self.gain_form
        kept = tuple(e for e in self.effects if e != name)
        return self._replace((*kept, name), drift_per, gain_form)

    def without(self, name: str) -> Structure:
        """This structure without effect ``name``."""
        kept = tuple(e for e in self.effects if e != name)
        return self._replace(kept, self.drift_per, self.gain_form)

    def effect_blocks(self, effect: str) -> tuple[tuple[str, int], ...]:
        """The ``(block, size)`` of one effect in this structure."""
        if effect == "sensor_gain" and self.gain_form == "full":
            return _FULL_GAIN_BLOCKS
        return _BLOCKS[effect]

    def blocks(self) -> list[tuple[str, str, int]]:
        """``(effect, block, size)`` in parameter order: the base, then the effects."""
        return [
            (effect, name, size)
            for effect in ("base", *self.effects)
            for name, size in self.effect_blocks(effect)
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
    if block == "log_tau_s":
        return np.array([math.log(10.0 if effect == "creep" else 0.1)])
    sizes = dict(_BLOCKS[effect]) | dict(_FULL_GAIN_BLOCKS)
    return np.zeros(sizes[block])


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


def _steps(t: FloatArray) -> FloatArray:
    """Time steps between consecutive samples (the first one: the median step)."""
    if t.size < 2:
        return np.full(t.size, WINDOW_S)
    dt = np.diff(t)
    return np.concatenate([[float(np.median(dt))], dt])


def lowpass(load: FloatArray, tau_s: float, t: FloatArray | float = WINDOW_S) -> FloatArray:
    """First-order low pass ``tau dy/dt = x - y`` of samples at times ``t`` (or a uniform
    step), started settled (``y[0] = x[0]``).

    Exact for a load that changes linearly between samples (first-order hold), which a
    smooth motion's load does to second order; holding each sample over its step instead
    would delay the output by half a step (50 ms at 10 Hz), which a fit would take into
    ``tau``::

        y[k] = beta y[k-1] + (1 - beta - c) x[k-1] + c x[k],
        beta = exp(-h / tau),  c = 1 - tau (1 - beta) / h,  h = t_k - t_{k-1}

    An unsettled start is a separate term of the model (the ``initial`` blocks).
    """
    n = load.shape[0]
    if isinstance(t, float):
        step, steps = t, np.full(n, t)
    else:
        steps = _steps(t)
        step = float(np.median(steps))
    beta = math.exp(-step / tau_s)
    c = 1.0 - tau_s * (1.0 - beta) / step
    b, a = [c, 1.0 - beta - c], [1.0, -beta]
    # Runs of about the median step go through lfilter (window times jitter by a row's
    # share, tens of per cent at 100 Hz: a few per cent of a tau of several steps); each
    # other step (a gap, a held-out block) is one explicit step of the recursion.
    odd = np.flatnonzero(np.abs(steps - step) > _ODD_STEP * step)
    out = np.empty_like(load)
    out[0] = y = load[0]
    start = 1
    for stop in [*odd[odd > 0].tolist(), n]:
        if stop > start:
            zi = (b[1] * load[start - 1] + beta * y)[None, :]  # direct form II transposed
            seg, _ = lfilter(b, a, load[start:stop], axis=0, zi=zi)
            out[start:stop] = seg
            y = seg[-1]
        if stop < n:
            h = float(steps[stop])
            bh = math.exp(-h / tau_s)
            ch = 1.0 - tau_s * (1.0 - bh) / h
            y = bh * y + (1.0 - bh - ch) * load[stop - 1] + ch * load[stop]
            out[stop] = y
            start = stop + 1
    return np.asarray(out, dtype=np.float64)


def creep_response(load: FloatArray, fraction: float, tau_s: float, t: FloatArray) -> FloatArray:
    """``L - fraction (L - lowpass(L, tau_s))``: the reading of a creeping sensor."""
    return np.asarray(load - fraction * (load - lowpass(load, tau_s, t)))


def invert_creep(reading: FloatArray, fraction: float, tau_s: float, t: FloatArray) -> FloatArray:
    """The load whose creep response is ``reading``: the creep undone on a measurement.

    With the low pass of :func:`lowpass` the creep is the filter
    ``H(z) = ((1 - f + f c) + (f (1 - beta - c) - (1 - f) beta) z^-1) / (1 - beta z^-1)``;
    its inverse is stable (its pole, about ``-beta (1 - f) / (1 - f)``, lies inside the
    unit circle for a small ``f``), so unlike a filter's inverse it does not amplify
    noise. Run at the median step, started settled.
    """
    step = float(np.median(_steps(t)))
    beta = math.exp(-step / tau_s)
    c = 1.0 - tau_s * (1.0 - beta) / step
    f = fraction
    b = [1.0, -beta]
    a = [1.0 - f + f * c, f * (1.0 - beta - c) - (1.0 - f) * beta]
    zi = lfilter_zi(b, a)[:, None] * reading[:1]
    x, _ = lfilter(b, a, reading, axis=0, zi=zi)
    return np.asarray(x, dtype=np.float64)


class EffectModel:
    """The reading predicted by a :class:`Structure` and a parameter vector.

    The signal chain, in the order physics puts it: the load on the sensor ``L`` (gravity,
    inertial, cable, and any external contact) creeps (``creep``), is scaled by the
    calibration error ``C`` (``sensor_gain``), is low-pass filtered by the electronics or
    the driver (``signal_filter``), and the zero offsets and their drift add::

        w = Hf[ C Hc[L] ] + (F0, M0) + rate x
          + creep.initial exp(-(t - t0) / tau_c) + filter.initial exp(-(t - t0) / tau_f)

    (``C`` is constant and ``Hc``, ``Hf`` act alike on every channel, so they commute.)
    The two ``initial`` terms are the unknown states of the creep and of the filter at
    the session's first sample ``t0``: estimated, not assumed settled.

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

    def tau_s(self, effect: str) -> float:
        """The time constant of ``creep`` or ``signal_filter`` (s), kept in [1 ms, 1e5 s]
        (a fit's trial step may wander far; the plausible ranges are much narrower)."""
        log_tau = float(np.clip(self.block(effect, "log_tau_s")[0], _LOG_TAU_MIN, _LOG_TAU_MAX))
        return math.exp(log_tau)

    def diagonal_gains(self) -> FloatArray:
        """The six relative gain errors of the diagonal form, shape (6,).

        Gravity loading cannot see a gain common to the three forces (it is the payload's
        weight) nor one common to the three torques (the centre of gravity's distance):
        each triple is fixed at zero mean, ``g = (a, b, -a - b, p, q, -p - q)``.
        """
        a, b, p, q = self.block("sensor_gain", "gain")
        return np.array([a, b, -a - b, p, q, -p - q])

    def gain_matrix(self) -> FloatArray:
        """``C``, the calibration error acting on the load, (6, 6); identity without gain.

        Diagonal form: ``C = I + diag(g)``. Full form: ``C = I + dK B^+`` with
        ``B = [I; S(c)]``, the closest-to-identity matrix producing the gravity-visible
        response ``dK`` (:meth:`gain_response`; gravity loading cannot see the rest of
        ``C``).
        """
        if not self.structure.has("sensor_gain"):
            return np.eye(6)
        if self.structure.gain_form == "diagonal":
            return np.asarray(np.eye(6) + np.diag(self.diagonal_gains()))
        B = np.vstack([np.eye(3), skew(self.block("base", "cog_m"))])
        return np.asarray(np.eye(6) + self.gain_response() @ np.linalg.pinv(B))

    def gain_response(self) -> FloatArray:
        """The full form's ``dK`` (6, 3) without the directions gravity loading cannot see:
        a gain common to the forces (the weight's) and the skew part of the torque rows
        (a shift of the centre of gravity, ``S(dc)``).

        ``dK_F <- dK_F - tr(dK_F) / 3 I``, ``dK_M <- (dK_M + dK_M^T) / 2``.
        """
        dK = self.block("sensor_gain", "dK").reshape(6, 3).copy()
        dK[:3] -= np.trace(dK[:3]) / 3.0 * np.eye(3)
        dK[3:] = 0.5 * (dK[3:] + dK[3:].T)
        return dK

    def load(self, t: FloatArray, motion: MotionSignals) -> FloatArray:
        """The load on the sensor the model explains (gravity, inertial, cable), (M, 6)."""
        s = self.structure
        m = motion.at(t + self.offset_s)
        d = np.einsum("nji,j->ni", m.R, self.gravity_dir)  # d = R^T u
        G = float(self.block("base", "weight_N")[0])
        c = self.block("base", "cog_m")
        F = G * d
        if s.has("inertial"):
            mass = float(self.block("inertial", "mass_kg")[0])
            J = _inertia_matrix(self.block("inertial", "inertia"))
            # a_c = a_S + alpha x c + w x (w x c); F = G d - m a_c
            a_c = m.a + np.cross(m.alpha, c) + np.cross(m.w, np.cross(m.w, c))
            F = F - mass * a_c
            # M = c x F - J alpha - w x (J w)
            M = np.cross(c, F) - m.alpha @ J.T - np.cross(m.w, m.w @ J.T)
        else:
            M = np.cross(c, F)  # M = c x F_G
        load = np.concatenate([F, M], axis=1)
        if s.has("cable"):
            load = load + self._cable(m.R, motion.position(t + self.offset_s))
        return load

    def _cable(self, R: FloatArray, p: FloatArray) -> FloatArray:
        """A cable or hose as a spring between a fixed anchor and a point ``r`` on the tool.

        ``F_P = pull + K (p + R r - p_ref)`` in the pose frame (``K`` symmetric, N/m),
        ``F_S = R^T F_P``, ``M_S = r x F_S``: a force that depends on where the tool is
        and, through ``R r``, on how it is turned.
        """
        pull = self.block("cable", "pull_N")
        K = _inertia_matrix(self.block("cable", "stiffness"))
        r = self.block("cable", "attach_m")
        attach = p + np.einsum("nij,j->ni", R, r) - self.structure.position_ref
        F_P = pull + attach @ K.T
        F_S = np.einsum("nji,nj->ni", R, F_P)
        return np.concatenate([F_S, np.cross(r, F_S)], axis=1)

    def _states(self, t: FloatArray, t0: float) -> FloatArray:
        """The decaying initial-state terms of creep and filter, (M, 6)."""
        out = np.zeros((t.size, 6))
        for effect in ("creep", "signal_filter"):
            if self.structure.has(effect):
                decay = np.exp(-np.maximum(t - t0, 0.0) / self.tau_s(effect))
                out += decay[:, None] * self.block(effect, "initial")
        return out

    def predict_at(
        self,
        t: FloatArray,
        temp_c: FloatArray | None,
        motion: MotionSignals,
        t0: float | None = None,
        *,
        dynamics: bool = True,
    ) -> FloatArray:
        """The predicted reading at times ``t`` (windows, or raw rows), shape (M, 6).

        ``t0`` is the session's first sample (default ``t[0]``); ``dynamics=False`` leaves
        creep and filtering out (the static part, to be evaluated at any rate).
        """
        s = self.structure
        load = self.load(t, motion)
        if dynamics and s.has("creep"):
            load = creep_response(
                load, float(self.block("creep", "fraction")[0]), self.tau_s("creep"), t
            )
        load = load @ self.gain_matrix().T
        if dynamics and s.has("signal_filter"):
            load = lowpass(load, self.tau_s("signal_filter"), t)
        if dynamics:
            load = load + self._states(t, float(t[0]) if t0 is None else t0)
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
        return self.predict_at(data.t, data.temp_c, data.motion, data.start)

    def residual(self, data: WindowData) -> FloatArray:
        """Measured minus predicted window means: what the fit minimises, shape (K, 6)."""
        return np.asarray(data.wrench - self.predict(data))

    def undo_chain(self, residual: FloatArray, t: FloatArray) -> FloatArray:
        """The chain inverted on the part of a measurement the model does not explain.

        ``residual = Hf[C Hc[L_ext]]``; returned is ``Hc^-1[C^-1 residual] = Hf[L_ext]``:
        gain and creep undone, so an external force comes out at its size. The filter is
        not inverted: its inverse, ``1 + tau s``, would amplify the noise at frequency
        ``f`` by ``|1 + 2 pi i f tau|``; the external force comes out through the filter,
        as the sensor's own output does.
        """
        out = np.asarray(np.linalg.solve(self.gain_matrix(), residual.T).T, dtype=np.float64)
        if self.structure.has("creep"):
            f = float(self.block("creep", "fraction")[0])
            out = invert_creep(out, f, self.tau_s("creep"), t)
        return np.asarray(out)

    def compensate(self, data: WindowData) -> FloatArray:
        """Window means of the external wrench estimate (the chain undone), shape (K, 6)."""
        return self.undo_chain(self.residual(data), data.t)

    def compensate_rows(self, dataset: Dataset, data: WindowData) -> FloatArray:
        """The external wrench estimate at every F/T row of ``dataset``, shape (N, 6).

        ``data`` are the same session's windows (they give the motion signals). Creep and
        filtering, slow against a window, are the windows' dynamic terms interpolated to
        the rows; the chain is then undone at the rows' rate.
        """
        ft = dataset.ft
        if data.static:
            return self.compensate(data)
        predicted = self.predict_at(ft.t, ft.temp_c, data.motion, data.start, dynamics=False)
        dynamic = self.predict(data) - self.predict_at(
            data.t, data.temp_c, data.motion, data.start, dynamics=False
        )
        predicted += np.stack([np.interp(ft.t, data.t, dynamic[:, k]) for k in range(6)], axis=1)
        return self.undo_chain(np.asarray(ft.wrench - predicted), ft.t)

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
            C = self.gain_matrix()
            B = np.vstack([np.eye(3), skew(self.block("base", "cog_m"))])
            return {
                "matrix": C.tolist(),
                "form": self.structure.gain_form,
                "dK": ((C - np.eye(6)) @ B).tolist(),
            }
        if name == "creep":
            return {
                "tau_s": self.tau_s("creep"),
                "fraction": float(self.block("creep", "fraction")[0]),
                "initial": self.block("creep", "initial").tolist(),
            }
        if name == "signal_filter":
            return {
                "tau_s": self.tau_s("signal_filter"),
                "initial": self.block("signal_filter", "initial").tolist(),
            }
        if name == "cable":
            return {
                "pull_N": self.block("cable", "pull_N").tolist(),
                "stiffness_N_per_m": _inertia_matrix(self.block("cable", "stiffness")).tolist(),
                "attach_m": self.block("cable", "attach_m").tolist(),
                "position_ref_m": self.structure.position_ref.tolist(),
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
