"""The binary encoding of the tick's four messages.

The four messages sent at every tick (``leader_state``, ``follower_state``, ``transition``,
``ack``) have, besides their JSON, a fixed binary layout (:data:`BINARY_LAYOUTS`), which the
nodes send by default (``--wire binary``, or ``FLOCK_WIRE``): it spares about 10 µs of JSON work
per message on the tick's path (docs/benchmarks.md). It is as language-neutral as the JSON:
little-endian, no padding, and

    offset 0   u8      0xB1, the mark of this encoding (never the first byte of UTF-8 text,
                       so a receiver tells the two encodings apart by the first byte)
    offset 1   u8      schema code (:data:`BINARY_CODES`: 1 leader_state, 2 follower_state,
                       3 transition, 4 ack)
    offset 2   u8      schema version (``shared.schemas.VERSION``)
    offset 3   u8      length R of the run id, then R bytes of the run id (ASCII)
    then       u8      length N of the node name, then N bytes (ASCII): follower_state,
                       transition and ack only
    then       the fields of the schema, in the order and with the struct codes of
               :data:`BINARY_LAYOUTS` (``I`` u32, ``B`` u8, ``d`` IEEE-754 float64); booleans
               are u8 0 or 1, and the ``agent`` of a transition is u8 0 (leader) or 1 (follower)

and nothing after. :func:`unpack` applies the same checks as the JSON path (the decoded object
is the one the JSON would give): ``shared.messages.decode`` takes either encoding.
"""

from __future__ import annotations

import functools
import re
import struct
from typing import Any

from .schemas import NODE_PATTERN, RUN_PATTERN, SCHEMAS, VERSION, MessageError, validate

BINARY_MARK = 0xB1
"""First byte of a message in the binary encoding."""
BINARY_CODES = {"leader_state": 1, "follower_state": 2, "transition": 3, "ack": 4}
"""Schema codes of the binary encoding (byte 1)."""
BINARY_LAYOUTS: dict[str, tuple[tuple[str, str], ...]] = {
    "leader_state": (("episode", "I"), ("tick", "I"), ("x", "d"), ("y", "d"), ("psi", "d"), ("roll", "B"),
                     ("command", "B"), ("time", "d")),
    "follower_state": (("follower", "I"), ("episode", "I"), ("tick", "I"), ("x", "d"), ("y", "d"), ("psi", "d"),
                       ("roll", "B"), ("z1", "d"), ("z2", "d"), ("z3", "d"), ("cost", "d"), ("learning", "B"),
                       ("leader_tick", "I"), ("staleness", "I")),
    "transition": (("agent", "B"), ("follower", "I"), ("episode", "I"), ("tick", "I"), ("x", "d"), ("y", "d"),
                   ("psi", "d"), ("roll", "B"), ("action", "B"), ("x2", "d"), ("y2", "d"), ("psi2", "d"),
                   ("end_roll", "d")),
    "ack": (("episode", "I"), ("tick", "I"), ("followers", "I"), ("learning", "I")),
}
"""The fields of each binary message after its header, in order, with their struct codes."""
_HAS_NODE = {"follower_state", "transition", "ack"}
_AGENTS = ("leader", "follower")
_STRUCTS = {name: struct.Struct("<" + "".join(c for _, c in lay)) for name, lay in BINARY_LAYOUTS.items()}
_NAMES = {name: tuple(f for f, _ in lay) for name, lay in BINARY_LAYOUTS.items()}
_SCHEMA_OF_CODE = {c: name for name, c in BINARY_CODES.items()}


def _ascii(value: Any, what: str) -> bytes:
    try:
        b = value.encode("ascii")
    except (AttributeError, UnicodeEncodeError):
        raise MessageError(f"{what} {value!r} is not ASCII text") from None
    if not 0 < len(b) < 256:
        raise MessageError(f"{what} {value!r} has no length that fits one byte")
    return b


# --- the fast paths of the binary encoding ---------------------------------------------
# On the tick's path a node packs and decodes ten of these messages per tick; the general
# path (build the object, then validate it against its JSON Schema) costs 4-7 µs each, the
# fast paths about a third of that. They check the same things with the bounds read out of
# SCHEMAS once: a fast path only ever *accepts*; whatever it does not accept at once goes the
# general way, which accepts it or raises the precise MessageError. So both paths accept the
# same messages and give the same bytes and objects (tests/test_messages.py checks it on
# valid, mutated and random messages).

_U32 = 2 ** 32 - 1
_FMAX = 1.7976931348623157e308  # the largest finite float64: NaN and ±inf fail lo <= v <= hi


