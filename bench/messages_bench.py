"""What the hand-written message mirror (``ftbridge.daemon.wire.messages``) costs against the
generated protobuf classes (``ftbridge.daemon.wire.ftbridge_pb2``) and ``json_format``.

The case is the pipeline's hottest message: one :class:`WrenchSample` built the way
``Pipeline._publish`` builds it (the wrench row split with ``tolist()``, up to three per
force/torque sample) and then encoded to protobuf bytes (what the recorder and a protobuf
subscriber need) or to JSON (``[output] encoding = "json"``); and the reverse, a payload
decoded (replay, monitor, analysis). Variants:

- ``mirror``: the frozen dataclass and :func:`~ftbridge.daemon.wire.messages.encode_protobuf` /
  :func:`~ftbridge.daemon.wire.messages.encode_json`, as today;
- ``generated``: ``ftbridge_pb2.WrenchSample(...)`` built directly, ``SerializeToString``,
  ``json_format.MessageToJson`` (with the options that come closest to today's JSON:
  field names as in the schema, defaults written, int64 unquoted, no indent) and
  ``json_format.MessageToDict`` + ``json.dumps``;
- ``reused``: one generated message kept and refilled in place for every sample;
- ``direct``: the dataclass kept, but encoded by a constructor call or a JSON object
  written out for this one type instead of the generic per-field walk (what a specialised
  mirror would cost);
- ``generated + direct JSON`` / ``generated from direct JSON``: the generated class with
  today's JSON form written out for this type (what a migration that keeps the JSON
  interface would need, for every message).

Method: a seeded batch of ``--batch`` wrenches; every repetition runs every variant of a
group once over the whole batch, in an order rotated per repetition, with the garbage
collector off (as ``timeit`` does); the time per message is the thread CPU time
(``time.thread_time_ns``) of the pass over its size, so that what the scheduler gives the
other processes of a loaded machine is not counted. The table gives, per variant, the median over
``--repetitions`` of its ratio to ``mirror`` *in the same repetition* (so load from other
processes, which moves all variants of a repetition alike, cancels), and the median time
per message for scale only. Before timing, the variants' protobuf bytes are checked to be
equal and every payload to decode back to the sample.

It also counts the hand-written lines of ``daemon/wire/messages.py`` (code lines: no blanks,
comments or docstrings) by role.

Usage: ``python bench/messages_bench.py [--batch N] [--repetitions N]``
"""

from __future__ import annotations

import argparse
import ast
import gc
import io
import json
import statistics
import time
import tokenize
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import cast

import numpy as np
from google.protobuf import json_format
from google.protobuf.internal import api_implementation
from google.protobuf.message import Message

from ftbridge.daemon.wire import ftbridge_pb2 as pb
from ftbridge.daemon.wire import messages
from ftbridge.daemon.wire.messages import Flag, PoseSource, WrenchSample

MESSAGES_PY = Path(messages.__file__)


@dataclass(frozen=True, slots=True)
class Inputs:
    """What ``Pipeline._publish`` has in hand for one sample."""

    seq: int
    t_ns: int
    utc_ns: int
    wrench: np.ndarray
    source: PoseSource
    flags: frozenset[Flag]
    sensor_seq: int
    pose_age_ns: int | None


def make_batch(size: int, seed: int = 7) -> list[Inputs]:
    """A batch like a tracker-posed stream: mostly interpolated poses, a few extrapolated."""
    rng = np.random.default_rng(seed)
    wrenches = rng.normal(0.0, [20, 20, 40, 2, 2, 1], size=(size, 6))
    t0 = 1_000_000_000_000
    batch = []
    for i in range(size):
        extrapolated = i % 7 == 0
        batch.append(
            Inputs(
                seq=i + 1,
                t_ns=t0 + i * 142_857,
                utc_ns=1_766_000_000_000_000_000 + i * 142_857,
                wrench=wrenches[i],
                source=PoseSource.TRACKER,
                flags=frozenset({Flag.POSE_EXTRAPOLATED}) if extrapolated else frozenset(),
                sensor_seq=(4_000_000_000 + i * 4) % 2**32,
                pose_age_ns=1_500_000 if extrapolated else 0,
            )
        )
    return batch


# The schema's numbers, by the generated module's names for them.
_SOURCE: dict[PoseSource, int] = {s: getattr(pb, f"POSE_SOURCE_{s.name}") for s in PoseSource}
_FLAG: dict[Flag, int] = {f: getattr(pb, f"FLAG_{f.name}") for f in Flag}


# --- building -----------------------------------------------------------------------------


def build_mirror(x: Inputs) -> WrenchSample:
    fx, fy, fz, tx, ty, tz = x.wrench.tolist()
    return WrenchSample(
        x.seq,
        x.t_ns,
        x.utc_ns,
        "sensor",
        (fx, fy, fz),
        (tx, ty, tz),
        x.source,
        x.flags,
        x.sensor_seq,
        x.pose_age_ns,
    )


