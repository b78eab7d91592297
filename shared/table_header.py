"""The header of a shared Q-table segment: its byte layout, and the checks of a segment's name,
run id and shape (:mod:`shared.qtable` makes and maps the segment; :mod:`shared.segments` reads
headers to list and clean segments).

Segment layout
--------------
A fixed 256-byte header, then the table (C order, little-endian float32) from byte 256, which is
64-byte (cache-line) aligned because the mapping itself is page aligned. All header integers are
little-endian; the struct format of the used part is ``HEADER_FORMAT = "<8sIIII8Q32sQQQd"``:

======  =====  ==========  ===============================================================
offset  size   type        field
======  =====  ==========  ===============================================================
0       8      8s          magic ``b"FLOCKQT\\0"``
8       4      u32         layout version, ``1``
12      4      u32         dtype code, ``1`` = float32 (the only one)
16      4      u32         ndim, 1..8
20      4      u32         reserved, 0 (pads the shape to an 8-byte boundary)
24      64     8 × u64     shape; entries past ndim are 0
88      32     32s         run id, ASCII, NUL padded (at most 32 bytes, no NUL inside)
120     8      u64         creator pid (the owner's after ``SharedQTable.adopt``)
128     8      u64         episode counter           (u64 word 16 of the header)
136     8      u64         writer count              (u64 word 17 of the header)
144     8      f64         created, unix time [s]
152     104    --          reserved, zero
256     ...    float32     the table, ``prod(shape)`` cells
...     ...    --          zero, up to the segment's end (below)
======  =====  ==========  ===============================================================

A segment of 2 MiB or more is made a whole number of 2 MiB long (the 80-MB table's, 80,373,856
bytes, becomes 81,788,928), so that the kernel can map all of it in 2-MB pages (:mod:`shared.qtable`, "Huge pages");
readers take the table's size from the shape, never from the segment's.

The creator writes every field and the magic last (:meth:`shared.qtable.SharedQTable.create`), so a
half-initialised segment is rejected as "bad magic", or, with its magic still zero, as
:class:`TableNotReady`.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import Any

__all__ = [
    "DATA_OFFSET",
    "DTYPE_FLOAT32",
    "HEADER_FORMAT",
    "HEADER_SIZE",
    "LAYOUT_VERSION",
    "MAGIC",
    "NAME_PREFIX",
    "Header",
    "TableNotReady",
    "pack_header",
    "read_header",
    "run_id_bytes",
    "validate_name",
    "validate_shape",
]

MAGIC = b"FLOCKQT\0"
LAYOUT_VERSION = 1
DTYPE_FLOAT32 = 1
"""Dtype code of float32, the only table dtype."""
HEADER_SIZE = 256
DATA_OFFSET = HEADER_SIZE
"""Byte offset of the table inside the segment; a multiple of 64."""
HEADER_FORMAT = "<8sIIII8Q32sQQQd"
"""struct format of the used part of the header (152 bytes); the rest is reserved, zero."""
MAX_NDIM = 8
RUN_ID_BYTES = 32
NAME_PREFIX = "flocking-"
EPISODE_WORD = 16
"""Index of the episode counter in the header viewed as 32 little-endian u64 words (byte 128)."""
WRITERS_WORD = 17
"""Index of the writer count (byte 136)."""
CREATOR_WORD = 15
"""Index of the creator pid (byte 120); :meth:`shared.qtable.SharedQTable.adopt` rewrites it."""
_NAME_RE = re.compile(r"[A-Za-z0-9._-]{1,200}")

assert struct.calcsize(HEADER_FORMAT) == 152
assert struct.calcsize(HEADER_FORMAT) <= HEADER_SIZE and DATA_OFFSET % 64 == 0
assert 8 * EPISODE_WORD == 128 and 8 * WRITERS_WORD == 136 and 8 * CREATOR_WORD == 120


def validate_name(name: str) -> str:
    """Return ``name`` if it is a valid segment name, else raise ValueError.

    Valid: starts with ``flocking-`` and matches ``[A-Za-z0-9._-]{1,200}`` (no slash, so it is one
    file in /dev/shm).
    """
    if not isinstance(name, str) or not _NAME_RE.fullmatch(name) or not name.startswith(NAME_PREFIX):
        raise ValueError(
            f"invalid shared-memory name {name!r}: it must start with {NAME_PREFIX!r} and consist of "
            "1..200 characters from [A-Za-z0-9._-]"
        )
    return name


def run_id_bytes(run_id: str) -> bytes:
    if not isinstance(run_id, str):
        raise TypeError(f"run id must be a str, not {type(run_id).__name__}")
    try:
        raw = run_id.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError(f"run id {run_id!r} must be ASCII") from None
    if not raw or len(raw) > RUN_ID_BYTES or b"\0" in raw or not raw.isascii() or not run_id.isprintable():
        raise ValueError(f"run id {run_id!r} must be 1..{RUN_ID_BYTES} printable ASCII characters")
    return raw


def validate_shape(shape: Any) -> tuple[int, ...]:
    shape = tuple(int(n) for n in shape)
    if not 1 <= len(shape) <= MAX_NDIM or any(n < 1 for n in shape):
        raise ValueError(f"shape {shape} must have 1..{MAX_NDIM} positive dimensions")
    return shape


def pack_header(shape: tuple[int, ...], run_id: bytes, pid: int, created: float) -> bytes:
    dims = list(shape) + [0] * (MAX_NDIM - len(shape))
    return struct.pack(
        HEADER_FORMAT, MAGIC, LAYOUT_VERSION, DTYPE_FLOAT32, len(shape), 0, *dims, run_id, pid, 0, 1, created
    )


@dataclass(frozen=True)
class Header:
    """The decoded header of a segment."""

    version: int
    dtype_code: int
    shape: tuple[int, ...]
    run_id: str
    creator_pid: int
    episode: int
    writers: int
    created: float


class TableNotReady(ValueError):
    """The segment exists but holds no header yet: empty (not sized yet), or with its magic
    still zero (its creator is between making the segment and writing the magic, which it writes
    last). An attacher may wait and try again; a segment that stays so was left by a creator
    killed inside :meth:`shared.qtable.SharedQTable.create` (``swarm clean`` removes those)."""


def read_header(raw: bytes | memoryview, size: int | None = None) -> Header:
    """Decode and validate a header; ``size`` (the segment size) adds a check that the table fits.

    Raises ValueError naming what is wrong (short, bad magic, version, dtype, ndim, shape, run id).
    """
    raw = bytes(raw[:HEADER_SIZE])
    if len(raw) < HEADER_SIZE:  # a creator sizes its segment at once: short is foreign, not unfinished
        raise ValueError(f"segment too short for a Q-table header ({len(raw)} < {HEADER_SIZE} bytes)")
    fields = struct.unpack_from(HEADER_FORMAT, raw)
    magic, version, dtype_code, ndim, _pad = fields[:5]
    dims = fields[5 : 5 + MAX_NDIM]
    run_id_raw, pid, episode, writers, created = fields[5 + MAX_NDIM :]
    if magic == bytes(len(MAGIC)):
        raise TableNotReady("no header yet (magic still zero): still being created, or its creator died doing so")
    if magic != MAGIC:
        raise ValueError(f"bad magic {magic!r} (expected {MAGIC!r}): not a flocking Q-table, or still being created")
    if version != LAYOUT_VERSION:
        raise ValueError(f"unsupported layout version {version} (this code reads version {LAYOUT_VERSION})")
    if dtype_code != DTYPE_FLOAT32:
        raise ValueError(f"unsupported dtype code {dtype_code} (1 = float32 is the only one)")
    if not 1 <= ndim <= MAX_NDIM or any(d == 0 for d in dims[:ndim]) or any(d != 0 for d in dims[ndim:]):
        raise ValueError(f"corrupt shape in header: ndim={ndim}, dims={dims}")
    shape = tuple(int(d) for d in dims[:ndim])
    if size is not None and DATA_OFFSET + 4 * math.prod(shape) > size:
        raise ValueError(f"segment of {size} bytes is too small for a {shape} float32 table")
    rid = run_id_raw.rstrip(b"\0")
    if b"\0" in rid:
        raise ValueError("corrupt run id in header (NUL inside)")
    try:
        run_id = rid.decode("ascii")
    except UnicodeDecodeError:
        raise ValueError("corrupt run id in header (not ASCII)") from None
    return Header(version, dtype_code, shape, run_id, int(pid), int(episode), int(writers), float(created))
