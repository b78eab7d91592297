"""Checkpoint files of the shared Q-table (:meth:`shared.qtable.SharedQTable.checkpoint`).

An uncompressed ``.npz`` (``np.savez``, no pickled objects): ``q`` (the table), ``run_id`` (str
scalar), ``episode`` (u64 scalar), ``shape`` (i64), ``version`` (u32 scalar). It is written to a
temporary file in the destination directory, fsynced, ``os.replace``d over the destination, and
the directory fsynced: a reader sees either the old checkpoint or the new one, never a partial
file. The temporary file is ``.NAME.PID.XXXXXXXX.tmp``; a writer killed mid-write leaves it behind,
and the next write of the same checkpoint removes it once that PID is dead. With writers active
the snapshot is not a single point in time (cells are copied while they are updated), which
Hogwild tolerates.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .table_header import LAYOUT_VERSION

__all__ = ["CHECKPOINT_KEYS", "Checkpoint", "checkpoint_fields", "checkpoint_label", "load_checkpoint",
           "write_checkpoint"]


@dataclass(frozen=True)
class Checkpoint:
    """A loaded checkpoint: a private (not shared) copy of the table and its header fields."""

    q: np.ndarray
    run_id: str
    episode: int
    shape: tuple[int, ...]
    version: int


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _remove_dead_writers_files(path: Path) -> list[Path]:
    """Remove the temporary files that writers of ``path`` killed mid-write left behind (80 MB each
    for the swarm's table): ``.NAME.PID.XXXXXXXX.tmp`` whose PID is no longer alive. Returns them."""
    from .qtable import _pid_alive

    gone = []
    # exactly mkstemp's names (its random part has no dot): not a sibling's, ".NAME.20261214.npz.PID..."
    ours = re.compile(re.escape(f".{path.name}.") + r"(\d+)\.[a-z0-9_]{8}\.tmp")
    for tmp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
        m = ours.fullmatch(tmp.name)
        if m and int(m.group(1)) != os.getpid() and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(OSError):  # removed meanwhile by another writer, or not ours to remove
                tmp.unlink()
                gone.append(tmp)
    return gone


def write_checkpoint(path: Path, q: np.ndarray, run_id: str, episode: int) -> Path:
    """Write ``q`` with its run id and episode to ``path`` atomically (module docstring).

    A table holding NaN or inf is refused (ValueError) before anything is written: it could not be
    restored, and it would replace the last checkpoint that can."""
    if not np.isfinite(q).all():
        raise ValueError(f"not writing checkpoint {path}: the table holds non-finite values (NaN or inf)")
    path = path.absolute()
    _remove_dead_writers_files(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.{os.getpid()}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f,
                q=q,
                run_id=np.array(run_id),
                episode=np.array(episode, dtype=np.uint64),
                shape=np.array(q.shape, dtype=np.int64),
                version=np.array(LAYOUT_VERSION, dtype=np.uint32),
            )
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)
    return path


def npz_problem(path: str | os.PathLike) -> str | None:
    """Why the file at ``path`` cannot be an ``.npz`` archive, from its first bytes, or None.

    numpy's ``load`` takes anything that is neither a zip archive nor an ``.npy`` file for a pickle,
    and then, with ``allow_pickle=False``, advises loading it "unsafely": this says what it is instead.
    """
    with open(path, "rb") as f:
        head = f.read(8)
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        return None
    if not head:
        return "the file is empty"
    if head.startswith(b"\x93NUMPY"):
        return "it is a bare .npy array, not an .npz archive"
    if head.startswith(b"\x89MCAP"):
        return "it is an MCAP recording (`swarm analyze` reads those), not an .npz archive"
    return "it is not an .npz archive (a zip file)"


