"""The swarm-emulator commands: `swarm node`, `swarm up`, `swarm clean`, `swarm analyze`."""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from pathlib import Path

import click

from .common import JSON_HELP, MODEL_HELP, SEED_MAX, FiniteRange, build_model, emit_json, progress, say_text
from .storage import PolicyFileError, load_policy

ROLES = ("leader", "follower", "planner", "evaluator", "recorder", "router")


@click.command(context_settings={"ignore_unknown_options": True, "allow_extra_args": True,
                                "help_option_names": []})
@click.argument("role", required=False, metavar="ROLE")
@click.argument("node_args", nargs=-1, type=click.UNPROCESSED)
@click.pass_context
def node(ctx, role, node_args):
    """Run one node of a swarm (one per terminal): leader, follower, planner, evaluator,
    recorder or router. `swarm node ROLE --help` lists the node's own options."""
    import importlib

    if role in (None, "-h", "--help"):  # the options after ROLE are the node's own: --help is handled here
        click.echo(ctx.get_help())
        click.echo(f"\nRoles: {', '.join(ROLES)}.")
        ctx.exit(0 if role else 2)
    if role not in ROLES:
        raise click.BadParameter(f"{role!r} is not a role; roles: {', '.join(ROLES)}", param_hint="ROLE")

    import threading

    import zenoh

    from nodes.common import on_stop_signals

    # from here on a stop signal is recorded, never the default action (which would leave a half-made
    # table behind, or a KeyboardInterrupt traceback): the node sees it once it looks, and ends with
    # 128 + its number whatever it was doing
    on_stop_signals(threading.Event())
    mod = importlib.import_module(f"nodes.{role}")
    parser = argparse.ArgumentParser(prog=f"swarm node {role}", description=(mod.__doc__ or "").strip(),
                                     formatter_class=_NodeHelp)
    mod.add_arguments(parser)
    args = parser.parse_args(list(node_args))
    from nodes.common import abandon_open_nodes, stop_status
    from shared.session import zenoh_error_text

    try:
        code = mod.run_from_args(args)
    except (ValueError, OSError, zenoh.ZError) as exc:
        # bad values (a run id, a budget, an unwritable path, an endpoint Zenoh refuses or finds
        # taken, ...) end with one clear line and exit status 2; FLOCK_DEBUG=1 shows the traceback
        abandon_open_nodes()
        if os.environ.get("FLOCK_DEBUG"):
            raise
        what = f"Zenoh: {zenoh_error_text(exc)}" if isinstance(exc, zenoh.ZError) else str(exc)
        print(f"swarm node {role}: error: {what}", file=sys.stderr)
        sys.exit(2)
    except BaseException:
        abandon_open_nodes()  # whatever stopped the node, the process must be able to exit
        raise
    if getattr(mod, "SIGNAL_IS_ITS_END", False):  # the router: a signal is its normal end
        sys.exit(code)
    sys.exit(stop_status() or code)  # stopped by a signal: 130 (SIGINT), 143 (SIGTERM), 129 (SIGHUP)


