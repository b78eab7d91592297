"""The evaluator: at the start of every ``--stride``-th episode it snapshots the greedy policy
of the shared table, flies it over the controlled set, and publishes Γ_Ave and σ (the
learning curve). At the end (the clock's ``done``) it waits for the followers and the planner
to leave, so that it evaluates the table they leave (the launcher's ``final_q.npz``), and, given
``--baseline``, compares it with the thesis's t-tests."""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from evaluation.evalset import make_evalset
from evaluation.gamma import Evaluator
from shared import strict_json
from swarm.params import model_by_name

from .common import Node, add_attach_timeout, add_common, check_attach_timeout
from .follower import attach_table


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p, "evaluator")
    p.add_argument("--model", default="M1", help="Model preset the policies are flown in.")
    p.add_argument("--table", required=True, help="Name of the shared Q-table.")
    add_attach_timeout(p)
    p.add_argument("--stride", type=int, default=1, help="Evaluate every STRIDE episodes.")
    p.add_argument("--baseline", default=None, help="Policy to compare the final table with, e.g. qdp_M1.npz:6.")
    p.add_argument("--trajectories", type=int, default=1000, help="Trajectories of the controlled set.")
    p.add_argument("--settle-timeout", type=float, default=120.0,
                   help="At the run's end, the longest wait [s] for the nodes that write into the table (followers, "
                        "planner) to leave before the final table is evaluated: a planner may be in the middle of a "
                        "pass when the leader says 'done'.")


def run_from_args(args: argparse.Namespace) -> int:
    if args.stride < 1:
        raise ValueError(f"--stride must be >= 1, got {args.stride}")
    if args.trajectories < 2:
        raise ValueError(f"--trajectories must be >= 2 (σ needs two), got {args.trajectories}")
    if not args.settle_timeout >= 0:
        raise ValueError(f"--settle-timeout must be >= 0, got {args.settle_timeout}")
    check_attach_timeout(args)
    model = model_by_name(args.model)
    node = Node(args, "evaluator")
    table = attach_table(args.table, args.run, args.attach_timeout, writer=False, node=node)
    ev = Evaluator.build(model, evalset=make_evalset(n=args.trajectories))
    base = None
    if args.baseline:
        from swarm_cli.storage import load_policy

        base = load_policy(args.baseline)
    node.subscribe(node.keys.clock, "clock")
    writers = {role: node.watch_alive(role) for role in ("follower", "planner")}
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
        # the learning curve as it grows, for a node run in a terminal of its own (`swarm up` logs it)
        print(f"[{node.name}] episode {episode}: Γ_Ave {point['gamma_ave']:.3f} (σ {point['sigma']:.3f})",
              file=sys.stderr, flush=True)
        node.counters["evaluations"] += 1
        node.status("running")
        return g

    def settle() -> bool:
        """Wait until no follower or planner is alive (their liveliness tokens go as they close, or
        as they crash), at most --settle-timeout s: the final table is the one they leave."""
        t_end = time.monotonic() + args.settle_timeout
        while any(writers.values()) and time.monotonic() < t_end and not node.stop.is_set():
            node.get(0.05)
        # set.copy() runs under the GIL in one piece: the liveliness callbacks may change the sets meanwhile
        left = sorted(n for alive in writers.values() for n in alive.copy())
        if left:
            print(f"[{node.name}] the final table is evaluated while {', '.join(left)} may still write into it "
                  f"(--settle-timeout {args.settle_timeout:g} s)", file=sys.stderr)
        node.counters["settled"] = float(not left)
        return not left

    final = None
    settled = None
    while not node.stop.is_set():
        item = node.get(0.2)
        if item is None or item[0] != "clock":
            continue
        m = item[1]
        if m["phase"] == "start" and m["episode"] % args.stride == 0:
            evaluate(m["episode"])
        elif m["phase"] == "done":
            settled = settle()
            if curve and curve[-1]["episode"] == m["episode"]:
                # stopped in the middle of an episode whose start was evaluated: that point stays the
                # curve's last; the final table is flown for the t-tests only
                final = ev.gamma_q(snapshot())
            else:
                final = evaluate(m["episode"])
            break
    summary = {"node": node.name, "role": "evaluator", "curve": curve, "settled": settled}
    if final is not None and base is not None:
        from evaluation.stats import paired_rows, two_sample_rows

        g_base = ev.gamma(base.actions)
        summary["baseline"] = {"name": base.name, "gamma_ave": float(g_base.mean()),
                               "sigma": float(g_base.std(ddof=1))}
        summary["tests"] = [r.to_dict() for r in (*two_sample_rows("swarm", final, g_base),
                                                  *paired_rows("swarm", final, g_base))]
    table.close()
    node.close()
    print(strict_json.dumps(summary), flush=True)
    return 0
