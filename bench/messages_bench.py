"""What ftbridge's messages cost: the generated protobuf classes as the pipeline builds them,
their protobuf bytes and ftbridge's JSON form (``ftbridge.daemon.wire.json_codec``), against
``google.protobuf.json_format`` and, optionally, the hand-written dataclass mirror they
replaced.

The case is the pipeline's hottest message: one ``WrenchSample`` built the way
``Pipeline._publish`` builds it (the wrench row split with ``tolist()``, checked finite,
flags in the schema's order; up to three per force/torque sample) and then encoded to
protobuf bytes (what the recorder and a protobuf subscriber need) or to JSON (``[output]
encoding = "json"``); and the reverse, a payload decoded and checked (replay, monitor,
analysis). Variants:

- ``ftbridge``: :func:`~ftbridge.daemon.wire.messages.encode_protobuf` /
  :func:`~ftbridge.daemon.wire.messages.encode_json` / ``decode_*`` on the generated class;
- ``reused``: one generated message kept and refilled in place for every sample (no option
  for the pipeline, whose recorder queues the message itself to its writer thread);
- ``unchecked``: the generated class's own parse, without ftbridge's checks;
- ``json_format``: ``MessageToJson`` / ``Parse`` with the options closest to ftbridge's JSON
  (field names as in the schema, defaults written, int64 unquoted, no indent), which still
  writes another form (enum names with their prefix, absent fields left out);
- ``mirror`` (with ``--mirror-from REV``): the frozen dataclasses of
  ``daemon/wire/messages.py`` as of git revision ``REV`` (``bb5c9ac``, the last with the
  mirror), loaded from the repository's history into a module of their own.

Method: a seeded batch of ``--batch`` wrenches; every repetition runs every variant of a
group once over the whole batch, in an order rotated per repetition, with the garbage
collector off (as ``timeit`` does); the time per message is the thread CPU time
(``time.thread_time_ns``) of the pass over its size, so that what the scheduler gives the
other processes of a loaded machine is not counted. The table gives, per variant, the median
over ``--repetitions`` of its ratio to the group's baseline *in the same repetition* (the
mirror when loaded, else ``ftbridge``; load from other processes moves all variants of a
repetition alike and cancels), and the median time per message for scale only. Before
timing, every variant's bytes are checked to be equal and every payload to decode back.

Usage: ``python bench/messages_bench.py [--batch N] [--repetitions N] [--mirror-from REV]``
"""

from __future__ import annotations

import argparse
import ast
import gc
import importlib.util
import io
import math
import statistics
import subprocess
import sys
import tempfile
import time
import tokenize
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from google.protobuf import json_format
from google.protobuf.internal import api_implementation

from ftbridge.daemon.wire import json_codec, messages
from ftbridge.daemon.wire.messages import Flag, PoseSource, WrenchSample

REPO = Path(__file__).resolve().parents[1]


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


# --- building -----------------------------------------------------------------------------


def build(x: Inputs) -> WrenchSample:
    """As ``Pipeline._publish`` builds a sample (no sigma, no tool)."""
    fx, fy, fz, tx, ty, tz = x.wrench.tolist()
    if not math.isfinite(fx + fy + fz + tx + ty + tz):
        messages.require_finite("wrench", (fx, fy, fz, tx, ty, tz))
    return WrenchSample(
        seq=x.seq,
        t_ns=x.t_ns,
        utc_ns=x.utc_ns,
        frame="sensor",
        force=(fx, fy, fz),
        torque=(tx, ty, tz),
        pose_source=x.source,
        flags=sorted(x.flags),
        sensor_seq=x.sensor_seq,
        pose_age_ns=x.pose_age_ns,
        sigma_force=(),
        sigma_torque=(),
        tool="",
    )


class Refill:
    """One generated message cleared and refilled in place for every sample."""

    def __init__(self) -> None:
        self.message = WrenchSample()

    def __call__(self, x: Inputs) -> WrenchSample:
        m = self.message
        m.Clear()
        fx, fy, fz, tx, ty, tz = x.wrench.tolist()
        m.seq, m.t_ns, m.utc_ns, m.frame = x.seq, x.t_ns, x.utc_ns, "sensor"
        m.force.extend((fx, fy, fz))
        m.torque.extend((tx, ty, tz))
        m.pose_source = x.source
        m.flags.extend(sorted(x.flags))
        m.sensor_seq = x.sensor_seq
        if x.pose_age_ns is not None:
            m.pose_age_ns = x.pose_age_ns
        return m


