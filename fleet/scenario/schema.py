"""Typed, frozen configuration from TOML tables: the machinery behind the scenario schema.

``build(cls, table, key=..., file=...)`` turns a TOML table into the frozen dataclass ``cls``,
checking every value against the field's type hint and rejecting unknown keys, so a bad scenario
fails before anything starts with one line: ``FILE: KEY: REASON`` (docs/scenarios.md "Validation
and error messages"). Sections of the scenario declare themselves as plain frozen dataclasses
(``fleet/scenario/config.py`` and the other modules of ``fleet/scenario/``); a ``validate()``
method on a section may raise :class:`FieldError` for checks that span fields.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import math
import re
import types
import typing
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

T = TypeVar("T")


class ScenarioError(Exception):
    """A scenario (or CLI override) that cannot be used, with where and why."""

    def __init__(self, file: str, key: str, reason: str) -> None:
        self.file, self.key, self.reason = file, key, reason
        where = f"{file}: {key}" if key else file
        super().__init__(printable(f"{where}: {reason}"))


def printable(text: str) -> str:
    """``text`` on one line: every non-printable character (a newline, a NUL, U+2028, a control
    byte in a key) as its escape, so an error is always the one line the contract promises."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class FieldError(Exception):
    """Raised by a section's ``validate()``: ``key`` is relative to the section."""

    def __init__(self, key: str, reason: str) -> None:
        self.key, self.reason = key, reason
        super().__init__(f"{key}: {reason}")


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


def _type_name(tp: Any) -> str:
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if dataclasses.is_dataclass(tp):
        return "a table"
    origin = get_origin(tp)
    if origin is tuple:
        return "an array"
    return str(tp)


def _convert(tp: Any, value: Any, key: str, file: str) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None:
            return None
        errors = []
        for a in args:
            try:
                return _convert(a, value, key, file)
            except ScenarioError as exc:
                errors.append(exc.reason)
        raise ScenarioError(file, key, "; or ".join(errors))
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ScenarioError(file, key, f"expected a number, got {value!r}")
        if not math.isfinite(float(value)):
            raise ScenarioError(file, key, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(file, key, f"expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(file, key, f"expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(file, key, f"expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            raise ScenarioError(file, key, f"expected {_type_name(tp)}, got {value!r}") from None
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ScenarioError(file, key, f"expected a table, got {value!r}")
        return build(tp, value, key=key, file=file)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ScenarioError(file, key, f"expected an array, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]", file) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ScenarioError(file, key, f"expected an array of {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{key}[{i}]", file) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is dict:
        k_tp, v_tp = get_args(tp)
        if not isinstance(value, dict):
            raise ScenarioError(file, key, f"expected a table, got {value!r}")
        return types.MappingProxyType(
            {_convert(k_tp, k, key, file): _convert(v_tp, v, _join(key, str(k)), file) for k, v in value.items()}
        )
    raise TypeError(f"unsupported field type {tp!r} at {key}")  # a bug in a schema, not in a file


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """``get_type_hints(cls)``, once per class: evaluating the string annotations was three
    quarters of loading a 64-vehicle scenario, which every process of a run does."""
    return get_type_hints(cls)


def build(cls: type[T], table: dict[str, Any], *, key: str = "", file: str = "<scenario>") -> T:
    """Build the frozen dataclass ``cls`` from a TOML table, with unknown keys rejected."""
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        names = ", ".join(sorted(fields))
        raise ScenarioError(file, _join(key, unknown[0]), f"unknown key (known here: {names})")
    kwargs = {}
    for name, f in fields.items():
        if name in table:
            kwargs[name] = _convert(hints[name], table[name], _join(key, name), file)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ScenarioError(file, _join(key, name), f"missing required key ({_type_name(hints[name])})")
    try:
        obj = cls(**kwargs)
    except FieldError as exc:
        raise ScenarioError(file, _join(key, exc.key), exc.reason) from None
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except FieldError as exc:
            raise ScenarioError(file, _join(key, exc.key), exc.reason) from None
    return obj


def to_plain(obj: Any) -> Any:
    """A dataclass tree back to TOML-able plain values (enums by value, tuples as lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out = {}
        for f in dataclasses.fields(obj):
            if not f.init or f.metadata.get("internal"):
                continue
            v = to_plain(getattr(obj, f.name))
            if v is not None:
                out[f.name] = v
        return out
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, tuple | list):
        return [to_plain(v) for v in obj]
    if isinstance(obj, dict | types.MappingProxyType):
        return {k: to_plain(v) for k, v in obj.items()}
    return obj


# -- the TOML writer (the resolved scenario is written with it) -----------------------------------
def dumps_toml(data: dict[str, Any]) -> str:
    """Nested plain values (see :func:`to_plain`) as TOML, by tomli-w: keys quoted where a bare key
    would not be valid TOML, strings escaped, arrays of tables as ``[[…]]``. Parses back to ``data``."""
    import tomli_w

    return tomli_w.dumps(data)


SAFE_NAME = re.compile(r"[A-Za-z0-9_-]+")
SAFE_NAME_RULE = "ASCII letters, digits, '-' and '_'"


def check_safe_name(key: str, value: str) -> None:
    """An id or name that becomes a file name, a Zenoh key chunk and a TOML key: non-empty ASCII
    ``[A-Za-z0-9_-]`` only (raises :class:`FieldError` for ``key`` naming the characters refused)."""
    if not SAFE_NAME.fullmatch(value or ""):
        bad = sorted({c for c in value if not SAFE_NAME.fullmatch(c)})
        detail = f" ({', '.join(repr(c) for c in bad)} not allowed)" if bad else ""
        raise FieldError(key, f"must be a non-empty name of {SAFE_NAME_RULE}, got {value!r}{detail}")
