"""``ftbridge analyze``: fit the paper's model, trace the residual to effects, refit, report.

1. Baseline: the paper's model (weight, centre of gravity, zero offsets; the gravity
   direction too when the poses come from the robot alone, whose base tilt is unknown) by
   least squares on the 50 ms windows of the whole session; the frames (``A_F^S``,
   ``A_LT^B``) from the dwell windows by :func:`~ftbridge.estimator.identification.
   identify_dataset` when the session has them.
2. Selection, one effect a round: every library effect not yet in the model is added in
   turn, switched off, and judged on the model linearised there by its blocked
   cross-validated error (five contiguous blocks of time, never shuffled samples) and by
   BIC. The best is taken if it lowers the out-of-sample RMS by at least ``min_gain``
   and lowers BIC; the model is then refitted jointly (Gauss-Newton) and the next round
   starts. A generic pose family (quadratic in the gravity direction) competes too: when it
   explains more than any library effect, selection stops rather than force the structure
   into a wrong effect.
3. The final residual is tested for whiteness and against every signal available; what
   still explains it is ``unexplained``.
4. Every stage (baseline, then each effect added) is evaluated on the check session, or on
   held-out blocks of the fit session (refitted without them).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import (
    STATE_BLOCKS,
    WINDOW_S,
    EffectModel,
    Structure,
    WindowData,
    extend_params,
    pose_stream,
    tilted_gravity,
    window_means,
)
from ftbridge.estimator.fitting import (
    Fit,
    Normal,
    cv_sse,
    folds,
    gauss_newton,
    jacobian,
    noise_sigma,
)
from ftbridge.estimator.frames import skew
from ftbridge.estimator.gravity import tilt_angles_deg
from ftbridge.estimator.identification import identify_dataset, transform_to_dict
from ftbridge.estimator.plausibility import Context, Verdict, judge
from ftbridge.estimator.residual_tests import (
    Correlate,
    Whiteness,
    explaining_signals,
    strongest_frequency,
    whiteness,
)
from ftbridge.estimator.static_drift import HoldAnalysis, analyze_hold, static_hold

FloatArray = NDArray[np.float64]

#: Relative drop of the out-of-sample RMS an effect must bring to be taken.
MIN_GAIN = 0.03
#: Creep time constants (s) tried when the effect is first considered.
_CREEP_TAUS_S = (1.0, 3.0, 10.0, 30.0, 100.0)
#: Low-pass time constants (s) a signal filter's fit starts from.
_FILTER_TAUS_S = (0.02, 0.2, 2.0)
#: Huber threshold (whitened residual norm of a window) and iterations of a state fit.
_HUBER_K = 3.0
_HUBER_ITERATIONS = 8
#: Starting time constants of the effects that have one.
_TIME_CONSTANT_STARTS = {"creep": _CREEP_TAUS_S, "signal_filter": _FILTER_TAUS_S}
#: Correlations of parameter estimates at least this strong are reported.
_REPORTED_CORRELATION = 0.5
#: Effects that need motion or a time base: not tried on a static-pose table.
_DYNAMIC_EFFECTS = ("time_offset", "inertial", "creep", "signal_filter")
#: Human names of the generic pose family.
POSE_QUADRATIC = "pose: quadratic terms of the gravity direction in the sensor frame"


@dataclass(frozen=True)
class ErrorMetric:
    """docs/dataset.md's error: window means of the compensated wrench against zero."""

    force_rms: float
    force_max: float
    torque_rms: float
    torque_max: float

    @classmethod
    def of(cls, compensated: FloatArray) -> ErrorMetric:
        """RMS and max of the force-vector and torque-vector norms of (K, 6) windows."""
        f = np.linalg.norm(compensated[:, :3], axis=1)
        m = np.linalg.norm(compensated[:, 3:], axis=1)
        return cls(
            float(np.sqrt(np.mean(f**2))),
            float(np.max(f)),
            float(np.sqrt(np.mean(m**2))),
            float(np.max(m)),
        )

    def to_dict(self) -> dict[str, float]:
        """``{"force_rms", "force_max", "torque_rms", "torque_max"}``."""
        return {
            "force_rms": self.force_rms,
            "force_max": self.force_max,
            "torque_rms": self.torque_rms,
            "torque_max": self.torque_max,
        }


@dataclass(frozen=True)
class FoundEffect:
    """An effect the analysis took, with the evidence for it.

    Attributes
    ----------
    name : str
    params, std : dict
        docs/dataset.md's parameters of the final joint fit, and their one-sigma errors.
    cv_gain : float
        Relative drop of the blocked cross-validated RMS when it was added.
    delta_bic : float
    error_drop, torque_error_drop : float
        Drop of the evaluated force RMS (N) and torque RMS (N*m) when it was added.
    """

    name: str
    params: dict[str, object]
    std: dict[str, object]
    cv_gain: float
    delta_bic: float
    error_drop: float = 0.0
    torque_error_drop: float = 0.0
    correlations: list[dict[str, object]] = field(default_factory=list)

    @property
    def evidence(self) -> str:
        """One sentence for the report."""
        return (
            f"adding it lowered the blocked 5-fold cross-validated error by "
            f"{100 * self.cv_gain:.1f} % (BIC {self.delta_bic:+.0f})"
        )

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's ``effects`` item, with the standard errors and scores."""
        return {
            "name": self.name,
            "params": self.params,
            "std_errors": self.std,
            "evidence": self.evidence,
            "error_drop": self.error_drop,
            "torque_error_drop": self.torque_error_drop,
            "cv_gain": self.cv_gain,
            "delta_bic": self.delta_bic,
            "correlations": self.correlations,
        }


