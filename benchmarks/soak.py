"""Soak test of the swarm emulator: a faulty swarm whose nodes are SIGKILLed and restarted at
random (seeded) for a set time, then an account of what was sent and what was received.

    python benchmarks/soak.py [--seconds 120] [--seed 0] [--followers 3] [--count 2]
                              [--kill-every 5] [--kill-roles follower,planner,recorder]

The swarm is started one node per process, as in docs/emulator.md ("One node per terminal"):
a leader that creates the table (``--create-table``, lockstep at most ``--max-rate`` ticks/s),
followers, a planner, an evaluator, a recorder that is killed like the others (restarted with
``--new-file``), and a second recorder, the *tap*, which is never killed: it is the soak's
instrument, the record of everything that was on the wire. Faults are injected on the leader's
broadcast and on the followers' transitions to the planner (``--faults`` replaces them). Every
``--kill-every`` seconds on average one node of ``--kill-roles`` is SIGKILLed and, after a short
pause, restarted with its command line unchanged (the leader with ``--resume``). At the end the
leader is stopped (SIGTERM) and every node must finish by itself.

The accounting of the followers' transitions ("nothing lost"), per follower *process* (node
name and pid, since a restarted follower starts its counters afresh):

- every status message a follower publishes carries ``sent_transition``, what it has sent so
  far. In the tap's recording (read in file order, which is the order of arrival), the
  transitions of that process recorded before each of its status messages must be exactly what
  that status says was sent, less what the tap counted as rejected. A mismatch at any status
  is a loss (or a duplicate) and fails the soak;
- a follower that is SIGKILLed cannot report what it sent after its last status: what the tap
  received of it after that status is the *unreported tail*. A follower publishes its status
  at least once a second, so the tail is at most ``count × (max_rate + 2)`` transitions (one
  second and one tick of lockstep capped at ``--max-rate``); a larger tail fails the soak.
  What such a follower sent after its last status and nobody received cannot be known: that
  is the bound of the accounting;
- the same check runs on every file of the recorder that is killed, between consecutive
  status messages of one follower process inside that file: while it was alive, up to its last
  complete chunk, it lost nothing. Every file must be readable by ``evaluation.analyze``; the
  files of killed recorders end without a footer, the last one is complete;
- the planner's receiving links count what the faults injected: offered + duplicated must equal
  delivered + dropped + pending on every link (its last published counters).

Also checked: the run's episodes go on through every crash, the leader never waited a tick
out for a dead follower (``tick_timeouts``), every node ends by itself with status 0, the
final checkpoint of the table holds no NaN or inf, and nothing is left in /dev/shm.

Prints its figures and ends with one JSON line; exits with 1 if anything does not add up.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ROLES = ("follower", "planner", "recorder", "evaluator", "leader")
STATUS_PERIOD = 1.0
"""A follower publishes its status when more than this many seconds have passed (nodes/follower.py)."""
DEFAULT_FAULTS = """seed = {seed}
[[link]]
link = "leader->follower"
loss = 0.2
latency = 1
[[link]]
link = "follower->planner"
loss = 0.05
duplicate = 0.01
reorder = 0.01
"""


# --- reading a recording in the order it was written ----------------------------------------
def read_in_order(path: Path) -> tuple[list[tuple[str, dict]], bool, str | None]:
    """Every message of an MCAP file as (topic, decoded JSON), in file order (the recorder's
    order of arrival); reads a truncated file up to its last complete chunk. Returns the
    messages, whether the file has its footer, and why reading stopped early (if it did)."""
    from mcap.records import Channel, Footer, Message
    from mcap.stream_reader import StreamReader

    out: list[tuple[str, dict]] = []
    topics: dict[int, str] = {}
    complete, error = False, None
    with open(path, "rb") as f:
        try:
            for r in StreamReader(f, validate_crcs=True, record_size_limit=None).records:
                if isinstance(r, Channel):
                    topics[r.id] = r.topic
                elif isinstance(r, Message):
                    out.append((topics[r.channel_id], json.loads(r.data)))
                elif isinstance(r, Footer):
                    complete = True
        except Exception as exc:  # noqa: BLE001 - a crashed recorder's file ends inside a record
            error = f"{type(exc).__name__}: {exc}"
    return out, complete, error


@dataclass
class Incarnation:
    """One follower process, as seen in one recording."""

    node: str
    pid: int
    first_sent: int
    last_sent: int = 0
    since_status: int = 0
    """Transitions recorded since its last status message (after the last one: the tail)."""
    received: int = 0
    checked: int = 0
    """Sends covered by the status-to-status check (the sum of the checked intervals)."""
    state: str = ""
    statuses: int = 0


def account(messages: list[tuple[str, dict]], base: str) -> tuple[dict[tuple[str, int], Incarnation], list[dict],
                                                                  Counter]:
    """Follow every follower process through a recording: at each of its status messages, the
    transitions recorded since its previous status must equal the increase of its
    ``sent_transition`` counter. Returns the processes, the mismatches found, and per node the
    transitions recorded before any status of that node (which cannot be attributed: in the
    file of a recorder started in the middle of a run, and nowhere else)."""
    incs: dict[tuple[str, int], Incarnation] = {}
    current: dict[str, tuple[str, int]] = {}
    mismatches: list[dict] = []
    orphans: Counter = Counter()
    for topic, m in messages:
        rest = topic[len(base) + 1:].split("/")
        if rest[0] == "status" and m.get("role") == "follower":
            key = (m["node"], int(m["pid"]))
            sent = int(m["counters"].get("sent_transition", 0))
            inc = incs.get(key)
            if inc is None:
                inc = incs[key] = Incarnation(m["node"], int(m["pid"]), first_sent=sent, last_sent=sent)
                current[m["node"]] = key
            else:
                if sent - inc.last_sent != inc.since_status:
                    mismatches.append({"node": inc.node, "pid": inc.pid, "status": inc.statuses,
                                       "sent": sent - inc.last_sent, "recorded": inc.since_status})
                inc.checked += sent - inc.last_sent
            inc.last_sent, inc.since_status, inc.state = sent, 0, m["state"]
            inc.statuses += 1
        elif rest[0] == "follower" and rest[-1] == "transition":
            key = current.get(rest[1])
            if key is None:
                orphans[rest[1]] += 1  # before any status of its node: cannot be attributed
                continue
            inc = incs[key]
            inc.since_status += 1
            inc.received += 1
    return incs, mismatches, orphans


def last_json(path: Path) -> dict | None:
    try:
        lines = [ln for ln in path.read_text().splitlines() if ln.startswith("{")]
        return json.loads(lines[-1]) if lines else None
    except (OSError, ValueError):
        return None


# --- the swarm ------------------------------------------------------------------------------
class Swarm:
    """The soak's processes: start, kill and restart them by name, and keep their logs."""

    def __init__(self, out: Path, cmds: dict[str, list[str]], roles: dict[str, str]):
        self.out = out
        self.cmds = cmds
        self.roles = roles
        self.procs: dict[str, subprocess.Popen] = {}
        self.history: list[tuple[str, subprocess.Popen, Path]] = []
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1"}

    def start(self, name: str, *extra: str) -> subprocess.Popen:
        n = sum(1 for h in self.history if h[0] == name)
        log = self.out / f"{name}.{n}.log"
        with open(log, "w") as fh:
            p = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", *self.cmds[name], *extra],
                                 stdout=fh, stderr=subprocess.STDOUT, env=self.env, cwd=ROOT, start_new_session=True)
        self.procs[name] = p
        self.history.append((name, p, log))
        return p

    def kill(self, name: str) -> int:
        p = self.procs[name]
        try:
            os.kill(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait(timeout=60)
        return p.pid

    def stop_all(self) -> list[str]:
        """Stop what is still running (SIGTERM, then SIGKILL); return their names."""
        late = [n for n, p in self.procs.items() if p.poll() is None]
        for n in late:
            os.kill(self.procs[n].pid, signal.SIGTERM)
        for n in late:
            try:
                self.procs[n].wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(self.procs[n].pid, signal.SIGKILL)
                self.procs[n].wait()
        return late


class Observer:
    """The soak's own view of the run, for its progress lines and to know who is alive."""

    def __init__(self, run: str, endpoint: str):
        from shared.messages import decode
        from shared.session import SessionSpec, open_session

        self.run = run
        self.lock = threading.Lock()
        self.alive: set[str] = set()
        self.episode = -1
        self.session = open_session(SessionSpec(connect=(endpoint,)))

        def on_clock(sample) -> None:
            m = decode(sample.payload.to_bytes(), "clock", run)
            if m["phase"] == "end":
                with self.lock:
                    self.episode = max(self.episode, m["episode"])

        def on_alive(sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            with self.lock:
                (self.alive.add if str(sample.kind).endswith("PUT") else self.alive.discard)(name)

        self.subs = [self.session.declare_subscriber(f"flock/{run}/clock", on_clock),
                     self.session.liveliness().declare_subscriber(f"flock/{run}/alive/**", on_alive, history=True)]

    def is_alive(self, name: str) -> bool:
        with self.lock:
            return name in self.alive

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def wait_until(pred, timeout: float) -> bool:
    t_end = time.time() + timeout
    while time.time() < t_end:
        if pred():
            return True
        time.sleep(0.1)
    return pred()


# --- main -----------------------------------------------------------------------------------
def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--seconds", type=float, default=120.0, help="How long to soak before stopping the leader.")
    ap.add_argument("--seed", type=int, default=0, help="Seed of the kills, the faults and the run.")
    ap.add_argument("--followers", type=int, default=3, help="Follower processes.")
    ap.add_argument("--count", type=int, default=2, help="UAVs per follower process.")
    ap.add_argument("--steps", type=int, default=10, help="Steps per episode.")
    ap.add_argument("--max-rate", type=float, default=50.0, help="Lockstep ticks per second, at most.")
    ap.add_argument("--kill-every", type=float, default=5.0, help="Mean seconds between two kills.")
    ap.add_argument("--kill-roles", default="follower,planner,recorder",
                    help=f"Comma-separated roles to kill, from {','.join(ROLES)}.")
    ap.add_argument("--faults", default=None,
                    help="Fault configuration (TOML file or inline); default: loss and latency on leader->follower, "
                         "loss, duplicates and reordering on follower->planner.")
    ap.add_argument("--planner-agents", type=int, default=5000, help="Simulated followers per planning pass.")
    ap.add_argument("--out", default=None, help="Folder for logs and recordings (default: a temporary one, removed "
                                               "unless something fails).")
    a = ap.parse_args(argv)
    roles = [r for r in a.kill_roles.split(",") if r]
    bad = [r for r in roles if r not in ROLES]
    if bad or not roles:
        ap.error(f"--kill-roles: unknown roles {bad}; choose from {','.join(ROLES)}")
    a.kill_roles = roles
    if not (a.seconds > 0 and a.kill_every > 0 and a.max_rate > 0) or a.followers < 1 or a.count < 1 \
            or a.steps < 1 or a.seed < 0 or a.planner_agents < 1:
        ap.error("--seconds, --kill-every and --max-rate must be > 0; --followers, --count, --steps and "
                 "--planner-agents >= 1; --seed >= 0")
    from shared.faults import load_config

    a.faults = a.faults if a.faults is not None else DEFAULT_FAULTS.format(seed=a.seed)
    try:
        load_config(a.faults)
    except (ValueError, OSError) as exc:
        ap.error(f"--faults: {exc}")
    return a


def main(argv: list[str] | None = None) -> int:
    a = parse(argv)
    from shared.qtable import SHM_DIR
    from shared.session import free_port

    run = f"soak{os.getpid()}"
    table = f"flocking-{run}"
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="soak-"))
    out.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    ck = out / "table.npz"
    rec_out, tap_out = out / f"{run}.mcap", out / f"{run}-tap.mcap"
    episodes = 10_000_000  # more than the soak will fly: it ends when the leader is stopped
    model = ["--episodes", str(episodes), "--steps", str(a.steps), "--seed", str(a.seed)]
    common = ["--run", run, "--faults", a.faults]
    connect = [*common, "--zenoh-connect", ep]
    cmds = {
        "leader": ["leader", *common, "--node", "leader", "--zenoh-listen", ep, *model, "--table", table,
                   "--create-table", "--checkpoint", str(ck), "--checkpoint-every", str(episodes),
                   "--wait-followers", str(a.followers), "--wait-nodes", "planner,evaluator,recorder",
                   "--max-rate", str(a.max_rate), "--deadline", "5"],
        "planner": ["planner", *connect, "--node", "planner", *model, "--table", table, "--agents",
                    str(a.planner_agents), "--budget", "2"],
        "evaluator": ["evaluator", *connect, "--node", "evaluator", "--table", table, "--trajectories", "100",
                      "--stride", "10"],
        "recorder": ["recorder", *connect, "--node", "recorder", "--out", str(rec_out), "--new-file",
                     "--wait-nodes", "2"],
        "tap": ["recorder", *connect, "--node", "tap", "--out", str(tap_out), "--wait-nodes", "30"],
    }
    roles = {"leader": "leader", "planner": "planner", "evaluator": "evaluator", "recorder": "recorder",
             "tap": "recorder"}
    for i in range(a.followers):
        cmds[f"f{i}"] = ["follower", *connect, "--node", f"f{i}", "--first-id", str(i * a.count), "--count",
                         str(a.count), *model, "--table", table]
        roles[f"f{i}"] = "follower"
    sw = Swarm(out, cmds, roles)
    rng = random.Random(a.seed)
    kills: list[dict[str, Any]] = []
    problems: list[str] = []
    obs = None
    t0 = time.time()
    say(f"soak {run}: {a.seconds:g} s, {a.followers} followers x {a.count} UAVs, killing "
        f"{','.join(a.kill_roles)} every ~{a.kill_every:g} s (seed {a.seed}); files in {out}")
    try:
        sw.start("leader")
        time.sleep(0.5)
        obs = Observer(run, ep)
        for name in ("tap", "recorder", "evaluator", "planner", *(f"f{i}" for i in range(a.followers))):
            sw.start(name)
        if not wait_until(lambda: obs.episode >= 0, 180):
            raise SystemExit("the swarm did not fly its first episode within 180 s; see the logs in " + str(out))
        t_soak = time.time()
        t_stop = t_soak + a.seconds
        next_kill = t_soak + rng.uniform(0.5, 1.5) * a.kill_every
        last_report = t_soak
        while time.time() < t_stop:
            time.sleep(0.1)
            if time.time() - last_report > 10:
                last_report = time.time()
                say(f"  {time.time() - t_soak:6.1f} s: episode {obs.episode}, {len(kills)} kills")
            if time.time() < next_kill:
                continue
            role = rng.choice(a.kill_roles)
            name = rng.choice(sorted(n for n, r in roles.items() if r == role and n != "tap"))
            episode = obs.episode
            pid = sw.kill(name)
            time.sleep(rng.uniform(0.2, 1.0))
            sw.start(name, *(["--resume"] if role == "leader" else []))
            kills.append({"t": round(time.time() - t_soak, 2), "role": role, "node": name, "pid": pid,
                          "episode": episode, "new_pid": sw.procs[name].pid})
            say(f"  {time.time() - t_soak:6.1f} s: killed {name} (pid {pid}) at episode {episode}; restarted")
            next_kill = time.time() + rng.uniform(0.5, 1.5) * a.kill_every
        # every node up again before the end, so that each hears the clock's 'done'
        if not wait_until(lambda: all(obs.is_alive(n) for n in cmds), 120):
            problems.append(f"not every node was alive at the end: {sorted(n for n in cmds if not obs.is_alive(n))}")
        soaked = time.time() - t_soak
        sw.procs["leader"].send_signal(signal.SIGTERM)
        for name, p in sw.procs.items():
            try:
                p.wait(timeout=120)
            except subprocess.TimeoutExpired:
                problems.append(f"{name} did not end within 120 s of the leader's stop")
                break
    finally:
        late = sw.stop_all()
        if obs is not None:
            obs.close()
        left_shm = [n for n in os.listdir(SHM_DIR) if run in n]
        for n in left_shm:
            os.unlink(SHM_DIR / n)
    if late:
        problems.append(f"stopped by force at the end: {late}")
    codes = {name: p.returncode for name, p in sw.procs.items()}
    if any(c != 0 for c in codes.values()):
        problems.append(f"exit codes at the end: {codes}")
    if left_shm:
        problems.append(f"left in /dev/shm: {left_shm}")
    # "--": the pattern starts with a dash, which pgrep would otherwise take for an option
    pg = subprocess.run(["pgrep", "-af", "--", f"--run {run} "], capture_output=True, text=True)
    if pg.returncode not in (0, 1):
        problems.append(f"pgrep failed: {pg.stderr.strip()}")
    left = pg.stdout
    if [ln for ln in left.splitlines() if "pgrep" not in ln]:
        problems.append(f"processes left: {left}")
    res = analyse(a, run, out, tap_out, rec_out, ck, sw, kills, problems)
    res.update(seconds=round(soaked, 1), wall_seconds=round(time.time() - t0, 1), seed=a.seed, out=str(out),
               kill_roles=a.kill_roles, followers=a.followers, count=a.count, max_rate=a.max_rate, ok=not problems,
               problems=problems)
    report(res)
    print(json.dumps(res))
    if not problems and not a.out:
        shutil.rmtree(out, ignore_errors=True)
    return 0 if not problems else 1


