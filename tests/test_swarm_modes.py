"""The optional router, client-mode nodes and the real-time clock, with real processes."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from helpers import procs_of

from shared.messages import decode
from shared.session import free_port


def _node(role: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", role, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _last_json(text: str) -> dict:
    return json.loads([line for line in text.strip().splitlines() if line.startswith("{")][-1])


def _stop_all(procs: list[subprocess.Popen], timeout: float = 15) -> None:
    """SIGTERM every process still running (a leader then removes the table it created), SIGKILL
    whichever is still there after ``timeout`` s."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.communicate(timeout=timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.communicate()


@contextmanager
def _router():
    """A router node on a free loopback port; yields (endpoint, list of processes to stop). On
    leaving, every process still running is stopped (SIGTERM, so that a leader removes the table
    it created; SIGKILL after 15 s) and the router must end cleanly."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = _node("router", "--listen", ep)
    procs: list[subprocess.Popen] = []
    try:
        assert json.loads(router.stdout.readline())["role"] == "router"
        yield ep, procs
    finally:
        _stop_all(procs)
        router.terminate()
        router.wait(timeout=10)
    assert router.returncode == 0


def test_router_clients_and_realtime_clock():
    run = f"rt{os.getpid()}"
    table = f"flocking-{run}"
    with _router() as (ep, procs):
        client = ["--run", run, "--zenoh-mode", "client", "--zenoh-connect", ep]
        speed, steps = 40.0, 10
        leader = _node("leader", *client, "--table", table, "--create-table", "--episodes", "2", "--steps", str(steps),
                       "--clock", "realtime", "--speed", str(speed), "--wait-followers", "1")
        procs.append(leader)
        time.sleep(1.0)
        follower = _node("follower", *client, "--table", table, "--node", "f0", "--episodes", "2", "--steps",
                         str(steps))
        procs.append(follower)
        lo, le = leader.communicate(timeout=120)
        fo, fe = follower.communicate(timeout=60)
        assert leader.returncode == 0, le[-2000:]
        assert follower.returncode == 0, fe[-2000:]
        ls, fs = _last_json(lo), _last_json(fo)
        assert ls["ticks"] == 2 * (steps + 1)
        # real time: one tick per 1/speed seconds, never faster
        assert ls["ticks_per_s"] <= speed * 1.05
        assert ls["ticks_per_s"] > speed * 0.5
        # every tick reached the follower through the router
        assert fs["ticks"] == 2 * (steps + 1) and fs["rejected"] == 0
        assert not Path(f"/dev/shm/{table}").exists()


def test_a_swarm_with_half_its_leader_broadcasts_lost_and_5_ticks_late_completes(tmp_path):
    run = f"lossy{os.getpid()}"
    faults = 'seed = 3\n[[link]]\nlink = "leader->follower"\nloss = 0.5\nlatency = 5\n'
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "3", "--followers", "2", "--planner-agents",
           "2000", "--faults", faults, "--staleness", "dead-reckon", "--run", run, "--out", str(tmp_path),
           "--no-recorder", "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    s = _last_json(res.stdout)
    assert s["leader"]["episodes"] == 3 and s["leader"]["tick_timeouts"] == 0
    assert [p["episode"] for p in s["curve"]] == [0, 1, 2, 3]
    for name in ("follower-0", "follower-1"):
        f = s["node_summaries"][name]
        assert f["ticks"] == 3 * 31
        link = f["link"]
        # every broadcast is counted: the first tick of an episode (taken exactly) as exempt, the rest as
        # offered to the faults
        assert link["offered"] == 3 * 30 and link["exempt"] == 3 and 0.3 < link["dropped"] / link["offered"] < 0.7
        assert link["pending"] <= 5  # only what the last 5 ticks sent: the link's time runs across episodes
        assert f["mean_staleness"] > 5  # at least the latency, plus the gaps of lost broadcasts
    assert not Path(f"/dev/shm/flocking-{run}").exists()


def test_ctrl_c_stops_every_node_and_removes_the_segment(tmp_path):
    import signal

    run = f"int{os.getpid()}"
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "500", "--followers", "2", "--planner-agents",
           "2000", "--run", run, "--out", str(tmp_path), "--json", "--keep-awake", "1", "--rejoin-timeout", "7.5"]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_end = time.time() + 120
    seen = ""
    while time.time() < t_end and "episode" not in seen:
        seen += p.stderr.readline()
    assert "episode" in seen, seen
    leader = [line.split()[0] for line in procs_of(run) if " node leader " in line]
    assert len(leader) == 1, procs_of(run)
    spinning = _cmdlines_with(b"nodes.idler\0" + leader[0].encode())  # the leader's keep-awake spinner runs
    assert len(spinning) == 1 and os.sched_getscheduler(int(spinning[0])) == os.SCHED_IDLE
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    s = _last_json(out)
    assert s["interrupted"] and s["leader"]["episodes"] < 500
    # the final evaluation is of the episodes flown, not of the 500 asked for
    assert s["curve"] and max(p["episode"] for p in s["curve"]) <= s["leader"]["episodes"]
    eps = [p["episode"] for p in s["curve"]]
    assert len(eps) == len(set(eps))  # no episode evaluated twice (its start, then the stop)
    assert procs_of(run) == []
    assert not Path(f"/dev/shm/flocking-{run}").exists()
    # ... and went with it
    assert str(s["pids"]["leader"]) == leader[0] and s["leader"]["keep_awake"] <= 1
    assert s["leader"]["rejoin_timeout"] == 7.5  # swarm up's --rejoin-timeout reached the leader
    assert _cmdlines_with(b"nodes.idler\0" + leader[0].encode()) == []


def _cmdlines_with(part: bytes) -> list[str]:
    """Pids of the processes whose command line contains ``part`` (arguments joined by NUL)."""
    found = []
    for d in filter(str.isdigit, os.listdir("/proc")):
        with contextlib.suppress(OSError):  # gone meanwhile
            if part in Path(f"/proc/{d}/cmdline").read_bytes():
                found.append(d)
    return found


def _wait_for_token(ep: str, key: str, timeout: float = 60.0) -> None:
    """Wait until a liveliness token matching ``key`` can be seen through the router at ``ep``."""
    from shared.session import SessionSpec, open_session

    watcher = open_session(SessionSpec(mode="client", connect=(ep,), listen=()))
    try:
        deadline = time.time() + timeout
        while not [r for r in watcher.liveliness().get(key, timeout=1.0) if r.ok]:
            assert time.time() < deadline, f"no liveliness token {key} within {timeout:g} s"
            time.sleep(0.2)
    finally:
        watcher.close()


def test_a_second_leader_of_a_running_run_is_refused():
    """Two leaders would drive one clock: a leader that sees another leader of its run alive
    refuses to start (a clear message, exit 1), and the first one runs on untouched; a leader
    of another run on the same network starts."""
    run = f"two{os.getpid()}"
    table = f"flocking-{run}"
    with _router() as (ep, procs):
        client = ["--zenoh-mode", "client", "--zenoh-connect", ep]
        first = _node("leader", "--run", run, *client, "--table", table, "--create-table", "--episodes", "1",
                      "--steps", "3", "--wait-followers", "1", "--startup-timeout", "60")
        procs.append(first)
        _wait_for_token(ep, f"flock/{run}/alive/leader/*")
        second = _node("leader", "--run", run, *client, "--episodes", "1", "--steps", "3", "--node", "leader-b")
        procs.append(second)
        _, err = second.communicate(timeout=60)
        assert second.returncode == 1, err[-2000:]
        assert "another leader of run" in err and "two leaders would drive one clock" in err
        assert first.poll() is None  # the first one is still waiting for its follower
        assert Path(f"/dev/shm/{table}").exists()
        rival = _node("leader", "--run", run, *client, "--episodes", "1", "--steps", "3", "--node", "leader-c",
                      "--table", table, "--resume")  # waits for the first to go, then refuses: resumes nothing
        procs.append(rival)
        _, err = rival.communicate(timeout=60)
        assert rival.returncode == 1 and "another leader of run" in err and "resuming run" not in err, err[-2000:]
        assert first.poll() is None and Path(f"/dev/shm/{table}").exists()
        other = _node("leader", "--run", run + "x", *client, "--episodes", "1", "--steps", "2")
        procs.append(other)
        out, err = other.communicate(timeout=60)
        assert other.returncode == 0, err[-2000:]
        assert _last_json(out)["episodes"] == 1
    assert not Path(f"/dev/shm/{table}").exists()


def test_a_continuous_planner_labels_its_passes_by_the_episodes_that_ended(tmp_path):
    """--planner-mode continuous with --plan-barrier: a pass between two episode ends reports the last
    episode that ended (not its own count, which let the barrier stop waiting), and every episode's
    end is planned for."""
    run = f"cont{os.getpid()}"
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "4", "--followers", "2", "--planner-agents",
           "2000", "--planner-mode", "continuous", "--plan-barrier", "--no-recorder", "--run", run, "--out",
           str(tmp_path), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    s = _last_json(res.stdout)
    planned = s["node_summaries"]["planner"]["planned_episodes"]
    assert planned and all(-1 <= e <= 3 for e in planned), planned
    assert planned == sorted(planned) and {0, 1, 2, 3} <= set(planned), planned
    assert not Path(f"/dev/shm/flocking-{run}").exists()


def test_a_follower_started_with_another_episode_length_than_the_leaders_stops_and_says_so():
    run = f"st{os.getpid()}"
    table = f"flocking-{run}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    leader = _node("leader", "--run", run, "--zenoh-listen", ep, "--table", table, "--create-table", "--episodes", "3",
                   "--steps", "5", "--wait-followers", "1", "--startup-timeout", "60", "--node", "leader", "--deadline",
                   "2", "--rejoin-timeout", "1")
    procs = [leader]
    try:
        time.sleep(1.0)
        follower = _node("follower", "--run", run, "--zenoh-connect", ep, "--table", table, "--node", "f0", "--steps",
                         "30")
        procs.append(follower)
        fo, fe = follower.communicate(timeout=120)
        lo, le = leader.communicate(timeout=120)
    finally:
        _stop_all(procs)
    assert follower.returncode == 1, fe[-2000:]
    assert "the leader flies 5 steps per episode; this follower was started with --steps 30" in fe
    assert leader.returncode == 0, le[-2000:]
    # with its one follower gone, no tick waits out its deadline (each used to: 2 s a tick, 36 s in
    # all), and the next episode waits --rejoin-timeout for a follower before it flies on without
    summary = _last_json(lo)
    assert summary["tick_timeouts"] <= 1 and summary["episodes"] == 3 and summary["episodes_alone_from"] == 1, summary
    assert "no follower came back within --rejoin-timeout 1 s; flying on from episode 1 without followers" in le
    assert "[leader] episode 3/3 flown, 0 followers alive" in le  # its terminal shows the progress
    assert not Path(f"/dev/shm/{table}").exists() and procs_of(run) == []


def test_a_second_node_with_a_live_nodes_name_is_refused():
    """Two followers named f0 would share one liveliness token and one ack key: the leader could
    not tell them apart. The second is refused (after the wait a restarted node's predecessor
    gets to leave), having acted on nothing meanwhile (never two acks of one tick on f0's key),
    and the first flies on."""
    import zenoh

    from shared.session import SessionSpec, open_session

    run = f"dn{os.getpid()}"
    table = f"flocking-{run}"
    ep = f"tcp/127.0.0.1:{free_port()}"
    leader = _node("leader", "--run", run, "--zenoh-listen", ep, "--table", table, "--create-table", "--episodes",
                   "200", "--steps", "5", "--wait-followers", "1", "--max-rate", "50", "--node", "leader")
    procs = [leader]
    try:
        time.sleep(1.0)
        first = _node("follower", "--run", run, "--zenoh-connect", ep, "--table", table, "--node", "f0", "--steps",
                      "5", "--episodes", "200")
        procs.append(first)
        time.sleep(4.0)  # flying
        tap = open_session(SessionSpec(connect=(ep,)))
        acks: dict = {}

        def on_ack(sample: zenoh.Sample) -> None:
            m = decode(sample.payload.to_bytes(), "ack", run)
            acks[(m["episode"], m["tick"])] = acks.get((m["episode"], m["tick"]), 0) + 1

        sub = tap.declare_subscriber(f"flock/{run}/follower/f0/ack", on_ack)
        second = _node("follower", "--run", run, "--zenoh-connect", ep, "--table", table, "--node", "f0", "--steps",
                       "5", "--episodes", "200", "--first-id", "1")
        procs.append(second)
        so, se = second.communicate(timeout=120)
        assert second.returncode == 2, se[-2000:]
        assert "another follower named 'f0' is alive in run" in se
        assert first.poll() is None and leader.poll() is None  # the run goes on
        sub.undeclare()
        tap.close()
        assert len(acks) > 50 and max(acks.values()) == 1  # only the first f0 acknowledged
        third = _node("follower", "--run", run, "--zenoh-connect", ep, "--table", table, "--node", "f0", "--steps",
                      "5", "--episodes", "200", "--first-id", "2")  # Ctrl-C while it waits: it stops at once
        procs.append(third)
        time.sleep(3.0)
        third.send_signal(signal.SIGINT)
        t0 = time.monotonic()
        _, te = third.communicate(timeout=60)
        assert third.returncode == 130 and "stopped while waiting for another follower named 'f0'" in te, te[-2000:]
        assert time.monotonic() - t0 < 5
    finally:
        _stop_all(procs, timeout=30)
    assert not Path(f"/dev/shm/{table}").exists() and procs_of(run) == []