@dataclass(frozen=True)
class Implausible:
    """An effect whose fit lies outside what real hardware produces: not a finding.

    Attributes
    ----------
    name : str
    params : dict
        The fitted parameters (of the model with it added).
    verdict : Verdict
        Why it is implausible, and the likelier cause.
    cv_gain : float
        What it would have lowered the cross-validated RMS by.
    """

    name: str
    params: dict[str, object]
    verdict: Verdict
    cv_gain: float

    def to_dict(self) -> dict[str, object]:
        """docs/dataset.md's ``implausible`` item."""
        return {
            "name": self.name,
            "params": self.params,
            "why": self.verdict.why,
            "likelier": self.verdict.likelier,
            "cv_gain": self.cv_gain,
        }


@dataclass(frozen=True)
class Stage:
    """The model after each step: the baseline, then one more effect each."""

    label: str
    fit: Fit
    metric: ErrorMetric


@dataclass(frozen=True)
class Analysis:
    """Everything ``analyze`` found; :meth:`report` is docs/dataset.md's ``report.json``."""

    stages: list[Stage]
    effects: list[FoundEffect]
    unexplained: list[Correlate]
    whiteness_before: Whiteness
    whiteness_after: Whiteness
    sigma: FloatArray
    data: WindowData
    evaluated_on: str
    evaluation_data: WindowData
    frames: dict[str, object]
    pose_source: str
    assumptions: list[str] = field(default_factory=list)
    skipped_rows: dict[str, int] = field(default_factory=dict)
    min_gain: float = MIN_GAIN
    implausible: list[Implausible] = field(default_factory=list)

    @property
    def baseline(self) -> Stage:
        """The paper's model."""
        return self.stages[0]

    @property
    def final(self) -> Stage:
        """The model with every effect taken."""
        return self.stages[-1]

    @property
    def final_model(self) -> EffectModel:
        """The final model's parameters."""
        return self.final.fit.model

    def compensated(self, stage: Stage, data: WindowData | None = None) -> FloatArray:
        """Window means of the compensated wrench of ``stage`` (default: evaluation data)."""
        return stage.fit.model.compensate(self.evaluation_data if data is None else data)

    def calibration_effects(self) -> dict[str, dict[str, object]]:
        """The effects as a calibration file's ``effects`` object (what the daemon applies
        online, see :mod:`ftbridge.estimator.effect_compensator`)."""
        model = self.final_model
        out: dict[str, dict[str, object]] = {}
        for e in self.effects:
            params = dict(e.params)
            if e.name == "bias_drift" and params.get("per") == "K":
                params["temp_ref_c"] = model.structure.temp_ref
            out[e.name] = params
        return out

    def report(self) -> dict[str, object]:
        """The JSON report of docs/dataset.md, with more detail under extra keys."""
        model = self.final_model
        base = self.baseline.fit.model
        return {
            "baseline": self.baseline.metric.to_dict(),
            "final": self.final.metric.to_dict(),
            "evaluated_on": self.evaluated_on,
            "payload": _payload(model),
            "baseline_payload": _payload(base),
            "frames": self.frames,
            "effects": [e.to_dict() for e in self.effects],
            "calibration_effects": self.calibration_effects(),
            "unexplained": [u.to_dict() for u in self.unexplained],
            "implausible": [i.to_dict() for i in self.implausible],
            "static_poses": self.data.static,
            "stages": [
                {"model": s.label, **s.metric.to_dict(), "bic": s.fit.bic} for s in self.stages
            ],
            "pose_source": self.pose_source,
            "noise_sigma_window": self.sigma.tolist(),
            "residual_whiteness": {
                "baseline": self.whiteness_before.to_dict(),
                "final": self.whiteness_after.to_dict(),
            },
            "windows": {
                "length_s": WINDOW_S,
                "fit": len(self.data),
                "fit_skipped": self.data.skipped_windows,
                "ft_rows_per_window_median": float(np.median(self.data.rows)),
                "evaluated": len(self.evaluation_data),
                "evaluated_skipped": self.evaluation_data.skipped_windows,
            },
            "min_gain": self.min_gain,
            "skipped_rows": self.skipped_rows,
            "assumptions": self.assumptions,
        }


