"""``ftbridge identify DIR --json out.json``: identify the payload and frames of a dataset."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TextIO

import numpy as np

from ftbridge.daemon.files import write_json_atomically
from ftbridge.estimator.dataset import read_dataset
from ftbridge.estimator.gravity import PayloadFit, tilt_angles_deg
from ftbridge.estimator.identification import Identification, identify_dataset


def _payload_lines(label: str, fit: PayloadFit) -> list[str]:
    p, se = fit.payload, fit.std_errors
    mm = 1e3
    return [
        f"{label} ({fit.n_poses} poses, residual {fit.force_rms:.3f} N / "
        f"{fit.torque_rms:.4f} N*m rms):",
        f"  weight  {p.weight_N:10.4f} N    +- {float(se['weight_N']):.4f}",
        "  cog     "
        + "  ".join(f"{v * mm:8.3f}" for v in p.cog_m)
        + "  mm  +- "
        + " ".join(f"{v * mm:.3f}" for v in se["cog_m"]),
        "  F0      " + "  ".join(f"{v:8.3f}" for v in p.F0_N) + "  N",
        "  M0      " + "  ".join(f"{v:8.4f}" for v in p.M0_Nm) + "  N*m",
    ]


def summary(result: Identification) -> str:
    """A few lines for a person: the payload, both methods, the frames, the assumptions."""
    lines = [f"pose source: {result.pose_source}; {len(result.poses)} static poses"]
    lines += _payload_lines("joint least squares", result.joint)
    tilt = tilt_angles_deg(result.joint.payload.gravity_dir)
    lines.append(f"  gravity tilt {tilt[0]:+.4f} {tilt[1]:+.4f} deg (about X, Y of the pose frame)")
    if result.paper is not None:
        lines += _payload_lines("paper's procedure", result.paper)
    else:
        lines.append(f"paper's procedure: not possible: {result.paper_unavailable}")
    gm = result.global_model
    if gm is not None:
        lines.append(
            f"global model on {gm.n_poses} poses: residual {gm.rms_rotation_deg:.4f} deg / "
            f"{gm.rms_position_mm:.3f} mm rms; A_F^S std "
            f"{np.max(gm.A_F_S_rotation_std_deg):.4f} deg / "
            f"{np.max(gm.A_F_S_translation_std_mm):.3f} mm"
        )
    if result.inertia is not None:
        fit = result.inertia
        lines.append(
            f"inertia about the centre of gravity from {fit.samples} moving samples: principal "
            f"{np.round(fit.principal_kgm2, 4).tolist()} kg*m^2 (torque residual "
            f"{fit.torque_rms_before:.4f} -> {fit.torque_rms_after:.4f} N*m rms)"
            + (f"; not used: {fit.implausible}" if fit.implausible else "")
        )
    else:
        lines.append(f"inertia: not identified: {result.inertia_unavailable}")
    lines += [f"assumed: {a}" for a in result.assumptions]
    return "\n".join(lines)


def run_identify(
    directory: Path, json_path: Path | None, *, lenient: bool = False, out: TextIO | None = None
) -> None:
    """Identify the dataset in ``directory``, print a summary, write the JSON report.

    Raises
    ------
    DatasetError, EstimationError
        For malformed files or data the fits cannot use (the CLI prints them).
    """
    out = sys.stdout if out is None else out
    dataset = read_dataset(directory, on_bad_row="skip" if lenient else "raise")
    for row in dataset.skipped:
        print(f"skipped {row}", file=out)
    result = identify_dataset(dataset)
    print(summary(result), file=out)
    if json_path is not None:
        write_json_atomically(json_path, result.report(dataset))
        print(f"report written to {json_path}", file=out)
