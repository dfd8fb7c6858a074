"""The calibration file: frames, payload and effect parameters, one versioned JSON document.

It lives in the state directory as ``calibration.json``, is replaced atomically (write to a
temporary file in the same directory, fsync, rename), and is validated whole on load: a
corrupt or inconsistent file is refused with a :class:`CalibrationError` that says what is
wrong, and whatever calibration was in use stays in use.

Layout::

    {"format": 1, "version": 3, "id": "<sha256 prefix of the content>",
     "created_utc": "2026-12-13T09:30:00Z", "source": "identify /data/session7",
     "payload": {"weight_N": ..., "cog_m": [...], "F0_N": [...], "M0_Nm": [...],
                 "gravity_dir": [...]},
     "frames": {"flange_to_sensor": {"xyz": [...], "quat_wxyz": [...]},
                "tracker_to_base": {...} | null, "tmac_to_sensor": {...} | null},
     "tool": "gripper",
     "effects": {"time_offset": {"offset_s": 0.01}, "bias_drift": {"rate": [6 values],
                 "per": "s"}, ...},
     "payload_covariance": {"parameters": ["g_N", "F0_N", "cog_m", "M0_Nm"],
                            "matrix": [[12 values] x 12]}}

``payload_covariance`` (optional) is the identification's covariance of the gravity vector
in the pose frame, the offsets and the centre of gravity, three components each in that
order (:mod:`ftbridge.estimator.uncertainty`); the daemon turns it into a one-sigma bound of
the compensated wrench. Without it the outputs carry no bound.

``effects`` holds what ``ftbridge analyze --calibration`` found (docs/dataset.md names and
parameters, see :mod:`ftbridge.estimator.effect_compensator`); a file without it, or with
an empty one, is the paper's model alone.

``tool`` (absent when empty) names the entry of the tool library
(:mod:`ftbridge.daemon.tools`) whose payload ``payload`` holds; a file without it has an
unnamed payload.

``payload_invalid`` (absent when empty) says why the payload is not to be used: it was
identified under another ``tmac_to_sensor`` than the file's (:func:`with_tmac_to_sensor`).
The daemon then compensates nothing, as without a calibration, until an identification
stores a new payload.

``version`` counts replacements; a writer that read version ``v`` may only replace it with
``v + 1`` (:meth:`CalibrationStore.replace` checks), so two clients cannot silently
overwrite each other.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ftbridge.errors import FtBridgeError
from ftbridge.estimator.effect_compensator import EffectParams
from ftbridge.estimator.frames import (
    check_transform,
    pose_from_xyz_quat,
    pose_to_xyz_quat,
    transform_error,
)
from ftbridge.estimator.payload import PayloadParams
from ftbridge.estimator.uncertainty import (
    PARAMETERS,
    check_covariance,
    worst_force_sigma,
    worst_torque_sigma,
)

FloatArray = NDArray[np.float64]

FORMAT = 1
FILE_NAME = "calibration.json"


class CalibrationError(FtBridgeError, ValueError):
    """A calibration document is malformed, or a replacement was refused."""


def _transform_to_json(A: FloatArray | None) -> dict[str, list[float]] | None:
    if A is None:
        return None
    xyz, q = pose_to_xyz_quat(A)
    return {"xyz": xyz.tolist(), "quat_wxyz": q.tolist()}


def _transform_from_json(value: Any, key: str) -> FloatArray | None:
    if value is None:
        return None
    try:
        return check_transform(pose_from_xyz_quat(value["xyz"], value["quat_wxyz"]), key)
    except (KeyError, TypeError, ValueError) as err:
        raise CalibrationError(
            f"frames.{key}: expected {{xyz: [3], quat_wxyz: [4]}}: {err}"
        ) from err


@dataclass(frozen=True)
class Calibration:
    """One calibration: what the compensator and the pose sync need.

    Attributes
    ----------
    payload : PayloadParams
    A_F_S, A_LT_B, A_T_S : ndarray (4, 4) or None
        Flange -> sensor, tracker -> robot base, T-Mac -> sensor.
    effects : dict
        Parameters of modelled effects by name (the ``analyze`` effect library).
    version : int
        Number of replacements so far (0 for a calibration not yet stored).
    created_utc, source : str
        When and from what it was made.
    tool : str
        The tool library's name of the payload (empty: an unnamed payload).
    payload_invalid : str
        Why ``payload`` must not be used (empty: it may), e.g. it was identified under
        another ``A_T_S``.
    """

    payload: PayloadParams
    A_F_S: FloatArray | None = None
    A_LT_B: FloatArray | None = None
    A_T_S: FloatArray | None = None
    effects: dict[str, Any] = field(default_factory=dict)
    version: int = 0
    created_utc: str = ""
    source: str = ""
    tool: str = ""
    #: The id the file stated (verified on load); empty for a calibration made in memory.
    stored_id: str = ""
    #: Covariance (12, 12) of the payload's ``(g, F0, x, M0)``, when the identification gave one.
    payload_covariance: FloatArray | None = None
    payload_invalid: str = ""

    def __post_init__(self) -> None:
        if self.payload_covariance is not None:  # symmetric as stored, so a round trip is exact
            cov = check_covariance(self.payload_covariance, "payload_covariance")
            object.__setattr__(self, "payload_covariance", cov)

    def content(self) -> dict[str, Any]:
        """The document without ``version`` and ``id`` (what the id is computed from)."""
        # ``tool`` only when set, so the ids of files without one stay what they were
        named = {"tool": self.tool} if self.tool else {}
        if self.payload_invalid:
            named["payload_invalid"] = self.payload_invalid
        return {
            **named,
            "format": FORMAT,
            "created_utc": self.created_utc,
            "source": self.source,
            "payload": self.payload.to_dict(),
            "frames": {
                "flange_to_sensor": _transform_to_json(self.A_F_S),
                "tracker_to_base": _transform_to_json(self.A_LT_B),
                "tmac_to_sensor": _transform_to_json(self.A_T_S),
            },
            "effects": self.effects,
            **_covariance_to_json(self.payload_covariance),
        }

    @property
    def id(self) -> str:
        """First 12 hex digits of the SHA-256 of the canonical JSON content.

        For a calibration read from a file this is the id the file states (checked against
        the file's own content when read: numbers do not survive a float round trip
        bit for bit, so the content is hashed as written, not as re-serialised).
        """
        return self.stored_id or content_id(self.content())

    def to_json(self) -> dict[str, Any]:
        """The whole document, with ``version`` and ``id``."""
        return {"version": self.version, "id": self.id, **self.content()}

    @classmethod
    def from_json(cls, doc: Any) -> Calibration:
        """Validate and build a calibration from a parsed document.

        Raises
        ------
        CalibrationError
            Naming the first key that is missing or wrong.
        """
        if not isinstance(doc, dict):
            raise CalibrationError("a calibration document must be a JSON object")
        if doc.get("format") != FORMAT:
            raise CalibrationError(f"format: expected {FORMAT}, got {doc.get('format')!r}")
        try:
            payload = PayloadParams.from_dict(doc["payload"])
        except (KeyError, TypeError, ValueError) as err:
            raise CalibrationError(f"payload: {err}") from err
        frames = doc.get("frames") or {}
        if not isinstance(frames, dict):
            raise CalibrationError("frames: expected an object")
        effects = doc.get("effects") or {}
        if not isinstance(effects, dict):
            raise CalibrationError("effects: expected an object")
        try:
            EffectParams.from_effects(effects)
        except ValueError as err:
            raise CalibrationError(f"effects.{err}") from err
        version = doc.get("version", 0)
        if not isinstance(version, int) or version < 0:
            raise CalibrationError(f"version: expected a non-negative integer, got {version!r}")
        calibration = cls(
            payload=payload,
            A_F_S=_transform_from_json(frames.get("flange_to_sensor"), "flange_to_sensor"),
            A_LT_B=_transform_from_json(frames.get("tracker_to_base"), "tracker_to_base"),
            A_T_S=_transform_from_json(frames.get("tmac_to_sensor"), "tmac_to_sensor"),
            effects=effects,
            version=version,
            created_utc=str(doc.get("created_utc", "")),
            source=str(doc.get("source", "")),
            tool=_tool_name(doc.get("tool", "")),
            payload_covariance=_covariance_from_json(doc.get("payload_covariance")),
            payload_invalid=_text(doc.get("payload_invalid", ""), "payload_invalid"),
        )
        stated = doc.get("id")
        if stated is None:
            return calibration
        actual = content_id({k: v for k, v in doc.items() if k not in ("id", "version")})
        if stated != actual:
            raise CalibrationError(
                f"id: the file says {stated!r} but its content hashes to {actual!r}; "
                "it was edited by hand or damaged"
            )
        return replace(calibration, stored_id=stated)


def _text(value: Any, key: str) -> str:
    if not isinstance(value, str):
        raise CalibrationError(f"{key}: expected a string, got {value!r}")
    return value


#: The paper's accuracy, +-0.5 N and +-0.8 N*m, taken as three sigma: a payload whose
#: covariance allows more of the compensated force (N) or torque (N*m) at some orientation
#: is not used. A fit this uncertain did not come from good static poses (a window over a
#: move, a held pose, poses too alike); the identified fits of tests/test_uncertainty.py
#: give under 0.02 N at one sigma.
PAYLOAD_LIMIT_N, PAYLOAD_LIMIT_NM, PAYLOAD_LIMIT_SIGMAS = 0.5, 0.8, 3.0


def payload_unusable(calibration: Calibration) -> str:
    """Why the payload of ``calibration`` must not be compensated with, or ``""``.

    Its ``payload_invalid`` mark, or its precision: the covariance says the compensated
    force or torque may be off by more than :data:`PAYLOAD_LIMIT_N` or
    :data:`PAYLOAD_LIMIT_NM` at :data:`PAYLOAD_LIMIT_SIGMAS` sigma at some orientation
    (:func:`~ftbridge.estimator.uncertainty.worst_force_sigma`, ``worst_torque_sigma``).
    The precision is judged whenever the calibration is put into use, never stored in it
    (a later covariance of the same payload is judged afresh). A payload without a
    covariance (typed in, or from an older file) is taken as it is.
    """
    cov = calibration.payload_covariance
    if calibration.payload_invalid or cov is None:
        return calibration.payload_invalid
    k = PAYLOAD_LIMIT_SIGMAS
    error_N = k * worst_force_sigma(cov)
    error_Nm = k * worst_torque_sigma(calibration.payload, cov)
    if error_N <= PAYLOAD_LIMIT_N and error_Nm <= PAYLOAD_LIMIT_NM:
        return ""
    return (
        f"the payload's own covariance allows a compensated error of {error_N:.3g} N and "
        f"{error_Nm:.3g} N*m ({k:g} sigma; limits {PAYLOAD_LIMIT_N:g} N, "
        f"{PAYLOAD_LIMIT_NM:g} N*m): its poses were not static or did not spread "
        "gravity's direction; identify it again. Nothing is compensated until then"
    )


def with_tmac_to_sensor(calibration: Calibration, A_T_S: FloatArray, source: str) -> Calibration:
    """``calibration`` with a new T-Mac -> sensor transform.

    The payload's gravity direction was fitted to sensor orientations ``R_LT_T R_T_S``: under
    another ``R_T_S`` it is off by the change (about ``W`` times the angle: 0.15 N for
    0.05 deg of a 176 N payload), so unless the transform is the one it was identified
    under, the payload is marked invalid (``payload_invalid``) until it is identified again.
    """
    old = calibration.A_T_S
    invalid = calibration.payload_invalid
    if not invalid and (old is None or not np.array_equal(old, A_T_S)):
        change = ""
        if old is not None:
            angle, distance = transform_error(old, A_T_S)
            change = (
                f" (it changed by {np.degrees(float(angle)):.4f} deg / "
                f"{float(distance) * 1e3:.3f} mm)"
            )
        invalid = (
            f"the payload was identified under another tmac_to_sensor{change}: identify it "
            "again (srv/identify, ftbridge calibrate payload); nothing is compensated until then"
        )
    return replace(
        calibration, A_T_S=A_T_S, payload_invalid=invalid, created_utc=utc_now(), source=source
    )


def _tool_name(value: Any) -> str:
    if not isinstance(value, str):
        raise CalibrationError(f"tool: expected a name (a string), got {value!r}")
    return value


def _covariance_to_json(cov: FloatArray | None) -> dict[str, Any]:
    """The ``payload_covariance`` entry; none without a covariance (the id stays that of a
    document written before the key existed)."""
    if cov is None:
        return {}
    return {"payload_covariance": {"parameters": list(PARAMETERS), "matrix": cov.tolist()}}


def _covariance_from_json(value: Any) -> FloatArray | None:
    if value is None:
        return None
    try:
        if list(value["parameters"]) != list(PARAMETERS):
            raise ValueError(f"parameters must be {list(PARAMETERS)}")
        return check_covariance(value["matrix"], "matrix")
    except (KeyError, TypeError, ValueError) as err:
        raise CalibrationError(
            f"payload_covariance: expected {{parameters: {list(PARAMETERS)}, matrix: 12 x 12}}: "
            f"{err}"
        ) from err


#: The keys of a calibration document (:meth:`Calibration.to_json`) and of its ``frames``.
DOCUMENT_KEYS = (
    "version",
    "id",
    "tool",
    "payload_invalid",
    "format",
    "created_utc",
    "source",
    "payload",
    "frames",
    "effects",
    "payload_covariance",
)
FRAME_KEYS = ("flange_to_sensor", "tracker_to_base", "tmac_to_sensor")


def content_id(content: dict[str, Any]) -> str:
    """The id of a calibration document's content (everything but ``version`` and ``id``)."""
    text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def utc_now() -> str:
    """The current UTC time in ISO 8601 with a ``Z`` suffix, seconds precision."""
    return dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat().replace("+00:00", "Z")


