"""Benchmark of the numerical core: QDP backup, Γ evaluation, and every kernel against its
plain reference, measured in one run. Prints the figures and ends with one JSON line.

    python benchmarks/bench_core.py [--samples 30] [--repeat 3]

Targets (issue 2, 2-core machine): one full QDP backup with S = 30 in ≤ 5 s; one Γ
evaluation (1000 × 120 steps) in ≤ 0.2 s; every kernel ≥ 50× faster than its reference.
References are timed on a subset and scaled to the same amount of work.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numba as nb
import numpy as np

from evaluation.gamma import Evaluator, fly_one_ref
from swarm.cost import g, g_ref
from swarm.kinematics import fly, fly_ref
from swarm.params import M1
from swarm.policy import (
    greedy,
    greedy_cell_ref,
    greedy_ref,
    policy_fault,
    policy_fault_ref,
    random_policy,
)
from swarm.qdp import (
    QDPConfig,
    ValueIteration,
    backup_cell_ref,
    backup_slice_ref,
    next_values,
    next_values_ref,
    valid_slices,
)


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


@nb.njit(cache=True)
def _fly_many(x, y, psi, s, rows, gconst):
    acc = 0.0
    for i in range(x.shape[0]):
        a, b, c = fly(x[i], y[i], psi[i], s[i], 0.0, 0.0, 0.0, rows[i], gconst)
        acc += a + b + c
    return acc


@nb.njit(cache=True)
def _g_many(z1, z2, z3):
    acc = 0.0
    for i in range(z1.shape[0]):
        acc += g(z1[i], z2[i], z3[i], 40.0, 65.0, 0.05)
    return acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=30, help="S, sampled successors per cell of the QDP backup")
    ap.add_argument("--repeat", type=int, default=3, help="timings per kernel; the best is reported")
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    res: dict[str, dict[str, float]] = {}

    def report(name: str, kernel_s: float, ref_s: float, unit: str, target: str = "") -> None:
        ratio = ref_s / kernel_s
        res[name] = {"kernel_s": kernel_s, "reference_s": ref_s, "speedup": ratio}
        print(f"{name:28s} kernel {kernel_s * 1e3:10.3f} ms   reference {ref_s * 1e3:12.1f} ms   "
              f"speed-up {ratio:9.1f}x   ({unit}) {target}")

    print(f"numba threads: {nb.get_num_threads()}")
    t = time.perf_counter()
    vi = ValueIteration(M1, QDPConfig(backups=2, samples=args.samples))
    setup = time.perf_counter() - t
    print(f"QDP set-up (successor maps + expected cost, incl. any compile): {setup:.2f} s")
    vi.step()  # compile
    backup_s = best_of(vi.step, args.repeat)


    w = next_values(vi.q)
    n_slices = len(valid_slices())
    picks = [(0, 2, 2, 1, 1), (5, 0, 4, 0, 2), (12, 4, 0, 2, 0), (23, 3, 1, 1, 2)]  # (i3, p, q, c, a)
    t = time.perf_counter()
    for s in picks:
        backup_slice_ref(vi, w, *s)
    ref_slice = (time.perf_counter() - t) / len(picks)
    report(f"QDP backup (full, S={args.samples})", backup_s, ref_slice * n_slices,
           f"{n_slices} slices; vectorised NumPy reference per slice × slices", "target <= 5 s")
    cells = [(i1, i2) for i1 in (0, 17, 30, 44, 60) for i2 in (3, 29, 58)]
    t = time.perf_counter()
    for s in picks:
        for i1, i2 in cells:
            backup_cell_ref(vi, w, i1, i2, *s)
    ref_cell = (time.perf_counter() - t) / (len(picks) * len(cells))
    res["QDP backup vs plain-Python cells"] = {"kernel_s": backup_s, "reference_s": ref_cell * n_slices * 61 * 61,
                                               "speedup": ref_cell * n_slices * 61 * 61 / backup_s}
    print(f"{'  ... vs plain-Python cells':28s} reference {ref_cell * 1e6:.1f} µs per cell × {n_slices * 61 * 61} "
          f"cells = {ref_cell * n_slices * 3721:.0f} s   speed-up {ref_cell * n_slices * 3721 / backup_s:.0f}x")
    res["qdp_backup_s"] = {"value": backup_s, "target": 5.0}

    nv_s = best_of(lambda: next_values(vi.q), args.repeat)
    t = time.perf_counter()
    next_values_ref(vi.q)
    report("QDP next values W", nv_s, time.perf_counter() - t, "NumPy reference")

    ev = Evaluator.build(M1, bank=vi.bank)
    pol = random_policy(0)
    ev.gamma(pol)
    eval_s = best_of(lambda: ev.gamma(pol), args.repeat)
    t = time.perf_counter()
    k = 5
    for i in range(k):
        fly_one_ref(pol, ev, i)
    ref_eval = (time.perf_counter() - t) / k * ev.evalset.n
    report("Γ evaluation (1000x120)", eval_s, ref_eval, "plain Python per trajectory × 1000", "target <= 0.2 s")
    res["gamma_eval_s"] = {"value": eval_s, "target": 0.2}

    n = 200_000
    x, y = rng.uniform(-100, 100, n), rng.uniform(-100, 100, n)
    psi, s = rng.uniform(-math.pi, math.pi, n), 10 + 0.8 * rng.standard_normal(n)
    rows = vi.bank.tan_integral[3, 2, rng.integers(0, 1000, n)]
    _fly_many(x[:10], y[:10], psi[:10], s[:10], rows[:10], 9.8)
    fly_s = best_of(lambda: _fly_many(x, y, psi, s, rows, 9.8), args.repeat)
    m = 5000
    t = time.perf_counter()
    for i in range(m):
        fly_ref(x[i], y[i], psi[i], s[i], 0.0, 0.0, 0.0, rows[i], 9.8)
    report("transition fly (x200k)", fly_s, (time.perf_counter() - t) / m * n, "plain Python")

    z1, z2, z3 = rng.uniform(-150, 150, n), rng.uniform(-150, 150, n), rng.uniform(-math.pi, math.pi, n)
    _g_many(z1[:10], z2[:10], z3[:10])
    g_s = best_of(lambda: _g_many(z1, z2, z3), args.repeat)
    t = time.perf_counter()
    for i in range(m):
        g_ref(z1[i], z2[i], z3[i])
    report("cost g (x200k)", g_s, (time.perf_counter() - t) / m * n, "plain Python")

    q = rng.standard_normal((61, 61, 24, 5, 5, 3, 3)).astype(np.float32)
    greedy(q)
    gr_s = best_of(lambda: greedy(q), args.repeat)
    t = time.perf_counter()
    greedy_ref(q)
    report("greedy policy of a Q-table", gr_s, time.perf_counter() - t, "vectorised NumPy reference")
    cells = [tuple(int(rng.integers(0, n)) for n in (61, 61, 24, 5, 5, 3)) for _ in range(20000)]
    t = time.perf_counter()
    for cell in cells:
        greedy_cell_ref(q, cell)
    per_cell = (time.perf_counter() - t) / len(cells)
    res["greedy vs plain-Python cells"] = {"kernel_s": gr_s, "reference_s": per_cell * q.size / 3,
                                           "speedup": per_cell * q.size / 3 / gr_s}
    print(f"{'  ... vs plain-Python cells':28s} reference {per_cell * 1e6:.1f} µs per cell × {q.size // 3} cells = "
          f"{per_cell * q.size / 3:.0f} s   speed-up {per_cell * q.size / 3 / gr_s:.0f}x")

    # the check of an action table: one numba pass against its NumPy reference
    pol_q = greedy(q)
    policy_fault(pol_q)
    pf_s = best_of(lambda: policy_fault(pol_q), args.repeat)
    pf_ref = best_of(lambda: policy_fault_ref(pol_q), 1)
    report("policy check (U(r))", pf_s, pf_ref, "vectorised NumPy reference")

    # Γ of a Q-table's greedy policy: flown from the table (visited cells only) against
    # building the action table, checking it and flying it, same table, same run
    qe = rng.standard_normal((61, 61, 24, 5, 5, 3, 3)).astype(np.float32)
    ev.gamma_q(qe)
    gq_s = best_of(lambda: ev.gamma_q(qe), args.repeat)
    full_s = best_of(lambda: ev.gamma(greedy(qe)), args.repeat)  # gamma checks the table
    assert np.array_equal(ev.gamma_q(qe), ev.gamma(greedy(qe)))
    res["gamma of a Q-table"] = {"gamma_q_s": gq_s, "greedy_check_gamma_s": full_s, "ratio": full_s / gq_s}
    print(f"{'Γ of a Q-table (gamma_q)':28s} {gq_s * 1e3:8.1f} ms   greedy + check + Γ {full_s * 1e3:8.1f} ms   "
          f"-> {full_s / gq_s:.2f}x (identical Γ)")

    kernels = [k for k in res if "speedup" in res[k]]
    res["summary"] = {
        "qdp_backup_ok": backup_s <= 5.0,
        "gamma_eval_ok": eval_s <= 0.2,
        "min_speedup": min(res[k]["speedup"] for k in kernels),
        "min_speedup_vs_plain_references": min(res[k]["speedup"] for k in (
            "QDP backup vs plain-Python cells", "Γ evaluation (1000x120)", "transition fly (x200k)", "cost g (x200k)",
            "greedy vs plain-Python cells")),
        "threads": nb.get_num_threads(),
    }
    print(json.dumps(res))


if __name__ == "__main__":
    main()
