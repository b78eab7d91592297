"""The one Q-table that every process of a swarm session learns into, held in POSIX shared memory.

Each UAV, the planner and the evaluator are separate OS processes (``subprocess`` or the
``spawn`` start method, never ``fork``). They all map one segment ``/dev/shm/<name>`` and
update its float32 table without locks (Hogwild): the numba kernels receive the flat view
:attr:`SharedQTable.flat` and do plain loads and stores. Lost updates under contention are
accepted by design; torn values are not possible because every cell is one aligned 4-byte word.

Segment layout
--------------
A fixed 256-byte header, then the table (C order, little-endian float32) from byte 256; the
header's fields, and the checks of a segment's name, run id and shape, are
:mod:`shared.table_header`. A segment of 2 MiB or more is made a whole number of 2 MiB long, so
that the kernel can map all of it in 2-MB pages (below, "Huge pages"); readers take the table's
size from the shape, never from the segment's.

The creator writes every field and the magic last, so a half-initialised segment is rejected
by :meth:`SharedQTable.attach` as "bad magic". The episode counter and the writer count are read
and written with plain aligned 8-byte loads/stores through a numpy uint64 view of the header.
The writer count is changed (``+1`` on attach, ``-1`` on close) under an exclusive ``flock`` of
the segment, so processes attaching or closing at the same instant lose no count (attach and
close are rare: the table's updates take no lock); a process that crashes never decrements.
The same lock covers an attacher's check that the segment is still linked, and ``swarm clean``'s
last look before it unlinks (:mod:`shared.segments`). Both fields are informational (progress
display, ``swarm clean`` listings), never used for synchronisation or lifetime decisions.

Permissions
-----------
CPython's ``SharedMemory`` opens the segment with ``shm_open(name, O_CREAT | O_EXCL | O_RDWR,
mode=0o600)`` (class attribute ``_mode = 0o600``), so the umask can only remove bits. The creator
additionally ``fchmod``s the descriptor to exactly ``0600``, so the table is private to the user
even under an unusual umask, and stays read/write for that user's other processes.

Lifetime and the CPython resource tracker
-----------------------------------------
In CPython 3.11 every ``SharedMemory(...)`` on POSIX, creating *or attaching*, calls
``resource_tracker.register(name, "shared_memory")``. The tracker is a helper process per process
tree; when it sees its last client exit it ``shm_unlink``s every still-registered name (and warns
about "leaked shared_memory objects"). An attaching UAV that exits would therefore delete the
table under everybody else's feet. This module unregisters the segment from the tracker right
after opening it, for attachers *and* for the creator (on Python >= 3.13 it passes
``track=False`` instead, so the tracker is never involved):

- an attacher's exit (normal or crash) never removes the segment;
- the creator's exit does not remove it either: the owner removes it explicitly, exactly once,
  with :meth:`SharedQTable.unlink` (idempotent; ``with SharedQTable.create(...)`` does it on
  exit). If the creator crashes, the segment survives, which keeps the learned table for
  inspection or checkpointing; :func:`shared.segments.clean_stale` (the ``swarm clean`` command)
  removes segments whose creator pid is dead;
- a process that takes over from a crashed creator calls :meth:`SharedQTable.adopt`: it writes
  its own pid into the header's creator field and becomes the owner, so the segment is still
  removed exactly once, by whoever owns it when the run ends.

Because the tracker is bypassed, :meth:`SharedQTable.unlink` and ``clean_stale`` call
``shm_unlink`` directly, never ``SharedMemory.unlink`` (which would send the tracker a second
UNREGISTER). Caveat: children started with ``multiprocessing`` (spawn) share the parent's tracker;
concurrent register/unregister pairs from several of them can make that tracker print a harmless
``KeyError`` traceback. Children started with ``subprocess`` have their own tracker.

Huge pages
----------
The creator asks the kernel to hold the segment in 2-MB pages (``madvise(MADV_COLLAPSE)``,
Linux 6.1 and later), whatever the ``huge=`` option of the ``/dev/shm`` mount says (tmpfs's
default, ``never``, gives 4-kB pages, and the planner's random reads of the 80-MB table then miss
the TLB). The page cache then holds the table in 2-MB pages, and every process that maps it
later gets them as well. It is best effort: where the kernel refuses (older kernels,
``shmem_enabled`` set to ``deny``, no free 2-MB blocks) the table stays in 4-kB pages and works
the same; :attr:`SharedQTable.collapse_error` says why, and :meth:`SharedQTable.huge_kb` what
this process maps in 2-MB pages. The mapping and the collapse are :mod:`shared.pages`.

Checkpoints and housekeeping
----------------------------
:meth:`SharedQTable.checkpoint` and :meth:`SharedQTable.restore` use the atomic ``.npz`` files
of :mod:`shared.checkpoint`; :mod:`shared.segments` lists the segments in /dev/shm and removes
stale ones (``swarm clean``).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import inspect
import math
import mmap
import os
import shutil
import time
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

from swarm.grid import Q_SHAPE

from . import pages
from .table_header import (
    CREATOR_WORD,
    DATA_OFFSET,
    EPISODE_WORD,
    HEADER_SIZE,
    WRITERS_WORD,
    Header,
    TableNotReady,
    pack_header,
    read_header,
    run_id_bytes,
    validate_name,
    validate_shape,
)

try:  # the module CPython's SharedMemory uses; POSIX only
    import _posixshmem
except ImportError:  # pragma: no cover - non-POSIX
    _posixshmem = None

__all__ = ["SHM_DIR", "SharedQTable", "table_pages_note"]  # the header's names: shared.table_header

SHM_DIR = Path("/dev/shm")
"""Where Linux exposes POSIX shared memory (used for listing and the mode check)."""

_SHM_TRACK_KW = "track" in inspect.signature(shared_memory.SharedMemory.__init__).parameters


def _frombuffer_pins() -> bool:
    """Does ``np.frombuffer`` hold a buffer export, so that ``mmap.close()`` refuses while views live?

    (NumPy 2 keeps a memoryview as the array's base: yes. ``np.ndarray(buffer=...)`` does *not*
    pin: closing the mmap under such a view and touching it segfaults, hence frombuffer here.)
    """
    m = mmap.mmap(-1, mmap.PAGESIZE)
    a = np.frombuffer(m, dtype=np.uint8)
    try:
        m.close()
    except BufferError:
        del a
        m.close()
        return True
    del a  # dangling, never touched
    return False


_FROMBUFFER_PINS = _frombuffer_pins()


def _untrack(shm: shared_memory.SharedMemory) -> None:
    """Remove the segment from this process's resource tracker (Python < 3.13; see module docstring)."""
    if not _SHM_TRACK_KW:
        resource_tracker.unregister(shm._name, "shared_memory")


