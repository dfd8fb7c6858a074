"""Net F/T Ethernet codec: golden bytes from the documented layouts, round trips, garbage."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftbridge.drivers.netft_codec import (
    FORCE_UNIT_SI,
    SYS_COMMAND_BIAS,
    TORQUE_UNIT_SI,
    CalInfo,
    ForceUnit,
    NetFtCalibration,
    NetFtCodecError,
    NetFtSettings,
    RdtCommand,
    RdtRecord,
    RdtRequest,
    RdtScaling,
    RdtStatus,
    ReadFtRequest,
    ReadFtResponse,
    TcpCommand,
    TorqueUnit,
    counts_to_si,
    decode_calinfo_response,
    decode_rdt_datagram,
    decode_rdt_request,
    decode_readft_request,
    decode_readft_response,
    decode_tcp_request,
    encode_calinfo_response,
    encode_rdt_datagram,
    encode_rdt_record,
    encode_rdt_request,
    encode_readft_request,
    encode_readft_response,
    encode_tcp_request,
    encode_write_response,
    format_netftapi2,
    format_netftcalapi,
    parse_force_unit,
    parse_netftapi2,
    parse_netftcalapi,
    parse_torque_unit,
    si_to_counts,
)
from ftbridge.errors import FtBridgeError

pytestmark = pytest.mark.offline

deterministic = settings(derandomize=True, deadline=None, max_examples=200)

# --- golden bytes, written out from docs/protocols.md, Net F/T over Ethernet --------------

GOLDEN_REQUESTS = [
    (RdtRequest(RdtCommand.STOP, 0), b"\x12\x34\x00\x00\x00\x00\x00\x00"),
    (RdtRequest(RdtCommand.START_REALTIME, 0), b"\x12\x34\x00\x02\x00\x00\x00\x00"),
    (RdtRequest(RdtCommand.START_BUFFERED, 10), b"\x12\x34\x00\x03\x00\x00\x00\x0a"),
    (RdtRequest(RdtCommand.START_MULTI_UNIT, 0), b"\x12\x34\x00\x04\x00\x00\x00\x00"),
    (RdtRequest(RdtCommand.RESET_THRESHOLD_LATCH, 0), b"\x12\x34\x00\x41\x00\x00\x00\x00"),
    (RdtRequest(RdtCommand.SET_SOFTWARE_BIAS, 0), b"\x12\x34\x00\x42\x00\x00\x00\x00"),
    (RdtRequest(RdtCommand.START_REALTIME, 0x01020304), b"\x12\x34\x00\x02\x01\x02\x03\x04"),
    # Extended: the command's high bit, then 192.168.1.20 and port 49153 to answer to.
    (
        RdtRequest(RdtCommand.START_BUFFERED, 5, ("192.168.1.20", 49153)),
        b"\x12\x34\x80\x03\x00\x00\x00\x05\xc0\xa8\x01\x14\xc0\x01",
    ),
]

GOLDEN_RECORD = RdtRecord(
    rdt_sequence=1,
    ft_sequence=0x01020304,
    status=0x80000000,
    counts=(1, -1, 256, -256, 0x7FFFFFFF, -0x80000000),
)
GOLDEN_RECORD_BYTES = (
    b"\x00\x00\x00\x01"  # rdt_sequence
    b"\x01\x02\x03\x04"  # ft_sequence
    b"\x80\x00\x00\x00"  # status (bit 31: error)
    b"\x00\x00\x00\x01"  # Fx = 1
    b"\xff\xff\xff\xff"  # Fy = -1
    b"\x00\x00\x01\x00"  # Fz = 256
    b"\xff\xff\xff\x00"  # Tx = -256
    b"\x7f\xff\xff\xff"  # Ty = int32 max
    b"\x80\x00\x00\x00"  # Tz = int32 min
)
SECOND_RECORD = RdtRecord(2, 0xFFFFFFFF, 0, (0, 0, 0, 0, 0, 7))
SECOND_RECORD_BYTES = (
    b"\x00\x00\x00\x02\xff\xff\xff\xff\x00\x00\x00\x00"
    + b"\x00\x00\x00\x00" * 5
    + b"\x00\x00\x00\x07"
)

GOLDEN_CALINFO_REQUEST = b"\x01" + b"\x00" * 19
GOLDEN_CALINFO = CalInfo(
    RdtScaling(1_000_000, 1000, ForceUnit.N, TorqueUnit.N_M), (1, 2, 3, 4, 5, 6)
)
GOLDEN_CALINFO_BYTES = (
    b"\x12\x34"  # header
    b"\x02"  # force units: N
    b"\x03"  # torque units: N-m
    b"\x00\x0f\x42\x40"  # cpf = 1000000
    b"\x00\x00\x03\xe8"  # cpt = 1000
    b"\x00\x01\x00\x02\x00\x03\x00\x04\x00\x05\x00\x06"  # scale factors
)

# A netftapi2.xml in the box's shape: flat elements, ';'-separated lists, and many elements
# this package does not need.
SETTINGS_XML = b"""<?xml version="1.0"?>
<netft>
<runstat>0x00000000</runstat><runrate>7000</runrate>
<cfgnam>bench</cfgnam><cfgcalsel>1</cfgcalsel><cfgcalsn>FT04321</cfgcalsn>
<scfgfu>lbf</scfgfu><scfgtu>lbf-in</scfgtu>
<cfgtfx>0;0;12.5;0;0;0</cfgtfx><scfgtdu>mm</scfgtdu>
<cfgcpf>2000</cfgcpf><cfgcpt>500</cfgcpt>
<cfgmr>225;225;562.5;1062;1062;1062</cfgmr>
<setbias>0;0;0;0;0;0</setbias>
<comrdte>Enabled</comrdte><comrdtrate>1000</comrdtrate><comrdtbsiz>4</comrdtbsiz>
</netft>
"""
CALIBRATION_XML = b"""<?xml version="1.0"?>
<netftCalibration>
<calsn>FT04321</calsn><calpn>SI-1000-120</calpn><caldt>2023/05/17</caldt>
<calfu>2</calfu><scalfu>N</scalfu><caltu>3</caltu><scaltu>N-m</scaltu>
<calmr>1000;1000;2500;120;120;120</calmr>
<calcpf>1000000</calcpf><calcpt>1000000</calcpt>
</netftCalibration>
"""


# READFT with sysCommands bias; its answer: status 0x8002, counts 1, -2, 3, -4, 5, -32768.
GOLDEN_READFT_REQUEST = b"\x00" + bytes(15) + b"\xff\xff\x00\x01"
GOLDEN_READFT_RESPONSE = b"\x12\x34\x80\x02\x00\x01\xff\xfe\x00\x03\xff\xfc\x00\x05\x80\x00"


def test_readft_golden_bytes() -> None:
    request_ = ReadFtRequest(mc_enable=0xFFFF, sys_commands=SYS_COMMAND_BIAS)
    assert encode_readft_request(request_) == GOLDEN_READFT_REQUEST
    assert decode_readft_request(GOLDEN_READFT_REQUEST) == request_
    response = ReadFtResponse(0x8002, (1, -2, 3, -4, 5, -32768))
    assert encode_readft_response(response) == GOLDEN_READFT_RESPONSE
    assert decode_readft_response(GOLDEN_READFT_RESPONSE) == response
    assert encode_write_response(TcpCommand.WRITETRANSFORM) == b"\x12\x34\x02\x00"


@pytest.mark.parametrize(("request_", "wire"), GOLDEN_REQUESTS)
def test_rdt_request_golden_bytes(request_: RdtRequest, wire: bytes) -> None:
    assert encode_rdt_request(request_) == wire
    assert decode_rdt_request(wire) == request_


def test_rdt_record_golden_bytes() -> None:
    assert encode_rdt_record(GOLDEN_RECORD) == GOLDEN_RECORD_BYTES
    assert decode_rdt_datagram(GOLDEN_RECORD_BYTES) == (GOLDEN_RECORD,)


def test_buffered_datagram_is_records_back_to_back() -> None:
    wire = GOLDEN_RECORD_BYTES + SECOND_RECORD_BYTES
    assert encode_rdt_datagram([GOLDEN_RECORD, SECOND_RECORD]) == wire
    assert decode_rdt_datagram(wire) == (GOLDEN_RECORD, SECOND_RECORD)


def test_calinfo_request_golden_bytes() -> None:
    assert encode_tcp_request(TcpCommand.READCALINFO) == GOLDEN_CALINFO_REQUEST
    assert decode_tcp_request(GOLDEN_CALINFO_REQUEST) == TcpCommand.READCALINFO


def test_calinfo_response_golden_bytes() -> None:
    assert encode_calinfo_response(GOLDEN_CALINFO) == GOLDEN_CALINFO_BYTES
    assert decode_calinfo_response(GOLDEN_CALINFO_BYTES) == GOLDEN_CALINFO


def test_settings_page_is_parsed_from_the_box_layout() -> None:
    parsed = parse_netftapi2(SETTINGS_XML)
    assert parsed == NetFtSettings(
        scaling=RdtScaling(2000, 500, ForceUnit.LBF, TorqueUnit.LBF_IN),
        rdt_rate_hz=1000,
        max_ranges=(225.0, 225.0, 562.5, 1062.0, 1062.0, 1062.0),
        rdt_buffer_size=4,
        internal_rate_hz=7000,
        calibration_serial="FT04321",
        calibration_index=1,
        configuration_name="bench",
        rdt_enabled=True,
    )


def test_calibration_page_is_parsed_from_the_box_layout() -> None:
    assert parse_netftcalapi(CALIBRATION_XML) == NetFtCalibration(
        serial="FT04321",
        part_number="SI-1000-120",
        scaling=RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M),
        max_ranges=(1000.0, 1000.0, 2500.0, 120.0, 120.0, 120.0),
    )


def test_settings_page_golden_output() -> None:
    settings_ = NetFtSettings(
        scaling=RdtScaling(1_000_000, 1000, ForceUnit.N, TorqueUnit.N_M),
        rdt_rate_hz=7000,
        max_ranges=(1.0, 2.0, 3.0, 4.0, 5.0, 6.5),
        rdt_buffer_size=10,
        internal_rate_hz=7000,
        calibration_serial="FT1",
    )
    assert format_netftapi2(settings_) == (
        b"<?xml version='1.0' encoding='utf-8'?>\n<netft>"
        b"<cfgcpf>1000000</cfgcpf><cfgcpt>1000</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu>"
        b"<cfgmr>1.0;2.0;3.0;4.0;5.0;6.5</cfgmr><comrdtrate>7000</comrdtrate>"
        b"<comrdtbsiz>10</comrdtbsiz><runrate>7000</runrate><cfgcalsn>FT1</cfgcalsn></netft>"
    )


def test_settings_page_optional_elements_may_be_absent() -> None:
    page = (
        b"<netft><cfgcpf>1</cfgcpf><cfgcpt>2</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nm</scfgtu>"
        b"<cfgmr>1;1;1;1;1;1</cfgmr><comrdtrate>100</comrdtrate></netft>"
    )
    parsed = parse_netftapi2(page)
    assert parsed.rdt_buffer_size is None
    assert parsed.internal_rate_hz is None
    assert parsed.calibration_serial is None


@pytest.mark.parametrize(
    ("page", "message"),
    [
        (SETTINGS_XML.replace(b"<cfgcpf>2000</cfgcpf>", b""), "cfgcpf"),
        (SETTINGS_XML.replace(b"<cfgcpf>2000", b"<cfgcpf>two thousand"), "cfgcpf"),
        (SETTINGS_XML.replace(b"<cfgcpf>2000", b"<cfgcpf>0"), "counts_per_force"),
        (SETTINGS_XML.replace(b"<scfgfu>lbf", b"<scfgfu>furlong"), "force unit"),
        (SETTINGS_XML.replace(b"1062;1062;1062", b"1062;1062"), "cfgmr"),
        (SETTINGS_XML.replace(b"<netft>", b"<other>").replace(b"</netft>", b"</other>"), "root"),
        (SETTINGS_XML[:-20], "XML"),
    ],
)
def test_bad_settings_pages_name_what_is_wrong(page: bytes, message: str) -> None:
    with pytest.raises(NetFtCodecError, match=message):
        parse_netftapi2(page)


def test_codec_error_belongs_to_the_exception_tree() -> None:
    assert issubclass(NetFtCodecError, FtBridgeError)
    assert issubclass(NetFtCodecError, ValueError)


# --- units and scaling -----------------------------------------------------------------------


def test_unit_codes_match_the_documented_tables() -> None:
    assert {u.name: int(u) for u in ForceUnit} == {
        "LBF": 1, "N": 2, "KLBF": 3, "KN": 4, "KGF": 5, "GF": 6,
    }  # fmt: skip
    assert {u.name: int(u) for u in TorqueUnit} == {
        "LBF_IN": 1, "LBF_FT": 2, "N_M": 3, "N_MM": 4, "KGF_CM": 5, "KN_M": 6,
    }  # fmt: skip


def test_unit_si_factors_are_the_textbook_values() -> None:
    assert FORCE_UNIT_SI[ForceUnit.LBF] == pytest.approx(4.4482216152605, rel=1e-14)
    assert FORCE_UNIT_SI[ForceUnit.KLBF] == pytest.approx(4448.2216152605, rel=1e-14)
    assert FORCE_UNIT_SI[ForceUnit.KGF] == 9.80665
    assert FORCE_UNIT_SI[ForceUnit.GF] == pytest.approx(0.00980665, rel=1e-14)
    assert TORQUE_UNIT_SI[TorqueUnit.LBF_IN] == pytest.approx(0.1129848290276167, rel=1e-14)
    assert TORQUE_UNIT_SI[TorqueUnit.LBF_FT] == pytest.approx(1.3558179483314004, rel=1e-14)
    assert TORQUE_UNIT_SI[TorqueUnit.N_MM] == 1e-3
    assert TORQUE_UNIT_SI[TorqueUnit.KGF_CM] == pytest.approx(0.0980665, rel=1e-14)
    assert TORQUE_UNIT_SI[TorqueUnit.KN_M] == 1000.0


@pytest.mark.parametrize(
    ("text", "unit"),
    [("N", ForceUnit.N), ("lbf", ForceUnit.LBF), ("kN", ForceUnit.KN), ("kg", ForceUnit.KGF),
     ("kgf", ForceUnit.KGF), ("g", ForceUnit.GF), ("klbf", ForceUnit.KLBF)],
)  # fmt: skip
def test_force_unit_spellings(text: str, unit: ForceUnit) -> None:
    assert parse_force_unit(text) is unit


@pytest.mark.parametrize(
    ("text", "unit"),
    [("Nm", TorqueUnit.N_M), ("N-m", TorqueUnit.N_M), ("N\u00b7m", TorqueUnit.N_M),
     ("N-mm", TorqueUnit.N_MM), ("lbf-in", TorqueUnit.LBF_IN), ("lbf-ft", TorqueUnit.LBF_FT),
     ("kg-cm", TorqueUnit.KGF_CM), ("kNm", TorqueUnit.KN_M)],
)  # fmt: skip
def test_torque_unit_spellings(text: str, unit: TorqueUnit) -> None:
    assert parse_torque_unit(text) is unit


def test_counts_scale_by_counts_per_unit_and_unit() -> None:
    scaling = RdtScaling(2000, 500, ForceUnit.LBF, TorqueUnit.LBF_IN)
    wrench = counts_to_si([2000, -1000, 0, 500, 0, -250], scaling)
    # F = counts / cpf * 4.448... N/lbf, T = counts / cpt * 0.11298... N*m/lbf-in
    expected = [4.4482216152605, -2.22411080763025, 0, 0.1129848290276167, 0, -0.0564924145]
    np.testing.assert_allclose(wrench, expected, rtol=1e-9)
    assert si_to_counts(expected, scaling) == (2000, -1000, 0, 500, 0, -250)


def test_counts_saturate_at_the_int32_limits() -> None:
    scaling = RdtScaling(1_000_000, 1_000_000, ForceUnit.N, TorqueUnit.N_M)
    assert si_to_counts([3000.0, -3000.0, 0, 0, 0, 0], scaling)[:2] == (2**31 - 1, -(2**31))


def test_bad_scaling_and_wrench_arguments_raise_value_errors() -> None:
    with pytest.raises(NetFtCodecError):
        RdtScaling(0, 1, ForceUnit.N, TorqueUnit.N_M)
    scaling = RdtScaling(1, 1, ForceUnit.N, TorqueUnit.N_M)
    with pytest.raises(ValueError, match="six"):
        counts_to_si([1, 2, 3], scaling)
    with pytest.raises(ValueError, match="finite"):
        si_to_counts([math.nan, 0, 0, 0, 0, 0], scaling)


def test_out_of_range_values_cannot_be_encoded() -> None:
    with pytest.raises(NetFtCodecError):
        encode_rdt_request(RdtRequest(RdtCommand.STOP, 2**32))
    with pytest.raises(NetFtCodecError):
        encode_rdt_record(RdtRecord(1, 1, 0, (2**31, 0, 0, 0, 0, 0)))
    with pytest.raises(NetFtCodecError):
        encode_rdt_datagram([])


def test_status_bits_are_those_of_the_manual() -> None:
    # ATI 9620-05-NET FT, table 17.1: bit 31 error summary, bit 17 transducer saturation or
    # A/D error, bit 16 monitor condition latched; bits 0 and 15 reserved.
    assert int(RdtStatus.ERROR) == 0x80000000
    assert int(RdtStatus.SATURATION) == 0x00020000
    assert int(RdtStatus.MONITOR_CONDITION) == 0x00010000
    assert int(RdtStatus.RDT_FAILURE) == 0x00100000
    members = [int(flag) for flag in RdtStatus]
    assert len(set(members)) == len(members) == 30
    assert not sum(members) & (1 << 15 | 1 << 0)


# --- round trips -----------------------------------------------------------------------------

uint32 = st.integers(0, 2**32 - 1)
int32 = st.integers(-(2**31), 2**31 - 1)
counts = st.tuples(int32, int32, int32, int32, int32, int32)
records = st.builds(RdtRecord, uint32, uint32, uint32, counts)
scalings = st.builds(
    RdtScaling,
    st.integers(1, 2**32 - 1),
    st.integers(1, 2**32 - 1),
    st.sampled_from(ForceUnit),
    st.sampled_from(TorqueUnit),
)
xml_text = st.text(
    alphabet=st.characters(codec="utf-8", categories=("L", "N", "P", "S")), min_size=1
)
ranges = st.tuples(*[st.floats(allow_nan=False, allow_infinity=False)] * 6)


@deterministic
@given(
    st.builds(
        RdtRequest,
        st.sampled_from(RdtCommand),
        uint32,
        st.none() | st.tuples(st.ip_addresses(v=4).map(str), st.integers(0, 65535)),
    )
)
def test_rdt_request_round_trip(request_: RdtRequest) -> None:
    assert decode_rdt_request(encode_rdt_request(request_)) == request_


@deterministic
@given(st.lists(records, min_size=1, max_size=40))
def test_rdt_datagram_round_trip(batch: list[RdtRecord]) -> None:
    wire = encode_rdt_datagram(batch)
    assert len(wire) == 36 * len(batch)
    assert decode_rdt_datagram(wire) == tuple(batch)


@deterministic
@given(scalings, st.tuples(*[st.integers(0, 2**16 - 1)] * 6))
def test_calinfo_round_trip(scaling: RdtScaling, factors: tuple[int, ...]) -> None:
    info = CalInfo(scaling, factors)  # type: ignore[arg-type]
    assert decode_calinfo_response(encode_calinfo_response(info)) == info


@deterministic
@given(
    scalings,
    st.integers(1, 7000),
    ranges,
    st.none() | st.integers(1, 40),
    st.none() | st.integers(1, 10_000),
    st.none() | xml_text,
)
def test_settings_page_round_trip(
    scaling: RdtScaling,
    rate: int,
    max_ranges: tuple[float, ...],
    buffer_size: int | None,
    internal_rate: int | None,
    serial: str | None,
) -> None:
    page = NetFtSettings(scaling, rate, max_ranges, buffer_size, internal_rate, serial)
    assert parse_netftapi2(format_netftapi2(page)) == page


@deterministic
@given(xml_text, xml_text, scalings, ranges)
def test_calibration_page_round_trip(
    serial: str, part: str, scaling: RdtScaling, max_ranges: tuple[float, ...]
) -> None:
    page = NetFtCalibration(serial, part, scaling, max_ranges)
    assert parse_netftcalapi(format_netftcalapi(page)) == page


@deterministic
@given(counts, scalings)
def test_counts_to_si_and_back_is_exact(c: tuple[int, ...], scaling: RdtScaling) -> None:
    assert si_to_counts(counts_to_si(c, scaling), scaling) == c


@deterministic
@given(st.tuples(*[st.floats(-1000, 1000)] * 6), scalings)
def test_si_to_counts_is_within_half_a_count(w: tuple[float, ...], scaling: RdtScaling) -> None:
    # Only wrenches that fit the int32 range are quantised without clipping.
    if np.any(np.abs(np.asarray(w) / scaling.si_per_count) > 2**31 - 2):
        return
    error = counts_to_si(si_to_counts(w, scaling), scaling) - np.asarray(w)
    assert np.all(np.abs(error) <= 0.5 * scaling.si_per_count * (1 + 1e-9))


# --- garbage in: only the codec error comes out ----------------------------------------------

DECODERS = [
    decode_rdt_request,
    decode_rdt_datagram,
    decode_tcp_request,
    decode_calinfo_response,
    decode_readft_request,
    decode_readft_response,
    parse_netftapi2,
    parse_netftcalapi,
]


@pytest.mark.parametrize("decode", DECODERS)
@deterministic
@given(data=st.binary(max_size=200))
def test_random_bytes_raise_only_the_codec_error(decode: object, data: bytes) -> None:
    with contextlib.suppress(NetFtCodecError):
        decode(data)  # type: ignore[operator]


@deterministic
@given(data=st.binary(max_size=80))
def test_random_bytes_inside_a_valid_page_raise_only_the_codec_error(data: bytes) -> None:
    text = data.decode("latin-1")
    for tag in ("cfgcpf", "scfgfu", "cfgmr", "comrdtrate", "runrate"):
        page = SETTINGS_XML.decode().replace(f"<{tag}>", f"<{tag}>{text}", 1)
        with contextlib.suppress(NetFtCodecError):
            parse_netftapi2(page)


@pytest.mark.parametrize(
    ("decode", "wire"),
    [
        (decode_rdt_request, GOLDEN_REQUESTS[1][1]),
        (decode_rdt_request, GOLDEN_REQUESTS[-1][1]),  # extended
        (decode_tcp_request, GOLDEN_CALINFO_REQUEST),
        (decode_readft_response, GOLDEN_READFT_RESPONSE),
        (decode_calinfo_response, GOLDEN_CALINFO_BYTES),
        (parse_netftapi2, SETTINGS_XML.strip()),
        (parse_netftcalapi, CALIBRATION_XML.strip()),
    ],
)
def test_every_truncation_raises_the_codec_error(decode: object, wire: bytes) -> None:
    for size in range(len(wire)):
        with pytest.raises(NetFtCodecError):
            decode(wire[:size])  # type: ignore[operator]


def test_truncated_datagrams_raise_unless_whole_records_remain() -> None:
    wire = GOLDEN_RECORD_BYTES + SECOND_RECORD_BYTES
    for size in range(len(wire)):
        if size == 36:
            assert decode_rdt_datagram(wire[:size]) == (GOLDEN_RECORD,)
            continue
        with pytest.raises(NetFtCodecError):
            decode_rdt_datagram(wire[:size])


@pytest.mark.parametrize(
    "wire",
    [
        b"\x43\x21" + GOLDEN_REQUESTS[1][1][2:],  # wrong header
        b"\x12\x34\x00\x07\x00\x00\x00\x00",  # unknown command
        b"\x12\x34\x80\x02\x00\x00\x00\x00",  # extended bit in an 8-byte request
        b"\x12\x34\x00\x02" + bytes(10),  # 14 bytes without the extended bit
    ],
)
def test_rdt_request_with_a_bad_header_or_command_is_rejected(wire: bytes) -> None:
    with pytest.raises(NetFtCodecError):
        decode_rdt_request(wire)


@pytest.mark.parametrize(
    "wire",
    [
        b"\x43\x21" + GOLDEN_CALINFO_BYTES[2:],  # wrong header
        GOLDEN_CALINFO_BYTES[:2] + b"\x07" + GOLDEN_CALINFO_BYTES[3:],  # unknown force unit
        GOLDEN_CALINFO_BYTES[:3] + b"\x00" + GOLDEN_CALINFO_BYTES[4:],  # unknown torque unit
        GOLDEN_CALINFO_BYTES[:4] + b"\x00\x00\x00\x00" + GOLDEN_CALINFO_BYTES[8:],  # cpf 0
    ],
)
def test_calinfo_response_with_bad_fields_is_rejected(wire: bytes) -> None:
    with pytest.raises(NetFtCodecError):
        decode_calinfo_response(wire)
