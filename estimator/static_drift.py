"""Long static recordings: one pose held for minutes to hours, the sensor's zero drift.

A cell engineer holds the tool still and records the wrench (1-10 Hz) with the sensor
temperature (``temp_c``) when the sensor reports one, to learn how much the zero drifts.

1. :func:`static_hold` -- the session is a hold when every pose stream's spread over the
   whole recording stays under :data:`MAX_ROTATION_DEG` and :data:`MAX_TRANSLATION_M`
   (rotation: the largest angle between a pose and the mean orientation; translation: the
   largest distance from the median position). A pose stream of one row is a hold.
2. One pose cannot separate the payload's gravity load from the zero offsets: the reading
   is ``F0 + G R^T g`` with one ``R``, a constant either way. The report says so instead
   of fitting a payload.
3. :func:`fit_drift` -- per channel ``k``, on every F/T row::

       y_k(t) = c_k + a_k (t - t0) / 3600 + b_k (T(t) - T0) + e_k(t)

   ``c`` the start value, ``a`` the time drift (N/h or N*m/h), ``b`` the thermal drift
   (N/K or N*m/K; only with ``temp_c``). Ordinary least squares; the residual of a drift
   is not white (a slow wander), so the covariance is the OLS one inflated by the
   integrated autocorrelation time of the residual, ``tau_int = 1 + 2 sum_k rho_k``,
   summed up to Sokal's automatic window (the smallest ``M >= 10 tau_int(M)``; with 5
   the sum missed a fifth of a Gauss-Markov wander's correlation in tests/test_static_drift):
   ``n_eff = n / tau_int``. This holds when the regressors are smooth over the
   residual's correlation time (a warm-up and a trend over hours against minutes).
4. When the time and temperature estimates correlate by more than
   :data:`COLLINEAR_RHO` (``1 / (1 - rho^2) = 10``: their variances inflated tenfold) the
   two cannot be separated: no joint rates are reported, only each alone as an
   alternative.
5. The calibration's ``bias_drift`` holds one term (per second or per kelvin, see
   :mod:`ftbridge.estimator.effects_model`): the single-term fit with the smaller
   whitened residual, and only when some channel's rate is beyond three sigma and the
   rates are plausible (:func:`ftbridge.estimator.plausibility.judge_hold_drift`).
6. Leftovers (:func:`leftovers`): a step in the offsets, curvature in time, the square and
   the rate of the temperature, the residual's strongest frequency; each counts when it
   lowers a channel's residual RMS by at least ``min_gain`` and is significant against the
   autocorrelation of what is left once all of them are out (``R^2 n_eff >= 25``). Each
   is fitted beside the drift terms (made orthogonal to them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.autocorrelation import autocorrelation_time
from ftbridge.estimator.dataset import Dataset, PoseTable
from ftbridge.estimator.plausibility import judge_hold_drift

FloatArray = NDArray[np.float64]

CHANNELS = ("fx", "fy", "fz", "tx", "ty", "tz")
#: A hold: every pose within this angle of the mean orientation (deg) ...
MAX_ROTATION_DEG = 0.05
#: ... and within this distance of the median position (m). 0.05 deg tilts a 120 N load by
#: 0.1 N, under the drift a long hold is recorded to see.
MAX_TRANSLATION_M = 0.001
#: Fewest F/T rows of a hold the drift is fitted on.
MIN_HOLD_ROWS = 30
#: The start value: the mean of the rows within this time of the first (s).
START_S = 60.0
#: |correlation| of the time and temperature estimates above which they are not separated.
COLLINEAR_RHO = 0.95
#: A temperature that spans less than this (K) carries no thermal drift to fit.
MIN_TEMPERATURE_SPAN_K = 0.1
#: A rate counts as a drift beyond this many standard errors.
SIGNIFICANT_SIGMA = 3.0
#: A leftover is significant when R^2 n_eff reaches this (a chi^2 of a few degrees of
#: freedom far in its tail, also after the step's search over positions).
LEFTOVER_MIN_STATISTIC = 25.0
MIN_GAIN = 0.03
#: Candidate step positions (fractions of the session), none within 2 % of its ends.
_STEP_POSITIONS = 400


# --------------------------------------------------------------------------------------------
# Is it a hold?
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hold:
    """Whether a session holds one pose, and how still the pose streams were."""

    static: bool
    rotation_spread_deg: float
    translation_spread_m: float
    pose_rows: int
    ft_rows: int

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's ``hold`` object."""
        return {
            "static": self.static,
            "rotation_spread_deg": self.rotation_spread_deg,
            "translation_spread_m": self.translation_spread_m,
            "max_rotation_deg": MAX_ROTATION_DEG,
            "max_translation_m": MAX_TRANSLATION_M,
            "pose_rows": self.pose_rows,
            "ft_rows": self.ft_rows,
        }


