"""Loaded configuration and scenario objects as plain JSON values, to compare with a golden
file: every dataclass as its class name and fields, arrays as nested lists of exact floats."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

GOLDEN = Path(__file__).parent / "golden"


def plain(value: Any) -> Any:
    """``value`` as JSON values; a dataclass keeps its class name, a float its exact repr."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {"class": type(value).__name__, **fields}
    if isinstance(value, np.ndarray):
        return {"array": [plain(v) for v in value.tolist()], "dtype": str(value.dtype)}
    if isinstance(value, list | tuple):
        return {type(value).__name__: [plain(v) for v in value]}
    if isinstance(value, dict):
        return {"dict": {str(k): plain(v) for k, v in value.items()}}
    if isinstance(value, float):
        return {"float": repr(value)}
    if isinstance(value, Path):
        return {"path": str(value)}
    if value is None or isinstance(value, bool | int | str):
        return value
    raise TypeError(f"no plain form for {type(value).__name__}")


def golden(name: str) -> Any:
    """The golden file ``tests/golden/<name>.json``."""
    return json.loads((GOLDEN / f"{name}.json").read_text(encoding="utf-8"))
