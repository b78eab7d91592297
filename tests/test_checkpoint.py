"""Checkpoints of the shared Q-table: atomic writes, restores, and the clear errors of files
that cannot be restored (shared/checkpoint.py, SharedQTable.checkpoint/restore, and the
leader's --resume from a checkpoint)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from test_qtable import SMALL, _exists, _name, _remove

from shared import qtable
from shared.checkpoint import load_checkpoint, write_checkpoint
from shared.qtable import SHM_DIR, SharedQTable

pytestmark = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="needs /dev/shm (Linux POSIX shared memory)")


def test_checkpoint_restore_round_trip_atomic(tmp_path, monkeypatch):
    name = _name()
    t = None
    try:
        rng = np.random.default_rng(3)
        init = rng.normal(size=SMALL).astype(np.float32)
        t = SharedQTable.create(name, "ck-run", shape=SMALL, init=init)
        t.episode = 17
        path = tmp_path / "q.npz"
        assert t.checkpoint(path) == path
        assert os.listdir(tmp_path) == ["q.npz"]

        ck = load_checkpoint(path)
        np.testing.assert_array_equal(ck.q, init)
        assert (ck.run_id, ck.episode, ck.shape, ck.version) == ("ck-run", 17, SMALL, 1)
        with np.load(path, allow_pickle=False) as z:  # plain arrays only, no pickled objects
            assert set(z.files) == {"q", "run_id", "episode", "shape", "version"}

        t.q[...] = 0.0
        t.episode = 0
        assert t.restore(path) == 17
        np.testing.assert_array_equal(t.q, init)
        assert t.episode == 17

        # Overwrite: still one file, new content.
        t.q[0, 0, 0] = 99.0
        t.episode = 18
        t.checkpoint(str(path))
        assert os.listdir(tmp_path) == ["q.npz"]
        assert load_checkpoint(path).episode == 18 and load_checkpoint(path).q[0, 0, 0] == 99.0

        # A write that fails half-way leaves the old checkpoint intact and no temporary file.
        def broken_savez(f, **arrays):
            f.write(b"PK\x03\x04 half a zip")
            raise OSError("disk full (simulated)")

        monkeypatch.setattr(qtable.np, "savez", broken_savez)
        t.episode = 19
        with pytest.raises(OSError, match="simulated"):
            t.checkpoint(path)
        monkeypatch.undo()
        assert os.listdir(tmp_path) == ["q.npz"]
        assert load_checkpoint(path).episode == 18

        with SharedQTable.attach(name, shape=SMALL, writer=False) as r, pytest.raises(PermissionError):
            r.restore(path)
    finally:
        if t is not None:
            t.close()
            t.unlink()
        _remove(name)


def test_restore_rejects_nan_wrong_shape_wrong_dtype(tmp_path):
    name = _name()
    t = None
    try:
        t = SharedQTable.create(name, "ck", shape=SMALL, init=1.0)
        t.episode = 4

        def write(fname, q, shape=None):
            p = tmp_path / fname
            np.savez(
                p, q=q, run_id=np.array("other"), episode=np.array(9, np.uint64),
                shape=np.array(q.shape if shape is None else shape, np.int64),
            )  # fmt: skip
            return p

        bad_q = np.zeros(SMALL, np.float32)
        bad_q[1, 1, 1] = np.nan
        inf_q = np.zeros(SMALL, np.float32)
        inf_q[0, 0, 0] = np.inf
        cases = [
            (write("nan.npz", bad_q), "non-finite"),
            (write("inf.npz", inf_q), "non-finite"),
            (write("shape.npz", np.zeros((3, 4, 6), np.float32)), "shape"),
            (write("dtype.npz", np.zeros(SMALL, np.float64)), "float32"),
            (write("lying.npz", np.zeros(SMALL, np.float32), shape=(60,)), "inconsistent"),
        ]
        for path, msg in cases:
            with pytest.raises(ValueError, match=msg):
                t.restore(path)
            assert (t.q == 1.0).all() and t.episode == 4  # untouched
        missing = tmp_path / "missing.npz"
        np.savez(missing, q=np.zeros(SMALL, np.float32))
        with pytest.raises(ValueError, match="lacks"):
            load_checkpoint(missing)

        good = write("good.npz", np.full(SMALL, 2.0, np.float32))
        with pytest.raises(ValueError, match="run"):
            t.restore(good, require_same_run=True)
        assert t.restore(good) == 9 and (t.q == 2.0).all() and t.episode == 9
    finally:
        if t is not None:
            t.close()
            t.unlink()
        _remove(name)


def test_unreadable_checkpoints_are_a_clear_error(tmp_path):
    import zipfile

    good = tmp_path / "good.npz"
    name = _name("-ck")
    t = SharedQTable.create(name, "r", shape=SMALL)
    try:
        t.q[1, 1, 1] = 2.5
        t.checkpoint(good)
    finally:
        t.close()
        t.unlink()
    data = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "empty.npz").write_bytes(b"")
    np.save(tmp_path / "plain.npy", np.zeros(3, np.float32))
    (tmp_path / "plain.npy").rename(tmp_path / "plain.npz")
    np.savez(tmp_path / "scalar.npz", q=np.zeros(3, np.float32), run_id=np.array("r"), episode=np.array(1),
             shape=np.array(3))
    i = data.index(b"\x93NUMPY")  # flip a byte of the stored table: the zip's CRC no longer holds
    (tmp_path / "crc.npz").write_bytes(data[:i + 200] + bytes([data[i + 200] ^ 0xFF]) + data[i + 201:])
    assert zipfile.is_zipfile(tmp_path / "crc.npz")
    for bad in ("trunc", "empty", "plain", "scalar", "crc"):
        with pytest.raises(ValueError, match="checkpoint"):
            load_checkpoint(tmp_path / f"{bad}.npz")
    # what is not a zip archive at all is called what it is, not "pickled data" to be loaded unsafely
    (tmp_path / "noise.npz").write_bytes(bytes(range(256)) * 4)
    for bad, words in (("noise", "is not a checkpoint: it is not an .npz archive"), ("empty", "the file is empty"),
                       ("plain", "a bare .npy array")):
        with pytest.raises(ValueError, match=words):
            load_checkpoint(tmp_path / f"{bad}.npz")
    # a layout version this build does not read, and fields of another kind than write_checkpoint's
    q = np.zeros(SMALL, np.float32)
    fields = dict(q=q, run_id=np.array("r"), episode=np.array(1, np.uint64), shape=np.array(SMALL),
                  version=np.array(1, np.uint32))
    for tag, change, words in (("version", {"version": np.array(99, np.uint32)}, "layout version 99"),
                               ("runs", {"run_id": np.array(["a", "b"])}, "run_id is a 1-d"),
                               ("episode", {"episode": np.array(2.7)}, "episode is a 0-d float64"),
                               ("shape", {"shape": np.array([3.0, 4.0, 5.0])}, "shape is a 1-d float64")):
        np.savez(tmp_path / f"{tag}.npz", **{**fields, **change})
        with pytest.raises(ValueError, match=words):
            load_checkpoint(tmp_path / f"{tag}.npz")
    np.savez(tmp_path / "fine.npz", **fields)
    assert load_checkpoint(tmp_path / "fine.npz").episode == 1
    assert load_checkpoint(good).q[1, 1, 1] == 2.5


def test_a_table_with_nan_is_not_checkpointed_and_the_last_good_one_stays(tmp_path):
    ck = tmp_path / "ck.npz"
    name = _name("-nan")
    t = SharedQTable.create(name, "r", shape=SMALL)
    try:
        t.episode = 3
        t.checkpoint(ck)
        t.q[0, 0, 0] = np.nan
        t.episode = 4
        with pytest.raises(ValueError, match="non-finite"):
            t.checkpoint(ck)
    finally:
        t.close()
        t.unlink()
    assert load_checkpoint(ck).episode == 3 and not list(tmp_path.glob(".ck.npz.*.tmp"))


def test_the_leader_refuses_an_unreadable_or_misshapen_checkpoint(tmp_path):
    from nodes.leader import open_table
    from shared.checkpoint import write_checkpoint

    run = f"rck{os.getpid()}"
    name = f"flocking-{run}"
    small = write_checkpoint(tmp_path / "small.npz", np.array([1, 2, 3], np.float32), run, 42)
    (tmp_path / "trunc.npz").write_bytes(small.read_bytes()[:40])
    try:
        with pytest.raises(ValueError, match=r"holds a table of shape \(3,\)"):
            open_table(name, run, create=False, resume=True, checkpoint=str(small))
        with pytest.raises(ValueError, match="cannot restore from"):
            open_table(name, run, create=False, resume=True, checkpoint=str(tmp_path / "trunc.npz"))
        assert not _exists(name)
    finally:
        _remove(name)


_KILLED_WRITER = """
import os, sys, time
from pathlib import Path
import numpy as np
from shared.checkpoint import write_checkpoint
os.fsync = lambda fd: time.sleep(60)  # held mid-write, the temporary file written, until killed
write_checkpoint(Path(sys.argv[1]), np.ones((3, 4), np.float32), "r", 1)
"""


def test_a_writer_killed_mid_write_leaves_a_file_that_the_next_write_removes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "q.npz"
    child = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)])
    t_end = time.time() + 60
    while not list(tmp_path.glob(".q.npz.*.tmp")) and time.time() < t_end and child.poll() is None:
        time.sleep(0.05)
    child.send_signal(signal.SIGKILL)
    child.wait()
    (left,) = tmp_path.glob(".q.npz.*.tmp")
    assert left.name.startswith(f".q.npz.{child.pid}.") and left.stat().st_size > 0 and not path.exists()
    kept = [tmp_path / f".q.npz.{os.getppid()}.abcd_f12.tmp",  # a live writer's (the parent of pytest is alive)
            tmp_path / ".q.npz.abcdef12.tmp",  # no pid: an older version's, left alone
            tmp_path / f".other.npz.{child.pid}.abcdef12.tmp",  # another checkpoint's
            # a sibling checkpoint "q.npz.20261214.npz" (its writer alive): not a file of "q.npz" with pid 20261214
            tmp_path / f".q.npz.20261214.npz.{os.getppid()}.abcdef12.tmp"]
    for k in kept:
        k.write_bytes(b"x")
    write_checkpoint(path, np.zeros((3, 4), np.float32), "r", 2)
    assert not left.exists() and all(k.exists() for k in kept)
    assert load_checkpoint(path).episode == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["q.npz", *(k.name for k in kept)])


def test_a_leaders_checkpoint_is_read_as_a_policy_file(tmp_path):
    """A run flown one node per terminal keeps its table as the leader's --checkpoint: `swarm
    evaluate`, `compare` and `train --init` read it (it used to be "no metadata; not a policy file")."""
    from swarm.grid import Q_SHAPE
    from swarm.policy import greedy
    from swarm_cli.storage import load_policies, load_q

    q = np.random.default_rng(5).random(Q_SHAPE, dtype=np.float32)
    path = write_checkpoint(tmp_path / "ck.npz", q, "r7", 12)
    got, meta = load_q(path)
    assert np.array_equal(got, q)
    assert (meta["kind"], meta["run"], meta["episode"], meta["name"]) == ("checkpoint", "r7", 12, "checkpoint[r7]")
    (pol,) = load_policies(str(path))
    assert np.array_equal(pol.actions, greedy(q)) and pol.name == "checkpoint[r7]"
    # as load_checkpoint reads them: without a layout version (version 1), and never another version
    from swarm_cli.storage import PolicyFileError

    np.savez(tmp_path / "nov.npz", q=q, run_id=np.array("r7"), episode=np.array(3, np.uint64),
             shape=np.array(q.shape))
    assert load_q(tmp_path / "nov.npz")[1]["episode"] == 3
    np.savez(tmp_path / "v9.npz", q=q, run_id=np.array("r7"), episode=np.array(3, np.uint64),
             shape=np.array(q.shape), version=np.array(9, np.uint32))
    with pytest.raises(PolicyFileError, match="layout version 9"):
        load_q(tmp_path / "v9.npz")
