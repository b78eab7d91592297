"""The shared Q-table: header layout, permissions, ownership across processes, Hogwild writers
and stale-segment housekeeping (shared/qtable.py, its header shared/table_header.py, and
shared/segments.py); checkpoints are in test_checkpoint.py, the table's 2-MB pages
(shared/pages.py) in test_pages.py."""

from __future__ import annotations

import os
import stat
import struct
import subprocess
import sys
import time
from pathlib import Path
from uuid import uuid4

import numpy as np
import pytest

from shared.qtable import SHM_DIR, SharedQTable
from shared.segments import GRACE_S, clean_stale, list_segments, verdict
from shared.table_header import DATA_OFFSET, TableNotReady
from swarm.grid import Q_SHAPE

pytestmark = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="needs /dev/shm (Linux POSIX shared memory)")

ROOT = Path(__file__).resolve().parents[1]
SMALL = (3, 4, 5)
CHILD_ENV = dict(os.environ, PYTHONPATH=str(ROOT))


def _name(tag: str = "") -> str:
    return f"flocking-test-{os.getpid()}-{uuid4().hex[:8]}{tag}"


def _remove(*names: str) -> None:
    """Last-resort cleanup of /dev/shm entries (tests must leave nothing behind)."""
    for n in names:
        try:
            os.unlink(SHM_DIR / n)
        except FileNotFoundError:
            pass


def _exists(name: str) -> bool:
    return (SHM_DIR / name).exists()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_bytes().rsplit(b")", 1)[1].split()[0] not in (b"Z", b"X")
    except (OSError, IndexError):
        return True


def _wait_gone(pid: int | None, timeout: float = 15.0) -> None:
    """Wait until a (grand)child process, e.g. a child's resource tracker, has finished."""
    if pid is None:
        return
    deadline = time.monotonic() + timeout
    while _alive(pid):
        assert time.monotonic() < deadline, f"process {pid} still running after {timeout} s"
        time.sleep(0.02)


