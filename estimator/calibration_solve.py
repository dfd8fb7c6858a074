"""The solve of a calibration run: static poses in, frames and payload out.

The same for a live run (the executor's dwell means) and for a recording or dataset
(:func:`~ftbridge.estimator.dwell.static_poses`): the global kinematic model
(:func:`~ftbridge.estimator.global_model.solve_global_model`, ``A_F^S`` and ``A_LT^B``) from
the robot's and the tracker's poses, and the payload by the joint least squares
(:func:`~ftbridge.estimator.gravity.identify_joint`) on the sensor orientations the tracker
saw, ``R_LT_S = R_LT_T R_T_S``, with the paper's procedure beside it when the poses hold
its zero point and flip.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ftbridge.errors import EstimationError
from ftbridge.estimator.global_model import GlobalModelFit, solve_global_model
from ftbridge.estimator.gravity import PayloadFit, identify_joint, identify_paper
from ftbridge.estimator.payload import NOMINAL_GRAVITY_DIRECTION

FloatArray = NDArray[np.float64]
SolveMode = Literal["handeye", "payload", "all"]


@dataclass(frozen=True)
class CalibrationSolution:
    """What a calibration run found.

    Attributes
    ----------
    global_model : GlobalModelFit or None
        ``A_F_S``, ``A_LT_B`` with standard errors and per-pose residuals (hand-eye modes).
    payload : PayloadFit or None
        The joint fit (payload modes).
    paper : PayloadFit or None
        The paper's procedure, when possible.
    paper_unavailable : str or None
        Why not.
    """

    global_model: GlobalModelFit | None
    payload: PayloadFit | None
    paper: PayloadFit | None
    paper_unavailable: str | None


def solve_run(
    mode: SolveMode,
    A_B_F: ArrayLike,
    A_LT_T: ArrayLike,
    wrench: ArrayLike,
    A_T_S: ArrayLike,
    *,
    gravity_dir: ArrayLike = NOMINAL_GRAVITY_DIRECTION,
) -> CalibrationSolution:
    """Solve the frames and/or the payload from static poses.

    Parameters
    ----------
    mode : {"handeye", "payload", "all"}
    A_B_F, A_LT_T : array_like (K, 4, 4)
        Mean flange pose (robot) and T-Mac pose (tracker) of each static pose.
    wrench : array_like (K, 6)
        Mean wrench of each static pose.
    A_T_S : array_like (4, 4)
        The T-Mac calibration.
    gravity_dir : array_like (3,)
        Nominal gravity direction in the tracker frame.

    Raises
    ------
    EstimationError
        Poses the fits cannot use (too few, too little diversity).
    """
    B = np.asarray(A_B_F, dtype=np.float64)
    T = np.asarray(A_LT_T, dtype=np.float64)
    X_TS = np.asarray(A_T_S, dtype=np.float64)
    W = np.asarray(wrench, dtype=np.float64)
    if not B.shape[0] == T.shape[0] == W.shape[0]:
        raise EstimationError(
            f"poses do not pair up: {B.shape[0]} robot, {T.shape[0]} tracker, {W.shape[0]} wrench"
        )
    model = solve_global_model(B, T, X_TS) if mode in ("handeye", "all") else None
    payload = paper = None
    paper_unavailable: str | None = None
    if mode in ("payload", "all"):
        R_LT_S = (T @ X_TS)[:, :3, :3]
        payload = identify_joint(W, R_LT_S, gravity_dir=gravity_dir)
        try:
            paper = identify_paper(W, R_LT_S, gravity_dir=gravity_dir)
        except EstimationError as err:
            paper_unavailable = str(err)
    return CalibrationSolution(model, payload, paper, paper_unavailable)
