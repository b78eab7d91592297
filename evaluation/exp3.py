"""Experiment III in process: F_Q(var) and F_DP(6) of Experiment I flown in M1 under every
combination of leader → follower loss, latency and staleness strategy (evaluation.lossy).
Prints a Markdown table with Γ_Ave, σ and the paired t-test against the same policy on a
lossless link, and ends with one JSON line.

    python -m evaluation.exp3 --qdp results/exp1/qdp_M1.npz --learned results/exp1/runs/Q_var.npz
"""

from __future__ import annotations

import argparse
import json
import sys

from scipy import stats

from evaluation.lossy import MAX_LATENCY
from swarm.params import seed_arg


def grid_policies(qdp: str, learned: str) -> dict:
    """The two policies of the grid: F_DP(6) of the QDP file ``qdp`` and the learned ``learned``
    (PolicyFileError if either cannot be read)."""
    from swarm_cli.storage import load_policy

    return {"F_DP(6)": load_policy(f"{qdp}:6").actions, "F_Q(var)": load_policy(learned).actions}


def run_grid(qdp: str, learned: str, losses: list[float], latencies: list[int], seed: int = 0,
             say=None, policies: dict | None = None) -> list[dict]:
    """Every (policy, strategy, loss, latency) cell: Γ_Ave, σ, staleness, paired t-test against lossless.
    ``policies``: those of :func:`grid_policies`, if already loaded."""
    from evaluation.gamma import Evaluator
    from evaluation.lossy import STRATEGIES, LossyLink, gamma_lossy
    from swarm.params import M1

    ev = Evaluator.build(M1)
    policies = policies if policies is not None else grid_policies(qdp, learned)
    rows = []
    for name, pol in policies.items():
        clean = ev.gamma(pol)
        for strategy in STRATEGIES:
            for loss in losses:
                for lat in latencies:
                    g, st = gamma_lossy(ev, pol, LossyLink(loss, lat, strategy, seed=seed))
                    if loss == 0 and lat == 0:
                        t, p = 0.0, 1.0
                    else:
                        r = stats.ttest_rel(g, clean)
                        t, p = float(r.statistic), float(r.pvalue)
                    rows.append({"policy": name, "strategy": strategy, "loss": loss, "latency": lat,
                                 "gamma_ave": float(g.mean()), "sigma": float(g.std(ddof=1)),
                                 "staleness": float(st.mean()), "t": t, "p": p})
                    if say:
                        say(f"  {name} {strategy} loss {loss:g} latency {lat}: Γ_Ave {rows[-1]['gamma_ave']:.3f}")
    return rows


LEARNING_CASES = (("lossless", None, "hold"), ("30% burst loss, hold", 0.3, "hold"),
                  ("30% burst loss, dead-reckon", 0.3, "dead-reckon"))
"""The learning part of Experiment III: F_Q(var) learned on a clean link, and under 30% Gilbert–Elliott
burst loss of the leader's broadcast (mean burst 5 ticks) with each staleness strategy."""


def _learning_runs(out_dir, followers: int, episodes: int, stride: int, seed: int, groups: int, burst: float):
    """(name, loss, strategy, settings, path) of every case of :data:`LEARNING_CASES`."""
    from pathlib import Path

    from swarm.trainer import LearnerConfig

    cfg = LearnerConfig(algorithm="q", alpha="var", followers=followers, episodes=episodes, seed=seed)
    out = []
    for name, loss, strategy in LEARNING_CASES:
        settings = {"learner": cfg.to_dict(), "loss": loss, "burst": burst, "strategy": strategy, "groups": groups,
                    "stride": stride, "fault_seed": seed}
        path = Path(out_dir) / "runs" / (name.replace("%", "").replace(",", "").replace(" ", "_") + ".npz")
        out.append((name, loss, strategy, settings, path))
    return cfg, out


