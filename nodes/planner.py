"""The planner: learns the internal models (3.19)–(3.22) from the transition stream and plans
(3.23)–(3.25) into the shared table, concurrently with on-line learning (future work 3).

``--mode episode`` plans N_p simulated followers after each on-line episode ends, within a
wall-clock budget, as Algorithm 2 does but in its own process; ``--mode continuous`` plans
chunk after chunk for as long as the run lasts.

A planner restarted in the middle of a run (after a crash) attaches to the table and learns
its internal models afresh from the transitions it receives from then on: the models are not
checkpointed, the table is.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from swarm.params import model_by_name
from swarm.trainer import EpisodeReport, LearnerConfig, Trainer

from .common import Node, add_common, add_model_args
from .follower import attach_table

CONTINUOUS_STREAMS = 1 << 40
"""Random streams of the continuous passes: ``Trainer.episode`` = this + the pass's number, far
above any episode, so that no pass draws what an episode's pass or another pass draws."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p, "planner")
    add_model_args(p)
    p.add_argument("--table", required=True, help="Name of the shared Q-table.")
    p.add_argument("--agents", type=int, default=50_000, help="N_p, simulated followers per planning pass.")
    p.add_argument("--budget", type=float, default=25.0, help="Wall-clock budget of one planning pass [s].")
    p.add_argument("--mode", choices=["episode", "continuous"], default="episode",
                   help="Plan after every on-line episode, or continuously.")
    p.add_argument("--alpha", default="var", help="Learning rate: a number in (0, 1] or 'var' (3.18).")
    p.add_argument("--epsilon", type=float, default=0.1, help="ε of the simulated followers.")
    p.add_argument("--model-kind", choices=["mean", "samples"], default="mean", help="Internal model kind.")


def run_from_args(args: argparse.Namespace) -> int:
    model = model_by_name(args.model)
    cfg = LearnerConfig(algorithm="dyna", alpha=args.alpha, epsilon=args.epsilon, followers=5,
                        planner_agents=args.agents, planner_budget=args.budget, model_kind=args.model_kind,
                        episodes=args.episodes, steps=args.steps, seed=args.seed)
    node = Node(args, "planner")
    table = attach_table(args.table, args.run, 30.0)
    tr = Trainer(model, cfg, q=table.q)
    for key in (node.keys.leader_transition, node.keys.follower_transitions):
        node.subscribe(key, "transition")
    node.subscribe(node.keys.clock, "clock")
    tr.warm_up_planner()  # compile (or load) the planner's kernels before its first pass is timed
    node.ready()
    pending_f: list[list[float]] = []
    pending_l: list[list[float]] = []
    passes = followers = updates = samples = 0
    plan_seconds = 0.0
    planned: list[int] = []
    done = False
    want_plan = None
    last_end = -1  # the last on-line episode whose end has arrived

    def fold() -> None:
        nonlocal samples
        if pending_f:
            tr.model_f.learn(np.array(pending_f))
            samples += len(pending_f)
            pending_f.clear()
        if pending_l:
            tr.model_l.learn(np.array(pending_l))
            samples += len(pending_l)
            pending_l.clear()

    def take(item) -> None:
        nonlocal done, want_plan, last_end
        tag, m, _ = item
        if tag == "transition":
            row = [m["x"], m["y"], m["psi"], m["roll"], m["action"], m["x2"], m["y2"], m["psi2"], m["end_roll"]]
            (pending_l if m["agent"] == "leader" else pending_f).append(row)
        elif tag == "clock":
            if m["phase"] == "done":
                done = True
            elif m["phase"] == "end":
                want_plan = m["episode"]
                last_end = max(last_end, m["episode"])

    while not node.stop.is_set() and not done:
        item = node.get(0.0 if args.mode == "continuous" else 0.2)
        while item is not None:
            take(item)
            item = node.get(0.0)
        fold()
        if done:
            for item in node.drain():  # the run's last transitions, if they come after its 'done'
                take(item)
            fold()
            break
        if args.mode == "episode" and want_plan is None:
            continue
        if tr.model_f.counts.sum() == 0:
            if want_plan is not None:  # nothing to plan from (e.g. just restarted): done with this episode
                node.counters["planned_episode"] = want_plan
                node.status("running")
            want_plan = None
            time.sleep(0.05)
            continue
        # a pass after an episode's end plans with that episode's random streams (as in process); one in
        # between (continuous mode) with streams of its own, never those of an episode or of another pass
        tr.episode = want_plan if want_plan is not None else CONTINUOUS_STREAMS + passes
        planned_episode = want_plan if want_plan is not None else last_end
        rep = EpisodeReport(tr.episode, 0, 0.0)
        tr._plan(rep)
        planned.append(planned_episode)
        passes += 1
        followers += rep.planner_followers
        updates += rep.planner_updates
        plan_seconds += rep.planner_seconds
        want_plan = None
        # item assignment: Counter.update would add to the previous values, not replace them
        report = {"passes": passes, "planner_followers": followers, "planner_updates": updates,
                  "planner_seconds": plan_seconds, "model_samples": samples,
                  "last_pass_followers": rep.planner_followers,
                  "last_pass_complete": float(rep.planner_complete), "planned_episode": planned_episode}
        for key, val in report.items():
            node.counters[key] = val
        node.status("running")
    table.close()
    rate = updates / plan_seconds if plan_seconds else 0.0
    node.close({"node": node.name, "role": "planner", "passes": passes, "planner_followers": followers,
                "planner_updates": updates, "planner_seconds": plan_seconds, "model_samples": samples,
                "updates_per_s": rate, "planned_episodes": planned})
    return 0
