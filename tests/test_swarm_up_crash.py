"""`swarm up` through crashes and signals: nodes it restarts (``--restart``), its leader dying with
no restart left, an evaluator back too late to hear the run's end, Ctrl-C and SIGTERM (also inside
its critical sections), the launcher itself killed, and the runs it refuses before anything starts
(a folder in use, a table name taken). The crashes of nodes started one by one are in
test_crash.py."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from helpers import pid_of, procs_of, sigkill, unlink_segment, wait_for

from evaluation.analyze import analyze
from shared.qtable import SHM_DIR, SharedQTable
from shared.segments import clean_stale, list_segments

pytestmark = pytest.mark.skipif(not SHM_DIR.is_dir(), reason="needs /dev/shm (Linux POSIX shared memory)")

SMALL = (3, 4, 5)
_wait, _kill, _unlink = wait_for, sigkill, unlink_segment


# --- swarm up in the background: restarts, its leader dying, an evaluator back too late, signals ---
SMALL_SWARM = ("--followers", "2", "--planner-agents", "0", "--no-recorder")


def _up(run: str, tmp: Path, *extra: str, base: tuple[str, ...] = SMALL_SWARM) -> tuple[subprocess.Popen, list[str]]:
    """``swarm up`` in the background (two followers, no planner, no recorder unless ``base``
    says otherwise); its standard error is collected line by line."""
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", *base, "--run", run, "--out", str(tmp), "--json", *extra]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    up.reader = threading.Thread(target=lambda: lines.extend(up.stderr), daemon=True)  # type: ignore[attr-defined]
    up.reader.start()  # type: ignore[attr-defined]
    return up, lines


def _gammas_seen(lines: list[str]) -> set[int]:
    """The episodes whose Γ swarm up printed live (it hears the evaluator once Zenoh's gossip has
    linked their sessions, so not always from episode 0 on)."""
    return {int(m.group(1)) for ln in list(lines) if (m := re.match(r"\s*episode\s+(\d+)\s+Γ_Ave", ln))}


def _finish(up: subprocess.Popen, timeout: float) -> str:
    """Its standard output once it has ended (stopped after ``timeout`` s), all of its standard error read."""
    out: list[str] = []
    th = threading.Thread(target=lambda: out.append(up.stdout.read()), daemon=True)
    th.start()
    try:
        up.wait(timeout)
    except subprocess.TimeoutExpired:
        up.send_signal(signal.SIGTERM)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
    th.join(30)
    up.reader.join(30)  # type: ignore[attr-defined]
    return out[0] if out else ""


def test_swarm_up_restarts_crashed_nodes_and_the_run_completes(tmp_path):
    """`swarm up --restart 1`: a follower, the leader and the recorder killed in the middle of the
    run are started again (the leader with --resume, the recorder with --new-file), the run
    ends with every episode flown, and nothing is left behind."""
    run, episodes = f"sup{os.getpid()}", 12
    up, lines = _up(run, tmp_path, "--episodes", str(episodes), "--planner-agents", "2000", "--clock", "realtime",
                    "--speed", "40", "--restart", "1", base=("--followers", "2"))
    try:
        _wait(lambda: any(f"episode 3/{episodes} done" in ln for ln in lines), 120, "episode 3 to end")
        for node in ("follower-1", "recorder"):
            os.kill(pid_of(run, node), signal.SIGKILL)
        _wait(lambda: sum("restarted (1)" in ln for ln in lines) == 2, 30, "two restarts")
        os.kill(pid_of(run, "leader"), signal.SIGKILL)
    except BaseException:
        _finish(up, 0)  # a failed test: the launcher, stopped at once, stops its nodes and removes the table
        raise
    out = _finish(up, 180)
    assert up.returncode == 0, "".join(lines)[-3000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["restarts"] == {"leader": 1, "recorder": 1, "evaluator": 0, "planner": 0, "follower-0": 0,
                             "follower-1": 1}
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    lead = s["leader"]  # the restarted leader's summary
    assert lead["table"] == "resumed" and 3 <= lead["first_episode"] < episodes and lead["episodes"] == episodes
    assert {p["episode"] for p in s["curve"]} == set(range(episodes + 1))
    f1 = s["node_summaries"]["follower-1"]  # the restarted follower joined and flew
    assert 0 < f1["ticks"] < episodes * 31
    logs = (tmp_path / run / "leader.log").read_text()
    assert "restart 1" in logs and "resuming run" in logs
    assert (tmp_path / run / f"{run}.mcap").is_file() and (tmp_path / run / f"{run}.1.mcap").is_file()
    assert s["recordings"] == [str(tmp_path / run / f"{run}.mcap"), str(tmp_path / run / f"{run}.1.mcap")]
    assert f"recording: {tmp_path / run / f'{run}.mcap'} (and, after the recorder's restarts, " in "".join(lines)
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


class _FakePopen:
    def __init__(self, code):
        self.returncode = code

    def poll(self):
        return self.returncode


def _procs(**codes):
    from swarm_cli.swarm_up import Proc

    return [Proc(role=name.split("-")[0], name=name, popen=_FakePopen(code), log=Path("/dev/null"))
            for name, code in codes.items()]


def test_restart_policy_restarts_crashes_during_the_run_and_nothing_after_done():
    """swarm up's restart decisions (swarm_cli.swarm_up.restart_due): a crashed node is restarted
    while the run lasts and it has restarts left; nothing is restarted once the leader's 'done'
    went out, nor while the leader itself is down; the leader's own crash is restarted unless
    the run has ended."""
    from swarm_cli.swarm_up import restart_due

    names = lambda ps: [p.name for p in ps]  # noqa: E731
    procs = _procs(leader=None, **{"follower-0": -9, "follower-1": None, "recorder": 0, "planner": 1})
    lead, due, exhausted = restart_due(procs, ended=False, limit=1)
    assert lead is None and names(due) == ["follower-0", "planner"] and exhausted == []
    assert restart_due(procs, ended=True, limit=1) == (None, [], [])          # after 'done': nothing
    procs[1].restarts = 1
    _, due, exhausted = restart_due(procs, ended=False, limit=1)
    assert names(due) == ["planner"] and names(exhausted) == ["follower-0"]  # no restarts left: warned
    _, due, exhausted = restart_due(procs, ended=False, limit=0)
    assert due == [] and names(exhausted) == ["follower-0", "planner"]
    crashed_leader = _procs(leader=-9, **{"follower-0": -9})
    assert restart_due(crashed_leader, ended=False, limit=1) == (True, [], [])  # the leader first, alone
    assert restart_due(crashed_leader, ended=True, limit=1) == (False, [], [])  # the run had ended
    assert restart_due(crashed_leader, ended=False, limit=0) == (False, [], [])
    assert restart_due(_procs(leader=0), ended=False, limit=3) == (False, [], [])  # a clean end of the run
    # a node a stop signal ended (130, 143, 129) was stopped, not crashed: never restarted
    stopped = _procs(leader=None, **{"follower-0": 143, "follower-1": 130, "planner": 129, "recorder": 1})
    assert names(restart_due(stopped, ended=False, limit=5)[1]) == ["recorder"]
    assert restart_due(_procs(leader=143), ended=False, limit=5) == (False, [], [])


def test_swarm_up_gives_its_nodes_time_for_a_restarted_leader():
    """With --restart, nodes whose clock link is faulted must not give up on the leader in the
    3 s of FLOCK_LEADER_GRACE's default, or a restarted leader finds them gone."""
    from swarm_cli.swarm_up import RESTART_LEADER_GRACE, UpConfig, node_env

    assert "FLOCK_LEADER_GRACE" not in node_env(UpConfig(), {})
    assert float(node_env(UpConfig(restart=1), {})["FLOCK_LEADER_GRACE"]) == RESTART_LEADER_GRACE >= 30
    assert node_env(UpConfig(restart=1), {"FLOCK_LEADER_GRACE": "7"})["FLOCK_LEADER_GRACE"] == "7"
    env = node_env(UpConfig(wire="json"), {"PATH": "/bin"})
    assert env["FLOCK_WIRE"] == "json" and env["PATH"] == "/bin" and env["PYTHONUNBUFFERED"] == "1"


