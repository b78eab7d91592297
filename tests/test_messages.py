"""Message schemas: valid messages round-trip; every decoder rejects hostile input with the
project's own MessageError and nothing else (property-based, hypothesis)."""

from __future__ import annotations

import json
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.keys import Keys, node_of, schema_of, sender_of
from shared.messages import (
    BINARY_CODES,
    BINARY_LAYOUTS,
    MAX_BYTES,
    SCHEMAS,
    VERSION,
    MessageError,
    decode,
    encode,
    encode_wire,
    pack,
)

RUN = "r1"
VALID = {
    "leader_state": dict(episode=0, tick=3, x=1.0, y=-2.0, psi=0.1, roll=2, command=1, time=1.5),
    "follower_state": dict(node="f0", follower=0, episode=1, tick=3, x=1.0, y=2.0, psi=0.1, roll=4, z1=1.0, z2=2.0,
                           z3=0.3, cost=1.0, learning=True, leader_tick=3, staleness=0),
    "transition": dict(node="f0", agent="follower", follower=2, episode=1, tick=3, x=1.0, y=2.0, psi=0.1, roll=0,
                       action=2, x2=10.0, y2=2.5, psi2=0.0, end_roll=-0.26),
    "ack": dict(node="f0", episode=1, tick=3, followers=5, learning=4),
    "clock": dict(episode=1, tick=0, phase="start", episodes=20, steps=30, followers=5),
    "gamma": dict(node="evaluator", episode=1, gamma_ave=7.5, sigma=5.1, n=1000),
    "status": dict(node="planner", role="planner", pid=123, state="running", counters={"passes": 3.0}, time=2.0),
    "link_counts": dict(node="leader", role="leader", seed=3, final=True, time=2.5, links=[
        dict(key="flock/r1/follower/f0/ack", rule="follower->leader", unit="ticks", offered=31, dropped=15,
             delivered=17, duplicated=1, reordered=0, delayed=0, pending=0, seen_duplicates=1, seen_out_of_order=0),
        dict(key="flock/r1/status/planner", rule="", unit="ticks", offered=4, dropped=0, delivered=4, duplicated=0,
             reordered=0, delayed=0, pending=0, seen_duplicates=0, seen_out_of_order=0)]),
}


def test_every_schema_has_a_valid_example_that_round_trips():
    assert set(VALID) == set(SCHEMAS)
    for schema, fields in VALID.items():
        data = encode(schema, RUN, **fields)
        msg = decode(data, schema, RUN)
        assert msg == {"schema": schema, "v": VERSION, "run": RUN, **fields}
        assert json.loads(data) == msg  # plain JSON: any language can read it


@pytest.mark.parametrize("schema", sorted(VALID))
def test_hostile_variants_are_rejected(schema):
    good = {"schema": schema, "v": VERSION, "run": RUN, **VALID[schema]}
    bad = [
        b"", b"x" * (MAX_BYTES + 1), b"\xff\xfe", b"[]", b"null", b"{", json.dumps({**good, "v": 2}).encode(),
        json.dumps({**good, "run": "other"}).encode(), json.dumps({**good, "schema": "nope"}).encode(),
        json.dumps({**good, "extra": 1}).encode(),
    ]
    for key in VALID[schema]:
        missing = dict(good)
        missing.pop(key)
        bad.append(json.dumps(missing).encode())
        bad.append(json.dumps({**good, key: [1, 2]}).encode())
        if isinstance(good[key], float):
            bad.append(json.dumps({**good, key: math.nan}).encode())  # JSON's non-standard NaN
            bad.append(json.dumps({**good, key: math.inf}).encode())
    if "roll" in good:
        bad.append(json.dumps({**good, "roll": 5}).encode())
    for data in bad:
        with pytest.raises(MessageError):
            decode(data, schema, RUN)