def _child(code: str, *args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    p = subprocess.run(
        [sys.executable, "-c", code, *args], env=CHILD_ENV, cwd=ROOT, capture_output=True, text=True, timeout=timeout
    )
    if check:
        assert p.returncode == 0, f"child failed ({p.returncode}):\n{p.stdout}\n{p.stderr}"
    return p


def _tracker_pid(stdout: str) -> int | None:
    line = [x for x in stdout.splitlines() if x.startswith("TRACKER ")][-1]
    v = line.split()[1]
    return None if v == "None" else int(v)


@pytest.fixture(scope="module", autouse=True)
def _nothing_left_behind():
    mine = f"flocking-test-{os.getpid()}-"
    yield
    left = [n for n in os.listdir(SHM_DIR) if n.startswith(mine)]
    _remove(*left)
    assert not left, f"tests left segments behind: {left}"


# --------------------------------------------------------------------------- round trip, header, errors


def test_create_attach_round_trip_and_header_bytes():
    name = _name()
    t = a = None
    try:
        t = SharedQTable.create(name, "run-A1", shape=Q_SHAPE)
        assert t.owner and t.writer and t.name == name and t.run_id == "run-A1"
        assert t.q.shape == Q_SHAPE and t.q.dtype == np.float32 and t.flat.shape == (int(np.prod(Q_SHAPE)),)
        assert t.writers == 1 and t.episode == 0
        assert not t.q.any()

        a = SharedQTable.attach(name, run_id="run-A1")
        assert not a.owner and a.writers == 2 and t.writers == 2
        t.q[10, 20, 3, 1, 2, 0, 2] = 1.25
        assert a.q[10, 20, 3, 1, 2, 0, 2] == np.float32(1.25)
        a.flat[-1] = -7.5
        assert t.q[-1, -1, -1, -1, -1, -1, -1] == np.float32(-7.5)
        assert np.shares_memory(t.q, t.flat)
        t.episode = 123456789012
        assert a.episode == 123456789012
        h = a.header
        assert (h.shape, h.run_id, h.creator_pid, h.version, h.dtype_code) == (Q_SHAPE, "run-A1", os.getpid(), 1, 1)
        assert abs(h.created - time.time()) < 60

        # The documented byte layout, read back independently of the module's struct format.
        raw = (SHM_DIR / name).read_bytes()
        n_table = DATA_OFFSET + 4 * int(np.prod(Q_SHAPE))
        assert len(raw) == 81_788_928 == -(-n_table // 2**21) * 2**21 and DATA_OFFSET == 256  # whole 2 MiB
        assert raw[n_table:] == bytes(len(raw) - n_table)
        assert raw[0:8] == b"FLOCKQT\0"
        assert struct.unpack_from("<III", raw, 8) == (1, 1, len(Q_SHAPE))
        assert struct.unpack_from("<8Q", raw, 24) == Q_SHAPE + (0,)
        assert raw[88:120] == b"run-A1".ljust(32, b"\0")
        assert struct.unpack_from("<QQQ", raw, 120) == (os.getpid(), 123456789012, 2)
        assert abs(struct.unpack_from("<d", raw, 144)[0] - h.created) < 1e-6
        assert raw[152:256] == bytes(104)
        assert struct.unpack_from("<f", raw, n_table - 4)[0] == -7.5  # flat[-1]
        assert struct.unpack_from("<f", raw, 256 + 4 * int(np.ravel_multi_index((10, 20, 3, 1, 2, 0, 2), Q_SHAPE)))[
            0
        ] == np.float32(1.25)

        a.close()
        assert a.closed and t.writers == 1
        a.close()  # idempotent
        assert t.writers == 1
        with pytest.raises(ValueError, match="closed"):
            a.q  # noqa: B018

        r = SharedQTable.attach(name, writer=False)
        assert t.writers == 1 and not r.q.flags.writeable and not r.flat.flags.writeable
        with pytest.raises(ValueError):
            r.flat[0] = 1.0
        r.episode = 99  # the header counter is settable by a read-only handle (the leader does this)
        assert t.episode == 99
        assert r.q[10, 20, 3, 1, 2, 0, 2] == np.float32(1.25)
        with pytest.raises(PermissionError):
            r.unlink()
        r.close()
        assert t.writers == 1
    finally:
        for h_ in (a, t):
            if h_ is not None:
                h_.close()
        if t is not None:
            t.unlink()
        _remove(name)
    assert not _exists(name)


def test_create_init_and_with_block_bounds_the_owner():
    name = _name()
    try:
        init = np.arange(np.prod(SMALL), dtype=np.float32).reshape(SMALL)
        with SharedQTable.create(name, "r", shape=SMALL, init=init) as t:
            np.testing.assert_array_equal(t.q, init)
            with SharedQTable.attach(name, shape=SMALL) as a:
                np.testing.assert_array_equal(a.q, init)
            assert _exists(name)  # an attacher's with-block does not remove it
        assert t.closed and not _exists(name)
        with SharedQTable.create(name, "r", shape=SMALL, init=2.5) as t:
            assert (t.q == 2.5).all()
        with pytest.raises(ValueError, match="finite"):
            SharedQTable.create(name, "r", shape=SMALL, init=np.nan)
        assert not _exists(name)
    finally:
        _remove(name)


def test_errors_bad_name_existing_missing_mismatch_foreign():
    name = _name()
    foreign = _name("-foreign")
    t = None
    try:
        for bad in ("q", "flocking", "flocking-a/b", "flocking-ä", "flocking-" + "x" * 192, "", "xflocking-a"):
            with pytest.raises(ValueError, match="invalid shared-memory name"):
                SharedQTable.create(bad, "r", shape=SMALL)
            with pytest.raises(ValueError, match="invalid shared-memory name"):
                SharedQTable.attach(bad)
        for bad_run in ("", "x" * 33, "é", "a\0b"):
            with pytest.raises(ValueError, match="run id"):
                SharedQTable.create(name, bad_run, shape=SMALL)
        assert not _exists(name)

        with pytest.raises(FileNotFoundError, match=name):
            SharedQTable.attach(name)

        t = SharedQTable.create(name, "run-1", shape=SMALL)
        with pytest.raises(FileExistsError, match="already exists"):
            SharedQTable.create(name, "run-2", shape=SMALL)
        with pytest.raises(ValueError, match="belongs to run 'run-1', not 'run-2'"):
            SharedQTable.attach(name, run_id="run-2", shape=SMALL)
        with pytest.raises(ValueError, match=r"shape \(3, 4, 5\)"):
            SharedQTable.attach(name)  # default expects Q_SHAPE
        assert t.writers == 1  # failed attaches did not count

        fd = os.open(SHM_DIR / foreign, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        os.write(fd, b"NOTQTBL!" + bytes(1000))
        os.close(fd)
        with pytest.raises(ValueError, match="bad magic"):
            SharedQTable.attach(foreign, shape=None)
        with pytest.raises(ValueError) as bad:
            SharedQTable.attach(foreign, shape=None)
        assert not isinstance(bad.value, TableNotReady)  # a foreign file: no point waiting for it
        os.truncate(SHM_DIR / foreign, 18)  # shorter than a header but not empty: foreign too (a creator sizes
        with pytest.raises(ValueError, match="too short") as bad:  # its segment at once)
            SharedQTable.attach(foreign, shape=None)
        assert not isinstance(bad.value, TableNotReady)
        os.truncate(SHM_DIR / foreign, 0)  # an empty segment: named in the error, and not ready yet
        with pytest.raises(TableNotReady, match=f"segment '{foreign}'.*is empty"):
            SharedQTable.attach(foreign, shape=None)
        os.truncate(SHM_DIR / foreign, 4096)  # sized, magic still zero: what a creator leaves mid-create
        with pytest.raises(TableNotReady, match="no header yet"):
            SharedQTable.attach(foreign, shape=None)
    finally:
        if t is not None:
            t.close()
            t.unlink()
        _remove(name, foreign)


def test_a_node_waits_for_a_table_its_creator_has_not_finished(monkeypatch):
    """A follower, planner or evaluator attaching between the segment's creation and its header
    (a race seen 3 times in 8 with nodes started together) waits for the header instead of
    failing; a segment that never gets one is an error at the timeout."""
    import threading

    from nodes.follower import attach_table

    name = _name()
    path = SHM_DIR / name
    fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)  # a creator between create and header
    os.close(fd)
    t = None
    try:
        with pytest.raises(SystemExit, match="was not completed"):
            attach_table(name, "run-w", 0.3, writer=False)

        def finish():
            os.unlink(path)
            holder.append(SharedQTable.create(name, "run-w"))

        holder: list = []
        timer = threading.Timer(0.4, finish)
        timer.start()
        a = attach_table(name, "run-w", 20.0, writer=True)
        timer.join()
        t = holder[0]
        assert a.run_id == "run-w" and t.writers == 2
        a.close()
    finally:
        if t is not None:
            t.close()
            t.unlink()
        _remove(name)


def test_close_with_outstanding_views_does_not_unmap_under_them():
    name = _name()
    try:
        t = SharedQTable.create(name, "r", shape=SMALL)
        a = SharedQTable.attach(name, shape=SMALL)
        view = a.q[1]
        flat = a.flat
        t.flat[25] = 3.0
        a.close()
        assert view[1, 0] == 3.0 and flat[25] == 3.0  # would segfault if the mapping were gone
        t.flat[25] = 4.0
        assert view[1, 0] == 4.0
        del view, flat
        t.close()
        t.unlink()
    finally:
        _remove(name)


# --------------------------------------------------------------------------- permissions


def test_segment_mode_is_0600_whatever_the_umask():
    names = []
    old = os.umask(0o022)
    try:
        for umask in (0o000, 0o022, 0o277):
            os.umask(umask)
            name = _name()
            names.append(name)
            with SharedQTable.create(name, "r", shape=SMALL):
                st = os.stat(SHM_DIR / name)
                assert stat.S_IMODE(st.st_mode) == 0o600, (oct(umask), oct(st.st_mode))
                assert st.st_uid == os.getuid()
    finally:
        os.umask(old)
        _remove(*names)


# --------------------------------------------------------------------------- ownership across processes

ATTACH_AND_EXIT = """
import sys
from multiprocessing import resource_tracker
from shared.qtable import SharedQTable
t = SharedQTable.attach(sys.argv[1], run_id=sys.argv[2])
t.flat[12345] = 42.0
t.episode = 7
print("TRACKER", resource_tracker._resource_tracker._pid, flush=True)
# exits normally without close(): nothing at interpreter exit may remove the segment
"""

PLAIN_ATTACH_AND_EXIT = """
import sys
from multiprocessing import resource_tracker, shared_memory
shm = shared_memory.SharedMemory(sys.argv[1])
print("TRACKER", resource_tracker._resource_tracker._pid, flush=True)
shm.close()
"""

CREATE_AND_CRASH = """
import os, sys
from multiprocessing import resource_tracker
from shared.qtable import SharedQTable
t = SharedQTable.create(sys.argv[1], "crashed", shape=(3, 4, 5))
t.q[1, 2, 3] = 9.0
t.episode = 5
print("TRACKER", resource_tracker._resource_tracker._pid, flush=True)
print("PID", os.getpid(), flush=True)
os._exit(3)
"""


def test_segment_survives_an_attaching_process_exit_and_owner_unlinks_once():
    name = _name()
    t = None
    try:
        t = SharedQTable.create(name, "own-run")
        p = _child(ATTACH_AND_EXIT, name, "own-run")
        _wait_gone(_tracker_pid(p.stdout))  # the child's resource tracker has done its exit cleanup
        time.sleep(0.1)
        assert _exists(name), "an attaching process's exit removed the segment (resource tracker)"
        assert t.flat[12345] == 42.0 and t.episode == 7
        with SharedQTable.attach(name, run_id="own-run") as again:  # still attachable by name
            assert again.flat[12345] == 42.0
        t.unlink()
        assert not _exists(name)
        t.unlink()  # a second call is a no-op
        assert not _exists(name)
        assert t.flat[12345] == 42.0  # the mapping outlives the name
        t.close()
        t.unlink()
        assert not _exists(name)
    finally:
        if t is not None:
            t.close()
        _remove(name)


def test_control_plain_sharedmemory_attacher_exit_removes_the_segment():
    """The hazard the module works around is real here: this proves the test above can fail."""
    name = _name()
    t = None
    try:
        t = SharedQTable.create(name, "r", shape=SMALL)
        p = _child(PLAIN_ATTACH_AND_EXIT, name)
        _wait_gone(_tracker_pid(p.stdout))
        assert not _exists(name), "plain SharedMemory attach no longer unlinks at exit? (then relax this control)"
        t.unlink()  # already gone: must not raise
    finally:
        if t is not None:
            t.close()
        _remove(name)


def test_segment_survives_creator_crash_and_clean_stale_removes_it():
    base = _name()
    dead, live = base + "-dead", base + "-live"
    t = None
    try:
        t = SharedQTable.create(live, "alive", shape=SMALL)
        p = _child(CREATE_AND_CRASH, dead, check=False)
        assert p.returncode == 3, p.stderr
        _wait_gone(_tracker_pid(p.stdout))
        child_pid = int([x for x in p.stdout.splitlines() if x.startswith("PID ")][0].split()[1])
        assert _exists(dead), "the creator's crash removed the segment"
        with SharedQTable.attach(dead, run_id="crashed", shape=SMALL, writer=False) as r:
            assert r.q[1, 2, 3] == 9.0 and r.episode == 5

        segs = {s["name"]: s for s in list_segments(prefix=base)}
        assert set(segs) == {dead, live}
        assert segs[dead]["creator_pid"] == child_pid and segs[dead]["creator_alive"] is False
        assert segs[live]["creator_pid"] == os.getpid() and segs[live]["creator_alive"] is True

        assert clean_stale(prefix=base) == [dead]
        assert not _exists(dead) and _exists(live)
        assert clean_stale(prefix=base) == []
    finally:
        if t is not None:
            t.close()
            t.unlink()
        _remove(dead, live)


def _crashed_creators_segment(name: str) -> list[dict]:
    """A segment ``name`` whose creator (a child) crashed, once that child's resource tracker is
    gone too; returns the stale listing of it."""
    p = _child(CREATE_AND_CRASH, name, check=False)
    assert p.returncode == 3, p.stderr
    _wait_gone(_tracker_pid(p.stdout))
    before = list_segments(prefix=name)
    assert [s["name"] for s in before] == [name] and not before[0]["creator_alive"]
    return before


def test_clean_keeps_a_segment_mapped_between_its_listing_and_its_removal():
    """`swarm clean` lists, then removes: a stale table adopted or mapped in between (a leader
    resumed meanwhile) is looked at again just before it goes, and kept (it used to be removed
    from the stale listing, under the new owner's feet)."""
    dead = _name() + "-race"
    try:
        before = _crashed_creators_segment(dead)
        with SharedQTable.attach(dead, run_id="crashed", shape=SMALL, writer=False):  # mapped after the listing
            assert clean_stale(prefix=dead, segments=before) == [] and _exists(dead)
        assert clean_stale(prefix=dead, segments=before) == [dead] and not _exists(dead)  # unmapped again: stale
    finally:
        _remove(dead)


def test_clean_and_an_attach_at_the_same_instant_never_leave_a_node_on_a_removed_table(monkeypatch):
    """The last window of `swarm clean`: its last look and the unlink happen under the segment's
    lock; an attacher maps first, then takes the lock and checks the segment is still linked."""
    import fcntl

    from shared import pages, qtable

    dead = _name() + "-lock"
    try:
        before = _crashed_creators_segment(dead)
        # an attach holding the lock (between its mapping and its check): clean keeps the segment
        fd = os.open(SHM_DIR / dead, os.O_RDONLY)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            assert clean_stale(prefix=dead, segments=before) == [] and _exists(dead)
        finally:
            os.close(fd)
        # clean's unlink landing between an attacher's mapping and its lock: the attacher is told
        align = pages.align

        def align_then_removed(shm):
            align(shm)
            qtable._shm_unlink(shm.name.lstrip("/"))

        monkeypatch.setattr(pages, "align", align_then_removed)
        with pytest.raises(FileNotFoundError, match="was removed"):
            SharedQTable.attach(dead, run_id="crashed", shape=SMALL)
        assert not _exists(dead)
    finally:
        _remove(dead)


# --------------------------------------------------------------------------- lock-free writers

HAMMER = """
import sys
import time
import numba as nb
import numpy as np
from shared.qtable import SharedQTable

@nb.njit(cache=False)
def hammer(flat, hot, k, seed):
    np.random.seed(seed)
    counts = np.zeros(hot.size, np.int64)
    for _ in range(k):
        j = np.random.randint(0, hot.size)
        flat[hot[j]] += np.float32(1.0)  # load, add, store: no lock, no atomic
        counts[j] += 1
    return counts

name, out, seed, k = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
hot = np.array([int(x) for x in sys.argv[5].split(",")], dtype=np.int64)
t = SharedQTable.attach(name)
hammer(np.zeros(hot.max() + 1, np.float32), hot, 10, 0)  # compile before the start gate
print("READY", flush=True)
go = int(sys.stdin.readline())  # start gate: a CLOCK_MONOTONIC instant shared by all three
time.sleep(max(0.0, (go - time.monotonic_ns()) / 1e9 - 0.003))  # sleep, leaving the cores free
while time.monotonic_ns() < go:  # then spin to the instant
    pass
t0 = time.monotonic_ns()
counts = hammer(t.flat, hot, k, seed)
t1 = time.monotonic_ns()
np.save(out, counts)
t.close()
print("DONE", t0, t1, int(counts.sum()), flush=True)
"""


def test_lock_free_writers_lose_updates_but_never_tear(tmp_path):
    n_proc, k = 3, 200_000
    name = _name()
    t = None
    procs = []
    try:
        t = SharedQTable.create(name, "hogwild")
        rng = np.random.default_rng(7)
        start = int(rng.integers(0, t.flat.size - 64))
        hot = np.arange(start, start + 64)  # 64 adjacent cells: 4 cache lines, heavy contention
        hot_arg = ",".join(str(i) for i in hot)
        for i in range(n_proc):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", HAMMER, name, str(tmp_path / f"c{i}.npy"), str(1000 + i), str(k), hot_arg],
                    env=CHILD_ENV,
                    cwd=ROOT,
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
            )
        for p in procs:
            line = p.stdout.readline()
            assert line.strip() == "READY", (line, p.stderr.read() if p.poll() is not None else "")
        assert t.writers == 1 + n_proc
        go = time.monotonic_ns() + 100_000_000  # all three start at the same instant, 100 ms from now
        for p in procs:
            p.stdin.write(f"{go}\n")
            p.stdin.flush()
        outs = [p.communicate(timeout=60) for p in procs]
        for p, (out, err) in zip(procs, outs, strict=True):
            assert p.returncode == 0, err
            assert out.split()[-1] == str(k)
        spans = [tuple(int(x) for x in out.split()[-3:-1]) for out, _ in outs]
        pairs = [(a, b) for i, a in enumerate(spans) for b in spans[i + 1 :]]
        overlap_ms = sum(max(0, min(a[1], b[1]) - max(a[0], b[0])) for a, b in pairs) / 1e6  # scheduling-dependent
        durations_ms = [round((e - s) / 1e6, 2) for s, e in spans]
        starts_ms = [round((s - spans[0][0]) / 1e6, 2) for s, _ in spans]

        exact = sum(np.load(tmp_path / f"c{i}.npy") for i in range(n_proc))
        assert exact.sum() == n_proc * k

        flat = t.flat
        assert np.isfinite(flat).all(), "NaN/inf in the table"
        assert (flat >= 0).all()
        assert (flat == np.round(flat)).all(), "a non-integral value: a torn or garbled store"
        vals = flat[hot].astype(np.int64)
        total = int(flat.sum(dtype=np.float64))
        assert total == vals.sum(), "a cell outside the hot set was written"
        assert (vals <= exact).all() and (vals >= 1).all()
        assert total <= n_proc * k
        rate = 1.0 - total / (n_proc * k)
        print(
            f"\nHogwild: {n_proc} processes x {k} increments on 64 hot cells: sum {total} of {n_proc * k}, "
            f"lost-update rate {rate:.4%}, worst cell lost {int((exact - vals).max())} of {int(exact.max())}; "
            f"kernels took {durations_ms} ms, started at {starts_ms} ms, ran concurrently {overlap_ms:.2f} ms (pairs)"
        )
        assert 0.0 <= rate < 1.0
        assert t.writers == 1
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        if t is not None:
            t.close()
            t.unlink()
        _remove(name)


# --------------------------------------------------------------------------- housekeeping


def test_list_segments_and_clean_stale(tmp_path):
    base = _name()
    live, dead, foreign, other = base + "-a-live", base + "-b-dead", base + "-c-foreign", base + "-d-other"
    fifo = base + "-c-fifo"
    handles = []
    try:
        t_live = SharedQTable.create(live, "L", shape=SMALL)
        handles.append(t_live)
        t_live.episode = 11
        handles.append(SharedQTable.attach(live, shape=SMALL))
        t_dead = SharedQTable.create(dead, "D", shape=SMALL)
        handles.append(t_dead)
        gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
        dead_pid = int(gone.stdout)  # reaped: a pid with no process (barring immediate reuse)
        with open(SHM_DIR / dead, "r+b") as f:  # forge the creator pid field (byte 120)
            f.seek(120)
            f.write(struct.pack("<Q", dead_pid))
        fd = os.open(SHM_DIR / foreign, os.O_CREAT | os.O_EXCL | os.O_RDWR, 0o600)
        os.write(fd, b"\0" * 100)
        os.close(fd)

        segs = list_segments(prefix=base)
        assert [s["name"] for s in segs] == [live, dead, foreign]
        s_live, s_dead, s_foreign = segs
        assert s_live["valid"] and s_live["run_id"] == "L" and s_live["creator_pid"] == os.getpid()
        assert s_live["creator_alive"] is True and s_live["episode"] == 11 and s_live["writers"] == 2
        assert s_live["size"] == DATA_OFFSET + 4 * 60 and s_live["shape"] == SMALL
        assert s_dead["creator_pid"] == dead_pid and s_dead["creator_alive"] is False and s_dead["run_id"] == "D"
        assert not s_foreign["valid"] and s_foreign["run_id"] is None and "short" in s_foreign["error"]
        assert s_foreign["size"] == 100
        assert any(s["name"] == live for s in list_segments())  # default prefix "flocking-"
        assert list_segments(prefix=other) == []

        assert s_live["mapped_by"] == [os.getpid()] and s_dead["mapped_by"] == [os.getpid()]
        # a dead creator's table that some process still maps is in use: kept
        assert clean_stale(prefix=base) == [] and _exists(dead)
        t_dead.close()
        assert clean_stale(prefix=base) == [dead]
        assert [s["name"] for s in list_segments(prefix=base)] == [live, foreign]
        assert _exists(live) and _exists(foreign)  # the foreign file is too new to be called stale
        assert t_live.q.sum() == 0.0  # the live table is untouched
        old = time.time() - GRACE_S - 1
        os.utime(SHM_DIR / foreign, (old, old))
        os.mkfifo(SHM_DIR / fifo)
        (s_foreign,) = [s for s in list_segments(prefix=base) if s["name"] == foreign]
        assert verdict(s_foreign)[0] and "no readable header" in verdict(s_foreign)[1]
        (s_fifo,) = [s for s in list_segments(prefix=base) if s["name"] == fifo]  # listed without blocking
        assert s_fifo["error"] == "not a regular file" and not verdict(s_fifo)[0]
        assert clean_stale(prefix=base) == [foreign]
        assert _exists(live) and _exists(fifo)

        assert clean_stale(prefix=base, all=True) == [live, fifo]
        assert list_segments(prefix=base) == []
        t_dead.unlink()  # its name was removed by clean_stale: still no error
        t_live.unlink()
    finally:
        for h in handles:
            h.close()
        _remove(live, dead, foreign, fifo)
        _remove(live, dead, foreign, other)


def test_an_init_that_does_not_fit_is_a_clear_error_and_leaves_no_segment():
    """An init that broadcasts with the shape but not to it ((2, 3) for (3,)) used to fail while
    being copied, and the failed close then hid the error and kept the half-made segment."""
    name = _name("-init")
    try:
        with pytest.raises(ValueError, match=r"does not fit a table of shape \(3,\)"):
            SharedQTable.create(name, "r", shape=(3,), init=np.zeros((2, 3)))
        assert not _exists(name)
        t = SharedQTable.create(name, "r", shape=SMALL, init=np.arange(5, dtype=np.float32))  # broadcast: fine
        assert t.q[2, 3].tolist() == [0, 1, 2, 3, 4]
        t.close()
        t.unlink()
    finally:
        _remove(name)


def test_a_table_that_does_not_fit_in_dev_shm_is_refused_at_creation(monkeypatch):
    """The pages are reserved when the table is made: a /dev/shm too small for it (Docker's default
    64 MB against 80 MB) fails create() with a clear error and leaves nothing, instead of a SIGBUS in
    the first writer (the reservation itself is exercised by every other create in these tests)."""
    import errno

    import shared.qtable as qt

    name = _name()
    calls = []

    def full(fd, offset, size):
        calls.append(size)
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(qt.os, "posix_fallocate", full)
    try:
        with pytest.raises(OSError, match="not enough shared memory in /dev/shm for the table") as exc:
            SharedQTable.create(name, "r", shape=SMALL)
        assert exc.value.errno == errno.ENOSPC and calls == [DATA_OFFSET + 4 * 60]
        assert not _exists(name)
    finally:
        _remove(name)


def test_swarm_clean_run_touches_only_that_runs_segments():
    """`swarm clean --run R` removes R's stale table and leaves another run's, stale too, alone (on a
    shared machine `--all` or a plain clean would take everyone's)."""
    import json

    ids = [f"cl{os.getpid()}a", f"cl{os.getpid()}b"]
    names = [f"flocking-{r}" for r in ids]
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    try:
        for name, run in zip(names, ids, strict=True):
            SharedQTable.create(name, run, shape=SMALL).close()
            with open(SHM_DIR / name, "r+b") as f:  # a dead creator (byte 120): stale once nobody maps it
                f.seek(120)
                f.write(struct.pack("<Q", int(gone.stdout)))
        r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "clean", "--run", ids[0], "--json"],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        out = json.loads(r.stdout)
        assert out["removed"] == [names[0]] and [s["name"] for s in out["segments"]] == [names[0]]
        assert not _exists(names[0]) and _exists(names[1])
    finally:
        _remove(*names)
