"""Policy files: compact action tables with their metadata.

A policy file is a NumPy ``.npz`` archive with

- ``actions``: uint8, shape (k, 61, 61, 24, 5, 5, 3): k action tables (see swarm.grid);
- ``labels``: int64, shape (k,): what each table is (for QDP, the number of backups n);
- ``meta``: a 0-d string array holding one JSON object: format name and version, kind
  (``qdp``, ``learned``, ``random``), model, settings, seeds and the evaluation curve.

A file may instead hold ``q`` (float32, shape (61, 61, 24, 5, 5, 3, 3)), a Q-table whose
greedy policy is used. Files are written to a temporary name and renamed, so a crash
never leaves a half-written file, and an existing file is only replaced when asked.

A policy is addressed as ``PATH`` (a file with one table), ``PATH:N`` (the table with
label N), or, where several are accepted, ``PATH:all`` / ``PATH:1-10,100``.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from shared.checkpoint import npz_problem
from swarm.grid import STATE_SHAPE
from swarm.policy import check_policy, check_q, greedy

FORMAT = "flocking-policy"
VERSION = 1


class PolicyFileError(ValueError):
    """A policy file or policy address that cannot be used, with the reason."""


@dataclass(frozen=True)
class Policy:
    name: str
    actions: np.ndarray
    label: int | None
    meta: dict[str, Any]


def atomic_write(path: Path, write, force: bool = False) -> Path:
    """Call ``write(tmp_path)`` and rename the result onto ``path``."""
    path = Path(path)
    if path.exists() and not force:
        raise PolicyFileError(f"{path} exists; pass --force to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a result file gets the usual mode
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def save_policies(path: Path, tables: list[np.ndarray], labels: list[int], meta: dict[str, Any],
                  force: bool = False) -> Path:
    """Write k action tables with their labels and metadata (atomically)."""
    if len(tables) != len(labels) or not tables:
        raise PolicyFileError("need one label per table, and at least one table")
    for t in tables:
        check_policy(t)
    full = {"format": FORMAT, "version": VERSION, **meta}
    stacked = np.stack(tables)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, actions=stacked, labels=np.asarray(labels, dtype=np.int64),
                                meta=np.array(json.dumps(full)))

    return atomic_write(Path(path), write, force)


def save_q(path: Path, q: np.ndarray, meta: dict[str, Any], force: bool = False) -> Path:
    check_q(q)
    full = {"format": FORMAT, "version": VERSION, **meta}

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez(fh, q=q.astype(np.float32), meta=np.array(json.dumps(full)))

    return atomic_write(Path(path), write, force)


def _parse_selection(sel: str, labels: np.ndarray) -> list[int]:
    if sel == "all":
        return [int(x) for x in labels]
    out: list[int] = []
    for part in sel.split(","):
        part = part.strip()
        try:
            if "-" in part:
                lo, hi = (int(x) for x in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                out.extend(range(lo, hi + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise PolicyFileError(f"bad selection {sel!r}: use N, N-M (N <= M), comma lists or 'all'") from None
    return list(dict.fromkeys(out))  # each policy once, in the order first named


def split_address(address: str) -> tuple[Path, str | None]:
    head, sep, tail = address.rpartition(":")
    if sep and head and not Path(address).exists() and (tail == "all" or tail[:1].isdigit() or Path(head).is_file()):
        return Path(head), tail
    return Path(address), None


def read_meta(path: Path) -> dict[str, Any]:
    path = Path(path)
    with _reading(path) as z:
        return _meta(z, path)


def _open(path: Path):
    path = Path(path)
    if not path.exists():
        raise PolicyFileError(f"no such policy file: {path}")
    try:
        why = npz_problem(path)
    except OSError as exc:
        raise PolicyFileError(f"cannot read {path}: {exc.strerror or exc}") from None
    if why is not None:
        raise PolicyFileError(f"{path} is not a policy file: {why}")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same clear error
        raise PolicyFileError(f"{path} is not a readable policy file ({exc})") from None
    if not isinstance(z, np.lib.npyio.NpzFile):  # a bare .npy array
        raise PolicyFileError(f"{path} is not a policy file (an .npz archive with metadata)")
    return z


@contextmanager
def _reading(path: Path):
    """Open a policy file; anything malformed inside it is a PolicyFileError that names it."""
    z = _open(path)
    try:
        yield z
    except PolicyFileError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, AttributeError, OSError, EOFError,
            zipfile.BadZipFile) as exc:
        raise PolicyFileError(f"{path} is not a usable policy file ({type(exc).__name__}: {exc})") from None
    finally:
        z.close()


def _meta(z, path: Path) -> dict[str, Any]:
    if "meta" not in z.files:
        from shared.checkpoint import CHECKPOINT_KEYS, checkpoint_fields

        if CHECKPOINT_KEYS <= set(z.files):  # `swarm node leader --checkpoint`: its table and where it was
            try:
                run, episode, _, _ = checkpoint_fields(z, path)  # as the leader's --resume reads them
            except ValueError as exc:
                raise PolicyFileError(str(exc)) from None
            return {"format": FORMAT, "version": VERSION, "kind": "checkpoint", "name": f"checkpoint[{run}]",
                    "run": run, "episode": episode}
        raise PolicyFileError(f"{path} has no metadata; not a policy file")
    meta = json.loads(str(z["meta"]))
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise PolicyFileError(f"{path} is not a {FORMAT} file")
    version = meta.get("version", -1)
    if not isinstance(version, int) or isinstance(version, bool):
        raise PolicyFileError(f"{path} has a malformed format version {version!r}")
    if version > VERSION:
        raise PolicyFileError(f"{path} has format version {version}; this program reads <= {VERSION}")
    return meta


def _q_of(z, path: Path) -> np.ndarray:
    """The file's Q-table: real floating point, of the table's shape, finite."""
    q = z["q"]
    if q.dtype.kind != "f":
        raise PolicyFileError(f"{path}: the Q-table is {q.dtype}, not floating point")
    q = check_q(q).astype(np.float32)
    if not np.isfinite(q).all():
        raise PolicyFileError(f"{path}: the Q-table holds non-finite values")
    return q


def load_policies(address: str) -> list[Policy]:
    """Every policy an address names (``PATH``, ``PATH:N``, ``PATH:all``, ``PATH:1-10``)."""
    path, sel = split_address(address)
    with _reading(path) as z:
        meta = _meta(z, path)
        if "q" in z.files:
            if sel is not None:
                raise PolicyFileError(f"{path} holds a Q-table; it has no ':{sel}' selection")
            q = _q_of(z, path)
            return [Policy(name=meta.get("name") or path.stem, actions=greedy(q), label=None, meta=meta)]
        if "actions" not in z.files or "labels" not in z.files:
            raise PolicyFileError(f"{path} holds neither 'actions' with their 'labels' nor 'q'")
        labels = z["labels"]
        actions = z["actions"]
        if actions.ndim != len(STATE_SHAPE) + 1 or actions.shape[1:] != STATE_SHAPE:
            raise PolicyFileError(f"{path}: actions have shape {actions.shape}, expected (k, *{STATE_SHAPE})")
        if labels.ndim != 1 or labels.dtype.kind not in "iu" or len(labels) != len(actions) or not len(labels):
            raise PolicyFileError(f"{path}: {len(actions)} action tables need as many integer labels, "
                                  f"got {labels.dtype} of shape {labels.shape}")
        if actions.dtype != np.uint8:
            raise PolicyFileError(f"{path}: action tables must be uint8, got {actions.dtype}")
        if sel is None:
            if len(labels) != 1:
                raise PolicyFileError(f"{path} holds {len(labels)} policies (labels {int(labels[0])}.."
                                      f"{int(labels[-1])}); address one as {path}:N or several as {path}:all")
            wanted = [int(labels[0])]
        else:
            wanted = _parse_selection(sel, labels)
        index = {int(v): i for i, v in enumerate(labels)}
        missing = [w for w in wanted if w not in index]
        if missing:
            raise PolicyFileError(f"{path} has no policy labelled {missing[:5]}; it holds "
                                  f"{int(labels[0])}..{int(labels[-1])}")
        prefix = meta.get("name") or path.stem
        out = []
        for w in wanted:
            tab = np.ascontiguousarray(actions[index[w]])
            out.append(Policy(name=f"{prefix}({w})" if meta.get("kind") == "qdp" else f"{prefix}:{w}",
                              actions=check_policy(tab), label=w, meta=meta))
        return out


def load_policy(address: str) -> Policy:
    """Exactly one policy."""
    pols = load_policies(address)
    if len(pols) != 1:
        raise PolicyFileError(f"{address} names {len(pols)} policies; name exactly one")
    return pols[0]


def load_q(path: Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The Q-table and metadata of a file written by :func:`save_q` (e.g. `swarm train`)."""
    path = Path(path)
    with _reading(path) as z:
        meta = _meta(z, path)
        if "q" not in z.files:
            raise PolicyFileError(f"{path} holds no Q-table (only action tables); learners need a Q-table")
        q = _q_of(z, path)
    return q, meta
