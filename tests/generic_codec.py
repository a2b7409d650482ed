"""The message codec as it was before fleet/bus/messages.py compiled one converter per field: every
value read against its annotation with ``typing`` at each call. The second code path of
tests/test_message_codec.py and the baseline of bench/bench_messages.py."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, get_args, get_origin, get_type_hints

import msgpack

from fleet.bus.messages import _REGISTRY, SCHEMA_VERSION, Message, MessageError


def to_wire(msg: Message) -> dict[str, Any]:
    return {f.name: _to_wire(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


def _to_wire(v: Any) -> Any:
    if isinstance(v, Message):
        return to_wire(v)
    if isinstance(v, tuple | list):
        return [_to_wire(x) for x in v]
    if isinstance(v, dict):
        return {k: _to_wire(x) for k, x in v.items()}
    return v


def encode(msg: Message) -> bytes:
    body = to_wire(msg)
    body["_t"] = msg.TYPE
    body["_v"] = SCHEMA_VERSION
    return msgpack.packb(body, use_bin_type=True)


def from_wire(cls: type[Message], body: Any) -> Message:
    if not isinstance(body, dict):
        raise MessageError(f"{cls.__name__}: expected a map, got {type(body).__name__}")
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in body:
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING:
                continue
            raise MessageError(f"{cls.__name__}: missing field {f.name!r}")
        kwargs[f.name] = _from_wire(hints[f.name], body[f.name], f"{cls.__name__}.{f.name}")
    return cls(**kwargs)


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)  # cached as before: evaluating string annotations was most of the cost


def _from_wire(tp: Any, v: Any, where: str) -> Any:
    origin = get_origin(tp)
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MessageError(f"{where}: expected a number")
        return float(v)
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise MessageError(f"{where}: expected an integer")
        return v
    if tp is str:
        if not isinstance(v, str):
            raise MessageError(f"{where}: expected a string")
        return v
    if tp is bytes:
        if not isinstance(v, bytes):
            raise MessageError(f"{where}: expected bytes")
        return v
    if tp is bool:
        if not isinstance(v, bool):
            raise MessageError(f"{where}: expected a boolean")
        return v
    if isinstance(tp, type) and issubclass(tp, Message):
        return from_wire(tp, v)
    if origin is tuple:
        if not isinstance(v, list | tuple):
            raise MessageError(f"{where}: expected an array")
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_wire(args[0], x, where) for x in v)
        if len(v) != len(args):
            raise MessageError(f"{where}: expected {len(args)} values")
        return tuple(_from_wire(a, x, where) for a, x in zip(args, v, strict=True))
    if origin is dict:
        if not isinstance(v, dict):
            raise MessageError(f"{where}: expected a map")
        _, v_tp = get_args(tp)
        return {str(k): _from_wire(v_tp, x, where) for k, x in v.items()}
    raise TypeError(f"unsupported message field type {tp!r}")


def decode(data: bytes) -> Message:
    try:
        body = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:
        raise MessageError(f"not msgpack: {exc.__class__.__name__}") from None
    if not isinstance(body, dict):
        raise MessageError("not a message map")
    if body.get("_v") != SCHEMA_VERSION:
        raise MessageError(f"schema version {body.get('_v')!r}, expected {SCHEMA_VERSION}")
    cls = _REGISTRY.get(body.get("_t"))
    if cls is None:
        raise MessageError(f"unknown message type {body.get('_t')!r}")
    return from_wire(cls, body)
