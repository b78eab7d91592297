"""swarm analyze on recordings made for the purpose: gaps by the clock's flights, episodes missing
from a file, rates and nodes, messages that fit no schema, and the files of a restarted recorder
read as one."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from recording_helpers import GAMMA, RUN, T0, K, clock_of, follower_fields, leader_fields, transition_fields

from evaluation.analyze import analyze, clock_flights, episode_paths, format_report
from evaluation.recording import read_recording
from nodes import recorder as recmod
from shared.keys import Keys
from shared.messages import SCHEMAS, encode


def _recording(path: Path):
    """A recorder writing ``path`` and a feed(key, data) that stamps each message 1 ms after the last."""
    rec = recmod.Recorder(RUN, path, None, flush_interval=None)
    rec.start()
    t = [T0]

    def feed(key: str, data: bytes) -> int:
        t[0] += 1_000_000
        rec.feed(key, data, t[0])
        return t[0]

    return rec, feed


def test_gaps_follow_the_clocks_flights(tmp_path):
    """Ticks lost at either end of an episode, an episode with no leader state at all, and an
    episode flown again by a restarted leader: counted exactly, the second flight not as duplicates."""
    path = tmp_path / "flights.mcap"
    rec, feed = _recording(path)

    def state(e: int, k: int) -> None:
        feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, e)))
        feed(K.ack("f1"), encode("ack", RUN, node="f1", episode=e, tick=k, followers=1, learning=1))

    def moves(e: int, follower: bool = False) -> None:  # the leader's transitions, or a follower's
        for k in range(30):
            f = {**transition_fields(k), "episode": e}
            if follower:
                f.update(node="f1", agent="follower", follower=1)
            feed(K.leader_transition if not follower else K.follower_transition("f1"), encode("transition", RUN, **f))

    feed(K.clock, clock_of(0, "start"))
    for k in range(25):  # ticks 25..30 lost
        state(0, k)
    moves(0)
    moves(0, follower=True)
    for k in range(28):  # a follower UAV's states: ticks 28..30 lost at the end (it flies the whole episode)
        feed(K.follower_state("f1"), encode("follower_state", RUN, **{**follower_fields("f1", 1, k), "episode": 0}))
    feed(K.clock, clock_of(0, "end"))
    feed(K.clock, clock_of(1, "start"))  # nothing of episode 1
    feed(K.clock, clock_of(1, "end"))
    feed(K.clock, clock_of(2, "start"))
    for k in range(6, 31):  # ticks 0..5 lost
        state(2, k)
    feed(K.clock, clock_of(2, "end"))
    feed(K.clock, clock_of(3, "start"))
    for k in (0, 1, 2, 3, 7, 8, 9, 10):  # 4..6 lost, then the leader dies: the flight ends at 10
        state(3, k)
    feed(K.clock, clock_of(3, "start"))  # flown again, whole
    for k in range(31):
        state(3, k)
    feed(K.clock, clock_of(3, "end"))
    rec.stop()
    res = analyze(path)
    g = res["gaps"][K.leader_state]
    assert g["missing_ticks"] == 6 + 31 + 6 + 3 and g["duplicates"] == 0 and g["out_of_order"] == 0
    assert g["jumps"] == [{"episode": 0, "after": 24, "before": 31, "missing": 6},
                          {"episode": 1, "after": -1, "before": 31, "missing": 31},
                          {"episode": 2, "after": -1, "before": 6, "missing": 6},
                          {"episode": 3, "after": 3, "before": 7, "missing": 3}]
    a = res["gaps"][K.ack("f1")]  # a follower absent from a whole episode owes it nothing
    assert a["missing_ticks"] == 6 + 6 + 3 and a["duplicates"] == 0
    assert "tick 24 -> 31 (6 missing)" in format_report(res)
    # the leader's transitions owe ticks 0..29 to every flight that ended: episodes 1, 2 and the
    # second flight of 3 (the first, cut short by the leader's death, owes what it can be shown to)
    lt = res["gaps"][K.leader_transition]
    assert lt["missing_ticks"] == 30 * 3 and lt["duplicates"] == 0
    assert res["gaps"][K.follower_transition("f1")]["missing_ticks"] == 0  # its ticks 0..29 are all there
    fs = res["gaps"][K.follower_state("f1")]  # the episode ended: its UAV owes states to tick 30
    assert fs["missing_ticks"] == 3 and fs["jumps"] == [{"episode": 0, "after": 27, "before": 31, "missing": 3,
                                                           "follower": 1}]
    # the trajectory of episode 3 is its second, whole flight, not both joined
    whole = read_recording(path)
    ep, paths = episode_paths(whole, 3, clock_flights(whole)[0])
    assert ep == 3 and len(paths["leader"]) == 31
    assert len(episode_paths(whole, 3)[1]["leader"]) == 8 + 31  # without the clock's flights: both

def test_whole_episodes_missing_and_a_recording_that_begins_late_are_reported(tmp_path):
    """A recording that holds episodes 2, 3 and 6, 7 (4 and 5 lost whole, episode 2 joined inside,
    no 'done'): the missing episodes are named and owe the leader's state all their ticks; the
    late start and the missing end are said."""
    path = tmp_path / "split.mcap"
    rec, feed = _recording(path)

    for k in range(20, 31):  # the recording begins inside episode 2
        feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, 2)))
    feed(K.clock, clock_of(2, "end"))
    for e in (3, 6, 7):
        feed(K.clock, clock_of(e, "start"))
        for k in range(31):
            feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, e)))
        feed(K.clock, clock_of(e, "end"))
    rec.stop()
    res = analyze(path)
    cov = res["episodes"]
    assert (cov["first"], cov["last"], cov["missing"], cov["partial"]) == (2, 7, [4, 5], [2])
    assert cov["begins_late"] and cov["ends_early"] and not cov["done"] and cov["started"] == 3
    assert res["gaps"][K.leader_state]["missing_ticks"] == 2 * 31
    report = format_report(res)
    assert "MISSING EPISODES: 4–5 (2)" in report
    assert "BEGINS LATE: the recording begins at episode 2, inside it" in report and "ENDS EARLY" in report

def test_a_run_stopped_early_is_said_and_its_unflown_episode_named(tmp_path):
    """A leader stopped (Ctrl-C) in episode 1 of a run of 4: its 'done' names 1 episode flown. The
    recording holds all of that, ends properly, and is not cut: the report says the run itself
    stopped early, and that episode 1 was started but not flown to its end."""
    path = tmp_path / "stopped.mcap"
    rec, feed = _recording(path)
    feed(K.clock, clock_of(0, "start"))
    for k in range(31):
        feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, 0)))
    feed(K.clock, clock_of(0, "end"))
    feed(K.clock, clock_of(1, "start"))
    feed(K.leader_state, encode("leader_state", RUN, **leader_fields(0, 1)))
    feed(K.clock, encode("clock", RUN, episode=1, tick=0, phase="done", episodes=4, steps=30, followers=1))
    rec.stop()
    res = analyze(path)
    cov = res["episodes"]
    assert cov["done"] and not cov["ends_early"] and not res["truncated"]
    assert cov["stopped_early"] and cov["stopped_after"] == 1 and cov["cut"] == [1]
    assert ("STOPPED EARLY: the leader stopped the run after 1 of its 4 episodes; episode 1 was started and not "
            "flown to its end") in format_report(res)


def test_rates_are_intervals_per_second_and_nodes_are_who_sent(tmp_path):
    """Eleven messages 0.1 s apart are 10 Hz; a leader and an evaluator started without --node
    (``<role>-<pid>``) get the messages of the keys of their role, and a message that names its
    node is counted for it."""
    path = tmp_path / "nodes.mcap"
    rec = recmod.Recorder(RUN, path, None, flush_interval=None)
    rec.start()
    for k in range(11):
        rec.feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k)), T0 + k * 100_000_000)
    for name, role in (("leader-4242", "leader"), ("evaluator-77", "evaluator")):
        rec.feed(K.status(name), encode("status", RUN, node=name, role=role, pid=1, state="running", counters={},
                                        time=1.0), T0 + 2_000_000_000)
    rec.feed(K.gamma, encode("gamma", RUN, node="evaluator-77", **GAMMA[0]), T0 + 3_000_000_000)
    rec.feed(K.leader_transition, encode("transition", RUN, **{**transition_fields(0), "node": "leader-4242"}),
             T0 + 3_000_000_001)
    rec.stop()
    res = analyze(path)
    assert res["topics"][K.leader_state]["rate_hz"] == pytest.approx(10.0)
    assert res["nodes"] == {"leader-4242": 11 + 1 + 1, "evaluator-77": 1 + 1}
    assert res["topics"][K.leader_state]["node"] == "leader-4242" and res["topics"][K.gamma]["node"] == "evaluator-77"
    # per node: its 13 messages span 0 .. 3.000000001 s, 12 intervals; the evaluator's 2 span 1 s
    assert res["node_rates"]["leader-4242"] == pytest.approx(12 / 3.000000001)
    assert res["node_rates"]["evaluator-77"] == pytest.approx(1.0)
    assert "leader-4242 13 (4.0 Hz)" in format_report(res)

def _foreign_gamma_file(path, payloads: list[bytes]):
    """A recording written by the mcap library directly (another program): one Γ channel with
    this project's schema, holding ``payloads`` as they are."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("gamma", "jsonschema", json.dumps(SCHEMAS["gamma"]).encode())
        cid = w.register_channel(K.gamma, "json", sid)
        for i, data in enumerate(payloads):
            w.add_message(cid, log_time=T0 + i, data=data, publish_time=T0 + i)
        w.finish()
    return path