def payload_covariance(fit: Fit) -> FloatArray:
    """The covariance of the fit's payload as a calibration stores it: ``(g, F0, x, M0)``
    (:data:`ftbridge.estimator.uncertainty.PARAMETERS`), from the joint fit's covariance of
    all its parameters (the effects' correlations with the payload included).

    The fit has the weight ``G`` and, with ``gravity_tilt``, two tilt angles ``a`` of the
    direction ``u(a)``; ``g = G u``, so ``dg = u dG + G (du/da) da`` (``du/da`` by central
    differences, step 1e-7 rad) and the others map one to one: ``Sigma_12 = M Sigma M^T``.
    Without the tilt the direction is held and ``g`` varies along ``u`` only.
    """
    model = fit.model
    slices = model.structure.slices()
    M = np.zeros((12, model.structure.size))
    u = model.gravity_dir
    M[0:3, slices["base.weight_N"]] = u[:, None]
    for row, key in ((3, "base.F0_N"), (6, "base.cog_m"), (9, "base.M0_Nm")):
        M[row : row + 3, slices[key]] = np.eye(3)
    if "gravity_tilt.tilt_rad" in slices:
        G = float(model.block("base", "weight_N")[0])
        u0, a = model.structure.nominal_gravity, model.block("gravity_tilt", "tilt_rad")
        h = 1e-7
        for j, column in enumerate(
            range(slices["gravity_tilt.tilt_rad"].start, slices["gravity_tilt.tilt_rad"].stop)
        ):
            d = np.zeros(2)
            d[j] = h
            M[0:3, column] = G * (tilted_gravity(u0, a + d) - tilted_gravity(u0, a - d)) / (2 * h)
    C = M @ fit.covariance @ M.T
    return np.asarray(0.5 * (C + C.T), dtype=np.float64)


def _payload(model: EffectModel) -> dict[str, object]:
    u = model.gravity_dir
    return {
        "weight_N": float(model.block("base", "weight_N")[0]),
        "cog_m": model.block("base", "cog_m").tolist(),
        "F0_N": model.block("base", "F0_N").tolist(),
        "M0_Nm": model.block("base", "M0_Nm").tolist(),
        "gravity_dir": u.tolist(),
        "gravity_tilt_deg": tilt_angles_deg(u).tolist(),
    }


# --------------------------------------------------------------------------------------------
# The baseline
# --------------------------------------------------------------------------------------------


def _initial_baseline(data: WindowData, structure: Structure) -> FloatArray:
    """Linear least squares of the paper's model at the nominal gravity direction.

    ``F = G d + F0`` (linear in G, F0), then ``M = -S(G d) c + M0`` (linear in c, M0).
    """
    d = np.einsum("nji,j->ni", data.stream.orientation(data.t), structure.nominal_gravity)
    k = len(data)
    eye = np.broadcast_to(np.eye(3), (k, 3, 3))
    A_f = np.concatenate([d[:, :, None], eye], axis=2).reshape(3 * k, 4)
    sol_f, *_ = np.linalg.lstsq(A_f, data.wrench[:, :3].reshape(-1), rcond=None)
    G, F0 = float(sol_f[0]), sol_f[1:]
    if G <= 0.0:
        raise EstimationError(
            "the identified weight is not positive: check the pose frame (meta.toml) and signs"
        )
    A_m = np.concatenate([-skew(G * d), eye], axis=2).reshape(3 * k, 6)
    sol_m, *_ = np.linalg.lstsq(A_m, data.wrench[:, 3:].reshape(-1), rcond=None)
    parts = [np.array([G]), F0, sol_m[:3], sol_m[3:]]
    params = np.concatenate(parts)
    if structure.has("gravity_tilt"):
        params = np.concatenate([params, np.zeros(2)])
    return params


def _frames(dataset: Dataset) -> tuple[dict[str, object], FloatArray | None, list[str]]:
    """Frames from the dwell windows (identify), or what meta.toml says, with notes."""
    notes: list[str] = []
    try:
        ident = identify_dataset(dataset)
    except (EstimationError, ValueError) as err:
        notes.append(f"frames not identified (no usable dwell windows: {err})")
        meta = dataset.meta
        return (
            {
                "flange_to_sensor": (
                    transform_to_dict(meta.flange_to_sensor)
                    if meta.flange_to_sensor is not None
                    else None
                ),
                "tracker_to_base": None,
            },
            meta.flange_to_sensor,
            notes,
        )
    notes += list(ident.assumptions)
    report = ident.report(dataset)["frames"]
    assert isinstance(report, dict)
    if ident.global_model is not None:
        report["tracker_to_base_matrix"] = ident.global_model.A_LT_B.tolist()
    return report, ident.A_F_S, notes


# --------------------------------------------------------------------------------------------
# Selection
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Candidate:
    name: str
    variant: str | None
    structure: Structure
    params: FloatArray
    cv_gain: float
    delta_bic: float


