"""The tool library: named payloads of a tool changer, ``tools.json`` in the state directory.

A tool changer swaps end-effectors; each has its own weight, centre of gravity, sensor zero
offsets with it mounted (``F0``, ``M0``: the mounting preload differs per tool) and,
optionally, inertia. They are kept here by name, beside ``calibration.json``; the
calibration in use holds a copy of the active tool's payload and its name (``tool``), so a
switch is one new calibration version (:func:`with_tool`) and the calibration id changes
with it. Layout::

    {"format": 1, "version": 3,
     "tools": {"gripper": {"payload": {"weight_N": ..., "cog_m": [...], "F0_N": [...],
                                       "M0_Nm": [...], "gravity_dir": [...]},
                           "inertia_kgm2": [Ixx, Iyy, Izz, Ixy, Ixz, Iyz] | null,
                           "created_utc": "...", "source": "identify ..."}}}

Written atomically and versioned as the calibration is (a replacement based on version
``v`` is refused unless ``v`` is stored), and validated whole on load.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from ftbridge.daemon.calibration import Calibration, CalibrationError, utc_now
from ftbridge.daemon.files import write_json_atomically
from ftbridge.estimator.effect_compensator import EffectParams
from ftbridge.estimator.inertia_identification import G0  # a tool's mass is weight / G0
from ftbridge.estimator.inertial import inertia_matrix
from ftbridge.estimator.payload import PayloadParams

FORMAT = 1
FILE_NAME = "tools.json"


class UnknownToolError(CalibrationError):
    """A tool name the library does not hold."""


def check_tool_name(name: object) -> str:
    """``name`` if it is a usable tool name (non-empty, printable, no ``/``), else raise.

    Raises
    ------
    CalibrationError
    """
    if not isinstance(name, str) or not name or not name.isprintable() or "/" in name:
        raise CalibrationError(f"a tool name must be a non-empty printable string, got {name!r}")
    return name


def _inertia(value: Any, name: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        ok = isinstance(value, list | tuple) and len(value) == 6
        numbers = tuple(float(v) for v in value) if ok else ()
    except (TypeError, ValueError):
        ok = False
    if not ok or not all(math.isfinite(v) for v in numbers) or min(numbers[:3]) < 0:
        raise CalibrationError(
            f"tools.{name}.inertia_kgm2: expected [Ixx, Iyy, Izz, Ixy, Ixz, Iyz] "
            f"(kg m^2, diagonal >= 0) or null, got {value!r}"
        )
    return numbers


def _transform(value: Any, name: str) -> tuple[float, ...] | None:
    if value is None:
        return None
    try:
        matrix = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        matrix = np.empty(0)
    if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
        raise CalibrationError(
            f"tools.{name}.tmac_to_sensor: expected a 4x4 transform or null, got {value!r}"
        )
    return tuple(float(v) for v in matrix.ravel())


def transform_of(A_T_S: NDArray[np.float64] | None) -> tuple[float, ...] | None:
    """A transform as a library entry records it (row-major 16 numbers)."""
    return None if A_T_S is None else tuple(float(v) for v in np.asarray(A_T_S).ravel())


@dataclass(frozen=True)
class Tool:
    """One named payload.

    Attributes
    ----------
    name : str
    payload : PayloadParams
        Weight, centre of gravity (sensor frame) and the zero offsets with this tool on.
    inertia_kgm2 : tuple of 6 float or None
        ``(Ixx, Iyy, Izz, Ixy, Ixz, Iyz)`` about the centre of gravity, sensor axes, when
        known (kept for inertial compensation; gravity compensation does not use it).
    created_utc, source : str
        When and from what the entry was made.
    tmac_to_sensor : tuple of 16 float or None
        The T-Mac -> sensor transform (row-major 4x4) the payload was identified under, when
        recorded: the payload's gravity direction holds under that one only.
    """

    name: str
    payload: PayloadParams
    inertia_kgm2: tuple[float, ...] | None = None
    created_utc: str = ""
    source: str = ""
    tmac_to_sensor: tuple[float, ...] | None = None

    #: The keys of :meth:`to_json`'s form.
    KEYS: ClassVar[tuple[str, ...]] = (
        "payload",
        "inertia_kgm2",
        "created_utc",
        "source",
        "tmac_to_sensor",
    )

    def to_json(self) -> dict[str, Any]:
        """The entry as stored (without its name, the key)."""
        A_T_S = self.tmac_to_sensor
        return {
            "payload": self.payload.to_dict(),
            "inertia_kgm2": list(self.inertia_kgm2) if self.inertia_kgm2 is not None else None,
            "created_utc": self.created_utc,
            "source": self.source,
            "tmac_to_sensor": np.reshape(A_T_S, (4, 4)).tolist() if A_T_S is not None else None,
        }

    @classmethod
    def from_json(cls, name: str, doc: Any) -> Tool:
        """Validate one entry.

        Raises
        ------
        CalibrationError
            Naming the tool and the key that is wrong.
        """
        check_tool_name(name)
        if not isinstance(doc, dict):
            raise CalibrationError(f"tools.{name}: expected an object")
        try:
            payload = PayloadParams.from_dict(doc["payload"])
        except (KeyError, TypeError, ValueError) as err:
            raise CalibrationError(f"tools.{name}.payload: {err}") from err
        return cls(
            name,
            payload,
            _inertia(doc.get("inertia_kgm2"), name),
            str(doc.get("created_utc", "")),
            str(doc.get("source", "")),
            _transform(doc.get("tmac_to_sensor"), name),
        )


@dataclass(frozen=True)
class ToolSet:
    """The library's content at one version."""

    tools: dict[str, Tool]
    version: int = 0

    def get(self, name: str) -> Tool:
        """The tool ``name``.

        Raises
        ------
        UnknownToolError
            Naming the tools there are.
        """
        tool = self.tools.get(name)
        if tool is None:
            known = ", ".join(sorted(self.tools)) or "none yet"
            raise UnknownToolError(f"unknown tool {name!r}; the library holds: {known}")
        return tool


