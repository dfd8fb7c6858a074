"""One schema library for the files ftbridge reads: a TOML table into frozen dataclasses.

A file's sections are frozen dataclasses deriving from :class:`Table`; their type hints are
the schema, and pydantic (:class:`pydantic.TypeAdapter`) validates a parsed table against
them. Domain rules (ranges, one field against another) stay in each dataclass's
``__post_init__``, so an object built in code is checked exactly as one read from a file.
Every problem of a table is collected, each as a :class:`Problem` naming its dotted key
(``filter.rate_hz``, ``trajectory.segments[1].move_s``) in the words of the file: "expected
a number, got 'fast'", "unknown key (did you mean 'enabled'?)", not pydantic's own.

The table is validated in pydantic's strict JSON mode because TOML's values are JSON's: an
integer is accepted where a number is expected, a boolean is not a number, a list fills a
fixed-length tuple, a string a path; nothing is coerced from a string.

pydantic is imported on the first validation, not with this module: a command that never
reads a file does not pay for it (:mod:`ftbridge.daemon.cli` imports commands lazily).
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, TypeVar

T = TypeVar("T")

#: Longest ``repr`` of a bad value shown in a message.
SHOWN_CHARS = 60


class Table:
    """Base of a section's dataclass: a key the dataclass has no field for is an error."""

    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid"}


class FiniteTable(Table):
    """Base of a section whose numbers are all finite: NaN and infinity are errors."""

    __pydantic_config__: ClassVar[dict[str, Any]] = {"extra": "forbid", "allow_inf_nan": False}


@dataclass(frozen=True)
class Problem:
    """One fault of a table: its dotted key (empty: the table itself) and what is wrong."""

    key: str
    reason: str

    def __str__(self) -> str:
        return f"{self.key}: {self.reason}" if self.key else self.reason


class SchemaError(ValueError):
    """A table does not fit its schema; :attr:`problems` holds every fault found."""

    def __init__(self, problems: list[Problem]) -> None:
        super().__init__("; ".join(map(str, problems)))
        self.problems = problems


class Unchecked:
    """``Annotated`` metadata of a field the schema passes through unchanged, for its
    ``__post_init__`` to convert and check (an array of a given shape, a pose)."""

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        from pydantic_core import core_schema

        return core_schema.any_schema()


class PathText:
    """``Annotated`` metadata of a :class:`~pathlib.Path` field: a non-empty string in a file
    (an empty one would be the working directory)."""

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        from pydantic_core import core_schema

        text = core_schema.str_schema(min_length=1)
        return core_schema.no_info_after_validator_function(Path, text)


class Choice:
    """``Annotated`` metadata of a union of dataclasses chosen by a key of the table.

    Parameters
    ----------
    key : str
        The key that names the choice (``kind``, ``type``): a ``Literal`` field of each
        dataclass, its name there as default.
    choices : mapping of str to type
        The dataclass of each name.
    default : str, optional
        The choice when the key is absent; None: the key is required.
    """

    def __init__(self, key: str, choices: Mapping[str, type], default: str | None = None) -> None:
        self.key = key
        self.choices = dict(choices)
        self.default = default

    def named(self) -> str:
        """The names, for a message: ``'scripted', 'commanded'``."""
        return ", ".join(map(repr, self.choices))

    def _tag(self, value: Any) -> Any:
        return value.get(self.key, self.default) if isinstance(value, dict) else None

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        from pydantic_core import core_schema

        choices = {name: handler.generate_schema(cls) for name, cls in self.choices.items()}
        return core_schema.tagged_union_schema(choices, discriminator=self._tag)


#: One adapter per type, built on first use (building one costs more than validating).
_ADAPTERS: dict[Any, Any] = {}


def _adapter(tp: Any) -> Any:
    adapter = _ADAPTERS.get(tp)
    if adapter is None:
        from pydantic import TypeAdapter

        adapter = _ADAPTERS[tp] = TypeAdapter(tp)
    return adapter


def _jsonable(value: Any) -> Any:
    """A value JSON lacks (an array built in code, a TOML date), for the schema to judge."""
    tolist = getattr(value, "tolist", None)
    return tolist() if callable(tolist) else str(value)


def validate(tp: type[T], value: Any) -> T:
    """``value`` (a parsed TOML table or value) as the type ``tp``, checked whole.

    Raises
    ------
    SchemaError
        With every problem found, each naming its key relative to ``value``.
    """
    from pydantic import ValidationError

    adapter = _adapter(tp)
    try:
        result: T = adapter.validate_json(json.dumps(value, default=_jsonable), strict=True)
    except ValidationError as err:
        raise SchemaError([_problem(tp, e) for e in err.errors(include_url=False)]) from None
    return result


# --------------------------------------------------------------------------------------------
# pydantic's errors in the file's words
# --------------------------------------------------------------------------------------------


def join(prefix: str, key: str) -> str:
    """``prefix`` and the relative ``key`` as one dotted key (``a`` + ``[1]`` -> ``a[1]``)."""
    if not prefix or not key:
        return prefix or key
    return f"{prefix}{key}" if key.startswith("[") else f"{prefix}.{key}"


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= SHOWN_CHARS else text[: SHOWN_CHARS - 3] + "..."


