"""Versioned message schemas of the swarm, and their encoding.

Every message is one UTF-8 JSON object (RFC 8259), or, for the four messages of every tick,
the fixed binary layout documented at the end of this docstring: no pickle, nothing
language-specific, so a plain zenoh subscriber in any language can decode every topic from
this file alone.
Each schema below is a JSON Schema (draft 2020-12) document; the recorder registers the
same documents as the MCAP channels' schemas. Every message carries

- ``schema``: the schema name (e.g. ``"leader_state"``),
- ``v``: the schema version (an integer; this module reads version :data:`VERSION`),
- ``run``: the run id, which must equal the receiver's run id.

Receivers call :func:`decode`, which checks size, JSON syntax, schema, version, run id,
types, finiteness and ranges, and raises :class:`MessageError` on anything else. Angles
are radians, positions metres, times seconds. Roll and command fields are indices on C
and on the relative actions (see ``swarm/grid.py``): ``roll`` 0..4 is −30°..+30°,
``command``/``action`` 0..2 is −15°, hold, +15° relative to the current roll.

**The binary encoding of the tick's messages.** The four messages sent at every tick
(``leader_state``, ``follower_state``, ``transition``, ``ack``) also have a fixed binary
layout (:data:`BINARY_LAYOUTS`), which the nodes send by default (``--wire binary``, or
``FLOCK_WIRE``): it spares about 10 µs of JSON work per message on the tick's path
(docs/benchmarks.md). It is as language-neutral as the JSON: little-endian, no padding, and

    offset 0   u8      0xB1, the mark of this encoding (never the first byte of UTF-8 text,
                       so a receiver tells the two encodings apart by the first byte)
    offset 1   u8      schema code (:data:`BINARY_CODES`: 1 leader_state, 2 follower_state,
                       3 transition, 4 ack)
    offset 2   u8      schema version (:data:`VERSION`)
    offset 3   u8      length R of the run id, then R bytes of the run id (ASCII)
    then       u8      length N of the node name, then N bytes (ASCII): follower_state,
                       transition and ack only
    then       the fields of the schema, in the order and with the struct codes of
               :data:`BINARY_LAYOUTS` (``I`` u32, ``B`` u8, ``d`` IEEE-754 float64); booleans
               are u8 0 or 1, and the ``agent`` of a transition is u8 0 (leader) or 1 (follower)

and nothing after. :func:`decode` accepts either encoding for these four schemas and applies
the same checks to both (the decoded object is the one the JSON would give); the recorder
writes every message as JSON (a binary one is written as the JSON of its decoded object).
"""

from __future__ import annotations

import functools
import json
import math
import re
import struct
from collections.abc import Callable
from typing import Any

VERSION = 1
MAX_BYTES = 64 * 1024
"""Largest accepted message."""
RUN_PATTERN = "^[A-Za-z0-9_-]{1,32}$"
NODE_PATTERN = "^[A-Za-z0-9_.-]{1,64}$"


class MessageError(ValueError):
    """A received message that fails validation; the message is dropped."""


def _num(lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "number"}
    if lo is not None:
        d["minimum"] = lo
    if hi is not None:
        d["maximum"] = hi
    return d


INT_MAX = 2 ** 63 - 1
"""The largest integer a message may carry in any integer field (int64, as TOML and the
kernels take them): a larger one would overflow where a node uses it."""


def _int(lo: int | None = 0, hi: int | None = INT_MAX) -> dict[str, Any]:
    d: dict[str, Any] = {"type": "integer"}
    if lo is not None:
        d["minimum"] = lo
    if hi is not None:
        d["maximum"] = hi
    return d


POS = _num(-1e7, 1e7)
ANGLE = _num(-2 * math.pi - 1e-9, 2 * math.pi + 1e-9)
ROLL = _int(0, 4)
REL = _int(0, 2)
COMMON = {"schema": {"type": "string"}, "v": {"type": "integer", "const": VERSION},
          "run": {"type": "string", "pattern": RUN_PATTERN}}
