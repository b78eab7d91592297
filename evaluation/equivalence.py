"""Does the emulated swarm learn as well as the in-process trainer with the same settings?

Runs Dyna-Q-flocking twice with the same seed: in process (`swarm.trainer.Trainer`) and as a
swarm of processes (`swarm up`: 5 follower processes, a planner, an evaluator). Both are
evaluated on the same controlled set at the start of every episode. Writes both learning
curves into one PNG and compares the final policies with the thesis's two-sample t-test and
the paired test. Ends with one JSON line.

    python -m evaluation.equivalence --episodes 60 --out results/equivalence
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from swarm.params import seed_arg

OUTPUTS = ("equivalence.json", "equivalence_tests.md", "equivalence_curves.png")
"""What a comparison writes into --out (beside the swarm's run folder)."""


def main(argv: list[str] | None = None) -> int:
    head, body = __doc__.split("\n\n")[:2]
    ap = argparse.ArgumentParser(description=f"{head} {body}".replace("\n", " "),
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--episodes", type=int, default=60, help="Episodes of each run.")
    ap.add_argument("--planner-agents", type=int, default=50_000, help="Planner agents per episode in both runs.")
    ap.add_argument("--followers", type=int, default=5, help="On-line followers: follower processes of the swarm.")
    ap.add_argument("--seed", type=seed_arg, default=0, help="Seed of both runs.")
    ap.add_argument("--out", type=Path, default=Path("results/equivalence"),
                    help="Folder for the curves (PNG), the tables and the runs.")
    ap.add_argument("--concurrent", action="store_true",
                    help="Let the swarm's planner run concurrently (it may skip episodes) instead of in "
                         "Algorithm 2's order (each episode planned before the next starts).")
    ap.add_argument("--force", action="store_true", help="Replace the results of an earlier comparison in --out.")
    a = ap.parse_args(argv)
    a.plan_barrier = not a.concurrent
    if a.episodes < 1 or a.planner_agents < 0 or a.followers < 1:
        ap.error("--episodes and --followers must be >= 1, --planner-agents >= 0")
    if a.out.exists() and not a.out.is_dir():
        ap.error(f"--out {a.out} is a file, not a folder")
    earlier = [a.out / n for n in OUTPUTS if (a.out / n).exists()]
    if earlier and not a.force:
        ap.error(f"{a.out} holds the results of an earlier comparison ({', '.join(p.name for p in earlier)}): "
                 "give another --out, or --force to replace them")
    a.out.mkdir(parents=True, exist_ok=True)

    from evaluation import plots
    from evaluation.gamma import Evaluator
    from evaluation.stats import format_markdown, paired_rows, two_sample_rows
    from swarm.params import M1
    from swarm.trainer import LearnerConfig, Trainer
    from swarm_cli.storage import load_q

    ev = Evaluator.build(M1)
    cfg = LearnerConfig(algorithm="dyna", alpha="var", followers=a.followers, planner_agents=a.planner_agents,
                        episodes=a.episodes, seed=a.seed)
    t0 = time.perf_counter()
    tr = Trainer(M1, cfg, bank=ev.bank)

    def evaluate(q):
        g = ev.gamma_q(q)
        return float(g.mean()), float(g.std(ddof=1))

    curve_in = tr.run(evaluate)
    t_in = time.perf_counter() - t0
    g_in = ev.gamma_q(tr.q)
    print(f"in process: Γ_Ave {g_in.mean():.3f} after {a.episodes} episodes, {t_in:.0f} s", file=sys.stderr)

    run = f"eq{os.getpid()}"
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--episodes", str(a.episodes), "--followers",
           str(a.followers), "--planner-agents", str(a.planner_agents), "--seed", str(a.seed), "--run", run,
           "--out", str(a.out), "--json", *(["--plan-barrier"] if a.plan_barrier else [])]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=7200)
    t_sw = time.perf_counter() - t0
    if res.returncode != 0:
        raise SystemExit(res.stderr[-3000:])
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    q_sw, _ = load_q(Path(summary["final_table"]))
    g_sw = ev.gamma_q(q_sw)
    print(f"swarm: Γ_Ave {g_sw.mean():.3f} after {a.episodes} episodes, {t_sw:.0f} s", file=sys.stderr)

    curve_sw = summary["curve"]
    fig = plots.learning_curve_figure(
        {"in-process trainer": (np.array([p["episode"] for p in curve_in]),
                                np.array([p["gamma_ave"] for p in curve_in])),
         "emulated swarm (processes over Zenoh)": (np.array([p["episode"] for p in curve_sw]),
                                                   np.array([p["gamma_ave"] for p in curve_sw]))},
        a.out / "equivalence_curves.png",
        title=f"Dyna-Q-flocking, {a.followers} on-line followers, {a.planner_agents:,} planner agents")
    rows = [*two_sample_rows("swarm vs in-process", g_sw, g_in), *paired_rows("swarm vs in-process", g_sw, g_in)]
    md = format_markdown(rows)
    (a.out / "equivalence_tests.md").write_text(md)
    print(md, file=sys.stderr)
    out = {"episodes": a.episodes, "in_process": {"gamma_ave": float(g_in.mean()), "sigma": float(g_in.std(ddof=1)),
                                                  "seconds": t_in, "curve": curve_in},
           "swarm": {"gamma_ave": float(g_sw.mean()), "sigma": float(g_sw.std(ddof=1)), "seconds": t_sw,
                     "curve": curve_sw, "run": run},
           "tests": [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.to_dict().items()}
                     for r in rows],
           "figure": str(fig)}
    (a.out / "equivalence.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