def test_link_rows_are_checked_item_by_item():
    good = {"schema": "link_counts", "v": VERSION, "run": RUN, **VALID["link_counts"]}
    row = good["links"][0]
    bad_rows = [{**row, "dropped": -1}, {**row, "offered": 1.5}, {**row, "unit": "s"}, {**row, "extra": 0},
                {k: v for k, v in row.items() if k != "pending"}, {**row, "key": "k" * 201}, "row"]
    for r in bad_rows:
        with pytest.raises(MessageError):
            decode(json.dumps({**good, "links": [good["links"][1], r]}).encode(), "link_counts", RUN)
    with pytest.raises(MessageError, match="more than"):
        decode(json.dumps({**good, "links": [row] * 101}).encode(), "link_counts", RUN)
    assert decode(json.dumps({**good, "links": []}).encode(), "link_counts", RUN)["links"] == []


def test_numbers_past_float64_and_integers_past_int64_are_message_errors():
    """A JSON literal of hundreds of digits (math.isfinite raises OverflowError on it) or
    thousands (past Python's digit limit, a ValueError), or an integer beyond int64, is dropped
    and counted like any invalid message, in a number field, an integer field or a counter."""
    from shared.schemas import INT_MAX

    def raw(schema: str, key: str, literal: str) -> bytes:
        good = {"schema": schema, "v": VERSION, "run": RUN, **VALID[schema], key: 0}
        return json.dumps(good).replace(f'"{key}": 0', f'"{key}": {literal}').encode()

    for key in ("x", "episode", "time"):
        for literal in ("1" + "0" * 400, "-" + "9" * 400, "1" + "0" * 5000):
            with pytest.raises(MessageError):
                decode(raw("leader_state", key, literal), "leader_state", RUN)
    with pytest.raises(MessageError, match="above"):
        decode(raw("leader_state", "episode", str(INT_MAX + 1)), "leader_state", RUN)
    assert decode(raw("leader_state", "time", str(INT_MAX + 1)), "leader_state", RUN)["time"] == INT_MAX + 1
    for schema in SCHEMAS:  # every integer field has the int64 bound, whatever its minimum
        for key, spec in SCHEMAS[schema]["properties"].items():
            if spec["type"] == "integer" and "const" not in spec:
                assert spec["maximum"] <= INT_MAX, (schema, key)
    with pytest.raises(MessageError, match="above"):
        decode(raw("clock", "steps", str(2 ** 70)), "clock", RUN)
    assert decode(raw("leader_state", "episode", str(INT_MAX)), "leader_state", RUN)["episode"] == INT_MAX
    status = {"schema": "status", "v": VERSION, "run": RUN, **VALID["status"]}
    body = json.dumps({**status, "counters": {"a": 0}}).replace('"a": 0', '"a": ' + "9" * 400).encode()
    with pytest.raises(MessageError, match="not finite"):
        decode(body, "status", RUN)
    with pytest.raises(MessageError, match="bad key"):
        decode(json.dumps({**status, "counters": {"k" * 65: 1.0}}).encode(), "status", RUN)


def test_the_channel_schemas_pin_the_schema_name_and_version():
    """A generic JSON Schema validator reading a recording's channel schemas refuses another
    version or another schema's name, as decode() does."""
    for name, doc in SCHEMAS.items():
        assert doc["properties"]["schema"]["const"] == name and doc["properties"]["v"]["const"] == VERSION
    from shared.schemas import check_plain

    good = {"schema": "gamma", "v": VERSION, "run": RUN, **VALID["gamma"]}
    for bad in ({**good, "v": 2}, {**good, "schema": "clock"}):
        with pytest.raises(MessageError, match="is not"):
            check_plain(bad, SCHEMAS["gamma"], "gamma")


def test_encode_refuses_invalid_fields():
    with pytest.raises(MessageError):
        encode("leader_state", RUN, **{**VALID["leader_state"], "x": math.nan})
    with pytest.raises(MessageError):
        encode("leader_state", RUN, **{**VALID["leader_state"], "command": 3})


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
                           lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=4),
                           max_leaves=20)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.sampled_from(sorted(SCHEMAS)))