def test_a_message_that_does_not_fit_its_schema_is_counted_not_fatal(tmp_path):
    """A file written by another program (here: the mcap library directly) with one Γ message
    lacking its σ: the analysis leaves it out and says so, instead of stopping at a KeyError."""
    good = json.loads(encode("gamma", RUN, node="evaluator", **GAMMA[0]))
    bad = {k: v for k, v in good.items() if k != "sigma"}
    res = analyze(_foreign_gamma_file(tmp_path / "foreign.mcap", [json.dumps(m).encode() for m in (good, bad)]))
    assert res["gamma"] == [GAMMA[0]]
    assert res["invalid"] == {K.gamma: {"count": 1, "first": res["invalid"][K.gamma]["first"]}}
    assert "sigma" in res["invalid"][K.gamma]["first"]
    assert f"INVALID: 1 messages of {K.gamma} are not JSON objects or do not fit their schema" in format_report(res)


def test_messages_that_are_not_json_are_counted_and_said_not_dropped_silently(tmp_path):
    """Payloads that are not JSON, or JSON but not an object, on a channel of this project: left
    out, counted in `invalid` and reported (they used to vanish without a word)."""
    good = encode("gamma", RUN, node="evaluator", **GAMMA[0])
    res = analyze(_foreign_gamma_file(tmp_path / "mixed.mcap", [good, b"\x00garbage", b"[1, 2]", b"\x00garbage"]))
    assert res["gamma"] == [GAMMA[0]] and res["messages"] == 1
    assert res["invalid"] == {K.gamma: {"count": 3, "first": "its payload is not JSON"}}
    assert f"INVALID: 3 messages of {K.gamma} are not JSON objects" in format_report(res)

