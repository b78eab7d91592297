"""Instructions and cycles per planner step: is the planner kernel short of instructions per
cycle, or does it simply execute too many instructions?

Three measurements of one planner call (swarm.episode.follower_episodes on the learned model,
one thread, the steps that planner followers really fly after a few training episodes):

- **instructions per step**, counted by valgrind's callgrind, which counts instructions
  exactly whatever else the machine is doing: two runs of this script that differ only in the
  number of planner followers flown; the difference of their totals over the difference of
  their steps cancels everything else (imports, training, compilation);
- **ns per step**, timed natively (median of ``--rounds``);
- **the clock**, from a chain of dependent 64-bit multiplications (3 cycles each on x86-64),
  so that ns become cycles, and instructions over cycles is the instructions per cycle (IPC).

valgrind's virtual CPU has no AVX-512, and numba compiles for the CPU it sees; so every run
here (counted and timed) compiles the kernels for one target, ``--cpu`` (default haswell:
AVX2 and FMA), in a cache directory of its own, and the IPC is of the code that was counted.
The native timing for the machine's own target is printed beside it. Ends with one JSON line.

    python benchmarks/planner_instructions.py [--followers 20000] [--rounds 5] [--cpu haswell]

Needs valgrind (Debian's package); the counted runs take a few minutes (the first compiles the
kernels under valgrind).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numba as nb
import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from swarm.params import M1  # noqa: E402
from swarm.trainer import PLANNER, PLANNER_LEADER, LearnerConfig, Trainer, set_threads  # noqa: E402


@nb.njit(cache=False)
def _mul_chain(n, x):
    """n dependent multiplications by an odd 64-bit constant (no LEA form exists), with an xor."""
    for i in range(n):
        x = (x * np.uint64(0x9E3779B97F4A7C15)) ^ np.uint64(i)
    return x


def clock_ghz(n: int = 200_000_000) -> float:
    """Cycles per ns of this core: imul (3 cycles) plus xor (1) per iteration of a dependent chain."""
    _mul_chain(10, np.uint64(1))
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        _mul_chain(n, np.uint64(1))
        best = min(best, time.perf_counter() - t)
    return 4 * n / best / 1e9


def trained(warmup: int) -> Trainer:
    cfg = LearnerConfig(algorithm="dyna", alpha="var", followers=5, planner_agents=2_000, episodes=warmup + 100)
    tr = Trainer(M1, cfg)
    for _ in range(warmup):
        tr.run_episode()
    set_threads(1)
    tr.episode = 1000
    return tr


def fly(tr: Trainer, n: int) -> float:
    """One planner call of n followers on the trained table; returns the steps flown."""
    leader = tr._fly_leader(PLANNER_LEADER, use_model=True)
    return float(tr._fly_followers(PLANNER, leader, 0, n, True, tr._no_record)[:, 1].sum())


def child(n: int, warmup: int) -> None:
    """What each counted run does: train, fly 1,000 followers (so that every kernel is loaded),
    then n more; prints the steps of the n."""
    tr = trained(warmup)
    fly(tr, 1_000)
    print(json.dumps({"steps": fly(tr, n) if n else 0.0}))


def counted(n: int, warmup: int, env: dict) -> tuple[int, float]:
    """(instructions, steps) of one run of :func:`child` under callgrind."""
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "callgrind.out")
        p = subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", sys.executable,
                            os.path.abspath(__file__), "--child", str(n), "--warmup", str(warmup)],
                           env=env, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"the counted run failed (status {p.returncode}):\n{p.stderr[-2000:]}")
        m = re.search(r"Collected : (\d+)", p.stderr)
        if m is None:
            raise SystemExit("callgrind printed no instruction total:\n" + p.stderr[-2000:])
        steps = json.loads(p.stdout.strip().splitlines()[-1])["steps"]
        return int(m.group(1)), steps


def timed(n: int, warmup: int, rounds: int, env: dict) -> float:
    """Median ns per step of the planner call, natively, in a fresh process with ``env``."""
    p = subprocess.run([sys.executable, os.path.abspath(__file__), "--time", str(n), "--warmup", str(warmup),
                        "--rounds", str(rounds)], env=env, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"the timed run failed (status {p.returncode}):\n{p.stderr[-2000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])["ns_per_step"]


def time_child(n: int, warmup: int, rounds: int) -> None:
    tr = trained(warmup)
    snapshot = tr.q.copy()
    fly(tr, 1_000)
    per = []
    for _ in range(rounds):
        tr.q[...] = snapshot
        c0 = time.process_time()
        steps = fly(tr, n)
        per.append((time.process_time() - c0) / steps * 1e9)
    print(json.dumps({"ns_per_step": statistics.median(per), "rounds": per}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=20_000, help="planner followers of the smaller counted run "
                    "(the larger flies three times as many)")
    ap.add_argument("--timed-followers", type=int, default=200_000, help="planner followers per timed call")
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds (median)")
    ap.add_argument("--warmup", type=int, default=2, help="Dyna episodes before measuring")
    ap.add_argument("--cpu", default="haswell", help="numba's target CPU for the counted and timed runs")
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--time", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        return child(args.child, args.warmup)
    if args.time is not None:
        return time_child(args.time, args.warmup, args.rounds)
    if shutil.which("valgrind") is None:
        raise SystemExit("valgrind is not installed (apt-get install valgrind)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, NUMBA_CPU_NAME=args.cpu, NUMBA_NUM_THREADS="1")
        print(f"compiling the kernels for {args.cpu} under valgrind (a few minutes) ...", file=sys.stderr)
        counted(0, args.warmup, env)
        n1, n2 = args.followers, 3 * args.followers
        i1, s1 = counted(n1, args.warmup, env)
        i2, s2 = counted(n2, args.warmup, env)
        instr = (i2 - i1) / (s2 - s1)
        ns_target = timed(args.timed_followers, args.warmup, args.rounds, env)
    ns_host = timed(args.timed_followers, args.warmup, args.rounds, dict(os.environ, NUMBA_NUM_THREADS="1"))
    ghz = clock_ghz()
    cycles = ns_target * ghz
    print(f"instructions per planner step ({args.cpu} code, callgrind, {s2 - s1:,.0f} steps): {instr:6.0f}")
    print(f"time per step, {args.cpu} code: {ns_target:6.1f} ns; the host's own target: {ns_host:6.1f} ns")
    print(f"clock (dependent multiplications): {ghz:4.2f} GHz -> {cycles:5.0f} cycles per step, "
          f"{instr / cycles:4.2f} instructions per cycle")
    print(f"the 20 M steps/s target is 50 ns = {50 * ghz:4.0f} cycles: at this IPC, "
          f"{50 * ghz * instr / cycles:4.0f} instructions per step")
    print(json.dumps({"instructions_per_step": instr, "ns_per_step": ns_target, "ns_per_step_host": ns_host,
                      "ghz": ghz, "cycles_per_step": cycles, "ipc": instr / cycles, "cpu": args.cpu,
                      "counted_steps": [s1, s2], "counted_instructions": [i1, i2]}))


if __name__ == "__main__":
    main()