def test_random_bytes_raise_only_message_errors(data, schema):
    try:
        out = decode(data, schema, RUN)
    except MessageError:
        return  # the only exception a decoder may raise; anything else fails the test
    assert out["schema"] == schema and out["run"] == RUN


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(VALID)), st.data())
def test_mutated_valid_messages_raise_only_message_errors(schema, data):
    msg = {"schema": schema, "v": VERSION, "run": RUN, **VALID[schema]}
    key = data.draw(st.sampled_from(sorted(msg)))
    msg[key] = data.draw(json_values)
    raw = json.dumps(msg).encode()
    try:
        out = decode(raw, schema, RUN)
    except MessageError:
        return
    # whatever gets through satisfies the schema: re-encoding it is accepted too
    assert encode(schema, RUN, **{k: v for k, v in out.items() if k not in ("schema", "v", "run")})


def test_keys_name_their_schema_and_node():
    k = Keys("run-1")
    for bad in ("flock/r/follower/x/bogus", "flock/r", "flock/r/alive/leader/leader", "other/r/clock"):
        with pytest.raises(ValueError):
            schema_of(bad)
        with pytest.raises(ValueError):
            node_of(bad)
    import zenoh  # the planner's transition keys match no status or link counts, whatever a node's name

    for other in (k.status("transition"), k.links("transition"), k.ack("transition"), k.follower_state("x")):
        assert not zenoh.KeyExpr(k.follower_transitions).intersects(zenoh.KeyExpr(other)), other
    assert zenoh.KeyExpr(k.follower_transitions).intersects(zenoh.KeyExpr(k.follower_transition("transition")))
    assert schema_of(k.leader_state) == "leader_state" and node_of(k.leader_state) == "leader"
    assert schema_of(k.follower_state("f3")) == "follower_state" and node_of(k.follower_state("f3")) == "f3"
    assert schema_of(k.ack("f3")) == "ack" and schema_of(k.gamma) == "gamma" and schema_of(k.clock) == "clock"
    assert schema_of(k.status("planner")) == "status" and node_of(k.status("planner")) == "planner"
    assert schema_of(k.links("f3")) == "link_counts" and node_of(k.links("f3")) == "f3"
    with pytest.raises(ValueError):
        Keys("bad run/id")
    with pytest.raises(ValueError):
        k.follower_state("a/b")
    with pytest.raises(ValueError):
        schema_of("other/run/x")


def test_a_message_on_the_key_of_another_node_is_refused():
    """The leader books an ack by its `node` field: on the key of f1 it must say f1."""
    k = Keys(RUN)
    assert [sender_of(key) for key in (k.ack("f1"), k.follower_state("f1"), k.follower_transition("f1"),
                                       k.status("p"), k.links("p"))] == ["f1", "f1", "f1", "p", "p"]
    assert [sender_of(key) for key in (k.leader_state, k.leader_transition, k.clock, k.gamma)] == [None] * 4
    with pytest.raises(ValueError):
        sender_of(f"{k.base}/alive/follower/f1")
    for wire in ("binary", "json"):
        for schema in ("ack", "follower_state", "transition"):
            data = encode_wire(wire, schema, RUN, **{**VALID[schema], "node": "f2"})
            key = {"ack": k.ack, "follower_state": k.follower_state, "transition": k.follower_transition}[schema]
            assert decode(data, schema, RUN, key=key("f2"))["node"] == "f2"
            assert decode(data, schema, RUN)["node"] == "f2"  # no key given: no check
            with pytest.raises(MessageError, match="transition of node 'f2' on the key of node 'f1'"
                               if schema == "transition" else "on the key of node 'f1'"):
                decode(data, schema, RUN, key=key("f1"))
    status = encode("status", RUN, **VALID["status"])
    assert decode(status, "status", RUN, key=k.status(VALID["status"]["node"]))
    with pytest.raises(MessageError, match="on the key of node"):
        decode(status, "status", RUN, key=k.status("someone-else"))
    # the leader's transition names the leader node, whatever its name: its key names no node
    lead = encode("transition", RUN, **{**VALID["transition"], "node": "leader-2", "agent": "leader"})
    assert decode(lead, "transition", RUN, key=k.leader_transition)["node"] == "leader-2"
    with pytest.raises(MessageError, match="carries no message"):
        decode(lead, "transition", RUN, key=f"{k.base}/bogus")


