"""Regenerate the committed protobuf modules from the schemas in ``proto/``.

Usage, from the repository root, with grpcio-tools installed::

    python tools/gen_proto.py            # rewrite the generated files
    python tools/gen_proto.py --check    # exit 1 and name the files that are stale

Each schema gives two files in its package folder:

- ``<name>_pb2.py``: protoc's Python output, verbatim below a short header. protoc is the
  one bundled with grpcio-tools; its gencode version must not be newer than the protobuf
  runtime the package requires (the module checks that when it is imported).
- ``<name>_pb2.pyi``: a stub rendered here from the schema's ``FileDescriptorProto``, so that
  the package type-checks under ``mypy --strict`` without protobuf's untyped internals; its
  messages derive from ``google.protobuf.message.Message``, so protobuf's own API (the
  descriptors, ``json_format``) type-checks on them too.

A schema may also name an enums module (``ftbridge_enums.py``): its top-level enums as
``enum.IntEnum`` classes, each member the schema's number under the schema's name without the
enum's prefix (``Flag.POSE_STALE == FLAG_POSE_STALE``), for code that names enum values.

A schema is compiled under the path of its Python module (``ftbridge/drivers/egm.proto``), so
the generated classes report their real module and the file name registered in protobuf's
default descriptor pool cannot collide with another distribution's ``egm.proto``. Both
headers record the SHA-256 of the schema text, so a test without protoc still notices a
schema edited without regenerating.
"""

from __future__ import annotations

import argparse
import hashlib
import re
import shutil
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Schema:
    """One ``.proto`` file and the package module generated from it.

    Attributes
    ----------
    proto : Path
        The schema, relative to the repository root.
    package_dir : Path
        The folder, relative to the repository root, that holds the package of ``module``.
    module : str
        Dotted import name of the generated module, ending in ``_pb2``.
    enums_module : str or None
        Dotted import name of the enums module to generate beside it, if any.
    """

    proto: Path
    package_dir: Path
    module: str
    enums_module: str | None = None

    @property
    def compiled_name(self) -> str:
        """The schema's path as protoc sees it: the module's package path plus the file name."""
        return "/".join([*self.module.split(".")[:-1], self.proto.name])

    @property
    def module_path(self) -> Path:
        return self.package_dir / f"{self.module.rsplit('.', 1)[1]}.py"

    @property
    def stub_path(self) -> Path:
        return self.module_path.with_suffix(".pyi")

    @property
    def enums_path(self) -> Path | None:
        if self.enums_module is None:
            return None
        return self.package_dir / f"{self.enums_module.rsplit('.', 1)[1]}.py"


SCHEMAS = (
    Schema(
        proto=Path("proto/egm.proto"),
        package_dir=Path("drivers"),
        module="ftbridge.drivers.egm_pb2",
    ),
    Schema(
        proto=Path("proto/ftbridge.proto"),
        package_dir=Path("daemon/wire"),
        module="ftbridge.daemon.wire.ftbridge_pb2",
        enums_module="ftbridge.daemon.wire.ftbridge_enums",
    ),
)

# FieldDescriptorProto.Type -> Python type of the field's values (descriptor.proto numbering).
_SCALAR_TYPES = {
    1: "float",  # double
    2: "float",  # float
    3: "int",  # int64
    4: "int",  # uint64
    5: "int",  # int32
    6: "int",  # fixed64
    7: "int",  # fixed32
    8: "bool",
    9: "str",  # string
    12: "bytes",
    13: "int",  # uint32
    14: "int",  # enum: a closed set of ints at run time
    15: "int",  # sfixed32
    16: "int",  # sfixed64
    17: "int",  # sint32
    18: "int",  # sint64
}
_TYPING_NAMES = ("ClassVar", "Literal", "Protocol", "TypeVar")
_TYPE_GROUP = 10
_TYPE_MESSAGE = 11
_LABEL_REPEATED = 3

_STUB_PRELUDE = """\
from collections.abc import Iterable, Iterator
{typing_import}

from google.protobuf.message import Message as _Message

_T = TypeVar("_T")
_T_co = TypeVar("_T_co", covariant=True)

class _FileDescriptor(Protocol):
    @property
    def name(self) -> str: ...
    @property
    def serialized_pb(self) -> bytes: ...

class _RepeatedScalar(Protocol[_T]):
    def __len__(self) -> int: ...
    def __iter__(self) -> Iterator[_T]: ...
    def __getitem__(self, index: int, /) -> _T: ...
    def append(self, value: _T, /) -> None: ...
    def extend(self, values: Iterable[_T], /) -> None: ...

class _RepeatedComposite(Protocol[_T_co]):
    def __len__(self) -> int: ...
    def __iter__(self) -> Iterator[_T_co]: ...
    def __getitem__(self, index: int, /) -> _T_co: ...
    def add(self) -> _T_co: ...

DESCRIPTOR: _FileDescriptor
"""


