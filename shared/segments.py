"""The flocking segments in /dev/shm: list them, and remove the stale ones (``swarm clean``).

A segment is stale when no process maps it and either its creator process is dead
(:func:`shared.qtable.SharedQTable.adopt` makes a restarted leader its creator) or it has no
readable header and has not been touched for :data:`GRACE_S` seconds (a creator killed in the
middle of :meth:`~shared.qtable.SharedQTable.create` leaves such a one). A segment that some
process still maps is never stale: after a leader's crash its followers keep flying into it,
and the restarted leader resumes from it. Headers are read with a plain ``read``: nothing is
mapped, and no resource tracker is involved. Only regular files are opened (a FIFO named like a
segment would block the reader).
"""

from __future__ import annotations

import fcntl
import os
import stat
import sys
import time
from pathlib import Path
from typing import Any

from .qtable import SHM_DIR, _pid_alive, _shm_unlink
from .table_header import HEADER_SIZE, NAME_PREFIX, read_header

__all__ = ["GRACE_S", "clean_stale", "list_segments", "mapped_by"]

GRACE_S = 60.0
"""An unmapped segment without a readable header is stale once it is this old [s] (by mtime)."""


def mapped_by(names: set[str], proc: Path = Path("/proc")) -> dict[str, list[int]]:
    """The pids of the processes that map each of ``names`` from /dev/shm (``/proc/PID/maps``).

    Processes whose maps cannot be read (another user's, without privileges) are not seen; a
    segment is mode 0600, so only its owner's processes (and root's) can map it anyway."""
    out: dict[str, list[int]] = {n: [] for n in names}
    if not names:
        return out
    prefix = str(SHM_DIR) + "/"
    for entry in os.scandir(proc):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"{entry.path}/maps", "rb") as f:
                maps = f.read()
        except OSError:
            continue
        seen = set()
        for line in maps.split(b"\n"):
            i = line.find(prefix.encode())
            if i < 0:
                continue
            name = line[i + len(prefix):].split(b" (deleted)")[0].decode(errors="replace")
            if name in out and name not in seen:
                seen.add(name)
                out[name].append(int(entry.name))
    return out


def list_segments(prefix: str = NAME_PREFIX) -> list[dict[str, Any]]:
    """Describe every segment in /dev/shm whose name starts with ``prefix``, sorted by name.

    Each dict: ``name``, ``size`` (bytes), ``run_id``, ``creator_pid``, ``creator_alive``,
    ``episode``, ``writers``, ``shape``, ``created``, ``valid``, ``error``, ``mapped_by`` (pids of
    the processes that map it) and ``age_s`` (since its last modification). The header is read
    with a plain ``read`` (nothing mapped, no resource tracker). For a segment with a foreign or
    unreadable header the header fields are None, ``valid`` is False and ``error`` says why; an
    entry that is not a regular file is not opened at all.
    """
    if not SHM_DIR.is_dir():
        return []
    out = []
    for entry in sorted(os.scandir(SHM_DIR), key=lambda e: e.name):
        if not entry.name.startswith(prefix):
            continue
        info: dict[str, Any] = dict(
            name=entry.name, size=None, run_id=None, creator_pid=None, creator_alive=None, episode=None,
            writers=None, shape=None, created=None, valid=False, error=None, mapped_by=[], age_s=None,
        )  # fmt: skip
        try:
            st = os.lstat(entry.path)
            info["age_s"] = max(0.0, time.time() - st.st_mtime)
            if not stat.S_ISREG(st.st_mode):
                info["error"] = "not a regular file"
                out.append(info)
                continue
            fd = os.open(entry.path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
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
    users = mapped_by({s["name"] for s in out})
    for s in out:
        s["mapped_by"] = users[s["name"]]
    return out


def verdict(seg: dict[str, Any], all: bool = False) -> tuple[bool, str]:
    """Whether ``clean_stale`` removes the segment described by ``seg`` (a :func:`list_segments`
    entry), and why, in a few words."""
    users = seg["mapped_by"]
    in_use = f"mapped by pid {', '.join(map(str, users))}" if users else ""
    if all:
        return True, "--all" + (f", although {in_use}" if in_use else "")
    if users:
        return False, in_use
    if seg["valid"]:
        if seg["creator_alive"]:
            return False, f"creator {seg['creator_pid']} alive"
        return True, f"creator {seg['creator_pid']} dead, mapped by no process"
    if seg["error"] == "not a regular file":
        return False, "not a regular file (only --all removes it)"
    age = seg["age_s"] or 0.0
    if age >= GRACE_S:
        return True, f"no readable header ({seg['error']}), mapped by no process, untouched for {age:.0f} s"
    return False, f"no readable header ({seg['error']}); removed once it is {GRACE_S:g} s old and unmapped"


def clean_stale(prefix: str = NAME_PREFIX, all: bool = False,
                segments: list[dict[str, Any]] | None = None) -> list[str]:
    """Remove the stale segments (module docstring; every matching one with ``all=True``).

    ``segments`` is a :func:`list_segments` listing to decide from (it is taken now if None); each
    segment it finds stale is looked at again, under the segment's lock, just before it is
    unlinked (:func:`_unlink_if_still_stale`), so that one adopted or mapped since (a leader
    resumed meanwhile) is kept, and a process attaching at that instant either keeps it or is
    told it is gone. Returns the names removed.
    """
    removed = []
    for seg in list_segments(prefix) if segments is None else segments:
        if not verdict(seg, all)[0]:
            continue
        if all:
            gone = _unlink(seg["name"])
        else:
            gone = _unlink_if_still_stale(seg["name"])
        if gone:
            removed.append(seg["name"])
    return removed


def _unlink(name: str) -> bool:
    try:
        _shm_unlink(name)
    except FileNotFoundError:
        return False
    except OSError as e:
        print(f"clean_stale: cannot remove {name}: {e}", file=sys.stderr)
        return False
    return True


def _unlink_if_still_stale(name: str) -> bool:
    """Look at the segment again and unlink it if it is still stale, both under its lock
    (:func:`shared.qtable._locked`, non-blocking: a segment locked by an attach or a close in
    progress is kept). An attacher maps the segment before it takes the lock, then checks that
    the segment is still linked: so either this look sees its mapping, or it finds the segment
    gone and says so. Adopted or mapped since the listing, the segment is kept."""
    try:
        fd = os.open(SHM_DIR / name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0))
    except OSError:
        return False  # gone meanwhile, or not a file to remove
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False  # attached or closed at this instant: in use
        except OSError:
            pass  # no flock here: the last look alone
        now = [x for x in list_segments(name) if x["name"] == name]
        return bool(now) and verdict(now[0])[0] and _unlink(name)
    finally:
        os.close(fd)  # releases the lock