def _candidate_structures(
    current: Structure, has_temperature: bool, static: bool, refused: set[tuple[str, str | None]]
) -> list[tuple[str, str | None]]:
    """``(effect, variant)`` pairs to try next: each effect not yet in the model (the
    diagonal gain before the full one), none refused as implausible."""
    out: list[tuple[str, str | None]] = []
    for name in (
        "time_offset",
        "signal_filter",
        "bias_drift",
        "inertial",
        "gravity_tilt",
        "sensor_gain",
        "creep",
        "cable",
    ):
        if static and name in _DYNAMIC_EFFECTS:
            continue
        if name == "sensor_gain" and current.has(name):
            if current.gain_form == "diagonal":
                out.append((name, "full"))
            continue
        if current.has(name):
            continue
        if name == "bias_drift":
            out.append((name, "s"))
            if has_temperature:
                out.append((name, "K"))
        elif name == "sensor_gain":
            out.append((name, "diagonal"))
        else:
            out.append((name, None))
    return [c for c in out if c not in refused]


def state_columns(structure: Structure) -> NDArray[np.bool_]:
    """Which parameters are initial states of a session (see :func:`cv_sse`)."""
    mask = np.zeros(structure.size, dtype=bool)
    for key, sl in structure.slices().items():
        if key in STATE_BLOCKS:
            mask[sl] = True
    return mask


def _cv(fit: Fit, n_windows: int) -> float:
    """Blocked cross-validated SSE of a fit, its states free."""
    return cv_sse(fit.residual, fit.jacobian, n_windows, state_columns(fit.model.structure))


def _score(
    fit: Fit,
    J_new: FloatArray,
    n_windows: int,
    cv_current: float,
    free_new: NDArray[np.bool_] | None = None,
) -> tuple[float, float, float]:
    """(cv gain, delta BIC, in-sample SSE) of adding columns ``J_new`` to ``fit``
    (``free_new``: which of them are initial states)."""
    J = np.hstack([fit.jacobian, J_new])
    if free_new is None:
        free_new = np.zeros(J_new.shape[1], dtype=bool)
    free = np.concatenate([state_columns(fit.model.structure), free_new])
    cv = cv_sse(fit.residual, J, n_windows, free)
    normal = Normal.of(J, fit.residual)
    sse = normal.sse(normal.solve())
    rank = normal.rank()
    delta_bic = fit.n * math.log(sse / fit.sse) + (rank - fit.rank) * math.log(fit.n)
    return 1.0 - math.sqrt(cv / cv_current), delta_bic, sse


def _evaluate_candidate(
    fit: Fit,
    name: str,
    variant: str | None,
    data: WindowData,
    sigma: FloatArray,
    cv_current: float,
) -> _Candidate:
    """Score adding one effect: on the model linearised with the effect switched off, or,
    for a filter (which has no "off" amplitude), by a short fit from a few time constants."""
    structure = fit.model.structure.with_effect(name, variant)
    start = extend_params(fit.model, structure)
    slices = structure.slices()
    if name == "signal_filter":
        best_fit: Fit | None = None
        for tau_f in _FILTER_TAUS_S:
            params = start.copy()
            params[slices["signal_filter.log_tau_s"]] = math.log(tau_f)
            trial = gauss_newton(EffectModel(structure, params), data, sigma, max_iter=4)
            if best_fit is None or trial.sse < best_fit.sse:
                best_fit = trial
        assert best_fit is not None
        cv = _cv(best_fit, len(data))
        return _Candidate(
            name,
            variant,
            structure,
            best_fit.model.params,
            1.0 - math.sqrt(cv / cv_current),
            best_fit.bic - fit.bic,
        )
    new_keys = {k for k in slices if k.startswith(f"{name}.")}
    taus: tuple[float | None, ...] = _CREEP_TAUS_S if name == "creep" else (None,)
    bic_shift = 0.0
    if name == "sensor_gain" and variant == "full":
        # The full form contains the diagonal: judge what it adds beyond it.
        base = fit.model.structure.without("sensor_gain")
        without = gauss_newton(EffectModel(base, extend_params(fit.model, base)), data, sigma)
        bic_shift = fit.bic - without.bic
        fit = without
    best: _Candidate | None = None
    best_sse = math.inf
    for tau in taus:
        params = start.copy()
        if tau is not None:
            params[slices["creep.log_tau_s"]] = math.log(tau)
        model = EffectModel(structure, params)
        J_full = jacobian(model, data, sigma, blocks=new_keys)
        columns = np.sort(
            np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in new_keys])
        )
        J_new = J_full[:, columns]
        used = np.linalg.norm(J_new, axis=0) > 0.0
        free_new = state_columns(structure)[columns][used]
        gain, delta_bic, sse = _score(fit, J_new[:, used], len(data), cv_current, free_new)
        if sse < best_sse:
            best_sse = sse
            best = _Candidate(name, variant, structure, params, gain, delta_bic - bic_shift)
    assert best is not None
    return best


def pose_quadratic(data: WindowData, model: EffectModel) -> FloatArray:
    """``d_x^2, d_y^2, d_x d_y, d_x d_z, d_y d_z`` of the gravity direction in S, (K, 5)."""
    d = np.einsum("nji,j->ni", data.stream.orientation(data.t + model.offset_s), model.gravity_dir)
    x, y, z = d.T
    return np.stack([x * x, y * y, x * y, x * z, y * z], axis=1)


