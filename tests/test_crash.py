"""Crashes and restarts (issue 5, part 3): any node may be SIGKILLed mid-run and restarted.

The integration test starts a swarm one node per process, as a user would in separate
terminals, with the table created by the leader (``--create-table``), and kills a follower,
the planner, the evaluator, the recorder and then the leader (the table's creator) in turn.
The restarted leader (``--resume``) takes over the table and continues the run; the swarm
finishes every episode; every restarted node is heard from again; the table holds no NaN; the
crashed recorder's file stays readable up to its last chunk; nothing is left behind.

The other tests check the pieces without processes: taking over a table whose creator died,
the leader's choice of table on ``--resume``, a recorder that never overwrites a file, and
the clear errors on bad options. `swarm up` through crashes and signals is in
test_swarm_up_crash.py.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from uuid import uuid4

import numpy as np
import pytest
from helpers import procs_of, sigkill, unlink_segment, wait_for

from evaluation.analyze import analyze
from shared.checkpoint import load_checkpoint
from shared.messages import decode
from shared.qtable import SHM_DIR, SharedQTable
from shared.segments import clean_stale, list_segments
from shared.session import SessionSpec, free_port, open_session

pytestmark = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="needs /dev/shm (Linux POSIX shared memory)")

SMALL = (3, 4, 5)


def _dead_pid() -> int:
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def _forge_creator(name: str, pid: int) -> None:
    with open(SHM_DIR / name, "r+b") as f:  # the creator pid field, byte 120
        f.seek(120)
        f.write(struct.pack("<Q", pid))


_unlink = unlink_segment


# --- taking over a table ------------------------------------------------------------------
def test_adopt_takes_over_a_table_whose_creator_died_and_refuses_a_live_one():
    name = f"flocking-test-adopt-{os.getpid()}-{uuid4().hex[:6]}"
    t = SharedQTable.create(name, "adopt", shape=SMALL)
    try:
        t.q[1, 2, 3] = 4.5
        t.episode = 7
        t.close()  # the creator's handle is gone, as after a crash: nobody owns the segment now
        creator = subprocess.Popen(["sleep", "60"])  # stands for the creator process
        try:
            _forge_creator(name, creator.pid)
            with pytest.raises(PermissionError, match="alive"):
                SharedQTable.adopt(name, run_id="adopt", shape=SMALL)
        finally:
            creator.kill()
            creator.wait()
        assert [s["creator_alive"] for s in list_segments(prefix=name)] == [False]
        a = SharedQTable.adopt(name, run_id="adopt", shape=SMALL)
        assert a.owner and a.q[1, 2, 3] == 4.5 and a.episode == 7
        assert a.header.creator_pid == os.getpid()
        assert clean_stale(prefix=name) == []  # its owner is alive again: not stale
        a.close()
        a.unlink()
        a.unlink()  # exactly once: the second is a no-op
        assert not (SHM_DIR / name).exists()
    finally:
        t.close()
        _unlink(name)


def test_the_leader_resumes_from_the_segment_or_the_checkpoint_or_refuses(tmp_path):
    from nodes.leader import open_table

    run = f"res{os.getpid()}"
    name = f"flocking-{run}"
    ck = tmp_path / "ck.npz"
    try:
        t, first, how = open_table(name, run, create=True, resume=False, checkpoint=None)
        assert (first, how, t.owner) == (0, "created", True)
        t.q[5, 5, 0, 0, 0, 0, 0] = -3.0
        t.episode = 12
        t.checkpoint(ck)
        t.close()
        # a live creator (say, the launcher of `swarm up`) keeps the table: the resumed leader attaches
        creator = subprocess.Popen(["sleep", "60"])
        try:
            _forge_creator(name, creator.pid)
            r, first, how = open_table(name, run, create=False, resume=True, checkpoint=None)
            assert (first, how, r.owner) == (12, "resumed", False)
            r.close()
        finally:
            creator.kill()
            creator.wait()
        # a dead creator: the resumed leader takes the table over
        r, first, how = open_table(name, run, create=True, resume=True, checkpoint=str(ck))
        assert (first, how, r.owner) == (12, "adopted", True) and r.q[5, 5, 0, 0, 0, 0, 0] == -3.0
        r.close()
        r.unlink()
        # the segment is gone: re-created from the checkpoint
        r, first, how = open_table(name, run, create=False, resume=True, checkpoint=str(ck))
        assert (first, how, r.owner) == (12, "restored", True) and r.q[5, 5, 0, 0, 0, 0, 0] == -3.0
        assert r.episode == 12 and np.count_nonzero(r.q) == 1
        r.close()
        r.unlink()
        with pytest.raises(ValueError, match="no table"):
            open_table(name, run, create=False, resume=True, checkpoint=None)
        with pytest.raises(ValueError, match="from run"):
            open_table(name, "another", create=False, resume=True, checkpoint=str(ck))
        r, first, how = open_table(name, run, create=True, resume=True, checkpoint=str(tmp_path / "none.npz"))
        assert (first, how) == (0, "created") and np.count_nonzero(r.q) == 0
        r.close()
        r.unlink()
    finally:
        _unlink(name)
    assert not (SHM_DIR / name).exists()


def test_a_checkpoint_that_cannot_be_written_leaves_the_run_going_and_the_leader_exits(tmp_path):
    """A leader whose checkpoint folder goes away mid-run (a full disk or a file system gone
    read-only fail the same way, with an OSError) says so once, flies on and ends normally. It used
    to let the error escape with its Zenoh session open, and then hung, token and all, through
    SIGTERM. A folder it cannot write into at the start is refused before anything starts."""
    run = f"ckf{os.getpid()}"
    name = f"flocking-{run}"
    folder = tmp_path / "ck"
    folder.mkdir()
    ck = folder / "c.npz"
    p = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", "leader", "--run", run, "--node", "leader",
                          "--table", name, "--create-table", "--episodes", "12", "--steps", "5", "--wait-followers",
                          "0", "--startup-timeout", "0", "--checkpoint", str(ck), "--checkpoint-every", "1"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.time() + 120
        while not ck.exists() and p.poll() is None and time.time() < t_end:
            time.sleep(0.01)
        assert ck.exists(), "no first checkpoint"
        folder.rename(tmp_path / "gone")  # in one step: the leader may be writing its next one meanwhile
        out, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
        _unlink(name)
    assert p.returncode == 0, err[-2000:]
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["episodes"] == 12 and summary["checkpoints"] >= 1 and summary["checkpoint_failed"] >= 1
    assert err.count(f"checkpoint to {ck} failed") == 1 and "Traceback" not in err
    assert not (SHM_DIR / name).exists()


# --- the recorder never overwrites ----------------------------------------------------------
@contextlib.contextmanager
def _leader_proc(run: str, *extra: str):
    """A `swarm node leader` creating flocking-RUN; killed (if still running) and its table removed
    when the block ends, whatever happened in it."""
    p = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", "leader", "--run", run, "--node",
                          "leader", "--table", f"flocking-{run}", "--create-table", "--steps", "5", *extra],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        yield p
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
        _unlink(f"flocking-{run}")


def test_a_new_run_never_replaces_a_checkpoint_it_did_not_write(tmp_path):
    """A leader started without --resume on an existing --checkpoint is refused before anything
    starts (its first checkpoint would replace it); with --overwrite-checkpoint and stopped before
    its first episode, it leaves the file as it was: nothing was learned. It used to write its
    empty table over the file, another run's included."""
    from shared.checkpoint import write_checkpoint
    from swarm.grid import Q_SHAPE

    run = f"ckk{os.getpid()}"
    ck = tmp_path / "good.npz"
    write_checkpoint(ck, np.full(Q_SHAPE, -1.5, np.float32), "someoneelse", 250)
    before = ck.read_bytes()
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "leader", "--run", run, "--table",
                        f"flocking-{run}", "--create-table", "--checkpoint", str(ck)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "exists (run 'someoneelse', episode 250)" in r.stderr, r.stderr[-2000:]
    assert "--overwrite-checkpoint" in r.stderr and not (SHM_DIR / f"flocking-{run}").exists()
    with _leader_proc(run, "--checkpoint", str(ck), "--overwrite-checkpoint", "--episodes", "5",
                      "--wait-followers", "1", "--startup-timeout", "600") as p:
        wait_for(lambda: (SHM_DIR / f"flocking-{run}").exists(), 60, "the leader's table")
        time.sleep(1.0)  # in its startup wait, for a follower that never comes
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 130, err[-2000:]
    assert "stopped before its first episode: no checkpoint written" in err
    assert ck.read_bytes() == before and json.loads(out.strip().splitlines()[-1])["checkpoints"] == 0
    assert not (SHM_DIR / f"flocking-{run}").exists()


