"""Faults on every link, at the receiving side (shared.faults.ReceivingLinks in Node.subscribe),
and the per-link counters: unit tests of the receiving layer (selection by key, role pair and
receiver; ticks and milliseconds; seeding; observed counts; the published schema), one node
with real Zenoh sessions, and real swarms: lossy acknowledgements in lockstep complete, the
recorded per-link counts balance and match the settings, the same fault seed repeats the
same counts, and a follower whose clock link loses everything still ends."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from scipy import stats

from evaluation.analyze import analyze, format_report
from shared.faults import COUNTERS, ReceivingLinks, load_config
from shared.keys import Keys
from shared.messages import decode, encode
from shared.session import SessionSpec, free_port, open_session

REPO = Path(__file__).resolve().parents[1]
BOUND = 0.9999
"""Coverage of the binomial intervals the counts are checked against."""


def _layer(cfg: str, node: str = "leader", role: str = "leader", run: str = "r1"):
    got: list = []
    return ReceivingLinks(load_config(cfg), node, role, Keys(run).base, got.append), got


def _ack(episode: int, tick: int, node: str = "f0") -> dict:
    return {"episode": episode, "tick": tick, "node": node}


def _balanced(row: dict) -> bool:
    return row["offered"] - row["dropped"] + row["duplicated"] == row["delivered"] + row["pending"]


# --- the receiving layer ------------------------------------------------------------------
def test_loss_is_applied_at_the_receiver_and_counted():
    links, got = _layer('seed = 2\n[[link]]\nlink = "follower->leader"\nloss = 0.3\n')
    key = Keys("r1").ack("f0")
    n = 5000
    for t in range(n):
        links.offer(key, _ack(t // 31, t % 31), ("ack", t))
    (row,) = links.snapshot()
    assert row["key"] == key and row["rule"] == "follower->leader" and row["offered"] == n
    lo, hi = stats.binom.interval(BOUND, n, 0.3)
    assert lo <= row["dropped"] <= hi
    assert len(got) == row["delivered"] == n - row["dropped"] and _balanced(row)
    assert [x[1] for x in got] == sorted(x[1] for x in got)  # loss alone keeps the order


def test_a_clean_link_is_counted_and_untouched():
    links, got = _layer('[[link]]\nlink = "follower->leader"\nloss = 1.0\n')
    key = Keys("r1").gamma
    for e in range(20):
        links.offer(key, {"episode": e}, e)
    (row,) = links.snapshot()
    assert row["rule"] == "" and row["offered"] == row["delivered"] == 20 and got == list(range(20))


def test_pass_on_is_send_then_due_and_a_clean_link_hands_messages_straight_back():
    from shared.faults import FaultyLink, LinkFaults

    for faults in (LinkFaults(), LinkFaults(latency=2), LinkFaults(loss=0.3, duplicate=0.2, reorder=0.2)):
        a, b = FaultyLink("k@n", faults, seed=5), FaultyLink("k@n", faults, seed=5)
        got_a, got_b = [], []
        for t in range(40):
            got_a += a.pass_on(t, float(t))
            b.send(t, float(t))
            got_b += b.due(float(t))
        assert got_a == got_b and a.counters == b.counters and a.pending == b.pending, faults
        if faults == LinkFaults():
            assert got_a == list(range(40)) and a.pending == 0 and a.counters["delivered"] == 40


def test_rules_select_by_key_role_pair_and_receiver():
    cfg = ('[[link]]\nlink = "leader->all"\nreceiver = "planner"\nloss = 1.0\n'
           '[[link]]\nkey = "flock/*/follower/*/transition"\nreceiver = "follower-1*"\nduplicate = 1.0\n'
           '[[link]]\nlink = "follower->leader"\nlatency = 2\n')
    k = Keys("r1")
    planner, _ = _layer(cfg, "planner", "planner")
    evaluator, _ = _layer(cfg, "evaluator", "evaluator")
    assert planner.rule_of(k.clock).label == "leader->all" and evaluator.rule_of(k.clock) is None
    f12, _ = _layer(cfg, "follower-12", "follower")
    f2, _ = _layer(cfg, "follower-2", "follower")
    assert f12.rule_of(k.follower_transition("x")).faults.duplicate == 1.0
    assert f2.rule_of(k.follower_transition("x")) is None
    leader, _ = _layer(cfg)
    assert leader.rule_of(k.ack("f0")).faults.latency == 2
    assert planner.rule_of(k.ack("f0")) is None  # follower->leader applies at the leader only


def test_latency_in_ticks_follows_the_leaders_ticks():
    links, got = _layer('[[link]]\nlink = "follower->leader"\nlatency = 2\n')
    key = Keys("r1").ack("f0")
    arrivals = {}
    for t in range(10):
        assert links.advance_tick(0, t)
        assert not links.advance_tick(0, t)  # a tick seen twice is one tick
        links.offer(key, _ack(0, t), t)
        for x in got:
            arrivals.setdefault(x, t)
    assert arrivals == {t: t + 2 for t in range(8)}
    (row,) = links.snapshot()
    assert row["pending"] == 2 and row["delayed"] == 10 and _balanced(row)


def test_latency_in_ms_is_served_by_the_delivery_thread():
    links, got = _layer('[[link]]\nlink = "follower->leader"\nlatency = 80\nunit = "ms"\n')
    stamps: list[float] = []
    links._deliver = lambda item: (got.append(item), stamps.append(time.monotonic()))
    periods = []
    links.start(0.05, lambda: periods.append(1))
    try:
        t0 = time.monotonic()
        for i in range(5):
            links.offer(Keys("r1").ack("f0"), _ack(0, i), i)
        assert got == []  # nothing arrives early, and nothing else calls for the delivery
        t_end = time.monotonic() + 5
        while len(got) < 5 and time.monotonic() < t_end:
            time.sleep(0.01)
    finally:
        links.stop()
    assert got == list(range(5))
    assert all(s - t0 >= 0.079 for s in stamps) and max(stamps) - t0 < 2.0
    assert periods  # the periodic call (the node publishes its counters from it)


def test_same_seed_same_faults_in_any_run_other_receivers_differ():
    cfg = 'seed = 9\n[[link]]\nkey = "flock/**"\nloss = 0.4\nduplicate = 0.2\nreorder = 0.1\n'

    def run(run_id: str, node: str, seed_cfg: str = cfg):
        links, got = _layer(seed_cfg, node, "leader", run_id)
        key = Keys(run_id).ack("f0")
        for t in range(600):
            links.advance_tick(t // 31, t % 31)
            links.offer(key, _ack(t // 31, t % 31), t)
        return [{k: v for k, v in r.items() if k != "key"} for r in links.snapshot()], got

    a, b = run("runA", "leader"), run("runB", "leader")
    assert a == b  # the run id is not part of the seed
    assert run("runA", "leader-2") != a  # each receiver draws its own faults
    assert run("runA", "leader", cfg.replace("seed = 9", "seed = 10")) != a


def test_observed_duplicates_and_reordering():
    links, got = _layer('[[link]]\nlink = "follower->leader"\nduplicate = 1.0\n')
    key = Keys("r1").ack("f0")
    for t in range(30):
        links.advance_tick(0, t)
        links.offer(key, _ack(0, t), t)
    links.advance_tick(0, 30)
    (row,) = links.snapshot()
    assert row["duplicated"] == 30 and row["seen_duplicates"] == 30 and len(got) == 60
    links2, _ = _layer('seed = 1\n[[link]]\nlink = "follower->leader"\nreorder = 0.5\n')
    for t in range(300):
        links2.advance_tick(t // 31, t % 31)
        links2.offer(key, _ack(t // 31, t % 31), t)
    (row2,) = links2.snapshot()
    assert row2["reordered"] > 0 and 0 < row2["seen_out_of_order"] <= row2["reordered"]


def test_link_counts_messages_validate():
    links, _ = _layer('[[link]]\nkey = "flock/**"\nloss = 0.5\n')
    for i in range(40):
        links.offer(Keys("r1").ack(f"f{i % 3}"), _ack(0, i), i)
    rows = links.snapshot()
    assert len(rows) == 3 and all(set(COUNTERS) <= set(r) for r in rows)
    msg = decode(encode("link_counts", "r1", node="leader", role="leader", seed=0, final=False, time=1.0,
                        links=rows), "link_counts", "r1")
    assert msg["links"] == rows


@pytest.mark.parametrize("text, msg", [
    ('[[link]]\nkey = "flock/*/leader/stat"\nloss = 0.1\n', "matches no message key"),
    ('[[link]]\nkey = "flock/*/alive/**"\nloss = 0.1\n', "matches no message key"),
    ('[[link]]\nkey = "flock//clock"\n', "not a key expression"),
    ('[[link]]\nlink = "leader->all"\nreceiver = "recorder"\n', "never faulted"),
    ('[[link]]\nlink = "follower->leader"\nreceiver = "planner"\n', "names its receiver"),
    ('[[link]]\nkey = "flock/**"\nreceiver = "a b"\n', "receiver must be"),
    ('[link]\nkey = "flock/**"\n', "array of tables"),
    ("no_such_faults.toml", "file not found"),
])
def test_bad_link_configuration_is_a_clear_error(text, msg):
    with pytest.raises(ValueError, match=msg):
        load_config(text)


def test_a_node_refuses_a_bad_configuration_before_it_starts():
    res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "planner", "--run", "bad", "--table",
                          "flocking-none", "--faults", '[[link]]\nkey = "flock/*/nothing"\n'],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2 and "bad fault configuration" in res.stderr and "matches no message key" in res.stderr
    assert res.stderr.startswith("swarm node planner: error: ")
    res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1", "--faults",
                          "loss = 2"], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 2 and "unknown fault settings" in res.stderr
    env = {**os.environ, "FLOCK_FAULTS": '[[link]]\nlink = "leader->moon"\n'}
    res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1"], capture_output=True,
                         text=True, timeout=120, cwd=REPO, env=env)
    assert res.returncode == 2 and "FLOCK_FAULTS" in res.stderr and "unknown role pair" in res.stderr


# --- one node, real Zenoh sessions --------------------------------------------------------
def test_node_subscriptions_go_through_the_faulty_links():
    import signal

    from nodes.common import Node

    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}  # Node sets its own
    port = free_port()
    run = f"nd{os.getpid()}"
    k = Keys(run)
    args = argparse.Namespace(run=run, node="leader", zenoh_mode=None, zenoh_listen=f"tcp/127.0.0.1:{port}",
                              zenoh_connect=None, zenoh_config=None,
                              faults='seed = 4\n[[link]]\nlink = "follower->leader"\nloss = 0.5\n')
    node = Node(args, "leader")
    pub_sess = open_session(SessionSpec(connect=(f"tcp/127.0.0.1:{port}",)))
    counts: list = []
    sub = pub_sess.declare_subscriber(k.links("leader"), lambda s: counts.append(s.payload.to_bytes()))
    try:
        node.subscribe(k.acks, "ack")
        node.subscribe(k.gamma, "gamma")
        pub = pub_sess.declare_publisher(k.ack("f0"), congestion_control=zenoh.CongestionControl.BLOCK)
        gpub = pub_sess.declare_publisher(k.gamma, congestion_control=zenoh.CongestionControl.BLOCK)
        t_end = time.time() + 10  # both routes up (under load one can lag the other)
        while not (pub.matching_status.matching and gpub.matching_status.matching) and time.time() < t_end:
            time.sleep(0.02)
        n = 400
        for t in range(n):
            pub.put(encode("ack", run, node="f0", episode=0, tick=t, followers=1, learning=1))
        gpub.put(encode("gamma", run, node="ev", episode=0, gamma_ave=1.0, sigma=1.0, n=10))
        got = []
        t_end = time.time() + 10
        while time.time() < t_end:
            item = node.get(0.2)
            if item is None:
                rows = {r["key"]: r for r in node.links.snapshot()}
                if rows.get(k.ack("f0"), {}).get("offered") == n and k.gamma in rows:
                    break
                continue
            got.append(item)
        rows = {r["key"]: r for r in node.links.snapshot()}
        ack = rows[k.ack("f0")]
        assert ack["offered"] == n and ack["rule"] == "follower->leader"
        lo, hi = stats.binom.interval(BOUND, n, 0.5)
        assert lo <= ack["dropped"] <= hi
        assert sum(1 for tag, _, _ in got if tag == "ack") == ack["delivered"] == n - ack["dropped"]
        assert rows[k.gamma]["rule"] == "" and [tag for tag, _, _ in got if tag == "gamma"] == ["gamma"]
        node.publish_links(final=True)
        t_end = time.time() + 5
        while not counts and time.time() < t_end:
            time.sleep(0.02)
        last = decode(counts[-1], "link_counts", run)
        assert last["node"] == "leader" and {r["key"] for r in last["links"]} == {k.ack("f0"), k.gamma}
    finally:
        sub.undeclare()
        pub_sess.close()
        node.close()
        for sig, h in handlers.items():
            signal.signal(sig, h)


# --- real swarms --------------------------------------------------------------------------
EPISODES, STEPS = 3, 30  # swarm up flies 30 steps per episode
ACK_LOSS, TR_LOSS, TR_DUP = 0.5, 0.2, 0.1
LOSSY = (f'seed = 11\n[[link]]\nlink = "follower->leader"\nloss = {ACK_LOSS}\n'
         f'[[link]]\nlink = "follower->planner"\nloss = {TR_LOSS}\nduplicate = {TR_DUP}\n')


def _up(tmp: Path, run: str, faults: str, *extra: str) -> tuple[dict, subprocess.CompletedProcess]:
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", str(EPISODES),
           "--followers", "2", "--planner-agents", "2000", "--deadline", "0.25", "--faults", faults, "--run", run,
           "--out", str(tmp), "--json", *extra]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=400, cwd=REPO)
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1]), res


@pytest.fixture(scope="module")
def lossy_runs(tmp_path_factory):
    """Two swarms with half the acknowledgements lost and the planner's transitions lost and
    duplicated, the same fault seed, two run ids."""
    tmp = tmp_path_factory.mktemp("links")
    return [_up(tmp, f"lk{i}{os.getpid()}", LOSSY) for i in range(2)]


def _ack_links(summary: dict) -> dict[str, dict]:
    return {r["key"].split("/", 2)[2]: r for r in summary["node_summaries"]["leader"]["links"] if r["rule"]}


def test_a_lockstep_swarm_with_half_its_acks_lost_completes(lossy_runs):
    for s, _ in lossy_runs:
        bad = {name: code for name, code in s["exit_codes"].items() if code != 0}
        assert not bad, f"nodes that exited with an error: {bad}; logs in {s['out']}"
        lead = s["leader"]
        assert lead["episodes"] == EPISODES and lead["ticks"] == EPISODES * (STEPS + 1)
        # the lost acknowledgements did reach the clock: ticks ran into the deadline, and the run still ended
        assert lead["tick_timeouts"] > 0
        assert [p["episode"] for p in s["curve"]] == list(range(EPISODES + 1))
        for i in range(2):
            assert s["node_summaries"][f"follower-{i}"]["ticks"] == EPISODES * (STEPS + 1)
        assert not Path(f"/dev/shm/flocking-{s['run']}").exists()


def test_recorded_link_counts_balance_and_match_the_settings(lossy_runs):
    s, _ = lossy_runs[0]
    rec = analyze(s["recording"])
    links = rec["links"]
    base = f"flock/{s['run']}/"
    by = {(r["node"], r["key"][len(base):]): r for r in links}
    receivers = {"leader", "planner", "evaluator", "follower-0", "follower-1"}
    assert {r["node"] for r in links} == receivers
    for r in links:
        assert r["final"], r  # every node's last report, made as it left, is in the recording
        assert _balanced(r) and r["balanced"], r
        # no latency: only a duplicate of a follower's transition of the very last tick can still wait for a tick
        assert r["pending"] <= (1 if r["key"].endswith("/transition") and r["node"] == "planner" else 0), r
    for i in range(2):
        ack = by[("leader", f"follower/follower-{i}/ack")]
        # the leader's end of the link saw every acknowledgement the follower sent (the recorder's count)
        assert ack["rule"] == "follower->leader" and ack["offered"] == ack["recorded"] == EPISODES * (STEPS + 1)
        lo, hi = stats.binom.interval(BOUND, ack["offered"], ACK_LOSS)
        assert lo <= ack["dropped"] <= hi and ack["duplicated"] == 0
        assert ack["delivered"] == ack["offered"] - ack["dropped"]
        tr = by[("planner", f"follower/follower-{i}/transition")]
        assert tr["rule"] == "follower->planner" and tr["offered"] == tr["recorded"] > 0
        lo, hi = stats.binom.interval(BOUND, tr["offered"], TR_LOSS)
        assert lo <= tr["dropped"] <= hi
        lo, hi = stats.binom.interval(BOUND, tr["offered"] - tr["dropped"], TR_DUP)
        assert lo <= tr["duplicated"] <= hi and tr["seen_duplicates"] == tr["duplicated"] - tr["pending"]
        assert tr["delivered"] == tr["offered"] - tr["dropped"] + tr["duplicated"] - tr["pending"]
    # links without a rule are clean: everything offered was delivered, as often as it was sent
    for r in links:
        if not r["rule"]:
            assert r["offered"] == r["delivered"] and r["dropped"] == r["duplicated"] == 0, r
    # every broadcast is counted: tick 0, which the follower takes exactly, past the link's faults, as
    # exempt (not offered: dropped / offered is the loss of what the faults drew for), the rest as offered
    fl = by[("follower-0", "leader/state")]
    assert fl["offered"] == fl["delivered"] == EPISODES * STEPS and fl["exempt"] == EPISODES
    assert fl["offered"] + fl["exempt"] == fl["recorded"]
    assert all(r["processes"] == 1 and r["unfinished"] == 0 for r in links)  # nothing was restarted
    text = format_report(rec)
    assert "follower->leader" in text and "follower->planner" in text and "UNBALANCED" not in text
    res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "analyze", s["recording"], "--json"],
                         capture_output=True, text=True, timeout=120, cwd=REPO)
    assert res.returncode == 0, res.stderr[-2000:]
    assert json.loads(res.stdout)["links"] == json.loads(json.dumps(links))  # the JSON, alone on stdout
    assert "follower->leader" in res.stderr  # and the report on stderr


def test_the_same_fault_seed_gives_the_same_counts(lossy_runs):
    (a, _), (b, _) = lossy_runs
    assert a["run"] != b["run"]
    la, lb = _ack_links(a), _ack_links(b)
    assert set(la) == {"follower/follower-0/ack", "follower/follower-1/ack"} and set(la) == set(lb)
    for key in la:
        ca = {c: la[key][c] for c in ("offered", "dropped", "delivered", "duplicated")}
        assert ca == {c: lb[key][c] for c in ca}, key
    # the leader's summary and its recorded final report agree
    rec = {r["key"].split("/", 2)[2]: r for r in analyze(a["recording"])["links"] if r["node"] == "leader"}
    for key, r in la.items():
        assert {c: rec[key][c] for c in COUNTERS} == {c: r[c] for c in COUNTERS}


def test_followers_end_when_every_clock_message_is_lost_and_delays_are_delivered(tmp_path):
    """The followers' clock link loses everything, so the leader's 'done' never reaches them:
    they still act on every tick and end once the leader is gone. Meanwhile the planner gets
    the leader's transitions two ticks late and the followers' 30 ± 20 ms late."""
    faults = ('seed = 1\n[[link]]\nlink = "leader->all"\nreceiver = "follower"\nloss = 1.0\n'
              '[[link]]\nlink = "leader->planner"\nlatency = 2\n'
              '[[link]]\nlink = "follower->planner"\nlatency = 30\njitter = 20\nunit = "ms"\n')
    run = f"lkc{os.getpid()}"
    t0 = time.monotonic()
    s, _ = _up(tmp_path, run, faults, "--no-evaluator")
    assert time.monotonic() - t0 < 300
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    rec = analyze(s["recording"])
    base = f"flock/{run}/"
    by = {(r["node"], r["key"][len(base):]): r for r in rec["links"]}
    for i in range(2):
        f = s["node_summaries"][f"follower-{i}"]
        assert f["ticks"] == EPISODES * (STEPS + 1) and f.get("stopped_leader_gone") is True
        clock = by[(f"follower-{i}", "clock")]
        assert clock["offered"] == 2 * EPISODES + 1 == clock["dropped"] and clock["delivered"] == 0
    lt = by[("planner", "leader/transition")]
    assert lt["offered"] == EPISODES * STEPS and lt["delayed"] == lt["offered"] and lt["balanced"]
    # only the last episode's can stay in flight: no tick comes after them. Usually about two, but
    # the planner sees the ticks on another key, which Zenoh delivers on another thread, in no
    # fixed order with the transitions (the more so while the planner's kernel takes both
    # cores); if that episode's ticks are taken in before its transitions, all of them wait for
    # ticks that never come (seen once in CI), and on a busy host some of the episode before's too
    # (42 pending, seen once in CI on 2026-12-14: Zenoh handed them over after the last episode's ticks)
    assert lt["pending"] <= 2 * STEPS and lt["delivered"] == lt["offered"] - lt["pending"] > 0
    for i in range(2):
        ft = by[("planner", f"follower/follower-{i}/transition")]
        assert ft["unit"] == "ms" and ft["delayed"] == ft["offered"] > 0 and ft["balanced"]
        # delivered by the delivery thread; what was still in flight when the planner left is pending
        assert ft["delivered"] > 0 and ft["delivered"] + ft["pending"] == ft["offered"]
    assert s["node_summaries"]["planner"]["model_samples"] > 0
    assert all(r["balanced"] for r in rec["links"])


def test_threads_are_not_left_behind():
    """ReceivingLinks.stop ends its delivery thread."""
    links, _ = _layer("")
    links.start(0.01, lambda: None)
    links.stop()
    assert not [t for t in threading.enumerate() if t.name == "links-leader" and t.is_alive()]


def test_the_followers_broadcast_link_runs_across_episodes_and_sees_what_it_takes(tmp_path):
    """leader → follower-0 three ticks late, leader → follower-1 duplicated and reordered: what is
    in flight at an episode's end comes out in the next one (pending stays bounded, it used to grow
    by the latency every episode), tick 0 is counted, and the follower's end of the link sees the
    duplicates and reorderings it takes."""
    faults = ('seed = 3\n[[link]]\nkey = "flock/*/leader/state"\nreceiver = "follower-0"\nlatency = 3\n'
              '[[link]]\nkey = "flock/*/leader/state"\nreceiver = "follower-1"\nduplicate = 0.5\nreorder = 0.3\n')
    run = f"lkf{os.getpid()}"
    s, _ = _up(tmp_path, run, faults, "--no-evaluator", "--planner-agents", "0")
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    rec = analyze(s["recording"])
    by = {(r["node"], r["key"].split("/", 2)[2]): r for r in rec["links"]}
    late, dup = by[("follower-0", "leader/state")], by[("follower-1", "leader/state")]
    for r in (late, dup):  # tick 0 bypasses the faults (exempt); the other ticks are offered to them
        assert r["offered"] + r["exempt"] == r["recorded"] == EPISODES * (STEPS + 1) and r["exempt"] == EPISODES, r
        assert _balanced(r) and r["balanced"], r
    assert late["pending"] <= 3 and late["delivered"] == late["offered"] - late["pending"], late
    assert dup["duplicated"] > 0 and dup["reordered"] > 0 and dup["pending"] <= 3, dup
    assert dup["seen_duplicates"] > 0 and dup["seen_out_of_order"] > 0, dup
    assert s["node_summaries"]["follower-0"]["mean_staleness"] > 2.5  # three ticks late but for each tick 0


def test_a_follower_never_believes_a_broadcast_from_a_later_tick_of_an_earlier_flight():
    """A leader restarted with --resume flies its interrupted episode again; a delayed copy of the
    old flight's tick 12 that comes out at tick 5 of the new flight is not newer (the soak run
    showed followers acting on it, with a staleness of -2, until a follower_state failed to
    encode and stopped them), while an in-order later broadcast of this flight is."""
    from nodes.follower import newer

    held = {"episode": 7, "tick": 3}
    assert newer({"episode": 7, "tick": 5}, 7, 5, held)
    assert newer({"episode": 7, "tick": 4}, 7, 5, held)
    assert not newer({"episode": 7, "tick": 12}, 7, 5, held)  # from the old flight
    assert not newer({"episode": 7, "tick": 3}, 7, 5, held) and not newer({"episode": 7, "tick": 2}, 7, 5, held)
    assert not newer({"episode": 6, "tick": 5}, 7, 5, held)  # another episode


def test_swarm_up_with_an_empty_faults_flies_without_faults_whatever_the_environment_says(tmp_path):
    """`--faults ''` asks for no faults: the launcher checked it so, but passed nothing on, and its
    nodes read FLOCK_FAULTS instead (a bad one killed the leader, a good one was applied)."""
    env = {**os.environ, "FLOCK_FAULTS": "seed = -1"}
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--faults", "", "--episodes", "1", "--followers",
                        "1", "--planner-agents", "0", "--no-recorder", "--no-evaluator", "--out", str(tmp_path),
                        "--json"], capture_output=True, text=True, timeout=180, env=env, cwd=REPO)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout)
    assert set(s["exit_codes"].values()) == {0} and s["leader"]["episodes"] == 1
    assert all(not row["rule"] for n in s["node_summaries"].values() if n for row in n.get("links", []))
