"""The messages of the swarm: how they are encoded and decoded.

Every message is one UTF-8 JSON object (RFC 8259), or, for the four messages of every tick,
the fixed binary layout of ``shared.binary``: no pickle, nothing language-specific, so a plain
zenoh subscriber in any language can decode every topic from the documentation alone
(docs/emulator.md, "Messages"). The schemas, their fields and their validation are in
``shared.schemas``; this module re-exports what the nodes use.

Senders call :func:`encode` (JSON) or :func:`encode_wire` (the node's wire, binary where the
schema has a layout); both validate first, so a node never sends what a receiver would reject.
Receivers call :func:`decode`, which takes either encoding, checks size, syntax, schema,
version, run id, types, finiteness and ranges, and raises :class:`MessageError` on anything
else; the recorder writes every message as JSON (a binary one as the JSON of its decoded
object).
"""

from __future__ import annotations

import json
from typing import Any

from .binary import BINARY_CODES, BINARY_LAYOUTS, BINARY_MARK, pack, pack_fields, unpack
from .keys import sender_of
from .schemas import (
    DESCRIPTIONS,
    INT_MAX,
    LINKS_PER_MESSAGE,
    MAX_BYTES,
    NODE_PATTERN,
    RUN_PATTERN,
    SCHEMAS,
    VERSION,
    MessageError,
    validate,
)

__all__ = ["BINARY_CODES", "BINARY_LAYOUTS", "BINARY_MARK", "DESCRIPTIONS", "INT_MAX", "LINKS_PER_MESSAGE",
           "MAX_BYTES", "NODE_PATTERN", "RUN_PATTERN", "SCHEMAS", "VERSION", "WIRES", "MessageError", "decode",
           "encode", "encode_wire", "pack", "validate"]

WIRES = ("binary", "json")
"""The encodings a node can send in (``--wire``); every node reads both."""


def encode_wire(wire: str, schema: str, run: str, **fields: Any) -> bytes:
    """:func:`pack` for ``wire`` "binary" and a schema that has a binary layout, else :func:`encode`."""
    if wire == "binary" and schema in BINARY_LAYOUTS:
        return pack_fields(schema, run, fields)
    return encode(schema, run, **fields)


def encode(schema: str, run: str, **fields: Any) -> bytes:
    """Build, validate and encode one message as JSON."""
    obj = {"schema": schema, "v": VERSION, "run": run, **fields}
    validate(obj, schema, run)
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def decode(data: bytes | bytearray | memoryview, schema: str, run: str | None = None,
           key: str | None = None) -> dict[str, Any]:
    """Decode and validate one received message, JSON or (for the schemas of
    :data:`BINARY_LAYOUTS`) binary; raises :class:`MessageError`.

    ``key``: the key it arrived on. A key that names its sender (``follower/<node>/...``,
    ``status/<node>``, ``links/<node>``, :func:`shared.keys.sender_of`) must name the node of the
    message's ``node`` field: the leader books an ``ack`` by that field, so a message published on
    another node's key would otherwise count for the wrong node."""
    obj = _decode(data, schema, run)
    if key is not None:
        try:
            named = sender_of(key)
        except ValueError:
            raise MessageError(f"key {key!r} carries no message") from None
        if named is not None and obj.get("node") != named:
            raise MessageError(f"{schema} of node {obj.get('node')!r} on the key of node {named!r}")
    return obj


def _decode(data: bytes | bytearray | memoryview, schema: str, run: str | None) -> dict[str, Any]:
    if len(data) > MAX_BYTES:
        raise MessageError(f"message of {len(data)} bytes exceeds {MAX_BYTES}")
    if len(data) == 0:
        raise MessageError("empty message")
    if data[0] == BINARY_MARK:
        if schema not in BINARY_LAYOUTS:
            raise MessageError(f"schema {schema!r} has no binary encoding, but the message is binary")
        return unpack(bytes(data), schema, run)
    try:
        obj = json.loads(bytes(data).decode("utf-8"), parse_constant=_reject_constant)
    except MessageError:
        raise
    except (ValueError, RecursionError) as exc:  # not UTF-8, not JSON, or an integer literal past Python's digit limit
        raise MessageError(f"not UTF-8 JSON: {exc}") from None
    return validate(obj, schema, run)


def _reject_constant(name: str) -> float:
    raise MessageError(f"non-finite number {name} in message")