def test_the_files_of_a_restarted_recorder_are_analysed_as_one_recording(tmp_path):
    """RUN.mcap (the recorder killed inside episode 2: its end lost) and RUN.1.mcap (its
    successor, from tick 5 of episode 3: that episode's start lost): read as one, in the order
    written whatever the order given, the ticks the outage lost are owed (2's tail: the run went
    on; 3's head), the outage is said, and each file listed; given one file alone, the command
    names the other. A file given twice, or a file of another run, is refused."""
    first = tmp_path / "r.mcap"

    def write(path: Path, ticks: list[tuple[int, int]], new_file: bool = False, run: str = RUN) -> None:
        rec = recmod.Recorder(run, path, None, flush_interval=None, overwrite=False, new_file=new_file)
        rec.start()
        for e, k in ticks:
            t = T0 + (e * 31 + k) * 10**8
            if k == 0:
                rec.feed(Keys(run).clock, encode("clock", run, episode=e, tick=0, phase="start", episodes=5, steps=30,
                                                 followers=1), t - 1)
            rec.feed(Keys(run).leader_state, encode("leader_state", run, **leader_fields(k, e)), t)
            if k == 30:
                rec.feed(Keys(run).clock, encode("clock", run, episode=e, tick=30, phase="end", episodes=5, steps=30,
                                                 followers=1), t + 1)
        rec.stop()

    write(first, [(e, k) for e in (0, 1) for k in range(31)] + [(2, k) for k in range(10)])
    write(first, [(3, k) for k in range(5, 31)] + [(4, k) for k in range(31)], new_file=True)
    second = tmp_path / "r.1.mcap"
    assert second.exists()
    res = analyze([second, first])  # given out of order
    assert [p["path"] for p in res["files"]] == [str(first), str(second)]
    assert res["files"][1]["gap_before_s"] == pytest.approx(2.7, abs=1e-3)  # from 2:9 to 3:5, 27 ticks apart
    cov = res["episodes"]
    assert (cov["first"], cov["last"], cov["missing"], cov["partial"]) == (0, 4, [], [3])
    gl = res["gaps"][K.leader_state]
    assert gl["missing_ticks"] == 21 + 5 and gl["duplicates"] == 0
    assert {(j["episode"], j["after"], j["before"]) for j in gl["jumps"]} == {(2, 9, 31), (3, -1, 5)}
    report = format_report(res)
    assert f"file {second}" in report and "nothing recorded for 2.70 s before it" in report
    cli = subprocess.run([sys.executable, "-m", "swarm_cli.main", "analyze", str(second)], capture_output=True,
                         text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    assert f"this run's recording has more files ({first})" in cli.stdout + cli.stderr
    assert "BEGINS LATE" in cli.stdout
    with pytest.raises(ValueError, match="given twice"):
        analyze([first, first])
    copy = tmp_path / "copy_of_r.mcap"  # the same messages under another name: merged, every count doubled
    copy.write_bytes(first.read_bytes())
    with pytest.raises(ValueError, match=r"r\.mcap and .*copy_of_r\.mcap overlap in time .*a copy of the other"):
        analyze([first, copy, second])
    # the note of more files knows a dotted name's numbered parts, as the recorder names them
    dotted = tmp_path / "dots"
    dotted.mkdir()
    (dotted / "exp.v2.mcap").write_bytes(first.read_bytes())
    (dotted / "exp.v2.1.mcap").write_bytes(second.read_bytes())
    (dotted / "exp.mcap").write_bytes(first.read_bytes())  # another recording, not a part of this one
    for given, other in (("exp.v2.mcap", "exp.v2.1.mcap"), ("exp.v2.1.mcap", "exp.v2.mcap")):
        cli = subprocess.run([sys.executable, "-m", "swarm_cli.main", "analyze", str(dotted / given)],
                             capture_output=True, text=True, timeout=120)
        assert cli.returncode == 0, cli.stderr
        assert f"this run's recording has more files ({dotted / other})" in cli.stdout + cli.stderr, cli.stderr
    other = tmp_path / "o.mcap"
    write(other, [(0, k) for k in range(31)], run="otherrun")
    with pytest.raises(ValueError, match="different runs"):
        analyze([first, other])


def test_a_follower_that_left_mid_episode_owes_nothing_after_it_left(tmp_path):
    """Follower f1 acknowledges ticks 0..10 of episode 0, then its token goes (killed): the rest
    of that flight is not a loss but its leaving, listed as such; f2, which stays, but whose
    ack of tick 20 is lost, still owes it."""
    path = tmp_path / "left.mcap"
    rec, feed = _recording(path)
    feed(K.clock, clock_of(0, "start"))
    for k in range(31):
        now = feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, 0)))
        for node in ("f1", "f2"):
            if (node == "f1" and k <= 10) or (node == "f2" and k != 20):
                now = feed(K.ack(node), encode("ack", RUN, node=node, episode=0, tick=k, followers=1, learning=1))
        if k == 10:
            rec.feed_liveliness(K.alive("follower", "f1"), "delete", now + 1)  # gone during tick 10
    feed(K.clock, clock_of(0, "end"))
    rec.stop()
    res = analyze(path)
    g1, g2 = res["gaps"][K.ack("f1")], res["gaps"][K.ack("f2")]
    assert g1["missing_ticks"] == 0 and g1["left"] == [{"episode": 0, "after": 10, "back": None}]
    assert g1["out_of_order"] == 0 and g1["duplicates"] == 0
    assert g2["missing_ticks"] == 1 and "left" not in g2
    assert ("episode 0: ends after tick 10, when its node left (not counted missing); not back in this recording"
            in format_report(res))
    # a follower gone only after the episode, its end lost before: that is a loss
    path2 = tmp_path / "late.mcap"
    rec, feed = _recording(path2)
    feed(K.clock, clock_of(0, "start"))
    for k in range(31):
        feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, 0)))
        if k <= 10:
            feed(K.ack("f1"), encode("ack", RUN, node="f1", episode=0, tick=k, followers=1, learning=1))
    feed(K.clock, clock_of(0, "end"))
    feed(K.clock, clock_of(1, "start"))
    now = feed(K.leader_state, encode("leader_state", RUN, **leader_fields(0, 1)))
    rec.feed_liveliness(K.alive("follower", "f1"), "delete", now + 1)
    rec.stop()
    assert analyze(path2)["gaps"][K.ack("f1")]["missing_ticks"] == 20