def analyse(a, run, out, tap_out, rec_out, ck, sw, kills, problems) -> dict[str, Any]:
    from evaluation.analyze import analyze
    from shared.checkpoint import load_checkpoint

    base = f"flock/{run}"
    res: dict[str, Any] = {"kills": len(kills), "restarts": dict(Counter(k["role"] for k in kills)),
                           "kill_log": kills}
    # the tap: the whole run
    msgs, complete, error = read_in_order(tap_out)
    if not complete:
        problems.append(f"the tap's recording is incomplete: {error}")
    tap = last_json(sorted(out.glob("tap.*.log"))[-1]) or {}
    counts = Counter(t for t, _ in msgs)
    by_analyze = {t: d["count"] for t, d in analyze(tap_out)["topics"].items()}
    if {t: n for t, n in counts.items() if not t.endswith("_liveliness")} != \
            {t: n for t, n in by_analyze.items() if not t.endswith("_liveliness")}:
        problems.append("the tap's per-topic counts differ between evaluation.analyze and the in-order reader")
    clocks = [m for t, m in msgs if t == f"{base}/clock"]
    ends = {m["episode"] for m in clocks if m["phase"] == "end"}
    starts = Counter(m["episode"] for m in clocks if m["phase"] == "start")
    res["episodes"] = {"completed": len(ends), "last": max(ends, default=-1),
                       "flown_again": sorted(e for e, n in starts.items() if n > 1)}
    if ends != set(range(len(ends))):
        problems.append(f"episodes without an end: {sorted(set(range(max(ends, default=-1) + 1)) - ends)}")
    incs, mismatches, orphans = account(msgs, base)
    tap_rejected = int(tap.get("rejected", 0) or 0)
    tail_bound = a.count * (int(a.max_rate * STATUS_PERIOD) + 2)
    sent = sum(i.last_sent for i in incs.values())
    tails = {f"{i.node}/{i.pid}": i.since_status for i in incs.values() if i.since_status}
    received = sum(i.received - i.since_status for i in incs.values())
    lost = sent - received
    missed_start = [f"{i.node}/{i.pid}" for i in incs.values() if i.first_sent != 0]
    res["transitions"] = {
        "follower_processes": len(incs), "sent_reported": sent, "received_by_tap": received,
        "dropped_counted_by_tap": tap_rejected, "lost": lost, "mismatches": mismatches[:20],
        "unreported_tail": sum(tails.values()), "max_tail": max(tails.values(), default=0),
        "tail_bound": tail_bound, "killed_processes_with_tail": len(tails)}
    if mismatches:
        problems.append(f"{len(mismatches)} status messages whose sent_transition differs from what the tap recorded")
    if lost != 0 and not (0 < lost <= tap_rejected):
        problems.append(f"transitions: {sent} sent, {received} received by the tap, {tap_rejected} counted dropped")
    if missed_start or orphans:
        problems.append(f"the tap missed the first status of {missed_start or dict(orphans)}")
    for i in incs.values():
        if i.state == "stopped" and i.since_status:
            problems.append(f"{i.node}/{i.pid} stopped cleanly but {i.since_status} transitions follow its last status")
        if i.since_status > tail_bound:
            problems.append(f"{i.node}/{i.pid}: an unreported tail of {i.since_status} > the bound {tail_bound}")
    # the killed recorder's files
    files = [rec_out, *sorted(out.glob(f"{run}.*.mcap"), key=lambda p: int(p.stem.split(".")[-1]))]
    files = [f for f in files if f.exists()]
    recs = []
    for n, path in enumerate(files):
        try:
            info = analyze(path)
        except Exception as exc:  # noqa: BLE001 - unreadable is a failure, reported
            problems.append(f"{path.name}: evaluation.analyze cannot read it: {exc}")
            continue
        m2, _, _ = read_in_order(path)
        incs2, mm2, _ = account(m2, base)  # a file may begin in the middle of a process's life
        last = n == len(files) - 1
        recs.append({"file": path.name, "messages": info["messages"], "truncated": info["truncated"],
                     "checked_transitions": sum(i.checked for i in incs2.values()), "mismatches": len(mm2)})
        if mm2:
            problems.append(f"{path.name}: {len(mm2)} mismatches between statuses and recorded transitions")
        if info["truncated"] == last:
            problems.append(f"{path.name}: truncated={info['truncated']}, but it is "
                            f"{'the last' if last else 'a killed recorder' + chr(39) + 's'} file")
    res["recordings"] = recs
    res["transitions"]["checked_in_killed_recorders_files"] = sum(r["checked_transitions"] for r in recs)
    # faults: the last link counters of every process (a node's counters restart with its process)
    current: dict[str, int] = {}
    last_links: dict[tuple[str, int], list[dict]] = {}
    for t, m in msgs:
        if t.startswith(f"{base}/status/"):
            current[m["node"]] = m["pid"]
        elif t.startswith(f"{base}/links/") and m["node"] in current:
            last_links[(m["node"], current[m["node"]])] = m["links"]
    injected: Counter = Counter()
    planner: Counter = Counter()
    bad_links = []
    for (node, pid), rows in last_links.items():
        for r in rows:
            if r["rule"]:
                for c in ("offered", "dropped", "duplicated", "reordered", "delayed", "delivered", "pending"):
                    injected[c] += r[c]
            if r["offered"] + r["duplicated"] != r["delivered"] + r["dropped"] + r["pending"]:
                bad_links.append(f"{node}/{pid} {r['key']}")
            if roles_of(sw, node) == "planner" and r["key"].endswith("/transition") and "/follower/" in r["key"]:
                for c in ("offered", "dropped", "delivered"):
                    planner[c] += r[c]
    res["faults"] = dict(injected)
    res["planner_follower_transitions"] = dict(planner)
    if bad_links:
        problems.append(f"links whose counts do not add up: {bad_links[:10]}")
    # the leader
    lead_status = {}
    for t, m in msgs:
        if t == f"{base}/status/leader":
            lead_status[m["pid"]] = m["counters"]
    res["tick_timeouts"] = int(sum(c.get("tick_timeouts", 0) for c in lead_status.values()))
    if res["tick_timeouts"]:
        problems.append(f"the leader waited {res['tick_timeouts']} ticks out")
    # the table
    try:
        q = load_checkpoint(ck)  # rejects NaN and inf
        res["table"] = {"episode": q.episode, "nonzero": int((q.q != 0).sum()), "finite": True}
    except (ValueError, OSError) as exc:
        problems.append(f"final checkpoint: {exc}")
    return res