NODE = {"type": "string", "pattern": NODE_PATTERN}
LINKS_PER_MESSAGE = 100
"""Links per ``link_counts`` message (a node with more links publishes several)."""
_LINK_COUNTS = ("offered", "dropped", "delivered", "duplicated", "reordered", "delayed", "pending",
                "seen_duplicates", "seen_out_of_order")
LINK_ROW: dict[str, Any] = {
    "type": "object", "additionalProperties": False,
    "properties": {"key": {"type": "string", "maxLength": 200}, "rule": {"type": "string", "maxLength": 200},
                   "unit": {"type": "string", "enum": ["ticks", "ms"]}, **{c: _int() for c in _LINK_COUNTS}},
    "required": ["key", "rule", "unit", *_LINK_COUNTS]}
"""One link in a ``link_counts`` message: its key, the rule that faults it ("" for a clean link),
the unit of its delays, what it injected (dropped, duplicated, reordered, delayed), what it
delivered, what is still in flight (pending), and what the receiver observed in what was
delivered (repeated and out-of-order (episode, tick) identities)."""


_WALL = "the sender's wall clock when it sent the message, Unix time [s]"
_CMD = "0 −15°, 1 hold, 2 +15°, relative to the roll"
DESCRIPTIONS: dict[str, str] = {
    "schema": "the schema's name", "v": "the schema's version", "run": "the run id; must equal the receiver's",
    "node": "the sending node's name (in the binary encoding: the header's node name)",
    "episode": "the episode, from 0", "tick": "the tick k within the episode, 0..steps",
    "x": "position, world frame [m]", "y": "position, world frame [m]", "psi": "heading ψ [rad]",
    "roll": "roll index on C: 0 −30°, 1 −15°, 2 0°, 3 +15°, 4 +30°",
    "leader_state.command": f"the roll command r_l,k the leader holds over [k, k+1): {_CMD}",
    "leader_state.time": _WALL, "status.time": _WALL, "link_counts.time": _WALL,
    "follower": "the follower UAV's global id", "transition.follower": "the follower UAV's global id (0 in the "
    "leader's transitions)",
    "z1": "cos ψ_l·Δx + sin ψ_l·Δy, with (Δx, Δy) the follower's position minus the leader's [m]",
    "z2": "−sin ψ_l·Δx + cos ψ_l·Δy [m]",
    "z3": "the follower's heading minus the leader's, wrapped to [−π, π) [rad]",
    "cost": "g(z) of (3.7)–(3.10)",
    "follower_state.learning": "whether the UAV still learns this episode (false once it has left X²)",
    "leader_tick": "the tick of the newest leader broadcast the follower holds",
    "staleness": "ticks since that broadcast (0 on a lossless link)",
    "agent": "whose transition: \"leader\" or \"follower\" (binary: 0 or 1)",
    "transition.tick": "the tick at which the step began", "action": f"the action of the step: {_CMD}",
    "x2": "position after the step [m]", "y2": "position after the step [m]", "psi2": "heading after the step [rad]",
    "end_roll": "the roll angle φ′ at the end of the step [rad] (an angle, not an index on C)",
    "ack.followers": "UAVs the node flies", "ack.learning": "how many of them still learn this episode",
    "clock.tick": "0 at start, steps at end and done", "phase": "start: the episode begins; end: it ended; done: "
    "the run is over (episode: the episodes flown)", "episodes": "episodes of the run", "steps": "steps per episode",
    "clock.followers": "follower nodes the leader waits for", "gamma.episode": "the episode at whose start the "
    "table was evaluated", "gamma_ave": "Γ_Ave (4.1) of the table's greedy policy", "sigma": "σ of Γ (ddof = 1)",
    "n": "trajectories flown", "link_counts.role": "the sending node's role", "seed": "the fault configuration's "
    "seed", "final": "the last report, sent as the node leaves", "links": "the node's receiving links (rows below)",
    "status.role": "the sending node's role", "pid": "its process id", "state": "its state",
    "counters": "its counters by name (node-specific)",
}
"""What each field means: ``"<schema>.<field>"`` where a field means something of its own in
that schema, else ``"<field>"``. Copied into :data:`SCHEMAS` (``description``)."""