def schema_digest(proto_text: bytes) -> str:
    """SHA-256 (hex) of a schema's bytes, as recorded in the generated headers."""
    return hashlib.sha256(proto_text).hexdigest()


def header(schema: Schema, digest: str) -> str:
    """The comment lines that open both generated files."""
    return (
        f"# Generated by tools/gen_proto.py from {schema.proto.as_posix()}. DO NOT EDIT.\n"
        f"# schema sha256: {digest}\n"
    )


def compile_schema(schema: Schema, root: Path = REPO_ROOT) -> tuple[str, bytes]:
    """Run protoc on one schema.

    Returns
    -------
    module_text : str
        protoc's Python module, unchanged.
    file_descriptor : bytes
        The serialized ``FileDescriptorProto`` of the schema.
    """
    from google.protobuf import descriptor_pb2
    from grpc_tools import protoc

    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        source_root, out_dir = tmp / "src", tmp / "out"
        source = source_root / schema.compiled_name
        source.parent.mkdir(parents=True)
        out_dir.mkdir()
        shutil.copyfile(root / schema.proto, source)
        descriptor_set_path = tmp / "descriptor_set.pb"
        status = protoc.main(
            [
                "protoc",
                f"--proto_path={source_root}",
                f"--python_out={out_dir}",
                f"--descriptor_set_out={descriptor_set_path}",
                str(source),
            ]
        )
        if status != 0:
            raise RuntimeError(f"protoc failed on {schema.proto} with status {status}")
        module_text = (out_dir / schema.compiled_name).with_name(schema.module_path.name)
        descriptor_set = descriptor_pb2.FileDescriptorSet.FromString(
            descriptor_set_path.read_bytes()
        )
        (file_descriptor,) = descriptor_set.file
        return module_text.read_text(), file_descriptor.SerializeToString()


def render_module(schema: Schema, protoc_text: str, digest: str) -> str:
    """The committed ``_pb2.py``: header, then protoc's text, which is neither linted nor
    reformatted."""
    return header(schema, digest) + "# ruff: noqa\n# fmt: off\n" + protoc_text


def render_stub(schema: Schema, file_descriptor: bytes, digest: str) -> str:
    """Render the ``.pyi`` stub of a generated module from its serialized FileDescriptorProto.

    Messages become classes with typed scalar attributes, read-only properties for message
    and repeated fields, keyword-only constructors and ``HasField`` over the fields that
    track presence; enum values become ``int`` constants, as protobuf exposes them.
    """
    from google.protobuf import descriptor_pb2

    proto = descriptor_pb2.FileDescriptorProto.FromString(file_descriptor)
    if proto.syntax not in ("", "proto2", "proto3"):
        raise NotImplementedError(f"{schema.proto}: syntax {proto.syntax!r} is not supported")
    body = [f"{value.name}: int" for enum in proto.enum_type for value in enum.value]
    for message in proto.message_type:
        body.append("")
        body.extend(_render_message(message, proto.package, proto.syntax == "proto3", ""))
    prelude = _STUB_PRELUDE.rstrip("\n")
    # Import from typing only what the stub uses (a schema without nested enums needs no
    # ClassVar), so the stub passes the linter as generated.
    used = [name for name in _TYPING_NAMES if re.search(rf"\b{name}\b", prelude + "\n".join(body))]
    lines = [
        header(schema, digest).rstrip("\n"),
        "# ruff: noqa: N802 -- method and field names are protobuf's and the schema's",
        f'"""Typed interface of :mod:`{schema.module}`\n(protoc\'s output) for type checkers."""',
        "",
        prelude.format(typing_import=f"from typing import {', '.join(used)}"),
        *body,
    ]
    return "\n".join(lines) + "\n"


def enum_prefix(enum_name: str) -> str:
    """The prefix the style guide puts on an enum's values: its name in upper snake case
    (``TrackerPoseStatus`` -> ``TRACKER_POSE_STATUS_``)."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", enum_name).upper() + "_"


def render_enums(schema: Schema, file_descriptor: bytes, digest: str) -> str:
    """Render the enums module: each top-level enum of the schema as an ``enum.IntEnum``
    whose members are its values under their names without the enum's prefix."""
    from google.protobuf import descriptor_pb2

    proto = descriptor_pb2.FileDescriptorProto.FromString(file_descriptor)
    lines = [
        header(schema, digest).rstrip("\n"),
        f'"""The enums of ``{schema.proto.as_posix()}`` as Python enums.',
        "",
        "Each member's value is the schema's number, its name the schema's without the enum's",
        "prefix (``Flag.POSE_STALE == ftbridge_pb2.FLAG_POSE_STALE``); the members are ints, so",
        'the generated messages take and compare them as they are."""',
        "",
        "import enum",
    ]
    for enum in proto.enum_type:
        prefix = enum_prefix(enum.name)
        lines += ["", "", f"class {enum.name}(enum.IntEnum):"]
        lines.append(f'    """``{proto.package}.{enum.name}``."""')
        lines.append("")
        for value in enum.value:
            member = value.name.removeprefix(prefix)
            if member == value.name or not member.isidentifier() or member[0].isdigit():
                raise NotImplementedError(f"{value.name}: not prefixed with {prefix}")
            lines.append(f"    {member} = {value.number}")
    return "\n".join(lines) + "\n"


