"""The cell's zenoh services: ``status``, ``calibration``, ``tare``, ``identify`` and ``tool``.

Each handler takes the query's payload (JSON, possibly empty) and returns a JSON-ready
dict, or raises an :class:`~ftbridge.errors.FtBridgeError` that becomes the query's error
reply. What changes the calibration is refused unless ``[services]`` allows it:

- ``calibration``: without a payload, the calibration document in use; with
  ``{"set": <document>, "expected_version": n}`` it replaces it (``allow_calibration_set``);
- ``tare``: re-zero the offsets at the current pose -- the paper's "zero point" -- keeping
  weight and centre of gravity: ``F0 = F - F_G(R)``, ``M0 = M - x_cog x F_G(R)`` with the
  latest filtered raw wrench (``allow_tare``);
- ``identify``: the payload identification on the last seconds of raw input
  (:mod:`ftbridge.daemon.runtime.identify_service`); with ``"apply": true`` the result is stored as
  the next calibration version (``allow_identify``); with ``"tool": name`` the payload is
  also stored under that name in the tool library;
- ``tool``: without a payload, the active tool and the library's names; ``{"select": name}``
  switches to a stored tool (the next calibration version, named; an unknown name is
  refused), ``{"store": name, "payload": {...}, "inertia_kgm2": [6] | null}`` adds or
  replaces an entry (``allow_tool``);
- ``status``: the status message as JSON.
"""

from __future__ import annotations

import json
from dataclasses import replace
from typing import Any

import numpy as np

from ftbridge.daemon.calibration import (
    DOCUMENT_KEYS,
    FRAME_KEYS,
    Calibration,
    CalibrationError,
    CalibrationStore,
    utc_now,
    with_tmac_to_sensor,
)
from ftbridge.daemon.config import ServicesSection
from ftbridge.daemon.runtime.identify_service import IdentifyRequest, run_identify_request
from ftbridge.daemon.runtime.outputs import ZenohOutputs
from ftbridge.daemon.runtime.pipeline import Pipeline
from ftbridge.daemon.tools import (
    Tool,
    ToolLibrary,
    check_tool_name,
    inertial_note,
    tool_of,
    with_tool,
)
from ftbridge.daemon.wire.json_codec import to_object
from ftbridge.daemon.wire.topics import (
    SERVICE_CALIBRATION,
    SERVICE_IDENTIFY,
    SERVICE_STATUS,
    SERVICE_TARE,
    SERVICE_TOOL,
)
from ftbridge.errors import EstimationError, FtBridgeError
from ftbridge.estimator.payload import PayloadParams, gravity_wrench
from ftbridge.estimator.uncertainty import tared_covariance
from ftbridge.schema import SchemaError, check_keys


class ServiceRefusedError(FtBridgeError):
    """A service request that the configuration or the daemon's state does not allow."""


def _document(payload: bytes) -> dict[str, Any]:
    if not payload:
        return {}
    try:
        doc = json.loads(payload)
    except json.JSONDecodeError as err:
        raise ServiceRefusedError(f"the request is not valid JSON: {err}") from err
    if not isinstance(doc, dict):
        raise ServiceRefusedError("the request must be a JSON object")
    return doc


