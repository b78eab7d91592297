"""The flocking segments in /dev/shm: list them, and remove the stale ones (``swarm clean``).

A segment is stale when its creator process is dead (:func:`shared.qtable.SharedQTable.adopt`
makes a restarted leader its creator). Headers are read with a plain ``read``: nothing is
mapped, and no resource tracker is involved.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from .qtable import HEADER_SIZE, NAME_PREFIX, SHM_DIR, _pid_alive, _shm_unlink, read_header

__all__ = ["clean_stale", "list_segments"]


def list_segments(prefix: str = NAME_PREFIX) -> list[dict[str, Any]]:
    """Describe every segment in /dev/shm whose name starts with ``prefix``, sorted by name.

    Each dict: ``name``, ``size`` (bytes), ``run_id``, ``creator_pid``, ``creator_alive``,
    ``episode``, ``writers``, ``shape``, ``created``, ``valid`` and ``error``. The header is read
    with a plain ``read`` (nothing mapped, no resource tracker). For a segment with a foreign or
    unreadable header the header fields are None, ``valid`` is False and ``error`` says why.
    """
    if not SHM_DIR.is_dir():
        return []
    out = []
    for entry in sorted(os.scandir(SHM_DIR), key=lambda e: e.name):
        if not entry.name.startswith(prefix):
            continue
        info: dict[str, Any] = dict(
            name=entry.name, size=None, run_id=None, creator_pid=None, creator_alive=None, episode=None,
            writers=None, shape=None, created=None, valid=False, error=None,
        )  # fmt: skip
        try:
            fd = os.open(entry.path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
            try:
                info["size"] = os.fstat(fd).st_size
                raw = os.pread(fd, HEADER_SIZE, 0)
            finally:
                os.close(fd)
            h = read_header(raw, info["size"])
        except FileNotFoundError:
            continue  # removed meanwhile
        except (OSError, ValueError) as e:
            info["error"] = str(e)
            out.append(info)
            continue
        info.update(
            run_id=h.run_id, creator_pid=h.creator_pid, creator_alive=_pid_alive(h.creator_pid), episode=h.episode,
            writers=h.writers, shape=h.shape, created=h.created, valid=True,
        )  # fmt: skip
        out.append(info)
    return out


def clean_stale(prefix: str = NAME_PREFIX, all: bool = False) -> list[str]:
    """Remove segments whose creator process is dead (every matching one with ``all=True``).

    Segments with an unreadable or foreign header are only removed with ``all=True``. A segment
    whose creator died but which attachers still map keeps working for them; only the name goes.
    Returns the names removed.
    """
    removed = []
    for seg in list_segments(prefix):
        if not all and not (seg["valid"] and seg["creator_alive"] is False):
            continue
        try:
            _shm_unlink(seg["name"])
        except FileNotFoundError:
            continue
        except OSError as e:
            print(f"clean_stale: cannot remove {seg['name']}: {e}", file=sys.stderr)
            continue
        removed.append(seg["name"])
    return removed
