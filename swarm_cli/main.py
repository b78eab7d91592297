"""The ``swarm`` command line.

Every command that produces results takes ``--json`` and then prints exactly one JSON
object, alone, on standard output; its report and progress go to standard error.
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path
from typing import Any

import click
import numpy as np

from swarm.params import Cost, Model

from .common import (
    JSON_HELP,
    MODEL_HELP,
    SEED_MAX,
    FiniteRange,
    _fail,
    build_model,
    emit_json,
    eval_options,
    evalset_meta,
    make_evaluator,
    progress,
    say_text,
)
from .storage import PolicyFileError, load_policies, load_policy, read_meta, save_policies


class _Commands(click.Group):
    """The command group; a request for more memory than the machine has ends with one clear line."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except MemoryError as exc:
            raise click.ClickException(f"not enough memory for what was asked ({exc}); ask for fewer trajectories, "
                                       "steps, followers or planner agents") from None


@click.group(cls=_Commands, context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.version_option(package_name="flocking-swarm")
def main() -> None:
    """Reinforcement-learning flocking of fixed-wing UAVs.

    Reproduces "Reinforcement Learning Approaches to Flocking with Fixed-Wing UAVs in a
    Stochastic Environment": Quintero's dynamic-programming policy (QDP), evaluation of
    policies by Γ over 1000 controlled trajectories, and the thesis's t-tests.
    """


@main.command()
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@click.option("--backups", type=click.IntRange(1, 10_000), default=100, show_default=True,
              help="N: compute F_DP(n) for n = 1..N.")
@click.option("--samples", "-S", type=click.IntRange(1, 100_000), default=30, show_default=True,
              help="S: sampled successor states per (state, action).")
@click.option("--seed", type=click.IntRange(0, SEED_MAX), default=0, show_default=True,
              help="Seed of the successor samples.")
@click.option("--gamma", type=FiniteRange(0, 1, min_open=True), default=1.0, show_default=True,
              help="Discount of the backups (1 = undiscounted, the thesis's reading).")
@click.option("--eval-model", "eval_models", multiple=True,
              help="Also fly every F_DP(n) in this model (repeatable), e.g. M2 for Table 4.7.")
@click.option("--keep", default="all", show_default=True,
              help="Which F_DP(n) to store: 'all', or a list like 1-10,100.")
@click.option("--output", "-o", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Policy file to write (default: qdp_<model>.npz).")
@click.option("--force", is_flag=True, help="Replace the output file if it exists.")
@eval_options
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def qdp(model_name, backups, samples, seed, gamma, eval_models, keep, output, force, substeps, eval_seed,
        trajectories, steps, start, as_json):
    """Compute Quintero's DP policies F_DP(1..N) by sampled value iteration, and fly each.

    Every F_DP(n) is evaluated on the controlled set as it is produced (Γ_Ave and σ, the
    thesis's Figure 4.5 / Table 4.2). Ctrl-C stops early and still saves what is done.
    """
    from swarm.qdp import QDPConfig, ValueIteration

    from .storage import _parse_selection

    model = build_model(model_name, substeps)
    try:
        cfg = QDPConfig(backups=backups, samples=samples, seed=seed, gamma=gamma)
        keep_set = set(_parse_selection(keep, np.arange(1, backups + 1)))
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None
    if not keep_set & set(range(1, backups + 1)):
        raise click.BadParameter(f"{keep!r} selects none of F_DP(1..{backups})", param_hint="--keep")
    output = output or Path(f"qdp_{model.name}.npz")
    from .training import check_writable

    try:
        check_writable(output, force)  # before the computing, not after it
    except PolicyFileError as exc:
        raise click.ClickException(str(exc)) from None
    eval_names = [model.name] + [m.upper() for m in eval_models if m.upper() != model.name]

    t0 = time.perf_counter()
    progress(f"QDP on {model.name}: S={samples}, N={backups}, gamma={gamma}, seed={seed}; "
             "sampling successors and expected costs ...")
    vi = ValueIteration(model, cfg)
    evaluators = {}
    for name in eval_names:
        em = build_model(name, substeps)
        evaluators[name] = make_evaluator(em, eval_seed, trajectories, steps, start,
                                          bank=vi.bank if name == model.name else None)
    progress(f"  ready in {time.perf_counter() - t0:.1f} s")
    curve: dict[str, list[dict[str, float]]] = {name: [] for name in eval_names}
    tables, labels = [], []
    interrupted = False
    import signal

    # Ctrl-C stops early even when the shell started this with SIGINT ignored (a background job of a script)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        for n, pol in vi.run():
            t1 = time.perf_counter()
            parts = []
            for name, ev in evaluators.items():
                gam = ev.gamma(pol)
                row = {"n": n, "gamma_ave": float(gam.mean()), "sigma": float(gam.std(ddof=1))}
                curve[name].append(row)
                parts.append(f"{name}: Γ_Ave {row['gamma_ave']:8.3f}  σ {row['sigma']:7.3f}")
            if n in keep_set:
                tables.append(pol)
                labels.append(n)
            progress(f"  F_DP({n:3d})/{backups}  " + "  ".join(parts)
                     + f"  [{time.perf_counter() - t1:.2f} s eval, {time.perf_counter() - t0:.0f} s total]")
    except KeyboardInterrupt:
        interrupted = True
        progress("  interrupted: saving the policies computed so far")
    finally:
        signal.signal(signal.SIGINT, old_int)
    if not tables:
        raise click.ClickException("no policy to save (interrupted before the first one, or --keep empty)")
    meta = {"kind": "qdp", "name": f"F_DP[{model.name}]", "model": model.to_dict(), "qdp": cfg.to_dict(),
            "evalset": evalset_meta(next(iter(evaluators.values()))), "curve": curve,
            "interrupted": interrupted, "seconds": time.perf_counter() - t0}
    progress(f"  writing {output} ({len(tables)} policies) ...")
    save_policies(output, tables, labels, meta, force=force)
    best = {name: min(rows, key=lambda r: r["gamma_ave"]) for name, rows in curve.items()}
    for name, b in best.items():
        progress(f"  best in {name}: F_DP({b['n']}) Γ_Ave {b['gamma_ave']:.3f} σ {b['sigma']:.3f}")
    progress(f"wrote {output} in {time.perf_counter() - t0:.1f} s")
    if as_json:
        emit_json({"output": str(output), "model": model.name, "backups": vi.n, "samples": samples, "seed": seed,
                   "gamma": gamma, "interrupted": interrupted, "curve": curve, "best": best,
                   "seconds": time.perf_counter() - t0})
    if interrupted:
        sys.exit(130)


@main.command()
@click.argument("policy")
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@eval_options
@click.option("--save-gamma", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the Γ values (one row per trajectory) as CSV.")
@click.option("--force", is_flag=True, help="Replace an existing --save-gamma file.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def evaluate(policy, model_name, substeps, eval_seed, trajectories, steps, start, save_gamma, force, as_json):
    """Fly POLICY over the controlled trajectories and report Γ_Ave and σ (4.1).

    POLICY is a policy file, FILE:N for one table of a multi-policy file (F_DP(N) of a
    QDP file), or FILE:all / FILE:1-10,100 for several.
    """
    model = build_model(model_name, substeps)
    try:
        pols = load_policies(policy)
        if save_gamma:  # before the evaluation, not after it
            from .training import check_writable

            check_writable(save_gamma, force)
    except PolicyFileError as exc:
        _fail(exc)
    ev = make_evaluator(model, eval_seed, trajectories, steps, start)
    rows, gammas = [], {}
    for pol in pols:
        gam = ev.gamma(pol.actions)
        gammas[pol.name] = gam
        row = {"policy": pol.name, "label": pol.label, "gamma_ave": float(gam.mean()),
               "sigma": float(gam.std(ddof=1)), "n": int(gam.size)}
        rows.append(row)
        say_text(as_json, f"{pol.name:>24s}  in {model.name}:  Γ_Ave {row['gamma_ave']:9.4f}  σ {row['sigma']:9.4f}"
                   f"  n {row['n']}")
    if save_gamma:
        from .storage import atomic_write

        header = ",".join(gammas)
        atomic_write(save_gamma, lambda tmp: np.savetxt(tmp, np.column_stack(list(gammas.values())), delimiter=",",
                                                        header=header, comments=""), force=force)
        progress(f"wrote {save_gamma}")
    if as_json:
        out: dict[str, Any] = {"model": model.name, "evalset": evalset_meta(ev)}
        if len(rows) == 1:
            out.update(rows[0])
        out["policies"] = rows
        emit_json(out)


@main.command()
@click.argument("policies", nargs=-1, required=True)
@click.option("--baseline", required=True, help="Policy every other is tested against, e.g. qdp_M1.npz:6.")
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@click.option("--confidence", type=FiniteRange(0.5, 1, max_open=True), default=0.999, show_default=True,
              help="Confidence level of the intervals (the thesis: 99.9%).")
@click.option("--markdown", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the tables as Markdown.")
@click.option("--csv", "csv_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the tables as CSV.")
@click.option("--force", is_flag=True, help="Replace an existing --markdown or --csv file.")
@eval_options
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def compare(policies, baseline, model_name, confidence, markdown, csv_path, force, substeps, eval_seed, trajectories,
            steps, start, as_json):
    """Compare POLICIES against --baseline with the thesis's t-tests (Tables 4.4/4.5).

    Prints the two-sample tests as the thesis lays them out (H1 two-sided, H2 one-sided:
    is the policy cheaper than the baseline?) and the paired tests, which are valid
    because every policy flies the same trajectories.
    """
    from evaluation.stats import format_csv, format_markdown, paired_rows, two_sample_rows

    from .storage import atomic_write
    from .training import check_writable

    model = build_model(model_name, substeps)
    try:
        base = load_policy(baseline)
        pols = _labelled(base, [(addr, p) for addr in policies for p in load_policies(addr)])
        for path in filter(None, (markdown, csv_path)):
            check_writable(path, force)  # before the flying, not after it
    except PolicyFileError as exc:
        _fail(exc)
    ev = make_evaluator(model, eval_seed, trajectories, steps, start)
    g_base = ev.gamma(base.actions)
    two, paired, summaries = [], [], {base.name: g_base}
    for label, pol in pols:
        gam = ev.gamma(pol.actions)
        summaries[label] = gam
        two.extend(two_sample_rows(label, gam, g_base, confidence=confidence))
        paired.extend(paired_rows(label, gam, g_base, confidence=confidence))
    say_text(as_json, f"Γ in {model.name} ({ev.evalset.n} trajectories × {ev.evalset.steps} steps):")
    for name, gam in summaries.items():
        say_text(as_json, f"  {name:>24s}  Γ_Ave {gam.mean():9.4f}  σ {gam.std(ddof=1):9.4f}"
                   + ("   (baseline)" if name == base.name else ""))
    md = (f"### Two-sample t-tests against {base.name} ({model.name})\n\n{format_markdown(two)}\n"
          f"### Paired t-tests against {base.name} ({model.name})\n\n{format_markdown(paired)}")
    say_text(as_json)
    say_text(as_json, md)
    outputs = [(markdown, md), (csv_path, format_csv(two) + format_csv(paired).split("\n", 1)[1])]
    for path, text in outputs:
        if path:
            try:
                atomic_write(path, lambda tmp, text=text: tmp.write_text(text), force=force)
            except (PolicyFileError, OSError) as exc:
                _fail(exc)
            progress(f"wrote {path}")
    if as_json:
        emit_json({"model": model.name, "baseline": base.name, "confidence": confidence,
                   "gamma": {k: {"gamma_ave": float(v.mean()), "sigma": float(v.std(ddof=1)), "n": int(v.size)}
                             for k, v in summaries.items()},
                   "two_sample": [r.to_dict() for r in two], "paired": [r.to_dict() for r in paired]})


_LEARNER_OPTIONS = {"alpha": "--alpha", "start": "--train-start", "epsilon": "--epsilon", "followers": "--followers",
                    "planner_agents": "--planner-agents", "planner_budget": "--planner-budget",
                    "episodes": "--episodes", "seed": "--seed", "rho": "--alpha-params", "power": "--alpha-params",
                    "floor": "--alpha-params", "threads": "--threads", "model_kind": "--model-kind"}


def _learner_option(message: str) -> str | None:
    """The `swarm train` option a LearnerConfig (or set_threads) error is about: that of the first
    setting the message names ("alpha must be ...", "need rho > 0 ...")."""
    found = [(m.start(), opt) for key, opt in _LEARNER_OPTIONS.items()
             if (m := re.search(rf"\b{key}\b", message))]
    return min(found)[1] if found else None


def _labelled(base, pols: list) -> list:
    """(label, policy) for each (address, policy): its name, or, where two would share one (two
    `swarm train` runs of the same α are both F_Q(var)), the name with the address it came from
    (and a count, should the same address be given twice)."""
    from collections import Counter

    names = Counter([base.name, *(p.name for _, p in pols)])
    out, used = [], {base.name}
    for addr, p in pols:
        label = p.name if names[p.name] == 1 else f"{p.name} [{addr}]"
        k, unique = 2, label
        while unique in used:
            unique, k = f"{label} #{k}", k + 1
        used.add(unique)
        out.append((unique, p))
    return out


@main.command()
@click.option("--algorithm", type=click.Choice(["q", "dyna"]), default="q", show_default=True,
              help="q: Q-flocking (Peng's Q(λ)); dyna: Dyna-Q-flocking (model learning + planner).")
@click.option("--alpha", default="var", show_default=True, help="Learning rate: a number in (0, 1] or 'var' (3.18).")
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@click.option("--followers", type=click.IntRange(1), default=None,
              help="On-line followers (default: 50,000 for q, 5 for dyna).")
@click.option("--planner-agents", type=click.IntRange(0), default=50_000, show_default=True,
              help="Simulated followers in the planner per episode (dyna).")
@click.option("--planner-budget", type=FiniteRange(0, min_open=True), default=25.0, show_default=True,
              help="Wall-clock budget of the planner per episode, in seconds (dyna).")
@click.option("--model-kind", type=click.Choice(["mean", "samples"]), default="mean", show_default=True,
              help="Internal model: the (3.22) mean, or the most recent samples (future work 2).")
@click.option("--episodes", type=click.IntRange(1), default=1000, show_default=True, help="Episodes of 30 steps.")
@click.option("--epsilon", type=FiniteRange(0, 1), default=0.1, show_default=True, help="ε of ε-greedy.")
@click.option("--alpha-params", default="120,3,0.005", show_default=True, metavar="RHO,P,FLOOR",
              help="ϱ, p and ς of the variable α (3.18): α = max(min(1, (|δ|/ϱ)^p), ς).")
@click.option("--seed", type=click.IntRange(0, SEED_MAX), default=0, show_default=True, help="Seed of the run.")
@click.option("--train-start", default="grid", show_default=True,
              help="The training followers' start distribution: grid (uniform over X²), annulus, or disc:R. "
                   "--start sets the evaluation set's, independently.")
@click.option("--init", "init_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Start from the Q-table of this file (e.g. an Experiment I result for Experiment II). This "
                   "is a new run from that table, not the resumption of an interrupted one: its episodes (and "
                   "so its random streams) count from 0 again, and Dyna's internal models start empty.")
@click.option("--stride", type=click.IntRange(1), default=1, show_default=True,
              help="Measure Γ_Ave every STRIDE episodes (1: every episode, as the thesis).")
@click.option("--benchmark", "benchmark_addr", default=None,
              help="Policy whose Γ_Ave is the benchmark for 'episodes to benchmark', e.g. qdp_M1.npz:6.")
@click.option("--threads", type=click.IntRange(1), default=None, help="Numba threads (default: all cores).")
@click.option("--output", "-o", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Result file (Q-table, curve, configuration); default: <label>_<model>.npz.")
@click.option("--force", is_flag=True, help="Replace the output file if it exists.")
@eval_options
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def train(algorithm, alpha, model_name, followers, planner_agents, planner_budget, model_kind, episodes, epsilon,
          alpha_params, seed, train_start, init_path, stride, benchmark_addr, threads, output, force, substeps,
          eval_seed, trajectories, steps, start, as_json):
    """Train Q-flocking or Dyna-Q-flocking in process, with a learning curve of Γ_Ave.

    The greedy policy is flown on the controlled set at the start of every STRIDE-th
    episode. Ctrl-C stops after the current episode and saves what has been learned.
    The training followers start as --train-start says, the evaluation set as --start says.
    """
    from swarm.trainer import LearnerConfig, episodes_to_benchmark, set_threads

    from .storage import load_q
    from .training import StopFlag, check_writable, rescue_path, save_result
    from .training import train as run_training

    model = build_model(model_name, substeps)
    try:
        rho, power, floor = (float(v) for v in alpha_params.split(","))
    except ValueError:
        raise click.BadParameter(f"expected three numbers RHO,P,FLOOR, got {alpha_params!r}",
                                 param_hint="--alpha-params") from None
    if alpha != "var" and (click.get_current_context().get_parameter_source("alpha_params")
                           is not click.core.ParameterSource.DEFAULT):
        raise click.BadParameter("applies only to the variable α (--alpha var)", param_hint="--alpha-params")
    try:
        cfg = LearnerConfig(algorithm=algorithm, alpha=alpha, followers=followers or 0, planner_agents=planner_agents,
                            planner_budget=planner_budget, model_kind=model_kind, episodes=episodes, epsilon=epsilon,
                            seed=seed, rho=rho, power=power, floor=floor, start=train_start)
        set_threads(threads)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint=_learner_option(str(exc))) from None
    output = output or Path(f"{cfg.label.replace('(', '_').replace(')', '')}_{model.name}.npz")
    try:
        check_writable(output, force)  # before the training, not after it
    except PolicyFileError as exc:
        raise click.ClickException(str(exc)) from None
    q0 = None
    if init_path is not None:
        try:
            q0, _ = load_q(init_path)
        except PolicyFileError as exc:
            _fail(exc)
    ev = make_evaluator(model, eval_seed, trajectories, steps, start)
    bench = None
    if benchmark_addr:
        try:
            bench = float(ev.gamma(load_policy(benchmark_addr).actions).mean())
        except PolicyFileError as exc:
            _fail(exc)
    progress(f"{cfg.label} in {model.name}: {cfg.online_followers:,} on-line followers"
             + (f", {cfg.planner_agents:,} planner agents" if algorithm == "dyna" else "")
             + f", {episodes} episodes, seed {seed}" + (f", from {init_path}" if init_path else ""))
    with StopFlag() as stop:
        res = run_training(model, cfg, ev, q0=q0, stride=stride, progress=progress, stop=stop)
    if res.interrupted:
        progress(f"  stopped after {res.episodes} episodes; saving what was learned")
    extra = {"init": str(init_path) if init_path else None}
    try:
        save_result(output, model, cfg, res, ev, force=force, benchmark=bench, extra=extra)
    except (PolicyFileError, OSError) as exc:  # e.g. the file appeared, or the disk filled, meanwhile
        rescue = rescue_path(output)
        save_result(rescue, model, cfg, res, ev, force=False, benchmark=bench, extra=extra)
        raise click.ClickException(f"could not write {output} ({exc}); what was learned is in {rescue}") from None
    final = res.curve[-1]
    progress(f"wrote {output}: Γ_Ave {final['gamma_ave']:.3f} (σ {final['sigma']:.3f}) after {res.episodes} "
             f"episodes, {res.seconds:.0f} s")
    if as_json:
        out = {"output": str(output), "label": cfg.label, "model": model.name, "episodes": res.episodes,
               "interrupted": res.interrupted, "gamma_ave": final["gamma_ave"], "sigma": final["sigma"],
               "curve": res.curve, "seconds": res.seconds}
        if bench is not None:
            out["benchmark"] = bench
            out["episodes_to_benchmark"] = episodes_to_benchmark(res.curve, bench)
        emit_json(out)
    if res.interrupted:
        sys.exit(130)


@main.command()
@click.argument("experiment", type=click.Choice(["exp1", "exp2", "exp3"]))
@click.option("--quick", is_flag=True,
              help="Scaled down (5,000 followers, planners of 5,000/20,000, 40 episodes, F_DP(1..10)): about a "
                   "minute (exp1 28 s, exp2 40 s here); exp3: a loss {0, 0.5} × latency {0, 5} grid, and learning "
                   "with 5,000 followers × 40 episodes, Γ every 2.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("results"),
              show_default=True, help="Results folder (runs, tables, figures); finished runs are reused.")
@click.option("--seed", type=click.IntRange(0, SEED_MAX), default=0, show_default=True,
              help="Seed of every learner (in exp3 also of the loss draws).")
@click.option("--episodes", type=click.IntRange(1), default=None, help="Override the episodes per learner.")
@click.option("--stride", type=click.IntRange(1), default=None,
              help="Measure Γ_Ave every STRIDE episodes (default: 1 at full scale, as the thesis; 2 with --quick).")
@click.option("--threads", type=click.IntRange(1), default=None, help="Numba threads (default: all cores).")
@click.option("--start", default="grid", show_default=True,
              help="Followers' start distribution, for training and for the controlled evaluation set alike: grid "
                   "(uniform over X², the default), annulus, or disc:R (disc:100 comes closest to the thesis's Γ "
                   "level; docs/results.md). Use its own --out folder: a folder's runs are of one distribution.")
@click.option("--force", is_flag=True,
              help="Replace finished work in --out made with other settings (a QDP file, learner runs); without "
                   "it such a folder is refused before anything runs.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def reproduce(experiment, quick, out_dir, seed, episodes, stride, threads, start, force, as_json):
    """Reproduce the thesis's Experiment I (M1) or II (M2) end to end, or run Experiment III.

    \b
    exp3: (in process, from exp1's results) F_DP(6) and F_Q(var) flown with the
          leader's broadcast lost (0..50%) and late (0..5 ticks), holding or
          dead-reckoning the newest state; paired t-tests against lossless. Then
          F_Q(var) learned anew (50,000 followers x 1000 episodes) on a clean
          link and under 30% burst loss, with learning curves.
    exp1: F_DP(1..100); F_Q(0.1), F_Q(0.8), F_Q(var) with 50,000 followers x 1000
          episodes; F_DQ50 and F_DQ200 for each α; every t-test against F_DP(6);
          Tables 4.2-4.6, Figures 4.5, 4.7-4.13, 4.21, 4.22.
    exp2: in M2, the learners start from F_Q(0.1) of exp1 and F_DP is flown unchanged;
          Tables 4.7-4.11, Figures 4.14-4.20, 4.23, 4.24.

    Each finished learner is saved at once under OUT/EXP/runs and reused by a rerun;
    Ctrl-C stops after the current episode (during QDP, after the current backup,
    keeping nothing of an unfinished QDP) and keeps the finished runs. Experiment II
    refuses to start from an interrupted F_Q(0.1), and each of its runs records the
    table it started from: a rerun after exp1's F_Q(0.1) changed retrains them
    (runs made before this was recorded are reused, and said to be).
    """
    from swarm.trainer import set_threads

    from .reproduce import reproduce as run_reproduce
    from .training import StopFlag

    try:
        set_threads(threads)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None
    cache: dict[str, Any] = {}

    try:
        from swarm.starts import parse_start

        parse_start(start)
    except ValueError as exc:
        raise click.BadParameter(str(exc), param_hint="--start") from None

    def evaluator_for(model: Model):
        if model.name not in cache:
            cache[model.name] = make_evaluator(model, None, 1000, 120, start)
        return cache[model.name]

    if experiment == "exp3":
        from evaluation.exp3 import markdown, run_grid

        if start != "grid":
            raise click.BadParameter("exp3 flies the policies of exp1 on its own sets; it takes no --start",
                                     param_hint="--start")

        src = out_dir / "exp1"
        qdp_path, learned = src / "qdp_M1.npz", src / "runs" / "Q_var.npz"
        if not (qdp_path.exists() and learned.exists()):
            raise click.ClickException(f"exp3 flies the policies of exp1 ({qdp_path}, {learned}); run "
                                       f"`swarm reproduce exp1{' --quick' if quick else ''} --out {out_dir}` first")
        from .storage import read_meta

        src_meta = read_meta(learned)
        if src_meta.get("interrupted"):  # as exp2 refuses its start: an unfinished policy is not exp1's F_Q(var)
            total = (src_meta.get("learner") or {}).get("episodes", "?")
            raise click.ClickException(f"{learned}, which exp3 flies, is an interrupted run "
                                       f"({src_meta.get('episodes_done', '?')} of {total} episodes): run "
                                       f"`swarm reproduce exp1{' --quick' if quick else ''} --out {out_dir}` first, "
                                       "which finishes it")
        losses, lats = ([0.0, 0.5], [0, 5]) if quick else ([0.0, 0.1, 0.2, 0.3, 0.5], [0, 1, 2, 5])
        from evaluation.exp3 import learning_conflicts

        out = out_dir / "exp3"
        followers, n_ep, every = (5_000, 40, 2) if quick else (50_000, 1000, 10)
        conflicts = learning_conflicts(out, followers, episodes or n_ep, stride or every, seed)
        if conflicts and not force:  # before anything runs: a quick and a full study never mix in one folder
            raise click.ClickException("the results folder holds work made with other settings, which this run "
                                       "would replace: " + "; ".join(conflicts) + ". Use another --out, or --force "
                                       "to replace them.")
        rows = run_grid(str(qdp_path), str(learned), losses, lats, seed, say=progress)
        (out / "tables").mkdir(parents=True, exist_ok=True)
        md = markdown(rows)
        (out / "tables" / "exp3_lossy_links.md").write_text(md)
        import csv

        with open(out / "tables" / "exp3_lossy_links.csv", "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        say_text(as_json, md)
        from evaluation.exp3 import grid_figure, learning_figure, learning_markdown, learning_study

        (out / "figures").mkdir(exist_ok=True)
        grid_figure(rows, out / "figures" / "exp3_lossy_links.png")

        with StopFlag() as stop:
            try:
                learning = learning_study(out, followers, episodes or n_ep, stride or every, seed, say=progress,
                                          should_stop=lambda: stop.stop, force=force)
            except KeyboardInterrupt as exc:
                progress(f"interrupted: {exc}; the finished runs are kept in {out / 'runs'}")
                sys.exit(130)
        md2 = learning_markdown(learning)
        (out / "tables" / "exp3_learning.md").write_text(md2)
        learning_figure(learning, out / "figures" / "exp3_learning_curves.png")
        say_text(as_json, md2)
        progress(f"tables in {out / 'tables'}, figures in {out / 'figures'}")
        if as_json:
            emit_json({"experiment": "exp3", "rows": rows,
                       "learning": [{k: v for k, v in r.items() if k != "curve"} for r in learning]})
        return
    with StopFlag() as stop:
        try:
            summary = run_reproduce(experiment, out_dir, quick, seed, progress, evaluator_for, stop=stop,
                                    episodes=episodes, stride=stride, start=start, force=force)
        except (FileNotFoundError, FileExistsError) as exc:  # a missing prerequisite, or work it would replace
            raise click.ClickException(str(exc)) from None
        except KeyboardInterrupt as exc:
            progress(f"interrupted: {exc}")
            sys.exit(130)
    out = out_dir / experiment
    for name in sorted((out / "tables").glob("*.md")):
        say_text(as_json, name.read_text())
    progress(f"tables in {out / 'tables'}, figures in {out / 'figures'}, {summary['seconds']:.0f} s")
    if as_json:
        emit_json(summary)


FIGURES = ("roll", "successors", "cost", "trajectory", "qdp")


@main.command()
@click.argument("figures", nargs=-1, type=click.Choice(FIGURES + ("all",)))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("figures"),
              show_default=True, help="Directory for the PNG files (figures of the same names there are redrawn).")
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@click.option("--qdp", "qdp_file", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="QDP file (from `swarm qdp`): its Γ curve for Figure 4.5.")
@click.option("--policy", "policy_addr", default=None,
              help="Policy flown in Figure 4.3 (default: F_DP(6) of --qdp, else a random policy).")
@click.option("--trajectory", "traj", type=click.IntRange(0), default=0, show_default=True,
              help="Which controlled trajectory Figure 4.3 shows.")
@eval_options
@click.option("--json", "as_json", is_flag=True,
              help="Print the list of files written as JSON, alone on standard output.")
def plot(figures, out_dir, model_name, qdp_file, policy_addr, traj, substeps, eval_seed, trajectories, steps,
         start, as_json):
    """Draw the thesis's figures as PNG files.

    \b
    roll        Figures 3.3 and 3.4: the roll-error bank and one roll trajectory
    successors  Figure 3.5: possible successor states under M1 and M2
    cost        Figure 3.6: the cost over the plane
    trajectory  Figure 4.3: one evaluation trajectory of a leader-follower pair
    qdp         Figure 4.5: Γ_Ave of F_DP(n) against n (needs --qdp)
    """
    from evaluation import plots
    from swarm.params import MODELS
    from swarm.policy import random_policy
    from swarm.roll import build_bank

    wanted = list(FIGURES) if not figures or "all" in figures else list(dict.fromkeys(figures))
    if "qdp" in wanted and qdp_file is None:
        if figures and "all" not in figures:
            raise click.UsageError("figure 'qdp' needs --qdp FILE (a file written by `swarm qdp`)")
        wanted.remove("qdp")
        progress("skipping Figure 4.5 (no --qdp file given)")
    model = build_model(model_name, substeps)
    qdp_meta = None
    if "qdp" in wanted:  # checked before anything is drawn
        try:
            qdp_meta = read_meta(qdp_file)
        except PolicyFileError as exc:
            _fail(exc)
        curves = qdp_meta.get("curve")
        if qdp_meta.get("kind") != "qdp" or not isinstance(curves, dict) or not curves:
            raise click.ClickException(f"{qdp_file} holds no Γ curve of F_DP(n) (not a file of `swarm qdp`)")
    from .training import check_folder

    try:
        check_folder(out_dir)
    except PolicyFileError as exc:
        _fail(exc)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if "roll" in wanted:
        written += plots.roll_bank_figures(build_bank(model), out_dir)
    if "successors" in wanted:
        models = {k: (m.with_(substeps=substeps) if substeps else m) for k, m in MODELS.items()}
        written.append(plots.successor_figure(models, out_dir / "fig3_5_successors.png"))
    if "cost" in wanted:
        written.append(plots.cost_figure(Cost(), out_dir / "fig3_6_cost.png"))
    if "trajectory" in wanted:
        try:
            if policy_addr:
                pol = load_policy(policy_addr)
            elif qdp_file:
                pol = load_policy(f"{qdp_file}:6")
            else:
                pol = None
        except PolicyFileError as exc:
            _fail(exc)
        actions = pol.actions if pol else random_policy(0)
        name = pol.name if pol else "random policy"
        ev = make_evaluator(model, eval_seed, trajectories, steps, start)
        if traj >= ev.evalset.n:
            raise click.BadParameter(f"--trajectory must be < {ev.evalset.n}")
        tr, ups = ev.trace(actions, traj)
        lt = ev.leader
        written.append(plots.trajectory_figure(
            np.column_stack([lt.x[traj], lt.y[traj]]), {f"follower ({name})": tr[:, :2]},
            out_dir / "fig4_3_trajectory.png",
            title=f"Figure 4.3: trajectory {traj} in {model.name}, Υ = {ups:.2f}"))
    if (meta := qdp_meta) is not None:
        for name, rows in meta["curve"].items():
            thesis = THESIS_TABLE_4_2 if name == "M1" and meta["model"]["name"] == "M1" else (
                THESIS_TABLE_4_7 if name == "M2" else None)
            written.append(plots.qdp_curve_figure(
                np.array([r["n"] for r in rows]), np.array([r["gamma_ave"] for r in rows]),
                out_dir / f"fig4_5_qdp_{meta['model']['name']}_in_{name}.png",
                sigma=np.array([r["sigma"] for r in rows]), thesis=thesis,
                title=f"Figure 4.5: Γ_Ave of F_DP(n) ({meta['model']['name']} policies flown in {name})"))
    for p in written:
        say_text(as_json, str(p))
    if as_json:
        emit_json({"files": [str(p) for p in written]})


THESIS_TABLE_4_2 = {1: 7.314, 2: 4.301, 3: 4.129, 4: 4.006, 5: 3.960, 6: 3.936, 7: 3.938, 8: 4.024, 9: 4.025,
                    10: 4.062, 100: 4.756}
"""Γ_Ave of F_DP(n) in Experiment I (thesis Table 4.2)."""
THESIS_TABLE_4_7 = {1: 150.0215, 2: 103.7355, 3: 94.7476, 4: 89.7643, 5: 85.9242, 6: 82.0628, 7: 79.7461,
                    8: 77.9961, 9: 78.7133, 10: 77.9444, 100: 77.0047}
"""Γ_Ave of the M1 policies F_DP(n) flown in M2 (thesis Table 4.7)."""


def _register() -> None:
    from .swarm_commands import analyze, clean, node, up

    for cmd in (node, up, clean, analyze):
        main.add_command(cmd)


_register()

if __name__ == "__main__":
    main()