def pb_flags(flags: frozenset[Flag]) -> list[int]:
    """The flags as the generated class holds them (a migrated pipeline would set these
    numbers directly; the conversion is part of what it would do per sample)."""
    return [_FLAG[f] for f in Flag if f in flags] if flags else []


def build_generated(x: Inputs) -> pb.WrenchSample:
    fx, fy, fz, tx, ty, tz = x.wrench.tolist()
    return pb.WrenchSample(
        seq=x.seq,
        t_ns=x.t_ns,
        utc_ns=x.utc_ns,
        frame="sensor",
        force=(fx, fy, fz),
        torque=(tx, ty, tz),
        pose_source=_SOURCE[x.source],
        flags=pb_flags(x.flags),
        sensor_seq=x.sensor_seq,
        pose_age_ns=x.pose_age_ns,
    )


class Refill:
    """One generated message cleared and refilled in place for every sample."""

    def __init__(self) -> None:
        self.message = pb.WrenchSample()

    def __call__(self, x: Inputs) -> pb.WrenchSample:
        m = self.message
        m.Clear()
        fx, fy, fz, tx, ty, tz = x.wrench.tolist()
        m.seq, m.t_ns, m.utc_ns, m.frame = x.seq, x.t_ns, x.utc_ns, "sensor"
        m.force.extend((fx, fy, fz))
        m.torque.extend((tx, ty, tz))
        m.pose_source = _SOURCE[x.source]
        m.flags.extend(pb_flags(x.flags))
        m.sensor_seq = x.sensor_seq
        if x.pose_age_ns is not None:
            m.pose_age_ns = x.pose_age_ns
        return m


def direct_pb(s: WrenchSample) -> pb.WrenchSample:
    """The dataclass to the generated class, written out for this type."""
    return pb.WrenchSample(
        seq=s.seq,
        t_ns=s.t_ns,
        utc_ns=s.utc_ns,
        frame=s.frame,
        force=s.force,
        torque=s.torque,
        pose_source=_SOURCE[s.pose_source],
        flags=pb_flags(s.flags),
        sensor_seq=s.sensor_seq,
        pose_age_ns=s.pose_age_ns,
    )


def direct_json(s: WrenchSample) -> bytes:
    """The dataclass to today's JSON, written out for this type."""
    obj = {
        "seq": s.seq,
        "t_ns": s.t_ns,
        "utc_ns": s.utc_ns,
        "frame": s.frame,
        "force": list(s.force),
        "torque": list(s.torque),
        "pose_source": s.pose_source.value,
        "flags": [f.value for f in Flag if f in s.flags] if s.flags else [],
        "sensor_seq": s.sensor_seq,
        "pose_age_ns": s.pose_age_ns,
    }
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


_SOURCE_NAMES = {number: s.value for s, number in _SOURCE.items()}
_FLAG_NAMES = {number: f.value for f, number in _FLAG.items()}
_SOURCE_NUMBERS = {s.value: number for s, number in _SOURCE.items()}
_FLAG_NUMBERS = {f.value: number for f, number in _FLAG.items()}


def generated_json(m: pb.WrenchSample) -> bytes:
    """The generated message to today's JSON, written out for this type."""
    obj = {
        "seq": m.seq,
        "t_ns": m.t_ns,
        "utc_ns": m.utc_ns,
        "frame": m.frame,
        "force": list(m.force),
        "torque": list(m.torque),
        "pose_source": _SOURCE_NAMES[m.pose_source],
        "flags": [_FLAG_NAMES[f] for f in m.flags],
        "sensor_seq": m.sensor_seq,
        "pose_age_ns": m.pose_age_ns if m.HasField("pose_age_ns") else None,
    }
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def generated_from_json(data: bytes) -> pb.WrenchSample:
    """Today's JSON to the generated message, written out for this type (the generated
    class checks types and ranges; finiteness is not checked)."""
    obj = json.loads(data)
    return pb.WrenchSample(
        seq=obj["seq"],
        t_ns=obj["t_ns"],
        utc_ns=obj["utc_ns"],
        frame=obj["frame"],
        force=obj["force"],
        torque=obj["torque"],
        pose_source=_SOURCE_NUMBERS[obj["pose_source"]],
        flags=[_FLAG_NUMBERS[f] for f in obj.get("flags", ())],
        sensor_seq=obj.get("sensor_seq", 0),
        pose_age_ns=obj.get("pose_age_ns"),
    )


def to_json_format(m: pb.WrenchSample) -> bytes:
    text: str = json_format.MessageToJson(
        cast(Message, m),
        preserving_proto_field_name=True,
        indent=None,
        always_print_fields_with_no_presence=True,
        unquote_int64_if_possible=True,
    )
    return text.encode()


