"""Argument checks shared by the package's entry points: every error names
the argument and the values it allows, before anything reaches Rust (whose
JSON decoding would name neither a numpy scalar nor an out-of-range int's
key)."""

from __future__ import annotations

import math
import numbers
from typing import Any, Mapping, Optional

import numpy as np

#: Largest integer a configuration value can hold (Rust's u64).
U64_MAX = 2**64 - 1


def is_int(x: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(x, (numbers.Integral, np.integer)) and not isinstance(x, (bool, np.bool_))


def is_real(x: Any) -> bool:
    """A real number (int or float, Python or numpy), not a bool."""
    return isinstance(x, (numbers.Real, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def plain(value: Any, key: str) -> Any:
    """``value`` as plain JSON-able Python (numpy scalars and arrays
    converted); anything else is a ``ValueError`` naming ``key``."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if is_int(value):
        v = int(value)
        if not -(2**63) <= v <= U64_MAX:
            raise ValueError(f"config key `{key}` = {v} is out of range: allowed integers in -2^63..2^64")
        return v
    if is_real(value):
        return float(value)
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"config key {k!r} in `{key}` is a {type(k).__name__}: allowed string keys")
            out[k] = plain(v, f"{key}.{k}" if key else k)
        return out
    if isinstance(value, (list, tuple)):
        return [plain(v, f"{key}[{i}]") for i, v in enumerate(value)]
    raise ValueError(
        f"config key `{key}` = {value!r} is a {type(value).__name__}: "
        "allowed numbers, strings, booleans, and lists and dicts of them"
    )


def check_types(given: Mapping[str, Any], defaults: Mapping[str, Any], table: str) -> None:
    """Each key of ``given`` whose default is a number, string or boolean
    holds a value of that kind (unknown keys are left to the library,
    which names them)."""
    for k, v in given.items():
        if k not in defaults:
            continue
        d = defaults[k]
        name = f"{table}.{k}" if table else k
        if isinstance(d, bool):
            ok, allowed = isinstance(v, (bool, np.bool_)), "True or False"
        elif isinstance(d, int):
            ok, allowed = is_int(v) and 0 <= int(v) <= U64_MAX, "an integer >= 0"
        elif isinstance(d, float):
            ok, allowed = is_real(v), "a number"
        elif isinstance(d, str):
            ok, allowed = isinstance(v, str), "a string"
        else:
            continue
        if not ok:
            raise ValueError(f"config key `{name}` = {v!r} ({type(v).__name__}): allowed {allowed}")


def check_choice(name: str, value: Any, allowed: tuple) -> str:
    """``value`` is one of the strings ``allowed``."""
    if not isinstance(value, str) or value not in allowed:
        shown = ", ".join(repr(a) for a in allowed)
        raise ValueError(f"{name} {value!r} is not allowed: allowed {shown}")
    return value


def check_int(name: str, value: Any, lo: int, hi: Optional[int] = None) -> int:
    """``value`` is an integer in ``lo..=hi``."""
    if not is_int(value) or int(value) < lo or (hi is not None and int(value) > hi):
        # The library's wording of the same ranges.
        allowed = f"{lo}..={hi}" if hi is not None else f"integers >= {lo}"
        raise ValueError(f"{name} {value!r} is out of range: allowed {allowed}")
    return int(value)


def check_factor(name: str, value: Any) -> Optional[float]:
    """``None`` or a real number (its range is the library's to check)."""
    if value is None:
        return None
    if not is_real(value):
        raise ValueError(f"{name} {value!r} ({type(value).__name__}): allowed None or a finite number > 0")
    return float(value)


def check_seed(value: Any) -> Optional[int]:
    """``None`` or an integer >= 0 (its upper bound is the env's to check)."""
    if value is None:
        return None
    if not is_int(value) or int(value) < 0:
        raise ValueError(f"seed {value!r} is out of range: allowed None or integers 0..2^64")
    return int(value)
