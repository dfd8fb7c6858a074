"""Identification of a dataset: the global kinematic model and the payload, in one call.

This is what ``ftbridge identify DIR`` runs (paper sections 1 and 3):

1. static poses: the dwell windows of the session, each averaged
   (:func:`ftbridge.estimator.dwell.static_poses`);
2. when both pose streams exist, the global kinematic model ``A_F^S`` (flange -> sensor)
   and ``A_LT^B`` (tracker -> robot base) from ``A_LT^B A_B^F A_F^S = A_LT^T A_T^S``;
3. the sensor's orientation in the gravity frame at each pose: from the tracker
   (``R_LT_T R_T_S``), or from the robot alone (``R_B_F R_F_S``, in the base frame, whose
   tilt against gravity is then estimated);
4. the payload by the joint least squares, and by the paper's own procedure beside it;
5. the payload's inertia from the moves between the static poses
   (:mod:`ftbridge.estimator.inertia_identification`), when the session has them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.dataset import Dataset
from ftbridge.estimator.dwell import StaticPoseSet, static_poses
from ftbridge.estimator.frames import pose_to_xyz_quat
from ftbridge.estimator.global_model import GlobalModelFit, solve_global_model
from ftbridge.estimator.gravity import PayloadFit, identify_joint, identify_paper, tilt_angles_deg
from ftbridge.estimator.inertia_identification import identify_inertia, inertial_effect
from ftbridge.estimator.inertial import InertiaFit

FloatArray = NDArray[np.float64]


def transform_to_dict(A: FloatArray) -> dict[str, list[float]]:
    """The docs/dataset.md form of a transform: ``{"xyz": [...], "quat_wxyz": [...]}``."""
    xyz, q = pose_to_xyz_quat(A)
    return {"xyz": xyz.tolist(), "quat_wxyz": q.tolist()}


@dataclass(frozen=True)
class Identification:
    """Everything ``identify`` found in one dataset.

    Attributes
    ----------
    poses : StaticPoseSet
        The averaged dwell windows the fits used.
    pose_source : str
        ``"tracker"`` or ``"robot"``: where the sensor orientations came from.
    joint : PayloadFit
        The joint least-squares payload (the result to use).
    paper : PayloadFit or None
        The paper's procedure, or None when the session lacks its flip poses.
    paper_unavailable : str or None
        Why the paper's procedure could not run.
    global_model : GlobalModelFit or None
        The hand-eye / robot-world solution, when both pose streams exist.
    A_F_S : ndarray, shape (4, 4)
        The flange -> sensor transform in use (solved, from meta.toml, or identity).
    assumptions : tuple of str
        Defaults that stood in for missing information, for the report.
    inertia : InertiaFit or None
        The payload's inertia from the moves, or None (``inertia_unavailable`` says why).
    """

    poses: StaticPoseSet
    pose_source: str
    joint: PayloadFit
    paper: PayloadFit | None
    paper_unavailable: str | None
    global_model: GlobalModelFit | None
    A_F_S: FloatArray
    assumptions: tuple[str, ...]
    inertia: InertiaFit | None = None
    inertia_unavailable: str | None = None

    def calibration_effects(self) -> dict[str, object]:
        """The calibration's ``effects``: ``inertial`` when the inertia is plausible."""
        if self.inertia is None or self.inertia.implausible is not None:
            return {}
        return {"inertial": inertial_effect(self.joint.payload, self.inertia)}

    def report(self, dataset: Dataset) -> dict[str, object]:
        """The JSON report: docs/dataset.md's ``payload`` and ``frames``, and the details."""
        frames: dict[str, object] = {
            "flange_to_sensor": transform_to_dict(self.A_F_S),
            "tracker_to_base": None,
        }
        if self.global_model is not None:
            gm = self.global_model
            frames["tracker_to_base"] = transform_to_dict(gm.A_LT_B)
            frames["std_errors"] = {
                "flange_to_sensor_deg": gm.A_F_S_rotation_std_deg.tolist(),
                "flange_to_sensor_mm": gm.A_F_S_translation_std_mm.tolist(),
                "tracker_to_base_deg": gm.A_LT_B_rotation_std_deg.tolist(),
                "tracker_to_base_mm": gm.A_LT_B_translation_std_mm.tolist(),
            }
            frames["residual_rms_deg"] = gm.rms_rotation_deg
            frames["residual_rms_mm"] = gm.rms_position_mm
        payload = self.joint.payload.to_dict()
        payload["gravity_tilt_deg"] = tilt_angles_deg(self.joint.payload.gravity_dir).tolist()
        return {
            "payload": payload,
            "std_errors": {k: np.asarray(v).tolist() for k, v in self.joint.std_errors.items()},
            "frames": frames,
            "paper_procedure": (
                self.paper.to_dict()
                if self.paper is not None
                else {"unavailable": self.paper_unavailable}
            ),
            "joint": self.joint.to_dict(),
            "inertia": (
                self.inertia.to_dict()
                if self.inertia is not None
                else {"unavailable": self.inertia_unavailable}
            ),
            "pose_source": self.pose_source,
            "static_poses": {
                "count": len(self.poses),
                "windows_s": np.stack([self.poses.t_start, self.poses.t_end], axis=1).tolist(),
                "samples": self.poses.n_samples.tolist(),
                "residual_wrench": self.joint.residuals.tolist(),
            },
            "skipped_rows": dataset.skipped_by_file(),
            "assumptions": list(self.assumptions),
        }