def parse_json_format(data: bytes) -> pb.WrenchSample:
    return cast(pb.WrenchSample, json_format.Parse(data, cast(Message, pb.WrenchSample())))


def parse(data: bytes, message: pb.WrenchSample | None = None) -> pb.WrenchSample:
    """The generated class's parse (``FromString``, or into a message kept for reuse)."""
    message = pb.WrenchSample() if message is None else message
    message.ParseFromString(data)
    return message


def to_dict_dumps(m: pb.WrenchSample) -> bytes:
    obj = json_format.MessageToDict(
        cast(Message, m),
        preserving_proto_field_name=True,
        always_print_fields_with_no_presence=True,
        unquote_int64_if_possible=True,
    )
    return json.dumps(obj, separators=(",", ":")).encode()


# --- the groups timed ---------------------------------------------------------------------

Variant = Callable[[Inputs], object]


def encode_groups(batch: Sequence[Inputs]) -> dict[str, dict[str, Variant]]:
    refill = Refill()
    proto = {x.seq: messages.encode_protobuf(build_mirror(x)) for x in batch}
    text = {x.seq: messages.encode_json(build_mirror(x)) for x in batch}
    text_pb = {x.seq: to_json_format(build_generated(x)) for x in batch}
    decoded = pb.WrenchSample()
    return {
        "build": {
            "mirror": build_mirror,
            "generated": build_generated,
            "reused": refill,
        },
        "build + protobuf bytes": {
            "mirror": lambda x: messages.encode_protobuf(build_mirror(x)),
            "generated": lambda x: build_generated(x).SerializeToString(),
            "reused": lambda x: refill(x).SerializeToString(),
            "direct": lambda x: direct_pb(build_mirror(x)).SerializeToString(),
        },
        "build + JSON": {
            "mirror": lambda x: messages.encode_json(build_mirror(x)),
            "generated (MessageToJson)": lambda x: to_json_format(build_generated(x)),
            "generated (MessageToDict + json.dumps)": lambda x: to_dict_dumps(build_generated(x)),
            "reused (MessageToJson)": lambda x: to_json_format(refill(x)),
            "direct": lambda x: direct_json(build_mirror(x)),
            "generated + direct JSON": lambda x: generated_json(build_generated(x)),
        },
        "decode protobuf bytes": {
            "mirror": lambda x: messages.decode_protobuf(WrenchSample, proto[x.seq]),
            "generated": lambda x: parse(proto[x.seq]),
            "reused": lambda x: parse(proto[x.seq], decoded),
        },
        "decode JSON": {
            "mirror": lambda x: messages.decode_json(WrenchSample, text[x.seq]),
            "generated (Parse)": lambda x: parse_json_format(text_pb[x.seq]),
            "generated from direct JSON": lambda x: generated_from_json(text[x.seq]),
        },
    }


def check(batch: Sequence[Inputs]) -> None:
    """Every variant says the same thing: equal protobuf bytes, payloads that decode back."""
    refill = Refill()
    for x in batch:
        sample = build_mirror(x)
        data = messages.encode_protobuf(sample)
        assert build_generated(x).SerializeToString() == data
        assert refill(x).SerializeToString() == data
        assert direct_pb(sample).SerializeToString() == data
        assert messages.decode_protobuf(WrenchSample, data) == sample
        assert direct_json(sample) == messages.encode_json(sample)
        assert generated_json(build_generated(x)) == messages.encode_json(sample)
        assert generated_from_json(messages.encode_json(sample)).SerializeToString() == data
        assert messages.decode_json(WrenchSample, messages.encode_json(sample)) == sample
        assert parse(data).SerializeToString() == data
        assert parse_json_format(to_json_format(build_generated(x))).SerializeToString() == data
        assert parse_json_format(to_dict_dumps(build_generated(x))).SerializeToString() == data


def time_batch(variant: Variant, batch: Sequence[Inputs]) -> float:
    """CPU ns per message over one pass of ``batch`` (this thread's CPU time: the time the
    scheduler gives other processes is not counted)."""
    start = time.thread_time_ns()
    for x in batch:
        variant(x)
    return (time.thread_time_ns() - start) / len(batch)


def measure(
    group: dict[str, Variant], batch: Sequence[Inputs], repetitions: int
) -> dict[str, tuple[float, float]]:
    """Per variant: (median ratio to ``mirror`` within a repetition, median ns/message)."""
    names = list(group)
    times: dict[str, list[float]] = {name: [] for name in names}
    for variant in group.values():  # warm caches and the per-type plans once
        time_batch(variant, batch[:50])
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for r in range(repetitions):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                times[name].append(time_batch(group[name], batch))
    finally:
        if gc_was_enabled:
            gc.enable()
    base = times["mirror"]
    return {
        name: (
            statistics.median(t / b for t, b in zip(times[name], base, strict=True)),
            statistics.median(times[name]),
        )
        for name in names
    }