def test_a_leader_with_nothing_to_resume_says_so_in_one_line_with_status_2():
    run = f"nr{os.getpid()}"
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "leader", "--run", run, "--table",
                        f"flocking-{run}", "--resume"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.startswith(f"swarm node leader: error: --resume: there is no table 'flocking-{run}' to resume")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_while_the_leader_makes_its_table_leaves_no_half_made_segment(sig):
    """The stop signals are caught from the moment `swarm node` has parsed its role: one that comes
    while the leader creates its table (sent as soon as the segment appears) lets the creation end
    and the leader stop cleanly, with 128 + the signal's number, and nothing is left in /dev/shm.
    A SIGTERM used to kill it there and leave an 80-MB segment without a header, which blocked a
    restart for a minute."""
    run = f"tw{os.getpid()}{int(sig)}"
    seg = SHM_DIR / f"flocking-{run}"
    with _leader_proc(run, "--episodes", "5", "--wait-followers", "1") as p:
        t_end = time.time() + 60
        while not seg.exists() and p.poll() is None and time.time() < t_end:
            time.sleep(0.0005)
        assert seg.exists(), p.communicate()[1][-2000:]
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig and "Traceback" not in err, err[-2000:]
    assert not seg.exists()


def test_a_restarted_recorder_writes_a_new_file_and_never_touches_the_old_one(tmp_path):
    from nodes.recorder import Recorder

    out = tmp_path / "run.mcap"
    out.write_bytes(b"the crashed recorder's bytes")
    with pytest.raises(FileExistsError):
        Recorder("r1", out, overwrite=False).start()
    paths = []
    for i in range(2):
        rec = Recorder("r1", out, overwrite=False, new_file=True).start()
        rec.feed("flock/r1/status/x", json.dumps({"i": i}).encode())
        rec.stop()
        paths.append(rec.path)
    assert paths == [tmp_path / "run.1.mcap", tmp_path / "run.2.mcap"]
    assert out.read_bytes() == b"the crashed recorder's bytes"
    bare = tmp_path / "bare"  # an --out without a suffix: its successors are still .mcap files
    bare.write_bytes(b"x")
    rec = Recorder("r1", bare, overwrite=False, new_file=True).start()
    rec.stop()
    assert rec.path == tmp_path / "bare.1.mcap"


