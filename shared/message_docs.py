"""The field tables of every message schema, as docs/emulator.md holds them: what a client in
another language reads to decode the JSON of every topic. Generated from
:data:`shared.schemas.SCHEMAS` (their ``description`` of each field); ``python -m
shared.message_docs`` prints them, and tests/test_messages.py checks that the documentation
holds exactly this."""

from __future__ import annotations

import json
import math
from typing import Any

from .binary import BINARY_LAYOUTS
from .schemas import INT_MAX, LINK_ROW, SCHEMAS


def _bound(v: float) -> str:
    for val, text in ((2 * math.pi, "2π"), (math.pi / 2, "π/2")):
        if abs(abs(v) - val) < 1e-6:
            return ("−" if v < 0 else "") + text
    return f"{v:g}".replace("-", "−").replace("e+0", "e").replace("e+", "e")


def _values(spec: dict[str, Any]) -> str:
    """The values a field may take, as the documentation writes them."""
    t = spec.get("type")
    if "const" in spec:
        return f"`{json.dumps(spec['const'])}`"
    if "enum" in spec:
        return ", ".join(f"`{json.dumps(v)}`" for v in spec["enum"])
    if t in ("integer", "number"):
        lo, hi = spec.get("minimum"), spec.get("maximum")
        if hi is None or hi == INT_MAX:
            return "" if lo is None else f"≥ {_bound(lo)}"
        if lo is not None and lo == -hi and t == "number":
            return f"±{_bound(hi)}" if not abs(hi - 2 * math.pi) < 1e-6 else "±2π (+1e−9)"
        return f"{_bound(lo)}..{_bound(hi)}" if t == "integer" else f"[{_bound(lo)}, {_bound(hi)}]"
    if t == "string" and "pattern" in spec:
        return f"`{spec['pattern']}`"
    if t == "string" and "maxLength" in spec:
        return f"≤ {spec['maxLength']} characters"
    if t == "array":
        return f"≤ {spec['maxItems']} rows"
    if t == "object":
        return f"keys ≤ {spec['propertyNames']['maxLength']} characters"
    return ""


def field_tables() -> str:
    """The Markdown tables of every schema's fields (name, JSON type, values, binary struct code,
    meaning), as docs/emulator.md holds them (``python -m shared.message_docs`` prints them; a test
    checks that the documentation matches)."""
    out = []
    for name, doc in SCHEMAS.items():
        codes = dict(BINARY_LAYOUTS.get(name, ()))
        out += [f"**`{name}`**: {doc['title']}.", "", "| field | JSON type | values | binary | meaning |",
                "|---|---|---|---|---|"]
        for field, spec in doc["properties"].items():
            t = spec["type"] if spec["type"] != "object" else "object of numbers"
            if name in BINARY_LAYOUTS:
                binary = f"`{codes[field]}`" if field in codes else ("header" if field != "schema" else "header code")
            else:
                binary = "–"
            out.append(f"| `{field}` | {t} | {_values(spec)} | {binary} | {spec['description']} |")
        out.append("")
    out += ["**A row of `link_counts.links`**: one receiving link.", "", "| field | JSON type | values | meaning |",
            "|---|---|---|---|"]
    row_meaning = {"key": "the concrete key received", "rule": "the fault rule that matched it (\"\" for a clean "
                   "link)", "unit": "the unit of its delays", "offered": "messages offered to the link",
                   "dropped": "dropped by it", "delivered": "delivered by it (duplicates included)",
                   "duplicated": "extra copies it made, each due one unit after its original (still pending "
                   "until then)", "reordered": "messages it held back 1.5 units so that the next could overtake "
                   "them (seen_out_of_order counts those overtaken)", "delayed": "messages it gave a delay > 0 "
                   "(delivered late, or still pending)",
                   "pending": "held back, still in flight", "seen_duplicates": "repeated (episode, tick) "
                   "identities the receiver saw", "seen_out_of_order": "out-of-order identities the receiver saw",
                   "exempt": "messages that bypassed its faults and are not counted in offered or delivered (a "
                   "follower's tick 0, whose start it always knows); optional"}
    for field, spec in LINK_ROW["properties"].items():
        out.append(f"| `{field}` | {spec['type']} | {_values(spec)} | {row_meaning[field]} |")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(field_tables(), end="")