def _fast_fields(schema: str) -> tuple[tuple[str, str, Any, Any], ...]:
    """(name, kind, lo, hi) of each binary field, in layout order. kind: "f" a float64 (an int or
    float when packing), "i" an integer, "b" a boolean (u8 0/1), "a" the agent (u8 index)."""
    out = []
    for name, code in BINARY_LAYOUTS[schema]:
        spec = SCHEMAS[schema]["properties"][name]
        t = spec.get("type")
        if t == "number":
            out.append((name, "f", float(spec.get("minimum", -_FMAX)), float(spec.get("maximum", _FMAX))))
        elif t == "integer":
            top = _U32 if code == "I" else 255
            out.append((name, "i", max(spec.get("minimum", 0), 0), min(spec.get("maximum", top), top)))
        elif t == "boolean":
            out.append((name, "b", 0, 1))
        elif name == "agent":
            out.append((name, "a", 0, len(_AGENTS) - 1))
        else:  # pragma: no cover - a layout change that this table does not know
            raise AssertionError(f"no fast check for {schema}.{name}")
    return tuple(out)


FAST = {name: _fast_fields(name) for name in BINARY_LAYOUTS}
_FAST_LO = {name: tuple(f[2] for f in fs) for name, fs in FAST.items()}
_FAST_HI = {name: tuple(f[3] for f in fs) for name, fs in FAST.items()}
_FAST_KEYS = {name: frozenset(f[0] for f in fs) | ({"node"} if name in _HAS_NODE else set())
              for name, fs in FAST.items()}
_RUN_RX = re.compile(RUN_PATTERN.strip("^$"))
_NODE_RX = re.compile(NODE_PATTERN.strip("^$"))


@functools.lru_cache(maxsize=1024)
def _name_bytes(name: str, node: bool) -> bytes | None:
    """The length-prefixed ASCII bytes of a valid run id (node=False) or node name, else None."""
    rx = _NODE_RX if node else _RUN_RX
    if not name.isascii() or not rx.fullmatch(name):
        return None
    return bytes((len(name),)) + name.encode("ascii")


@functools.lru_cache(maxsize=1024)
def _name_of(raw: bytes, node: bool) -> str | None:
    """A valid run id or node name from its ASCII bytes, else None."""
    if not raw.isascii():
        return None
    name = raw.decode("ascii")
    return name if (_NODE_RX if node else _RUN_RX).fullmatch(name) else None


def fast_pack(schema: str, run: str, fields: dict[str, Any]) -> bytes | None:
    """The bytes of a message that passes every check at once, else None (see above)."""
    if fields.keys() != _FAST_KEYS[schema] or run.__class__ is not str:
        return None
    r = _name_bytes(run, False)  # (cached: only strings, which are hashable, reach it)
    if r is None:
        return None
    head = bytes((BINARY_MARK, BINARY_CODES[schema], VERSION)) + r
    if schema in _HAS_NODE:
        node = fields["node"]
        n = _name_bytes(node, True) if node.__class__ is str else None
        if n is None:
            return None
        head += n
    values = []
    for name, kind, lo, hi in FAST[schema]:
        v = fields[name]
        c = v.__class__
        if kind == "f":
            if (c is not float and c is not int) or not lo <= v <= hi:
                return None
        elif kind == "i":
            if c is not int or not lo <= v <= hi:
                return None
        elif kind == "b":
            if c is not bool:
                return None
        else:  # the agent, sent as its index
            if c is not str or v not in _AGENTS:
                return None
            v = _AGENTS.index(v)
        values.append(v)
    return head + _STRUCTS[schema].pack(*values)


def fast_unpack(data: bytes, schema: str, run: str | None) -> dict[str, Any] | None:
    """The object of a binary message that passes every check at once, else None (see above)."""
    if len(data) < 4 or data[1] != BINARY_CODES[schema] or data[2] != VERSION:
        return None
    at = 4 + data[3]
    run_id = _name_of(data[4:at], False)
    if run_id is None or (run is not None and run_id != run):
        return None
    obj: dict[str, Any] = {"schema": schema, "v": VERSION, "run": run_id}
    if schema in _HAS_NODE:
        if at >= len(data):
            return None
        end = at + 1 + data[at]
        node = _name_of(data[at + 1:end], True)
        if node is None:
            return None
        obj["node"] = node
        at = end
    st = _STRUCTS[schema]
    if len(data) - at != st.size:
        return None
    values = st.unpack_from(data, at)
    for v, lo, hi in zip(values, _FAST_LO[schema], _FAST_HI[schema], strict=True):
        if not lo <= v <= hi:
            return None
    obj.update(zip(_NAMES[schema], values, strict=True))
    if schema == "transition":
        obj["agent"] = _AGENTS[obj["agent"]]
    elif schema == "follower_state":
        obj["learning"] = bool(obj["learning"])
    return obj