def test_swarm_up_fails_fast_when_its_leader_dies_with_no_restart_left(tmp_path):
    """The leader killed mid-run without --restart: swarm up says so, stops the others within
    seconds (they would wait for the leader's 'done' for ever), keeps the curve published so far,
    and exits 1; nothing is left behind."""
    run = f"sld{os.getpid()}"
    up, lines = _up(run, tmp_path, "--episodes", "200", "--clock", "realtime", "--speed", "40")
    _wait(lambda: max(_gammas_seen(lines), default=-1) >= 3, 120, "a Γ of episode 3 or later")
    t_kill = time.time()
    os.kill(pid_of(run, "leader"), signal.SIGKILL)
    out = _finish(up, 90)
    took = time.time() - t_kill
    assert up.returncode == 1, "".join(lines)[-3000:]
    assert took < 40, f"swarm up took {took:.0f} s to end after its leader died"
    s = json.loads(out.strip().splitlines()[-1])
    assert "leader exited with code -9" in s["failed"] and s["exit_codes"]["leader"] == -9
    assert {0, 1, 2, 3} <= {p["episode"] for p in s["curve"]}  # the evaluator, stopped, reports its curve
    assert any("the run failed" in ln for ln in lines)
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_a_leader_stopped_from_outside_fails_the_run_and_a_stopped_follower_is_not_restarted(tmp_path):
    """SIGTERM to a follower, then to the leader, of a `swarm up --restart 2`: both were stopped,
    not crashed, so neither is restarted; the leader, stopped, exits 143 and ends the run, which
    swarm up reports as failed (the episodes it flew of those asked for), with exit status 1. It
    used to exit 0 as if the run had been flown to its end."""
    run = f"sso{os.getpid()}"
    up, lines = _up(run, tmp_path, "--episodes", "200", "--clock", "realtime", "--speed", "40", "--restart", "2")
    _wait(lambda: max(_gammas_seen(lines), default=-1) >= 2, 120, "a Γ of episode 2 or later")
    os.kill(pid_of(run, "follower-1"), signal.SIGTERM)
    _wait(lambda: any("follower-1 was stopped by a signal (exit code 143)" in ln for ln in lines), 60,
          "the warning that follower-1 left")
    os.kill(pid_of(run, "leader"), signal.SIGTERM)
    out = _finish(up, 90)
    assert up.returncode == 1, "".join(lines)[-3000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["exit_codes"]["leader"] == 143 and s["exit_codes"]["follower-1"] == 143
    assert s["restarts"]["leader"] == 0 and s["restarts"]["follower-1"] == 0 and not s["interrupted"]
    n = s["leader"]["episodes"]
    assert 2 <= n < 200
    assert s["failed"] == f"the leader was stopped by a signal (exit code 143) after {n} of 200 episodes"
    assert any("the run failed" in ln for ln in lines)
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_an_evaluator_restarted_after_the_runs_end_is_not_waited_for(tmp_path):
    """The evaluator killed near the end with --restart 1: its successor comes up after the run's
    'done' (or just before it); either way swarm up ends in seconds, not after its two-minute wait,
    and the summary's curve still holds what the first evaluator published."""
    run, episodes = f"sev{os.getpid()}", 30
    # 200 ticks/s: the last 8 episodes take 1.2 s (the launcher sees a crash within 0.2 s and restarts
    # it), and a restarted evaluator needs seconds to come up
    up, lines = _up(run, tmp_path, "--episodes", str(episodes), "--clock", "realtime", "--speed", "200",
                    "--restart", "1")
    _wait(lambda: max(_gammas_seen(lines), default=-1) >= episodes - 8, 120, "the last episodes' Γ")
    t_kill = time.time()
    os.kill(pid_of(run, "evaluator"), signal.SIGKILL)
    seen = _gammas_seen(lines)  # what the launcher printed before the kill
    out = _finish(up, 200)
    took = time.time() - t_kill
    assert up.returncode == 0, "".join(lines)[-3000:]
    assert took < 60, f"swarm up took {took:.0f} s to end after the evaluator's restart"
    s = json.loads(out.strip().splitlines()[-1])
    assert s["restarts"]["evaluator"] == 1
    assert len(seen) >= 3 and seen <= {p["episode"] for p in s["curve"]}
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_swarm_up_stops_cleanly_on_repeated_signals(tmp_path):
    """Two SIGTERMs 50 ms apart, then a SIGINT: the cleanup after the first runs to its end
    (every node stopped, the segment removed, the summary written) and swarm up exits 143, the status
    of the first signal (SIGTERM)."""
    run = f"ssg{os.getpid()}"
    up, lines = _up(run, tmp_path, "--episodes", "500")
    _wait(lambda: any("Γ_Ave" in ln for ln in lines), 120, "the first Γ")
    for sig in (signal.SIGTERM, signal.SIGTERM, signal.SIGINT):
        up.send_signal(sig)
        time.sleep(0.05)
    _finish(up, 60)
    assert up.returncode == 143, "".join(lines)[-3000:]
    s = json.loads((tmp_path / run / "summary.json").read_text())
    assert s["interrupted"] is True and (tmp_path / run / "final_q.npz").is_file()
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_swarm_up_fails_when_every_follower_has_left_and_none_is_to_be_restarted(tmp_path):
    """Both followers killed, no --restart: nothing is left to learn on line, and the leader, whose
    ticks no longer wait for anyone, would fly on alone (its ticks used to wait out their deadline,
    2 s each, for hours). swarm up says so, stops the swarm and exits 1; nothing is left behind."""
    run = f"sfl{os.getpid()}"
    up, lines = _up(run, tmp_path, "--episodes", "500")
    _wait(lambda: max(_gammas_seen(lines), default=-1) >= 1, 120, "a Γ of episode 1 or later")
    t_kill = time.time()
    for node in ("follower-0", "follower-1"):
        os.kill(pid_of(run, node), signal.SIGKILL)
    out = _finish(up, 90)
    took = time.time() - t_kill
    assert up.returncode == 1, "".join(lines)[-3000:]
    assert took < 30, f"swarm up took {took:.0f} s to end after its followers died"
    s = json.loads(out.strip().splitlines()[-1])
    assert s["failed"] == ("every follower has left the run (follower-0 exit code -9, follower-1 exit code -9), "
                           "and none is to be restarted")
    assert s["leader"]["episodes"] < 500 and s["leader"]["tick_timeouts"] <= 2
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_a_swarm_stopped_by_ctrl_c_records_every_nodes_last_report(tmp_path):
    """On Ctrl-C the recorder is stopped last, once the others have gone: their final link counts
    are in the recording (they used to be lost, every link then read as a killed process's)."""
    run = f"sci{os.getpid()}"
    up, lines = _up(run, tmp_path, "--episodes", "500", base=("--followers", "2", "--planner-agents", "0"))
    _wait(lambda: max(_gammas_seen(lines), default=-1) >= 1, 120, "a Γ of episode 1 or later")
    up.send_signal(signal.SIGINT)
    _finish(up, 60)
    assert up.returncode == 130, "".join(lines)[-3000:]
    rec = analyze(tmp_path / run / f"{run}.mcap")
    assert not rec["truncated"]
    nodes = {r["node"] for r in rec["links"]}
    assert {"leader", "follower-0", "follower-1", "evaluator"} <= nodes, nodes
    assert [r for r in rec["links"] if not r["final"]] == []
    assert not list_segments(f"flocking-{run}") and not procs_of(run)


def test_the_nodes_of_a_killed_launcher_stop_and_leave_a_table_that_clean_removes(tmp_path):
    """SIGKILL of `swarm up` itself (nothing can stop its nodes then), just after its leader's
    (so that no 'done' ever comes): each node sees that its launcher is gone and stops as on
    SIGTERM, within seconds, the recorder too (it finishes its file); they used to fly on, or
    wait, for nobody. The table, whose creator was the launcher, is then mapped by no process,
    and `swarm clean` removes it."""
    run = f"lk{os.getpid()}"
    try:
        up, lines = _up(run, tmp_path, "--episodes", "5000", base=("--followers", "2", "--planner-agents", "0"))
        _wait(lambda: any("Γ_Ave" in ln for ln in lines), 120, "the first Γ")
        nodes = procs_of(run)
        assert len(nodes) >= 4, nodes  # leader, two followers, evaluator, recorder
        os.kill(pid_of(run, "leader"), signal.SIGKILL)
        _kill(up)
        _wait(lambda: not procs_of(run), 30, "the nodes of the killed launcher to stop")
        for name in ("follower-0", "recorder"):
            assert "the launcher (pid" in (tmp_path / run / f"{name}.log").read_text(), name
        rec = analyze(tmp_path / run / f"{run}.mcap")
        assert not rec["truncated"] and rec["messages"] > 0  # the recorder finished its file
        assert clean_stale(prefix=f"flocking-{run}") == [f"flocking-{run}"]
    finally:
        _unlink(f"flocking-{run}")


def test_signals_in_a_critical_section_are_held_and_raised_once(monkeypatch):
    from swarm_cli.swarm_up import _Signals

    sig = _Signals()
    sig.install()
    try:
        sig.enter()
        os.kill(os.getpid(), signal.SIGTERM)  # held: a node being booked is not lost
        time.sleep(0.01)
        with pytest.raises(KeyboardInterrupt):
            sig.leave()
        os.kill(os.getpid(), signal.SIGINT)  # the swarm is being stopped already: nothing more is raised
        time.sleep(0.01)
    finally:
        sig.restore()
    fresh = _Signals()
    fresh.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.1)
    finally:
        fresh.restore()


