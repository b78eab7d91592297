"""Benchmark of the learner kernels: follower-steps per second of the on-line learner (true
stochastic dynamics) and of the planner (learned model), with one and two threads, beside two
baselines measured in the same run: the previous kernel (benchmarks/learners_v1.py, one
follower after the other) and the plain-Python reference. Ends with one JSON line.

    python benchmarks/bench_learners.py [--followers 50000] [--planner 200000] [--episodes 3]

Targets (issue 3, 2-core machine): on-line ≥ 5 M follower-steps/s per core; planner
≥ 20 M follower-steps/s per core (so that ≥ 5,000,000 planner followers fit in 25 s).
"Follower-steps" counts the steps actually flown (a follower that leaves X² stops).
The table is trained for a few episodes first, so that the followers fly a realistic mix.
Every kernel run of a batch starts from the same table and the same random keys, and the
kernels alternate batch by batch, so their ratio is measured under the same load. Rates are
given per wall-clock second and per CPU-second of this process (``cpu``): on a shared machine
the second is the less disturbed measure of the work a core does.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numba as nb
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import learners_v1  # noqa: E402
from swarm.params import M1  # noqa: E402
from swarm.trainer import EpisodeReport, LearnerConfig, Trainer, set_threads  # noqa: E402


def fly_v1(tr: Trainer, role: int, leader: np.ndarray, n: int, use_model: bool) -> np.ndarray:
    """The previous kernel with the trainer's arguments (what Trainer._fly_followers passed to it)."""
    c, m, co = tr.cfg, tr.model, tr.cost
    ku, kn = tr._keys(role)
    im = tr.model_f
    stats = np.zeros((n, 3))
    env = tr._env(use_model, im)
    learners_v1.follower_episodes(tr.flat, 0, n, ku, kn, c.steps, leader, *env[:-2], m.speed_mean, m.speed_sd,
                                  tr._eta_mean, m.eta_sd, tr.bank.trajectories, im.sub, im.counts, im.kind, co.b1,
                                  co.b2, co.beta, c.gamma, c.lam, c.epsilon, c.alpha_mode, c.alpha_static, c.rho,
                                  c.power, c.floor, c.trace_len, c.exit_update, *c.start_bounds, tr._no_record,
                                  stats)
    return stats


def fly_new(tr: Trainer, role: int, leader: np.ndarray, n: int, use_model: bool) -> np.ndarray:
    return tr._fly_followers(role, leader, 0, n, use_model, tr._no_record)


KERNELS = {"v1": fly_v1, "new": fly_new}


def measure(tr: Trainer, snapshot: np.ndarray, ep0: int, role: str, n: int, episodes: int) -> dict[str, dict]:
    """Wall and CPU seconds and flown follower-steps of ``episodes`` batches of n followers, per kernel."""
    out = {k: {"seconds": 0.0, "cpu_seconds": 0.0, "follower_steps": 0} for k in KERNELS}
    use_model = role == "planner"
    for e in range(episodes):
        for name, fly in KERNELS.items():
            tr.q[...] = snapshot
            tr.episode = ep0 + e
            leader = tr._fly_leader(4, use_model=True) if use_model else tr._fly_leader(1, use_model=False)
            t, c = time.perf_counter(), time.process_time()
            stats = fly(tr, 2 if use_model else 1, leader, n, use_model)
            out[name]["seconds"] += time.perf_counter() - t
            out[name]["cpu_seconds"] += time.process_time() - c
            out[name]["follower_steps"] += int(stats[:, 1].sum())
    for r in out.values():
        r["rate"] = r["follower_steps"] / r["seconds"]
        r["cpu_rate"] = r["follower_steps"] / r["cpu_seconds"]
    return out


def reference_rate(tr: Trainer, use_model: bool, n: int) -> float:
    """Follower-steps/s of the plain-Python reference of one follower's episode (swarm.episode_ref)."""
    from swarm.episode_ref import EnvRef, LearnRef, follower_episode_ref

    role = 2 if use_model else 1
    leader = tr._fly_leader(4 if use_model else 3, use_model=use_model)
    im = tr.model_f
    env = EnvRef(tr.model, tr.table, np.nan_to_num(tr.bank.end_roll), use_model, im.sub, im.counts, im.kind,
                 leader_table=tr.leader_table)
    learn = LearnRef.from_config(tr.cfg)
    ku, kn = tr._keys(role)
    q = tr.flat.copy()
    t = time.perf_counter()
    steps = 0
    for f in range(n):
        stats, _ = follower_episode_ref(q, f, int(ku), int(kn), leader, env, learn)
        steps += stats[1]
    return steps / (time.perf_counter() - t)