def _verdict(fn):
    try:
        fn()
    except MessageError as exc:
        return str(exc)
    return None


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(VALID)), st.data())
def test_the_compiled_validator_agrees_with_the_plain_reference(schema, data):
    """shared.schemas compiles each schema into closures for speed; the recursive check_plain is its
    plain reference. On valid and mutated messages both accept the same and say the same words."""
    from shared.schemas import check_plain

    msg = {"schema": schema, "v": VERSION, "run": RUN, **VALID[schema]}
    for _ in range(data.draw(st.integers(0, 2))):
        key = data.draw(st.sampled_from(sorted(msg) + ["extra"]))
        msg[key] = data.draw(json_values)
    if msg.get("schema") != schema or msg.get("v") != VERSION or msg.get("run") != RUN:
        return  # rejected before the schema is looked at, by both
    from shared.schemas import validate

    assert _verdict(lambda: validate(msg, schema, RUN)) == _verdict(lambda: check_plain(msg, SCHEMAS[schema], schema))


def test_the_compiled_validator_rejects_what_the_reference_rejects():
    from shared.schemas import check_plain, validate

    good = {"schema": "leader_state", "v": VERSION, "run": RUN, **VALID["leader_state"]}
    for bad in ({**good, "roll": 7}, {**good, "x": "1"}, {**good, "tick": True}, {**good, "more": 1}):
        ours = _verdict(lambda b=bad: validate(b, "leader_state", RUN))
        plain = _verdict(lambda b=bad: check_plain(b, SCHEMAS["leader_state"], "leader_state"))
        assert ours is not None and ours == plain


# --- the binary encoding of the tick's messages ------------------------------------------

# the layouts as the module docstring documents them, written out here independently of
# shared.messages.BINARY_LAYOUTS: a client that reads only the documentation decodes this way
DOC_LAYOUT = {
    "leader_state": (1, False, "<IIdddBBd", ("episode", "tick", "x", "y", "psi", "roll", "command", "time")),
    "follower_state": (2, True, "<IIIdddBddddBII", ("follower", "episode", "tick", "x", "y", "psi", "roll", "z1",
                                                    "z2", "z3", "cost", "learning", "leader_tick", "staleness")),
    "transition": (3, True, "<BIIIdddBBdddd", ("agent", "follower", "episode", "tick", "x", "y", "psi", "roll",
                                               "action", "x2", "y2", "psi2", "end_roll")),
    "ack": (4, True, "<IIII", ("episode", "tick", "followers", "learning")),
}


def _doc_decode(data: bytes) -> dict:
    import struct

    assert data[0] == 0xB1
    schema = {v[0]: k for k, v in DOC_LAYOUT.items()}[data[1]]
    code, has_node, fmt, names = DOC_LAYOUT[schema]
    out = {"schema": schema, "v": data[2]}
    at = 4 + data[3]
    out["run"] = data[4:at].decode("ascii")
    if has_node:
        out["node"] = data[at + 1:at + 1 + data[at]].decode("ascii")
        at += 1 + data[at]
    assert len(data) - at == struct.calcsize(fmt)
    out.update(zip(names, struct.unpack(fmt, data[at:]), strict=True))
    if schema == "transition":
        out["agent"] = ("leader", "follower")[out["agent"]]
    if schema == "follower_state":
        out["learning"] = bool(out["learning"])
    return out


@pytest.mark.parametrize("schema", sorted(BINARY_LAYOUTS))
def test_binary_messages_round_trip_and_decode_from_the_documentation_alone(schema):
    fields = VALID[schema]
    data = pack(schema, RUN, **fields)
    assert data[:1] == b"\xb1" and data[1] == BINARY_CODES[schema]
    as_json = decode(encode(schema, RUN, **fields), schema, RUN)
    assert decode(data, schema, RUN) == as_json == {"schema": schema, "v": VERSION, "run": RUN, **fields}
    assert _doc_decode(data) == as_json
    assert len(data) < len(encode(schema, RUN, **fields)) / 2
    assert encode_wire("binary", schema, RUN, **fields) == data
    assert encode_wire("json", schema, RUN, **fields) == encode(schema, RUN, **fields)