def _generic_columns(features: FloatArray, sigma: FloatArray) -> FloatArray:
    """Columns of a per-channel regression on ``features``, whitened, (6 K, 6 m)."""
    k, m = features.shape
    J = np.zeros((k, 6, 6 * m))
    for c in range(6):
        J[:, c, c * m : (c + 1) * m] = features / sigma[c]
    return J.reshape(6 * k, 6 * m)


def _std_params(fit: Fit, name: str) -> dict[str, object]:
    """One-sigma errors of an effect's parameters, in the units of its report."""
    out: dict[str, object] = {}
    for block, _ in fit.model.structure.effect_blocks(name):
        std = fit.std(f"{name}.{block}")
        if block == "log_tau_s":
            out["tau_s"] = fit.model.tau_s(name) * float(std[0])  # d tau = tau d ln tau
        elif block == "tilt_rad":
            out["deg"] = np.degrees(std).tolist()
        elif std.size == 1:
            out[block] = float(std[0])
        else:
            out[block] = std.tolist()
    return out


def _parameter_names(structure: Structure) -> list[str]:
    names: list[str] = []
    for effect, block, size in structure.blocks():
        names += (
            [f"{effect}.{block}"] if size == 1 else [f"{effect}.{block}[{i}]" for i in range(size)]
        )
    return names


def _correlations(fit: Fit, name: str) -> list[dict[str, object]]:
    """The strongest correlation of each of an effect's parameter estimates with one of
    another effect (or of the baseline), where it reaches ``_REPORTED_CORRELATION``: the
    parameters the data cannot tell apart."""
    cov = fit.covariance
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    ok = std > 0.0
    corr = np.zeros_like(cov)
    corr[np.ix_(ok, ok)] = cov[np.ix_(ok, ok)] / np.outer(std[ok], std[ok])
    names = _parameter_names(fit.model.structure)
    own = np.array([n.startswith(f"{name}.") for n in names])
    out: list[dict[str, object]] = []
    for i in np.flatnonzero(own & ok):
        others = np.where(own, 0.0, np.abs(corr[i]))
        j = int(np.argmax(others))
        if others[j] >= _REPORTED_CORRELATION:
            out.append({"param": names[i], "with": names[j], "rho": float(corr[i, j])})
    return out


def refit_states(model: EffectModel, data: WindowData, sigma: FloatArray) -> EffectModel:
    """``model`` with the initial states of creep and filter estimated on ``data``,
    everything else held: a new session starts from its own state.

    The states enter linearly; they are fitted by iteratively reweighted least squares
    with Huber weights ``min(1, k / |r|)`` per window (``|r|`` the whitened residual's norm,
    ``k = 3``), so that a contact during the session (tens of noise levels) does not pull
    the states off.
    """
    slices = model.structure.slices()
    keys = {k for k in STATE_BLOCKS if k in slices}
    if not keys:
        return model
    columns = np.concatenate([np.arange(slices[k].start, slices[k].stop) for k in keys])
    params = model.params.copy()
    params[columns] = 0.0
    start = EffectModel(model.structure, params)
    r = (start.residual(data) / sigma).reshape(-1)
    J = jacobian(start, data, sigma, blocks=keys)[:, columns]
    weights = np.ones(len(data))
    x = np.zeros(columns.size)
    for _ in range(_HUBER_ITERATIONS):
        w = np.repeat(np.sqrt(weights), 6)
        x = Normal.of(J * w[:, None], r * w).solve()
        norm = np.linalg.norm((r - J @ x).reshape(-1, 6), axis=1)
        weights = np.minimum(1.0, _HUBER_K / np.maximum(norm, 1e-12))
    params[columns] = x
    return EffectModel(model.structure, params)


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _held_out(fit: Fit, data: WindowData, sigma: FloatArray) -> FloatArray:
    """Compensated windows of each block, from the model refitted on the other blocks
    (the creep and filter run over the whole session: they are the model's, not fitted)."""
    out = np.zeros_like(data.wrench)
    for block in folds(len(data)):
        train = np.setdiff1d(np.arange(len(data)), block)
        refit = gauss_newton(fit.model, data.subset(train), sigma, max_iter=6)
        out[block] = refit.model.compensate(data)[block]
    return out


def _signal_families(
    data: WindowData, model: EffectModel, residual: FloatArray
) -> dict[str, FloatArray]:
    """Every signal the final residual is tested against."""
    tau = (data.t - data.t[0]) / max(float(data.t[-1] - data.t[0]), 1e-9)
    families: dict[str, FloatArray] = {
        "time (a cubic trend)": np.stack([tau, tau**2, tau**3], axis=1),
        "time since the start (an unsettled initial state)": np.exp(-tau[:, None] / [0.02, 0.1]),
        POSE_QUADRATIC: pose_quadratic(data, model),
    }
    d = np.einsum("nji,j->ni", data.stream.orientation(data.t + model.offset_s), model.gravity_dir)
    families["pose: the gravity direction in the sensor frame"] = d
    p = data.stream.position(data.t + model.offset_s)
    p = p - p.mean(axis=0)
    families["position: where the sensor is (linear and quadratic)"] = np.hstack(
        [p, p**2, p[:, [0]] * p[:, [1]], p[:, [0]] * p[:, [2]], p[:, [1]] * p[:, [2]]]
    )
    if data.temp_c is not None:
        dT = data.temp_c - data.temp_c.mean()
        families["sensor temperature"] = np.stack([dT, dT**2], axis=1)
    if data.static:
        return families
    motion = data.motion.at(data.t + model.offset_s)
    speed = np.linalg.norm(motion.w, axis=1)
    families["angular rate of the sensor"] = np.hstack([motion.w, speed[:, None]])
    f = strongest_frequency(residual, WINDOW_S)
    phase = 2.0 * np.pi * f * (data.t - data.t[0])
    families[f"a periodic signal at {f:.3g} Hz"] = np.stack([np.sin(phase), np.cos(phase)], axis=1)
    return families