def learning_conflicts(out_dir, followers: int, episodes: int, stride: int, seed: int = 0, groups: int = 5,
                       burst: float = 5.0) -> list[str]:
    """The finished runs under ``out_dir/runs`` that were learned with other settings than these: a
    run of :func:`learning_study` would replace them (it refuses to unless ``force``)."""
    from swarm_cli.storage import PolicyFileError, read_meta

    found = []
    for _name, _loss, _strategy, settings, path in _learning_runs(out_dir, followers, episodes, stride, seed, groups,
                                                                   burst)[1]:
        if path.exists():
            try:
                differs = read_meta(path).get("settings") != settings
            except PolicyFileError:
                differs = True
            if differs:
                found.append(f"{path} was learned with other settings")
    return found


def learning_study(out_dir, followers: int, episodes: int, stride: int, seed: int = 0, groups: int = 5,
                   burst: float = 5.0, say=None, should_stop=None, force: bool = False) -> list[dict]:
    """Learn F_Q(var) in M1 in every case of :data:`LEARNING_CASES` (evaluation.lossy_learning), saving
    each run under ``out_dir/runs`` (reused when its settings match) and its curve; returns one row per
    case with the final Γ_Ave, σ, the link's counts and the paired t-test against the lossless run. A
    finished run learned with other settings is replaced only with ``force`` (else FileExistsError,
    before anything is learned)."""
    from pathlib import Path

    import numpy as np

    from evaluation.gamma import Evaluator
    from evaluation.lossy_learning import burst_faults, train_lossy
    from swarm.params import M1
    from swarm_cli.storage import load_q, save_q

    say = say or (lambda s: None)
    out = Path(out_dir)
    conflicts = learning_conflicts(out_dir, followers, episodes, stride, seed, groups, burst)
    if conflicts and not force:
        raise FileExistsError("; ".join(conflicts) + ": use another --out, or --force to replace them")
    (out / "runs").mkdir(parents=True, exist_ok=True)
    ev = Evaluator.build(M1)
    cfg, cases = _learning_runs(out_dir, followers, episodes, stride, seed, groups, burst)
    finals, rows = {}, []
    for name, loss, strategy, settings, path in cases:
        meta = None
        if path.exists():
            q, meta = load_q(path)
            if meta.get("settings") != settings:
                say(f"[exp3] {name}: {path} has other settings; learning it again (--force)")
                meta = None
            else:
                say(f"[exp3] {name}: reusing {path}")
        if meta is None:
            say(f"[exp3] learning F_Q(var), {name}: {followers:,} followers in {groups} groups, {episodes} episodes")
            res = train_lossy(M1, cfg, ev, None if loss is None else burst_faults(loss, burst), strategy, groups,
                              fault_seed=seed, stride=stride, progress=say, should_stop=should_stop, label=name)
            if res.interrupted:
                raise KeyboardInterrupt(f"stopped while learning '{name}'")
            meta = {"kind": "learned", "name": f"F_Q(var), {name}", "settings": settings, "curve": res.curve,
                    "link": res.link, "mean_staleness": res.mean_staleness, "seconds": res.seconds}
            save_q(path, res.q, meta, force=True)
            q = res.q
        finals[name] = ev.gamma_q(q)
        rows.append({"case": name, "gamma_ave": float(finals[name].mean()), "sigma": float(finals[name].std(ddof=1)),
                     "offered": int(meta["link"].get("offered", 0)), "dropped": int(meta["link"].get("dropped", 0)),
                     "mean_staleness": float(meta["mean_staleness"]), "curve": meta["curve"],
                     "seconds": float(meta["seconds"])})
    clean = finals[LEARNING_CASES[0][0]]
    for r in rows:
        if r["case"] == LEARNING_CASES[0][0]:
            r["t"], r["p"] = 0.0, 1.0
        else:
            t = stats.ttest_rel(finals[r["case"]], clean)
            r["t"], r["p"] = float(t.statistic), float(t.pvalue)
        r["drop_rate"] = r["dropped"] / r["offered"] if r["offered"] else 0.0
    np.savez(out / "runs" / "learning_gammas.npz", **{r["case"]: finals[r["case"]] for r in rows})
    return rows


