"""The shared Q-table in 2-MB pages on any /dev/shm (shared/pages.py, used by shared/qtable.py): the
mapping 2-MB aligned in every process, the creator's MADV_COLLAPSE, and the table working the
same wherever either is not to be had."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_qtable import CHILD_ENV, SMALL, _exists, _name, _remove

from shared.qtable import SHM_DIR, SharedQTable
from shared.table_header import DATA_OFFSET
from swarm.grid import Q_SHAPE

pytestmark = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="needs /dev/shm (Linux POSIX shared memory)")


_HUGE_CHILD = """
import sys
from shared.qtable import SharedQTable
a = SharedQTable.attach(sys.argv[1], "r-huge")
total = float(a.flat[::1024].sum(dtype="f8"))  # touches every page
print(a.huge_kb(), (a.flat.ctypes.data - 256) % 2**21, total, float(a.flat[12345]))
a.flat[777] = -2.5
a.close()
"""


def test_the_table_is_mapped_in_2mb_pages_by_its_creator_and_every_attacher():
    """MADV_COLLAPSE (Linux >= 6.1) on a 2-MB-aligned mapping puts the table in 2-MB pages even on a
    /dev/shm mounted huge=never (tmpfs's default); the values survive it, and another process's
    mapping gets the same pages."""
    name = _name()
    init = (np.arange(int(np.prod(Q_SHAPE)), dtype=np.float32) % 1000.0).reshape(Q_SHAPE)
    try:
        with SharedQTable.create(name, "r-huge", init=init) as t:
            kernel = tuple(int(v) for v in os.uname().release.split("-")[0].split(".")[:2])
            if t.collapse_error is not None and kernel < (6, 1):  # MADV_COLLAPSE came with Linux 6.1
                pytest.skip(f"kernel {os.uname().release}: {t.collapse_error}")
            assert t.collapse_error is None
            assert (t.flat.ctypes.data - DATA_OFFSET) % 2**21 == 0
            assert t.huge_kb() == 81_788_928 // 1024  # the whole segment, 39 pages of 2 MB
            assert np.array_equal(t.q, init)
            out = subprocess.run([sys.executable, "-c", _HUGE_CHILD, name], env=CHILD_ENV, capture_output=True,
                                 text=True, timeout=120)
            assert out.returncode == 0, out.stderr
            kb, misalign, total, v = out.stdout.split()
            assert int(kb) >= 78_000 and int(misalign) == 0
            assert float(total) == float(init.reshape(-1)[::1024].sum(dtype="f8")) and float(v) == 345.0
            assert t.flat[777] == np.float32(-2.5) and t.writers == 1
    finally:
        _remove(name)


_WITHIN_SIZE = """
from shared.qtable import SharedQTable
t = SharedQTable.create("NAME", "r")
print(t.collapse_error, t.huge_kb())
t.close()
t.unlink()
"""


def test_on_a_dev_shm_mounted_huge_within_size_a_new_table_is_in_2mb_pages_and_says_so():
    """There the mount gives the file 2-MB pages already, and MADV_COLLAPSE refuses a range not yet
    mapped by the caller: the creator maps every 2-MB page first (a table created without init used
    to report "4-kB pages" while it was in 2-MB pages). Needs root, for a private mount namespace."""
    import shutil

    if os.geteuid() != 0 or shutil.which("unshare") is None:
        pytest.skip("needs root and unshare(1) for a private /dev/shm mount")
    name = _name()
    script = (f"mount -t tmpfs -o size=200M,huge=within_size tmpfs /dev/shm && "
              f"exec {sys.executable} -c '{_WITHIN_SIZE.replace('NAME', name)}'")
    out = subprocess.run(["unshare", "-m", "--propagation", "private", "sh", "-c", script], env=CHILD_ENV,
                         capture_output=True, text=True, timeout=120)
    if out.returncode != 0 and ("not permitted" in out.stderr or "ermission denied" in out.stderr):
        pytest.skip(f"no private mount here (a container without CAP_SYS_ADMIN?): {out.stderr.strip()}")
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["None", str(81_788_928 // 1024)]


def test_without_huge_pages_or_when_the_aligned_mapping_fails_the_table_works_the_same(monkeypatch):
    from shared import pages

    name = _name()
    with SharedQTable.create(name, "r", shape=SMALL) as t:
        assert t.collapse_error == "not mapped 2-MB aligned (smaller than one 2-MB page)" and t.huge_kb() == 0
    try:
        with SharedQTable.create(name, "r", huge_pages=False) as t:
            assert t.collapse_error == "not asked for (huge_pages=False)" and t.huge_kb() == 0
            assert (SHM_DIR / name).stat().st_size == DATA_OFFSET + 4 * int(np.prod(Q_SHAPE))
            t.flat[-1] = 1.0
        monkeypatch.setattr(pages, "_libc_mmap", lambda: (lambda *a: 2**64 - 1))  # MAP_FAILED
        with SharedQTable.create(name, "r") as t:  # Python's own (unaligned) mapping is kept
            assert not hasattr(t._shm, "_flock_base") and t.collapse_error == "not mapped 2-MB aligned"
            a = SharedQTable.attach(name, "r")
            a.flat[-1] = 5.0
            assert t.flat[-1] == 5.0 and t.q[0, 0, 0, 0, 0, 0, 0] == 0.0
            a.close()
        assert not _exists(name)
    finally:
        _remove(name)


def test_an_aligned_mapping_stays_valid_under_outstanding_views_and_unmaps_with_them():
    name = _name()
    try:
        t = SharedQTable.create(name, "r")
        a = SharedQTable.attach(name)
        assert hasattr(a._shm, "_flock_base")
        view = a.q[60]
        t.q[60, 0, 0, 0, 0, 0, 1] = 3.0
        a.close()
        assert view[0, 0, 0, 0, 0, 1] == 3.0  # would segfault if the mapping were gone
        t.close()
        t.unlink()
        assert view[0, 0, 0, 0, 0, 1] == 3.0
        start = view.ctypes.data
        del view  # the last view: the reservation and the segment's mapping go with it
        maps = Path("/proc/self/maps").read_text()
        assert name not in maps
        assert not any(int(r.split("-")[0], 16) <= start < int(r.split()[0].split("-")[1], 16)
                       for r in maps.splitlines())
    finally:
        _remove(name)
