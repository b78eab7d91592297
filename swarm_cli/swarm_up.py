"""`swarm up`: a whole swarm on this machine, as separate processes over Zenoh.

The launcher creates the shared Q-table (it owns the segment and unlinks it exactly once),
picks a free loopback port for the leader to listen on, and starts every node as a fresh
Python process (`subprocess`, never fork): leader, followers, planner, evaluator and
recorder. Every other node connects to the leader's endpoint; with multicast scouting off,
Zenoh's gossip makes the rest of the mesh. It prints a live summary from the run's own
messages, and at the end (or on Ctrl-C) stops every process and removes the segment.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from nodes import STOP_STATUSES
from shared import strict_json


@dataclass
class UpConfig:
    run: str = ""
    episodes: int = 20
    steps: int = 30
    followers: int = 5
    count: int = 1
    model: str = "M1"
    seed: int = 0
    alpha: str = "var"
    planner: bool = True
    planner_agents: int = 50_000
    planner_budget: float = 25.0
    planner_mode: str = "episode"
    plan_barrier: bool = False
    faults: str | None = None
    staleness: str = "hold"
    clock: str = "lockstep"
    speed: float = 1.0
    deadline: float = 2.0
    zenoh_config: Path | None = None
    wire: str | None = None
    """Encoding of the tick's messages (None: FLOCK_WIRE, else binary), given to every node."""
    stride: int = 1
    baseline: str | None = None
    out: Path = Path("runs")
    recorder: bool = True
    evaluator: bool = True
    extra: dict[str, list[str]] = field(default_factory=dict)
    restart: int = 0
    """Restart a node that exits with an error (a crash) up to this many times while the run lasts."""
    keep_awake: int = 0
    """Spinners the leader keeps at SCHED_IDLE for a lockstep run (``--keep-awake``, nodes/idler.py)."""
    rejoin_timeout: float = 20.0
    """How long the leader waits for a follower to come back when none is alive at an episode's start."""


@dataclass
class Proc:
    role: str
    name: str
    popen: subprocess.Popen
    log: Path
    cmd: list[str] = field(default_factory=list)
    restarts: int = 0
    started: float = field(default_factory=time.monotonic)
    """When its process was last started (``time.monotonic``)."""


RESTART_ARGS = {"leader": ["--resume"], "recorder": ["--new-file"]}
"""What a restarted node adds to its command line: the leader resumes the run in progress at the
table's episode counter, the recorder writes the next free file beside its predecessor's."""


def _spawn(cmd: list[str], log: Path, env: dict[str, str], append: bool = False) -> subprocess.Popen:
    with open(log, "a" if append else "w") as fh:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env, start_new_session=True)


def _restart(p: Proc, env: dict[str, str], say) -> None:
    """Start a crashed node again, with its command line and :data:`RESTART_ARGS` (docs/emulator.md,
    "Crashes and restarts"); its log goes on in the same file."""
    code = p.popen.returncode
    p.restarts += 1
    extra = [a for a in RESTART_ARGS.get(p.role, []) if a not in p.cmd]
    p.cmd = [*p.cmd, *extra]
    with open(p.log, "a") as fh:
        fh.write(f"\n--- swarm up: exit code {code}; restart {p.restarts} ---\n")
    p.started = time.monotonic()
    p.popen = _spawn(p.cmd, p.log, env, append=True)
    say(f"  {p.name} exited with code {code}: restarted ({p.restarts}), pid {p.popen.pid}")


RESTARTED_GRACE = 10.0
"""After the run's 'done', how long a restarted evaluator or recorder is given to end by itself
before it is stopped [s]: one that came back around the end may not have heard 'done' (its final
evaluation or footer takes well under a second when it has)."""

OTHERS_GRACE = 15.0
"""After the run's 'done', how long the followers and the planner are given to end by themselves
before they are stopped [s] (the evaluator and the recorder get up to 120 s)."""
EVALUATOR_SETTLE = OTHERS_GRACE + 20.0
"""The evaluator's --settle-timeout in a launched swarm: its wait for the followers and the planner
to leave outlasts their grace and the stop that follows (a stopped node closes within seconds),
and stays well inside the launcher's 120 s for the evaluator."""