def _schema(name: str, title: str, props: dict[str, Any]) -> dict[str, Any]:
    allp = {**COMMON, "schema": {"type": "string", "const": name}, **props}
    for field, spec in allp.items():
        text = DESCRIPTIONS.get(f"{name}.{field}", DESCRIPTIONS.get(field))
        if text is None:  # pragma: no cover - a field added without saying what it means
            raise AssertionError(f"no description for {name}.{field}")
        allp[field] = {**spec, "description": text}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"flocking/{name}/v{VERSION}",
            "title": title, "type": "object", "properties": allp, "required": sorted(allp),
            "additionalProperties": False}


SCHEMAS: dict[str, dict[str, Any]] = {
    "leader_state": _schema("leader_state", "Leader state at tick k and the command it holds over [k, k+1)", {
        "episode": _int(), "tick": _int(), "x": POS, "y": POS, "psi": ANGLE, "roll": ROLL, "command": REL,
        "time": _num(0, None)}),
    "follower_state": _schema("follower_state", "A follower's state and system state z at a tick", {
        "node": NODE, "follower": _int(), "episode": _int(), "tick": _int(), "x": POS, "y": POS, "psi": ANGLE,
        "roll": ROLL, "z1": POS, "z2": POS, "z3": ANGLE, "cost": _num(0, None), "learning": {"type": "boolean"},
        "leader_tick": _int(), "staleness": _int()}),
    "transition": _schema("transition", "One UAV transition sample (ξ, r, ξ′) for model learning (3.19)–(3.21)", {
        "node": NODE, "agent": {"type": "string", "enum": ["leader", "follower"]}, "follower": _int(),
        "episode": _int(), "tick": _int(), "x": POS, "y": POS, "psi": ANGLE, "roll": ROLL, "action": REL,
        "x2": POS, "y2": POS, "psi2": ANGLE, "end_roll": _num(-math.pi / 2, math.pi / 2)}),
    "ack": _schema("ack", "A follower node has acted on a leader tick", {
        "node": NODE, "episode": _int(), "tick": _int(), "followers": _int(), "learning": _int()}),
    "clock": _schema("clock", "The episode clock, driven by the leader", {
        "episode": _int(), "tick": _int(), "phase": {"type": "string", "enum": ["start", "end", "done"]},
        "episodes": _int(), "steps": _int(1), "followers": _int()}),
    "gamma": _schema("gamma", "Γ_Ave and σ of the greedy policy at the start of an episode (4.1)", {
        "node": NODE, "episode": _int(), "gamma_ave": _num(0, None), "sigma": _num(0, None), "n": _int(1)}),
    "link_counts": _schema("link_counts", "The counters of the links a node receives on: faults injected and "
                           "what was observed (shared/faults.py)", {
        "node": NODE, "role": {"type": "string", "enum": ["leader", "follower", "planner", "evaluator"]},
        "seed": _int(), "final": {"type": "boolean"}, "time": _num(0, None),
        "links": {"type": "array", "maxItems": LINKS_PER_MESSAGE, "items": LINK_ROW}}),
    "status": _schema("status", "A node's state and counters", {
        "node": NODE, "role": {"type": "string", "enum": ["leader", "follower", "planner", "evaluator", "recorder",
                                                          "router", "launcher"]},
        "pid": _int(), "state": {"type": "string", "enum": ["starting", "running", "stopping", "stopped"]},
        "counters": {"type": "object", "additionalProperties": {"type": "number"},
                     "propertyNames": {"maxLength": 64}}, "time": _num(0, None)}),
}