def test_a_restarted_nodes_link_counts_are_summed_over_its_processes():
    """A node restarted under its name counts afresh in its new process: the row sums the last
    report of each process (a killed one's periodic report, its final one's report for the other),
    says how many processes there were and how many left no final report; a report without a pid
    (older recordings) is one process."""
    from pathlib import Path

    from evaluation.analyze import link_table
    from evaluation.recording import Recording, TopicData
    from evaluation.report import _format_links

    key = "flock/r1/leader/state"

    def row(offered, dropped, exempt=None):
        r = {"key": key, "rule": "leader->follower", "unit": "ticks", "offered": offered, "dropped": dropped,
             "delivered": offered - dropped, "duplicated": 0, "reordered": 0, "delayed": 0, "pending": 0,
             "seen_duplicates": 0, "seen_out_of_order": 0}
        return r if exempt is None else {**r, "exempt": exempt}

    def msg(pid, final, r):
        m = {"schema": "link_counts", "v": 1, "run": "r1", "node": "follower-0", "role": "follower", "seed": 0,
             "final": final, "time": 1.0, "links": [r]}
        return m if pid is None else {**m, "pid": pid}

    msgs = [msg(11, False, row(10, 3, 1)), msg(11, False, row(40, 12, 2)),  # killed: its last periodic report
            msg(12, False, row(5, 1, 0)), msg(12, True, row(30, 9, 1)), msg(12, False, row(31, 9, 1))]
    links = TopicData("flock/r1/links/follower-0", "link_counts", "follower-0",
                      messages=[(i, m) for i, m in enumerate(msgs)])
    rec = Recording(Path("x.mcap"), {links.topic: links}, truncated=False)
    (r,) = link_table(rec)
    assert (r["offered"], r["dropped"], r["delivered"], r["exempt"]) == (70, 21, 49, 3)
    assert r["processes"] == 2 and r["unfinished"] == 1 and not r["final"] and r["balanced"]
    assert r["loss_rate"] == 21 / 70
    text = "\n".join(_format_links([r], ["r1"]))
    assert "(restarted: 2 processes summed, 1 without a final report)" in text and "(+3 exempt)" in text
    # a clean link's row is flagged as well (its node's line said nothing of the restart)
    clean = {**r, "rule": "", "node": "follower-1"}
    assert ("follower-1: 1 clean links, 70 messages offered, 49 delivered  (restarted: 2 processes summed, 1 "
            "without a final report)") in _format_links([clean], ["r1"])
    alone = {**clean, "processes": 1, "unfinished": 1, "final": False}
    assert _format_links([alone], ["r1"])[-1].endswith("49 delivered  (no final report)")
    assert _format_links([{**alone, "unfinished": 0, "final": True}], ["r1"])[-1].endswith("49 delivered")
    old = TopicData(links.topic, "link_counts", "follower-0", messages=[(0, msg(None, True, row(8, 2)))])
    (r,) = link_table(Recording(Path("x.mcap"), {old.topic: old}, truncated=False))
    assert r["processes"] == 1 and r["final"] and r["exempt"] == 0 and r["offered"] == 8


