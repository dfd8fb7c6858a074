"""``srv/identify``: the payload identification on the daemon's own recent input.

A request (JSON, every key optional)::

    {"last_s": 90,                       # only the last 90 s of the kept history
     "windows_utc": [[t0, t1], ...],     # these dwell windows (UTC s) instead of a search
     "apply": true,                      # store the result as the next calibration version
     "tool": "gripper",                  # store the payload under this name (tool library)
     "tmac_to_sensor": "identity"}       # take the T-Mac frame as the sensor frame (below)

A calibration without ``tmac_to_sensor`` makes the identification on tracker data take the
T-Mac frame as the sensor frame; the result is then stored (``apply``, ``tool``) only when
the request chooses that explicitly with ``"tmac_to_sensor": "identity"`` -- otherwise the
centre of gravity would be stored in the wrong frame unflagged
(``ftbridge calibrate tmac-sensor`` measures the transform).

runs what ``ftbridge identify DIR`` runs (:func:`~ftbridge.estimator.identification.
identify_dataset`) on the raw wrench and pose streams the pipeline kept, with the
calibration in use supplying the transforms a session cannot solve for itself (``A_T_S``,
and ``A_F_S`` without a tracker). The reply is the identification report -- the windows it
used, in UTC seconds, can be sent back as ``windows_utc`` to repeat it exactly -- and, with
``apply``, the stored calibration. Nothing is stored unless ``apply`` is true.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, utc_now
from ftbridge.daemon.runtime.history import HistorySnapshot, history_dataset
from ftbridge.errors import FtBridgeError
from ftbridge.estimator.dataset import Meta
from ftbridge.estimator.identification import Identification, identify_dataset
from ftbridge.estimator.uncertainty import fit_covariance

FloatArray = NDArray[np.float64]

_KEYS = ("last_s", "windows_utc", "apply", "tool", "tmac_to_sensor")


class IdentifyRequestError(FtBridgeError, ValueError):
    """An ``identify`` request that cannot be carried out; the message says why."""


@dataclass(frozen=True)
class IdentifyRequest:
    """A parsed ``identify`` request (see the module's docstring)."""

    last_s: float | None = None
    windows_utc: FloatArray | None = None
    apply: bool = False
    #: The tool library name to store the identified payload under ("" : none).
    tool: str = ""
    #: Whether an absent ``A_T_S`` may be taken as the identity for what is stored.
    tmac_identity: bool = False

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> IdentifyRequest:
        """Validate a request document; every fault is named by its key."""
        unknown = sorted(set(doc) - set(_KEYS))
        if unknown:
            raise IdentifyRequestError(
                f"unknown request keys {unknown}; known keys: {', '.join(_KEYS)}"
            )
        last_s = doc.get("last_s")
        if last_s is not None:
            if isinstance(last_s, bool) or not isinstance(last_s, int | float):
                raise IdentifyRequestError(f"last_s: expected a number of seconds, got {last_s!r}")
            if not (math.isfinite(last_s) and last_s > 0):
                raise IdentifyRequestError(f"last_s: must be positive, got {last_s!r}")
        windows = doc.get("windows_utc")
        parsed: FloatArray | None = None
        if windows is not None:
            try:
                parsed = np.asarray(windows, dtype=np.float64)
            except (TypeError, ValueError):
                parsed = None
            if parsed is None or parsed.ndim != 2 or parsed.shape[1] != 2 or len(parsed) == 0:
                raise IdentifyRequestError(
                    f"windows_utc: expected a list of [start, end] pairs (UTC s), got {windows!r}"
                )
        apply = doc.get("apply", False)
        if not isinstance(apply, bool):
            raise IdentifyRequestError(f"apply: expected true or false, got {apply!r}")
        tool = doc.get("tool", "")
        if tool != "" and (not isinstance(tool, str) or not tool.isprintable() or "/" in tool):
            raise IdentifyRequestError(f"tool: expected a tool name, got {tool!r}")
        tmac = doc.get("tmac_to_sensor")
        if tmac not in (None, "identity"):
            raise IdentifyRequestError(f"tmac_to_sensor: only 'identity' is read, got {tmac!r}")
        return cls(
            None if last_s is None else float(last_s), parsed, apply, tool, tmac == "identity"
        )


def known_frames(calibration: Calibration | None) -> Meta:
    """The transforms the calibration in use knows, as a dataset's ``meta.toml`` would."""
    if calibration is None:
        return Meta()
    return Meta(tmac_to_sensor=calibration.A_T_S, flange_to_sensor=calibration.A_F_S)


def identified_calibration(
    result: Identification, meta: Meta, current: Calibration | None
) -> Calibration:
    """The calibration that ``result`` makes, keeping what it did not solve from ``current``.

    The transforms are the ones the identification used -- solved, taken from the current
    calibration, or the identity it assumed (listed in the report) -- so the payload and
    the frames stay consistent with each other; a transform the session's streams did not
    involve is kept as it was.
    """
    A_LT_B = current.A_LT_B if current is not None else None
    A_F_S = current.A_F_S if current is not None else None
    A_T_S = meta.tmac_to_sensor
    if result.pose_source == "tracker" and A_T_S is None:
        A_T_S = np.eye(4)  # identify_dataset took the T-Mac frame as the sensor frame
    if result.global_model is not None:
        A_F_S, A_LT_B = result.global_model.A_F_S, result.global_model.A_LT_B
    elif result.pose_source == "robot":
        A_F_S = result.A_F_S  # known, or the identity it assumed
    base = current if current is not None else Calibration(result.joint.payload)
    return replace(
        base,
        payload=result.joint.payload,
        effects={**base.effects, **result.calibration_effects()},
        payload_covariance=fit_covariance(result.joint),
        payload_invalid="",  # identified now, under the frames stored with it
        A_F_S=A_F_S,
        A_LT_B=A_LT_B,
        A_T_S=A_T_S,
        created_utc=utc_now(),
        source="srv/identify",
    )


def run_identify_request(
    request: IdentifyRequest,
    snapshot: HistorySnapshot,
    utc_offset_ns: int,
    current: Calibration | None,
) -> tuple[dict[str, Any], Calibration]:
    """Identify from a history snapshot.

    Returns
    -------
    report : dict
        The identification report with a ``history`` entry (span, sample counts, samples
        left out).
    calibration : Calibration
        What the result makes (not yet stored).

    Raises
    ------
    EstimationError
        Too little data, too few dwell windows, poses without diversity.
    """
    meta = known_frames(current)
    made = history_dataset(snapshot, utc_offset_ns=utc_offset_ns, meta=meta, last_s=request.last_s)
    dataset = made.dataset
    try:
        result = identify_dataset(dataset, windows=request.windows_utc)
    except ValueError as err:  # a window with start >= end, or not finite
        raise IdentifyRequestError(f"windows_utc: {err}") from err
    report = result.report(dataset)
    t0, t1 = dataset.ft.t[0], dataset.ft.t[-1]
    report["history"] = {
        "span_utc_s": [float(t0), float(t1)],
        "ft_samples": len(dataset.ft),
        "tracker_samples": len(dataset.tracker) if dataset.tracker is not None else 0,
        "robot_samples": len(dataset.robot) if dataset.robot is not None else 0,
        "out_of_order": made.out_of_order,
    }
    return report, identified_calibration(result, meta, current)
