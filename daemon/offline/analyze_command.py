"""``ftbridge analyze FIT [--apply CHECK] --report report.json [--compensated out.csv]
[--plots DIR] [--markdown report.md] [--calibration calibration.json]``: the residual
analysis of docs/dataset.md, and a calibration file whose effects the daemon applies online.

FIT and CHECK are dataset folders (docs/dataset.md) or MCAP recordings (a file, or a folder of
them); a recording is exported to a temporary dataset folder first, through the same
code as ``ftbridge export``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Literal, TextIO

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, utc_now
from ftbridge.daemon.files import write_json_atomically
from ftbridge.daemon.offline.analysis_plots import write_plots
from ftbridge.daemon.offline.analysis_report import hold_markdown_report, markdown_report
from ftbridge.daemon.offline.interchange import export_recording
from ftbridge.errors import DatasetError
from ftbridge.estimator.analysis import (
    Analysis,
    analyze_session,
    payload_covariance,
    refit_states,
)
from ftbridge.estimator.dataset import FT_FILE, Dataset, read_dataset
from ftbridge.estimator.frames import pose_from_xyz_quat
from ftbridge.estimator.payload import PayloadParams
from ftbridge.estimator.static_drift import HoldAnalysis

FloatArray = NDArray[np.float64]

_RECORDING_SUFFIX = ".mcap"


def is_recording(path: Path) -> bool:
    """Whether ``path`` is an MCAP recording (a file, or a folder of them without ft.csv)."""
    if path.is_file():
        return path.suffix == _RECORDING_SUFFIX
    return (
        path.is_dir() and not (path / FT_FILE).exists() and any(path.glob(f"*{_RECORDING_SUFFIX}"))
    )


def load_session(path: Path, *, lenient: bool = False, out: TextIO | None = None) -> Dataset:
    """A session as a :class:`Dataset`, from a dataset folder or an MCAP recording.

    Raises
    ------
    DatasetError
        If the path is neither, or its content is malformed (the message says where).
    """
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset folder or recording")
    on_bad_row: Literal["skip", "raise"] = "skip" if lenient else "raise"
    if not is_recording(path):
        return read_dataset(path, on_bad_row=on_bad_row)
    with tempfile.TemporaryDirectory(prefix="ftbridge-analyze-") as tmp:
        summary = export_recording(path, Path(tmp))
        if out is not None:
            print(f"{path}: {summary.describe()}", file=out)
        return read_dataset(tmp, on_bad_row=on_bad_row)


def write_compensated_csv(path: Path, t: FloatArray, wrench: FloatArray) -> None:
    """``t,fx,fy,fz,tx,ty,tz``: one row per F/T row, full precision."""
    path.parent.mkdir(parents=True, exist_ok=True)
    table = np.column_stack([t, wrench])
    np.savetxt(path, table, delimiter=",", header="t,fx,fy,fz,tx,ty,tz", comments="", fmt="%.17g")


def calibration_of(analysis: Analysis, fit: Dataset, fit_path: Path) -> Calibration:
    """A calibration document of the final model: the daemon applies its effects online.

    ``flange_to_sensor`` and ``tracker_to_base`` come from the fit session's dwell windows
    (or meta.toml), ``tmac_to_sensor`` from meta.toml; ``payload_covariance`` is the final
    joint fit's (:func:`~ftbridge.estimator.analysis.payload_covariance`), so the daemon
    publishes the calibration's one-sigma bound as it does for ``calibrate``'s.
    """
    p = analysis.report()["payload"]
    assert isinstance(p, dict)
    frames = analysis.frames
    A_LT_B = frames.get("tracker_to_base_matrix")
    flange = frames.get("flange_to_sensor")
    return Calibration(
        payload=PayloadParams.from_dict(p),
        A_F_S=_transform(flange),
        A_LT_B=np.asarray(A_LT_B, dtype=np.float64) if A_LT_B is not None else None,
        A_T_S=fit.meta.tmac_to_sensor,
        effects=analysis.calibration_effects(),
        created_utc=utc_now(),
        source=f"analyze {fit_path}",
        payload_covariance=payload_covariance(analysis.final.fit),
    )


def hold_calibration_of(analysis: HoldAnalysis, existing: Path, fit_path: Path) -> Calibration:
    """The calibration ``existing`` (a multi-pose session's: one pose gives no payload)
    with the hold's ``bias_drift`` put in, or taken out when the hold found none.

    Raises
    ------
    DatasetError
        If ``existing`` is missing or not a calibration file.
    """
    if not existing.is_file():
        raise DatasetError(
            f"{existing}: a static hold gives no payload (one pose), so it cannot make a "
            "calibration on its own: write one from a multi-pose session first (ftbridge "
            "analyze or calibrate --calibration), then analyse the hold with the same "
            "--calibration to add its bias_drift"
        )
    try:
        base = Calibration.from_json(json.loads(existing.read_text(encoding="utf-8")))
    except (ValueError, OSError) as err:
        raise DatasetError(f"{existing}: not a calibration file ({err})") from err
    effects = {k: v for k, v in base.effects.items() if k != "bias_drift"}
    effects.update(analysis.calibration_effects())
    return replace(
        base,
        effects=effects,
        created_utc=utc_now(),
        source=f"{base.source}; bias_drift from analyze {fit_path} (static hold)",
        version=0,
        stored_id="",
    )


def hold_summary(analysis: HoldAnalysis) -> str:
    """A few lines for the terminal about a static hold."""
    b, a = analysis.before, analysis.after
    lines = [
        f"static hold of {analysis.duration_s / 3600.0:.2f} h: the payload cannot be "
        "separated from the zero offsets at one pose; the drift is fitted",
        f"about the start value: force {b.force_rms:.4f} N rms, torque {b.torque_rms:.5f} N*m",
        f"drift removed:         force {a.force_rms:.4f} N rms, torque {a.torque_rms:.5f} N*m",
    ]
    if analysis.separable is False:
        lines.append("time and temperature cannot be separated (nearly collinear)")
    effects = analysis.calibration_effects()
    if effects:
        lines.append(f"bias_drift per {effects['bias_drift']['per']} for the calibration")
    elif not analysis.significant:
        lines.append("no drift beyond three standard errors")
    for i in analysis.implausible:
        lines.append(f"implausible {i['term']} drift: {i['why']}; likelier: {i['likelier']}")
    for u in analysis.unexplained:
        lines.append(f"unexplained: {u.correlates_with} ({100 * u.strength:.0f} %)")
    return "\n".join(lines)


def _run_hold(
    analysis: HoldAnalysis,
    fit: Dataset,
    fit_path: Path,
    report_path: Path,
    *,
    compensated_path: Path | None,
    plots_dir: Path | None,
    markdown_path: Path | None,
    calibration_path: Path | None,
    out: TextIO,
) -> None:
    """The report, markdown, CSV and calibration of a static hold."""
    print(hold_summary(analysis), file=out)
    write_json_atomically(report_path, analysis.report())
    print(f"report written to {report_path}", file=out)
    md_path = markdown_path if markdown_path is not None else report_path.with_suffix(".md")
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(hold_markdown_report(analysis, fit_name=fit_path.name), encoding="utf-8")
    print(f"markdown report written to {md_path}", file=out)
    if compensated_path is not None:
        write_compensated_csv(compensated_path, fit.ft.t, analysis.compensated())
        print(
            f"wrench less its start value and drift ({len(fit.ft)} rows) written to "
            f"{compensated_path}",
            file=out,
        )
    if calibration_path is not None:
        calibration = hold_calibration_of(analysis, calibration_path, fit_path)
        write_json_atomically(calibration_path, calibration.to_json())
        print(f"bias_drift of the hold written into {calibration_path}", file=out)
    if plots_dir is not None:
        print("no plots for a static hold: the report holds the drift", file=out)


def _transform(value: object) -> FloatArray | None:
    if not isinstance(value, dict):
        return None
    return pose_from_xyz_quat(value["xyz"], value["quat_wxyz"])


def summary(analysis: Analysis) -> str:
    """A few lines for the terminal."""
    b, f = analysis.baseline.metric, analysis.final.metric
    lines = [
        f"baseline: force {b.force_rms:.4f} N rms / {b.force_max:.4f} max, torque "
        f"{b.torque_rms:.5f} N*m rms / {b.torque_max:.5f} max ({analysis.evaluated_on})",
        f"final:    force {f.force_rms:.4f} N rms / {f.force_max:.4f} max, torque "
        f"{f.torque_rms:.5f} N*m rms / {f.torque_max:.5f} max",
    ]
    for e in analysis.effects:
        lines.append(f"effect {e.name}: {e.evidence}")
    for i in analysis.implausible:
        lines.append(f"implausible {i.name}: {i.verdict.why}; likelier: {i.verdict.likelier}")
    for u in analysis.unexplained:
        lines.append(f"unexplained: correlates with {u.correlates_with} ({100 * u.strength:.0f} %)")
    if not analysis.effects and not analysis.unexplained:
        lines.append("no effect found: the paper's model explains the data")
    return "\n".join(lines)


def run_analyze(
    fit_path: Path,
    report_path: Path,
    *,
    apply_path: Path | None = None,
    compensated_path: Path | None = None,
    plots_dir: Path | None = None,
    markdown_path: Path | None = None,
    calibration_path: Path | None = None,
    lenient: bool = False,
    out: TextIO | None = None,
) -> Analysis | HoldAnalysis:
    """Analyse FIT (and apply to CHECK), write the report(s), the CSV and the plots; a
    static hold gets its drift analysed instead (:mod:`ftbridge.estimator.static_drift`).

    Raises
    ------
    DatasetError, EstimationError
        For sessions the analysis cannot use (the CLI prints them).
    PlotError
        If plots are asked for and cannot be drawn.
    """
    out = sys.stdout if out is None else out
    fit = load_session(fit_path, lenient=lenient, out=out)
    check = load_session(apply_path, lenient=lenient, out=out) if apply_path is not None else None
    for name, dataset in (("fit", fit), ("check", check)):
        if dataset is not None:
            for row in dataset.skipped:
                print(f"{name}: skipped {row}", file=out)
    result = analyze_session(fit, check, progress=lambda line: print(line, file=out, flush=True))
    if isinstance(result, HoldAnalysis):
        _run_hold(
            result,
            fit,
            fit_path,
            report_path,
            compensated_path=compensated_path,
            plots_dir=plots_dir,
            markdown_path=markdown_path,
            calibration_path=calibration_path,
            out=out,
        )
        return result
    analysis = result
    print(summary(analysis), file=out)
    write_json_atomically(report_path, analysis.report())
    print(f"report written to {report_path}", file=out)
    md_path = markdown_path if markdown_path is not None else report_path.with_suffix(".md")
    md_path.parent.mkdir(parents=True, exist_ok=True)
    md_path.write_text(
        markdown_report(
            analysis,
            fit_name=fit_path.name,
            check_name=apply_path.name if apply_path is not None else None,
        ),
        encoding="utf-8",
    )
    print(f"markdown report written to {md_path}", file=out)
    if compensated_path is not None:
        session = check if check is not None else fit
        model = analysis.final_model
        if check is not None:
            model = refit_states(model, analysis.evaluation_data, analysis.sigma)
        rows = model.compensate_rows(session, analysis.evaluation_data)
        posed = analysis.evaluation_data.stream.covered(session.ft.t)
        if not analysis.evaluation_data.static and not np.all(posed):
            print(
                f"{np.count_nonzero(~posed)} F/T rows lie outside the pose stream or in a gap: "
                "compensated with the nearest pose",
                file=out,
            )
        write_compensated_csv(compensated_path, session.ft.t, rows)
        print(
            f"compensated wrench ({len(session.ft)} rows) written to {compensated_path}", file=out
        )
    if calibration_path is not None:
        write_json_atomically(calibration_path, calibration_of(analysis, fit, fit_path).to_json())
        print(f"calibration (payload, frames, effects) written to {calibration_path}", file=out)
    if plots_dir is not None:
        for path in write_plots(analysis, plots_dir):
            print(f"plot written to {path}", file=out)
    return analysis