def test_only_the_tick_messages_have_a_binary_encoding():
    assert set(BINARY_LAYOUTS) == {"leader_state", "follower_state", "transition", "ack"}
    assert encode_wire("binary", "clock", RUN, **VALID["clock"]) == encode("clock", RUN, **VALID["clock"])
    with pytest.raises(MessageError, match="no binary encoding"):
        pack("clock", RUN, **VALID["clock"])
    fake_clock = b"\xb1\x01\x01" + bytes((len(RUN),)) + RUN.encode() + b"\x00" * 46
    with pytest.raises(MessageError, match="no binary encoding"):
        decode(fake_clock, "clock", RUN)


def test_pack_refuses_what_encode_refuses_and_what_does_not_fit():
    with pytest.raises(MessageError):
        pack("leader_state", RUN, **{**VALID["leader_state"], "x": math.nan})
    with pytest.raises(MessageError):
        pack("leader_state", RUN, **{**VALID["leader_state"], "command": 3})
    with pytest.raises(MessageError, match="does not fit"):
        pack("ack", RUN, **{**VALID["ack"], "tick": 2 ** 32})
    assert decode(encode("ack", RUN, **{**VALID["ack"], "tick": 2 ** 32}), "ack", RUN)["tick"] == 2 ** 32


@pytest.mark.parametrize("schema", sorted(BINARY_LAYOUTS))
def test_hostile_binary_variants_are_rejected(schema):
    import struct

    good = pack(schema, RUN, **VALID[schema])
    head = 4 + len(RUN) + (1 + len(VALID[schema].get("node", "")) if "node" in VALID[schema] else 0)
    code, _, fmt, names = DOC_LAYOUT[schema]
    values = list(struct.unpack(fmt, good[head:]))

    def with_field(name, value):
        v = list(values)
        v[names.index(name)] = value
        return good[:head] + struct.pack(fmt, *v)

    bad = [good[:3], good[:head], good[:-1], good + b"\x00",
           good[:1] + bytes((9,)) + good[2:],                       # unknown schema code
           good[:1] + bytes((code % 4 + 1,)) + good[2:],            # another schema's code
           good[:2] + bytes((VERSION + 1,)) + good[3:],             # unknown version
           pack(schema, "other", **VALID[schema]),                  # foreign run
           good[:4] + b"\xff" + good[5:]]                           # run id not ASCII
    if "x" in names:
        bad.append(with_field("x", math.nan))
    if "roll" in names:
        bad.append(with_field("roll", 5))
    if schema == "transition":
        bad.append(with_field("agent", 2))
    if schema == "follower_state":
        bad.append(with_field("learning", 2))
        bad.append(with_field("cost", -1.0))
    for data in bad:
        with pytest.raises(MessageError):
            decode(data, schema, RUN)


def _mutated(good: bytes, data, least_changes: int, least_length: int) -> bytes:
    """``good`` with up to 4 bytes overwritten (at least ``least_changes``), then maybe cut to
    ``least_length`` bytes or more."""
    raw = bytearray(good)
    for _ in range(data.draw(st.integers(least_changes, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    if data.draw(st.booleans()):
        raw = raw[:data.draw(st.integers(least_length, len(raw)))]
    return bytes(raw)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(BINARY_LAYOUTS)), st.data())
def test_mutated_binary_messages_raise_only_message_errors(schema, data):
    raw = _mutated(pack(schema, RUN, **VALID[schema]), data, 1, 0)
    try:
        out = decode(raw, schema, RUN)
    except MessageError:
        return
    # whatever gets through satisfies the schema, in both encodings
    fields = {k: v for k, v in out.items() if k not in ("schema", "v", "run")}
    assert decode(pack(schema, RUN, **fields), schema, RUN) == out == decode(encode(schema, RUN, **fields), schema,
                                                                              RUN)


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=200), st.sampled_from(sorted(SCHEMAS)))
def test_random_binary_marked_bytes_raise_only_message_errors(data, schema):
    try:
        out = decode(b"\xb1" + data, schema, RUN)
    except MessageError:
        return
    assert out["schema"] == schema and out["run"] == RUN