def to_json_format(m: WrenchSample) -> bytes:
    text: str = json_format.MessageToJson(
        m,
        preserving_proto_field_name=True,
        indent=None,
        always_print_fields_with_no_presence=True,
        unquote_int64_if_possible=True,
    )
    return text.encode()


def parse_json_format(data: bytes) -> WrenchSample:
    message = WrenchSample()
    json_format.Parse(data, message)
    return message


# --- the mirror, from the repository's history -------------------------------------------


def load_mirror(revision: str) -> ModuleType:
    """``daemon/wire/messages.py`` as of ``revision``, imported as a module of its own (it
    imports only what the package still has: the generated classes, the drivers' types)."""
    source = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{revision}:daemon/wire/messages.py"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.mkdtemp(prefix="ftbridge-mirror-")) / "ftbridge_mirror_messages.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[path.stem] = module  # dataclasses resolve their annotations through it
    spec.loader.exec_module(module)
    return module


def mirror_variants(mirror: ModuleType) -> dict[str, Callable[[Inputs], Any]]:
    flag_of = {int(f): getattr(mirror.Flag, f.name) for f in Flag if f != Flag.UNSPECIFIED}
    source_of = {int(s): getattr(mirror.PoseSource, s.name) for s in PoseSource}

    def build_mirror(x: Inputs) -> Any:
        fx, fy, fz, tx, ty, tz = x.wrench.tolist()
        return mirror.WrenchSample(
            x.seq,
            x.t_ns,
            x.utc_ns,
            "sensor",
            (fx, fy, fz),
            (tx, ty, tz),
            source_of[x.source],
            frozenset(flag_of[f] for f in x.flags),
            x.sensor_seq,
            x.pose_age_ns,
        )

    return {
        "build": build_mirror,
        "protobuf": lambda x: mirror.encode_protobuf(build_mirror(x)),
        "json": lambda x: mirror.encode_json(build_mirror(x)),
    }


# --- the groups timed ---------------------------------------------------------------------

Variant = Callable[[Inputs], object]


def groups(batch: Sequence[Inputs], mirror: ModuleType | None) -> dict[str, dict[str, Variant]]:
    refill = Refill()
    proto = {x.seq: build(x).SerializeToString() for x in batch}
    text = {x.seq: messages.encode_json(build(x)) for x in batch}
    text_pb = {x.seq: to_json_format(build(x)) for x in batch}
    decoded = WrenchSample()

    def parse_into(data: bytes) -> WrenchSample:
        decoded.ParseFromString(data)
        return decoded

    found: dict[str, dict[str, Variant]] = {
        "build + protobuf bytes": {
            "ftbridge": lambda x: messages.encode_protobuf(build(x)),
            "reused": lambda x: refill(x).SerializeToString(),
        },
        "build + JSON": {
            "ftbridge": lambda x: messages.encode_json(build(x)),
            "json_format": lambda x: to_json_format(build(x)),
        },
        "decode protobuf bytes": {
            "ftbridge": lambda x: messages.decode_protobuf(WrenchSample, proto[x.seq]),
            "unchecked": lambda x: WrenchSample.FromString(proto[x.seq]),
            "unchecked, reused": lambda x: parse_into(proto[x.seq]),
        },
        "decode JSON": {
            "ftbridge": lambda x: messages.decode_json(WrenchSample, text[x.seq]),
            "json_format": lambda x: parse_json_format(text_pb[x.seq]),
        },
    }
    if mirror is not None:
        old = mirror_variants(mirror)
        found["build + protobuf bytes"]["mirror"] = old["protobuf"]
        found["build + JSON"]["mirror"] = old["json"]
        found["decode protobuf bytes"]["mirror"] = lambda x: mirror.decode_protobuf(
            mirror.WrenchSample, proto[x.seq]
        )
        found["decode JSON"]["mirror"] = lambda x: mirror.decode_json(
            mirror.WrenchSample, text[x.seq]
        )
    return found