def _backward_elimination(
    fit: Fit,
    base_effects: tuple[str, ...],
    data: WindowData,
    sigma: FloatArray,
    min_gain: float,
    say: Callable[[str], None],
) -> Fit:
    """Drop, one at a time, the effect whose removal costs least, while that costs less than
    ``min_gain`` of the cross-validated RMS (an effect taken early may be made redundant by
    later ones)."""
    while True:
        cv_full = _cv(fit, len(data))
        weakest: tuple[float, str, Fit] | None = None
        for name in fit.model.structure.effects:
            if name in base_effects:
                continue
            reduced = fit.model.structure.without(name)
            refit = gauss_newton(
                EffectModel(reduced, extend_params(fit.model, reduced)), data, sigma
            )
            loss = 1.0 - math.sqrt(cv_full / _cv(refit, len(data)))
            if loss < min_gain and (weakest is None or loss < weakest[0]):
                weakest = (loss, name, refit)
        if weakest is None:
            return fit
        loss, name, fit = weakest
        say(
            f"dropped {name}: without it the cross-validated error rises by only {100 * loss:.1f} %"
        )


def _stage_fits(
    final: Fit, base_effects: tuple[str, ...], data: WindowData, sigma: FloatArray
) -> list[tuple[str, Fit]]:
    """The baseline and the models with the final effects added one by one, in order."""
    s = final.model.structure
    added = [e for e in s.effects if e not in base_effects]
    fits: list[tuple[str, Fit]] = []
    for i in range(len(added)):
        structure = s
        for name in added[i:]:
            structure = structure.without(name)
        start = EffectModel(structure, extend_params(final.model, structure))
        fits.append((added[i - 1] if i else "baseline", gauss_newton(start, data, sigma)))
    fits.append((added[-1] if added else "baseline", final))
    return fits


def _context(dataset: Dataset, data: WindowData) -> Context:
    """The longest sample period of the F/T and the pose stream (median steps)."""
    ft_step = float(np.median(np.diff(dataset.ft.t))) if len(dataset.ft) > 1 else 0.0
    pose_step = float(np.median(np.diff(data.stream.t)))
    duration = float(data.t[-1] - data.t[0])
    return Context(0.0 if data.static else max(ft_step, pose_step), duration)


def _select(
    fit: Fit,
    data: WindowData,
    sigma: FloatArray,
    context: Context,
    min_gain: float,
    say: Callable[[str], None],
    banned: frozenset[str] = frozenset(),
) -> tuple[Fit, list[Implausible]]:
    """Forward selection, one effect a round; a candidate whose joint fit is implausible
    is set aside (with its likelier cause) and the next best one tried. ``banned``
    effects (implausible in a final joint fit) are not tried."""
    implausible: list[Implausible] = []
    refused: set[tuple[str, str | None]] = set()
    while True:
        cv_current = _cv(fit, len(data))
        candidates = [
            _evaluate_candidate(fit, name, variant, data, sigma, cv_current)
            for name, variant in _candidate_structures(
                fit.model.structure, data.temp_c is not None, data.static, refused
            )
            if name not in banned
        ]
        candidates.sort(key=lambda c: -c.cv_gain)
        for c in candidates:
            say(
                f"  candidate {c.name:13s} {c.variant or '':8s} cv gain {100 * c.cv_gain:6.2f} %"
                f"  BIC {c.delta_bic:+10.1f}"
            )
        generic_gain, _, _ = _score(
            fit, _generic_columns(pose_quadratic(data, fit.model), sigma), len(data), cv_current
        )
        taken = False
        for best in candidates:
            if best.cv_gain < min_gain or best.delta_bic >= 0.0:
                break
            if generic_gain > best.cv_gain and best.name != "cable":
                say(
                    f"  a generic pose term explains more ({100 * generic_gain:.1f} %) than "
                    f"{best.name}: stopping, the rest is reported as unexplained"
                )
                break
            trial = gauss_newton(EffectModel(best.structure, best.params), data, sigma)
            verdict = judge(best.name, trial.model, context)
            if verdict is not None and best.name in _TIME_CONSTANT_STARTS:
                # A time constant's fit has local minima: try the other starts before
                # calling the effect implausible.
                other = _plausible_restart(best, trial, data, sigma, context, cv_current)
                if other is not None:
                    trial, verdict = other, None
            if verdict is not None:
                say(f"  {best.name} is implausible: {verdict.why}; likelier: {verdict.likelier}")
                implausible.append(
                    Implausible(
                        best.name, trial.model.effect_params(best.name), verdict, best.cv_gain
                    )
                )
                refused.add((best.name, best.variant))
                continue
            fit = trial
            taken = True
            refused.clear()  # with another effect in, a refused one may fit plausibly
            say(f"took {best.name}: whitened residual RMS {math.sqrt(fit.sse / fit.n):.2f}")
            break
        if not taken:
            return fit, implausible