def _render_message(message: Any, package: str, proto3: bool, indent: str) -> Iterator[str]:
    # A proto3 ``optional`` field sits alone in a synthetic oneof; only real oneofs are refused.
    real_oneofs = {
        field.oneof_index
        for field in message.field
        if field.HasField("oneof_index") and not field.proto3_optional
    }
    if real_oneofs or message.options.map_entry or message.extension_range:
        raise NotImplementedError(f"{message.name}: oneofs, maps and extensions are not supported")
    inner = indent + "    "
    yield f"{indent}class {message.name}(_Message):"
    for enum in message.enum_type:
        yield from (f"{inner}{value.name}: ClassVar[int]" for value in enum.value)
    for nested in message.nested_type:
        yield from _render_message(nested, f"{package}.{message.name}", proto3, inner)
    arguments = []
    for field in message.field:
        value_type = _value_type(field, package)
        if field.label == _LABEL_REPEATED:
            container = "_RepeatedComposite" if field.type == _TYPE_MESSAGE else "_RepeatedScalar"
            yield f"{inner}@property"
            yield f"{inner}def {field.name}(self) -> {container}[{value_type}]: ..."
            arguments.append(f"{field.name}: Iterable[{value_type}] | None = ...")
        elif field.type == _TYPE_MESSAGE:
            yield f"{inner}@property"
            yield f"{inner}def {field.name}(self) -> {value_type}: ..."
            arguments.append(f"{field.name}: {value_type} | None = ...")
        else:
            yield f"{inner}{field.name}: {value_type}"
            arguments.append(f"{field.name}: {value_type} | None = ...")
    yield from _render_init(arguments, inner)
    present = [
        field.name
        for field in message.field
        if field.label != _LABEL_REPEATED
        and (not proto3 or field.type == _TYPE_MESSAGE or field.proto3_optional)
    ]
    if present:
        names = ", ".join(f'"{name}"' for name in present)
        signature = f"{inner}def HasField(self, field_name: Literal[{names}], /) -> bool: ..."
        if len(signature) <= 100:
            yield signature
        else:
            yield f"{inner}def HasField("
            yield f"{inner}    self,"
            yield f"{inner}    field_name: Literal["
            yield from (f'{inner}        "{name}",' for name in present)
            yield f"{inner}    ],"
            yield f"{inner}    /,"
            yield f"{inner}) -> bool: ..."


def _render_init(arguments: list[str], indent: str) -> Iterator[str]:
    if not arguments:
        yield f"{indent}def __init__(self) -> None: ..."
        return
    one_line = f"{indent}def __init__(self, *, {', '.join(arguments)}) -> None: ..."
    if len(one_line) <= 100:
        yield one_line
        return
    yield f"{indent}def __init__("
    yield f"{indent}    self,"
    yield f"{indent}    *,"
    yield from (f"{indent}    {argument}," for argument in arguments)
    yield f"{indent}) -> None: ..."


def _value_type(field: Any, package: str) -> str:
    if field.type == _TYPE_GROUP:
        raise NotImplementedError(f"{field.name}: groups are not supported")
    if field.type != _TYPE_MESSAGE:
        return _SCALAR_TYPES[field.type]
    # ".ftbridge.egm.Outer.Inner" -> "Outer.Inner": message types of this file only.
    prefix = f".{package}." if package else "."
    if not field.type_name.startswith(prefix):
        raise NotImplementedError(f"{field.name}: type {field.type_name} from another file")
    return str(field.type_name[len(prefix) :])


def generate(schema: Schema, root: Path = REPO_ROOT) -> dict[Path, str]:
    """Compile one schema and return the text of each generated file, keyed by its path
    relative to the repository root."""
    digest = schema_digest((root / schema.proto).read_bytes())
    protoc_text, file_descriptor = compile_schema(schema, root)
    files = {
        schema.module_path: render_module(schema, protoc_text, digest),
        schema.stub_path: render_stub(schema, file_descriptor, digest),
    }
    if schema.enums_path is not None:
        files[schema.enums_path] = render_enums(schema, file_descriptor, digest)
    return files


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="report stale files, write none")
    args = parser.parse_args(argv)
    stale = []
    for schema in SCHEMAS:
        for path, text in generate(schema).items():
            target = REPO_ROOT / path
            if target.exists() and target.read_text() == text:
                continue
            stale.append(path)
            if not args.check:
                target.write_text(text)
    for path in stale:
        print(f"{'stale' if args.check else 'wrote'}: {path}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