def check(batch: Sequence[Inputs], mirror: ModuleType | None) -> None:
    """Every variant says the same thing: equal bytes, payloads that decode back."""
    refill = Refill()
    for x in batch:
        sample = build(x)
        data = messages.encode_protobuf(sample)
        text = messages.encode_json(sample)
        assert refill(x).SerializeToString() == data
        assert messages.decode_protobuf(WrenchSample, data) == sample
        assert messages.decode_json(WrenchSample, text) == sample
        assert parse_json_format(to_json_format(sample)) == sample
        if mirror is not None:
            old = mirror_variants(mirror)
            assert old["protobuf"](x) == data
            assert old["json"](x) == text
            assert mirror.decode_protobuf(mirror.WrenchSample, data) == old["build"](x)
            assert mirror.decode_json(mirror.WrenchSample, text) == old["build"](x)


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
    """Per variant: (median ratio to the baseline within a repetition, median ns/message)."""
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
    base = times["mirror" if "mirror" in times else "ftbridge"]
    return {
        name: (
            statistics.median(t / b for t, b in zip(times[name], base, strict=True)),
            statistics.median(times[name]),
        )
        for name in names
    }


def code_lines(source: str) -> int:
    """Lines holding code: not blank, not only a comment, not a docstring."""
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
    return len(lines)


#: The last revision with the hand-written mirror (``--mirror-from``'s usual value).
MIRROR_REVISION = "bb5c9ac"


def run(batch_size: int, repetitions: int, mirror_from: str | None) -> dict[str, Any]:
    """Every case and variant: ``{"cases": {case: {variant: {"ratio", "us"}}}, ...}``, the
    baseline's name, the backend and what was run (for ``bench/run_all.py``)."""
    mirror = load_mirror(mirror_from) if mirror_from else None
    batch = make_batch(batch_size)
    check(batch, mirror)
    cases = {
        case: {
            name: {"ratio": ratio, "us": ns / 1000}
            for name, (ratio, ns) in measure(group, batch, repetitions).items()
        }
        for case, group in groups(batch, mirror).items()
    }
    wire = {m.__name__.rsplit(".", 1)[1]: Path(m.__file__ or "") for m in (messages, json_codec)}
    lines = {name: code_lines(path.read_text()) for name, path in wire.items()}
    if mirror is not None:
        lines["mirror"] = code_lines(Path(mirror.__file__ or "").read_text())
    return {
        "cases": cases,
        "baseline": "mirror" if mirror is not None else "ftbridge",
        "backend": api_implementation.Type(),
        "batch": batch_size,
        "repetitions": repetitions,
        "mirror_from": mirror_from,
        "code_lines": lines,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    parser.add_argument("--batch", type=int, default=500, help="messages per timed pass")
    parser.add_argument("--repetitions", type=int, default=41, help="timed passes per variant")
    parser.add_argument(
        "--mirror-from",
        metavar="REV",
        help=f"git revision whose dataclass mirror to compare ({MIRROR_REVISION}: the last)",
    )
    args = parser.parse_args()
    result = run(args.batch, args.repetitions, args.mirror_from)
    base = result["baseline"]
    print(
        f"protobuf {result['backend']} backend; batch {args.batch}, "
        f"{args.repetitions} repetitions; ratio = median of (variant / {base}) per repetition"
    )
    print()
    print(f"| case | variant | ratio to {base} | median CPU us/message |")
    print("| --- | --- | ---: | ---: |")
    for case, variants in result["cases"].items():
        for name, v in variants.items():
            print(f"| {case} | {name} | {v['ratio']:.2f} | {v['us']:.2f} |")
    print()
    sample = build(make_batch(2)[1])
    print(
        f"Payload sizes of one sample: protobuf {len(messages.encode_protobuf(sample))} B; "
        f"JSON {len(messages.encode_json(sample))} B, json_format {len(to_json_format(sample))} B"
    )
    print(f"  ftbridge JSON:    {messages.encode_json(sample).decode()}")
    print(f"  json_format JSON: {to_json_format(sample).decode()}")
    print()
    counts = ", ".join(f"{name} {n}" for name, n in result["code_lines"].items())
    print(f"Code lines (no blanks, comments, docstrings): {counts}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