def _check_request(doc: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    """Refuse a request with a key the service does not read (a misspelt ``inertia_kgm2``
    would otherwise store a tool without its inertia, and say nothing)."""
    try:
        check_keys(doc, known, where)
    except SchemaError as err:
        raise ServiceRefusedError(f"{where} refused: {err}") from err


def _check_payload(doc: dict[str, Any], where: str) -> None:
    payload = doc.get("payload")
    if isinstance(payload, dict):
        _check_request(payload, PayloadParams.KEYS, f"{where}.payload")


def _keep_payload_validity(new: Calibration, current: Calibration | None) -> Calibration:
    """``new`` as set over ``current``: the same payload under another ``tmac_to_sensor`` is
    marked invalid (it was identified under the old one), and an invalid payload stays so
    unless the document brings another payload."""
    if current is None or new.payload.to_dict() != current.payload.to_dict():
        return new
    if new.A_T_S is not None and (
        current.A_T_S is None or not np.array_equal(new.A_T_S, current.A_T_S)
    ):
        as_before = replace(new, A_T_S=current.A_T_S, payload_invalid=current.payload_invalid)
        return with_tmac_to_sensor(as_before, new.A_T_S, new.source)
    if current.payload_invalid and not new.payload_invalid:
        return replace(new, payload_invalid=current.payload_invalid)
    return new


class Services:
    """Handlers bound to one pipeline and calibration store."""

    def __init__(
        self, pipeline: Pipeline, store: CalibrationStore, allowed: ServicesSection
    ) -> None:
        self._pipeline = pipeline
        self._store = store
        self._allowed = allowed
        self._tools = ToolLibrary(store.path.parent)

    def register(self, outputs: ZenohOutputs) -> None:
        """Declare the queryables on ``outputs``."""
        outputs.serve(SERVICE_STATUS, self.status)
        outputs.serve(SERVICE_CALIBRATION, self.calibration)
        outputs.serve(SERVICE_TARE, self.tare)
        outputs.serve(SERVICE_IDENTIFY, self.identify)
        outputs.serve(SERVICE_TOOL, self.tool)

    def status(self, payload: bytes, parameters: str) -> dict[str, Any]:
        """The current status."""
        return to_object(self._pipeline.status())  # the status's JSON form

    def calibration(self, payload: bytes, parameters: str) -> dict[str, Any]:
        """Get the calibration, or set it with a version check."""
        doc = _document(payload)
        if "set" not in doc:
            current = self._pipeline.calibration
            return {"calibration": current.to_json() if current else None}
        if not self._allowed.allow_calibration_set:
            raise ServiceRefusedError(
                "setting the calibration is disabled: [services] allow_calibration_set = true"
            )
        _check_request(doc, ("set", "expected_version"), "calibration")
        if isinstance(doc["set"], dict):
            _check_request(doc["set"], DOCUMENT_KEYS, "set")
            _check_payload(doc["set"], "set")
            frames = doc["set"].get("frames")
            if isinstance(frames, dict):
                _check_request(frames, FRAME_KEYS, "set.frames")
        try:
            new = Calibration.from_json({"format": 1, **doc["set"], "id": None})
        except CalibrationError as err:
            raise ServiceRefusedError(f"calibration refused: {err}") from err
        expected = doc.get("expected_version")
        if not isinstance(expected, int):
            raise ServiceRefusedError("expected_version (an integer) is required with set")
        new = _keep_payload_validity(new, self._pipeline.calibration)
        stored = self._store.replace(
            replace(new, source=new.source or "srv/calibration"), expected_version=expected
        )
        self._pipeline.set_calibration(stored)
        return {"calibration": stored.to_json()}

    def tare(self, payload: bytes, parameters: str) -> dict[str, Any]:
        """Re-zero F0/M0 at the current pose and store the result as the next version."""
        if not self._allowed.allow_tare:
            raise ServiceRefusedError("tare is disabled: [services] allow_tare = true")
        current = self._pipeline.calibration
        if current is None:
            raise ServiceRefusedError("tare needs a calibration (weight and centre of gravity)")
        wrench, pose = self._pipeline.current_wrench_and_pose()
        if pose is None or pose.stale:
            raise ServiceRefusedError("tare needs a fresh pose; the pose is stale or missing")
        # F0 = F - F_G(R),  M0 = M - x_cog x F_G(R)
        load = gravity_wrench(current.payload, np.asarray(pose.R_P_S))
        offsets = wrench - load
        payload_new = replace(current.payload, F0_N=offsets[:3], M0_Nm=offsets[3:])
        cov = current.payload_covariance
        if cov is not None:  # the new offsets inherit the errors of weight and cog
            cov = tared_covariance(current.payload, cov, np.asarray(pose.R_P_S))
        stored = self._store.replace(
            replace(
                current,
                payload=payload_new,
                payload_covariance=cov,
                created_utc=utc_now(),
                source="srv/tare",
            ),
            expected_version=current.version,
        )
        self._pipeline.set_calibration(stored)
        return {"calibration": stored.to_json(), "pose_source": pose.source}

    def identify(self, payload: bytes, parameters: str) -> dict[str, Any]:
        """Identify the payload (and frames) from the kept input; store it with ``apply``."""
        if not self._allowed.allow_identify:
            raise ServiceRefusedError("identify is disabled: [services] allow_identify = true")
        request = IdentifyRequest.from_json(_document(payload))
        kept = self._pipeline.history_snapshot()
        if kept is None:
            raise ServiceRefusedError("the pipeline keeps no input history to identify from")
        current = self._pipeline.calibration
        try:
            report, made = run_identify_request(request, *kept, current)
        except (EstimationError, np.linalg.LinAlgError) as err:
            raise ServiceRefusedError(f"identification failed: {err}") from err
        assumed = report["pose_source"] == "tracker" and (current is None or current.A_T_S is None)
        if assumed and (request.apply or request.tool) and not request.tmac_identity:
            raise ServiceRefusedError(
                "the calibration has no tmac_to_sensor: the identification took the T-Mac "
                "frame as the sensor frame, so nothing is stored; measure it (ftbridge "
                'calibrate tmac-sensor), or choose that with "tmac_to_sensor": "identity"'
            )
        # the identified payload is the named tool's, or no tool's
        made = replace(made, tool=request.tool)
        reply: dict[str, Any] = {"report": report, "applied": False}
        if request.tool:
            stored_tools = self._tools.store(tool_of(made, request.tool, "srv/identify"))
            reply["tool"] = {"name": request.tool, "library_version": stored_tools.version}
        if request.apply:
            stored = self._store.replace(
                made, expected_version=current.version if current is not None else 0
            )
            self._pipeline.set_calibration(stored)
            reply.update(applied=True, calibration=stored.to_json())
        return reply

    def tool(self, payload: bytes, parameters: str) -> dict[str, Any]:
        """List the tools, switch to one (``select``), or store one (``store``)."""
        doc = _document(payload)
        current = self._pipeline.calibration
        if not doc:
            library = self._tools.load()
            return {
                "active": current.tool if current is not None else "",
                "library_version": library.version,
                "tools": {n: t.to_json() for n, t in sorted(library.tools.items())},
            }
        if not self._allowed.allow_tool:
            raise ServiceRefusedError("srv/tool is disabled: [services] allow_tool = true")
        if "select" in doc:
            _check_request(doc, ("select",), "tool")  # not a store beside it, dropped
            return self._select(doc["select"], current)
        if "store" in doc:
            return self._store_tool(doc)
        raise ServiceRefusedError('expected {"select": name} or {"store": name, "payload": ...}')

    def _select(self, name: Any, current: Calibration | None) -> dict[str, Any]:
        try:
            tool = self._tools.load().get(check_tool_name(name))
        except CalibrationError as err:
            raise ServiceRefusedError(f"tool not selected: {err}") from err
        if current is None:
            raise ServiceRefusedError(
                "a tool needs a calibration to go into (the frames): store one first"
            )
        stored = self._store.replace(
            with_tool(current, tool, f"srv/tool {tool.name}"), expected_version=current.version
        )
        # from the next sample on; the compensated output is flagged filter_settling for
        # the filter's settling time, as after any calibration change
        self._pipeline.set_calibration(stored)
        return {
            "active": tool.name,
            "inertial": inertial_note(tool),
            "calibration": stored.to_json(),
        }

    def _store_tool(self, doc: dict[str, Any]) -> dict[str, Any]:
        entry_keys = ("payload", "inertia_kgm2", "tmac_to_sensor")
        _check_request(doc, ("store", "expected_version", *entry_keys), "tool")
        _check_payload(doc, "tool")
        entry = {key: doc[key] for key in entry_keys if key in doc}
        try:
            name = check_tool_name(doc["store"])
            tool = Tool.from_json(name, {**entry, "source": "srv/tool"})
        except (CalibrationError, KeyError, TypeError, ValueError) as err:
            raise ServiceRefusedError(f"tool not stored: {err}") from err
        expected = doc.get("expected_version")
        if expected is not None and not isinstance(expected, int):
            raise ServiceRefusedError("expected_version must be an integer")
        library = self._tools.store(tool, expected_version=expected)
        current = self._pipeline.calibration
        reply: dict[str, Any] = {"stored": name, "library_version": library.version}
        if current is not None and current.tool == name:
            # the active tool changed: use the new entry at once
            reply.update(self._select(name, current))
        return reply