# --- bad options: a clear error before anything starts ------------------------------------
def _leader_args(*argv: str) -> argparse.Namespace:
    from nodes import leader

    p = argparse.ArgumentParser()
    leader.add_arguments(p)
    return p.parse_args(["--run", "badopts", *argv])


@pytest.mark.parametrize("argv, message", [
    (["--resume"], "--resume need --table"),
    (["--create-table"], "need --table"),
    (["--table", "flocking-badopts", "--checkpoint", "/no/such/dir/ck.npz"], "no such directory"),
    (["--table", "flocking-badopts", "--checkpoint-every", "0"], "--checkpoint-every"),
    (["--max-rate", "-1"], "--max-rate"),
    (["--max-rate", "nan"], "--max-rate"),
    (["--deadline", "0"], "--deadline"),
    (["--table", "bad/name", "--create-table"], "invalid shared-memory name"),
    (["--episodes", "0"], "--episodes"),
    (["--model", "M9"], "unknown model"),
    (["--table", "flocking-badopts", "--create-table", "--faults", "loss = 2"], "bad fault configuration"),
])
def test_bad_leader_options_fail_before_anything_starts(argv, message, capsys):
    from nodes import leader

    before = set(os.listdir(SHM_DIR))
    with pytest.raises(SystemExit) as exc:
        leader.run_from_args(_leader_args(*argv))
    assert message in str(exc.value) + capsys.readouterr().err
    assert exc.value.code == 2  # a bad argument, as every node's
    assert set(os.listdir(SHM_DIR)) == before  # no table was created


