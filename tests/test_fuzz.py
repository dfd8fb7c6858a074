"""Every decoder and the dataset reader against arbitrary and mutated input.

The property is the same everywhere: bad input ends in the module's own error (which the
drivers count as malformed, or the reader reports with file, row and column), never in
any other exception. ``FTBRIDGE_FUZZ_EXAMPLES`` sets the cases per target: 1000 by default
(CI), more in the nightly run (``make fuzz``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_canopen_ft import profile_layout

from ftbridge.drivers.canopen_ft import CanOpenFtCodecError, SampleAssembler
from ftbridge.drivers.egm_codec import (
    EgmCodecError,
    MeasuredForceLayout,
    decode_path_correction,
    decode_robot,
    decode_sensor,
    sensor_message_type,
)
from ftbridge.drivers.emscon_codec import EmsconCodecError, decode_command, decode_reply
from ftbridge.drivers.netft_can_codec import (
    CanFrame,
    NetFtCanCodecError,
)
from ftbridge.drivers.netft_can_codec import decode_reply as decode_can_reply
from ftbridge.drivers.netft_can_codec import decode_request as decode_can_request
from ftbridge.drivers.netft_codec import (
    NetFtCodecError,
    decode_calinfo_response,
    decode_rdt_datagram,
    decode_rdt_request,
    decode_tcp_request,
    parse_netftapi2,
    parse_netftcalapi,
)
from ftbridge.errors import DatasetError
from ftbridge.estimator.dataset import read_dataset

pytestmark = pytest.mark.offline

EXAMPLES = int(os.environ.get("FTBRIDGE_FUZZ_EXAMPLES", "1000"))
FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
#: Valid-looking starts the mutations work from (a real RDT record, an EgmRobot header).
PDO_COB_IDS = [frame.cob_id for frame in profile_layout().frames]
RDT_RECORD = bytes.fromhex("000000010000000700000000") + bytes(24)

BYTE_DECODERS: list[tuple[str, Callable[[bytes], object], type[Exception]]] = [
    ("rdt datagram", decode_rdt_datagram, NetFtCodecError),
    ("rdt request", decode_rdt_request, NetFtCodecError),
    ("tcp request", decode_tcp_request, NetFtCodecError),
    ("calinfo response", decode_calinfo_response, NetFtCodecError),
    ("netftapi2 page", parse_netftapi2, NetFtCodecError),
    ("netftcalapi page", parse_netftcalapi, NetFtCodecError),
    ("EgmRobot legacy", lambda b: decode_robot(b, MeasuredForceLayout.LEGACY), EgmCodecError),
    ("EgmRobot", lambda b: decode_robot(b, MeasuredForceLayout.FC_ACTIVE), EgmCodecError),
    ("EgmSensor", decode_sensor, EgmCodecError),
    ("EgmSensorPathCorr", decode_path_correction, EgmCodecError),
    ("EgmSensor header", sensor_message_type, EgmCodecError),
    ("emScon reply", decode_reply, EmsconCodecError),
    ("emScon command", decode_command, EmsconCodecError),
]


def mutated(seed: bytes) -> st.SearchStrategy[bytes]:
    """``seed`` with bytes replaced, cut or appended."""
    return st.tuples(st.integers(0, len(seed)), st.binary(max_size=8), st.binary(max_size=16)).map(
        lambda t: seed[: t[0]] + t[1] + seed[t[0] + len(t[1]) :] + t[2]
    )


INPUTS = st.one_of(st.binary(max_size=600), mutated(RDT_RECORD), mutated(RDT_RECORD * 3))


@pytest.mark.parametrize(
    ("name", "decode", "error"), BYTE_DECODERS, ids=[d[0] for d in BYTE_DECODERS]
)
@FUZZ
@given(data=INPUTS)
def test_a_decoder_raises_only_its_own_error(
    name: str, decode: Callable[[bytes], object], error: type[Exception], data: bytes
) -> None:
    with contextlib.suppress(error):
        decode(data)


@FUZZ
@given(
    frames=st.lists(st.tuples(st.integers(0, 0x7FF), st.binary(max_size=8)), min_size=1, max_size=6)
)
def test_net_ft_can_decoders_raise_only_their_own_error(frames: list[tuple[int, bytes]]) -> None:
    can_frames = [CanFrame(i, d) for i, d in frames]
    for decode in (
        lambda: decode_can_request(0x1B0, can_frames[0]),
        lambda: decode_can_reply(0x1B0, can_frames),
    ):
        with contextlib.suppress(NetFtCanCodecError):
            decode()


@FUZZ
@given(
    frames=st.lists(
        st.tuples(st.sampled_from([0x80, 0x123, *PDO_COB_IDS]), st.binary(max_size=8)),
        max_size=12,
    )
)
def test_the_canopen_assembler_raises_only_its_own_error(frames: list[tuple[int, bytes]]) -> None:
    assembler = SampleAssembler(profile_layout(), sync_cob_id=0x80, set_window_s=0.01)
    for k, (cob_id, data) in enumerate(frames):
        with contextlib.suppress(CanOpenFtCodecError):
            assembler.push(cob_id, data, timestamp_s=k * 0.001)


CSV_CELLS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", "x", "1e999", "-", "0x10", " 1", "nan"]),
)
CSV_ROWS = st.lists(st.lists(CSV_CELLS, min_size=0, max_size=9), max_size=6)


@settings(FUZZ, max_examples=max(50, EXAMPLES // 5))
@given(
    ft_rows=CSV_ROWS,
    pose_rows=CSV_ROWS,
    header=st.sampled_from(
        ["t,fx,fy,fz,tx,ty,tz", "t,fx,fy,fz,tx,ty,tz,temp_c", "t,fx,fy", "fx,t,fy,fz,tx,ty,tz"]
    ),
    lenient=st.booleans(),
)
def test_the_dataset_reader_reports_bad_files_and_never_crashes(
    ft_rows: list[list[str]], pose_rows: list[list[str]], header: str, lenient: bool
) -> None:
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        lines = [header, *(",".join(r) for r in ft_rows)]
        (root / "ft.csv").write_text("\n".join(lines) + "\n")
        pose = ["t,x,y,z,qw,qx,qy,qz", *(",".join(r) for r in pose_rows)]
        (root / "tracker.csv").write_text("\n".join(pose) + "\n")
        problem = ""
        try:
            dataset = read_dataset(root, on_bad_row="skip" if lenient else "raise")
        except DatasetError as err:
            problem = str(err)
        if problem:
            assert ".csv" in problem  # the message names the file
        else:
            assert len(dataset.ft) >= 2