RESTART_LEADER_GRACE = 60.0
"""With --restart, how long nodes whose clock link is faulted wait for a leader that has gone
before they stop [s] (``FLOCK_LEADER_GRACE``; 3 s otherwise): a restarted leader needs several
seconds to come back, and without this they would all have stopped by then."""


def node_env(cfg: UpConfig, environ) -> dict[str, str]:
    """The environment of every node: the launcher's, unbuffered output, the launcher's pid (a node
    whose launcher is gone stops, :data:`nodes.common.PARENT_ENV`), the wire of --wire and, with
    --restart, a leader grace long enough for a restarted leader (a value the user set wins)."""
    from nodes.common import PARENT_ENV

    env = {**environ, "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}  # nodes stop once the launcher is gone
    if cfg.wire:
        env["FLOCK_WIRE"] = cfg.wire
    if cfg.restart > 0 and "FLOCK_LEADER_GRACE" not in environ:
        env["FLOCK_LEADER_GRACE"] = f"{RESTART_LEADER_GRACE:g}"
    return env


NO_FOLLOWERS_GRACE = 3.0
"""How long every follower may be gone, none to be restarted, before `swarm up` fails the run [s]."""


def restart_due(procs: list[Proc], ended: bool, limit: int) -> tuple[bool | None, list[Proc], list[Proc]]:
    """What to restart now, as (leader, others, exhausted), from one poll of every node.
    ``leader``: None while the leader runs, True to restart it, False when its exit ends the run
    (a clean exit, the run's 'done' already sent, or no restarts left). ``others``: the nodes that
    exited with an error and have restarts left; ``exhausted``: those that have none left. Both
    are empty once the run has ended (``ended``: the leader's 'done' went out, after which nodes
    exit on purpose) or while the leader is down (it is restarted first). A node that a stop signal
    ended (:data:`nodes.STOP_STATUSES`) was stopped, not crashed, and is never restarted."""
    leader = next(p for p in procs if p.role == "leader")
    if leader.popen.poll() is not None:
        code = leader.popen.returncode
        return (code != 0 and code not in STOP_STATUSES and not ended and leader.restarts < limit), [], []
    if ended:
        return None, [], []
    crashed = [p for p in procs if p is not leader and p.popen.poll() not in (None, 0)
               and p.popen.returncode not in STOP_STATUSES]
    return None, [p for p in crashed if p.restarts < limit], [p for p in crashed if p.restarts >= limit]


def _node_cmd(role: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "swarm_cli.main", "node", role, *args]


class _Signals:
    """SIGINT, SIGTERM and SIGHUP (its terminal closed) as KeyboardInterrupt in the launcher's
    main thread, once: never inside a critical section (a node being spawned and booked, the
    table being created, the cleanup), where a signal is held until the section ends, and never
    a second time, so that the cleanup after the first one runs to its end (every node stopped,
    the segment removed, the summary written) whatever signals follow. Handlers are installed
    even when the launcher was started with SIGINT ignored, as a background job of a
    non-interactive shell is."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __init__(self) -> None:
        self.critical = 0
        self.held = False
        self.raised = False
        self.signum: int | None = None
        """The first stop signal (``swarm up`` exits with 128 + its number)."""
        self.old: dict = {}

    def install(self) -> None:
        # SIGHUP ignored (nohup) stays ignored; SIGINT is caught even when ignored (see above)
        sigs = [s for s in self.SIGNALS if s != signal.SIGHUP or signal.getsignal(s) is not signal.SIG_IGN]
        self.old = {sig: signal.signal(sig, self._handler) for sig in sigs}

    def restore(self) -> None:
        for sig, h in self.old.items():
            signal.signal(sig, h)

    def _handler(self, signum, frame) -> None:  # noqa: ARG002
        self.signum = self.signum or signum
        if self.raised:
            return  # the swarm is being stopped already
        if self.critical:
            self.held = True
            return
        self.raised = True
        raise KeyboardInterrupt

    def enter(self) -> None:
        self.critical += 1

    def leave(self) -> None:
        self.critical -= 1
        if not self.critical and self.held and not self.raised:
            self.held = False
            self.raised = True
            raise KeyboardInterrupt


class LaunchError(ValueError):
    """A swarm that cannot be launched as asked; nothing was started."""


def check_out(cfg: UpConfig) -> None:
    """Refuse, before anything starts, a run folder that cannot be made or that holds a run
    already (its recording, logs and summary would be overwritten): :class:`LaunchError`."""
    if not cfg.run:
        return  # a fresh random id
    folder = cfg.out / cfg.run
    if folder.exists() and not folder.is_dir():
        raise LaunchError(f"{folder} exists and is not a folder")
    if folder.is_dir():
        taken = [p.name for p in (folder / "summary.json", folder / f"{cfg.run}.mcap") if p.exists()]
        if taken:
            raise LaunchError(f"{folder} holds run {cfg.run} already ({', '.join(taken)}): choose another --run or "
                             "--out, or remove it")


def follower_name(i: int) -> str:
    """The name `swarm up` gives its i-th follower process."""
    return f"follower-{i}"


def faulted_nodes(followers: int, planner: bool, evaluator: bool) -> dict[str, str]:
    """Name → role of the nodes `swarm up` starts that a fault may apply at (the recorder never)."""
    return {"leader": "leader", **{follower_name(i): "follower" for i in range(followers)},
            **({"planner": "planner"} if planner else {}), **({"evaluator": "evaluator"} if evaluator else {})}


def launch(cfg: UpConfig, say) -> dict[str, Any]:
    from shared.qtable import SHM_DIR, SharedQTable, table_pages_note
    from shared.session import free_port

    check_out(cfg)
    run = cfg.run or uuid.uuid4().hex[:10]
    out = cfg.out / run
    table_name = f"flocking-{run}"
    if (SHM_DIR / table_name).exists():
        raise LaunchError(f"the shared table {table_name} exists already: a swarm of run {run} is running, or one "
                          "left it behind (`swarm clean` removes it once no process maps it); choose another --run")
    made = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LaunchError(f"cannot make the run folder {out}: {exc.strerror or exc}") from None
    port = free_port()
    proto = "tcp"
    if cfg.zenoh_config is not None:  # the file's protocol (tls, ...), on loopback, with our ports
        from shared.session import config_protocol

        proto = config_protocol(cfg.zenoh_config)
    endpoint = f"{proto}/127.0.0.1:{port}"
    # every node: the run, the Zenoh config file (used unchanged but for the endpoints given
    # here), the fault configuration (applied where each node receives; the recorder never is)
    common = ["--run", run, *(["--zenoh-config", str(cfg.zenoh_config), "--zenoh-mode", "peer"] if cfg.zenoh_config
                              else []),
              *(["--faults", cfg.faults] if cfg.faults is not None else [])]
    connect = ["--zenoh-listen", f"{proto}/127.0.0.1:0", "--zenoh-connect", endpoint]
    model = ["--model", cfg.model, "--seed", str(cfg.seed), "--steps", str(cfg.steps), "--episodes",
             str(cfg.episodes)]
    specs: list[tuple[str, str, list[str]]] = []
    rec_path = out / f"{run}.mcap"
    # linked, before they are ready, with the nodes that must hear them from the first tick: the recorder
    # (every message), the planner (the followers' transitions); Zenoh's gossip links the mesh meanwhile
    hear_all = ["--wait-peers", "recorder"] if cfg.recorder else []
    heard_by = [r for r, on in (("recorder", cfg.recorder), ("planner", cfg.planner)) if on]
    hear_followers = ["--wait-peers", ",".join(heard_by)] if heard_by else []
    if cfg.recorder:
        specs.append(("recorder", "recorder", [*common, "--node", "recorder", *connect, "--out", str(rec_path)]))
    if cfg.evaluator:
        ev_args = [*common, "--node", "evaluator", *connect, *hear_all, "--model", cfg.model, "--table", table_name,
                   "--stride", str(cfg.stride), "--settle-timeout", str(EVALUATOR_SETTLE)]
        if cfg.baseline:
            ev_args += ["--baseline", cfg.baseline]
        specs.append(("evaluator", "evaluator", ev_args))
    if cfg.planner:
        specs.append(("planner", "planner", [*common, "--node", "planner", *connect, *hear_all, *model, "--table",
                                             table_name, "--agents", str(cfg.planner_agents), "--budget",
                                             str(cfg.planner_budget), "--mode", cfg.planner_mode, "--alpha",
                                             cfg.alpha]))
    for i in range(cfg.followers):
        specs.append(("follower", follower_name(i), [*common, "--node", follower_name(i), *connect, *hear_followers,
                                                     *model, "--table", table_name, "--count", str(cfg.count),
                                                     "--first-id", str(i * cfg.count), "--alpha", cfg.alpha,
                                                     "--staleness", cfg.staleness]))
    wait_roles = ",".join(r for r, on in (("evaluator", cfg.evaluator), ("recorder", cfg.recorder),
                                          ("planner", cfg.planner)) if on)
    leader_args = [*common, "--node", "leader", "--zenoh-listen", endpoint, *model, "--clock", cfg.clock, "--speed",
                   str(cfg.speed), "--deadline", str(cfg.deadline), "--wait-followers", str(cfg.followers),
                   "--wait-nodes", wait_roles, "--table", table_name, "--eval-barrier",
                   str(cfg.stride if cfg.evaluator else 0), "--rejoin-timeout", str(cfg.rejoin_timeout)]
    if cfg.plan_barrier and cfg.planner:
        leader_args.append("--plan-barrier")
    if cfg.keep_awake:
        leader_args += ["--keep-awake", str(cfg.keep_awake)]
    procs: list[Proc] = []
    summary: dict[str, Any] = {"run": run, "table": table_name, "endpoint": endpoint, "recording": str(rec_path),
                               "out": str(out)}
    t0 = time.perf_counter()
    stopped_by_user = False
    env = node_env(cfg, os.environ)
    table = None
    listener: _Listener | None = None
    watched: dict[str, Any] = {"gammas": {}, "failed": None}
    signals = _Signals()  # Ctrl-C and SIGTERM stop the swarm cleanly
    signals.install()
    try:
        signals.enter()
        try:
            table = SharedQTable.create(table_name, run_id=run)
        except OSError as exc:  # taken meanwhile, or no room in /dev/shm: nothing started, no folder left
            if made:
                shutil.rmtree(out, ignore_errors=True)
            raise LaunchError(exc.strerror or str(exc)) from None
        signals.leave()
        summary["table_huge_kb"] = table.huge_kb()  # of the launcher's mapping: 0 if not in 2-MB pages
        if table.collapse_error is not None:
            print(f"swarm up: note: {table_pages_note(table)}", file=sys.stderr)
        # the leader listens; start it first so the others have an endpoint to connect to
        for role, name, args in [("leader", "leader", leader_args), *specs]:
            log = out / f"{name}.log"
            cmd = _node_cmd(role, args + cfg.extra.get(role, []))
            signals.enter()  # a node spawned is a node booked, to be stopped
            procs.append(Proc(role, name, _spawn(cmd, log, env), log, cmd))
            signals.leave()
            if role == "leader":
                time.sleep(0.5)
                signals.enter()  # the launcher's own session, before the others: it hears the first Γ
                listener = _Listener(run, endpoint, cfg)
                signals.leave()
        say(f"swarm {run}: {len(procs)} processes; leader on {endpoint}; table {table_name}; logs in {out}")
        _watch(procs, cfg, say, env, watched, listener)
        signals.enter()
    except KeyboardInterrupt:
        stopped_by_user = True
        say("interrupted: stopping every node")
    finally:
        signals.enter()  # the cleanup runs to its end
        _stop_all(procs, grace=5.0 if not stopped_by_user else 2.0)
        if listener is not None:
            listener.close()
        summary["pids"] = {p.name: p.popen.pid for p in procs}
        summary["exit_codes"] = {p.name: p.popen.returncode for p in procs}
        summary["restarts"] = {p.name: p.restarts for p in procs}
        summary["node_summaries"] = {p.name: _last_json(p.log) for p in procs}
        if table is not None:
            try:
                summary["final_table"] = str(_save_final(table, out, run, cfg))
            except OSError as exc:  # a full disk: the run's summary is still written (or printed) below
                summary.setdefault("errors", []).append(
                    f"cannot save the final table to {out / 'final_q.npz'} ({exc}); the table goes with the run's "
                    "shared memory")
            finally:
                table.close()
                table.unlink()
        signals.restore()
        summary["seconds"] = time.perf_counter() - t0
        summary["interrupted"] = stopped_by_user
        if stopped_by_user:
            summary["signal"] = signals.signum
        code = watched.get("leader_stopped")
        done = (summary["node_summaries"].get("leader") or {}).get("episodes")
        if code is not None and not stopped_by_user and done != cfg.episodes:  # cut short from outside: no success
            watched["failed"] = (f"the leader was stopped by a signal (exit code {code}) after "
                                 f"{'?' if done is None else done} of {cfg.episodes} episodes")
        if watched["failed"]:
            summary["failed"] = watched["failed"]
    if cfg.recorder:
        summary["recordings"] = [str(p) for p in recording_files(rec_path)]
    ev = summary["node_summaries"].get("evaluator") or {}
    summary["curve"] = merged_curve(watched["gammas"], ev.get("curve") or [])
    summary["leader"] = summary["node_summaries"].get("leader")
    if warnings := run_warnings(cfg, summary["node_summaries"]):
        summary["warnings"] = warnings
    for w in warnings:
        say(f"  warning: {w}")
    if summary["curve"]:
        summary["plots"] = {"learning_curve": curve_plot(summary["curve"], ev.get("baseline"), out, run, cfg, say)}
    try:
        _write_atomic(out / "summary.json", strict_json.dumps(summary, indent=1))
    except OSError as exc:
        summary.setdefault("errors", []).append(f"cannot write {out / 'summary.json'}: {exc}")
    return summary  # `swarm up` says its errors


def recording_files(first: Path) -> list[Path]:
    """The files of a run's recording: ``first`` and, after recorder restarts (``--new-file``),
    ``<stem>.1.mcap``, ``<stem>.2.mcap``, ... in the order they were written."""
    numbered = []
    for p in first.parent.glob(f"{first.stem}.*{first.suffix}"):
        middle = p.name[len(first.stem) + 1:len(p.name) - len(first.suffix)]
        if middle.isdigit():
            numbered.append((int(middle), p))
    return ([first] if first.exists() else []) + [p for _, p in sorted(numbered)]


def _write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file in its folder: a full disk leaves no half file."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def run_warnings(cfg: UpConfig, node_summaries: dict[str, dict | None]) -> list[str]:
    """What a finished run should be told about, from its nodes' summaries: a planner that made no
    pass (without --plan-barrier it plans only the episodes whose end it hears, so one that came
    up late in a short run may plan none, and the run learned as Q-flocking), and a leader that
    flew on without followers."""
    out = []
    pl = node_summaries.get("planner")
    if cfg.planner and pl is not None and not pl.get("passes"):
        out.append("the planner made no planning pass: this run learned as Q-flocking (it came up too late, or "
                   "heard no episode's end; --plan-barrier makes every episode wait for its pass)")
    ld = node_summaries.get("leader")
    if ld is not None and ld.get("episodes_alone_from") is not None:
        out.append(f"the leader flew on without followers from episode {ld['episodes_alone_from']} (none came back "
                   "within its --rejoin-timeout): those episodes taught nothing on line")
    return out


def merged_curve(live: dict[int, dict], final: list[dict]) -> list[dict]:
    """The learning curve of the run: what the evaluator reports in its summary, completed by the
    Γ messages the launcher saw published live (by episode; the evaluator's own points win), so
    that an evaluator that crashed, or was restarted in the middle of the run, costs nothing of
    what it had published."""
    by_ep = {int(p["episode"]): {k: p[k] for k in ("episode", "gamma_ave", "sigma", "n") if k in p}
             for p in live.values()}
    by_ep.update({int(p["episode"]): p for p in final})
    return [by_ep[e] for e in sorted(by_ep)]


def curve_plot(curve: list[dict], baseline: dict | None, out: Path, run: str, cfg: UpConfig, say) -> str | None:
    """The evaluator's learning curve as ``<out>/learning_curve.png`` (Γ_Ave against episode,
    with the baseline's Γ_Ave as a line when one was given); its path, or None (and a warning)
    if it could not be drawn: a plot never costs the run its summary."""
    try:
        from evaluation.plots import learning_curve_figure

        ep = [pt["episode"] for pt in curve]
        ga = [pt["gamma_ave"] for pt in curve]
        uavs = f"{cfg.followers} followers" if cfg.count == 1 else f"{cfg.followers} x {cfg.count} followers"
        name = f"swarm, {uavs}" + (f", {cfg.planner_agents:,} planner agents" if cfg.planner else "")
        path = learning_curve_figure({name: (ep, ga)}, out / "learning_curve.png",
                                     benchmark=baseline["gamma_ave"] if baseline else None,
                                     benchmark_label=baseline["name"] if baseline else "",
                                     title=f"Learning curve of run {run} ({cfg.model}, as the evaluator published it)")
        return str(path)
    except Exception as exc:  # noqa: BLE001 - any failure to draw is reported, never raised
        say(f"  warning: the learning-curve plot could not be drawn: {exc!r}")
        return None


class _Listener:
    """The launcher's own Zenoh session, subscribed to Γ, the clock and the nodes' liveliness. It
    is opened as soon as the leader is started, before the other nodes, so that it has joined
    the swarm before the first Γ is published (opened after every node, it sometimes missed a
    short run's live progress)."""

    def __init__(self, run: str, endpoint: str, cfg: UpConfig):
        import zenoh

        from shared.keys import Keys
        from shared.messages import MessageError, decode
        from shared.session import SessionSpec, build_config

        keys = Keys(run)
        self.events: list[tuple[str, dict]] = []
        self.came: dict[str, float] = {}  # node name -> when its liveliness token last appeared (launcher's clock)

        def events_of(schema: str):
            def on_sample(s):
                # a malformed message is no progress to show (the nodes count what they reject)
                with contextlib.suppress(MessageError):
                    self.events.append((schema, decode(s.payload.to_bytes(), schema, run)))
            return on_sample

        def on_alive(s):
            if s.kind == zenoh.SampleKind.PUT:
                self.came[str(s.key_expr).rsplit("/", 1)[-1]] = time.monotonic()

        proto = endpoint.split("/", 1)[0]
        spec = SessionSpec(listen=(f"{proto}/127.0.0.1:0",), connect=(endpoint,), config_file=cfg.zenoh_config,
                           override=("mode", "listen", "connect"))
        self.session = zenoh.open(build_config(spec))
        self.subs = [self.session.declare_subscriber(keys.gamma, events_of("gamma")),
                     self.session.declare_subscriber(keys.clock, events_of("clock")),
                     self.session.liveliness().declare_subscriber(f"{keys.base}/alive/**", on_alive, history=True)]

    def close(self) -> None:
        for s in self.subs:
            with contextlib.suppress(Exception):  # the session is closed next anyway
                s.undeclare()
        self.subs.clear()
        self.session.close()


def _watch(procs: list[Proc], cfg: UpConfig, say, env: dict[str, str], watched: dict[str, Any],
           listener: _Listener) -> None:
    """Print a live summary until the leader ends the run, then let the others finish. While the
    run lasts, a node that exits with an error is restarted, up to ``cfg.restart`` times.

    Fills ``watched``: ``gammas`` (episode → the Γ message last seen for it) and ``failed`` (why
    the run failed: its leader exited with an error and could not be restarted, after which the
    others are stopped within a few seconds). After the run's 'done', an evaluator or recorder
    whose liveliness token appeared only after it (restarted too late to hear it) is stopped at
    once instead of being waited for."""
    leader = next(p for p in procs if p.role == "leader")
    events, came = listener.events, listener.came
    t_done: float | None = None
    last_gamma = None
    warned: set[str] = set()
    t_no_followers: float | None = None  # since when every follower has been gone, none to be restarted
    ended = False  # the leader's 'done' went out: the run is over and nothing is restarted
    while True:
        lead_due, _, _ = restart_due(procs, ended, cfg.restart)
        if lead_due is False:
            code = leader.popen.returncode
            if code in STOP_STATUSES:  # stopped from outside (its own signal, not this launcher's)
                watched["leader_stopped"] = code
            elif code != 0 and not ended:
                watched["failed"] = f"the leader exited with code {code} before the end of the run" + (
                    f" ({leader.restarts} restarts)" if leader.restarts else
                    " (swarm up --restart N restarts it)")
                say(f"  {watched['failed']}; see {leader.log}: stopping the swarm")
            break  # the run has ended (or its leader cannot be restarted)
        if lead_due:
            _restart(leader, env, say)
        time.sleep(0.2)
        while events:
            kind, m = events.pop(0)
            if kind == "clock" and m["phase"] == "done":
                ended = True
                t_done = time.monotonic() if t_done is None else t_done
            if kind == "gamma":
                last_gamma = m
                watched["gammas"][m["episode"]] = m
                say(f"  episode {m['episode']:4d}  Γ_Ave {m['gamma_ave']:9.3f}  σ {m['sigma']:8.3f}")
            elif m["phase"] == "end" and (m["episode"] + 1) % max(1, cfg.episodes // 10) == 0:
                g = f"  (last Γ_Ave {last_gamma['gamma_ave']:.3f})" if last_gamma else ""
                say(f"  episode {m['episode'] + 1}/{cfg.episodes} done, {m['followers']} followers alive{g}")
        if ended or leader.popen.poll() is not None:
            continue  # the run is ending (or its leader is to be restarted first)
        _, due, exhausted = restart_due(procs, ended, cfg.restart)
        for p in due:
            _restart(p, env, say)
        for p in exhausted:
            if p.name not in warned:
                warned.add(p.name)
                say(f"  warning: {p.name} exited early (code {p.popen.returncode}); see {p.log}")
        for p in procs:
            if p.popen.poll() in STOP_STATUSES and p.name not in warned:
                warned.add(p.name)
                say(f"  warning: {p.name} was stopped by a signal (exit code {p.popen.returncode}) and left the run; "
                    "it is not restarted")
        followers = [p for p in procs if p.role == "follower"]
        if not (followers and all(p.popen.poll() is not None for p in followers)):
            t_no_followers = None
        elif t_no_followers is None:
            t_no_followers = time.monotonic()
        elif time.monotonic() - t_no_followers > NO_FOLLOWERS_GRACE:
            # nobody is left to learn on line, and nobody will come back (the grace lets a 'done' that
            # the followers heard before this launcher did arrive): the leader would fly on alone
            codes = ", ".join(f"{p.name} exit code {p.popen.returncode}" for p in followers)
            watched["failed"] = f"every follower has left the run ({codes}), and none is to be restarted"
            say(f"  {watched['failed']}: stopping the swarm")
            break
    # after the leader: the evaluator's last evaluation and the recorder's footer; the other
    # nodes end on the clock's 'done' (or, when faults may have lost it, once the leader is
    # gone), and are given a little while to do so before they are stopped
    if t_done is None:  # the leader has gone: its 'done' is out, or will never be
        t_done = time.monotonic()
    t_end = time.time() + (5 if watched["failed"] else 120)
    t_others = time.time() + (5 if watched["failed"] else OTHERS_GRACE)
    stopped: set[str] = set()

    def missed_done(p: Proc) -> bool:
        """An evaluator or recorder restarted too late to hear the run's 'done': its liveliness
        token (declared once its subscriptions are in place) came back only after it, or it is
        still running :data:`RESTARTED_GRACE` s after it (Zenoh may route a new subscription a
        moment after its token, so a token seen just before 'done' proves nothing)."""
        if p.restarts == 0:
            return False
        return came.get(p.name, -1.0) > t_done or time.monotonic() > t_done + RESTARTED_GRACE

    def waiting(p: Proc) -> bool:
        return p.popen.poll() is None and (p.role in ("evaluator", "recorder") or time.time() < t_others)

    while time.time() < t_end and any(waiting(p) for p in procs):
        time.sleep(0.2)
        while events:
            kind, m = events.pop(0)
            if kind == "clock" and m["phase"] == "done":
                t_done = min(t_done, time.monotonic())
            if kind == "gamma":
                watched["gammas"][m["episode"]] = m
                say(f"  final (episode {m['episode']})  Γ_Ave {m['gamma_ave']:9.3f}  σ {m['sigma']:8.3f}")
        for p in procs:
            if p.name in stopped or p.popen.poll() is not None:
                continue
            late = p.role not in ("evaluator", "recorder") and time.time() >= t_others
            if late or missed_done(p):
                # a follower or planner still running OTHERS_GRACE s after the end (it missed the 'done',
                # or a pass is long) is stopped now: the evaluator waits for the writers to leave
                stopped.add(p.name)
                say(f"  {p.name} came back after the run's end and cannot hear it: stopped" if not late else
                    f"  {p.name} is still running {OTHERS_GRACE:g} s after the run's end: stopped")
                try:
                    os.killpg(p.popen.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass


def _save_final(table, out: Path, run: str, cfg: UpConfig) -> Path:
    """Keep what the swarm learned: the final table as a policy file (`swarm evaluate` reads it)."""
    import numpy as np

    from .storage import save_q

    q = np.array(table.q)
    if not np.isfinite(q).all():
        q = np.nan_to_num(q, nan=0.0, posinf=0.0, neginf=0.0)
    meta = {"kind": "learned", "name": f"swarm[{run}]", "run": run, "episode": int(table.episode),
            "up": {k: (str(v) if isinstance(v, Path) else v) for k, v in cfg.__dict__.items()}}
    return save_q(out / "final_q.npz", q, meta, force=True)


def _stop_all(procs: list[Proc], grace: float) -> None:
    """SIGTERM every node still running, the recorder last: it records the others' last words
    (their final link counts and 'stopped' status) before it writes its footer. Each wave is given
    ``grace`` seconds, then SIGKILL."""
    for wave in ([p for p in procs if p.role != "recorder"], [p for p in procs if p.role == "recorder"]):
        for p in wave:
            if p.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):  # it ended meanwhile
                    os.killpg(p.popen.pid, signal.SIGTERM)
        t_end = time.time() + grace
        for p in wave:
            try:
                p.popen.wait(timeout=max(0.1, t_end - time.time()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):  # it ended meanwhile
                    os.killpg(p.popen.pid, signal.SIGKILL)
                p.popen.wait()


def _last_json(log: Path) -> dict | None:
    try:
        lines = log.read_text().strip().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        line = line.strip()
        if line.startswith("{"):
            try:
                return json.loads(line)
            except json.JSONDecodeError:
                continue
    return None