def test_python_m_evaluation_analyze_is_swarm_analyze(tmp_path):
    """The module's own entry point had a second, laxer parser: an empty file, or a negative
    --episode, passed with status 0. It is now the `swarm analyze` command itself."""
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for args, status, words in (([str(empty)], 1, "no message could be read"),
                                ([str(empty), "--episode", "-5"], 2, "-5 is not in the range x>=0")):
        r = subprocess.run([sys.executable, "-m", "evaluation.analyze", *args], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == status and words in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]


def test_the_learning_curve_is_not_drawn_across_episodes_the_recording_lacks():
    """Γ every episode but 18–23 (a recorder's outage): two runs of points, one hole; with a stride
    of 5 only a longer step is a hole; one point, or none, is one run or nothing."""
    from evaluation.analyze import curve_runs

    eps = [*range(0, 18), *range(24, 41)]
    assert curve_runs(eps) == ([(0, 18), (18, 35)], [(18, 23)])
    assert curve_runs(list(range(0, 41, 5))) == ([(0, 9)], [])
    assert curve_runs([0, 5, 10, 25, 30, 35]) == ([(0, 3), (3, 6)], [(15, 20)])
    assert curve_runs([3, 3, 4]) == ([(0, 3)], [])  # an episode published twice (a resumed leader) is no hole
    assert curve_runs([7]) == ([(0, 1)], []) and curve_runs([]) == ([], [])