def _open_shm(name: str, create: bool, size: int = 0) -> shared_memory.SharedMemory:
    kw = {"track": False} if _SHM_TRACK_KW else {}
    shm = shared_memory.SharedMemory(name=name, create=create, size=size, **kw)
    _untrack(shm)
    pages.align(shm)
    return shm


def _header_words(shm: shared_memory.SharedMemory) -> np.ndarray:
    """The header as 32 little-endian u64 words (a view that pins the mapping)."""
    return np.frombuffer(shm._mmap, dtype="<u8", count=HEADER_SIZE // 8, offset=pages.base(shm))


def _table_flat(shm: shared_memory.SharedMemory, shape: tuple[int, ...]) -> np.ndarray:
    """The table as a 1-D float32 view (pins the mapping, so close() can never leave it dangling)."""
    return np.frombuffer(shm._mmap, dtype="<f4", count=math.prod(shape), offset=pages.base(shm) + DATA_OFFSET)


@contextlib.contextmanager
def _locked(fd: int | None):
    """An exclusive ``flock`` of the segment held over the block: attach (its check that the
    segment is still linked, and the writer count), close (the count) and ``swarm clean`` (its
    last look and the unlink) take it, so none of them sees another half done. Without a
    descriptor, or where flock fails, the block runs unlocked, as before."""
    locked = False
    if fd is not None and fd >= 0:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            locked = True
        except OSError:
            pass  # the count is informational, and clean's last look still narrows the window
    try:
        yield
    finally:
        if locked:
            fcntl.flock(fd, fcntl.LOCK_UN)


def _add_writers(shm: shared_memory.SharedMemory, hdr: np.ndarray, delta: int) -> None:
    """``writers += delta`` (never below 0) under the segment's lock, so that concurrent attaches
    and closes lose no count."""
    with _locked(getattr(shm, "_fd", -1)):
        hdr[WRITERS_WORD] = np.uint64(max(0, int(hdr[WRITERS_WORD]) + delta))


def _reserve(fd: int, size: int, name: str) -> None:
    """Reserve the segment's pages now (``posix_fallocate``). ftruncate only sets the size: on a
    /dev/shm too small for the table (Docker's default is 64 MB) the first write to a page that
    cannot be had would kill the writer with SIGBUS; this way ``create`` fails with a clear error."""
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.ENOMEM):
            if exc.errno in (errno.EOPNOTSUPP, errno.EINVAL):
                return  # a file system that cannot reserve: go on as before
            raise
        try:
            free = shutil.disk_usage(SHM_DIR).free
            have = f", {free / 2**20:.0f} MiB free"
        except OSError:
            have = ""
        raise OSError(exc.errno, f"not enough shared memory in {SHM_DIR} for the table {name!r}: it needs "
                                 f"{size / 2**20:.0f} MiB{have} (in a container, raise --shm-size)") from None