def plan_rate(tr: Trainer, snapshot: np.ndarray, ep0: int, n: int) -> dict:
    """Updates per second of Trainer._plan (the planner leader, then chunks of planner_chunk)."""
    tr.q[...] = snapshot
    tr.episode = ep0
    tr.cfg = tr.cfg.with_(planner_agents=n, planner_budget=1e9)
    rep = EpisodeReport(tr.episode, 0, 0.0)
    tr._plan(rep)
    return {"followers": rep.planner_followers, "updates": rep.planner_updates, "seconds": rep.planner_seconds,
            "updates_per_s": rep.planner_updates / rep.planner_seconds}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=50_000, help="on-line followers per timed batch")
    ap.add_argument("--planner", type=int, default=200_000, help="planner followers per timed batch")
    ap.add_argument("--episodes", type=int, default=3, help="timed batches per kernel and thread count")
    ap.add_argument("--warmup", type=int, default=5, help="training episodes before measuring")
    ap.add_argument("--interleave", type=int, default=LearnerConfig.interleave,
                    help="followers flown together per thread by the new kernel")
    args = ap.parse_args()
    cfg = LearnerConfig(algorithm="dyna", alpha="var", followers=5, planner_agents=20_000,
                        episodes=args.warmup + 100, interleave=args.interleave)
    tr = Trainer(M1, cfg)
    for _ in range(args.warmup):
        tr.run_episode()
    for fly in KERNELS.values():  # compile
        for use_model in (False, True):
            fly(tr, 2 if use_model else 1, tr._fly_leader(1, use_model), 10, use_model)
    snapshot, ep0 = tr.q.copy(), tr.episode
    res: dict[str, dict] = {"interleave": args.interleave}
    max_threads = nb.config.NUMBA_NUM_THREADS
    print(f"numba threads available: {max_threads}; new kernel interleaves {args.interleave} followers per thread")
    for role, n in (("online", args.followers), ("planner", args.planner)):
        for th in sorted({1, min(2, max_threads)}):
            set_threads(th)
            got = measure(tr, snapshot, ep0, role, n, args.episodes)
            for name, r in got.items():
                r.update(threads=th, rate_per_core=r["rate"] / th)
                res[f"{role}_{th}t" + ("" if name == "new" else f"_{name}")] = r
            new, old = got["new"], got["v1"]
            for name, r in (("previous", old), ("new", new)):
                print(f"{role:8s} {name:8s} {th} thread(s): {r['follower_steps']:>12,} follower-steps in "
                      f"{r['seconds']:7.3f} s = {r['rate'] / 1e6:6.2f} M/s ({r['rate'] / th / 1e6:5.2f} M/s per core;"
                      f" {r['cpu_rate'] / 1e6:5.2f} M per CPU-s)")
            ratio = new["rate"] / old["rate"]
            res[f"{role}_{th}t"]["speedup_vs_v1"] = ratio
            print(f"{role:8s} new / previous, {th} thread(s): {ratio:5.2f}x wall, "
                  f"{new['cpu_rate'] / old['cpu_rate']:5.2f}x per CPU-s")
    set_threads(max_threads)
    for role, use_model in (("online", False), ("planner", True)):
        tr.q[...] = snapshot
        ref = reference_rate(tr, use_model, 20)
        one = res[f"{role}_1t"]["rate"]
        res[f"{role}_reference"] = {"rate": ref, "kernel_1t_speedup": one / ref}
        print(f"{role:8s} plain-Python reference: {ref / 1e3:8.1f} k/s  -> new kernel (1 thread) {one / ref:7.0f}x")
    plan = plan_rate(tr, snapshot, ep0, args.planner)
    res["plan"] = plan
    print(f"Trainer._plan, {max_threads} thread(s), chunks of {tr.cfg.planner_chunk:,}: {plan['followers']:,} "
          f"followers, {plan['updates']:,} updates in {plan['seconds']:.3f} s = {plan['updates_per_s'] / 1e6:.2f} M/s")
    p2 = res[f"planner_{min(2, max_threads)}t"]["rate"]
    res["summary"] = {
        "online_per_core_M": res["online_1t"]["rate"] / 1e6,
        "planner_per_core_M": res["planner_1t"]["rate"] / 1e6,
        "online_per_cpu_s_M": res["online_1t"]["cpu_rate"] / 1e6,
        "planner_per_cpu_s_M": res["planner_1t"]["cpu_rate"] / 1e6,
        "online_target_met": res["online_1t"]["rate"] >= 5e6,
        "planner_target_met": res["planner_1t"]["rate"] >= 20e6,
        "planner_followers_in_25s": int(p2 * 25 / 30),
    }
    fit = res["summary"]["planner_followers_in_25s"]
    print(f"planner followers (30 steps) that fit in 25 s with all cores: {fit:,}")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