class ToolLibrary:
    """``tools.json`` in a state directory: load, and store one tool atomically.

    Parameters
    ----------
    directory : Path
        The state directory (the calibration's).
    """

    def __init__(self, directory: Path) -> None:
        self._path = directory / FILE_NAME

    @property
    def path(self) -> Path:
        """Where the library is."""
        return self._path

    def load(self) -> ToolSet:
        """The stored tools (none at version 0 when there is no file yet).

        Raises
        ------
        CalibrationError
            The file exists but cannot be read or is not a valid library.
        """
        try:
            text = self._path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return ToolSet({})
        except OSError as err:
            raise CalibrationError(f"{self._path}: cannot read: {err.strerror}") from err
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as err:
            raise CalibrationError(f"{self._path}: not valid JSON: {err}") from err
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise CalibrationError(f"{self._path}: format: expected {FORMAT}")
        version, tools = doc.get("version"), doc.get("tools")
        if not isinstance(version, int) or version < 0 or not isinstance(tools, dict):
            raise CalibrationError(f"{self._path}: expected a version and a tools object")
        try:
            return ToolSet({n: Tool.from_json(n, t) for n, t in tools.items()}, version)
        except CalibrationError as err:
            raise CalibrationError(f"{self._path}: {err}") from None

    def store(self, tool: Tool, *, expected_version: int | None = None) -> ToolSet:
        """Add ``tool`` or replace the entry of its name, as the next version.

        Raises
        ------
        CalibrationError
            When the stored version is not ``expected_version``, or the write fails.
        """
        current = self.load()
        if expected_version is not None and expected_version != current.version:
            raise CalibrationError(
                f"tool library changed meanwhile: stored version is {current.version}, the "
                f"update was based on {expected_version}; read it again and retry"
            )
        stamped = replace(tool, created_utc=tool.created_utc or utc_now())
        updated = ToolSet({**current.tools, tool.name: stamped}, current.version + 1)
        document = {
            "format": FORMAT,
            "version": updated.version,
            "tools": {n: t.to_json() for n, t in sorted(updated.tools.items())},
        }
        try:
            write_json_atomically(self._path, document)
        except OSError as err:
            raise CalibrationError(f"{self._path}: cannot write: {err.strerror}") from err
        return updated


def with_tool(calibration: Calibration, tool: Tool, source: str) -> Calibration:
    """``calibration`` with ``tool``'s payload and name: what a switch stores.

    Frames and the effects of the cell are kept (the sensor stays on the flange, the T-Mac
    on the sensor). What belonged to the old payload goes: its parameter covariance (no
    bound is published rather than a wrong one) and its ``effects.inertial``, which is
    replaced by the tool's (``mass_kg = weight_N / g``, its inertia) or, for a tool the
    library holds no inertia for, dropped -- no inertial compensation rather than another
    payload's mass and inertia (:func:`inertial_note` says which).
    """
    effects = {k: v for k, v in calibration.effects.items() if k != "inertial"}
    # The tool's payload holds under the transform it was identified under: recorded and
    # the calibration's, it is valid; recorded and another, it is not (its gravity direction
    # is off by the change); not recorded (stored by hand), the calibration's mark stays.
    invalid = calibration.payload_invalid
    if tool.tmac_to_sensor is not None:
        same = tool.tmac_to_sensor == transform_of(calibration.A_T_S)
        invalid = (
            ""
            if same
            else (
                f"tool {tool.name!r} was identified under another tmac_to_sensor: identify it "
                "again (srv/identify with its name); nothing is compensated until then"
            )
        )
    if tool.inertia_kgm2 is not None:
        effects["inertial"] = {
            "mass_kg": tool.payload.weight_N / G0,
            "inertia_kgm2": inertia_matrix(tool.inertia_kgm2).tolist(),
        }
    return replace(
        calibration,
        payload=tool.payload,
        tool=tool.name,
        effects=effects,
        payload_covariance=None,
        payload_invalid=invalid,
        created_utc=utc_now(),
        source=source,
    )


def inertial_note(tool: Tool) -> str:
    """What a switch to ``tool`` does with the inertial compensation, for the operator."""
    if tool.inertia_kgm2 is None:
        return (
            f"inertial compensation off: the library holds no inertia for tool {tool.name!r} "
            "(identify it with moves: srv/identify with the tool's name)"
        )
    return f"inertial compensation with tool {tool.name!r}'s mass and inertia"


def tool_of(calibration: Calibration, name: str, source: str) -> Tool:
    """The library entry ``name`` made from a calibration's payload (an identification), with
    the inertia of its ``effects.inertial`` when it has one (a 3x3 tensor there,
    ``(Ixx, Iyy, Izz, Ixy, Ixz, Iyz)`` here), and the ``tmac_to_sensor`` it holds under."""
    effects = EffectParams.from_effects(calibration.effects)
    inertia = None
    if effects.mass_kg != 0.0:
        J = effects.inertia_kgm2
        inertia = tuple(float(v) for v in (J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]))
    A_T_S = None if calibration.payload_invalid else transform_of(calibration.A_T_S)
    return Tool(check_tool_name(name), calibration.payload, inertia, utc_now(), source, A_T_S)