def learning_markdown(rows: list[dict]) -> str:
    out = ["| F_Q(var) learned with | Γ_Ave after the last episode | σ | broadcasts lost | mean staleness [ticks] | "
           "paired t vs lossless | p |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['case']} | {r['gamma_ave']:.3f} | {r['sigma']:.3f} | {r['dropped']:,} of {r['offered']:,} "
                   f"({100 * r['drop_rate']:.1f}%) | {r['mean_staleness']:.2f} | {r['t']:.2f} | {r['p']:.2E} |")
    return "\n".join(out) + "\n"


def learning_figure(rows: list[dict], path) -> None:
    import numpy as np

    from evaluation.plots import learning_curve_figure

    curves = {r["case"]: (np.array([p["episode"] for p in r["curve"]]), np.array([p["gamma_ave"] for p in r["curve"]]))
              for r in rows}
    learning_curve_figure(curves, path, title="Experiment III: F_Q(var) learned through a lossy leader link (M1)")


def grid_figure(rows: list[dict], path) -> None:
    """Γ_Ave against the loss rate, one line per latency, one panel per (policy, strategy)."""
    from evaluation.plots import GAMMA_LABEL, _save, plt

    panels = sorted({(r["policy"], r["strategy"]) for r in rows})
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.6), sharey=True, squeeze=False)
    for ax, (pol, strat) in zip(axes[0], panels, strict=True):
        sel = [r for r in rows if r["policy"] == pol and r["strategy"] == strat]
        for lat in sorted({r["latency"] for r in sel}):
            pts = sorted((r["loss"], r["gamma_ave"]) for r in sel if r["latency"] == lat)
            ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", lw=1.2, label=f"latency {lat}")
        ax.set_title(f"{pol}, {strat}", fontsize=10)
        ax.set_xlabel("leader → follower loss [–]")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel(GAMMA_LABEL)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Experiment III: Γ_Ave with a lossy, late leader broadcast (M1)", fontsize=11)
    _save(fig, path)


def markdown(rows: list[dict]) -> str:
    out = ["| policy | strategy | loss | latency | Γ_Ave | σ | mean staleness | paired t vs lossless | p |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['policy']} | {r['strategy']} | {r['loss']:g} | {r['latency']} | {r['gamma_ave']:.3f} | "
                   f"{r['sigma']:.3f} | {r['staleness']:.2f} | {r['t']:.2f} | {r['p']:.2E} |")
    return "\n".join(out) + "\n"


def _list_of(kind, what: str, ok):
    """An argparse type: comma-separated values of ``kind`` that each pass ``ok``."""
    def parse(text: str) -> list:
        try:
            values = [kind(x) for x in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}, comma-separated") from None
        if not values or not all(ok(v) for v in values):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}, comma-separated")
        if len(set(values)) < len(values):
            raise argparse.ArgumentTypeError(f"{text!r}: a value is given twice")
        return values
    return parse


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--qdp", required=True, help="QDP policy file of Experiment I (F_DP(6) is taken from it).")
    ap.add_argument("--learned", required=True, help="Learned policy (Q-table file), e.g. F_Q(var) of Experiment I.")
    ap.add_argument("--losses", type=_list_of(float, "loss probabilities in [0, 1)", lambda v: 0 <= v < 1),
                    default="0,0.1,0.2,0.3,0.5",
                    help="Loss probabilities of the grid, comma-separated (default: %(default)s).")
    ap.add_argument("--latencies", type=_list_of(int, f"latencies in ticks, 0..{MAX_LATENCY}",
                                                 lambda v: 0 <= v <= MAX_LATENCY),
                    default="0,1,2,5", help="Latencies of the grid in ticks, comma-separated (default: %(default)s).")
    ap.add_argument("--seed", type=seed_arg, default=0, help="Seed of the loss draws (default: %(default)s).")
    a = ap.parse_args(argv)
    from swarm_cli.storage import PolicyFileError

    try:  # before the evaluator is built: a mistake is one line
        policies = grid_policies(a.qdp, a.learned)
    except PolicyFileError as exc:
        ap.error(str(exc))
    rows = run_grid(a.qdp, a.learned, a.losses, a.latencies, a.seed, policies=policies)
    print(markdown(rows), end="")
    print(json.dumps({"rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