def test_swarm_up_refuses_a_run_folder_in_use_before_anything_starts(tmp_path):
    from swarm_cli.swarm_up import LaunchError, UpConfig, check_out

    (tmp_path / "r1").mkdir()
    (tmp_path / "r1" / "summary.json").write_text("{}")
    (tmp_path / "afile").write_text("x")
    with pytest.raises(LaunchError, match="holds run r1 already"):
        check_out(UpConfig(run="r1", out=tmp_path))
    with pytest.raises(LaunchError, match="not a folder"):
        check_out(UpConfig(run="afile", out=tmp_path))
    check_out(UpConfig(run="r2", out=tmp_path))  # a new run: fine
    for argv, msg in ((["--run", "r1", "--out", str(tmp_path)], "holds run r1 already"),
                      (["--run", "r3", "--out", str(tmp_path / "afile" / "sub")], "cannot make the run folder")):
        res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1", *argv],
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and msg in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert (tmp_path / "r1" / "summary.json").read_text() == "{}"


def test_swarm_up_refuses_a_run_whose_table_exists_and_leaves_no_folder(tmp_path):
    """The table's name is the run's: a second `swarm up --run R` beside a live one (or a left-over
    table) is one clear line, exit 2, and leaves no run folder (it was a traceback and an empty folder)."""
    run = f"taken{os.getpid()}"
    name = f"flocking-{run}"
    t = SharedQTable.create(name, run_id=run, shape=SMALL)
    try:
        res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1", "--run", run, "--out",
                              str(tmp_path)], capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
        assert f"the shared table {name} exists already" in res.stderr
        assert list(tmp_path.iterdir()) == [] and t.q.sum() == 0.0
    finally:
        t.close()
        t.unlink()


def test_the_recording_files_of_a_run_are_listed_in_the_order_written(tmp_path):
    from swarm_cli.swarm_up import recording_files

    for name in ("r.mcap", "r.2.mcap", "r.10.mcap", "r.1.mcap", "r.x.mcap", "rr.1.mcap", "r.1.mcap.tmp"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in recording_files(tmp_path / "r.mcap")] == ["r.mcap", "r.1.mcap", "r.2.mcap", "r.10.mcap"]
    assert recording_files(tmp_path / "none.mcap") == []