def test_the_wire_comes_from_the_flag_then_the_environment():
    from nodes.common import wire_of

    assert wire_of(None, {}) == "binary"
    assert wire_of(None, {"FLOCK_WIRE": "json"}) == "json"
    assert wire_of("binary", {"FLOCK_WIRE": "json"}) == "binary"
    with pytest.raises(ValueError, match="FLOCK_WIRE"):
        wire_of(None, {"FLOCK_WIRE": "pickle"})


def test_the_layout_table_in_the_documentation_matches_the_code():
    """docs/emulator.md's table of the binary layout (what a client in another language reads):
    each schema's fields, struct format and byte count agree with shared.messages."""
    import re
    import struct
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "emulator.md").read_text()
    rows = re.findall(r"^\| `(\w+)` \| (.+?) \(`(<\w+)`, (\d+) bytes\) \|$", doc, re.M)
    assert {r[0] for r in rows} == set(BINARY_LAYOUTS)
    for schema, fields, fmt, size in rows:
        names = re.sub(r"\s*\([^)]*\)", "", fields).split(", ")  # "learning (0/1)" -> "learning"
        assert names == [n for n, _ in BINARY_LAYOUTS[schema]], schema
        assert fmt == "<" + "".join(c for _, c in BINARY_LAYOUTS[schema]) == DOC_LAYOUT[schema][2], schema
        assert int(size) == struct.calcsize(fmt), (schema, size, struct.calcsize(fmt))
    codes = dict(re.findall(r"(\d) `(\w+)`", doc.split("schema code:", 1)[1].split("|", 1)[0]))
    assert {name: int(c) for c, name in codes.items()} == BINARY_CODES


def test_the_field_tables_in_the_documentation_are_the_generated_ones():
    """docs/emulator.md holds every schema's field table as `python -m shared.message_docs` prints it,
    and every field of every schema says what it means."""
    from pathlib import Path

    from shared.message_docs import field_tables

    doc = (Path(__file__).resolve().parents[1] / "docs" / "emulator.md").read_text()
    start = doc.index("<!-- fields: generated by `python -m shared.message_docs` -->\n") + len(
        "<!-- fields: generated by `python -m shared.message_docs` -->\n")
    assert doc[start:doc.index("<!-- end of the generated fields -->")] == field_tables()
    for name, schema in SCHEMAS.items():
        for field, spec in schema["properties"].items():
            assert spec["description"] and f"| `{field}` |" in field_tables(), (name, field)


def test_an_integer_written_with_a_fraction_is_refused():
    """The documented rule a JSON Schema validator would not apply: 1.0 is not an integer."""
    good = {"schema": "ack", "v": VERSION, "run": RUN, **VALID["ack"]}
    with pytest.raises(MessageError, match="expected an integer"):
        decode(json.dumps({**good, "tick": 3.0}).encode(), "ack", RUN)


# --- the fast paths of the binary encoding agree with the general one ----------------------

def _outcome(fn):
    """What a codec call gives: ("ok", value, key order) or ("error", its words)."""
    try:
        out = fn()
    except MessageError as exc:
        return ("error", str(exc))
    return ("ok", out, list(out) if isinstance(out, dict) else None)


def _general_decode(data: bytes, schema: str, run: str | None):
    """decode() without the fast path: JSON as decode() takes it, binary unpacked then validated."""
    from shared.binary import unpack_general
    from shared.schemas import validate

    if data[:1] != b"\xb1":
        return decode(data, schema, run)
    return validate(unpack_general(data, schema, run), schema, run)


