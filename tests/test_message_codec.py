"""fleet/bus/messages.py's codec (one converter per field, built once per class) against the generic
reading of the annotations it replaced (tests/generic_codec.py): the same bytes out, the same messages
in, the same MessageError for the same bad body, over seeded random messages of every type."""

from __future__ import annotations

import dataclasses
import math
import random
from typing import Any, get_args, get_origin, get_type_hints

import generic_codec
import msgpack
import pytest

from fleet.bus.messages import _REGISTRY, Message, MessageError, Telemetry, decode

TYPES = sorted(_REGISTRY.values(), key=lambda c: c.TYPE)


def _value(tp: Any, rng: random.Random, depth: int = 0) -> Any:
    if tp is float:
        return rng.choice([rng.uniform(-1e3, 1e3), 0.0, -0.0, math.inf, 1e-300, rng.gauss(0, 1)])
    if tp is int:
        return rng.choice([0, 1, -5, 2**40, rng.randrange(10**6)])
    if tp is str:
        return rng.choice(["", "auv1", "ü γ", "x" * 30])
    if tp is bytes:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(6)))
    if tp is bool:
        return rng.random() < 0.5
    if isinstance(tp, type) and issubclass(tp, Message):
        return _message(tp, rng, depth + 1)
    origin, args = get_origin(tp), get_args(tp)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        return tuple(_value(args[0], rng, depth) for _ in range(rng.randrange(4 if depth < 2 else 2)))
    if origin is tuple:
        return tuple(_value(a, rng, depth) for a in args)
    if origin is dict:
        return {f"k{i}": _value(args[1], rng, depth) for i in range(rng.randrange(4))}
    raise TypeError(tp)


def _message(cls: type[Message], rng: random.Random, depth: int = 0) -> Message:
    hints = get_type_hints(cls)
    return cls(**{f.name: _value(hints[f.name], rng, depth) for f in dataclasses.fields(cls)})


def _outcome(fn, *args) -> tuple[str, Any]:
    try:
        msg = fn(*args)
    except MessageError as exc:
        return "error", str(exc)
    return "ok", (type(msg), generic_codec.encode(msg))


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE)
def test_same_bytes_and_messages_as_the_generic_codec(cls):
    rng = random.Random(sum(map(ord, cls.TYPE)))
    for _ in range(40):
        msg = _message(cls, rng)
        data = msg.encode()
        assert data == generic_codec.encode(msg)
        back, ref = decode(data), generic_codec.decode(data)
        assert type(back) is cls and back.encode() == data == ref.encode()
        assert back == msg == ref  # no NaN in these messages: a NaN field is never equal to itself


WRONG = [None, "x", 1.5, 3, True, [], [1.0, 2.0], {}, {"a": 1.0}, b"\x00"]


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE)
def test_same_verdict_as_the_generic_codec_on_bad_bodies(cls):
    rng = random.Random(7 + sum(map(ord, cls.TYPE)))
    body = msgpack.unpackb(_message(cls, rng, 1).encode(), raw=False, strict_map_key=False)
    cases = [{k: v for k, v in body.items() if k != name} for name in body]  # each field missing
    cases += [{**body, name: bad} for name in body if not name.startswith("_") for bad in WRONG]
    for name, v in body.items():  # one wrong element inside an array or a map
        if isinstance(v, list) and v:
            cases += [{**body, name: [bad, *v[1:]]} for bad in WRONG]
        if isinstance(v, dict) and v:
            cases += [{**body, name: {**v, next(iter(v)): bad}} for bad in WRONG]
    for case in cases:
        data = msgpack.packb(case, use_bin_type=True)
        assert _outcome(decode, data) == _outcome(generic_codec.decode, data), case


def test_defaults_are_fresh_objects_and_the_message_stays_frozen():
    a, b = decode(msgpack.packb({"_t": "telemetry", "_v": 1, "k": 1, "vid": "a"})), \
        decode(msgpack.packb({"_t": "telemetry", "_v": 1, "k": 1, "vid": "a"}))
    assert a == b == Telemetry(k=1, vid="a") and a.values is not b.values
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.k = 2  # type: ignore[misc]