class CalibrationStore:
    """The calibration file in a state directory: load, and replace atomically.

    Parameters
    ----------
    directory : Path
        The state directory (``StateDirectory=`` of the systemd unit).
    """

    def __init__(self, directory: Path) -> None:
        self._path = directory / FILE_NAME

    @property
    def path(self) -> Path:
        """Where the calibration file is."""
        return self._path

    def load(self) -> Calibration | None:
        """The stored calibration, or None when there is none yet.

        Raises
        ------
        CalibrationError
            The file exists but cannot be read or is not a valid calibration.
        """
        try:
            text = self._path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return None
        except OSError as err:
            raise CalibrationError(f"{self._path}: cannot read: {err.strerror}") from err
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise CalibrationError(f"{self._path}: not valid JSON: {err}") from err
        try:
            return Calibration.from_json(doc)
        except CalibrationError as err:
            raise CalibrationError(f"{self._path}: {err}") from None

    def replace(self, calibration: Calibration, *, expected_version: int | None) -> Calibration:
        """Store ``calibration`` as the next version, atomically.

        Parameters
        ----------
        calibration : Calibration
            Its own ``version`` is ignored; the stored one gets the next number.
        expected_version : int or None
            The version the caller based its change on; None skips the check.

        Returns
        -------
        Calibration
            As stored, with its new version.

        Raises
        ------
        CalibrationError
            When the stored version is not ``expected_version``, or the write fails.
        """
        current = self.load()
        current_version = current.version if current is not None else 0
        if expected_version is not None and expected_version != current_version:
            raise CalibrationError(
                f"calibration changed meanwhile: stored version is {current_version}, "
                f"the update was based on {expected_version}; read it again and retry"
            )
        stored = replace(
            calibration,
            version=current_version + 1,
            created_utc=calibration.created_utc or utc_now(),
            stored_id="",
        )
        self._write_atomically(json.dumps(stored.to_json(), indent=2) + "\n")
        return stored

    def _write_atomically(self, text: str) -> None:
        directory = self._path.parent
        try:
            directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=f".{FILE_NAME}.", dir=directory)
        except OSError as err:
            raise CalibrationError(f"{directory}: cannot write: {err.strerror}") from err
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as out:
                out.write(text)
                out.flush()
                os.fsync(out.fileno())
            os.replace(tmp, self._path)
            dir_fd = os.open(directory, os.O_RDONLY)
            try:
                os.fsync(dir_fd)
            finally:
                os.close(dir_fd)
        except OSError as err:
            Path(tmp).unlink(missing_ok=True)
            raise CalibrationError(f"{self._path}: cannot write: {err.strerror}") from err