# --- the mirror's size --------------------------------------------------------------------

#: Roles of the top-level definitions of daemon/wire/messages.py.
_ROLES = {
    "message dataclasses and their validation": (
        "WrenchSample SensorPose StreamStatus RecorderStatus PipelineCounts Status "
        "ForceTorqueInput TrackerInput RobotInput Message MessageT MESSAGE_TYPES "
        "_check_vector _check_int _check_time _check_unsigned _check_finite "
        "_INT64_MIN _INT64_MAX _UINT32_MAX _UINT64_MAX _INT32_MIN _INT32_MAX"
    ),
    "enums mirrored from the schema": "PoseSource Flag _ENUM_NUMBERS _ENUM_MEMBERS",
    "the generic protobuf / JSON walk": (
        "_SCALAR _ENUM _VECTOR _FLAGS _MESSAGE _MESSAGES _Field _PLANS _fields _plan _ordered "
        "_enum_member _pb_encoder _PB_ENCODERS _pb_converter _from_pb _to_json _json_scalar "
        "_json_enum _json_list _from_json"
    ),
    "builders from the drivers' samples": "force_torque_input tracker_input robot_input",
}


def _names(node: ast.stmt) -> list[str]:
    if isinstance(node, ast.FunctionDef | ast.ClassDef):
        return [node.name]
    targets: list[ast.expr] = []
    if isinstance(node, ast.Assign):
        targets = node.targets
    elif isinstance(node, ast.AnnAssign):
        targets = [node.target]
    return [t.id for t in targets if isinstance(t, ast.Name)]


def code_lines(source: str) -> set[int]:
    """Line numbers holding code: not blank, not only a comment, not a docstring."""
    lines: set[int] = set()
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT}
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in skip and token.type != tokenize.ENDMARKER:
            lines.update(range(token.start[0], token.end[0] + 1))
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef) and node.body:
            first = node.body[0]
            docstring = (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            )
            if docstring:
                lines.difference_update(range(first.lineno, (first.end_lineno or 0) + 1))
    return lines


def mirror_size(path: Path = MESSAGES_PY) -> dict[str, int]:
    """Code lines of ``daemon/wire/messages.py`` by role (the rest: imports, the public
    encode/decode functions and schema helpers, which any design keeps in some form)."""
    source = path.read_text()
    code = code_lines(source)
    role_of = {name: role for role, names in _ROLES.items() for name in names.split()}
    counts = dict.fromkeys([*_ROLES, "imports, public encode/decode, schema helpers"], 0)
    counted: set[int] = set()
    for node in ast.parse(source).body:
        decorators = getattr(node, "decorator_list", [])
        start = min([node.lineno, *(d.lineno for d in decorators)])
        span = {n for n in range(start, (node.end_lineno or node.lineno) + 1) if n in code}
        roles = {role_of.get(name) for name in _names(node)}
        role = roles.pop() if len(roles) == 1 else None
        counts[role or "imports, public encode/decode, schema helpers"] += len(span)
        counted |= span
    counts["total"] = len(code)
    assert counted == code, "every code line belongs to a top-level statement"
    return counts


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--batch", type=int, default=500, help="messages per timed pass")
    parser.add_argument("--repetitions", type=int, default=41, help="timed passes per variant")
    args = parser.parse_args()
    batch = make_batch(args.batch)
    check(batch)
    print(
        f"protobuf {api_implementation.Type()} backend; batch {args.batch}, "
        f"{args.repetitions} repetitions; ratio = median of (variant / mirror) per repetition"
    )
    print()
    print("| case | variant | ratio to mirror | median CPU us/message |")
    print("| --- | --- | ---: | ---: |")
    for case, group in encode_groups(batch).items():
        for name, (ratio, ns) in measure(group, batch, args.repetitions).items():
            print(f"| {case} | {name} | {ratio:.2f} | {ns / 1000:.2f} |")
    print()
    print("Payload sizes of one sample: ", end="")
    sample = build_mirror(batch[1])
    generated = build_generated(batch[1])
    print(
        f"protobuf {len(messages.encode_protobuf(sample))} B; JSON mirror "
        f"{len(messages.encode_json(sample))} B, json_format {len(to_json_format(generated))} B"
    )
    print(f"  mirror JSON:      {messages.encode_json(sample).decode()}")
    print(f"  json_format JSON: {to_json_format(generated).decode()}")
    print()
    print(f"Code lines of {MESSAGES_PY.name} (no blanks, comments, docstrings):")
    for role, count in mirror_size().items():
        print(f"  {role}: {count}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
