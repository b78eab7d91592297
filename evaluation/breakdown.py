"""Where a policy loses: Γ split by the evaluation follower's initial distance from the leader,
and the cost of a learned policy region by region (docs/results.md, "Where the learned
policies lose").

    python -m evaluation.breakdown qdp_M1.npz:6 results/exp1/runs/Q_var.npz [--start disc:100]
    python -m evaluation.breakdown qdp_M1.npz:6 Q_var.npz --hybrid 40,65,100,150

``--hybrid R1,R2,..``: Γ_Ave of the second policy used only in the cells with ρ ≤ R and the
first policy (the reference, e.g. F_DP(6)) outside, for each R. Ends with one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from swarm.grid import N_X, X_HALF

BANDS = (0.0, 40.0, 65.0, 100.0, 150.0, float("inf"))


def cell_radius() -> np.ndarray:
    """ρ of every (z1, z2) cell centre, shaped (61, 61)."""
    xs = np.linspace(-X_HALF, X_HALF, N_X)
    return np.hypot(xs[:, None], xs[None, :])


def by_band(gamma: np.ndarray, rho0: np.ndarray, bands=BANDS) -> list[dict]:
    """Mean Υ of the trajectories whose start distance lies in each band."""
    rows = []
    for lo, hi in zip(bands, bands[1:], strict=False):
        m = (rho0 >= lo) & (rho0 < hi)
        rows.append({"lo": lo, "hi": hi if np.isfinite(hi) else None, "n": int(m.sum()),
                     "gamma_ave": float(gamma[m].mean()) if m.any() else None})
    return rows


def hybrid(inside: np.ndarray, outside: np.ndarray, radius: float) -> np.ndarray:
    """The action table that uses ``inside`` in the cells with ρ ≤ radius and ``outside`` elsewhere."""
    if inside.shape != outside.shape:
        raise ValueError("both action tables must have the same shape")
    m = (cell_radius() <= radius).reshape((N_X, N_X) + (1,) * (inside.ndim - 2))
    return np.where(m, inside, outside).astype(inside.dtype)


def main(argv: list[str] | None = None) -> int:
    from evaluation.evalset import make_evalset
    from evaluation.gamma import Evaluator
    from swarm.params import model_by_name
    from swarm_cli.storage import PolicyFileError, load_policy

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policies", nargs="+", help="Policies (FILE or FILE:N); the first is the reference for --hybrid.")
    ap.add_argument("--model", default="M1")
    ap.add_argument("--start", default="grid", help="Start distribution of the evaluation set (grid, annulus, disc:R).")
    ap.add_argument("--hybrid", default="", help="Comma-separated radii [m] for the region-by-region split.")
    a = ap.parse_args(argv)
    try:
        radii = [float(r) for r in a.hybrid.split(",") if r.strip()]
        ev = Evaluator.build(model_by_name(a.model), evalset=make_evalset(start=a.start))
        tables = {p: load_policy(p).actions for p in a.policies}
    except (ValueError, PolicyFileError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if radii and len(tables) < 2:
        print("error: --hybrid needs a reference policy and a second policy", file=sys.stderr)
        return 2
    rho0 = np.hypot(ev.evalset.follower_z0[:, 0], ev.evalset.follower_z0[:, 1])
    out: dict = {"start": a.start, "model": a.model, "policies": {}}
    width = max(len("policy"), *(len(n) for n in tables))
    print(f"Γ_Ave by the follower's start distance ({a.model}, starts {a.start}):")
    bands = "".join(f"{f'{lo:g}–{hi:g} m':>12}" for lo, hi in zip(BANDS, BANDS[1:], strict=False))
    print(f"  {'policy':<{width}}{bands}  | {'all':>8} {'median':>8} {'p99':>8}")
    for name, t in tables.items():
        g = ev.gamma(t)
        rows = by_band(g, rho0)
        out["policies"][name] = {"gamma_ave": float(g.mean()), "median": float(np.median(g)),
                                 "p99": float(np.quantile(g, 0.99)), "bands": rows}
        cells = "".join(f"{r['gamma_ave']:12.2f}" if r["gamma_ave"] is not None else f"{'–':>12}" for r in rows)
        print(f"  {name:<{width}}{cells}  | {g.mean():8.3f} {np.median(g):8.2f} {np.quantile(g, 0.99):8.1f}")
    if radii:
        ref, other = list(tables)[:2]
        out["hybrid"] = []
        print(f"{other} inside ρ ≤ R, {ref} outside:")
        for r in radii:
            g = ev.gamma(hybrid(tables[other], tables[ref], r))
            out["hybrid"].append({"radius": r, "gamma_ave": float(g.mean())})
            print(f"  R = {r:g} m: Γ_Ave {g.mean():.3f}")
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
