"""The versioned message schemas of the swarm, and their validation.

Each schema in :data:`SCHEMAS` is a JSON Schema (draft 2020-12) document; the recorder registers
the same documents as the MCAP channels' schemas, and every field carries its meaning in its
``description`` (docs/emulator.md prints them as tables, ``python -m shared.message_docs``).
Every message carries

- ``schema``: the schema name (e.g. ``"leader_state"``),
- ``v``: the schema version (an integer; this module reads version :data:`VERSION`),
- ``run``: the run id, which must equal the receiver's run id.

:func:`validate` checks a decoded object against its schema: types, finiteness, ranges,
patterns, required and unknown fields, the schema name, version and run id; it raises
:class:`MessageError`. Angles are radians, positions metres, times seconds. Roll and command
fields are indices on C and on the relative actions (see ``swarm/grid.py``): ``roll`` 0..4 is
−30°..+30°, ``command``/``action`` 0..2 is −15°, hold, +15° relative to the current roll.

The checks exist twice: :func:`check_plain`, a plain recursive walk of the schema (the
reference), and the closures :func:`validate` compiles once per schema (the hot path of every
received message); tests/test_messages.py checks that both accept and reject the same messages
with the same words. How the objects travel (JSON or the binary layout) is ``shared.messages``'
and ``shared.binary``'s business.
"""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Callable
from typing import Any

VERSION = 1
MAX_BYTES = 64 * 1024
"""Largest accepted message."""
RUN_PATTERN = "^[A-Za-z0-9_-]{1,32}$"
NODE_PATTERN = "^[A-Za-z0-9_.-]{1,64}$"


class MessageError(ValueError):
    """A received message that fails validation; the message is dropped."""


def _ranged(kind: str, lo: float | None, hi: float | None) -> dict[str, Any]:
    """A JSON Schema number or integer, with its bounds where given."""
    d: dict[str, Any] = {"type": kind}
    if lo is not None:
        d["minimum"] = lo
    if hi is not None:
        d["maximum"] = hi
    return d


def _num(lo: float | None = None, hi: float | None = None) -> dict[str, Any]:
    return _ranged("number", lo, hi)


INT_MAX = 2 ** 63 - 1
"""The largest integer a message may carry in any integer field (int64, as TOML and the
kernels take them): a larger one would overflow where a node uses it."""


def _int(lo: int | None = 0, hi: int | None = INT_MAX) -> dict[str, Any]:
    return _ranged("integer", lo, hi)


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
                   "unit": {"type": "string", "enum": ["ticks", "ms"]}, **{c: _int() for c in _LINK_COUNTS},
                   "exempt": _int()},
    "required": ["key", "rule", "unit", *_LINK_COUNTS]}
"""One link in a ``link_counts`` message: its key, the rule that faults it ("" for a clean link),
the unit of its delays, what it injected (dropped, duplicated, reordered, delayed), what it
delivered, what is still in flight (pending), what the receiver observed in what was
delivered (repeated and out-of-order (episode, tick) identities), and (optional: absent in
recordings made before 2026-12-14) what bypassed its faults (exempt)."""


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
    "follower_state.x": "position at the tick, before the tick's step: what z is built from, world frame [m]",
    "follower_state.y": "position at the tick, before the tick's step, world frame [m]",
    "follower_state.psi": "heading ψ at the tick, before the tick's step [rad]",
    "follower_state.roll": "roll index on C at the tick, before the tick's step: 0 −30°, 1 −15°, 2 0°, 3 +15°, "
    "4 +30°",
    "follower_state.learning": "whether the UAV still learns this episode (false once it has left X²)",
    "leader_tick": "the tick of the newest leader broadcast the follower holds",
    "staleness": "ticks since that broadcast (0 on a lossless link)",
    "agent": "whose transition: \"leader\" or \"follower\" (binary: 0 or 1)",
    "transition.tick": "the tick at which the step began", "action": f"the action of the step: {_CMD}",
    "x2": "position after the step [m]", "y2": "position after the step [m]", "psi2": "heading after the step [rad]",
    "end_roll": "the roll angle φ′ at the end of the step [rad] (an angle, not an index on C)",
    "ack.followers": "UAVs the node flies", "ack.learning": "how many of them still learn this episode",
    "clock.tick": "0 at start and done, steps at end", "phase": "start: the episode begins; end: it ended; done: "
    "the run is over (episode: the episodes flown)", "episodes": "episodes of the run", "steps": "steps per episode",
    "clock.followers": "follower nodes the leader waits for", "gamma.episode": "the episode at whose start the "
    "table was evaluated; the run's last Γ has episode = episodes: the final table, after the last episode",
    "gamma_ave": "Γ_Ave (4.1) of the table's greedy policy", "sigma": "σ of Γ (ddof = 1)",
    "n": "trajectories flown", "link_counts.role": "the sending node's role",
    "link_counts.pid": "the sending process's id: a node restarted under its name counts afresh, and each "
    "process's last report counts (optional: absent in recordings made before 2026-12-14)",
    "seed": "the fault configuration's seed", "final": "the last report, sent as the node leaves",
    "links": "the node's receiving links (rows below)",
    "status.role": "the sending node's role", "pid": "its process id", "state": "its state",
    "counters": "its counters by name (node-specific)",
}
"""What each field means: ``"<schema>.<field>"`` where a field means something of its own in
that schema, else ``"<field>"``. Copied into :data:`SCHEMAS` (``description``)."""


def _schema(name: str, title: str, props: dict[str, Any], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    allp = {**COMMON, "schema": {"type": "string", "const": name}, **props}
    for field, spec in allp.items():
        text = DESCRIPTIONS.get(f"{name}.{field}", DESCRIPTIONS.get(field))
        if text is None:  # pragma: no cover - a field added without saying what it means
            raise AssertionError(f"no description for {name}.{field}")
        allp[field] = {**spec, "description": text}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"flocking/{name}/v{VERSION}",
            "title": title, "type": "object", "properties": allp, "required": sorted(set(allp) - set(optional)),
            "additionalProperties": False}


SCHEMAS: dict[str, dict[str, Any]] = {
    "leader_state": _schema("leader_state", "Leader state at tick k and the command it holds over [k, k+1)", {
        "episode": _int(), "tick": _int(), "x": POS, "y": POS, "psi": ANGLE, "roll": ROLL, "command": REL,
        "time": _num(0, None)}),
    "follower_state": _schema("follower_state", "A follower's state at a tick (before the tick's step) and the system "
                              "state z built from it", {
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
        "links": {"type": "array", "maxItems": LINKS_PER_MESSAGE, "items": LINK_ROW}, "pid": _int()},
        optional=("pid",)),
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


def check_plain(value: Any, spec: dict[str, Any], path: str) -> None:
    """Check ``value`` against the schema node ``spec`` (``path`` names it in the error); raises
    :class:`MessageError`. The plain reference of the compiled checks of :func:`validate`."""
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
            check_plain(v, spec["items"], f"{path}[{i}]")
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
                    check_plain(v, props[k], f"{path}.{k}")
        elif isinstance(spec.get("additionalProperties"), dict):
            max_key = spec.get("propertyNames", {}).get("maxLength")
            for k, v in value.items():
                if not isinstance(k, str) or (max_key is not None and len(k) > max_key):
                    raise MessageError(f"{path}: bad key")
                check_plain(v, spec["additionalProperties"], f"{path}.{k}")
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
    """The checks of :func:`check_plain` for ``spec``, resolved once into closures (the hot path of every
    received message). Raises :class:`_Bad`; :func:`check_plain` stays the plain reference, and the tests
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
    else:  # no type: anything goes, as in check_plain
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