field_values = (st.integers(-3, 6) | st.integers(2 ** 32 - 2, 2 ** 32 + 1) | st.floats() | st.booleans()
                | st.sampled_from(["leader", "follower", "f0", "bad name", "é", ""]) | st.none()
                | st.sampled_from([["f0"], {"f0": 1}, bytearray(b"f0"), b"f0"]))  # unhashable and bytes names too


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(sorted(BINARY_LAYOUTS)), st.sampled_from([RUN, "other", "bad run", None]), st.data())
def test_fast_binary_decoding_accepts_exactly_what_the_general_path_accepts(schema, run, data):
    """decode() takes a fast path for binary messages; it must give what the general path gives
    (unpack, then validate against the schema): the same object in the same key order, or the
    same error, on valid, mutated and truncated messages, with or without the receiver's run id."""
    raw = _mutated(pack(schema, RUN, **VALID[schema]), data, 0, 1)
    assert _outcome(lambda: decode(raw, schema, run)) == _outcome(lambda: _general_decode(raw, schema, run))


@pytest.mark.parametrize("schema", sorted(BINARY_LAYOUTS))
def test_fast_binary_decoding_is_taken_and_rejects_each_bad_field(schema):
    """The fast path really is taken for a valid message, and refuses (handing over to the
    general path, which raises) a value just outside each field's bounds."""
    import struct

    from shared.binary import FAST, fast_unpack

    good = pack(schema, RUN, **VALID[schema])
    assert fast_unpack(good, schema, RUN) == decode(good, schema, RUN) == _general_decode(good, schema, RUN)
    code, has_node, fmt, names = DOC_LAYOUT[schema]
    head = 4 + len(RUN) + (1 + len(VALID[schema]["node"]) if has_node else 0)
    values = list(struct.unpack(fmt, good[head:]))
    for i, (name, kind, lo, hi) in enumerate(FAST[schema]):
        outside = [math.nan, math.inf, -math.inf] if kind == "f" else []
        if kind == "f" and lo > -1e300:
            outside.append(lo - abs(lo) * 1e-9 - 1e-9)
        if kind == "f" and hi < 1e300:
            outside.append(hi + abs(hi) * 1e-9 + 1e-9)
        if kind != "f" and hi < (2 ** 32 - 1 if fmt[1 + i] == "I" else 255):
            outside.append(hi + 1)
        for v in outside:
            bad = good[:head] + struct.pack(fmt, *(values[:i] + [v] + values[i + 1:]))
            assert fast_unpack(bad, schema, RUN) is None, (name, v)
            with pytest.raises(MessageError):
                decode(bad, schema, RUN)


@settings(max_examples=500, deadline=None)
@given(st.sampled_from(sorted(BINARY_LAYOUTS)), st.sampled_from([RUN, "bad run", "é", ["r1"], b"r1"]), st.data())
def test_fast_binary_packing_accepts_exactly_what_the_general_path_accepts(schema, run, data):
    """pack() takes a fast path; with any field replaced, removed or added it must give the
    general path's bytes or raise its error."""
    from shared.binary import pack_general

    fields = dict(VALID[schema])
    for _ in range(data.draw(st.integers(0, 3))):
        key = data.draw(st.sampled_from(sorted(fields) + ["extra"]))
        if data.draw(st.integers(0, 5)) == 0:
            fields.pop(key, None)
        else:
            fields[key] = data.draw(field_values)
    assert _outcome(lambda: pack(schema, run, **fields)) == _outcome(lambda: pack_general(schema, run, fields))


def test_fast_binary_packing_is_taken_for_valid_fields():
    from shared.binary import fast_pack, pack_general

    for schema in BINARY_LAYOUTS:
        fast = fast_pack(schema, RUN, dict(VALID[schema]))
        assert fast is not None and fast == pack_general(schema, RUN, dict(VALID[schema]))
    # an integer where a number is expected is valid, and packs as the float
    f = {**VALID["leader_state"], "x": 3}
    assert fast_pack("leader_state", RUN, f) == pack_general("leader_state", RUN, f) == pack(
        "leader_state", RUN, **{**f, "x": 3.0})
