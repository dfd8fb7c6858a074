"""Checked conversions of scenario values: each failure names the key it concerns.

The scenario dataclasses (:mod:`ftbridge.sim_devices.scenario`) convert and check every
field with these functions in ``__post_init__``, so a scenario built in code is validated
exactly like one read from TOML. A field's key is relative to its dataclass (``noise``);
the schema (:mod:`ftbridge.schema`) puts the section in front (``sensor.noise``).

A pose is written either as a ``(4, 4)`` transform or, in a file, as a table::

    { xyz = [x, y, z], quat_wxyz = [w, x, y, z] }
    { xyz = [x, y, z], euler_seq = "zxy", euler_deg = [a, b, c] }

``euler_seq`` follows scipy: lower case for rotations about the fixed axes (extrinsic),
upper case for rotations about the moving axes (intrinsic), applied in the order written.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from ftbridge.errors import ConfigError
from ftbridge.estimator.frames import check_transform, make_transform, quat_wxyz_to_matrix

FloatArray = NDArray[np.float64]

#: A time interval ``(start_s, end_s)`` on the world clock.
Interval = tuple[float, float]


class ScenarioError(ConfigError):
    """Scenario values are missing, of the wrong type or out of range.

    ``str(error)`` is ``"<key>: <reason>"`` for one problem, one such line per problem
    after ``invalid scenario:`` for several; :attr:`key` and :attr:`reason` are the first
    one's, :attr:`problems` all of them (dotted key, reason).
    """

    def __init__(self, key: str, reason: str, *more: tuple[str, str]) -> None:
        self.problems = ((key, reason), *more)
        lines = [f"{k}: {r}" for k, r in self.problems]
        super().__init__(lines[0] if not more else "invalid scenario:\n  " + "\n  ".join(lines))
        self.key = key
        self.reason = reason

    @classmethod
    def of(cls, problems: Sequence[tuple[str, str]]) -> ScenarioError:
        """One error for the (key, reason) ``problems`` (at least one)."""
        first, *more = problems
        return cls(*first, *more)

    def within(self, prefix: str) -> ScenarioError:
        """The same error with ``prefix`` in front of each key (``sensor`` + ``noise``)."""
        return self.of([(f"{prefix}.{k}" if prefix else k, r) for k, r in self.problems])


def _shown(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)


def as_bool(value: object, key: str) -> bool:
    """``value`` if it is a boolean."""
    if not isinstance(value, bool | np.bool_):
        raise ScenarioError(key, f"expected true or false, got {_shown(value)}")
    return bool(value)


def as_text(value: object, key: str) -> str:
    """``value`` if it is a string."""
    if not isinstance(value, str):
        raise ScenarioError(key, f"expected a string, got {_shown(value)}")
    return value


def as_choice(value: object, key: str, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``."""
    text = as_text(value, key)
    if text not in choices:
        raise ScenarioError(key, f"expected one of {', '.join(map(repr, choices))}, got {text!r}")
    return text


def as_float(
    value: object,
    key: str,
    *,
    minimum: float = -math.inf,
    maximum: float = math.inf,
    above: float | None = None,
    finite: bool = True,
) -> float:
    """``value`` as a float in ``[minimum, maximum]`` (and ``> above`` when given)."""
    if not _is_number(value):
        raise ScenarioError(key, f"expected a number, got {_shown(value)}")
    x = float(value)  # type: ignore[arg-type]
    if math.isnan(x) or (finite and math.isinf(x)):
        raise ScenarioError(key, f"expected a finite number, got {x!r}")
    if above is not None and not x > above:
        raise ScenarioError(key, f"must be > {above:g}, got {x!r}")
    if not minimum <= x <= maximum:
        bounds = f"[{minimum:g}, {maximum:g}]"
        raise ScenarioError(key, f"must be in {bounds}, got {x!r}")
    return x


def as_optional_float(value: object, key: str, *, above: float) -> float | None:
    """None, or ``value`` as a finite float ``> above``."""
    return None if value is None else as_float(value, key, above=above)