def test_what_the_followers_flew_on_and_the_leaders_tick_timeouts_are_reported(tmp_path):
    """The staleness of every follower state, counted per node, and the leader's tick_timeouts by
    its status messages: the last of each of its processes, summed (a resumed leader counts anew)."""
    path = tmp_path / "stale.mcap"
    rec, feed = _recording(path)
    feed(K.clock, clock_of(0, "start"))
    for k, stale in enumerate((0, 0, 1, 2, 0, 1)):
        feed(K.follower_state("f1"), encode("follower_state", RUN, **{**follower_fields("f1", 0, k),
                                                                       "staleness": stale, "leader_tick": k - stale}))
    for pid, values in ((10, (1, 3)), (11, (2,))):  # 3 by the first process (killed), 2 by its successor
        for v in values:
            feed(K.status("leader"), encode("status", RUN, node="leader", role="leader", pid=pid, state="running",
                                            counters={"tick_timeouts": float(v)}, time=1.0))
    rec.stop()
    res = analyze(path)
    assert res["staleness"] == {"f1": {"0": 3, "1": 2, "2": 1}}
    assert res["tick_timeouts"] == {"leader": 5}
    report = format_report(res)
    assert "  f1: 0: 3, 1: 2, 2: 1 (mean 0.67 over 6 states)" in report
    assert "leader: 5 lockstep ticks ended at their deadline" in report