def _shm_unlink(name: str) -> None:
    """``shm_unlink`` without the resource tracker. Raises FileNotFoundError if it is gone."""
    if _posixshmem is not None:
        _posixshmem.shm_unlink("/" + name)
    else:  # pragma: no cover - non-POSIX
        os.unlink(SHM_DIR / name)


# --------------------------------------------------------------------------- the table


class SharedQTable:
    """A handle on the shared Q-table segment. Make one with :meth:`create` or :meth:`attach`.

    ``q`` is the N-D float32 view, ``flat`` the 1-D view for numba kernels; both alias the shared
    memory. A handle attached with ``writer=False`` gets read-only table views and does not count
    as a writer (it may still set the header's episode counter). Handles are not picklable: each
    process attaches by name.
    """

    def __init__(self, shm: shared_memory.SharedMemory, header: Header, *, owner: bool, writer: bool):
        # Use create() or attach(); this only wires the views.
        self._shm: shared_memory.SharedMemory | None = shm
        self._name = shm.name
        self._run_id = header.run_id
        self._shape = header.shape
        self._owner = owner
        self._writer = writer
        self._closed = False
        self._unlinked = False
        self.collapse_error: str | None = None
        """Why the creator's table is not in 2-MB pages (None: it is, or this handle attached)."""
        self._hdr = _header_words(shm)
        self._flat = _table_flat(shm, header.shape)
        self._q = self._flat.reshape(header.shape)
        if not writer:
            self._q.flags.writeable = False
            self._flat.flags.writeable = False

    # ------------------------------------------------------------ construction

    @classmethod
    def create(
        cls, name: str, run_id: str, shape: tuple[int, ...] = Q_SHAPE, init: float | np.ndarray | None = None,
        *, huge_pages: bool = True,
    ) -> SharedQTable:
        """Create the segment ``/dev/shm/<name>`` (mode 0600) and return the owner's handle.

        ``init``: None (all zeros), a scalar, or an array broadcastable to ``shape``; it must be
        finite. The creator counts as one writer. ``huge_pages``: put the segment in 2-MB pages
        where the kernel allows (module docstring, "Huge pages"; ``collapse_error`` says why not).
        Raises FileExistsError if the name is taken.
        """
        validate_name(name)
        rid = run_id_bytes(run_id)
        shape = validate_shape(shape)
        init_arr = None
        if init is not None:
            init_arr = np.asarray(init, dtype=np.float32)
            if np.broadcast_shapes(init_arr.shape, shape) != shape:  # (raises ValueError if they do not combine)
                raise ValueError(f"init of shape {init_arr.shape} does not fit a table of shape {shape}")
            if not np.isfinite(init_arr).all():
                raise ValueError("init must be finite")
        size = DATA_OFFSET + 4 * math.prod(shape)
        if huge_pages and size >= pages.HUGE_PAGE:  # whole 2-MB pages: a partial last one could not be collapsed
            size = -(-size // pages.HUGE_PAGE) * pages.HUGE_PAGE
        try:
            shm = _open_shm(name, create=True, size=size)
        except FileExistsError:
            raise FileExistsError(
                f"shared-memory segment {name!r} already exists ({SHM_DIR / name}): attach to it, or remove "
                "a stale one with `swarm clean`"
            ) from None
        q = None
        try:
            os.fchmod(shm._fd, 0o600)  # exactly 0600, whatever the umask removed
            _reserve(shm._fd, size, name)
            if init_arr is not None:  # ftruncate already zero-filled the table
                q = _table_flat(shm, shape).reshape(shape)
                q[...] = init_arr
                q = None
            collapse_error = pages.collapse(shm) if huge_pages else "not asked for (huge_pages=False)"
            header = pack_header(shape, rid, os.getpid(), time.time())
            shm.buf[8 : len(header)] = header[8:]
            shm.buf[0:8] = header[:8]  # magic last: attachers reject a half-written header
            self = cls(shm, read_header(shm.buf, shm.size), owner=True, writer=True)
            self.collapse_error = collapse_error
        except BaseException:
            q = None  # a view of the mapping would keep it from closing
            try:
                shm.close()
            except BufferError:  # still exported somewhere: the unlink below matters more
                pass
            _shm_unlink(name)  # never leave a half-made segment behind
            raise
        return self

    @classmethod
    def attach(
        cls, name: str, run_id: str | None = None, writer: bool = True, *, shape: tuple[int, ...] | None = Q_SHAPE
    ) -> SharedQTable:
        """Attach to an existing segment; the segment survives this process's exit.

        Validates magic, version, dtype and the table's shape (against ``shape``; pass
        ``shape=None`` to accept the one in the header). If ``run_id`` is given it must match the
        header's. ``writer=True`` increments the writer count (decremented by :meth:`close`).
        Raises FileNotFoundError if there is no such segment, :class:`TableNotReady` (a ValueError)
        if it holds no header yet, ValueError if it does not fit.
        """
        validate_name(name)
        try:
            shm = _open_shm(name, create=False)
        except FileNotFoundError:
            raise FileNotFoundError(f"no shared-memory Q-table named {name!r} ({SHM_DIR / name})") from None
        except ValueError as e:  # an empty segment cannot even be mapped (its creator has not sized it yet)
            raise TableNotReady(f"segment {name!r} ({SHM_DIR / name}) is empty: {e}") from None
        try:
            with _locked(shm._fd):  # mapped, so `swarm clean` keeps it from here on, unless it went already
                if os.fstat(shm._fd).st_nlink == 0:
                    raise FileNotFoundError(f"shared-memory Q-table {name!r} was removed (by `swarm clean`?) "
                                            "while this process attached to it")
                try:
                    header = read_header(shm.buf, shm.size)
                except ValueError as e:
                    raise type(e)(f"segment {name!r}: {e}") from None
                if shape is not None and header.shape != tuple(int(n) for n in shape):
                    raise ValueError(f"segment {name!r} holds a table of shape {header.shape}, expected "
                                     f"{tuple(shape)}")
                if run_id is not None and header.run_id != run_id:
                    raise ValueError(
                        f"segment {name!r} belongs to run {header.run_id!r}, not {run_id!r}: a stale table from "
                        "another run? (`swarm clean` removes stale segments)"
                    )
                self = cls(shm, header, owner=False, writer=writer)
                if writer:
                    self._hdr[WRITERS_WORD] = np.uint64(int(self._hdr[WRITERS_WORD]) + 1)
        except BaseException:
            shm.close()
            raise
        return self

    @classmethod
    def adopt(
        cls, name: str, run_id: str | None = None, writer: bool = False, *, shape: tuple[int, ...] | None = Q_SHAPE
    ) -> SharedQTable:
        """Attach to a segment whose creator has died and take over its ownership.

        For a process that restarts the run of a crashed creator (``swarm node leader --resume``):
        the header's creator pid becomes this process's (so :func:`clean_stale` no longer sees the
        segment as stale) and the handle is the owner, which removes the segment with
        :meth:`unlink` when the run ends. Raises what :meth:`attach` raises, and PermissionError if
        the creator is still alive (it still owns the segment; attach instead). Two processes
        adopting at the same instant are not detected: run one leader per run.
        """
        self = cls.attach(name, run_id=run_id, writer=writer, shape=shape)
        pid = int(self._hdr[CREATOR_WORD])
        if pid != os.getpid() and _pid_alive(pid):
            self.close()
            raise PermissionError(f"the creator of {name!r} (pid {pid}) is alive and owns it")
        self._hdr[CREATOR_WORD] = np.uint64(os.getpid())  # plain aligned 8-byte store
        self._owner = True
        return self

    # ------------------------------------------------------------ properties

    @property
    def q(self) -> np.ndarray:
        """The table, float32, shape ``shape`` (aliases shared memory)."""
        self._check_open()
        return self._q

    @property
    def flat(self) -> np.ndarray:
        """The table as a 1-D float32 view (aliases shared memory), for numba kernels."""
        self._check_open()
        return self._flat

    @property
    def name(self) -> str:
        return self._name

    @property
    def run_id(self) -> str:
        return self._run_id

    @property
    def shape(self) -> tuple[int, ...]:
        return self._shape

    @property
    def owner(self) -> bool:
        """True for the handle returned by :meth:`create` (the one that may unlink)."""
        return self._owner

    @property
    def writer(self) -> bool:
        return self._writer

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def episode(self) -> int:
        """The shared episode counter (plain 8-byte load)."""
        self._check_open()
        return int(self._hdr[EPISODE_WORD])

    @episode.setter
    def episode(self, value: int) -> None:
        """Set the counter (plain 8-byte store). Allowed on any open handle, read-only ones included:
        the leader publishes the episode without writing the table."""
        self._check_open()
        value = int(value)
        if not 0 <= value < 2**64:
            raise ValueError(f"episode {value} out of range for u64")
        self._hdr[EPISODE_WORD] = np.uint64(value)  # plain aligned 8-byte store

    @property
    def writers(self) -> int:
        """The informational writer count (see module docstring: not exact after races or crashes)."""
        self._check_open()
        return int(self._hdr[WRITERS_WORD])

    @property
    def header(self) -> Header:
        """The whole header, decoded now."""
        self._check_open()
        return read_header(self._shm.buf)

    def huge_kb(self) -> int:
        """kB of the segment this process maps in 2-MB pages (``ShmemPmdMapped`` of its mapping in
        /proc/self/smaps); 0 where that cannot be read."""
        self._check_open()
        return pages.pmd_mapped_kb(self._flat.ctypes.data - DATA_OFFSET)

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"Q-table handle {self._name!r} is closed")

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("owner" if self._owner else ("writer" if self._writer else "reader"))
        return f"SharedQTable({self._name!r}, run_id={self._run_id!r}, shape={self._shape}, {state})"

    # ------------------------------------------------------------ lifetime

    def close(self) -> None:
        """Detach this handle: decrement the writer count (if a writer), drop the views, unmap.

        Does not remove the segment (see :meth:`unlink`). Idempotent. If views obtained from
        ``q``/``flat`` are still referenced elsewhere, the unmapping is deferred until they are
        garbage collected (they stay valid until then); the descriptor is closed now.
        """
        if self._closed:
            return
        self._closed = True
        if self._writer:
            _add_writers(self._shm, self._hdr, -1)
        self._hdr = self._q = self._flat = None
        shm, self._shm = self._shm, None
        try:
            if not _FROMBUFFER_PINS:
                raise BufferError  # cannot tell whether views live: never unmap explicitly
            shm.close()
        except BufferError:
            # Someone still holds a view: the view's base keeps the mmap object alive and the mmap
            # unmaps itself when the last view is deallocated. Make SharedMemory.close() a no-op.
            if shm._buf is not None:
                shm._buf.release()
                shm._buf = None
            shm._mmap = None
            if shm._fd >= 0:
                os.close(shm._fd)
                shm._fd = -1

    def unlink(self) -> None:
        """Remove the segment name (owner only). Idempotent: removes exactly once, then no-ops.

        Processes that still have it mapped keep working on their mapping; new attaches fail.
        """
        if not self._owner:
            raise PermissionError(f"only the creator's handle may unlink {self._name!r}")
        if self._unlinked:
            return
        self._unlinked = True
        try:
            _shm_unlink(self._name)
        except FileNotFoundError:
            pass  # already removed (e.g. by `swarm clean --all`)

    def __enter__(self) -> SharedQTable:
        return self

    def __exit__(self, *exc: object) -> None:
        """Close; the owner also unlinks, so a ``with SharedQTable.create(...)`` block bounds its life."""
        try:
            self.close()
        finally:
            if self._owner:
                self.unlink()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def __reduce__(self):
        raise TypeError("SharedQTable handles cannot be pickled: attach by name in each process")

    # ------------------------------------------------------------ checkpoints

    def checkpoint(self, path: str | os.PathLike) -> Path:
        """Write the table, run id, episode and shape to ``path`` atomically (see module docstring)."""
        self._check_open()
        from .checkpoint import write_checkpoint

        return write_checkpoint(Path(path), self._q, self._run_id, self.episode)

    def restore(self, path: str | os.PathLike, *, require_same_run: bool = False) -> int:
        """Copy a checkpoint into the table and set the episode counter; return the episode.

        The checkpoint must hold a finite float32 table of this table's shape (else ValueError,
        and the table is untouched). ``require_same_run`` also demands the same run id.
        """
        self._check_open()
        if not self._writer:
            raise PermissionError("read-only handle (attached with writer=False) cannot restore")
        from .checkpoint import load_checkpoint

        ck = load_checkpoint(path)
        if ck.shape != self._shape:
            raise ValueError(f"checkpoint {path} has shape {ck.shape}, the table {self._shape}")
        if require_same_run and ck.run_id != self._run_id:
            raise ValueError(f"checkpoint {path} is from run {ck.run_id!r}, the table from {self._run_id!r}")
        np.copyto(self._q, ck.q)
        self.episode = ck.episode
        return ck.episode


def table_pages_note(table: SharedQTable) -> str:
    """One line for a creator whose table did not go into 2-MB pages (``collapse_error``)."""
    return (f"the table {table.name!r} is in 4-kB pages ({table.collapse_error}); it works the same, and the planner "
            "plans a few % slower (docs/emulator.md, \"Huge pages\")")


# --------------------------------------------------------------------------- processes


def _pid_alive(pid: int) -> bool:
    """Does a process with this pid exist (``os.kill(pid, 0)``)? Zombies count as dead.

    A recycled pid reads as alive, so a stale segment may survive one ``clean_stale`` pass.
    """
    if pid <= 0 or pid > 2**31 - 1:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, belongs to someone else
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            state = f.read().rsplit(b")", 1)[1].split()[0]
        return state not in (b"Z", b"X")
    except (OSError, IndexError):
        return True