def roles_of(sw: Swarm, node: str) -> str | None:
    return sw.roles.get(node)


def report(r: dict[str, Any]) -> None:
    tr = r["transitions"]
    print(f"soak: {r['seconds']} s with {r['followers']} followers x {r['count']} UAVs, seed {r['seed']}, "
          f"lockstep <= {r['max_rate']:g} ticks/s")
    print(f"episodes completed: {r['episodes']['completed']} (flown again after a leader restart: "
          f"{r['episodes']['flown_again']})")
    print(f"kills and restarts: {r['kills']} {r['restarts']}; leader ticks waited out: {r['tick_timeouts']}")
    f = r.get("faults", {})
    print(f"faults injected on the faulted links: {f.get('offered', 0)} offered, {f.get('dropped', 0)} dropped, "
          f"{f.get('duplicated', 0)} duplicated, {f.get('reordered', 0)} reordered, {f.get('delayed', 0)} delayed")
    p = r.get("planner_follower_transitions", {})
    print(f"planner, follower transitions: {p.get('offered', 0)} received, {p.get('dropped', 0)} dropped by faults, "
          f"{p.get('delivered', 0)} delivered")
    print(f"transitions of {tr['follower_processes']} follower processes: {tr['sent_reported']} sent (last statuses),"
          f" {tr['received_by_tap']} received by the tap before them, {tr['dropped_counted_by_tap']} counted "
          f"dropped -> lost {tr['lost']}; status mismatches {len(tr['mismatches'])}")
    print(f"unreported tails of killed followers: {tr['unreported_tail']} transitions in "
          f"{tr['killed_processes_with_tail']} processes, at most {tr['max_tail']} (bound {tr['tail_bound']})")
    print(f"killed recorder's files: {len(r['recordings'])}, {tr['checked_in_killed_recorders_files']} transitions "
          f"checked status to status: " + ", ".join(f"{x['file']} {x['messages']} msgs"
                                                    f"{' (truncated)' if x['truncated'] else ''}"
                                                    for x in r["recordings"]))
    if "table" in r:
        print(f"table: final checkpoint at episode {r['table']['episode']}, finite, {r['table']['nonzero']} "
              "cells learned")
    print("OK" if r["ok"] else "FAILED: " + "; ".join(r["problems"]))


if __name__ == "__main__":
    sys.exit(main())
