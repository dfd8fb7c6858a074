"""Net F/T CAN codec: golden frames, round trips, reassembly and garbage input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ftbridge.drivers.netft_can_codec import (
    MAX_STANDARD_ID,
    CanFrame,
    Command,
    NetFtCanCodecError,
    NetFtCanSample,
    ProblemKind,
    Reassembler,
    ReplyKind,
    ReplyProblem,
    check_base_id,
    counts_to_wrench,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
    wrench_to_counts,
)
from ftbridge.errors import FtBridgeError

pytestmark = pytest.mark.offline

BASE = 0x100
DETERMINISTIC = settings(derandomize=True, deadline=None, max_examples=200)

# Fx=1, Fy=-2, Fz=0x01020304, Tx=-1, Ty=256, Tz=-2^31, status=0x80000001, sample=0xDEADBEEF
LONG_SAMPLE = NetFtCanSample(
    ReplyKind.LONG, (1, -2, 0x01020304, -1, 256, -(2**31)), 0x80000001, 0xDEADBEEF
)
LONG_FRAMES = (
    CanFrame(0x101, b"\x01\x00\x00\x00\xff\xff\xff\xff"),  # Fx, Tx
    CanFrame(0x102, b"\xfe\xff\xff\xff\x00\x01\x00\x00"),  # Fy, Ty
    CanFrame(0x103, b"\x04\x03\x02\x01\x00\x00\x00\x80"),  # Fz, Tz
    CanFrame(0x104, b"\x01\x00\x00\x80\xef\xbe\xad\xde"),  # status, sample number
)
# Fx=1, Fy=-2, Fz=-32768, Tx=-1, Ty=0x1234, Tz=32767, status=0x8001, sample=0xBEEF
SHORT_SAMPLE = NetFtCanSample(ReplyKind.SHORT, (1, -2, -32768, -1, 0x1234, 32767), 0x8001, 0xBEEF)
SHORT_FRAMES = (
    CanFrame(0x105, b"\x01\x00\xff\xff\xfe\xff\x34\x12"),  # Fx, Tx, Fy, Ty
    CanFrame(0x106, b"\x00\x80\xff\x7f\x01\x80\xef\xbe"),  # Fz, Tz, status, sample number
)

int32s = st.integers(-(2**31), 2**31 - 1)
uint32s = st.integers(0, 2**32 - 1)
int16s = st.integers(-(2**15), 2**15 - 1)
uint16s = st.integers(0, 2**16 - 1)
long_samples = st.builds(
    NetFtCanSample,
    st.just(ReplyKind.LONG),
    st.tuples(int32s, int32s, int32s, int32s, int32s, int32s),
    uint32s,
    uint32s,
)
short_samples = st.builds(
    NetFtCanSample,
    st.just(ReplyKind.SHORT),
    st.tuples(int16s, int16s, int16s, int16s, int16s, int16s),
    uint16s,
    uint16s,
)
base_ids = st.integers(0, MAX_STANDARD_ID - 6)
frames = st.builds(CanFrame, st.integers(BASE - 2, BASE + 8), st.binary(min_size=0, max_size=8))


# --- golden frames ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("command", "data"),
    [(Command.LONG_DATA, b"\x01"), (Command.SHORT_DATA, b"\x02"), (Command.BIAS, b"\x04")],
)
def test_request_is_one_byte_to_the_base_id(command: Command, data: bytes) -> None:
    frame = encode_request(BASE, command)
    assert frame == CanFrame(0x100, data)
    assert decode_request(BASE, frame) is command


def test_long_reply_golden_frames() -> None:
    assert encode_reply(BASE, LONG_SAMPLE) == LONG_FRAMES
    assert decode_reply(BASE, LONG_FRAMES) == LONG_SAMPLE


def test_short_reply_golden_frames() -> None:
    assert encode_reply(BASE, SHORT_SAMPLE) == SHORT_FRAMES
    assert decode_reply(BASE, SHORT_FRAMES) == SHORT_SAMPLE


def test_codec_error_belongs_to_the_package_tree() -> None:
    assert issubclass(NetFtCanCodecError, FtBridgeError)
    assert issubclass(NetFtCanCodecError, ValueError)


# --- round trips -----------------------------------------------------------------------


@DETERMINISTIC
@given(base_ids, st.one_of(long_samples, short_samples))
def test_reply_round_trip(base_id: int, sample: NetFtCanSample) -> None:
    encoded = encode_reply(base_id, sample)
    assert all(len(frame.data) == 8 for frame in encoded)
    assert decode_reply(base_id, encoded) == sample


@DETERMINISTIC
@given(base_ids, st.sampled_from(Command))
def test_request_round_trip(base_id: int, command: Command) -> None:
    assert decode_request(base_id, encode_request(base_id, command)) is command


# --- garbage and invalid input ---------------------------------------------------------


@DETERMINISTIC
@given(st.lists(frames, max_size=5))
def test_decode_reply_of_arbitrary_frames_raises_only_the_codec_error(
    candidate: list[CanFrame],
) -> None:
    try:
        sample = decode_reply(BASE, candidate)
    except NetFtCanCodecError:
        return
    assert decode_reply(BASE, encode_reply(BASE, sample)) == sample


@DETERMINISTIC
@given(frames)
def test_decode_request_of_arbitrary_frame_raises_only_the_codec_error(frame: CanFrame) -> None:
    try:
        command = decode_request(BASE, frame)
    except NetFtCanCodecError:
        return
    assert frame == encode_request(BASE, command)


@pytest.mark.parametrize(
    "frame",
    [
        CanFrame(0x101, b"\x01"),  # not addressed to the base ID
        CanFrame(0x100, b"\x01\x00"),  # two bytes
        CanFrame(0x100, b""),  # no command
        CanFrame(0x100, b"\x03"),  # unknown command
    ],
)
def test_decode_request_rejects_non_requests(frame: CanFrame) -> None:
    with pytest.raises(NetFtCanCodecError):
        decode_request(BASE, frame)


def test_decode_reply_rejects_truncated_and_reordered_frames() -> None:
    with pytest.raises(NetFtCanCodecError, match="8"):
        decode_reply(BASE, (*LONG_FRAMES[:3], CanFrame(0x104, LONG_FRAMES[3].data[:7])))
    with pytest.raises(NetFtCanCodecError, match="neither"):
        decode_reply(BASE, (LONG_FRAMES[1], LONG_FRAMES[0], *LONG_FRAMES[2:]))
    with pytest.raises(NetFtCanCodecError, match="neither"):
        decode_reply(BASE, LONG_FRAMES[:3])


@pytest.mark.parametrize(("arbitration_id", "data"), [(-1, b""), (0x800, b""), (0x100, bytes(9))])
def test_frame_must_be_a_standard_classic_frame(arbitration_id: int, data: bytes) -> None:
    with pytest.raises(NetFtCanCodecError):
        CanFrame(arbitration_id, data)


def test_base_id_must_leave_room_for_the_reply_ids() -> None:
    check_base_id(MAX_STANDARD_ID - 6)
    for bad in (-1, MAX_STANDARD_ID - 5):
        with pytest.raises(NetFtCanCodecError, match="base_id"):
            check_base_id(bad)


@pytest.mark.parametrize(
    ("kind", "counts", "status", "sample_number"),
    [
        (ReplyKind.LONG, (2**31, 0, 0, 0, 0, 0), 0, 0),
        (ReplyKind.LONG, (0, 0, 0, 0, 0, 0), -1, 0),
        (ReplyKind.LONG, (0, 0, 0, 0, 0, 0), 0, 2**32),
        (ReplyKind.SHORT, (0, 0, 0, 0, 0, -(2**15) - 1), 0, 0),
        (ReplyKind.SHORT, (0, 0, 0, 0, 0, 0), 2**16, 0),
        (ReplyKind.LONG, (0, 0, 0, 0, 0), 0, 0),
    ],
)
def test_sample_values_must_fit_their_reply(
    kind: ReplyKind, counts: tuple[int, ...], status: int, sample_number: int
) -> None:
    with pytest.raises(NetFtCanCodecError):
        NetFtCanSample(kind, counts, status, sample_number)  # type: ignore[arg-type]


# --- reassembly ------------------------------------------------------------------------


def test_long_reply_completes_on_its_fourth_frame() -> None:
    reassembler = Reassembler(BASE)
    assert reassembler.on_request(Command.LONG_DATA) is None
    assert reassembler.pending is ReplyKind.LONG
    assert [reassembler.on_frame(f) for f in LONG_FRAMES[:3]] == [None, None, None]
    assert reassembler.on_frame(LONG_FRAMES[3]) == LONG_SAMPLE
    assert reassembler.pending is None


def test_short_reply_completes_on_its_second_frame() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.SHORT_DATA)
    assert reassembler.on_frame(SHORT_FRAMES[0]) is None
    assert reassembler.on_frame(SHORT_FRAMES[1]) == SHORT_SAMPLE


def test_new_request_aborts_the_reply_in_progress() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    reassembler.on_frame(LONG_FRAMES[0])
    reassembler.on_frame(LONG_FRAMES[1])
    problem = reassembler.on_request(Command.SHORT_DATA)
    assert isinstance(problem, ReplyProblem)
    assert (problem.kind, problem.reply, problem.frames_received) == (
        ProblemKind.ABORTED,
        ReplyKind.LONG,
        2,
    )
    # The new request's reply is collected from scratch.
    assert reassembler.on_frame(SHORT_FRAMES[0]) is None
    assert reassembler.on_frame(SHORT_FRAMES[1]) == SHORT_SAMPLE


def test_request_without_any_reply_is_reported_when_the_next_one_is_sent() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.SHORT_DATA)
    problem = reassembler.on_request(Command.SHORT_DATA)
    assert problem is not None
    assert (problem.kind, problem.frames_received) == (ProblemKind.ABORTED, 0)


def test_bias_aborts_a_reply_and_expects_none() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    problem = reassembler.on_request(Command.BIAS)
    assert problem is not None
    assert problem.kind is ProblemKind.ABORTED
    assert reassembler.pending is None
    assert reassembler.on_request(Command.BIAS) is None


def test_expire_reports_an_incomplete_reply_once() -> None:
    reassembler = Reassembler(BASE)
    assert reassembler.expire() is None
    reassembler.on_request(Command.LONG_DATA)
    reassembler.on_frame(LONG_FRAMES[0])
    problem = reassembler.expire()
    assert problem is not None
    assert (problem.kind, problem.reply, problem.frames_received) == (
        ProblemKind.TIMED_OUT,
        ReplyKind.LONG,
        1,
    )
    assert reassembler.expire() is None


def test_skipped_frame_breaks_the_reply_and_its_rest_is_unsolicited() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    reassembler.on_frame(LONG_FRAMES[0])
    problem = reassembler.on_frame(LONG_FRAMES[2])
    assert isinstance(problem, ReplyProblem)
    assert (problem.kind, problem.frames_received) == (ProblemKind.OUT_OF_ORDER, 1)
    late = reassembler.on_frame(LONG_FRAMES[3])
    assert isinstance(late, ReplyProblem)
    assert (late.kind, late.reply) == (ProblemKind.UNSOLICITED, None)


def test_frame_of_the_other_reply_kind_breaks_the_reply() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    reassembler.on_frame(LONG_FRAMES[0])
    problem = reassembler.on_frame(SHORT_FRAMES[1])
    assert isinstance(problem, ReplyProblem)
    assert problem.kind is ProblemKind.OUT_OF_ORDER


def test_duplicate_frame_breaks_the_reply() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.SHORT_DATA)
    reassembler.on_frame(SHORT_FRAMES[0])
    problem = reassembler.on_frame(SHORT_FRAMES[0])
    assert isinstance(problem, ReplyProblem)
    assert problem.kind is ProblemKind.OUT_OF_ORDER


def test_stale_frame_before_the_reply_begins_leaves_it_pending() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    reassembler.on_frame(LONG_FRAMES[0])
    reassembler.on_request(Command.LONG_DATA)  # aborts; frame 3 of the old reply is in flight
    stale = reassembler.on_frame(LONG_FRAMES[2])
    assert isinstance(stale, ReplyProblem)
    assert (stale.kind, stale.reply, stale.frames_received) == (
        ProblemKind.STALE,
        ReplyKind.LONG,
        0,
    )
    results = [reassembler.on_frame(f) for f in LONG_FRAMES]
    assert results == [None, None, None, LONG_SAMPLE]


def test_short_frame_is_malformed() -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.LONG_DATA)
    problem = reassembler.on_frame(CanFrame(0x101, b"\x00" * 7))
    assert isinstance(problem, ReplyProblem)
    assert (problem.kind, problem.frames_received) == (ProblemKind.MALFORMED, 0)
    assert reassembler.pending is None


def test_reply_frame_without_a_request_is_unsolicited() -> None:
    problem = Reassembler(BASE).on_frame(LONG_FRAMES[0])
    assert isinstance(problem, ReplyProblem)
    assert problem.kind is ProblemKind.UNSOLICITED


@pytest.mark.parametrize("arbitration_id", [BASE, BASE + 7, BASE - 1, 0x200])
def test_frames_outside_the_reply_ids_are_ignored(arbitration_id: int) -> None:
    reassembler = Reassembler(BASE)
    reassembler.on_request(Command.SHORT_DATA)
    assert reassembler.on_frame(CanFrame(arbitration_id, bytes(8))) is None
    assert reassembler.pending is ReplyKind.SHORT


events = st.one_of(frames, st.sampled_from(Command), st.just("expire"))


@DETERMINISTIC
@given(st.lists(events, max_size=30), st.one_of(long_samples, short_samples))
def test_reassembler_survives_any_event_sequence_and_recovers(
    history: list[CanFrame | Command | str], sample: NetFtCanSample
) -> None:
    reassembler = Reassembler(BASE)
    for event in history:
        if isinstance(event, CanFrame):
            result = reassembler.on_frame(event)
            assert result is None or isinstance(result, NetFtCanSample | ReplyProblem)
        elif isinstance(event, Command):
            reassembler.on_request(event)
        else:
            reassembler.expire()
    # Whatever came before, a fresh request and its complete reply give the sample.
    reassembler.on_request(
        Command.LONG_DATA if sample.kind is ReplyKind.LONG else Command.SHORT_DATA
    )
    results = [reassembler.on_frame(f) for f in encode_reply(BASE, sample)]
    assert results[-1] == sample
    assert all(r is None for r in results[:-1])


# --- scaling ---------------------------------------------------------------------------


def test_counts_scale_by_counts_per_unit() -> None:
    wrench = counts_to_wrench((1_000_000, -500_000, 0, 1000, -2000, 3500), 1e6, 1000.0)
    np.testing.assert_array_equal(wrench, [1.0, -0.5, 0.0, 1.0, -2.0, 3.5])


@DETERMINISTIC
@given(
    st.tuples(int32s, int32s, int32s, int32s, int32s, int32s),
    st.floats(1.0, 1e7),
    st.floats(1.0, 1e7),
)
def test_wrench_to_counts_inverts_the_scaling(
    counts: tuple[int, int, int, int, int, int], cpf: float, cpt: float
) -> None:
    assert wrench_to_counts(counts_to_wrench(counts, cpf, cpt), cpf, cpt) == counts


def test_wrench_to_counts_rounds_to_the_nearest_count() -> None:
    counts = wrench_to_counts([0.00149, -0.0016, 2.0, 0.0, 1.2344, -1.2346], 1000.0, 1000.0)
    assert counts == (1, -2, 2000, 0, 1234, -1235)


@pytest.mark.parametrize(("cpf", "cpt"), [(0.0, 1.0), (1.0, -1.0), (float("nan"), 1.0)])
def test_scaling_needs_positive_finite_counts_per_unit(cpf: float, cpt: float) -> None:
    with pytest.raises(ValueError, match="counts_per"):
        counts_to_wrench((0, 0, 0, 0, 0, 0), cpf, cpt)
    with pytest.raises(ValueError, match="counts_per"):
        wrench_to_counts([0.0] * 6, cpf, cpt)


def test_scaling_needs_six_channels() -> None:
    with pytest.raises(ValueError, match="6"):
        counts_to_wrench((0, 0, 0), 1.0, 1.0)
    with pytest.raises(ValueError, match="6"):
        wrench_to_counts([0.0, float("inf"), 0.0, 0.0, 0.0, 0.0], 1.0, 1.0)
