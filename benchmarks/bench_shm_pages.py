"""What the shared-memory table costs the planner: the in-process planner (``Trainer._plan``) on
its private table (NumPy memory, in 2-MB transparent huge pages where the kernel gives them),
against the same planner on a copy of that table in ``/dev/shm`` (the emulator's
:class:`shared.qtable.SharedQTable`), alternated pass by pass in one process, from the same
table and the same random streams. ``/dev/shm`` is tmpfs, whose ``huge=`` mount option (default
``never``) decides whether the shared copy gets 2-MB pages; the run says which it got.

    python benchmarks/bench_shm_pages.py [--threads 2] [--agents 400000] [--passes 6]

Prints each pass's rate, the medians and the shared/private ratio; ends with one JSON line.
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


def _pages() -> dict[str, int]:
    """kB of this process's memory in 2-MB pages: shared (the table in /dev/shm) and private."""
    with open("/proc/self/smaps_rollup") as f:
        rows = dict(line.split(":", 1) for line in f if ":" in line)
    return {k: int(rows.get(k, "0 kB").split()[0]) for k in ("ShmemPmdMapped", "AnonHugePages")}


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
    table = SharedQTable.create(f"flocking-bench-pages-{os.getpid()}", "benchpages", init=snapshot)
    try:
        shared = Trainer(M1, cfg, q=table.q)
        shared.model_f, shared.model_l = tr.model_f, tr.model_l  # the same internal models

        def one_pass(trainer: Trainer, q) -> float:
            q[...] = snapshot
            trainer.episode = ep0
            trainer.cfg = trainer.cfg.with_(planner_agents=a.agents, planner_budget=1e9)
            rep = EpisodeReport(trainer.episode, 0, 0.0)
            trainer._plan(rep)
            return rep.planner_updates / rep.planner_seconds

        one_pass(tr, tr.q)  # compile, and touch every page of both tables
        one_pass(shared, table.q)
        rates: dict[str, list[float]] = {"private": [], "shared": []}
        for i in range(a.passes):
            for name, trainer, q in (("private", tr, tr.q), ("shared", shared, table.q)):
                rates[name].append(one_pass(trainer, q))
            print(f"pass {i + 1}: private {rates['private'][-1] / 1e6:6.2f} M updates/s, shared "
                  f"{rates['shared'][-1] / 1e6:6.2f} M/s -> {rates['shared'][-1] / rates['private'][-1]:.3f}",
                  flush=True)
        pages = _pages()
        ratios = [s / p for s, p in zip(rates["shared"], rates["private"], strict=True)]
        med = {k: statistics.median(v) for k, v in rates.items()}
        print(f"threads {a.threads}, {a.agents:,} planner followers a pass; in 2-MB pages: shared table "
              f"{pages['ShmemPmdMapped']:,} kB of {table.q.nbytes // 1024:,}, private memory "
              f"{pages['AnonHugePages']:,} kB")
        print(f"median: private {med['private'] / 1e6:.2f} M updates/s, shared {med['shared'] / 1e6:.2f} M/s; "
              f"shared / private per pass: median {statistics.median(ratios):.3f} "
              f"({min(ratios):.3f}-{max(ratios):.3f})")
        print(json.dumps({"threads": a.threads, "agents": a.agents, "rates": rates, "ratios": ratios,
                          "median_ratio": statistics.median(ratios), "pages_kb": pages}))
    finally:
        table.close()
        table.unlink()


if __name__ == "__main__":
    main()