def _finite(value: int | float) -> bool:
    """A finite float64: NaN, ±inf and an integer beyond float64's range (a JSON literal of
    hundreds of digits, on which math.isfinite raises OverflowError) are not."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


@functools.cache
def _pattern(pattern: str) -> re.Pattern:
    return re.compile(pattern.strip("^$"))


def _check(value: Any, spec: dict[str, Any], path: str) -> None:
    t = spec.get("type")
    if t == "integer":
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(f"{path}: expected an integer, got {type(value).__name__}")
    elif t == "number":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MessageError(f"{path}: expected a number, got {type(value).__name__}")
        if not _finite(value):
            raise MessageError(f"{path}: not finite")
    elif t == "string":
        if not isinstance(value, str):
            raise MessageError(f"{path}: expected a string")
        if "enum" in spec and value not in spec["enum"]:
            raise MessageError(f"{path}: {value!r} is not one of {spec['enum']}")
        if "pattern" in spec:
            if not _pattern(spec["pattern"]).fullmatch(value):
                raise MessageError(f"{path}: {value!r} does not match {spec['pattern']}")
        if "maxLength" in spec and len(value) > spec["maxLength"]:
            raise MessageError(f"{path}: longer than {spec['maxLength']} characters")
    elif t == "boolean":
        if not isinstance(value, bool):
            raise MessageError(f"{path}: expected a boolean")
    elif t == "array":
        if not isinstance(value, list):
            raise MessageError(f"{path}: expected an array")
        if "maxItems" in spec and len(value) > spec["maxItems"]:
            raise MessageError(f"{path}: more than {spec['maxItems']} items")
        for i, v in enumerate(value):
            _check(v, spec["items"], f"{path}[{i}]")
    elif t == "object":
        if not isinstance(value, dict):
            raise MessageError(f"{path}: expected an object")
        if "properties" in spec:
            props = spec["properties"]
            missing = [k for k in spec.get("required", ()) if k not in value]
            if missing:
                raise MessageError(f"{path}: missing {missing}")
            extra = [k for k in value if k not in props]
            if extra and spec.get("additionalProperties") is False:
                raise MessageError(f"{path}: unknown fields {extra}")
            for k, v in value.items():
                if k in props:
                    _check(v, props[k], f"{path}.{k}")
        elif isinstance(spec.get("additionalProperties"), dict):
            max_key = spec.get("propertyNames", {}).get("maxLength")
            for k, v in value.items():
                if not isinstance(k, str) or (max_key is not None and len(k) > max_key):
                    raise MessageError(f"{path}: bad key")
                _check(v, spec["additionalProperties"], f"{path}.{k}")
    if "const" in spec and value != spec["const"]:
        raise MessageError(f"{path}: {value!r} is not {spec['const']!r}")
    if t in ("integer", "number"):
        if "minimum" in spec and value < spec["minimum"]:
            raise MessageError(f"{path}: {value} below {spec['minimum']}")
        if "maximum" in spec and value > spec["maximum"]:
            raise MessageError(f"{path}: {value} above {spec['maximum']}")


class _Bad(Exception):
    """A failed check inside a compiled validator: the path below the failing node, and why."""

    def __init__(self, sub: str, why: str):
        self.sub, self.why = sub, why


def _compile(spec: dict[str, Any]) -> Callable[[Any], None]:
    """The checks of :func:`_check` for ``spec``, resolved once into closures (the hot path of every
    received message). Raises :class:`_Bad`; :func:`_check` stays the plain reference, and the tests
    check that both accept and reject the same messages with the same words."""
    t = spec.get("type")
    lo, hi = spec.get("minimum"), spec.get("maximum")
    if "const" in spec:  # the message's schema and version, checked by validate() before the fields
        inner, const = _compile({k: v for k, v in spec.items() if k != "const"}), spec["const"]

        def with_const(value: Any) -> None:
            inner(value)
            if value != const:
                raise _Bad("", f"{value!r} is not {const!r}")
        return with_const

    def bounds(value: Any) -> None:
        if lo is not None and value < lo:
            raise _Bad("", f"{value} below {lo}")
        if hi is not None and value > hi:
            raise _Bad("", f"{value} above {hi}")

    if t == "integer":
        def check(value: Any) -> None:
            if value.__class__ is not int and (isinstance(value, bool) or not isinstance(value, int)):
                raise _Bad("", f"expected an integer, got {type(value).__name__}")
            bounds(value)
    elif t == "number":
        def check(value: Any) -> None:
            c = value.__class__
            if c is not float and c is not int and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise _Bad("", f"expected a number, got {type(value).__name__}")
            if not _finite(value):
                raise _Bad("", "not finite")
            bounds(value)
    elif t == "string":
        enum, pat, maxlen = spec.get("enum"), spec.get("pattern"), spec.get("maxLength")
        rx = _pattern(pat) if pat is not None else None

        def check(value: Any) -> None:
            if not isinstance(value, str):
                raise _Bad("", "expected a string")
            if enum is not None and value not in enum:
                raise _Bad("", f"{value!r} is not one of {enum}")
            if rx is not None and not rx.fullmatch(value):
                raise _Bad("", f"{value!r} does not match {pat}")
            if maxlen is not None and len(value) > maxlen:
                raise _Bad("", f"longer than {maxlen} characters")
    elif t == "boolean":
        def check(value: Any) -> None:
            if not isinstance(value, bool):
                raise _Bad("", "expected a boolean")
    elif t == "array":
        item, max_items = _compile(spec["items"]), spec.get("maxItems")

        def check(value: Any) -> None:
            if not isinstance(value, list):
                raise _Bad("", "expected an array")
            if max_items is not None and len(value) > max_items:
                raise _Bad("", f"more than {max_items} items")
            for i, v in enumerate(value):
                try:
                    item(v)
                except _Bad as b:
                    raise _Bad(f"[{i}]{b.sub}", b.why) from None
    elif t == "object" and "properties" in spec:
        fns = {k: _compile(v) for k, v in spec["properties"].items()}
        required = tuple(spec.get("required", ()))
        closed = spec.get("additionalProperties") is False

        def check(value: Any) -> None:
            if not isinstance(value, dict):
                raise _Bad("", "expected an object")
            missing = [k for k in required if k not in value]
            if missing:
                raise _Bad("", f"missing {missing}")
            if closed:
                extra = [k for k in value if k not in fns]
                if extra:
                    raise _Bad("", f"unknown fields {extra}")
            for k, v in value.items():
                fn = fns.get(k)
                if fn is not None:
                    try:
                        fn(v)
                    except _Bad as b:
                        raise _Bad(f".{k}{b.sub}", b.why) from None
    elif t == "object":
        values = spec.get("additionalProperties")
        each = _compile(values) if isinstance(values, dict) else None
        max_key = spec.get("propertyNames", {}).get("maxLength")

        def check(value: Any) -> None:
            if not isinstance(value, dict):
                raise _Bad("", "expected an object")
            if each is None:
                return
            for k, v in value.items():
                if not isinstance(k, str) or (max_key is not None and len(k) > max_key):
                    raise _Bad("", "bad key")
                try:
                    each(v)
                except _Bad as b:
                    raise _Bad(f".{k}{b.sub}", b.why) from None
    else:  # no type: anything goes, as in _check
        def check(value: Any) -> None:
            return None
    return check


@functools.cache
def _validator(schema: str) -> Callable[[Any], None]:
    return _compile(SCHEMAS[schema])


def validate(obj: Any, schema: str, run: str | None = None) -> dict[str, Any]:
    """Check a decoded object against ``schema`` (and the run id); returns it."""
    if schema not in SCHEMAS:
        raise MessageError(f"unknown schema {schema!r}")
    if not isinstance(obj, dict):
        raise MessageError("message is not a JSON object")
    if obj.get("schema") != schema:
        raise MessageError(f"expected schema {schema!r}, got {obj.get('schema')!r}")
    if obj.get("v") != VERSION:
        raise MessageError(f"unknown schema version {obj.get('v')!r} (this node reads {VERSION})")
    if run is not None and obj.get("run") != run:
        raise MessageError(f"foreign run id {obj.get('run')!r}")
    try:
        _validator(schema)(obj)
    except _Bad as b:
        raise MessageError(f"{schema}{b.sub}: {b.why}") from None
    return obj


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
WIRES = ("binary", "json")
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


_FAST = {name: _fast_fields(name) for name in BINARY_LAYOUTS}
_FAST_LO = {name: tuple(f[2] for f in fs) for name, fs in _FAST.items()}
_FAST_HI = {name: tuple(f[3] for f in fs) for name, fs in _FAST.items()}
_FAST_KEYS = {name: frozenset(f[0] for f in fs) | ({"node"} if name in _HAS_NODE else set())
              for name, fs in _FAST.items()}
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


def _fast_pack(schema: str, run: str, fields: dict[str, Any]) -> bytes | None:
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
    for name, kind, lo, hi in _FAST[schema]:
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


def _fast_unpack(data: bytes, schema: str, run: str | None) -> dict[str, Any] | None:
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
    return _pack_fields(schema, run, fields)


def _pack_fields(schema: str, run: str, fields: dict[str, Any]) -> bytes:
    """The fast path if it accepts the fields, else the general one (:func:`pack`, :func:`encode_wire`)."""
    data = _fast_pack(schema, run, fields) if schema in _FAST else None
    return data if data is not None else _pack(schema, run, fields)


def _pack(schema: str, run: str, fields: dict[str, Any]) -> bytes:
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


def _unpack(data: bytes, schema: str, run: str | None) -> dict[str, Any]:
    """The object of one binary message (checked by :func:`validate` afterwards)."""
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


def encode_wire(wire: str, schema: str, run: str, **fields: Any) -> bytes:
    """:func:`pack` for ``wire`` "binary" and a schema that has a binary layout, else :func:`encode`."""
    if wire == "binary" and schema in BINARY_LAYOUTS:
        return _pack_fields(schema, run, fields)
    return encode(schema, run, **fields)


def encode(schema: str, run: str, **fields: Any) -> bytes:
    """Build, validate and encode one message."""
    obj = {"schema": schema, "v": VERSION, "run": run, **fields}
    validate(obj, schema, run)
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def decode(data: bytes | bytearray | memoryview, schema: str, run: str | None = None) -> dict[str, Any]:
    """Decode and validate one received message, JSON or (for the schemas of
    :data:`BINARY_LAYOUTS`) binary; raises :class:`MessageError`."""
    if len(data) > MAX_BYTES:
        raise MessageError(f"message of {len(data)} bytes exceeds {MAX_BYTES}")
    if len(data) == 0:
        raise MessageError("empty message")
    if data[0] == BINARY_MARK:
        if schema not in BINARY_LAYOUTS:
            raise MessageError(f"schema {schema!r} has no binary encoding, but the message is binary")
        data = bytes(data)
        obj = _fast_unpack(data, schema, run)
        if obj is not None:
            return obj
        return validate(_unpack(data, schema, run), schema, run)
    try:
        obj = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except MessageError:
        raise
    except (ValueError, RecursionError) as exc:  # not UTF-8, not JSON, or an integer literal past Python's digit limit
        raise MessageError(f"not UTF-8 JSON: {exc}") from None
    return validate(obj, schema, run)


def _reject_constant(name: str) -> float:
    raise MessageError(f"non-finite number {name} in message")
