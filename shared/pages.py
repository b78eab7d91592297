"""The shared Q-table in 2-MB pages, on any ``/dev/shm`` (docs/emulator.md, "Huge pages").

tmpfs gives its files 4-kB pages unless it is mounted with ``huge=within_size`` or ``always``
(its default is ``never``), and with 4-kB pages the planner's random reads of the 80-MB table
miss the TLB. So every process maps a segment of 2 MiB or more at a 2-MB-aligned address
(:func:`align`; the kernel places a tmpfs file's mapping anywhere when the mount says
``never``), and the table's creator asks the kernel to move its pages into 2-MB pages
(:func:`collapse`, ``madvise(MADV_COLLAPSE)``, Linux 6.1 and later; for shmem it applies whatever
the mount's option, unless ``shmem_enabled`` is ``deny``). Processes that map the table
afterwards get those pages as 2-MB mappings as they touch them (:func:`pmd_mapped_kb`). All of it
is best effort: where the kernel refuses, the table works the same in 4-kB pages.
"""

from __future__ import annotations

import ctypes
import mmap
import platform
import sys
from multiprocessing import shared_memory
from typing import Any

import numpy as np

HUGE_PAGE = 2 << 20
"""Size of a transparent huge page (x86-64, arm64 with 4-kB base pages)."""
MADV_COLLAPSE = getattr(mmap, "MADV_COLLAPSE", 25)
"""madvise advice that makes a range's pages 2-MB pages now (Linux 6.1; Python's mmap names it
from 3.12 on). For shmem it applies even where the mount's ``huge=`` option is ``never``."""

_MAP_FIXED = 0x10
_MAP_NORESERVE = 0x4000  # both as on x86-64 and arm64 (align runs only there)
_mmap_fn = None


def _libc_mmap():
    """libc's ``mmap``, which takes an address (Python's ``mmap.mmap`` does not)."""
    global _mmap_fn
    if _mmap_fn is None:
        fn = ctypes.CDLL(None, use_errno=True).mmap
        fn.restype = ctypes.c_void_p
        fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long]
        _mmap_fn = fn
    return _mmap_fn


def _address(buf: Any) -> int:
    view = ctypes.c_char.from_buffer(buf)
    try:
        return ctypes.addressof(view)
    finally:
        del view


def align(shm: shared_memory.SharedMemory) -> None:
    """Map a segment of 2 MiB or more again at a 2-MB-aligned address, so that it can be mapped in
    2-MB pages (module docstring; with tmpfs's ``huge=never`` the kernel places a
    file's mapping anywhere). A private, unreserved anonymous mapping one huge page longer than the
    segment is made with Python's ``mmap``; the segment is mapped over its aligned part
    (``MAP_FIXED``); that ``mmap`` object then stands for the segment's (``shm._mmap``; ``shm.buf``
    is the segment's part of it, at ``shm._flock_base``), and closing it unmaps both. On any
    failure the mapping ``SharedMemory`` made is kept."""
    size = shm.size
    if size < HUGE_PAGE or not sys.platform.startswith("linux") or platform.machine() not in ("x86_64", "aarch64"):
        return
    try:
        fn = _libc_mmap()
        res = mmap.mmap(-1, size + HUGE_PAGE, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_NORESERVE)
    except (OSError, AttributeError, ValueError):
        return
    base = _address(res)
    off = -base % HUGE_PAGE
    got = fn(base + off, size, mmap.PROT_READ | mmap.PROT_WRITE, mmap.MAP_SHARED | _MAP_FIXED, shm._fd, 0)
    if got != base + off:  # MAP_FAILED: the reservation is untouched
        res.close()
        return
    view = memoryview(res)[off : off + size]
    try:
        shm._buf.release()
        shm._mmap.close()  # BufferError if something else still exports it: keep it, drop ours
    except BufferError:
        shm._buf = memoryview(shm._mmap)
        view.release()
        res.close()
        return
    shm._mmap, shm._buf, shm._flock_base = res, view, off


def base(shm: shared_memory.SharedMemory) -> int:
    """Offset of the segment's first byte in ``shm._mmap`` (0 unless :func:`align` moved it)."""
    return getattr(shm, "_flock_base", 0)


def collapse(shm: shared_memory.SharedMemory) -> str | None:
    """Put the segment's pages in 2-MB pages (``MADV_COLLAPSE``, module docstring); None
    once done, else why not (the segment is unchanged and works the same in 4-kB pages)."""
    madvise = getattr(shm._mmap, "madvise", None)
    if madvise is None:  # pragma: no cover - not Linux
        return "madvise is not available here"
    if not hasattr(shm, "_flock_base"):
        return "not mapped 2-MB aligned" + (" (smaller than one 2-MB page)" if shm.size < HUGE_PAGE else "")
    # every 2-MB page mapped first: where the mount gave the file huge pages already (huge=within_size),
    # MADV_COLLAPSE refuses a range that is in 2-MB pages but not yet mapped by this process
    np.frombuffer(shm._mmap, np.uint8, count=shm.size, offset=base(shm))[::HUGE_PAGE].sum()
    try:
        madvise(MADV_COLLAPSE, base(shm), shm.size)  # the segment's part only, never align's slack
    except OSError as exc:
        return f"MADV_COLLAPSE refused: {exc.strerror or exc}"
    return None


def pmd_mapped_kb(start: int) -> int:
    """kB that this process maps in 2-MB pages in the mapping that holds address ``start``
    (``ShmemPmdMapped`` in /proc/self/smaps); 0 where that cannot be read."""
    try:
        with open("/proc/self/smaps") as f:
            inside = False
            for line in f:
                head = line.split(None, 1)[0]
                if "-" in head and not head.endswith(":"):
                    lo, hi = (int(v, 16) for v in head.split("-"))
                    inside = lo <= start < hi
                elif inside and head == "ShmemPmdMapped:":
                    return int(line.split()[1])
    except (OSError, ValueError):
        return 0  # no /proc (not Linux), or a kernel without the field
    return 0
