"""emScon single measurements: one reflector point (stationary) or one T-Mac pose (6D
stationary), for the T-Mac pre-calibration (``ftbridge calibrate tmac-sensor``).

Unlike :class:`~ftbridge.drivers.emscon.EmsconDriver` (a stream of 6D records) this is a
blocking request/answer client: ``ES_C_GetSystemStatus`` (``ES_C_Initialize`` unless
initialised), ``ES_C_SetUnits`` (metres, radians), then per measurement
``ES_C_SetMeasurementMode`` and ``ES_C_StartMeasurement`` and the one result packet
(``SingleMeasResultT``/``SingleMeasResult2T``, or ``ProbeStationaryResultT``), decoded with
:mod:`ftbridge.drivers.emscon_codec`. The tracker takes one client at a time, so the
daemon must not hold it meanwhile.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np
from numpy.typing import NDArray

from ftbridge.drivers.base import DriverError
from ftbridge.drivers.emscon import ReplyStream, status_text
from ftbridge.drivers.emscon_codec import (
    CommandAnswer,
    CommandCode,
    CommandMessage,
    DataType,
    EmsconCodecError,
    ErrorResponse,
    MeasMode,
    MeasurementResult,
    OtherCommand,
    ResultStatus,
    SetMeasurementMode,
    SetUnits,
    StartMeasurement,
    answer_fields,
    encode_command,
)
from ftbridge.drivers.emscon_commands import command_name
from ftbridge.estimator.frames import make_transform, quat_wxyz_to_matrix

FloatArray = NDArray[np.float64]

#: ``ES_TPS_Initialized``.
_TPS_INITIALIZED = 5
_RECV_BYTES = 1 << 16


@dataclass(frozen=True)
class PointResult:
    """One stationary reflector measurement: position and its reported standard deviation
    per axis, tracker frame, metres."""

    position_m: FloatArray
    std_m: FloatArray


class StationaryClient:
    """Single measurements on one emScon connection (see the module docstring).

    Parameters
    ----------
    host, port : str, int
    timeout_s : float
        For each answer and result (a stationary result comes ``lMeasTime`` after the
        start; 1 s at power-up).
    """

    def __init__(self, host: str, port: int, *, timeout_s: float = 10.0) -> None:
        self._address = (host, port)
        self._timeout_s = timeout_s
        self._stream = ReplyStream()
        self._sock: socket.socket | None = None

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def open(self) -> None:
        """Connect and set the session up (initialise if needed, SI units).

        Raises
        ------
        DriverError
        """
        try:
            self._sock = socket.create_connection(self._address, timeout=self._timeout_s)
        except OSError as err:
            raise DriverError(f"emscon {self._address}: cannot connect: {err}") from err
        answer = self._execute(OtherCommand(CommandCode.GET_SYSTEM_STATUS))
        fields = answer_fields(answer)
        if fields is None or fields["trackerProcessorStatus"] != _TPS_INITIALIZED:
            self._execute(OtherCommand(CommandCode.INITIALIZE))
        self._execute(SetUnits())

    def close(self) -> None:
        """Close the connection (idempotent)."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def measure_point(self) -> PointResult:
        """One stationary measurement of the reflector the tracker is locked on."""
        self._execute(SetMeasurementMode(MeasMode.STATIONARY))
        result = self._start_and_wait((DataType.SINGLE_MEAS_RESULT, DataType.SINGLE_MEAS_RESULT_2))
        f = result.fields
        position = np.array([float(f[f"dVal{k}"]) for k in (1, 2, 3)])
        std = np.array([float(f[f"dStd{k}"]) for k in (1, 2, 3)])
        return PointResult(position, std)

    def measure_tmac(self) -> FloatArray:
        """One 6D stationary measurement: the T-Mac pose ``A_LT_T`` (4, 4), metres.

        Raises
        ------
        DriverError
            Also when the tracker reports no usable orientation (a zero quaternion).
        """
        self._execute(SetMeasurementMode(MeasMode.SIX_D_STATIONARY))
        result = self._start_and_wait((DataType.STATIONARY_PROBE_MEAS_RESULT,))
        f = result.fields
        p = np.array([float(f[f"dPosition{k}"]) for k in (1, 2, 3)])
        q = np.array([float(f[f"dQuaternion{k}"]) for k in (0, 1, 2, 3)])
        norm = float(np.linalg.norm(q))
        if norm < 0.5:
            raise DriverError("emscon: the 6D stationary result has no usable orientation")
        return make_transform(quat_wxyz_to_matrix(q / norm), p)

    # --- request and answer -----------------------------------------------------------

    def _start_and_wait(self, packet_types: tuple[int, ...]) -> MeasurementResult:
        self._execute(StartMeasurement())
        deadline = time.monotonic() + self._timeout_s
        while True:
            reply = self._next(deadline, "the stationary result")
            if isinstance(reply, MeasurementResult) and reply.packet_type in packet_types:
                return reply
            if isinstance(reply, ErrorResponse) and reply.command == CommandCode.START_MEASUREMENT:
                raise DriverError(f"emscon: no stationary result: {status_text(reply.status)}")

    def _execute(self, command: CommandMessage) -> CommandAnswer:
        code = _code(command)
        name = command_name(code)
        sock = self._socket()
        try:
            sock.sendall(encode_command(command))
        except OSError as err:
            raise DriverError(f"emscon: sending {name} failed: {err}") from err
        deadline = time.monotonic() + self._timeout_s
        while True:
            reply = self._next(deadline, f"the answer to {name}")
            if isinstance(reply, CommandAnswer) and reply.command == code:
                if reply.status != ResultStatus.ALL_OK:
                    raise DriverError(f"emscon: {name} failed: {status_text(reply.status)}")
                return reply

    def _next(self, deadline: float, what: str) -> object:
        sock = self._socket()
        while True:
            try:
                reply = self._stream.next_message()
            except EmsconCodecError as err:
                raise DriverError(f"emscon: malformed packet while waiting for {what}") from err
            if reply is not None:
                return reply
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DriverError(f"emscon: no {what} within {self._timeout_s} s")
            sock.settimeout(remaining)
            try:
                chunk = sock.recv(_RECV_BYTES)
            except OSError as err:
                raise DriverError(f"emscon: waiting for {what}: {err}") from err
            if not chunk:
                raise DriverError(f"emscon: the tracker closed the connection before {what}")
            self._stream.feed(chunk)

    def _socket(self) -> socket.socket:
        if self._sock is None:
            raise DriverError("emscon: the stationary client is not open")
        return self._sock


def _code(command: CommandMessage) -> int:
    if isinstance(command, OtherCommand):
        return command.command
    codes = {
        SetUnits: CommandCode.SET_UNITS,
        SetMeasurementMode: CommandCode.SET_MEASUREMENT_MODE,
        StartMeasurement: CommandCode.START_MEASUREMENT,
    }
    return int(codes[type(command)])
