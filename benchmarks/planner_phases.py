"""Where a planner step's time goes: the whole planner kernel (swarm.episode.follower_episodes
on the learned model, one thread), beside two of its parts timed alone on the same inputs in
the same run:

- ``sincos``: cos and sin of the follower's heading (what (3.23) rotates the sub-model by);
- ``geometry``: the rest of the model step and what follows it until the next table row is
  known: heading sector, sub-model lookup, rotation (3.23), heading wrap (3.24), end roll
  (3.25), the state relative to the leader, the cost g (3.7) and the row index of the new
  state, with the kernel's own helpers and in its order.

The inputs are the states and actions that planner followers really flew (the kernel's
``record``, after a few training episodes), grouped by tick with the leader of that tick.
``geometry`` recomputes the recorded successors and must give them bit for bit: the run stops
if it does not (:func:`check`), so the part timed is the kernel's arithmetic. Ends with one
JSON line.

    python benchmarks/planner_phases.py [--followers 200000] [--rounds 5]

Each round times the three one after the other; medians of the per-step CPU times are
reported, with each part's share of the whole kernel's step.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time

import numba as nb
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from swarm.cost import g as cost_g  # noqa: E402
from swarm.episode import sector_of, state_row  # noqa: E402
from swarm.grid import roll_index, wrap_angle  # noqa: E402
from swarm.params import M1  # noqa: E402
from swarm.trainer import PLANNER, PLANNER_LEADER, LearnerConfig, Trainer, set_threads  # noqa: E402


@nb.njit(cache=True)
def sincos(psi, out):
    """cos ψ + sin ψ of every input (both are used, as the kernel uses both)."""
    for i in range(psi.shape[0]):
        out[i] = math.cos(psi[i]) + math.sin(psi[i])
    return out


@nb.njit(cache=True)
def geometry(x, y, psi, p, a, k, leader, cl, sl, sub, b1, b2, beta, succ, rows, costs):
    """The kernel's arithmetic from the chosen action to the next row, per input (mean model):
    successor (x', y', ψ', roll index) into ``succ``, the row of the new state into ``rows``
    and g into ``costs``. ``cl``, ``sl``: cos and sin of the leader's headings, made once per
    call, as the kernel makes them."""
    for i in range(x.shape[0]):
        k1 = k[i] + 1
        lx, ly, lpsi = leader[k1, 0], leader[k1, 1], leader[k1, 2]
        c1 = cl[k1]
        s1 = sl[k1]
        pi, ai = p[i], a[i]
        sec = sector_of(psi[i])
        xm = sub[pi, ai, sec, 0, 0]
        ym = sub[pi, ai, sec, 0, 1]
        c = math.cos(psi[i])
        sn = math.sin(psi[i])
        x2 = x[i] + c * xm - sn * ym
        y2 = y[i] + sn * xm + c * ym
        psi2 = wrap_angle(psi[i] + sub[pi, ai, sec, 0, 2])
        p2 = roll_index(sub[pi, ai, sec, 0, 3])
        dx = x2 - lx
        dy = y2 - ly
        n1 = c1 * dx + s1 * dy
        n2 = -s1 * dx + c1 * dy
        n3 = wrap_angle(psi2 - lpsi)
        costs[i] = cost_g(n1, n2, n3, b1, b2, beta)
        rows[i] = state_row(n1, n2, n3, p2, int(leader[k1, 3]), int(leader[k1, 4]))
        succ[i, 0], succ[i, 1], succ[i, 2], succ[i, 3] = x2, y2, psi2, p2
    return rows


def flown_inputs(tr: Trainer, n: int) -> dict:
    """The steps that n planner followers flew (the kernel's record), with their tick and the
    planner leader's flight."""
    leader = tr._fly_leader(PLANNER_LEADER, use_model=True)
    rec = np.zeros((n, tr.cfg.steps, 9))
    tr._fly_followers(PLANNER, leader, 0, n, True, rec)
    ok = ~np.isnan(rec[:, :, 0])
    f, k = np.nonzero(ok)
    r = rec[f, k]
    return {"x": r[:, 0].copy(), "y": r[:, 1].copy(), "psi": r[:, 2].copy(), "p": r[:, 3].astype(np.int64),
            "a": r[:, 4].astype(np.int64), "k": k.astype(np.int64), "succ": r[:, 5:8].copy(), "leader": leader,
            "cl": np.cos(leader[:, 2]), "sl": np.sin(leader[:, 2])}


def geometry_args(inp: dict, tr: Trainer) -> tuple:
    return (inp["x"], inp["y"], inp["psi"], inp["p"], inp["a"], inp["k"], inp["leader"], inp["cl"], inp["sl"],
            tr.model_f.sub, tr.cost.b1, tr.cost.b2, tr.cost.beta)


def check(inp: dict, tr: Trainer) -> dict:
    """Run ``geometry`` on the inputs; raise if it does not give the recorded successors bit for
    bit (it would then not be timing the kernel's arithmetic). Returns its outputs."""
    n = inp["x"].shape[0]
    succ, rows, costs = np.empty((n, 4)), np.empty(n, np.int64), np.empty(n)
    geometry(*geometry_args(inp, tr), succ, rows, costs)
    if not np.array_equal(succ[:, :3], inp["succ"]):
        bad = int(np.count_nonzero((succ[:, :3] != inp["succ"]).any(axis=1)))
        raise AssertionError(f"geometry differs from the kernel's recorded successors in {bad} of {n} steps")
    return {"succ": succ, "rows": rows, "costs": costs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=200_000, help="planner followers per timed kernel call")
    ap.add_argument("--sample", type=int, default=50_000, help="followers whose flown steps are the parts' inputs")
    ap.add_argument("--rounds", type=int, default=5, help="timing rounds; medians are reported")
    ap.add_argument("--warmup", type=int, default=5, help="Dyna episodes before measuring")
    args = ap.parse_args()
    cfg = LearnerConfig(algorithm="dyna", alpha="var", followers=5, planner_agents=20_000,
                        episodes=args.warmup + 100)
    tr = Trainer(M1, cfg)
    for _ in range(args.warmup):
        tr.run_episode()
    set_threads(1)
    snapshot = tr.q.copy()
    inp = flown_inputs(tr, args.sample)
    n_in = inp["x"].shape[0]
    check(inp, tr)  # compiles, and proves the part is the kernel's arithmetic
    sc = np.empty(n_in)
    sincos(inp["psi"], sc)
    succ, rows, costs = np.empty((n_in, 4)), np.empty(n_in, np.int64), np.empty(n_in)
    gargs = geometry_args(inp, tr)
    times: dict[str, list[float]] = {"kernel": [], "sincos": [], "geometry": []}
    for rnd in range(args.rounds):
        tr.q[...] = snapshot
        tr.episode = 1000 + rnd
        leader = tr._fly_leader(PLANNER_LEADER, use_model=True)
        c0 = time.process_time()
        st = tr._fly_followers(PLANNER, leader, 0, args.followers, True, tr._no_record)
        times["kernel"].append((time.process_time() - c0) / st[:, 1].sum())
        c0 = time.process_time()
        for _ in range(5):
            sincos(inp["psi"], sc)
        times["sincos"].append((time.process_time() - c0) / (5 * n_in))
        c0 = time.process_time()
        for _ in range(5):
            geometry(*gargs, succ, rows, costs)
        times["geometry"].append((time.process_time() - c0) / (5 * n_in))
    med = {k: statistics.median(v) * 1e9 for k, v in times.items()}
    whole = med["kernel"]
    print(f"planner kernel, 1 thread: {whole:6.1f} ns per follower-step ({1e3 / whole:5.2f} M steps per CPU-s); "
          f"target 20 M/s = {1e3 / 20:.0f} ns")
    for part in ("sincos", "geometry"):
        print(f"  {part:9s} alone: {med[part]:6.1f} ns per step = {med[part] / whole:5.1%} of the kernel's step")
    rest = whole - med["geometry"]
    print(f"  the rest (ε-greedy, the TD update and trace, bookkeeping): {rest:6.1f} ns per step; with geometry "
          f"free the kernel would make {1e3 / rest:5.2f} M steps per CPU-s")
    print(f"  inputs: {n_in:,} flown steps of {args.sample:,} planner followers, {args.rounds} rounds (medians)")
    print(json.dumps({"ns_per_step": med, "shares": {k: med[k] / whole for k in ("sincos", "geometry")},
                      "rest_ns": rest, "inputs": n_in, "rounds": args.rounds,
                      "per_round_ns": {k: [t * 1e9 for t in v] for k, v in times.items()}}))


if __name__ == "__main__":
    main()