def test_ctrl_c_on_swarm_analyze_ends_with_status_130(tmp_path, monkeypatch):
    """As `swarm up` and the nodes do (click's default was "Aborted!" and status 1)."""
    from click.testing import CliRunner

    import evaluation.analyze as an
    from swarm_cli.swarm_commands import analyze as command

    path = tmp_path / "r.mcap"
    rec, feed = _recording(path)
    feed(K.clock, clock_of(0, "start"))
    rec.stop()

    def interrupted(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(an, "analyze", interrupted)
    r = CliRunner().invoke(command, [str(path)])
    assert r.exit_code == 130 and "interrupted" in r.output and path.stat().st_size > 0, r.output


def test_reading_a_long_recording_reports_its_progress(tmp_path, monkeypatch, capsys):
    """read_recording calls ``progress`` every PROGRESS_EVERY messages with the bytes read so far,
    rising to at most the file's size, on both ways of reading (by the summary's chunk index, and
    record by record for a file cut short); swarm analyze's reporter prints it on standard error."""
    from recording_helpers import cut_file, small_chunks

    from evaluation import recording
    from swarm_cli.swarm_commands import reading_progress

    monkeypatch.setattr(recording, "PROGRESS_EVERY", 100)
    path = small_chunks(tmp_path)  # 300 leader states
    size = path.stat().st_size
    for p in (path, cut_file(path, tmp_path / "cut.mcap", size - 100)):
        calls: list[tuple] = []
        rec = read_recording(p, lambda *a: calls.append(a))  # noqa: B023 - used at once
        n = sum(len(t.messages) for t in rec.topics.values())
        assert len(calls) == n // 100 and n >= 200, (p, n, calls)
        done = [c[1] for c in calls]
        assert all(c[0] == p and c[2] == p.stat().st_size for c in calls)
        assert done == sorted(done) and 0 < done[0] and done[-1] <= p.stat().st_size
    say = reading_progress(first_after=0.0, every=0.0)
    say(path, 1_500_000, 3_000_000)
    assert f"reading {path.name}: 1.5 of 3.0 MB (50%)" in capsys.readouterr().err
    quiet = reading_progress()  # nothing before its first 2 s
    quiet(path, 1, 2)
    assert capsys.readouterr().err == ""
    # swarm analyze gives its reporter to the reading: the lines go to standard error, the JSON
    # stays alone on standard output
    from click.testing import CliRunner

    import swarm_cli.swarm_commands as sc

    monkeypatch.setattr(sc, "reading_progress", lambda: reading_progress(first_after=0.0, every=0.0))
    r = CliRunner().invoke(sc.analyze, [str(path), "--json"])
    assert r.exit_code == 0, r.output
    assert r.stderr.count(f"reading {path.name}: ") == 3 and json.loads(r.stdout)["messages"] == 300


def test_a_follower_that_left_and_came_back_is_said_to_be_back(tmp_path):
    """f1 leaves during tick 10 of episode 0 and comes back (restarted) for episode 1, from its
    tick 0, where two of its acks arrive swapped: its leaving is listed with where it is back,
    nothing is counted missing, and the swap is counted out of order (once, the counter of
    which ``back`` must not be taken for)."""
    path = tmp_path / "back.mcap"
    rec, feed = _recording(path)
    for e in (0, 1):
        feed(K.clock, clock_of(e, "start"))
        for k in range(31):
            now = feed(K.leader_state, encode("leader_state", RUN, **leader_fields(k, e)))
            if e == 1 or k <= 10:
                tick = {(1, 3): 4, (1, 4): 3}.get((e, k), k)
                now = feed(K.ack("f1"), encode("ack", RUN, node="f1", episode=e, tick=tick, followers=1, learning=1))
            if (e, k) == (0, 10):
                rec.feed_liveliness(K.alive("follower", "f1"), "delete", now + 1)
        feed(K.clock, clock_of(e, "end"))
    rec.stop()
    res = analyze(path)
    g1 = res["gaps"][K.ack("f1")]
    assert g1["missing_ticks"] == 0 and g1["left"] == [{"episode": 0, "after": 10, "back": {"episode": 1, "tick": 0}}]
    assert g1["out_of_order"] == 1 and g1["duplicates"] == 0
    report = format_report(res)
    assert "when its node left (not counted missing); back in episode 1 at tick 0" in report
    assert f"{K.ack('f1')}: 0 duplicate and 1 out-of-order ticks" in report