def checkpoint_label(path: str | os.PathLike) -> str:
    """What the file at ``path`` holds, in a few words, read without loading its table: "run R,
    episode E" for a checkpoint, else why it is none (for a message about replacing it)."""
    try:
        why = npz_problem(path)
        if why is not None:
            return f"not a checkpoint: {why}"
        with np.load(path, allow_pickle=False) as z:
            return f"run {str(z['run_id'][()])!r}, episode {int(z['episode'][()])}"
    except (OSError, zipfile.BadZipFile, EOFError, ValueError, KeyError, TypeError, IndexError) as exc:
        return f"not a readable checkpoint: {type(exc).__name__}"


CHECKPOINT_KEYS = frozenset({"q", "run_id", "episode", "shape"})
"""What every checkpoint holds (``version`` may be absent: layout 1)."""


def checkpoint_fields(z, path) -> tuple[str, int, tuple[int, ...], int]:
    """(run id, episode, shape, layout version) of an open checkpoint ``z`` (an NpzFile holding
    :data:`CHECKPOINT_KEYS`), each checked to be of the kind :func:`write_checkpoint` writes, the
    version this build reads; ValueError naming ``path`` otherwise."""
    try:
        fields = {k: z[k] for k in ("run_id", "episode", "shape", "version") if k in z.files}
    except (zipfile.BadZipFile, EOFError, TypeError, KeyError, IndexError, ValueError, OverflowError) as exc:
        raise ValueError(f"checkpoint {path} is unreadable: {type(exc).__name__}: {exc}") from None
    # each field of the kind write_checkpoint writes: a str scalar, integer scalars, a 1-D integer array
    kinds = {"run_id": ("U", 0), "episode": ("ui", 0), "version": ("ui", 0), "shape": ("ui", 1)}
    for k, a in fields.items():
        want, ndim = kinds[k]
        if a.dtype.kind not in want or a.ndim != ndim:
            raise ValueError(f"checkpoint {path} is malformed: {k} is a {a.ndim}-d {a.dtype} array, not "
                             f"{'a string' if want == 'U' else 'an integer'} {'scalar' if ndim == 0 else 'vector'}")
    run_id = str(fields["run_id"][()])
    episode = int(fields["episode"][()])
    shape = tuple(int(n) for n in fields["shape"])
    version = int(fields["version"][()]) if "version" in fields else LAYOUT_VERSION
    if version != LAYOUT_VERSION:
        raise ValueError(f"checkpoint {path} has layout version {version}; this build reads version {LAYOUT_VERSION}")
    if episode < 0:
        raise ValueError(f"checkpoint {path} has a negative episode {episode}")
    return run_id, episode, shape, version


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and validate a checkpoint written by :meth:`SharedQTable.checkpoint` (no pickle).

    Raises ValueError if the file is not a readable checkpoint (truncated, corrupt, not an .npz),
    a field is missing or malformed, the dtype is not float32, the stored shape does not match the
    array, or the table holds NaN/inf; OSError if it cannot be read at all.
    """
    why = npz_problem(path)
    if why is not None:
        raise ValueError(f"{path} is not a checkpoint: {why}")
    try:
        z = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, EOFError, ValueError) as exc:
        raise ValueError(f"checkpoint {path} is unreadable: {exc}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise ValueError(f"checkpoint {path} is not an .npz archive of a table")
    with z:
        missing = CHECKPOINT_KEYS - set(z.files)
        if missing:
            raise ValueError(f"checkpoint {path} lacks {sorted(missing)}")
        try:
            q = z["q"]
        except (zipfile.BadZipFile, EOFError, TypeError, KeyError, IndexError, ValueError, OverflowError) as exc:
            raise ValueError(f"checkpoint {path} is unreadable: {type(exc).__name__}: {exc}") from None
        run_id, episode, shape, version = checkpoint_fields(z, path)
    if q.dtype != np.float32:
        raise ValueError(f"checkpoint {path} holds a {q.dtype} table, not float32")
    if q.shape != shape:
        raise ValueError(f"checkpoint {path} is inconsistent: array shape {q.shape}, recorded shape {shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"checkpoint {path} holds non-finite values (NaN or inf)")
    return Checkpoint(q=q, run_id=run_id, episode=episode, shape=shape, version=version)
