"""A swarm of real, separate processes (leader, followers, planner, evaluator, recorder) learns
over Zenoh into one shared-memory table; the recording holds every topic; shutdown is clean."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import procs_of

from evaluation.analyze import analyze

EPISODES, STEPS, FOLLOWERS, COUNT = 6, 30, 3, 100


@pytest.fixture(scope="module")
def swarm_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("swarm")
    run = f"t{os.getpid()}"
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", str(EPISODES), "--followers", str(FOLLOWERS),
           "--count", str(COUNT), "--planner-agents", "20000", "--run", run, "--out", str(out), "--json"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    return run, summary, res


def test_swarm_learns(swarm_run):
    _, summary, _ = swarm_run
    curve = summary["curve"]
    assert [p["episode"] for p in curve] == list(range(EPISODES + 1))
    # the all-zero table flies "hold" everywhere: the evaluator measures it before any learning
    assert curve[0]["gamma_ave"] == pytest.approx(217.98, abs=0.01)
    # measured 218 -> about 165 (24 %) with these settings; σ/√1000 ≈ 6, so 15 % is > 5 standard errors
    assert curve[-1]["gamma_ave"] < 0.85 * curve[0]["gamma_ave"]


def test_the_final_point_is_the_gamma_of_the_table_the_run_leaves(swarm_run, tmp_path):
    """The evaluator flies the final table once the followers and the planner have left (a pass
    may still be running at 'done'): its last point is Γ of final_q.npz, exactly; summary.json is
    strict JSON."""
    from evaluation.evalset import make_evalset
    from evaluation.gamma import Evaluator
    from swarm.params import M1
    from swarm_cli.storage import load_q

    run, summary, _ = swarm_run
    assert summary["node_summaries"]["evaluator"]["settled"] is True
    q, _ = load_q(Path(summary["final_table"]))
    g = Evaluator.build(M1, evalset=make_evalset(n=1000)).gamma_q(q)
    assert summary["curve"][-1]["gamma_ave"] == float(g.mean())
    assert summary["curve"][-1]["sigma"] == float(g.std(ddof=1))

    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token}")

    text = (Path(summary["final_table"]).parent / "summary.json").read_text()
    assert json.loads(text, parse_constant=refuse)["run"] == run


def test_the_learning_curve_is_plotted_into_the_run_folder(swarm_run):
    run, summary, res = swarm_run
    png = Path(summary["plots"]["learning_curve"])
    assert png.name == "learning_curve.png" and png.parent.name == run
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert f"learning-curve plot: {png}" in res.stderr  # with --json the report goes to stderr


def test_message_counts_are_what_the_run_implies(swarm_run):
    run, summary, _ = swarm_run
    rec = analyze(summary["recording"])
    topics = rec["topics"]
    base = f"flock/{run}"
    assert topics[f"{base}/leader/state"]["count"] == EPISODES * (STEPS + 1)
    assert topics[f"{base}/leader/transition"]["count"] == EPISODES * STEPS
    assert topics[f"{base}/clock"]["count"] == 2 * EPISODES + 1
    assert topics[f"{base}/eval/gamma"]["count"] == EPISODES + 1
    nodes = summary["node_summaries"]
    for i in range(FOLLOWERS):
        name = f"follower-{i}"
        assert topics[f"{base}/follower/{name}/ack"]["count"] == EPISODES * (STEPS + 1)
        # one transition per flown step and UAV; every TD update follows a flown step
        n_tr = topics[f"{base}/follower/{name}/transition"]["count"]
        assert nodes[name]["updates"] <= n_tr <= EPISODES * STEPS * COUNT
        assert nodes[name]["rejected"] == 0
    # every episode is in the recording, from 0 to the clock's 'done'
    cov = rec["episodes"]
    assert (cov["first"], cov["last"], cov["missing"], cov["run_episodes"]) == (0, EPISODES - 1, [], EPISODES)
    assert cov["done"] and not cov["begins_late"] and not cov["ends_early"]
    assert not cov["stopped_early"] and cov["stopped_after"] == EPISODES and cov["cut"] == []
    # every tick stream is complete: no missing ticks on the lossless loopback
    for key, gap in rec["gaps"].items():
        assert gap.get("missing_ticks", 0) == 0, key
    planner = nodes["planner"]
    assert planner["passes"] >= 1 and planner["planner_updates"] > 0 and planner["model_samples"] > 0


def test_recording_holds_every_topic_and_replays_the_live_curve(swarm_run):
    run, summary, _ = swarm_run
    rec = analyze(summary["recording"])
    assert not rec["truncated"]
    base = f"flock/{run}"
    expected = {f"{base}/leader/state", f"{base}/leader/transition", f"{base}/clock", f"{base}/eval/gamma"}
    expected |= {f"{base}/status/{n}" for n in ("leader", "planner", "evaluator", "recorder")}
    for i in range(FOLLOWERS):
        expected |= {f"{base}/follower/follower-{i}/{t}" for t in ("state", "transition", "ack")}
    assert expected <= set(rec["topics"])
    # Replay: the recorded Γ series is exactly what the evaluator published live
    live = [(p["episode"], p["gamma_ave"], p["sigma"]) for p in summary["curve"]]
    replay = [(p["episode"], p["gamma_ave"], p["sigma"]) for p in rec["gamma"]]
    assert replay == live


def test_a_follower_state_is_the_state_its_z_was_built_from(swarm_run):
    """follower_state at tick k: x, y, ψ, roll are where the UAV was at tick k (the start of the
    transition of that tick), and z1, z2 follow from them and the leader's broadcast of tick k."""
    import math

    from evaluation.recording import read_recording

    run, summary, _ = swarm_run
    rec = read_recording(summary["recording"])
    lead = {(m["episode"], m["tick"]): m for td in rec.topics.values() if td.schema == "leader_state"
            for _, m in td.messages}
    trans = {(m["node"], m["follower"], m["episode"], m["tick"]): m for td in rec.topics.values()
             if td.schema == "transition" for _, m in td.messages if m["agent"] == "follower"}
    checked = last_ticks = 0
    for td in rec.topics.values():
        if td.schema != "follower_state":
            continue
        for _, m in td.messages:
            lm = lead[(m["episode"], m["tick"])]
            dx, dy = m["x"] - lm["x"], m["y"] - lm["y"]
            c, s = math.cos(lm["psi"]), math.sin(lm["psi"])
            assert m["z1"] == pytest.approx(c * dx + s * dy, abs=1e-9)
            assert m["z2"] == pytest.approx(-s * dx + c * dy, abs=1e-9)
            t = trans.get((m["node"], m["follower"], m["episode"], m["tick"]))
            if t is not None:
                assert (m["x"], m["y"], m["roll"]) == (t["x"], t["y"], t["roll"])
                checked += 1
            else:
                assert m["tick"] == STEPS  # the one tick without a step
                last_ticks += 1
    assert checked > 1000 and last_ticks > 0