def pack(schema: str, run: str, **fields: Any) -> bytes:
    """Build, validate and encode one message in the binary encoding (module docstring);
    only the schemas of :data:`BINARY_LAYOUTS`."""
    return pack_fields(schema, run, fields)


def pack_fields(schema: str, run: str, fields: dict[str, Any]) -> bytes:
    """The fast path if it accepts the fields, else the general one (:func:`pack`, ``shared.messages.encode_wire``)."""
    data = fast_pack(schema, run, fields) if schema in FAST else None
    return data if data is not None else pack_general(schema, run, fields)


def pack_general(schema: str, run: str, fields: dict[str, Any]) -> bytes:
    """:func:`pack` the general way: the object validated against its schema, then packed."""
    if schema not in BINARY_LAYOUTS:
        raise MessageError(f"schema {schema!r} has no binary encoding (it is sent as JSON)")
    obj = {"schema": schema, "v": VERSION, "run": run, **fields}
    validate(obj, schema, run)
    r = _ascii(run, "run id")
    head = bytes((BINARY_MARK, BINARY_CODES[schema], VERSION, len(r))) + r
    if schema in _HAS_NODE:
        n = _ascii(fields["node"], "node name")
        head += bytes((len(n),)) + n
    values = [fields[f] for f in _NAMES[schema]]
    if schema == "transition":
        values[0] = _AGENTS.index(values[0])
    try:
        return head + _STRUCTS[schema].pack(*values)
    except struct.error as exc:  # an integer beyond u32 (the JSON has no such limit)
        raise MessageError(f"{schema}: a field does not fit the binary encoding ({exc})") from None


def unpack_general(data: bytes, schema: str, run: str | None) -> dict[str, Any]:
    """The object of one binary message, its header and layout checked (its fields are checked by
    :func:`validate` afterwards, as :func:`unpack` does)."""
    if len(data) < 4:
        raise MessageError(f"binary message of {len(data)} bytes is shorter than its header")
    name = _SCHEMA_OF_CODE.get(data[1])
    if name is None:
        raise MessageError(f"binary message with unknown schema code {data[1]}")
    if name != schema:
        raise MessageError(f"expected schema {schema!r}, got {name!r}")
    if data[2] != VERSION:
        raise MessageError(f"unknown schema version {data[2]} (this node reads {VERSION})")
    at = 4 + data[3]
    try:
        run_id = data[4:at].decode("ascii")
    except UnicodeDecodeError:
        raise MessageError("binary message: the run id is not ASCII") from None
    obj: dict[str, Any] = {"schema": name, "v": VERSION, "run": run_id}
    if run is not None and run_id != run:
        raise MessageError(f"foreign run id {run_id!r}")
    if name in _HAS_NODE:
        if at >= len(data):
            raise MessageError("binary message ends before its node name")
        end = at + 1 + data[at]
        try:
            obj["node"] = data[at + 1:end].decode("ascii")
        except UnicodeDecodeError:
            raise MessageError("binary message: the node name is not ASCII") from None
        at = end
    st = _STRUCTS[name]
    if len(data) - at != st.size:
        raise MessageError(f"binary {name}: {len(data) - at} bytes of fields, expected {st.size}")
    fields = dict(zip(_NAMES[name], st.unpack_from(data, at), strict=True))
    if name == "transition":
        if fields["agent"] > 1:
            raise MessageError(f"binary transition: agent code {fields['agent']} is not 0 (leader) or 1 (follower)")
        fields["agent"] = _AGENTS[fields["agent"]]
    if name == "follower_state":
        if fields["learning"] > 1:
            raise MessageError(f"binary follower_state: learning {fields['learning']} is not 0 or 1")
        fields["learning"] = bool(fields["learning"])
    obj.update(fields)
    return obj



def unpack(data: bytes, schema: str, run: str | None) -> dict[str, Any]:
    """Decode and check one binary message of ``schema``: the fast path if it accepts it, else the
    general one, which accepts it or raises the precise :class:`MessageError`."""
    obj = fast_unpack(data, schema, run)
    return obj if obj is not None else validate(unpack_general(data, schema, run), schema, run)
