"""How much F_DP(n) depends on the roll loop we chose (SPEC open point 1: the thesis gives no ω_n).

For each nominal ω_n asked for (its spread kept at a tenth of it, ζ unchanged), the roll bank is
built anew, QDP computes F_DP(1..N), and each is flown in M1 on the controlled set built on the
same bank. Prints a Markdown table of Γ_Ave and, for each ω_n other than the first, the paired
t-test of its F_DP(N) against the first's (same trajectories, same starts; the flights differ in
the bank's roll errors too, so this measures the whole effect of the choice). Ends with one JSON
line.

    python -m evaluation.roll_sensitivity --omega 8,6,10 --backups 6 --samples 10
"""

from __future__ import annotations

import argparse
import json
import time

from swarm.params import seed_arg


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--omega", default="8,6,10", help="Nominal ω_n values [rad/s], comma-separated; the first is "
                                                       "the reference of the t-tests (8 is the project's choice).")
    ap.add_argument("--backups", type=int, default=6, help="N: F_DP(1..N).")
    ap.add_argument("--samples", type=int, default=10, help="S: sampled successors per (state, action).")
    ap.add_argument("--seed", type=seed_arg, default=0, help="Seed of QDP's successor samples.")
    a = ap.parse_args(argv)
    try:
        omegas = [float(x) for x in a.omega.split(",")]
    except ValueError:
        ap.error(f"--omega: expected numbers, comma-separated, got {a.omega!r}")
    if not omegas or any(not 4.0 < w < 100.0 for w in omegas) or a.backups < 1 or a.samples < 1:
        ap.error("--omega values must lie in (4, 100) rad/s (the bank floors ω_n at 4), --backups and --samples >= 1")

    from scipy import stats

    from swarm.params import M1, RollLoop
    from swarm.qdp import QDPConfig, ValueIteration
    from swarm_cli.common import make_evaluator

    gammas: dict[float, dict[int, object]] = {}
    for w in omegas:
        t0 = time.perf_counter()
        model = M1.with_(roll_loop=RollLoop(omega_n=w, omega_n_sd=w / 10))
        ev = make_evaluator(model, None, 1000, 120, "grid")
        vi = ValueIteration(model, QDPConfig(backups=a.backups, samples=a.samples, seed=a.seed), bank=ev.bank)
        gammas[w] = {n: ev.gamma(pol) for n, pol in vi.run()}
        print(f"ω_n = {w:g} rad/s: F_DP(1..{a.backups}) in {time.perf_counter() - t0:.1f} s", flush=True)
    head = " | ".join(f"ω_n = {w:g}" for w in omegas)
    print(f"\n| n | {head} |\n|---|{'---|' * len(omegas)}")
    for n in range(1, a.backups + 1):
        print(f"| {n} | " + " | ".join(f"{gammas[w][n].mean():.3f}" for w in omegas) + " |")
    ref = gammas[omegas[0]][a.backups]
    tests = []
    for w in omegas[1:]:
        r = stats.ttest_rel(gammas[w][a.backups], ref)
        tests.append({"omega_n": w, "t": float(r.statistic), "p": float(r.pvalue)})
        print(f"F_DP({a.backups}) at ω_n = {w:g} against ω_n = {omegas[0]:g}: paired t = {r.statistic:.2f}, "
              f"two-sided p = {r.pvalue:.3g}")
    print(json.dumps({"backups": a.backups, "samples": a.samples, "seed": a.seed,
                      "gamma_ave": {str(w): {n: float(g.mean()) for n, g in gammas[w].items()} for w in omegas},
                      "tests": tests}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