def test_shutdown_is_clean(swarm_run):
    run, summary, _ = swarm_run
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    assert set(summary["pids"]) == {"leader", "recorder", "evaluator", "planner",
                                    *(f"follower-{i}" for i in range(FOLLOWERS))}
    assert procs_of(run) == []
    assert not Path(f"/dev/shm/flocking-{run}").exists()
    assert not [p for p in os.listdir("/dev/shm") if run in p]


def test_swarm_up_warns_of_a_planner_that_made_no_pass():
    """A Dyna run whose planner planned nothing learned as Q-flocking: the summary says so; a
    planner that made passes, a run without one, and a planner that left no summary are not flagged."""
    from swarm_cli.swarm_up import UpConfig, run_warnings

    cfg = UpConfig()
    assert "no planning pass" in run_warnings(cfg, {"planner": {"passes": 0, "model_samples": 378}})[0]
    assert run_warnings(cfg, {"planner": {"passes": 4}}) == []
    assert run_warnings(UpConfig(planner_agents=0, planner=False), {"planner": {"passes": 0}}) == []
    assert run_warnings(cfg, {"planner": None}) == []
    # a leader that flew on without followers (--rejoin-timeout ran out) is said too
    (w,) = run_warnings(cfg, {"planner": {"passes": 4}, "leader": {"episodes_alone_from": 37}})
    assert w.startswith("the leader flew on without followers from episode 37")
    assert run_warnings(cfg, {"planner": {"passes": 4}, "leader": {"episodes_alone_from": None}}) == []