def _plausible_restart(
    candidate: _Candidate,
    first: Fit,
    data: WindowData,
    sigma: FloatArray,
    context: Context,
    cv_current: float,
) -> Fit | None:
    """The best plausible fit of a time-constant effect from the other starting time
    constants, if one still lowers the cross-validated error enough; else None."""
    key = f"{candidate.name}.log_tau_s"
    sl = candidate.structure.slices()[key]
    best: Fit | None = None
    for tau in _TIME_CONSTANT_STARTS[candidate.name]:
        params = candidate.params.copy()
        params[sl] = math.log(tau)
        trial = gauss_newton(EffectModel(candidate.structure, params), data, sigma)
        if judge(candidate.name, trial.model, context) is None and (
            best is None or trial.sse < best.sse
        ):
            best = trial
    if best is None or best.sse >= first.sse * 1.5:
        return None
    gain = 1.0 - math.sqrt(_cv(best, len(data)) / cv_current)
    return best if gain >= MIN_GAIN else None


def _evaluate(
    fits: list[tuple[str, Fit]],
    data: WindowData,
    sigma: FloatArray,
    evaluation: WindowData | None,
) -> list[Stage]:
    """Each stage's error on the check session (states estimated there) or held out."""
    if evaluation is not None:
        comps = [refit_states(f.model, evaluation, sigma).compensate(evaluation) for _, f in fits]
    else:
        comps = [_held_out(f, data, sigma) for _, f in fits]
    return [Stage(label, f, ErrorMetric.of(c)) for (label, f), c in zip(fits, comps, strict=True)]


def analyze_session(
    fit_dataset: Dataset,
    check_dataset: Dataset | None = None,
    *,
    min_gain: float = MIN_GAIN,
    progress: Callable[[str], None] | None = None,
) -> Analysis | HoldAnalysis:
    """:func:`analyze`, or the drift of a static hold when the session holds one pose
    (:mod:`ftbridge.estimator.static_drift`).

    Raises
    ------
    DatasetError, EstimationError
        As :func:`analyze`; and for a check session beside a hold (a hold's drift is its
        own session's).
    """
    hold = static_hold(fit_dataset)
    if not hold.static:
        return analyze(fit_dataset, check_dataset, min_gain=min_gain, progress=progress)
    if check_dataset is not None:
        raise EstimationError(
            "the fit session is a static hold: its drift is not applied to a check session "
            "(analyze each hold on its own)"
        )
    if progress is not None:
        progress(
            f"a static hold of {len(fit_dataset.ft)} F/T rows (poses within "
            f"{hold.rotation_spread_deg:.3g} deg and {1e3 * hold.translation_spread_m:.3g} mm)"
        )
    return analyze_hold(fit_dataset, hold, min_gain=min_gain)