def _unwrap(tp: Any) -> tuple[Any, Choice | None]:
    """``tp`` without ``Annotated`` and ``| None``, and its :class:`Choice` if it has one."""
    choice = None
    while True:
        if typing.get_origin(tp) is typing.Annotated:
            choice = next((m for m in tp.__metadata__ if isinstance(m, Choice)), choice)
            tp = typing.get_args(tp)[0]
        elif typing.get_origin(tp) in (typing.Union, types.UnionType) and choice is None:
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            if len(args) != 1:
                return tp, None
            tp = args[0]
        else:
            return tp, choice


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _walk(tp: Any, loc: tuple[int | str, ...]) -> tuple[str, Any]:
    """The dotted key of pydantic's location ``loc`` in ``tp``, and the type found there
    (None where the schema has nothing). A :class:`Choice`'s name in ``loc`` is no key."""
    key = ""
    for item in loc:
        tp, choice = _unwrap(tp)
        if choice is not None and item in choice.choices:
            tp = choice.choices[str(item)]
            continue
        if isinstance(item, int):
            key = f"{key}[{item}]"
            args = typing.get_args(tp) if typing.get_origin(tp) is tuple else ()
            variadic = len(args) == 2 and args[1] is Ellipsis
            tp = args[0] if variadic else (args[item] if item < len(args) else None)
            continue
        key = join(key, item)
        tp = _hints(tp).get(item) if _is_class(tp) else None
    return key, tp


def _is_class(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) and isinstance(tp, type)


def _required(f: dataclasses.Field[Any]) -> bool:
    no_default = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    return f.init and no_default


def _list_of(tp: Any) -> str:
    args = typing.get_args(tp) if typing.get_origin(tp) is tuple else ()
    if len(args) == 2 and args[1] is Ellipsis:
        item, choice = _unwrap(args[0])
        tables = choice is not None or _is_class(item)
        return "a list of tables" if tables else "a list"
    if not args:
        return "a list"
    numbers = all(_unwrap(a)[0] in (float, int) for a in args)
    return f"a list of {len(args)} {'numbers' if numbers else 'values'}"


def _unknown(tp: Any, loc: tuple[int | str, ...]) -> str:
    parent = _unwrap(_walk(tp, loc[:-1])[1])[0]
    if not _is_class(parent):
        return "unknown key"
    return unknown_key(str(loc[-1]), _fields(parent))


def unknown_key(key: str, known: typing.Iterable[str]) -> str:
    """What is wrong with ``key`` among ``known`` ones, in the schema's words: "unknown key
    (did you mean 'inertia_kgm2'?); known keys: ..."."""
    names = sorted(known)
    close = difflib.get_close_matches(key, names, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return f"unknown key{hint}; known keys: {', '.join(names)}"


def check_keys(doc: Mapping[str, Any], known: typing.Iterable[str], where: str) -> None:
    """Refuse a JSON object with a key outside ``known`` (a misspelt key would otherwise be
    dropped and its default used without a word).

    Raises
    ------
    SchemaError
        One problem per unknown key, each named ``where.key``.
    """
    names = frozenset(known)
    problems = [
        Problem(join(where, str(key)), unknown_key(str(key), names))
        for key in doc
        if key not in names
    ]
    if problems:
        raise SchemaError(problems)


_EXPECTED = {
    "float_type": "a number",
    "float_parsing": "a number",
    "finite_number": "a finite number",
    "int_type": "an integer",
    "int_parsing": "an integer",
    "int_from_float": "an integer",
    "bool_type": "true or false",
    "bool_parsing": "true or false",
    "string_type": "a string",
    "dataclass_type": "a table",
    "dataclass_args_type": "a table",
    "dict_type": "a table",
}


def _problem(root: Any, error: Any) -> Problem:
    """One of pydantic's errors as a :class:`Problem` of the file."""
    kind, loc, value = error["type"], tuple(error["loc"]), error.get("input")
    key, tp = _walk(root, loc)
    plain, choice = _unwrap(tp)
    got = f", got {_shown(value)}"
    if kind in ("unexpected_keyword_argument", "extra_forbidden"):
        return Problem(key, _unknown(root, loc))
    if kind == "missing" and loc and isinstance(loc[-1], int):  # a tuple's item: too short
        key, tp = _walk(root, loc[:-1])
        return Problem(key, f"expected {_list_of(_unwrap(tp)[0])}{got}")
    if kind in ("dataclass_type", "dataclass_args_type") and _is_class(plain):
        required = [f.name for f in dataclasses.fields(plain) if _required(f)]
        shape = f" {{ {', '.join(required)} }}" if required else ""
        return Problem(key, f"expected a table{shape}{got}")
    if kind == "missing":
        return Problem(key, "missing; it is required")
    if kind in ("tuple_type", "list_type", "too_short", "too_long"):
        return Problem(key, f"expected {_list_of(plain)}{got}")
    if kind == "literal_error" and typing.get_origin(plain) is Literal:
        named = ", ".join(map(repr, typing.get_args(plain)))
        return Problem(key, f"expected one of {named}{got}")
    if kind in ("union_tag_invalid", "union_tag_not_found") and choice is not None:
        if not isinstance(value, dict):
            return Problem(key, f"expected a table{got}")
        if choice.key not in value:
            return Problem(join(key, choice.key), f"missing; expected one of {choice.named()}")
        tag = f", got {_shown(value[choice.key])}"
        return Problem(join(key, choice.key), f"expected one of {choice.named()}{tag}")
    if kind in ("value_error", "assertion_error"):
        exc = error["ctx"]["error"]
        inner, reason = getattr(exc, "key", None), getattr(exc, "reason", None)
        if isinstance(inner, str) and isinstance(reason, str):  # it names its own key
            return Problem(join(key, inner), reason)
        return Problem(key, str(exc))
    if kind in ("string_type", "string_too_short") and plain is Path:
        return Problem(key, f"expected a path string{got}")
    if kind in _EXPECTED:
        return Problem(key, f"expected {_EXPECTED[kind]}{got}")
    return Problem(key, f"{error['msg']}{got}")