def _spread(table: PoseTable) -> tuple[float, float]:
    """Largest angle (deg) from the mean orientation and distance (m) from the median
    position. The mean orientation: the sign-aligned quaternion mean, normalised (exact
    enough for spreads of a fraction of a degree)."""
    q = table.q_wxyz * np.sign(table.q_wxyz @ table.q_wxyz[0])[:, None]
    mean = q.mean(axis=0)
    mean /= np.linalg.norm(mean)
    # angle between unit quaternions p, q: 2 acos |p . q|
    angle = 2.0 * np.degrees(np.arccos(np.clip(np.abs(q @ mean), 0.0, 1.0)))
    distance = np.linalg.norm(table.xyz - np.median(table.xyz, axis=0), axis=1)
    return float(angle.max()), float(distance.max())


def static_hold(dataset: Dataset) -> Hold:
    """Whether ``dataset`` is a static hold (see the module docstring).

    A session with fewer than :data:`MIN_HOLD_ROWS` F/T rows is not one: a static-pose
    table of identical poses is not a recording in time.
    """
    rotation, translation, rows = 0.0, 0.0, 0
    for table in (dataset.tracker, dataset.robot):
        if table is None:
            continue
        r, d = _spread(table)
        rotation, translation, rows = max(rotation, r), max(translation, d), rows + len(table)
    static = (
        rotation <= MAX_ROTATION_DEG
        and translation <= MAX_TRANSLATION_M
        and len(dataset.ft) >= MIN_HOLD_ROWS
    )
    return Hold(static, rotation, translation, rows, len(dataset.ft))


# --------------------------------------------------------------------------------------------
# Statistics of an autocorrelated residual
# --------------------------------------------------------------------------------------------