def test_bad_recorder_options_fail_before_anything_starts(tmp_path, capsys):
    from nodes import recorder

    out = tmp_path / "r.mcap"
    assert recorder.main(["--run", "badopts", "--out", str(out), "--force", "--new-file"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    out.write_bytes(b"x")
    assert recorder.main(["--run", "badopts", "--out", str(out)]) == 2
    assert "--new-file" in capsys.readouterr().err and out.read_bytes() == b"x"
    for extra in ([], ["--force"]):  # a folder is refused as a folder, --force or not
        assert recorder.main(["--run", "badopts", "--out", str(tmp_path), *extra]) == 2
        assert "is a folder: give the recording's file name" in capsys.readouterr().err


# --- the swarm, killed node by node -----------------------------------------------------------
EPISODES, STEPS, RATE, DEADLINE = 120, 8, 40.0, 5.0
"""120 episodes of 9 ticks at most 40 ticks/s: at least 27 s of flight, enough for the kills and
restarts on a loaded 2-core machine (a restart takes 3-8 s there; the leader is killed last)."""


class Observer:
    """A Zenoh session of the test's own: every clock, status, ack, Γ and leader-state message and
    liveliness change of the run, timestamped on arrival."""

    KEYS = {"clock": "clock", "status/*": "status", "follower/*/ack": "ack", "eval/gamma": "gamma",
            "leader/state": "leader_state", "follower/f0/state": "follower_state"}

    def __init__(self, run: str, endpoint: str):
        self.run = run
        self.lock = threading.Lock()
        self.events: list[tuple[float, str, dict]] = []
        self.session = open_session(SessionSpec(connect=(endpoint,)))
        self.subs = [self.session.declare_subscriber(f"flock/{run}/{key}", self._cb(schema))
                     for key, schema in self.KEYS.items()]
        self.subs.append(self.session.liveliness().declare_subscriber(f"flock/{run}/alive/**", self._live,
                                                                      history=True))

    def _cb(self, schema: str):
        def cb(sample) -> None:
            msg = decode(sample.payload.to_bytes(), schema, self.run)
            with self.lock:
                self.events.append((time.time(), schema, msg))
        return cb

    def _live(self, sample) -> None:
        kind = "put" if str(sample.kind).endswith("PUT") else "delete"
        with self.lock:
            self.events.append((time.time(), "alive", {"key": str(sample.key_expr), "kind": kind}))

    def of(self, schema: str, since: float = 0.0, **match) -> list[dict]:
        with self.lock:
            return [m for t, s, m in self.events if s == schema and t >= since
                    and all(m.get(k) == v for k, v in match.items())]

    def timed(self, schema: str) -> list[tuple[float, dict]]:
        with self.lock:
            return [(t, m) for t, s, m in self.events if s == schema]

    def alive(self, role: str, node: str, since: float) -> bool:
        key = f"flock/{self.run}/alive/{role}/{node}"
        return any(m["key"] == key and m["kind"] == "put" for m in self.of("alive", since))

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


_wait, _kill = wait_for, sigkill


def _last_json(path: Path) -> dict:
    return json.loads([line for line in path.read_text().splitlines() if line.startswith("{")][-1])


def test_a_swarm_survives_the_crash_of_each_node_in_turn(tmp_path):
    run = f"crash{os.getpid()}"
    table = f"flocking-{run}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    ck = tmp_path / "table.npz"
    rec_out = tmp_path / f"{run}.mcap"
    model = ["--episodes", str(EPISODES), "--steps", str(STEPS), "--seed", "3"]
    connect = ["--run", run, "--zenoh-connect", ep]
    cmds = {
        "leader": ["leader", "--run", run, "--node", "leader", "--zenoh-listen", ep, *model, "--table", table,
                   "--create-table", "--checkpoint", str(ck), "--checkpoint-every", "1000", "--wait-followers",
                   "2", "--wait-nodes", "planner,evaluator,recorder", "--max-rate", str(RATE), "--deadline",
                   str(DEADLINE)],
        "f0": ["follower", *connect, "--node", "f0", "--first-id", "0", "--count", "2", *model, "--table", table],
        "f1": ["follower", *connect, "--node", "f1", "--first-id", "2", "--count", "2", *model, "--table", table],
        "planner": ["planner", *connect, "--node", "planner", *model, "--table", table, "--agents", "2000",
                    "--budget", "5"],
        "evaluator": ["evaluator", *connect, "--node", "evaluator", "--table", table, "--trajectories", "50"],
        "recorder": ["recorder", *connect, "--node", "recorder", "--out", str(rec_out), "--new-file"],
    }
    roles = {"f0": "follower", "f1": "follower"}
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    everything: list[subprocess.Popen] = []
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start(name: str, *extra: str) -> subprocess.Popen:
        log = tmp_path / f"{name}.{sum(1 for p in logs if p.startswith(name))}.log"
        logs[log.stem] = log
        p = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", *cmds[name], *extra],
                             stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env,  # noqa: SIM115
                             start_new_session=True)
        procs[name] = p
        everything.append(p)
        return p

    obs = None
    t_start = time.time()
    try:
        start("leader")
        time.sleep(0.5)  # the leader listens; the others connect to it
        obs = Observer(run, ep)
        for name in ("recorder", "evaluator", "planner", "f0", "f1"):
            start(name)
        # a few seconds of flight first, so that the recorder has closed a few chunks when it dies
        _wait(lambda: any(m["episode"] >= 12 for m in obs.of("clock", phase="end")), 120, "episode 12")

        # 1-4: a follower, the planner, the evaluator and the recorder, killed and restarted in turn
        kills: dict[str, dict] = {}
        for name in ("f1", "planner", "evaluator", "recorder"):
            old_pid = procs[name].pid
            t_kill = time.time()
            episode = max(m["episode"] for m in obs.of("clock", phase="start"))
            _kill(procs[name])
            kills[name] = {"t": t_kill, "episode": episode, "old_pid": old_pid}
            if name == "recorder":
                kills[name]["size"] = rec_out.stat().st_size
                kills[name]["mtime"] = rec_out.stat().st_mtime_ns
            kills[name]["t_restart"] = time.time()
            start(name)
        for name, k in kills.items():
            role = roles.get(name, name)
            _wait(lambda role=role, name=name, k=k: obs.alive(role, name, k["t_restart"]), 60,
                  f"the restarted {name}'s liveliness token")
        done_ep = max(m["episode"] for m in obs.of("clock", phase="end"))
        assert done_ep < EPISODES - 10, "the run nearly ended before the leader could be killed: too slow a machine?"

        # 5: the leader, the table's creator, in the middle of an episode (at its tick 3)
        creator = procs["leader"].pid
        t_now = time.time()
        _wait(lambda: obs.of("leader_state", since=t_now, tick=3), 30, "a tick 3")
        _kill(procs["leader"])
        t_leader = time.time()
        # the table survives its creator, and its header says where the run stands
        seg = [s for s in list_segments(prefix=table) if s["name"] == table]
        assert seg and seg[0]["creator_pid"] == creator and seg[0]["creator_alive"] is False, seg
        resume_at = seg[0]["episode"]
        time.sleep(0.5)  # the leader's last messages reach the observer
        assert resume_at == max(m["episode"] for m in obs.of("clock", phase="end")) + 1
        start("leader", "--resume")
        _wait(lambda: [s for s in list_segments(prefix=table) if s["creator_pid"] == procs["leader"].pid], 60,
              "the resumed leader to adopt the table")
        # the end: every process finishes by itself
        for p in procs.values():
            p.wait(timeout=240)
        elapsed = time.time() - t_start
    finally:
        for p in everything:
            if p.poll() is None:
                os.kill(p.pid, signal.SIGKILL)
                p.wait()
        if obs is not None:
            obs.close()
        left_in_shm = (SHM_DIR / table).exists()
        _unlink(table)
    print(f"crash test: {elapsed:.1f} s")
    codes = {name: p.returncode for name, p in procs.items()}
    assert codes == dict.fromkeys(procs, 0), {n: logs[f"{n}.1"].read_text()[-1500:] for n, c in codes.items()
                                              if c != 0 and f"{n}.1" in logs}
    # nothing left behind: no process of the run, no shared memory
    assert procs_of(run) == []
    assert not left_in_shm and not [n for n in os.listdir(SHM_DIR) if run in n]

    # the run completed all its episodes; the resumed leader started at the header's counter
    lead = _last_json(logs["leader.1"])
    assert lead["episodes"] == EPISODES and lead["first_episode"] == resume_at and lead["table"] == "adopted"
    ends = {m["episode"] for m in obs.of("clock", phase="end")}
    assert ends == set(range(EPISODES))
    starts_after = [m["episode"] for m in obs.of("clock", since=t_leader, phase="start")]
    assert starts_after[0] == resume_at and starts_after == list(range(resume_at, EPISODES))
    # the episode cut short is flown again from its first tick: the followers start it afresh,
    # from the very states they started it from the first time (the same random streams)
    assert resume_at in [m["episode"] for t, m in obs.timed("clock") if t < t_leader and m["phase"] == "start"]
    first_fly = [m for t, m in obs.timed("follower_state") if t < t_leader and m["episode"] == resume_at]
    again = [m for t, m in obs.timed("follower_state") if t > t_leader and m["episode"] == resume_at]
    # z at tick 0 is the start against the leader's, before any action (the states published are after it)
    pose = lambda ms: sorted((m["follower"], m["z1"], m["z2"], m["z3"]) for m in ms if m["tick"] == 0)  # noqa: E731
    assert len(pose(first_fly)) == 2 and pose(again) == pose(first_fly)
    # the dead follower left the wait set within its tick: no tick ever waited for the deadline,
    # and the ticks around its death follow each other closely
    statuses = obs.of("status", role="leader")
    assert statuses and all(s["counters"].get("tick_timeouts", 0) == 0 for s in statuses)
    assert lead["tick_timeouts"] == 0
    k = kills["f1"]
    ticks = [t for t, _ in obs.timed("leader_state") if k["t"] - 0.5 <= t <= k["t"] + 3.0]
    assert len(ticks) > 10 and max(np.diff(ticks)) < DEADLINE / 2

    # every restarted node is heard from again, in episodes after its restart
    def new_status(name: str) -> list[dict]:
        return [s for s in obs.of("status", since=kills[name]["t_restart"], node=name)
                if s["pid"] == procs[name].pid]

    f1_acks = obs.of("ack", since=kills["f1"]["t_restart"], node="f1")
    assert f1_acks and f1_acks[0]["tick"] == 0  # it joins at the first tick of an episode
    assert {a["episode"] for a in f1_acks} >= set(range(resume_at + 1, EPISODES))
    assert new_status("f1")[-1]["counters"]["ticks"] >= (EPISODES - resume_at) * (STEPS + 1)
    assert _last_json(logs["f1.1"])["rejected"] == 0
    planner = new_status("planner")
    assert max(s["counters"].get("planned_episode", -1) for s in planner) >= resume_at
    assert max(s["counters"].get("passes", 0) for s in planner) >= 1
    gammas = [g["episode"] for g in obs.of("gamma", since=kills["evaluator"]["t_restart"])]
    assert EPISODES in gammas and set(range(resume_at + 1, EPISODES)) <= set(gammas)
    assert new_status("recorder") and new_status("evaluator")

    # the crashed recorder's file: untouched since the crash, readable up to its last chunk
    k = kills["recorder"]
    assert rec_out.stat().st_size == k["size"] and rec_out.stat().st_mtime_ns == k["mtime"]
    crashed = analyze(rec_out)
    assert crashed["truncated"] and crashed["messages"] > 0
    recorded = [m for t, m in _messages(rec_out, f"flock/{run}/leader/state")]
    seen = [(t, m) for t, m in obs.timed("leader_state") if t <= k["t"] - 2.5]  # chunks close every second
    assert recorded and seen and (recorded[-1]["episode"], recorded[-1]["tick"]) >= \
        (seen[-1][1]["episode"], seen[-1][1]["tick"])
    cli = subprocess.run([sys.executable, "-m", "swarm_cli.main", "analyze", str(rec_out), "--json"],
                         capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout)["messages"] == crashed["messages"]  # the JSON alone on stdout
    assert "TRUNCATED" in cli.stderr  # the report on stderr
    # the restarted recorder wrote a new, complete file, to the end of the run
    second = tmp_path / f"{run}.1.mcap"
    assert _last_json(logs["recorder.1"])["path"] == str(second)
    rec2 = analyze(second)
    assert not rec2["truncated"] and rec2["topics"][f"flock/{run}/clock"]["count"] >= 2 * (EPISODES - resume_at)
    # the resumed leader's 'done' counts the whole run's episodes, not its own: no STOPPED EARLY
    cov2 = rec2["episodes"]
    assert cov2["done"] and cov2["stopped_after"] == EPISODES and not cov2["stopped_early"] and cov2["cut"] == []

    # the table: finite (load_checkpoint rejects NaN and inf), learned, and saved at the end
    table_ck = load_checkpoint(ck)
    assert table_ck.episode == EPISODES and table_ck.run_id == run
    assert np.isfinite(table_ck.q).all() and np.count_nonzero(table_ck.q) > 0


def _messages(path: Path, topic: str) -> list[tuple[int, dict]]:
    from evaluation.recording import read_recording

    td = read_recording(path).topics.get(topic)
    return td.messages if td is not None else []