def analyze(
    fit_dataset: Dataset,
    check_dataset: Dataset | None = None,
    *,
    min_gain: float = MIN_GAIN,
    progress: Callable[[str], None] | None = None,
) -> Analysis:
    """Baseline, residual diagnosis, refit and evaluation of one session (docs/dataset.md).

    Parameters
    ----------
    fit_dataset : Dataset
    check_dataset : Dataset, optional
        A later session of the same cell: the fitted models are applied to it unchanged
        (only the initial states of creep and filter are estimated on it).
    min_gain : float
        Relative drop of the out-of-sample RMS an effect must bring.
    progress : callable, optional
        Called with a line of text at each step.

    Raises
    ------
    DatasetError, EstimationError
        For sessions the analysis cannot use; the message says why.
    """
    say = progress if progress is not None else (lambda line: None)
    if static_hold(fit_dataset).static:
        raise EstimationError(
            "the session holds one pose: its payload cannot be fitted, only its drift "
            "(analyze_session, as ftbridge analyze does)"
        )
    frames, A_F_S, notes = _frames(fit_dataset)
    stream = pose_stream(fit_dataset, A_F_S)
    data = window_means(fit_dataset, stream)
    if data.static:
        say(f"a static-pose table of {len(data)} poses, poses from the {stream.name}")
        notes.append(
            "static-pose table: effects that need motion or a time base (time_offset, "
            "inertial, creep, signal_filter) are not tried"
        )
    else:
        say(f"{len(data)} windows of {WINDOW_S * 1e3:.0f} ms, poses from the {stream.name}")
    context = _context(fit_dataset, data)
    base_effects: tuple[str, ...] = ("gravity_tilt",) if stream.name == "robot" else ()
    if base_effects:
        notes.append("robot-only poses: the base tilt against gravity is part of the baseline")
    structure = Structure(
        base_effects,
        "s",
        float(data.t[0]),
        float(data.temp_c[0]) if data.temp_c is not None else 0.0,
        np.asarray(stream.nominal_gravity, dtype=np.float64),
        position_ref=stream.position(data.t).mean(axis=0),
    )
    start = EffectModel(structure, _initial_baseline(data, structure))
    sigma = noise_sigma(start.residual(data))
    fit = baseline = gauss_newton(start, data, sigma)
    say(f"baseline: whitened residual RMS {math.sqrt(fit.sse / fit.n):.2f} (1 = noise only)")
    # Selection judges each step's provisional fit leniently (a time constant may still
    # move a lot as other effects come in); the final joint fit is judged in full, and
    # selection runs again without what is implausible there.
    lenient = Context(context.sample_period_s)
    implausible: list[Implausible] = []
    banned: set[str] = set()
    while True:
        fit, refused = _select(fit, data, sigma, lenient, min_gain, say, frozenset(banned))
        implausible += refused
        fit = _backward_elimination(fit, base_effects, data, sigma, min_gain, say)
        wrong = [
            (name, verdict)
            for name in fit.model.structure.effects
            if name not in base_effects and (verdict := judge(name, fit.model, context)) is not None
        ]
        if not wrong:
            break
        name, verdict = wrong[0]
        say(f"dropped {name}: in the joint fit it is implausible ({verdict.why})")
        implausible.append(Implausible(name, fit.model.effect_params(name), verdict, 0.0))
        banned.add(name)
        reduced = fit.model.structure.without(name)
        fit = gauss_newton(EffectModel(reduced, extend_params(fit.model, reduced)), data, sigma)

    evaluation: WindowData | None = None
    if check_dataset is not None:
        evaluation = window_means(check_dataset, pose_stream(check_dataset, A_F_S))
        if evaluation.stream.name != stream.name:
            raise EstimationError(
                f"the check session's poses come from the {evaluation.stream.name}, the fit "
                f"session's from the {stream.name}: record both with the same pose stream"
            )
    # Held-out validation: an effect whose addition does not lower the evaluated error
    # (force or torque) is spurious, however well it fitted.
    while True:
        judged = [
            (name, judge(name, fit.model, context))
            for name in fit.model.structure.effects
            if name not in base_effects
        ]
        wrong = [(name, v) for name, v in judged if v is not None]
        if wrong:
            name, verdict = wrong[0]
            say(f"dropped {name}: in the joint fit it is implausible ({verdict.why})")
            implausible.append(Implausible(name, fit.model.effect_params(name), verdict, 0.0))
            reduced = fit.model.structure.without(name)
            fit = gauss_newton(EffectModel(reduced, extend_params(fit.model, reduced)), data, sigma)
            continue
        fits = _stage_fits(fit, base_effects, data, sigma)
        stages = _evaluate(fits, data, sigma, evaluation)
        spurious = [
            stages[i].label
            for i in range(1, len(stages))
            if stages[i].metric.force_rms >= stages[i - 1].metric.force_rms
            and stages[i].metric.torque_rms >= stages[i - 1].metric.torque_rms
        ]
        if not spurious:
            break
        name = spurious[0]
        say(f"dropped {name}: it does not lower the held-out error")
        notes.append(f"{name} fitted but did not lower the held-out error: left out")
        reduced = fit.model.structure.without(name)
        fit = gauss_newton(EffectModel(reduced, extend_params(fit.model, reduced)), data, sigma)

    final = fit
    effects: list[FoundEffect] = []
    for i in range(1, len(fits)):
        (_, fit_before), (name, fit_after) = fits[i - 1], fits[i]
        cv_before = _cv(fit_before, len(data))
        cv_after = _cv(fit_after, len(data))
        before, after = stages[i - 1].metric, stages[i].metric
        effects.append(
            FoundEffect(
                name,
                final.model.effect_params(name),
                _std_params(final, name),
                1.0 - math.sqrt(cv_after / cv_before),
                fit_after.bic - fit_before.bic,
                before.force_rms - after.force_rms,
                before.torque_rms - after.torque_rms,
                _correlations(final, name),
            )
        )
    residual = final.residual.reshape(-1, 6)
    families = _signal_families(data, final.model, residual)
    unexplained = explaining_signals(residual, sigma, families, min_gain=min_gain)
    if evaluation is not None:
        notes.append(
            "on the check session the initial states of creep and filter are estimated "
            "(they are the session's, not the cell's); everything else is applied unchanged"
        )
    return Analysis(
        stages,
        effects,
        unexplained,
        whiteness(baseline.residual.reshape(-1, 6)),
        whiteness(residual),
        sigma,
        data,
        "check" if evaluation is not None else "held_out",
        evaluation if evaluation is not None else data,
        frames,
        stream.name,
        notes,
        fit_dataset.skipped_by_file(),
        min_gain,
        implausible,
    )