def as_array(
    value: object, key: str, shape: tuple[int, ...], *, minimum: float = -math.inf
) -> FloatArray:
    """``value`` as a read-only float64 array of ``shape`` with finite entries >= minimum.

    Infinity is accepted only where ``minimum`` allows it to mean "no limit" (never NaN).
    """
    if isinstance(value, str | bytes | Mapping):
        raise ScenarioError(key, f"expected {_describe(shape)}, got {_shown(value)}")
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScenarioError(key, f"expected {_describe(shape)}, got {_shown(value)}") from None
    if a.shape != shape or not _all_numbers(value):
        raise ScenarioError(key, f"expected {_describe(shape)}, got {_shown(value)}")
    if np.any(np.isnan(a)) or np.any(np.isneginf(a)):
        raise ScenarioError(key, f"NaN or -infinity is not allowed, got {_shown(value)}")
    if np.any(a < minimum):
        raise ScenarioError(key, f"every entry must be >= {minimum:g}, got {_shown(value)}")
    a.flags.writeable = False
    return a


def as_finite_array(
    value: object, key: str, shape: tuple[int, ...], *, minimum: float = -math.inf
) -> FloatArray:
    """Like :func:`as_array`, with every entry finite."""
    a = as_array(value, key, shape, minimum=minimum)
    if not np.all(np.isfinite(a)):
        raise ScenarioError(key, f"every entry must be finite, got {_shown(value)}")
    return a


def _all_numbers(value: object) -> bool:
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "fiu"
    if isinstance(value, list | tuple):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


def _describe(shape: tuple[int, ...]) -> str:
    if len(shape) == 1:
        return f"a list of {shape[0]} numbers"
    return f"a {' x '.join(map(str, shape))} nested list of numbers"


def as_intervals(value: object, key: str) -> tuple[Interval, ...]:
    """``[[start_s, end_s], ...]`` with ``start_s < end_s``, in ascending, disjoint order."""
    if not isinstance(value, list | tuple):
        raise ScenarioError(key, f"expected a list of [start_s, end_s] pairs, got {_shown(value)}")
    out: list[Interval] = []
    for i, pair in enumerate(value):
        where = f"{key}[{i}]"
        start, end = as_finite_array(pair, where, (2,)).tolist()
        if not start < end:
            raise ScenarioError(where, f"start_s must be < end_s, got [{start!r}, {end!r}]")
        if out and start < out[-1][1]:
            raise ScenarioError(where, "intervals must ascend and not overlap")
        out.append((start, end))
    return tuple(out)


_POSE_KEYS = ({"xyz", "quat_wxyz"}, {"xyz", "euler_seq", "euler_deg"})


def as_pose(value: object, key: str) -> FloatArray:
    """A rigid transform ``(4, 4)`` from a transform or a pose table (see the module doc)."""
    if not isinstance(value, Mapping):
        M = as_finite_array(value, key, (4, 4))
        try:
            A = check_transform(M, key)
        except ValueError as err:
            raise ScenarioError(key, str(err).removeprefix(f"{key}: ")) from None
        A = A.copy()
        A.flags.writeable = False
        return A
    keys = set(value)
    if keys not in _POSE_KEYS:
        raise ScenarioError(
            key,
            "expected { xyz, quat_wxyz } or { xyz, euler_seq, euler_deg }, "
            f"got the keys {sorted(map(str, keys))}",
        )
    xyz = as_finite_array(value["xyz"], f"{key}.xyz", (3,))
    if "quat_wxyz" in keys:
        q = as_finite_array(value["quat_wxyz"], f"{key}.quat_wxyz", (4,))
        try:
            R = quat_wxyz_to_matrix(q)
        except ValueError as err:
            raise ScenarioError(f"{key}.quat_wxyz", str(err)) from None
    else:
        seq = as_text(value["euler_seq"], f"{key}.euler_seq")
        n = len(seq)
        if not 1 <= n <= 3 or not (set(seq) <= set("xyz") or set(seq) <= set("XYZ")):
            raise ScenarioError(
                f"{key}.euler_seq",
                f"expected 1 to 3 axes, all of 'xyz' (extrinsic) or all of 'XYZ' (intrinsic), "
                f"got {seq!r}",
            )
        angles = as_finite_array(value["euler_deg"], f"{key}.euler_deg", (n,))
        R = np.asarray(Rotation.from_euler(seq, angles, degrees=True).as_matrix())
    A = make_transform(R, xyz)
    A.flags.writeable = False
    return A
