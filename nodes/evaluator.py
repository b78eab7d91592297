"""The evaluator: at the start of every ``--stride``-th episode it snapshots the greedy policy
of the shared table, flies it over the controlled set, and publishes Γ_Ave and σ (the
learning curve). At the end it evaluates the final table and, given ``--baseline``,
compares it with the thesis's t-tests."""

from __future__ import annotations

import argparse
import json

import numpy as np

from evaluation.evalset import make_evalset
from evaluation.gamma import Evaluator
from swarm.params import model_by_name

from .common import Node, add_common
from .follower import attach_table


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p, "evaluator")
    p.add_argument("--model", default="M1", help="Model preset the policies are flown in.")
    p.add_argument("--table", required=True, help="Name of the shared Q-table.")
    p.add_argument("--stride", type=int, default=1, help="Evaluate every STRIDE episodes.")
    p.add_argument("--baseline", default=None, help="Policy to compare the final table with, e.g. qdp_M1.npz:6.")
    p.add_argument("--trajectories", type=int, default=1000, help="Trajectories of the controlled set.")


def run_from_args(args: argparse.Namespace) -> int:
    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    if args.trajectories < 2:
        raise ValueError(f"--trajectories must be >= 2 (σ needs two), got {args.trajectories}")
    model = model_by_name(args.model)
    node = Node(args, "evaluator")
    table = attach_table(args.table, args.run, 30.0, writer=False)
    ev = Evaluator.build(model, evalset=make_evalset(n=args.trajectories))
    base = None
    if args.baseline:
        from swarm_cli.storage import load_policy

        base = load_policy(args.baseline)
    node.subscribe(node.keys.clock, "clock")
    node.ready()
    curve = []
    # the snapshot goes into one buffer, allocated once: a fresh 80-MB array at every evaluation
    # costs its page faults each time (21-366 ms against 12 ms for the copy alone, measured)
    snap = np.empty_like(table.q)

    def snapshot() -> np.ndarray:
        np.copyto(snap, table.q)  # a consistent copy; learners keep writing meanwhile
        return snap

    def evaluate(episode: int) -> np.ndarray:
        g = ev.gamma_q(snapshot())
        point = {"episode": episode, "gamma_ave": float(g.mean()), "sigma": float(g.std(ddof=1)), "n": int(g.size)}
        curve.append(point)
        node.put(node.keys.gamma, "gamma", node=node.name, **point)
        node.counters["evaluations"] += 1
        node.status("running")
        return g

    final = None
    while not node.stop.is_set():
        item = node.get(0.2)
        if item is None:
            continue
        m = item[1]
        if m["phase"] == "start" and m["episode"] % args.stride == 0:
            evaluate(m["episode"])
        elif m["phase"] == "done":
            if curve and curve[-1]["episode"] == m["episode"]:
                # stopped in the middle of an episode whose start was evaluated: that point stays the
                # curve's last; the final table is flown for the t-tests only
                final = ev.gamma_q(snapshot())
            else:
                final = evaluate(m["episode"])
            break
    summary = {"node": node.name, "role": "evaluator", "curve": curve}
    if final is not None and base is not None:
        from evaluation.stats import paired_rows, two_sample_rows

        g_base = ev.gamma(base.actions)
        summary["baseline"] = {"name": base.name, "gamma_ave": float(g_base.mean()),
                               "sigma": float(g_base.std(ddof=1))}
        summary["tests"] = [r.to_dict() for r in (*two_sample_rows("swarm", final, g_base),
                                                  *paired_rows("swarm", final, g_base))]
    table.close()
    node.close()
    print(json.dumps(summary, default=lambda o: None if o != o else o).replace("-Infinity", "null"), flush=True)
    return 0