class _NodeHelp(argparse.RawDescriptionHelpFormatter):
    """The node's docstring as written, and every option's default where it has one that its
    help does not already give."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.required or any(action.default is d for d in (None, False, argparse.SUPPRESS))
                or action.default == "" or "default" in text.lower() or not action.option_strings):
            return text
        return f"{text} (default: %(default)s)"


@click.command()
@click.option("--episodes", type=click.IntRange(1), default=20, show_default=True, help="Episodes of the run.")
@click.option("--followers", type=click.IntRange(0), default=5, show_default=True, help="Follower processes.")
@click.option("--count", type=click.IntRange(1), default=1, show_default=True, help="UAVs per follower process.")
@click.option("--model", "model_name", default="M1", show_default=True, help=MODEL_HELP)
@click.option("--seed", type=click.IntRange(0, SEED_MAX), default=0, show_default=True, help="Seed of the run.")
@click.option("--alpha", default="var", show_default=True, help="Learning rate: a number in (0, 1] or 'var'.")
@click.option("--planner-agents", type=click.IntRange(0), default=50_000, show_default=True,
              help="Simulated followers per planning pass; 0 runs no planner (Q-flocking).")
@click.option("--planner-budget", type=FiniteRange(0, min_open=True), default=25.0, show_default=True,
              help="Wall-clock budget of one planning pass [s].")
@click.option("--planner-mode", type=click.Choice(["episode", "continuous"]), default="episode", show_default=True,
              help="Plan after each on-line episode, or continuously, concurrently with on-line learning.")
@click.option("--plan-barrier", is_flag=True,
              help="Each episode waits for the planner's pass after the previous one (Algorithm 2's order); by "
                   "default the planner runs concurrently and may skip episodes when it falls behind.")
@click.option("--clock", type=click.Choice(["lockstep", "realtime"]), default="lockstep", show_default=True,
              help="lockstep: as fast as the followers allow; realtime: --speed ticks per second (one tick per second "
                   "times --speed).")
@click.option("--speed", type=FiniteRange(0, min_open=True), default=1.0, show_default=True,
              help="Real-time speed factor: --clock realtime flies --speed ticks per second.")
@click.option("--stride", type=click.IntRange(1), default=1, show_default=True, help="Evaluate every STRIDE episodes.")
@click.option("--baseline", default=None, help="Policy the final table is t-tested against, e.g. qdp_M1.npz:6.")
@click.option("--run", "run_id", default="", help="Run id (default: random).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=Path("runs"),
              show_default=True, help="Folder for the recording, logs and summary.")
@click.option("--no-recorder", is_flag=True, help="Do not record the run.")
@click.option("--no-evaluator", is_flag=True, help="Run no evaluator (no learning curve; for benchmarks).")
@click.option("--deadline", type=FiniteRange(0, min_open=True), default=2.0, show_default=True,
              help="Lockstep: the longest a tick waits for the followers' acknowledgements [s].")
@click.option("--faults", default=None,
              help="Fault configuration (TOML file or inline TOML; default: env FLOCK_FAULTS), given to every node "
                   "and applied where each receives (docs/emulator.md, 'Faults on any link'); the recorder is never "
                   "faulted.")
@click.option("--zenoh-config", "zenoh_config", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              default=None, help="A Zenoh config file (TLS, authentication, ...) given to every node unchanged, but "
                                 "for the loopback endpoints the launcher assigns (in the file's protocol, e.g. tls).")
@click.option("--staleness", type=click.Choice(["hold", "dead-reckon"]), default="hold", show_default=True,
              help="What followers believe about the leader when its newest broadcast is old.")
@click.option("--wire", type=click.Choice(["binary", "json"]), default=None,
              help="Encoding of the tick's messages (leader_state, follower_state, transition, ack) between nodes: "
                   "the documented binary layout (default) or JSON (docs/emulator.md, shared/binary.py); env "
                   "FLOCK_WIRE. The recording is JSON either way.")
@click.option("--restart", type=click.IntRange(0), default=0, show_default=True,
              help="Restart a node that crashes (exits with an error) up to N times while the run lasts: the leader "
                   "with --resume, the recorder with --new-file, the others unchanged (docs/emulator.md).")
@click.option("--keep-awake", type=click.IntRange(0, 256), default=0, show_default=True, metavar="N",
              help="Lockstep: N spinners at the lowest priority (SCHED_IDLE) keep the CPUs from halting between the "
                   "tick's messages, which raises the tick rate on VMs whose idle vCPUs wake slowly; the CPUs then "
                   "show as busy. Started and stopped by the leader (nodes/idler.py).")
@click.option("--rejoin-timeout", type=FiniteRange(0), default=20.0, show_default=True,
              help="Lockstep: when no follower is alive at an episode's start (all crashed, e.g. while --restart "
                   "starts them again), how long the leader waits for one to come back before it flies on without "
                   "followers [s]. A real-time clock flies on at once.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP + " It holds every node's pid.")
def up(episodes, followers, count, model_name, seed, alpha, planner_agents, planner_budget, planner_mode, plan_barrier,
       clock, speed, stride, baseline, run_id, out_dir, no_recorder, no_evaluator, deadline, faults, zenoh_config,
       staleness, wire, restart, keep_awake, rejoin_timeout, as_json):
    """Launch a whole swarm on this machine: leader, followers, planner, evaluator, recorder.

    Every node is its own process, talking over Zenoh (peers on loopback, no router, no
    Docker) and learning into one Q-table in shared memory. Prints a live summary, ends
    with the learning curve (printed, and plotted to learning_curve.png in the run's folder)
    and the recording's path, and on Ctrl-C or at the end stops every process and removes
    the shared-memory segment.
    """
    from shared.keys import check_run

    from .swarm_up import UpConfig, launch

    build_model(model_name, None)
    if run_id:
        try:
            check_run(run_id)
        except ValueError as exc:
            raise click.BadParameter(str(exc)) from None
    try:
        from swarm.trainer import LearnerConfig

        LearnerConfig(alpha=alpha)
        if baseline:
            load_policy(baseline)
    except (ValueError, PolicyFileError) as exc:
        raise click.BadParameter(str(exc)) from None
    from shared.faults import load_config, rules_for_other_runs, unmatched_receivers

    from .swarm_up import faulted_nodes

    try:
        fault_cfg = load_config(faults)  # --faults, or FLOCK_FAULTS, which every node inherits
        unmatched = unmatched_receivers(fault_cfg, faulted_nodes(followers, planner_agents > 0, not no_evaluator))
        if unmatched := unmatched + rules_for_other_runs(fault_cfg, run_id or None):
            raise ValueError("; ".join(unmatched))
    except (ValueError, OSError) as exc:
        raise click.BadParameter(f"{exc}", param_hint="--faults" if faults else "FLOCK_FAULTS") from None
    if wire is None and (os.environ.get("FLOCK_WIRE") or "binary") not in ("binary", "json"):
        raise click.BadParameter(f"must be binary or json, got {os.environ['FLOCK_WIRE']!r}", param_hint="FLOCK_WIRE")
    if zenoh_config is not None:
        from shared.session import config_protocol

        try:
            config_protocol(zenoh_config)
        except ValueError as exc:
            raise click.BadParameter(str(exc), param_hint="--zenoh-config") from None
    cfg = UpConfig(run=run_id, episodes=episodes, followers=followers, count=count, model=model_name.upper(),
                   seed=seed, alpha=alpha, planner=planner_agents > 0, planner_agents=planner_agents,
                   planner_budget=planner_budget, planner_mode=planner_mode, plan_barrier=plan_barrier, clock=clock,
                   speed=speed, stride=stride,
                   baseline=baseline, out=out_dir, recorder=not no_recorder, evaluator=not no_evaluator, faults=faults,
                   staleness=staleness, deadline=deadline, zenoh_config=zenoh_config, wire=wire,
                   restart=restart, keep_awake=keep_awake, rejoin_timeout=rejoin_timeout)
    from .swarm_up import LaunchError, check_out

    try:
        check_out(cfg)
    except LaunchError as exc:
        raise click.BadParameter(str(exc), param_hint="--run / --out") from None
    try:
        summary = launch(cfg, progress)
    except LaunchError as exc:  # the run folder could not be made: nothing was started
        raise click.UsageError(str(exc)) from None
    curve = summary.get("curve") or []
    if curve:
        say_text(as_json, "learning curve (episode: Γ_Ave):")
        for pt in curve:
            say_text(as_json, f"  {pt['episode']:5d}: {pt['gamma_ave']:9.3f}  (σ {pt['sigma']:.3f})")
    if (summary.get("plots") or {}).get("learning_curve"):
        say_text(as_json, f"learning-curve plot: {summary['plots']['learning_curve']}")
    ev = (summary.get("node_summaries") or {}).get("evaluator") or {}
    if ev.get("baseline") and ev.get("tests"):
        b = ev["baseline"]
        say_text(as_json, f"the final table against {b['name']} (Γ_Ave {b['gamma_ave']:.3f}, σ {b['sigma']:.3f}), "
                          "t-tests of Γ(final) − Γ(baseline):")
        for r in ev["tests"]:
            side = "H1 two-sided" if r["hypothesis"] == "H1" else "H2 final < baseline"
            t = "-" if r["t"] is None else f"{r['t']:.3f}"
            say_text(as_json, f"  {r.get('test', ''):10s} {side:20s} t {t:>9s}  dof {r['dof']:4d}  p {r['p']:.3g}  "
                              f"mean difference {r['mean_diff']:.3f}")
    if summary.get("final_table"):
        say_text(as_json, f"final table: {summary['final_table']}")
    if not no_recorder:
        files = summary.get("recordings") or []
        if files:
            say_text(as_json, f"recording: {files[0]}" + (
                f" (and, after the recorder's restarts, {', '.join(files[1:])})" if len(files) > 1 else ""))
        else:  # stopped before the recorder had opened its file
            say_text(as_json, f"recording: none was made ({summary['recording']} was not written)")
    if as_json:
        emit_json(summary)
    for e in summary.get("errors", []):  # what it learned, or its summary, could not all be kept
        click.echo(f"swarm up: {e}", err=True)
    if summary.get("interrupted"):
        sys.exit(128 + (summary.get("signal") or 2))  # 130 for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP
    if summary.get("failed"):
        click.echo(f"swarm up: the run failed: {summary['failed']}", err=True)
        sys.exit(1)
    if summary.get("errors"):
        sys.exit(1)


@click.command()
@click.option("--all", "remove_all", is_flag=True,
              help="Remove every flocking segment, whatever its state: those that processes map (live swarms) "
                   "and entries that are not regular files included.")
@click.option("--run", "run_id", default=None,
              help="Only the segments of this run: its table flocking-RUN, and any whose header names the run "
                   "(a leader's --table of another name). Others, someone else's included, are not touched.")
@click.option("--json", "as_json", is_flag=True, help=JSON_HELP)
def clean(remove_all, run_id, as_json):
    """Remove stale shared-memory Q-tables (/dev/shm/flocking-*): those no process maps whose
    creator has died, and files with no readable header (a creator killed while making one, or
    a foreign file of that name) that no process maps and nothing has touched for a minute. A
    table that any process still maps is kept (a crashed leader's followers fly on into it, and
    a restarted leader resumes from it); a process that holds one open without mapping it does
    not keep it."""
    from shared.segments import clean_stale, list_segments, verdict

    before = list_segments()
    if run_id is not None:
        before = [seg for seg in before if seg["name"] == f"flocking-{run_id}" or seg["run_id"] == run_id]
    removed = clean_stale(all=remove_all, segments=before)
    rows = []
    for seg in before:
        mark = "removed" if seg["name"] in removed else "kept"
        why = verdict(seg, remove_all)[1]
        run = f"run {seg['run_id']}" if seg["valid"] else "no header"
        say_text(as_json, f"{mark:8s} {seg['name']}  {run}: {why}")
        rows.append({"name": seg["name"], "removed": seg["name"] in removed, "why": why})
    if not before:
        say_text(as_json, "no flocking segments" + (f" of run {run_id}" if run_id is not None else ""))
    if as_json:
        emit_json({"removed": removed, "kept": [s["name"] for s in before if s["name"] not in removed],
                   "segments": rows})


def reading_progress(first_after: float = 2.0, every: float = 2.0):
    """A ``progress`` for :func:`evaluation.recording.read_recording` that says on standard error how
    far the reading of a file is: once it has taken ``first_after`` s, then every ``every`` s (a
    short file says nothing)."""
    t0 = time.monotonic()
    last = [t0 + first_after - every]

    def say(path: Path, done: int, size: int) -> None:
        now = time.monotonic()
        if now - last[0] >= every:
            last[0] = now
            click.echo(f"reading {path.name}: {done / 1e6:.1f} of {size / 1e6:.1f} MB ({done / max(size, 1):.0%}), "
                       f"{now - t0:.0f} s", err=True)
    return say


@click.command()
@click.argument("recordings", nargs=-1, required=True,
                type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write the learning-curve and trajectory plots here, as RECORDING-STEM_learning_curve.png and "
                   "RECORDING-STEM_trajectories.png (replaced if they are there).")
@click.option("--episode", type=click.IntRange(min=0), default=None,
              help="The episode of the trajectory plot (default: the last one recorded; of an episode flown "
                   "twice, its last flight).")
@click.option("--json", "as_json", is_flag=True,
              help="Print the analysis as JSON, alone on standard output (the report goes to standard error).")
def analyze(recordings, out_dir, episode, as_json):
    """Analyse a recorded run (MCAP): Γ_Ave over episodes as the evaluator published it,
    which episodes the file holds, message counts and rates per topic and node (rates are
    intervals per second over the whole recording), gaps in each stream (by the recorded
    clock's flights), the counters of every link (faults injected and observed), and
    learning-curve and trajectory plots with --out.

    Several files of one run (a recorder restarted with --new-file writes on in RUN.1.mcap,
    RUN.2.mcap, ...; `swarm up` lists them) are read as one recording: `swarm analyze RUN.mcap
    RUN.1.mcap`. Given one of them alone, it says which others there are. A file cut short (a
    recorder killed) is read up to its last complete chunk and said TRUNCATED; unreadable parts
    are skipped and said DAMAGED. Reading a long file is reported on standard error every 2 s.

    The table, per topic: count; rate Hz (count - 1 over the topic's span of log times); max gap s
    (the longest interval between two of its messages); missing (ticks the stream owes by the
    recorded clock's flights and does not hold: a lossless run has 0; see docs/emulator.md,
    "What swarm analyze counts"). Γ_Ave is in metres, lower is better. The links' table gives
    each faulted link's counters where its node receives (offered, dropped, delivered, ...;
    "seen dup" and "seen ooo": duplicates and out-of-order messages the receiver noticed).

    Exit status 1 when a file cannot be read as an MCAP recording, a file is given twice, the
    files are of different runs or overlap, no message could be read, the plots could not be
    written, or --episode has no state message (the report is printed all the same where there
    is one); 2 for bad arguments (a missing file, a directory, a negative --episode)."""
    from evaluation.analyze import analyze as run_analyze
    from evaluation.report import format_report

    from .swarm_up import recording_files

    if episode is not None and out_dir is None:
        raise click.UsageError("--episode chooses the trajectory plot's episode: give --out as well")
    recording = recordings[0] if len(recordings) == 1 else ", ".join(map(str, recordings))
    try:
        result = run_analyze(list(recordings), out_dir, episode, reading_progress())
    except KeyboardInterrupt:  # as `swarm up` and the nodes end on Ctrl-C (click's own: "Aborted!", status 1)
        click.echo(f"swarm analyze: interrupted; {recording} is left as it was", err=True)
        sys.exit(130)
    except Exception as exc:  # noqa: BLE001 - an unreadable recording gets one clear error
        raise click.ClickException(f"cannot analyse {recording}: {exc}") from None
    say_text(as_json, format_report(result))
    if len(recordings) == 1:
        first = recordings[0]
        stem = re.sub(r"\.\d+$", "", first.stem)  # run.2.mcap -> run, as the recorder numbers its files
        siblings = [p for p in recording_files(first.with_name(stem + first.suffix)) if p.resolve() != first.resolve()]
        if siblings:
            say_text(as_json, f"note: this run's recording has more files ({', '.join(map(str, siblings))}); give "
                              "them all to analyse the whole run")
    if as_json:
        emit_json(result)
    if result["messages"] == 0:  # a recorder that died at once leaves such a file: nothing to analyse is an error
        why = f" ({result['error']})" if result.get("error") else ""
        raise click.ClickException(f"no message could be read from {recording}{why}")
    if result.get("plot_error"):
        raise click.ClickException(result["plot_error"])
    if episode is not None and out_dir is not None and "trajectories" not in result["plots"]:
        raise click.ClickException(f"episode {episode} has no state message in {recording}: no trajectory plot")


