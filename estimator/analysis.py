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

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.effects_model import (
    WINDOW_S,
    EffectModel,
    Structure,
    WindowData,
    extend_params,
    pose_stream,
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
from ftbridge.estimator.residual_tests import (
    Correlate,
    Whiteness,
    explaining_signals,
    strongest_frequency,
    whiteness,
)

FloatArray = NDArray[np.float64]

#: Relative drop of the out-of-sample RMS an effect must bring to be taken.
MIN_GAIN = 0.03
#: Creep time constants (s) tried when the effect is first considered.
_CREEP_TAUS_S = (1.0, 3.0, 10.0, 30.0, 100.0)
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
    structure: Structure
    params: FloatArray
    J: FloatArray
    cv_gain: float
    delta_bic: float


def _candidate_structures(
    current: Structure, has_temperature: bool
) -> list[tuple[str, str | None]]:
    out: list[tuple[str, str | None]] = []
    for name in ("time_offset", "bias_drift", "inertial", "gravity_tilt", "sensor_gain", "creep"):
        if current.has(name):
            continue
        if name == "bias_drift":
            out.append((name, "s"))
            if has_temperature:
                out.append((name, "K"))
        else:
            out.append((name, None))
    return out


def _score(
    fit: Fit, J_new: FloatArray, n_windows: int, cv_current: float
) -> tuple[float, float, float]:
    """(cv gain, delta BIC, in-sample SSE) of adding columns ``J_new`` to ``fit``."""
    J = np.hstack([fit.jacobian, J_new])
    cv = cv_sse(fit.residual, J, n_windows)
    normal = Normal.of(J, fit.residual)
    sse = normal.sse(normal.solve())
    rank = normal.rank()
    delta_bic = fit.n * math.log(sse / fit.sse) + (rank - fit.rank) * math.log(fit.n)
    return 1.0 - math.sqrt(cv / cv_current), delta_bic, sse


def _evaluate_candidate(
    fit: Fit,
    name: str,
    drift_per: str | None,
    data: WindowData,
    sigma: FloatArray,
    cv_current: float,
) -> _Candidate:
    structure = fit.model.structure.with_effect(name, drift_per)
    start = extend_params(fit.model, structure)
    new_keys = {k for k in structure.slices() if k.startswith(f"{name}.")}
    taus = _CREEP_TAUS_S if name == "creep" else (None,)
    best: _Candidate | None = None
    best_sse = math.inf
    for tau in taus:
        params = start.copy()
        if tau is not None:
            params[structure.slices()["creep.log_tau_s"]] = math.log(tau)
        model = EffectModel(structure, params)
        J_full = jacobian(model, data, sigma, blocks=new_keys)
        J_new = J_full[:, fit.model.structure.size :]
        J_new = J_new[:, np.linalg.norm(J_new, axis=0) > 0.0]
        gain, delta_bic, sse = _score(fit, J_new, len(data), cv_current)
        if sse < best_sse:
            best_sse = sse
            best = _Candidate(name, structure, params, J_new, gain, delta_bic)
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
    s = fit.model.structure
    if name == "time_offset":
        return {"offset_s": float(fit.std("time_offset.offset_s")[0])}
    if name == "bias_drift":
        return {"rate": fit.std("bias_drift.rate").tolist()}
    if name == "inertial":
        return {
            "mass_kg": float(fit.std("inertial.mass_kg")[0]),
            "inertia_xx_yy_zz_xy_xz_yz": fit.std("inertial.inertia").tolist(),
        }
    if name == "gravity_tilt":
        return {"deg": np.degrees(fit.std("gravity_tilt.tilt_rad")).tolist()}
    if name == "sensor_gain":
        return {"dK": fit.std("sensor_gain.dK").reshape(6, 3).tolist()}
    if name == "creep":
        log_tau = float(fit.std("creep.log_tau_s")[0])
        tau = math.exp(float(fit.model.block("creep", "log_tau_s")[0]))
        return {"tau_s": tau * log_tau, "fraction": float(fit.std("creep.fraction")[0])}
    raise ValueError(f"unknown effect {name!r} in {s.effects}")


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def _held_out(fit: Fit, data: WindowData, sigma: FloatArray) -> FloatArray:
    """Compensated windows of each block, from the model refitted on the other blocks."""
    out = np.zeros_like(data.wrench)
    for block in folds(len(data)):
        train = np.setdiff1d(np.arange(len(data)), block)
        refit = gauss_newton(fit.model, data.subset(train), sigma, max_iter=6)
        out[block] = refit.model.compensate(data.subset(block))
    return out


def _signal_families(
    data: WindowData, model: EffectModel, residual: FloatArray
) -> dict[str, FloatArray]:
    """Every signal the final residual is tested against."""
    tau = (data.t - data.t[0]) / max(float(data.t[-1] - data.t[0]), 1e-9)
    families: dict[str, FloatArray] = {
        "time (a cubic trend)": np.stack([tau, tau**2, tau**3], axis=1),
        POSE_QUADRATIC: pose_quadratic(data, model),
    }
    d = np.einsum("nji,j->ni", data.stream.orientation(data.t + model.offset_s), model.gravity_dir)
    families["pose: the gravity direction in the sensor frame"] = d
    motion = data.motion.at(data.t + model.offset_s)
    speed = np.linalg.norm(motion.w, axis=1)
    families["angular rate of the sensor"] = np.hstack([motion.w, speed[:, None]])
    if data.temp_c is not None:
        dT = data.temp_c - data.temp_c.mean()
        families["sensor temperature"] = np.stack([dT, dT**2], axis=1)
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
        cv_full = cv_sse(fit.residual, fit.jacobian, len(data))
        weakest: tuple[float, str, Fit] | None = None
        for name in fit.model.structure.effects:
            if name in base_effects:
                continue
            reduced = fit.model.structure.without(name)
            refit = gauss_newton(
                EffectModel(reduced, extend_params(fit.model, reduced)), data, sigma
            )
            loss = 1.0 - math.sqrt(cv_full / cv_sse(refit.residual, refit.jacobian, len(data)))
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
        A later session of the same cell: the fitted models are applied to it unchanged.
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
    frames, A_F_S, notes = _frames(fit_dataset)
    stream = pose_stream(fit_dataset, A_F_S)
    data = window_means(fit_dataset, stream)
    say(f"{len(data)} windows of {WINDOW_S * 1e3:.0f} ms, poses from the {stream.name}")
    base_effects: tuple[str, ...] = ("gravity_tilt",) if stream.name == "robot" else ()
    if base_effects:
        notes.append("robot-only poses: the base tilt against gravity is part of the baseline")
    structure = Structure(
        base_effects,
        "s",
        float(data.t[0]),
        float(data.temp_c[0]) if data.temp_c is not None else 0.0,
        np.asarray(stream.nominal_gravity, dtype=np.float64),
    )
    start = EffectModel(structure, _initial_baseline(data, structure))
    sigma = noise_sigma(start.compensate(data))
    fit = baseline = gauss_newton(start, data, sigma)
    say(f"baseline: whitened residual RMS {math.sqrt(fit.sse / fit.n):.2f} (1 = noise only)")
    while True:
        cv_current = cv_sse(fit.residual, fit.jacobian, len(data))
        candidates = [
            _evaluate_candidate(fit, name, per, data, sigma, cv_current)
            for name, per in _candidate_structures(fit.model.structure, data.temp_c is not None)
        ]
        if not candidates:
            break
        best = max(candidates, key=lambda c: c.cv_gain)
        generic_gain, _, _ = _score(
            fit, _generic_columns(pose_quadratic(data, fit.model), sigma), len(data), cv_current
        )
        for c in sorted(candidates, key=lambda c: -c.cv_gain):
            say(
                f"  candidate {c.name:12s} cv gain {100 * c.cv_gain:6.2f} %"
                f"  BIC {c.delta_bic:+10.1f}"
            )
        if best.cv_gain < min_gain or best.delta_bic >= 0.0:
            break
        if generic_gain > best.cv_gain:
            say(
                f"  a generic pose term explains more ({100 * generic_gain:.1f} %) than "
                f"{best.name}: stopping, the rest is reported as unexplained"
            )
            break
        fit = gauss_newton(EffectModel(best.structure, best.params), data, sigma)
        say(f"took {best.name}: whitened residual RMS {math.sqrt(fit.sse / fit.n):.2f}")
    fit = _backward_elimination(fit, base_effects, data, sigma, min_gain, say)
    fits = _stage_fits(fit, base_effects, data, sigma)
    chosen: list[tuple[str, float, float]] = []
    for (_, fit_before), (name, fit_after) in itertools.pairwise(fits):
        cv_before = cv_sse(fit_before.residual, fit_before.jacobian, len(data))
        cv_after = cv_sse(fit_after.residual, fit_after.jacobian, len(data))
        gain = 1.0 - math.sqrt(cv_after / cv_before)
        chosen.append((name, gain, fit_after.bic - fit_before.bic))

    final = fit
    residual = final.residual.reshape(-1, 6)
    families = _signal_families(data, final.model, residual)
    unexplained = explaining_signals(residual, sigma, families, min_gain=min_gain)

    if check_dataset is not None:
        evaluated_on = "check"
        evaluation = window_means(check_dataset, pose_stream(check_dataset, A_F_S))
        if evaluation.stream.name != stream.name:
            raise EstimationError(
                f"the check session's poses come from the {evaluation.stream.name}, the fit "
                f"session's from the {stream.name}: record both with the same pose stream"
            )
        comps = [f.model.compensate(evaluation) for _, f in fits]
    else:
        evaluated_on = "held_out"
        evaluation = data
        comps = [_held_out(f, data, sigma) for _, f in fits]
    stages = [Stage(label, f, ErrorMetric.of(c)) for (label, f), c in zip(fits, comps, strict=True)]
    effects: list[FoundEffect] = []
    for i, (name, gain, delta_bic) in enumerate(chosen, start=1):
        before, after = stages[i - 1].metric, stages[i].metric
        effects.append(
            FoundEffect(
                name,
                final.model.effect_params(name),
                _std_params(final, name),
                gain,
                delta_bic,
                before.force_rms - after.force_rms,
                before.torque_rms - after.torque_rms,
            )
        )
    return Analysis(
        stages,
        effects,
        unexplained,
        whiteness(baseline.residual.reshape(-1, 6)),
        whiteness(residual),
        sigma,
        data,
        evaluated_on,
        evaluation,
        frames,
        stream.name,
        notes,
        fit_dataset.skipped_by_file(),
        min_gain,
    )
