"""The leader: flies the stochastic model, broadcasts its state and the command it will hold
at every tick (open point 2), and drives the episode clock.

Lockstep clock: each tick waits until every follower node that was alive at the start of the
episode and is still alive has acknowledged it (the live set comes from liveliness tokens, so
a dead follower drops out at once; one that joins mid-episode is waited for from the next
episode, the first it flies), or until the deadline. Real-time clock: one tick every 1/speed
seconds, whatever the followers do.

The table's episode counter holds the episode in progress, and once an episode has ended, the
next one: a leader restarted with ``--resume`` continues there (an episode cut short by the
crash is flown again from its first tick).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import threading
import time
from pathlib import Path

from swarm.grid import Q_SHAPE
from swarm.params import model_by_name
from swarm.trainer import LEADER, LearnerConfig, Trainer

from . import idler
from .common import LEASE_MARGIN, Node, add_common, add_model_args, load_faults


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p, "leader")
    add_model_args(p)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: as fast as the followers allow; realtime: --speed ticks per second.")
    p.add_argument("--speed", type=float, default=1.0,
                   help="Real-time speed factor: --clock realtime flies --speed ticks per second.")
    p.add_argument("--deadline", type=float, default=2.0,
                   help="Lockstep: the longest a tick waits for the followers' acknowledgements [s].")
    p.add_argument("--max-rate", type=float, default=0.0,
                   help="Lockstep: at most this many ticks per second, e.g. to watch a run or to soak it "
                        "(0: as fast as the followers allow).")
    p.add_argument("--keep-awake", type=int, default=0, metavar="N",
                   help="Lockstep: keep N CPUs from halting between the tick's messages with spinners at the lowest "
                        "priority (SCHED_IDLE; they run only when nothing else would), for the run's duration. "
                        "Raises the tick rate on virtual machines whose idle vCPUs wake slowly, at the price of "
                        "CPUs that show as busy (nodes/idler.py). 0: none (default).")
    p.add_argument("--wait-followers", type=int, default=0,
                   help="Before the first episode, wait until this many follower nodes are alive.")
    p.add_argument("--wait-nodes", default="",
                   help="Comma-separated roles that must be alive before the first episode (e.g. evaluator).")
    p.add_argument("--startup-timeout", type=float, default=60.0, help="Longest wait for --wait-* [s].")
    p.add_argument("--rejoin-timeout", type=float, default=20.0,
                   help="Lockstep with --wait-followers: when no follower is alive at an episode's start (all "
                        "crashed or left), wait this long for one to come back, e.g. restarted, before flying on "
                        "without followers [s].")
    p.add_argument("--table", default=None, help="Shared Q-table to record the episode counter in (optional).")
    p.add_argument("--create-table", action="store_true",
                   help="Create the shared Q-table --table (one node per terminal); the leader then owns it and "
                        "removes it when it ends. `swarm up` creates the table itself.")
    p.add_argument("--resume", action="store_true",
                   help="Restart the leader of a run in progress (after a crash): attach to the existing table "
                        "--table and continue at the episode counter in its header (an episode cut short is flown "
                        "again). If the table's creator has died, this leader takes over its ownership and removes "
                        "the table at the end. If the table is gone, it is re-created from --checkpoint. With "
                        "--create-table: resume if there is a table or checkpoint to resume from, else start afresh. "
                        "Give the run's other options unchanged.")
    p.add_argument("--checkpoint", default=None,
                   help="Save the table to this .npz file (atomically) every --checkpoint-every episodes, after the "
                        "last one and when the leader is stopped after flying some; --resume restores from it if the "
                        "table is gone. An existing file is replaced only with --resume (the run it continues) or "
                        "--overwrite-checkpoint.")
    p.add_argument("--overwrite-checkpoint", action="store_true",
                   help="Let a new run (no --resume) replace an existing --checkpoint file.")
    p.add_argument("--checkpoint-every", type=int, default=10,
                   help="Episodes between two checkpoints (with --checkpoint; default 10).")
    p.add_argument("--plan-barrier", action="store_true",
                   help="Lockstep: start episode e+1 only when a live planner has finished planning after episode e "
                        "(Algorithm 2's order; by default the planner runs concurrently and may skip episodes).")
    p.add_argument("--eval-barrier", type=int, default=0,
                   help="Lockstep: before every N-th episode, wait until a live evaluator has published Γ for it, "
                        "so that the curve is measured at the start of the episode (0: do not wait).")


def check_args(args: argparse.Namespace) -> None:
    """Reject bad values with one clear message before anything starts (no session, no table)."""
    def bad(msg: str) -> None:  # exit status 2, as every node's bad argument
        print(f"swarm node leader: {msg}", file=sys.stderr)
        raise SystemExit(2)

    try:
        model_by_name(args.model)
    except ValueError as exc:
        bad(str(exc))
    if args.episodes < 1 or args.steps < 1:
        bad("--episodes and --steps must be >= 1")
    if args.seed < 0:
        bad("--seed must be >= 0")
    if args.clock == "realtime" and not (args.speed > 0 and math.isfinite(args.speed)):
        bad("--speed must be > 0")
    if not (args.deadline > 0 and math.isfinite(args.deadline)):
        bad("--deadline must be > 0")
    if not (args.max_rate >= 0 and math.isfinite(args.max_rate)):
        bad("--max-rate must be >= 0")
    if args.wait_followers < 0 or not args.startup_timeout >= 0 or not args.rejoin_timeout >= 0:
        bad("--wait-followers, --startup-timeout and --rejoin-timeout must be >= 0")
    if args.eval_barrier < 0:
        bad("--eval-barrier must be >= 0")
    waitable = ("follower", "planner", "evaluator", "recorder")  # the roles that declare a liveliness token
    if unknown := [r for r in filter(None, args.wait_nodes.split(",")) if r not in waitable]:
        bad(f"--wait-nodes: {', '.join(unknown)} is not a role a leader can wait for ({', '.join(waitable)}; "
            "the router declares no token)")
    if not 0 <= args.keep_awake <= 256:
        bad("--keep-awake must be between 0 and 256")
    if args.checkpoint_every < 1:
        bad("--checkpoint-every must be >= 1")
    if (args.create_table or args.resume) and not args.table:
        bad("--create-table and --resume need --table NAME (e.g. flocking-<run>)")
    if args.table:
        from shared.table_header import validate_name

        try:
            validate_name(args.table)
        except ValueError as exc:
            bad(f"--table: {exc}")
    if args.checkpoint:
        if not args.table:
            bad("--checkpoint needs --table")
        ck = Path(args.checkpoint)
        if not ck.parent.is_dir():
            bad(f"--checkpoint: no such directory {str(ck.parent)!r}")
        if ck.is_dir():
            bad(f"--checkpoint: {str(ck)!r} is a directory")
        if not os.access(ck.parent, os.W_OK | os.X_OK):
            bad(f"--checkpoint: cannot write into {str(ck.parent)!r}")
        if ck.exists() and not args.resume and not args.overwrite_checkpoint:
            from shared.checkpoint import checkpoint_label

            bad(f"--checkpoint: {str(ck)!r} exists ({checkpoint_label(ck)}); a new run would replace it: give "
                "--resume to continue the run it holds, another file, or --overwrite-checkpoint to replace it")
    try:
        load_faults(getattr(args, "faults", None), args.run)  # a bad one ends the process here, clearly
    except ValueError as exc:
        bad(str(exc))


def open_table(name: str, run: str, *, create: bool, resume: bool, checkpoint: str | None):
    """The leader's handle on the shared table, the first episode to fly, and how it was opened.

    ``how`` is ``created`` (a fresh table, episode 0), ``attached`` (someone else's table, e.g.
    the launcher's, episode 0), ``resumed`` (``--resume``: the live creator keeps ownership),
    ``adopted`` (``--resume`` after the creator died: this leader becomes the owner) or
    ``restored`` (``--resume``, the segment was gone: re-created from the checkpoint). Raises
    ValueError with a clear message when there is nothing to resume from.
    """
    from shared.checkpoint import load_checkpoint
    from shared.qtable import SharedQTable

    if not resume:
        if create:
            return SharedQTable.create(name, run_id=run), 0, "created"
        return SharedQTable.attach(name, run_id=run, writer=False), 0, "attached"
    try:
        table = SharedQTable.adopt(name, run_id=run)
        return table, table.episode, "adopted"
    except PermissionError:  # its creator (a launcher, or a leader still running) keeps it
        table = SharedQTable.attach(name, run_id=run, writer=False)
        return table, table.episode, "resumed"
    except FileNotFoundError:
        pass
    if checkpoint and Path(checkpoint).is_file():
        try:
            ck = load_checkpoint(checkpoint)
        except (ValueError, OSError) as exc:
            raise ValueError(f"--resume: cannot restore from {checkpoint}: {exc}") from None
        if ck.run_id != run:
            raise ValueError(f"--resume: checkpoint {checkpoint} is from run {ck.run_id!r}, not {run!r}")
        if ck.shape != Q_SHAPE:
            raise ValueError(f"--resume: checkpoint {checkpoint} holds a table of shape {ck.shape}, not {Q_SHAPE}")
        table = SharedQTable.create(name, run_id=run, init=ck.q)
        table.episode = ck.episode
        return table, ck.episode, "restored"
    if create:
        return SharedQTable.create(name, run_id=run), 0, "created"
    raise ValueError(f"--resume: there is no table {name!r} to resume"
                     + (f" and no checkpoint {checkpoint}" if checkpoint else " (and no --checkpoint)"))




def other_leaders(node: Node, wait: float = 0.0) -> list[str]:
    """Names of the other leaders of this run that this node can see alive (their liveliness
    tokens), asked before its own token is declared. With ``wait`` > 0, asks again until they
    have gone or ``wait`` seconds have passed (a crashed leader's token goes once its peers see
    its links close)."""
    # this node's own token is declared later (ready()): any token seen is another leader's,
    # whatever its name (`swarm up` and a restarted leader both use the name "leader")
    return node.tokens_after(node.keys.alive_role("leader"), wait, "another leader's token")


class TickPump:
    """Lockstep ticks advanced by the thread that completes them (without --max-rate).

    The thread that books the last awaited ack (the ack subscription's, past the link's faults)
    publishes the next tick itself, so the tick's path has no hop to the main thread; the main
    thread calls :meth:`pump` at least every 50 ms as well, which advances a tick whose deadline
    has passed or whose awaited followers have all gone, and is woken once per episode, by
    ("episode_flown", ...) in the inbox. One thread advances at a time: a thread that finds the
    pump busy leaves a note (``pending``) that the busy one reads before it lets go, so no
    completion is lost, and one that re-enters it (an ack released by a fault in ticks while a
    tick is being published) returns at once, its completion handled by the loop it is in.

    It also keeps the acks of every tick (:meth:`book`) and decides when a tick is over
    (:meth:`settle`) for the main thread when that paces the ticks itself (``--max-rate``, the
    real-time clock).
    """

    def __init__(self, node, lead_tick, followers: set[str], steps: int, deadline: float, wait_followers: int):
        self.node, self.publish = node, lead_tick
        self.followers, self.steps, self.deadline, self.wait_followers = followers, steps, deadline, wait_followers
        self.acks: dict[tuple[int, int], set[str]] = {}
        # acks are booked under the links' lock, on Zenoh's thread or (acks held back by a fault in
        # ticks) inside node.put: never call node.put while holding acks_lock
        self.acks_lock = threading.Lock()
        self.awaited: dict = {"tick": None, "nodes": set()}  # the tick waited for, and from whom
        self.guard = threading.Lock()
        self.pending = False
        self.active = False
        self.done = threading.Event()
        self.e = self.k = 0
        self.expected: set[str] = set()
        self.t_deadline = 0.0
        self.ticks = self.timeouts = 0

    def fly(self, e: int, expected: set[str], handle) -> bool:
        """Fly episode e (its tick 0 published here); True once its last tick is acknowledged (or
        given up on), False if the node was stopped first. ``handle`` gets every other inbox item."""
        self.done.clear()
        with self.guard:
            self.e, self.expected, self.active = e, expected, True
            self._tick(0)
        self.pump()
        while not self.done.is_set() and not self.node.stop.is_set():
            item = self.node.get(max(0.0, min(0.05, self.t_deadline - time.perf_counter())))
            if item is not None and item[0] != "episode_flown":
                handle(item)
            self.pump()
        with self.guard:  # a tick being published by another thread goes out first; none after it
            self.active = False
        return self.done.is_set()

    def book(self, m: dict) -> None:
        """An ack, on the thread that receives it: booked, and once the awaited tick is complete the
        next tick goes out from this thread (:meth:`pump`), or, when the main thread paces the ticks
        (``--max-rate``, the real-time clock), the main thread is woken, once per tick."""
        key = (m["episode"], m["tick"])
        with self.acks_lock:
            got = self.acks.setdefault(key, set())
            got.add(m["node"])
            done = key == self.awaited["tick"] and self.awaited["nodes"] <= got
        if done:
            if self.active:
                self.pump()
            else:
                self.node.inbox.put(("tick_acked", {"episode": key[0], "tick": key[1]}, ""))

    def settle(self, key: tuple[int, int], expected: set[str], t_deadline: float) -> str | None:
        """Whether tick ``key`` is over: None while it waits for an ack; "complete" when every
        follower of ``expected`` still alive has acknowledged it, "nobody" when none of them is
        alive (a joiner starts at the next episode), "late" once ``t_deadline`` has passed. A tick
        that is over has its acks dropped."""
        waiting = expected & self.followers  # a follower that died meanwhile is no longer awaited
        with self.acks_lock:
            self.awaited["tick"], self.awaited["nodes"] = key, waiting
            complete = bool(waiting) and waiting <= self.acks.get(key, set())
        if complete:
            outcome = "complete"
        elif not waiting:  # (a follower that joins now starts at the next episode: no tick waits for it)
            outcome = "nobody"
        elif time.perf_counter() >= t_deadline:
            outcome = "late"
        else:
            return None
        self.forget(key)
        return outcome

    def forget(self, key: tuple[int, int]) -> None:
        """Drop the acks of tick ``key``; nothing is awaited until the next :meth:`settle`."""
        with self.acks_lock:
            self.acks.pop(key, None)
            self.awaited["tick"] = None

    def forget_before(self, episode: int) -> None:
        """Drop the late acks of every episode before ``episode``."""
        with self.acks_lock:
            for key in [key for key in self.acks if key[0] < episode]:
                del self.acks[key]

    def pump(self) -> None:
        """Advance as far as the acks allow (any thread)."""
        while True:
            self.pending = True
            if not self.guard.acquire(blocking=False):
                return  # the thread that holds the pump reads `pending` before it lets go
            try:
                self.pending = False
                self._advance()
            finally:
                self.guard.release()
            if not self.pending:
                return

    def _tick(self, k: int) -> None:
        self.k, self.t_deadline = k, time.perf_counter() + self.deadline
        self.publish(self.e, k)
        self.ticks += 1

    def _advance(self) -> None:
        while self.active and not self.done.is_set() and not self.node.stop.is_set():
            outcome = self.settle((self.e, self.k), self.expected, self.t_deadline)
            if outcome is None:
                return
            self.timeouts += outcome == "late"
            if self.k == self.steps:
                self.done.set()
                self.node.inbox.put(("episode_flown", {"episode": self.e}, ""))
                return
            self._tick(self.k + 1)


def run_from_args(args: argparse.Namespace) -> int:
    check_args(args)
    model = model_by_name(args.model)
    tr = Trainer(model, LearnerConfig(algorithm="q", followers=1, episodes=args.episodes, steps=args.steps,
                                      seed=args.seed))
    table, first, how = None, 0, None
    if args.table:
        try:
            table, first, how = open_table(args.table, args.run, create=args.create_table, resume=args.resume,
                                           checkpoint=args.checkpoint)
        except (FileExistsError, FileNotFoundError) as exc:  # before anything started: one line, exit status 2
            raise ValueError(str(exc)) from None
    try:
        node = Node(args, "leader")
        # with --resume, the crashed leader's token may stay until its lease runs out (a host lost)
        resume_wait = node.lease + LEASE_MARGIN if args.resume else 0.0
        rivals = other_leaders(node, wait=resume_wait)
        if rivals:
            node.close()
            raise SystemExit(f"swarm node leader: another leader of run {args.run} is alive ({', '.join(rivals)}): "
                             "stop it first; two leaders would drive one clock" + (
                                 f" (waited {resume_wait:g} s for it to go)" if args.resume else ""))
        if args.resume:  # said once no rival is left: a refused resumption resumes nothing
            print(f"[leader] resuming run {args.run} at episode {first} ({how} table {args.table})", file=sys.stderr)
        if how in ("created", "restored") and table.collapse_error is not None:
            from shared.qtable import table_pages_note

            print(f"[leader] note: {table_pages_note(table)}", file=sys.stderr)
    except BaseException:
        if table is not None:
            table.close()
            if how in ("created", "restored"):  # never remove the table of a run in progress
                table.unlink()
        raise
    followers = node.watch_alive("follower")
    others = {r: node.watch_alive(r) for r in filter(None, args.wait_nodes.split(","))}
    flight: dict = {"lead": None}  # the leader's flight of the episode in progress

    def publish_tick(e: int, k: int) -> None:
        """Broadcast tick k of episode e: the leader's state and command, and its transition of
        tick k − 1 (for the planner and the recorder, only while someone subscribes)."""
        lead = flight["lead"]
        row = lead[k]
        node.put(node.keys.leader_state, "leader_state", episode=e, tick=k, x=float(row[0]), y=float(row[1]),
                 psi=float(row[2]), roll=int(row[3]), command=int(row[4]), time=time.time())
        if k > 0 and node.heard(node.keys.leader_transition):
            prev = lead[k - 1]
            node.put(node.keys.leader_transition, "transition", node=node.name, agent="leader", follower=0,
                     episode=e, tick=k - 1, x=float(prev[0]), y=float(prev[1]), psi=float(prev[2]),
                     roll=int(prev[3]), action=int(prev[4]), x2=float(row[0]), y2=float(row[1]),
                     psi2=float(row[2]), end_roll=float(row[5]))

    pump = TickPump(node, publish_tick, followers, args.steps, args.deadline, args.wait_followers)
    gammas: set[int] = set()
    node.subscribe(node.keys.acks, "ack", handler=lambda m, _key: pump.book(m))
    evaluators = node.watch_alive("evaluator") if args.eval_barrier else set()
    if args.eval_barrier:
        node.subscribe(node.keys.gamma, "gamma")
    planners = node.watch_alive("planner") if args.plan_barrier else set()
    planned = {"episode": -1}
    if args.plan_barrier:
        node.subscribe(f"{node.keys.base}/status/*", "status")
    node.counters["first_episode"] = first
    node.counters["episodes"] = first  # the run's episodes done so far

    def handle(item) -> None:
        """Book-keeping for messages that arrive while the leader waits for something else."""
        if not item:
            return
        tag, m = item[0], item[1]
        if tag == "gamma":
            gammas.add(m["episode"])
        elif tag == "status" and m["role"] == "planner":
            planned["episode"] = max(planned["episode"], int(m["counters"].get("planned_episode", -1)))

    def checkpoint() -> None:
        if args.checkpoint and table is not None:
            t = time.perf_counter()
            try:
                table.checkpoint(args.checkpoint)
            except ValueError as exc:  # a table that could not be restored: the last good checkpoint stays
                node.counters["checkpoint_refused"] += 1
                print(f"[leader] {exc}; {args.checkpoint} is left as it was", file=sys.stderr)
                return
            except OSError as exc:  # a full disk, a folder gone read-only: the run goes on, the last one stays
                node.counters["checkpoint_failed"] += 1
                if node.counters["checkpoint_failed"] == 1:  # then counted (summary: checkpoint_failed)
                    print(f"[leader] checkpoint to {args.checkpoint} failed: {exc}; the run goes on, and "
                          f"{args.checkpoint} is left as it was", file=sys.stderr)
                return
            node.counters["checkpoints"] += 1
            node.counters["checkpoint_seconds"] += time.perf_counter() - t

    for key in (node.keys.leader_state, node.keys.leader_transition, node.keys.clock):
        node.publisher(key)  # declared before the run: Node.heard is then settled at its first tick
    node.ready()
    t_end = time.time() + args.startup_timeout

    def still_missing() -> list[str]:
        out = [f"{args.wait_followers - len(followers)} of {args.wait_followers} followers"] \
            if len(followers) < args.wait_followers else []
        return out + [role for role, alive in others.items() if not alive]

    said = time.time()
    while time.time() < t_end and not node.stop.is_set() and still_missing():
        node.get(0.05)
        if time.time() - said >= 10.0:  # a wait of a minute is not silent
            print(f"[leader] waiting for {', '.join(still_missing())} (up to {t_end - time.time():.0f} s more)",
                  file=sys.stderr, flush=True)
            said = time.time()
    startup_missing = [] if node.stop.is_set() else still_missing()
    if startup_missing:
        print(f"[leader] warning: still missing after --startup-timeout {args.startup_timeout:g} s: "
              f"{', '.join(startup_missing)}; flying without them", file=sys.stderr, flush=True)
    ticks = timeouts = 0
    lockstep = args.clock == "lockstep"
    pumped = lockstep and args.max_rate == 0  # ticks advanced by the thread that completes them (TickPump)
    plan_expected: set[str] = set()
    # (stopped after the episodes; should this process die first, each spinner sees it and exits)
    spinners = idler.start(args.keep_awake) if lockstep else []
    spun = 0  # the most spinners seen still spinning at the end of an episode
    t0, cpu0 = time.perf_counter(), time.process_time()
    alone = False  # flying on without followers, after waiting for one in vain
    alone_from: int | None = None  # the first episode flown so

    def wait_for_a_follower(e: int) -> bool:
        """Episode e would start with no follower alive, although --wait-followers asks for some:
        wait for one (a restarted follower joins at an episode's first tick), at most
        --rejoin-timeout s, saying so every 10 s. True if one came."""
        t_stop, said = time.time() + args.rejoin_timeout, 0.0
        while not followers and not node.stop.is_set() and time.time() < t_stop:
            if time.time() - said >= 10.0:
                print(f"[leader] no follower is alive: episode {e} waits for one (up to "
                      f"{t_stop - time.time():.0f} s more)", file=sys.stderr, flush=True)
                said = time.time()
            handle(node.get(0.05))
        return bool(followers)

    for e in range(first, args.episodes):
        if node.stop.is_set():
            break
        if lockstep and args.wait_followers and e > first:
            if followers:
                alone = False
            elif not alone and not wait_for_a_follower(e) and not node.stop.is_set():
                alone = True
                alone_from = e if alone_from is None else alone_from
                print(f"[leader] warning: no follower came back within --rejoin-timeout {args.rejoin_timeout:g} s;"
                      f" flying on from episode {e} without followers (one that joins starts at the next episode)",
                      file=sys.stderr, flush=True)
        # the barriers wait only for nodes that were alive when the awaited work began: a planner
        # or evaluator restarted meanwhile never saw its trigger and would never answer
        if args.plan_barrier and lockstep and e > first:
            t_wait = time.perf_counter() + 120.0
            while (plan_expected & planners) and planned["episode"] < e - 1 and time.perf_counter() < t_wait \
                    and not node.stop.is_set():
                handle(node.get(0.05))
        if args.plan_barrier:
            print(f"[leader] episode {e} starts; planner has planned up to {planned['episode']}", file=sys.stderr)
        tr.episode = e
        lead = tr._fly_leader(LEADER, use_model=False)  # the same flight as the in-process trainer's
        if table is not None:
            table.episode = e
        pump.forget_before(e)  # late acks of past episodes
        eval_expected = set(evaluators)
        node.put(node.keys.clock, "clock", episode=e, tick=0, phase="start", episodes=args.episodes,
                 steps=args.steps, followers=len(followers))
        if args.eval_barrier and lockstep and e % args.eval_barrier == 0:
            t_wait = time.perf_counter() + 60.0
            while (eval_expected & evaluators) and e not in gammas and time.perf_counter() < t_wait \
                    and not node.stop.is_set():
                handle(node.get(0.05))
        # the followers this episode waits for: those alive now (they get its first tick); a
        # follower that joins later waits for the next episode's first tick, so it is not awaited
        expected = set(followers)
        flight["lead"] = lead
        if pumped:
            flown = pump.fly(e, expected, handle)
            ticks, timeouts = pump.ticks, pump.timeouts
            if not flown:
                break  # stopped in the middle of an episode
        next_t = time.perf_counter()
        for k in range(args.steps + 1) if not pumped else ():
            if node.stop.is_set():
                break
            t_tick = time.perf_counter()
            publish_tick(e, k)
            ticks += 1
            if not lockstep:
                next_t += 1.0 / args.speed
                while not node.stop.is_set() and time.perf_counter() < next_t:
                    node.get(max(0.0, min(0.05, next_t - time.perf_counter())))
                continue
            deadline = t_tick + args.deadline
            while not node.stop.is_set():
                outcome = pump.settle((e, k), expected, deadline)
                if outcome is not None:
                    timeouts += outcome == "late"
                    break
                handle(node.get(max(0.0, min(deadline - time.perf_counter(), 0.05))))
            else:
                pump.forget((e, k))  # stopped while it waited
            if args.max_rate > 0:
                t_next = t_tick + 1.0 / args.max_rate
                while not node.stop.is_set() and time.perf_counter() < t_next:
                    handle(node.get(max(0.0, min(0.05, t_next - time.perf_counter()))))
        else:  # the episode ran to its end (not stopped)
            plan_expected = set(planners)
            node.put(node.keys.clock, "clock", episode=e, tick=args.steps, phase="end", episodes=args.episodes,
                     steps=args.steps, followers=len(followers))
            if table is not None:
                table.episode = e + 1
            node.counters["episodes"] = e + 1
            spun = max(spun, sum(p.poll() is None for p in spinners))
            node.counters["ticks"] = ticks
            node.counters["tick_timeouts"] = timeouts
            if (e + 1) % args.checkpoint_every == 0 or e + 1 == args.episodes:
                checkpoint()
            if (e + 1) % max(1, args.episodes // 20) == 0 or e + 1 == args.episodes:
                # progress for a node run in a terminal of its own (`swarm up` logs it), about 20 lines a run
                rate = f", {ticks / (time.perf_counter() - t0):.0f} ticks/s" if lockstep else ""
                print(f"[leader] episode {e + 1}/{args.episodes} flown, {len(followers)} followers alive{rate}",
                      file=sys.stderr, flush=True)
            node.status("running")
            continue
        break  # stopped in the middle of an episode
    if args.plan_barrier and lockstep and not node.stop.is_set():  # the last planning, before the final evaluation
        t_wait = time.perf_counter() + 120.0
        while (plan_expected & planners) and planned["episode"] < args.episodes - 1 \
                and time.perf_counter() < t_wait and not node.stop.is_set():
            handle(node.get(0.05))
    elapsed, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    idler.stop(spinners)
    stopped = node.stop.is_set()
    # 'done' names the episodes flown (all of them, or where a stop cut the run short): the evaluator's
    # final point is labelled with it
    node.put(node.keys.clock, "clock", episode=int(node.counters["episodes"]), tick=0, phase="done",
             episodes=args.episodes, steps=args.steps, followers=len(followers))
    if stopped and node.counters["episodes"] < args.episodes:
        if node.counters["episodes"] > first or how not in ("created", "attached"):
            checkpoint()  # a later --resume continues from here
        elif args.checkpoint:  # a new table with nothing flown: nothing to keep, and no file is replaced
            print(f"[leader] stopped before its first episode: no checkpoint written ({args.checkpoint} is left as "
                  "it was)", file=sys.stderr)
    time.sleep(0.2)
    if table is not None:
        table.close()
        if table.owner:
            table.unlink()
    node.close({"node": node.name, "role": "leader", "episodes": int(node.counters["episodes"]), "ticks": ticks,
                "tick_timeouts": timeouts, "seconds": elapsed, "ticks_per_s": ticks / elapsed if elapsed else 0.0,
                "cpu_seconds": cpu, "keep_awake": spun, "rejoin_timeout": args.rejoin_timeout,
                "first_episode": first, "table": how, "stopped": stopped, "startup_missing": startup_missing,
                "checkpoints": int(node.counters["checkpoints"]),
                "checkpoint_failed": int(node.counters["checkpoint_failed"]),
                # the episode from which it flew on without followers (--rejoin-timeout ran out), if any
                "episodes_alone_from": alone_from})
    return 0