def noise_floor(wrench: FloatArray) -> FloatArray:
    """White noise sigma per channel from successive differences, robust to steps:
    ``1.4826 MAD(diff y) / sqrt 2``."""
    d = np.diff(wrench, axis=0)
    mad = np.median(np.abs(d - np.median(d, axis=0)), axis=0)
    return np.asarray(1.4826 * mad / math.sqrt(2.0), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# The drift fit
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LinearDrift:
    """Per-channel least squares on ``[1, terms...]``, with autocorrelation-aware errors.

    Attributes
    ----------
    terms : tuple of str
        ``"time"`` (per hour) and/or ``"temperature"`` (per kelvin).
    coef : ndarray, shape (1 + len(terms), 6)
        Start value, then one rate per term.
    std : ndarray, shape like ``coef``
    tau_int : ndarray, shape (6,)
        Integrated autocorrelation time of each channel's residual (rows).
    residual : ndarray, shape (N, 6)
    term_correlation : float or None
        Correlation of the time and temperature estimates (both terms only).
    """

    terms: tuple[str, ...]
    coef: FloatArray
    std: FloatArray
    tau_int: FloatArray
    residual: FloatArray = field(repr=False)
    term_correlation: float | None = None

    def rate(self, term: str) -> FloatArray:
        """The rates of ``term`` per channel."""
        return np.asarray(self.coef[1 + self.terms.index(term)])

    def rate_std(self, term: str) -> FloatArray:
        """Their standard errors."""
        return np.asarray(self.std[1 + self.terms.index(term)])

    def whitened_sse(self, sigma: FloatArray) -> float:
        """Residual sum of squares, each channel in units of its noise ``sigma``."""
        return float(np.sum((self.residual / np.maximum(sigma, 1e-12)) ** 2))

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's drift fit."""
        out: dict[str, object] = {
            "terms": list(self.terms),
            "start": self.coef[0].tolist(),
            "start_std": self.std[0].tolist(),
            "autocorrelation_time_rows": self.tau_int.tolist(),
            "effective_rows": (self.residual.shape[0] / self.tau_int).tolist(),
        }
        if "time" in self.terms:
            out["rate_per_h"] = self.rate("time").tolist()
            out["rate_per_h_std"] = self.rate_std("time").tolist()
        if "temperature" in self.terms:
            out["rate_per_K"] = self.rate("temperature").tolist()
            out["rate_per_K_std"] = self.rate_std("temperature").tolist()
        if self.term_correlation is not None:
            out["time_temperature_correlation"] = self.term_correlation
        return out


def _design(hours: FloatArray, dT: FloatArray | None, terms: tuple[str, ...]) -> FloatArray:
    cols = [np.ones_like(hours)]
    for term in terms:
        cols.append(hours if term == "time" else np.asarray(dT))
    return np.stack(cols, axis=1)


def fit_linear(
    hours: FloatArray, dT: FloatArray | None, wrench: FloatArray, terms: tuple[str, ...]
) -> LinearDrift:
    """Least squares of every channel on ``[1, terms]`` (see the module docstring):
    ``cov = s^2 (X^T X)^-1 tau_int``, ``s^2`` the residual variance over ``n - p``."""
    X = _design(hours, dT, terms)
    coef, *_ = np.linalg.lstsq(X, wrench, rcond=None)
    residual = wrench - X @ coef
    n, p = X.shape
    xtx_inv = np.linalg.inv(X.T @ X)
    s2 = np.sum(residual**2, axis=0) / max(n - p, 1)
    tau = np.array([autocorrelation_time(residual[:, k], p) for k in range(6)])
    std = np.sqrt(np.outer(np.diag(xtx_inv), s2 * tau))
    rho = None
    if len(terms) == 2:
        rho = float(xtx_inv[1, 2] / math.sqrt(xtx_inv[1, 1] * xtx_inv[2, 2]))
    return LinearDrift(terms, np.asarray(coef, dtype=np.float64), std, tau, residual, rho)


@dataclass(frozen=True)
class Metric:
    """RMS per channel, and of the force- and torque-vector norms."""

    channels: FloatArray
    force_rms: float
    torque_rms: float

    @classmethod
    def of(cls, error: FloatArray) -> Metric:
        """Of rows of a (N, 6) error."""
        return cls(
            np.sqrt(np.mean(error**2, axis=0)),
            float(np.sqrt(np.mean(np.sum(error[:, :3] ** 2, axis=1)))),
            float(np.sqrt(np.mean(np.sum(error[:, 3:] ** 2, axis=1)))),
        )

    def to_dict(self) -> dict[str, object]:
        """``{"force_rms", "torque_rms", "channels"}``."""
        return {
            "force_rms": self.force_rms,
            "torque_rms": self.torque_rms,
            "channels": self.channels.tolist(),
        }


@dataclass(frozen=True)
class Leftover:
    """Structure the linear drift misses."""

    kind: str
    correlates_with: str
    strength: float
    explained: FloatArray
    detail: dict[str, object] = field(default_factory=dict)

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's ``unexplained`` item of a hold."""
        return {
            "kind": self.kind,
            "correlates_with": self.correlates_with,
            "strength": self.strength,
            "explained": self.explained.tolist(),
            **self.detail,
        }


def _explained(residual: FloatArray, Z: FloatArray, X: FloatArray) -> FloatArray:
    """The part of each channel of ``residual`` that family ``Z`` explains beside the
    drift's own design ``X``: ``Z`` made orthogonal to ``X`` first (the drift terms are
    refitted with it, so a step half absorbed by a rate still shows in full)."""
    Zp = Z - X @ np.linalg.lstsq(X, Z, rcond=None)[0]
    coef, *_ = np.linalg.lstsq(Zp, residual, rcond=None)
    return np.asarray(Zp @ coef)


def _judge_leftover(
    residual: FloatArray, part: FloatArray, tau: FloatArray, min_gain: float
) -> tuple[float, FloatArray] | None:
    """``(strength, explained rms per channel)`` if some channel's RMS drops by
    ``min_gain`` and ``R^2 n_eff`` reaches :data:`LEFTOVER_MIN_STATISTIC` there
    (``n_eff = n / tau``)."""
    n = residual.shape[0]
    ss = np.sum(residual**2, axis=0)
    r2 = np.sum(part**2, axis=0) / np.maximum(ss, 1e-300)
    gain = 1.0 - np.sqrt(np.clip(1.0 - r2, 0.0, 1.0))
    ok = (gain >= min_gain) & (r2 * n / tau >= LEFTOVER_MIN_STATISTIC)
    if not np.any(ok):
        return None
    return float(np.max(gain[ok])), np.sqrt(np.mean(part**2, axis=0))


def _best_step(residual: FloatArray, sigma: FloatArray) -> tuple[int, FloatArray]:
    """The row where one step in the offsets explains the most whitened residual, and the
    indicator column ``[t >= t_step]``."""
    n = residual.shape[0]
    w = residual / np.maximum(residual.std(axis=0), 1e-300)
    cumsum = np.cumsum(w, axis=0)
    total = cumsum[-1]
    candidates = np.unique(np.linspace(0.02 * n, 0.98 * n, _STEP_POSITIONS).astype(int))
    k = candidates
    # explained SS of a centred step at k: (S_k - k/n S_n)^2 n / (k (n - k)), per channel
    left = cumsum[k - 1] - (k / n)[:, None] * total
    score = np.sum(left**2 * (n / (k * (n - k)))[:, None], axis=1)
    best = int(k[int(np.argmax(score))])
    column = (np.arange(n) >= best).astype(np.float64)
    return best, column


def _strongest_frequency(residual: FloatArray, step_s: float) -> float:
    """Frequency (Hz) of the largest peak of the whitened residual's summed periodogram,
    past the two lowest bins (a trend is not a period)."""
    w = residual / np.maximum(residual.std(axis=0), 1e-300)
    power = np.sum(np.abs(np.fft.rfft(w - w.mean(axis=0), axis=0)) ** 2, axis=1)
    freqs = np.fft.rfftfreq(residual.shape[0], step_s)
    k = 3 + int(np.argmax(power[3:])) if power.size > 4 else 1
    return float(freqs[k])


def leftovers(
    t: FloatArray,
    temp_c: FloatArray | None,
    fit: LinearDrift,
    sigma: FloatArray,
    min_gain: float = MIN_GAIN,
) -> list[Leftover]:
    """What still explains the residual of ``fit`` (module docstring, item 6), strongest
    first."""
    r = fit.residual
    hours = (t - t[0]) / 3600.0
    X = _design(hours, temp_c, fit.terms)
    out: list[Leftover] = []
    step_row, step = _best_step(r, sigma)
    u = (t - t[0]) / max(float(t[-1] - t[0]), 1e-9) - 0.5
    families: list[tuple[str, str, FloatArray]] = [
        ("step", f"a step in the offsets at t = {t[step_row]:.1f} s", step[:, None]),
        ("time_curvature", "time: curvature the linear drift misses", np.stack([u**2, u**3], 1)),
    ]
    if temp_c is not None and "temperature" in fit.terms:
        dT = temp_c - temp_c.mean()
        families.append(("temperature_square", "temperature: its square", dT[:, None] ** 2))
        rate = np.gradient(temp_c, t)
        families.append(("temperature_rate", "the rate of temperature change", rate[:, None]))
    step_s = float(np.median(np.diff(t)))
    f = _strongest_frequency(r, step_s)
    phase = 2.0 * np.pi * f * (t - t[0])
    families.append(
        (
            "periodic",
            f"a periodic signal at {f:.3g} Hz (period {1.0 / f / 60.0:.1f} min)",
            np.stack([np.sin(phase), np.cos(phase)], axis=1),
        )
    )
    # The noise a family is judged against: what is left once every family is out (one
    # family's leftover structure is not the noise another is tested on).
    everything = np.hstack([Z for _, _, Z in families])
    rest = r - _explained(r, everything, X)
    fitted = X.shape[1] + everything.shape[1]
    tau = np.array([autocorrelation_time(rest[:, k], fitted) for k in range(r.shape[1])])
    for kind, label, Z in families:
        part = _explained(r, Z, X)
        judged = _judge_leftover(r, part, tau, min_gain)
        if judged is None:
            continue
        detail: dict[str, object] = {}
        if kind == "step":
            detail = {
                "t_s": float(t[step_row]),
                "size": (part[step_row] - part[step_row - 1]).tolist(),
            }
        elif kind == "periodic":
            detail = {"frequency_hz": f}
        out.append(Leftover(kind, label, judged[0], judged[1], detail))
    out.sort(key=lambda x: -x.strength)
    return out


# --------------------------------------------------------------------------------------------
# The whole analysis of a hold
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HoldAnalysis:
    """Everything the analysis of a static hold found; :meth:`report` is its report.json."""

    hold: Hold
    duration_s: float
    sample_period_s: float
    temperature_span_k: float | None
    sigma: FloatArray
    joint: LinearDrift | None
    alternatives: dict[str, LinearDrift]
    separable: bool | None
    calibration_term: str | None
    calibration_fit: LinearDrift | None
    significant: bool
    implausible: list[dict[str, str]]
    before: Metric
    after: Metric
    after_calibration: Metric | None
    held_out: dict[str, object]
    unexplained: list[Leftover]
    t0: float
    temp_ref_c: float | None
    notes: list[str] = field(default_factory=list)

    @property
    def reported(self) -> LinearDrift:
        """The drift fit of the report: the joint one, or (time and temperature not
        separable) the calibration's single term."""
        if self.joint is not None:
            return self.joint
        assert self.calibration_fit is not None
        return self.calibration_fit

    @property
    def start_wrench(self) -> FloatArray:
        """The fitted wrench at the hold's start: zero offsets plus the payload's gravity
        load at the held pose, which one pose cannot tell apart."""
        return np.asarray(self.reported.coef[0])

    def compensated(self) -> FloatArray:
        """Every F/T row less its start value and drift (the reported fit's residual)."""
        return self.reported.residual

    def calibration_effects(self) -> dict[str, dict[str, object]]:
        """``{"bias_drift": {...}}`` in :mod:`ftbridge.estimator.effects_model`'s layout
        (rate per second or per kelvin, ``temp_ref_c`` with a per-kelvin drift), or ``{}``
        when no plausible drift beyond its errors was found."""
        fit, term = self.calibration_fit, self.calibration_term
        if fit is None or term is None or not self.significant or self.implausible:
            return {}
        if term == "time":
            return {"bias_drift": {"rate": (fit.rate("time") / 3600.0).tolist(), "per": "s"}}
        return {
            "bias_drift": {
                "rate": fit.rate("temperature").tolist(),
                "per": "K",
                "temp_ref_c": self.temp_ref_c,
            }
        }

    def report(self) -> dict[str, object]:
        """docs/dataset.md's report of a static hold."""
        drift: dict[str, object] = {
            "separable": self.separable,
            "joint": self.joint.to_dict() if self.joint is not None else None,
            "alternatives": {k: v.to_dict() for k, v in self.alternatives.items()},
            "significant": self.significant,
            "significance_sigma": SIGNIFICANT_SIGMA,
            "collinear_rho": COLLINEAR_RHO,
            "t0_s": self.t0,
            "temp_ref_c": self.temp_ref_c,
        }
        return {
            "session": "static_hold",
            "hold": self.hold.to_dict(),
            "duration_s": self.duration_s,
            "sample_period_s": self.sample_period_s,
            "temperature_span_K": self.temperature_span_k,
            "payload": {
                "identifiable": False,
                "why": (
                    "one pose: the payload's gravity load is a constant at that pose, "
                    "indistinguishable from the zero offsets; weight and centre of gravity "
                    "need several orientations (ftbridge calibrate or a moving session)"
                ),
                "start_wrench": self.start_wrench.tolist(),
            },
            "drift": drift,
            "calibration_term": self.calibration_term,
            "calibration_effects": self.calibration_effects(),
            "implausible": self.implausible,
            "noise_sigma": self.sigma.tolist(),
            "noise_floor": {
                "force": float(np.sqrt(np.sum(self.sigma[:3] ** 2))),
                "torque": float(np.sqrt(np.sum(self.sigma[3:] ** 2))),
            },
            "error": {
                "before": self.before.to_dict(),
                "after": self.after.to_dict(),
                "after_calibration": (
                    self.after_calibration.to_dict() if self.after_calibration else None
                ),
                "start_s": START_S,
            },
            "held_out": self.held_out,
            "unexplained": [u.to_dict() for u in self.unexplained],
            "effects": [],
            "assumptions": self.notes,
        }


def _about_start(t: FloatArray, wrench: FloatArray) -> FloatArray:
    """The wrench less its start value (the mean over the first :data:`START_S`)."""
    first = t <= t[0] + START_S
    return np.asarray(wrench - wrench[first].mean(axis=0))


def _predict(fit: LinearDrift, hours: FloatArray, dT: FloatArray | None) -> FloatArray:
    return np.asarray(_design(hours, dT, fit.terms) @ fit.coef)


def _held_out(
    t: FloatArray,
    hours: FloatArray,
    dT: FloatArray | None,
    wrench: FloatArray,
    terms: tuple[str, ...],
) -> dict[str, object]:
    """Fit on the first four fifths, predict the last fifth (the drift extrapolated, as a
    calibration is used after it was made)."""
    cut = int(0.8 * t.size)
    train = slice(0, cut)
    fit = fit_linear(hours[train], None if dT is None else dT[train], wrench[train], terms)
    test = slice(cut, None)
    predicted = _predict(fit, hours[test], None if dT is None else dT[test])
    start = wrench[t <= t[0] + START_S].mean(axis=0)
    return {
        "terms": list(terms),
        "rows": int(t.size - cut),
        "from_s": float(t[cut]),
        "before": Metric.of(wrench[test] - start).to_dict(),
        "after": Metric.of(wrench[test] - predicted).to_dict(),
    }


def analyze_hold(dataset: Dataset, hold: Hold, *, min_gain: float = MIN_GAIN) -> HoldAnalysis:
    """The drift of a static hold (module docstring).

    Raises
    ------
    EstimationError
        If the hold has fewer than :data:`MIN_HOLD_ROWS` F/T rows.
    """
    ft = dataset.ft
    if len(ft) < MIN_HOLD_ROWS:
        raise EstimationError(
            f"a static hold of {len(ft)} F/T rows: the drift fit needs {MIN_HOLD_ROWS}"
        )
    t, wrench = np.asarray(ft.t), np.asarray(ft.wrench)
    t0 = float(t[0])
    hours = (t - t0) / 3600.0
    notes = [
        "static hold: one pose, so the payload's gravity load is not separated from the "
        "zero offsets; only the drift of the reading is fitted"
    ]
    dT: FloatArray | None = None
    temp_ref: float | None = None
    span: float | None = None
    if ft.temp_c is not None:
        temp = np.asarray(ft.temp_c)
        span = float(temp.max() - temp.min())
        if span >= MIN_TEMPERATURE_SPAN_K:
            # the reference: the start temperature (mean over the first START_S), where
            # the drift counts from, like the start value
            temp_ref = float(temp[t <= t0 + START_S].mean())
            dT = temp - temp_ref
        else:
            notes.append(
                f"temp_c spans {span:.3f} K (< {MIN_TEMPERATURE_SPAN_K} K): no thermal drift fitted"
            )
    sigma = noise_floor(wrench)
    time_only = fit_linear(hours, None, wrench, ("time",))
    alternatives = {"time": time_only}
    joint: LinearDrift | None = time_only
    separable: bool | None = None
    if dT is not None:
        alternatives["temperature"] = fit_linear(hours, dT, wrench, ("temperature",))
        both = fit_linear(hours, dT, wrench, ("time", "temperature"))
        rho = float(both.term_correlation or 0.0)
        separable = abs(rho) <= COLLINEAR_RHO
        if separable:
            joint = both
        else:
            joint = None
            notes.append(
                f"time and temperature cannot be separated in this hold: their estimates "
                f"correlate by {rho:+.3f} (the temperature followed time nearly linearly); "
                "each alone is under drift.alternatives -- record a hold whose temperature "
                "goes up and down to separate them"
            )
    # the calibration's one term: the single-term fit with the smaller whitened residual
    term = min(alternatives, key=lambda k: alternatives[k].whitened_sse(sigma))
    cal = alternatives[term]
    reported = joint if joint is not None else cal
    significant = any(
        bool(np.any(np.abs(reported.rate(x)) > SIGNIFICANT_SIGMA * reported.rate_std(x)))
        for x in reported.terms
    )
    implausible = [
        {"term": x, "why": why, "likelier": likelier}
        for x in reported.terms
        if (v := judge_hold_drift(x, reported.rate(x))) is not None
        for why, likelier in [v]
    ]
    wrench_rel = _about_start(t, wrench)
    before = Metric.of(wrench_rel)
    after = Metric.of(reported.residual)
    after_cal = Metric.of(cal.residual) if cal is not reported else None
    held_out = _held_out(t, hours, dT, wrench, reported.terms)
    unexplained = leftovers(
        t, None if dT is None else np.asarray(ft.temp_c), reported, sigma, min_gain
    )
    if significant and cal is not reported:
        notes.append(
            f"the calibration's bias_drift holds one term: per {'s' if term == 'time' else 'K'}"
            f" (the single term with the smaller residual); the error with it is "
            "error.after_calibration"
        )
    return HoldAnalysis(
        hold,
        float(t[-1] - t0),
        float(np.median(np.diff(t))),
        span,
        sigma,
        joint,
        alternatives,
        separable,
        term if significant else None,
        cal,
        significant,
        implausible,
        before,
        after,
        after_cal,
        held_out,
        unexplained,
        t0,
        temp_ref,
        notes,
    )