def identify_dataset(dataset: Dataset, *, windows: ArrayLike | None = None) -> Identification:
    """Run the global kinematic model and both payload identifications on a dataset.

    Parameters
    ----------
    dataset : Dataset
    windows : array_like, shape (K, 2), optional
        The dwell windows ``[start, end]`` (s) to use; by default they are searched for.

    Returns
    -------
    Identification

    Raises
    ------
    EstimationError
        Too few dwell windows, or poses without the diversity the fits need; the message
        says what to record.
    """
    poses = static_poses(dataset, windows=windows)
    meta = dataset.meta
    assumptions: list[str] = []
    global_model: GlobalModelFit | None = None

    A_T_S = meta.tmac_to_sensor
    if poses.A_LT_T is not None and A_T_S is None:
        A_T_S = np.eye(4)
        assumptions.append(
            "meta.toml gives no tmac_to_sensor: the T-Mac frame is taken as the sensor frame"
        )
    A_F_S = meta.flange_to_sensor

    if poses.A_LT_T is not None and poses.A_B_F is not None:
        assert A_T_S is not None
        global_model = solve_global_model(poses.A_B_F, poses.A_LT_T, A_T_S)
        A_F_S = global_model.A_F_S
    elif A_F_S is None:
        A_F_S = np.eye(4)
        if poses.A_B_F is not None:
            assumptions.append(
                "meta.toml gives no flange_to_sensor: robot.csv is taken to give the sensor frame"
            )

    if poses.A_LT_T is not None:
        assert A_T_S is not None
        pose_source = "tracker"
        R_P_S = (poses.A_LT_T @ A_T_S)[:, :3, :3]
        nominal = meta.gravity_in_tracker
    else:
        assert poses.A_B_F is not None
        pose_source = "robot"
        R_P_S = (poses.A_B_F @ A_F_S)[:, :3, :3]
        # The base frame's Z is nominally up; its tilt against gravity is estimated.
        nominal = np.array([0.0, 0.0, -1.0])

    joint = identify_joint(poses.wrench, R_P_S, gravity_dir=nominal)
    paper: PayloadFit | None = None
    paper_unavailable: str | None = None
    try:
        paper = identify_paper(poses.wrench, R_P_S, gravity_dir=nominal)
    except EstimationError as err:
        paper_unavailable = str(err)
    inertia: InertiaFit | None = None
    inertia_unavailable: str | None = None
    try:
        inertia = identify_inertia(dataset, joint.payload, A_F_S)
    except EstimationError as err:
        inertia_unavailable = str(err)
    return Identification(
        poses,
        pose_source,
        joint,
        paper,
        paper_unavailable,
        global_model,
        A_F_S,
        tuple(assumptions),
        inertia,
        inertia_unavailable,
    )
