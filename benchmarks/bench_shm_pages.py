"""What the shared-memory table costs the planner: the in-process planner (``Trainer._plan``) on
its private table (NumPy memory, in 2-MB transparent huge pages where the kernel gives them),
against the same planner on two copies of that table in ``/dev/shm`` (the emulator's
:class:`shared.qtable.SharedQTable`): one as the nodes make it (put in 2-MB pages with
``MADV_COLLAPSE`` where the kernel allows, whatever ``/dev/shm``'s ``huge=`` mount option), and
one made with ``huge_pages=False`` (4-kB pages unless the mount says otherwise). The three are
alternated pass by pass in one process, from the same table and the same random streams; the run
says how much of each shared copy is mapped in 2-MB pages.

    python benchmarks/bench_shm_pages.py [--threads 2] [--agents 400000] [--passes 6]

Prints each pass's rates, the medians and each shared copy's ratio to the private table; ends with
one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from shared.qtable import SharedQTable  # noqa: E402
from swarm.params import M1  # noqa: E402
from swarm.trainer import EpisodeReport, LearnerConfig, Trainer, set_threads  # noqa: E402


def _anon_huge_kb() -> int:
    """kB of this process's private memory in 2-MB pages."""
    with open("/proc/self/smaps_rollup") as f:
        rows = dict(line.split(":", 1) for line in f if ":" in line)
    return int(rows.get("AnonHugePages", "0 kB").split()[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=2, help="numba threads of the planner")
    ap.add_argument("--agents", type=int, default=400_000, help="planner followers per timed pass")
    ap.add_argument("--passes", type=int, default=6, help="timed passes on each table, alternated")
    ap.add_argument("--warmup", type=int, default=5, help="Dyna episodes before measuring (a realistic table)")
    a = ap.parse_args()
    set_threads(a.threads)
    cfg = LearnerConfig(algorithm="dyna", followers=5, planner_agents=20_000, episodes=a.warmup + 100)
    tr = Trainer(M1, cfg)
    for _ in range(a.warmup):
        tr.run_episode()
    snapshot, ep0 = tr.q.copy(), tr.episode
    tables = {"shared": SharedQTable.create(f"flocking-bench-pages-{os.getpid()}", "benchpages", init=snapshot),
              "shared-4k": SharedQTable.create(f"flocking-bench-pages4k-{os.getpid()}", "benchpages", init=snapshot,
                                               huge_pages=False)}
    try:
        arms = {"private": (tr, tr.q)}
        for name, table in tables.items():
            trainer = Trainer(M1, cfg, q=table.q)
            trainer.model_f, trainer.model_l = tr.model_f, tr.model_l  # the same internal models
            arms[name] = (trainer, table.q)

        def one_pass(trainer: Trainer, q) -> float:
            q[...] = snapshot
            trainer.episode = ep0
            trainer.cfg = trainer.cfg.with_(planner_agents=a.agents, planner_budget=1e9)
            rep = EpisodeReport(trainer.episode, 0, 0.0)
            trainer._plan(rep)
            return rep.planner_updates / rep.planner_seconds

        for trainer, q in arms.values():  # compile, and touch every page of every table
            one_pass(trainer, q)
        rates: dict[str, list[float]] = {name: [] for name in arms}
        for i in range(a.passes):
            for name, (trainer, q) in arms.items():
                rates[name].append(one_pass(trainer, q))
            print(f"pass {i + 1}: " + ", ".join(f"{name} {rates[name][-1] / 1e6:6.2f}" for name in arms)
                  + " M updates/s", flush=True)
        huge = {name: table.huge_kb() for name, table in tables.items()}
        ratios = {name: [s / p for s, p in zip(rates[name], rates["private"], strict=True)] for name in tables}
        med = {k: statistics.median(v) for k, v in rates.items()}
        print(f"threads {a.threads}, {a.agents:,} planner followers a pass; in 2-MB pages: private memory "
              f"{_anon_huge_kb():,} kB, " + ", ".join(f"{name} {kb:,} kB" for name, kb in huge.items())
              + f" of {snapshot.nbytes // 1024:,}")
        print("median: " + ", ".join(f"{k} {v / 1e6:.2f}" for k, v in med.items()) + " M updates/s")
        for name, r in ratios.items():
            print(f"{name} / private per pass: median {statistics.median(r):.3f} ({min(r):.3f}-{max(r):.3f})")
        print(json.dumps({"threads": a.threads, "agents": a.agents, "rates": rates, "ratios": ratios,
                          "median_ratio": {k: statistics.median(v) for k, v in ratios.items()}, "huge_kb": huge}))
    finally:
        for table in tables.values():
            table.close()
            table.unlink()


if __name__ == "__main__":
    main()
