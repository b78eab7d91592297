"""What every node shares: its command-line options, its Zenoh session, its liveliness
token, its status messages, validated subscriptions with the faults of their links (the
receiving side of every link, ``shared.faults.ReceivingLinks``) and the links' counters, and
a clean stop on SIGTERM/SIGINT."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import queue
import signal
import sys
import threading
import time
import traceback
import weakref
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from shared.faults import FaultConfig, ReceivingLinks, load_config, rules_for_other_runs
from shared.keys import Keys, check_node, check_run
from shared.messages import LINKS_PER_MESSAGE, WIRES, MessageError, decode, encode, encode_wire
from shared.session import open_session, spec_from
from swarm.params import seed_arg

PUB_QOS = {"congestion_control": zenoh.CongestionControl.BLOCK}
"""Publishers block rather than drop when a subscriber falls behind: the emulated links are
lossless unless faults are injected on purpose (Zenoh's default drops under congestion)."""
_OPEN: weakref.WeakSet = weakref.WeakSet()
"""The nodes of this process whose session is open (:func:`abandon_open_nodes`)."""
FLUSH_TIMEOUT = 10.0
"""Longest wait [s] of a closing node for the recorders to have received all it sent."""
LINKS_PERIOD = 1.0
"""Seconds between two publications of a node's link counters (and one more at the end)."""
PARENT_ENV = "FLOCK_PARENT_PID"
"""Set by `swarm up` for its nodes: the launcher's pid (a node stops once its parent is another)."""
PARENT_POLL = 0.5
"""Seconds between two looks at the node's parent."""
LEADER_GRACE = float(os.environ.get("FLOCK_LEADER_GRACE", "3.0"))
"""A node whose clock link is faulted (so that the leader's 'done' may never arrive) stops
once the leader has been gone this long [s]."""


def add_common(p: argparse.ArgumentParser, role: str) -> None:
    p.add_argument("--run", required=True, help="Run id: the namespace flock/<run>/ of every key.")
    p.add_argument("--node", default=None, help=f"Node name (default: {role}-<pid>).")
    p.add_argument("--zenoh-mode", default=None, help="peer (default), client or router; env FLOCK_ZENOH_MODE.")
    p.add_argument("--zenoh-listen", default=None,
                   help="Comma-separated endpoints to listen on (default tcp/127.0.0.1:0); env FLOCK_ZENOH_LISTEN.")
    p.add_argument("--zenoh-connect", default=None,
                   help="Comma-separated endpoints to connect to; env FLOCK_ZENOH_CONNECT.")
    p.add_argument("--zenoh-config", default=None,
                   help="A Zenoh config file, used unchanged (TLS, authentication, ...) but for a mode or endpoints "
                        "given as well; env FLOCK_ZENOH_CONFIG.")
    p.add_argument("--wire", choices=WIRES, default=None,
                   help="Encoding of the tick's messages (leader_state, follower_state, transition, ack): the "
                        "documented binary layout (default) or JSON; every node reads both (docs/emulator.md, "
                        "shared/binary.py); env FLOCK_WIRE.")
    p.add_argument("--wait-peers", default="",
                   help="Comma-separated roles (e.g. recorder,planner) this node must be linked with before it "
                        "declares itself ready, and so before a leader waiting for it starts the run: in a mesh of "
                        "peers a node sees another's liveliness token once the two are linked, and only then do its "
                        "messages reach it. Waited for up to PEER_WAIT (10 s), then the node goes on and says so. "
                        "`swarm up` gives its followers the recorder and planner, and its planner and evaluator the "
                        "recorder, so that the recording and the planner's samples start with the run.")
    p.add_argument("--faults", default=None,
                   help="Faults injected where this node receives (TOML file or inline TOML; docs/emulator.md, "
                        "\"Faults on any link\"; default: env FLOCK_FAULTS). The recorder is never faulted.")


PEER_ROLES = ("leader", "follower", "planner", "evaluator", "recorder")
PEER_WAIT = 10.0
"""Longest wait [s] of ``--wait-peers`` for the nodes it names."""


def peer_roles(text: str | None) -> tuple[str, ...]:
    """The roles of ``--wait-peers`` (ValueError for one that is not a node's role)."""
    roles = tuple(r for r in (text or "").split(",") if r)
    if bad := [r for r in roles if r not in PEER_ROLES]:
        raise ValueError(f"--wait-peers: {', '.join(bad)} is no role; roles: {', '.join(PEER_ROLES)}")
    return roles


def load_faults(source: str | None, run: str | None = None) -> FaultConfig:
    """The fault configuration of ``--faults`` (or ``FLOCK_FAULTS``); a bad one is a ValueError
    that names it, which ``swarm node`` turns into one line and exit status 2, before anything
    starts."""
    try:
        cfg = load_config(source)
        if run is not None and (other := rules_for_other_runs(cfg, run)):
            raise ValueError("; ".join(other))
        return cfg
    except (ValueError, OSError) as exc:
        raise ValueError(f"bad fault configuration: {exc}") from None


def wire_of(flag: str | None, env: dict[str, str] | None = None) -> str:
    """The encoding of the tick's messages: ``--wire``, else ``FLOCK_WIRE``, else binary."""
    env = os.environ if env is None else env
    wire = flag or env.get("FLOCK_WIRE") or "binary"
    if wire not in WIRES:
        raise ValueError(f"FLOCK_WIRE must be one of {', '.join(WIRES)}, got {wire!r}")
    return wire


def add_model_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="M1", help="Model preset: M1 or M2.")
    p.add_argument("--seed", type=seed_arg, default=0, help="Seed of the run (same as `swarm train --seed`).")
    p.add_argument("--steps", type=int, default=30, help="Steps per episode (T_sim).")
    p.add_argument("--episodes", type=int, default=20, help="Episodes of the run.")


def add_attach_timeout(p: argparse.ArgumentParser) -> None:
    p.add_argument("--attach-timeout", type=float, default=30.0,
                   help="Longest wait for the shared Q-table to appear (the leader creates it) [s].")


def check_attach_timeout(args: argparse.Namespace) -> None:
    if not (math.isfinite(args.attach_timeout) and args.attach_timeout >= 0):
        raise ValueError("--attach-timeout must be a finite number of seconds >= 0")


LEASE_MARGIN = 2.0
"""Seconds beyond the session's lease that a node waits for a live token of its own name to go
before it is refused: a crashed predecessor's token stays until its links close (at once, for a
killed process) or its lease runs out (a host lost, a process stopped)."""


def stop_signals() -> tuple[int, ...]:
    """The signals that stop a node or a launcher cleanly: SIGTERM, SIGINT and SIGHUP (its
    terminal closed), but not SIGHUP when it is ignored, as under ``nohup``."""
    hup = () if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN else (signal.SIGHUP,)
    return (signal.SIGTERM, signal.SIGINT, *hup)


STOPPED_BY: list[int] = []
"""The stop signals this process has received, in order (set by :func:`on_stop_signals`' handler)."""
_STOP_EVENTS: list[threading.Event] = []


def _on_stop_signal(signum, _frame) -> None:
    STOPPED_BY.append(signum)
    for ev in _STOP_EVENTS:
        ev.set()


def on_stop_signals(stop: threading.Event) -> None:
    """Set ``stop`` on each of :func:`stop_signals`, and at once if one came already (from the main
    thread only: elsewhere signal handlers cannot be installed, and none is). Every signal is
    recorded in :data:`STOPPED_BY`, for :func:`stop_status`."""
    _STOP_EVENTS.append(stop)
    if STOPPED_BY:
        stop.set()
    for sig in stop_signals():
        with contextlib.suppress(ValueError):
            signal.signal(sig, _on_stop_signal)


def stop_status() -> int | None:
    """The exit status of a node that a stop signal reached: 128 + the first signal's number (130
    for Ctrl-C, 143 for SIGTERM, 129 for SIGHUP), whatever the node was doing; None if none came."""
    return 128 + STOPPED_BY[0] if STOPPED_BY else None


Inbox = queue.Queue
"""The nodes' inbox. Not ``queue.SimpleQueue``: in CPython 3.11 its ``get(timeout=t)`` waits for
ever once ``t`` has run out between its start and its second look at the lock (a timeout of a few
µs, a thread descheduled for longer than ``t``, or a signal during the wait), and then even
SIGTERM's handler returns into that wait: a leader under ``--max-rate`` hung so for good.
``queue.Queue``'s wait checks the time left, and Python's lock waits handle signals."""


class Node:
    """A node's session, token, status and validated subscriptions."""

    def __init__(self, args: argparse.Namespace, role: str):
        self.role = role
        self.run = check_run(args.run)
        self.name = check_node(args.node or f"{role}-{os.getpid()}")
        self.keys = Keys(self.run)
        self.faults = load_faults(getattr(args, "faults", None), args.run)
        self.wait_peers = peer_roles(getattr(args, "wait_peers", ""))
        self.wire = wire_of(getattr(args, "wire", None))
        spec = spec_from(args.zenoh_mode, args.zenoh_listen, args.zenoh_connect, args.zenoh_config)
        self.session = open_session(spec)
        _OPEN.add(self)
        self.lease = _lease_seconds(spec)
        self.token = None
        self.acting = False
        """Set by :meth:`ready` (its name checked) just before the token is declared."""
        self.counters: Counter = Counter()
        self.rejected: Counter = Counter()
        self._first_reject_logged = False
        self.stop = threading.Event()
        self.error: BaseException | None = None
        """The exception that stopped a :meth:`subscribe` handler, if any."""
        self.inbox: queue.Queue = Inbox()
        self._subs: list = []
        self._pubs: dict[str, Any] = {}
        self._status_pub = self.session.declare_publisher(self.keys.status(self.name), **PUB_QOS)
        self._direct: dict[str, Callable[[dict, str], None]] = {}
        self._clock_seen: dict[tuple[int, int, str], int] = {}
        """Clock messages delivered: (episode, tick, phase) → leaders gone when it was received."""
        self._clock_stamps: dict[int, int] = {}
        """id of a received clock message → leaders gone when it was received (:meth:`_stamp_clock`)."""
        self._clock_lock = threading.Lock()
        self._leaders_gone = 0
        """Leader liveliness tokens seen to go (watched once the node subscribes to the clock)."""
        self._counting_leaders = False
        self.links = ReceivingLinks(self.faults, self.name, role, self.keys.base, self._deliver)
        """The receiving end of every link of this node (faults and counters)."""
        self._links_pub = self.session.declare_publisher(self.keys.links(self.name), **PUB_QOS)
        self._leader_gone_since: float | None = None
        if role not in ("leader", "follower") and self.faults.delays_in_ticks:
            # links in ticks need the leader's tick: its broadcasts, seen here but not delivered
            self._subs.append(self.session.declare_subscriber(self.keys.leader_state, self._on_tick))
        if role != "leader" and self.links.rule_of(self.keys.clock) is not None:
            self._watch_leader()
        self.links.start(LINKS_PERIOD, self.publish_links)
        if os.environ.get(PARENT_ENV, "").isdigit():
            self._watch_parent(int(os.environ[PARENT_ENV]))
        on_stop_signals(self.stop)
        if role != "leader":  # before anything is attached or acted on; asked again, surely, in ready()
            self.check_name_free()
        self.status("starting")

    def ready(self) -> None:
        """Declare the liveliness token: call once every subscription is in place, because the
        leader starts the run when it sees the tokens it waits for. A node whose name another live
        node of its role already holds is refused (:meth:`check_name_free`, asked at the start too,
        where a peer reached only by gossip may not be seen yet); the leader makes its own check
        (another leader of the run, whatever its name). What arrives before is only queued for
        the node's main loop, except the follower's ticks, which its handler ignores until
        :attr:`acting` is set: a node acts only once it is ready. ``acting`` is set before the
        token is declared: a leader that sees the token may send its first tick before
        ``declare_token`` has returned here, and that tick must not be ignored."""
        if self.token is None:
            self.link_peers()
            if self.role != "leader":
                self.check_name_free()
            self.acting = True
            try:
                self.token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.name))
            except BaseException:
                self.acting = False
                raise
        self.status("running")

    def link_peers(self, wait: float = PEER_WAIT) -> list[str]:
        """Wait up to ``wait`` s until a node of each role of ``--wait-peers`` is seen (its token:
        in a mesh of peers a token is seen once the two are linked, and a publication reaches a
        peer only then); returns the roles still unseen, said on standard error. Ctrl-C or SIGTERM
        meanwhile abandons the node (exit 128 + the signal's number)."""
        t0 = time.monotonic()
        said = t0
        while True:
            missing = [r for r in self.wait_peers
                       if not any(x.ok is not None for x in
                                  self.session.liveliness().get(self.keys.alive_role(r), timeout=1.0))]
            if not missing:
                return []
            if time.monotonic() - t0 >= wait:
                print(f"[{self.name}] no link to a {', '.join(missing)} after {wait:g} s (--wait-peers): going on; "
                      "what this node sends reaches it only once they are linked", file=sys.stderr)
                return missing
            if time.monotonic() - said >= 2.0:
                print(f"[{self.name}] waiting for a link to a {', '.join(missing)} (--wait-peers)", file=sys.stderr)
                said = time.monotonic()
            if self.stop.wait(0.05):
                print(f"[{self.name}] stopped while waiting for a link to a {', '.join(missing)}", file=sys.stderr)
                self.abandon()
                raise SystemExit(stop_status() or 130)

    def check_name_free(self, wait: float | None = None) -> None:
        """Raise ValueError if another node of this role and name is alive in the run (its token
        seen), after waiting up to ``wait`` s for it to go (default: the session's lease plus
        :data:`LEASE_MARGIN`): a node restarted after a crash may see its predecessor's token until
        the peers notice the dead links or its lease runs out. Two live nodes of one name would
        share one token, so the leader could not tell them apart, and their messages one key."""
        key = self.keys.alive(self.role, self.name)
        wait = self.lease + LEASE_MARGIN if wait is None else wait
        if self.tokens_after(key, wait, f"another {self.role} named {self.name!r}"):
            waited = f" (waited {wait:.0f} s for it to go)" if wait else ""
            raise ValueError(f"another {self.role} named {self.name!r} is alive in run {self.run} (token {key})"
                             f"{waited}: give this one another --node, or stop that one first")

    def tokens_after(self, key: str, wait: float, what: str) -> list[str]:
        """The names (last key segment) of the liveliness tokens matching ``key``, asked again every
        0.2 s until none is left or ``wait`` s have passed. Ctrl-C or SIGTERM meanwhile abandons
        the node and exits with 128 + the signal's number (:func:`stop_status`), saying it was
        waiting for ``what`` to go."""
        t_end = time.monotonic() + wait
        while True:
            names = sorted({str(r.ok.key_expr).rsplit("/", 1)[-1]
                            for r in self.session.liveliness().get(key, timeout=1.0) if r.ok is not None})
            if not names or time.monotonic() >= t_end:
                return names
            if self.stop.wait(0.2):
                print(f"[{self.name}] stopped while waiting for {what} to go", file=sys.stderr)
                self.abandon()
                raise SystemExit(stop_status() or 130)

    # --- publishing -------------------------------------------------------------------
    def publisher(self, key: str):
        if key not in self._pubs:
            self._pubs[key] = self.session.declare_publisher(key, **PUB_QOS)
        return self._pubs[key]

    def heard(self, key: str) -> bool:
        """Whether a subscriber anywhere matches ``key`` now (Zenoh's matching status, the routing
        table that :meth:`put` itself goes by): a message nobody would receive need not be built.
        About 0.3 µs; the nodes ask it once per tick for their high-rate streams. Declare the
        publisher (:meth:`publisher`) before the run: a publisher declared a moment ago may not
        have heard yet of subscribers that a put would already reach."""
        return bool(self.publisher(key).matching_status.matching)

    def put(self, key: str, schema: str, **fields: Any) -> None:
        self.publisher(key).put(encode_wire(self.wire, schema, self.run, **fields))
        self.counters[f"sent_{schema}"] += 1
        if schema == "leader_state":  # the leader's own tick is the time of its links in ticks
            self.links.advance_tick(fields["episode"], fields["tick"])

    def publish_links(self, final: bool = False) -> None:
        """Publish the counters of every receiving link (key ``flock/<run>/links/<node>``)."""
        rows = self.links.snapshot()
        for i in range(0, len(rows), LINKS_PER_MESSAGE):
            self._links_pub.put(encode("link_counts", self.run, node=self.name, role=self.role, pid=os.getpid(),
                                       seed=self.faults.seed, final=final, time=time.time(),
                                       links=rows[i:i + LINKS_PER_MESSAGE]))

    def status(self, state: str) -> None:
        # dict() copies in one step: a handler thread may add counters meanwhile
        counters = {k: float(v) for k, v in dict(self.counters).items()}
        counters.update({f"rejected_{k}": float(v) for k, v in dict(self.rejected).items()})
        self._status_pub.put(encode("status", self.run, node=self.name, role=self.role, pid=os.getpid(),
                                    state=state, counters=counters, time=time.time()))

    # --- receiving --------------------------------------------------------------------
    def _decode(self, sample, schema: str) -> dict | None:
        try:
            return decode(sample.payload.to_bytes(), schema, self.run, key=str(sample.key_expr))
        except MessageError as exc:
            self.rejected[schema] += 1
            if not self._first_reject_logged:
                self._first_reject_logged = True
                print(f"[{self.name}] rejected a {schema} message on {sample.key_expr}: {exc}", file=sys.stderr)
            return None

    def subscribe(self, key: str, schema: str, tag: str | None = None, faults: bool = True,
                  handler: Callable[[dict, str], None] | None = None):
        """Validated messages of ``key`` land in :attr:`inbox` as (tag, message, key), through the
        receiving end of their link (:attr:`links`): each concrete key received is one link,
        faulted as the configuration says. ``faults=False``: straight to the inbox, for a link
        the node drives itself (:meth:`ReceivingLinks.manual`).

        ``handler``: instead of the inbox, ``handler(message, key)`` is called on the thread that
        delivers the message: the subscription's Zenoh callback thread, or for a message a faulty
        link held back, the links' thread or the thread that advanced the tick (the leader's main
        thread, in :meth:`put`), always under the links' lock. That spares the main thread one
        wake per message on the tick's path; a handler must not wait for anything its delivering
        thread may hold. An exception in it is printed, kept in :attr:`error` and stops the node.
        Returns the subscriber."""
        tag = tag or schema
        if handler is not None:
            self._direct[tag] = handler
        if schema == "clock":
            self._count_leaders_gone()

        def cb(sample) -> None:
            msg = self._decode(sample, schema)
            if msg is None:
                return
            k = str(sample.key_expr)
            if schema == "clock":  # the leaders gone when it arrived, not when a faulty link lets it out
                self._stamp_clock(msg)
            if schema == "leader_state":  # the leader's tick, as this node sees it
                self.links.advance_tick(msg["episode"], msg["tick"])
            if faults:
                self.links.offer(k, msg, (tag, msg, k))
            else:
                self._deliver((tag, msg, k))

        sub = self.session.declare_subscriber(key, cb)
        self._subs.append(sub)
        return sub

    def _deliver(self, item: tuple[str, dict, str]) -> None:
        """A received message, past its link: to its handler (:meth:`subscribe`) or the inbox.

        A clock message equal (episode, tick, phase) to one already delivered, and received
        (from Zenoh, before any faulty link held it) with no more leaders gone than that one, is
        a copy (a duplicating link's, or the network's) and is dropped, counted as
        ``clock_repeats_ignored``: acting on it twice would plan or evaluate an episode twice. A
        leader restarted with --resume announces its interrupted episode again, received after
        the crashed leader's liveliness token has gone, and that announcement is delivered; what
        a link still held of the crashed leader's counts as of the crashed leader."""
        if item[0] == "clock":
            m = item[1]
            ident = (m["episode"], m["tick"], m["phase"])
            with self._clock_lock:
                gone = self._clock_stamps.get(id(m), self._leaders_gone)
                seen = self._clock_seen.get(ident)
                repeat = seen is not None and gone <= seen
                if not repeat:
                    self._clock_seen[ident] = gone
                if len(self._clock_seen) > 64:  # the last episodes' messages are enough to see copies
                    newest = max(e for e, _, _ in self._clock_seen)
                    self._clock_seen = {k: v for k, v in self._clock_seen.items() if k[0] >= newest - 4}
            if repeat:
                self.counters["clock_repeats_ignored"] += 1
                return
        handler = self._direct.get(item[0])
        if handler is None:
            self.inbox.put(item)
            return
        if self.error is not None:
            return
        try:
            handler(item[1], item[2])
        except Exception as exc:  # the node stops; its main thread reports it
            self.error = exc
            traceback.print_exc(file=sys.stderr)
            self.stop.set()

    def unsubscribe(self, sub) -> None:
        """Undeclare a subscriber of :meth:`subscribe` before :meth:`close` (its callbacks end)."""
        sub.undeclare()
        self._subs.remove(sub)

    def _on_tick(self, sample) -> None:
        msg = self._decode(sample, "leader_state")
        if msg is not None:
            self.links.advance_tick(msg["episode"], msg["tick"])

    def _watch_parent(self, parent: int) -> None:
        watch_parent(parent, self.stop, self.name, lambda: self.counters.update(stopped_launcher_gone=1))

    def _stamp_clock(self, msg: dict) -> None:
        """Note the leaders gone by the time ``msg`` (a clock message) was received."""
        with self._clock_lock:
            self._clock_stamps[id(msg)] = self._leaders_gone
            if len(self._clock_stamps) > 256:  # those of messages delivered long ago
                for key in list(self._clock_stamps)[:128]:
                    del self._clock_stamps[key]

    def _count_leaders_gone(self) -> None:
        """Count the leader tokens that go (a crash, or the end), for :meth:`_deliver`'s copies."""
        if self._counting_leaders:
            return
        self._counting_leaders = True

        def on_change(alive: set[str], name: str, kind: str, key: str) -> None:
            if not kind.endswith("PUT"):
                with self._clock_lock:
                    self._leaders_gone += 1

        self._track_alive("leader", on_change)

    def _watch_leader(self) -> None:
        """With the clock link faulted, the leader's 'done' may be lost: note when the leader
        leaves (its liveliness token, never faulted) so that :meth:`get` can stop the node."""

        def on_change(alive: set[str], name: str, kind: str, key: str) -> None:
            if kind.endswith("PUT"):
                self._leader_gone_since = None
            elif not alive:
                self._leader_gone_since = time.monotonic()

        self._track_alive("leader", on_change)

    def watch_alive(self, role: str) -> set[str]:
        """A live set of the names of nodes of ``role``, kept by liveliness; every change also
        lands in :attr:`inbox` as ("alive", {role, node, kind}, key)."""

        def on_change(alive: set[str], name: str, kind: str, key: str) -> None:
            self.inbox.put(("alive", {"role": role, "node": name, "kind": kind}, key))

        return self._track_alive(role, on_change)

    def _track_alive(self, role: str, on_change: Callable[[set[str], str, str, str], None]) -> set[str]:
        """The live set of ``role`` by liveliness (with history); ``on_change(alive, name, kind,
        key)`` runs after each change, under the set's lock."""
        alive: set[str] = set()
        lock = threading.Lock()

        def cb(sample) -> None:
            key = str(sample.key_expr)
            name, kind = key.rsplit("/", 1)[-1], str(sample.kind)
            with lock:
                if kind.endswith("PUT"):
                    alive.add(name)
                else:
                    alive.discard(name)
                on_change(alive, name, kind, key)

        self._subs.append(self.session.liveliness().declare_subscriber(self.keys.alive_role(role), cb,
                                                                       history=True))
        return alive

    def get(self, timeout: float) -> tuple[str, dict, str] | None:
        gone = self._leader_gone_since
        if gone is not None and time.monotonic() - gone > LEADER_GRACE and not self.stop.is_set():
            print(f"[{self.name}] the leader has been gone {LEADER_GRACE:g} s and the clock link is faulted (its "
                  "'done' may have been lost): stopping", file=sys.stderr)
            self.counters["stopped_leader_gone"] = 1
            self.stop.set()
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def drain(self, quiet: float = 0.3, limit: float = 3.0):
        """Yield what still reaches the inbox until nothing has come for ``quiet`` seconds (or
        ``limit`` have passed): for a node that ends on the clock's 'done', the messages sent before
        it on other keys, which Zenoh hands to other callback threads and so in no fixed order with
        the clock, and those a link in milliseconds still holds."""
        t_end = time.monotonic() + limit
        last = time.monotonic()
        while time.monotonic() < t_end:
            if time.monotonic() - last >= quiet:
                due = self.links.next_due_ms()  # quiet, but a link still holds something due in time
                if due is None or due / 1000.0 >= t_end:
                    return
            item = self.get(min(0.05, quiet))
            if item is not None:
                last = time.monotonic()
                yield item

    def flush_recorders(self, timeout: float = FLUSH_TIMEOUT) -> int:
        """Wait until every recorder of the run has received all this node has sent: ask each
        recorder's queryable (:meth:`shared.keys.Keys.flush`), whose answer comes only once the
        query, sent behind everything else on the same link, has arrived. Closing the session
        before that can drop what is still queued: a follower of many UAVs has thousands of
        messages in flight to a recorder that keeps up more slowly than the leader. Returns the
        recorders that answered (none when there is no recorder: Zenoh then answers at once)."""
        try:
            return sum(1 for _ in self.session.get(self.keys.flushes, timeout=timeout))
        except Exception as exc:  # never lose the summary over a flush
            print(f"[{self.name}] waiting for the recorders failed: {exc!r}", file=sys.stderr)
            return 0

    def close(self, summary: dict[str, Any] | None = None) -> None:
        for s in self._subs:
            s.undeclare()
        self._subs.clear()
        self.links.stop()
        try:
            self.publish_links(final=True)
        except Exception as exc:  # never lose the summary over the counters
            print(f"[{self.name}] publishing the link counters failed: {exc!r}", file=sys.stderr)
        self.status("stopped")
        self.flush_recorders()
        if self.token is not None:
            self.token.undeclare()
        if summary is not None:  # before the session closes: a close that hangs must not take the summary
            extra = {"stopped_leader_gone": True} if self.counters.get("stopped_leader_gone") else {}
            print(json.dumps({**summary, **extra, "links": self.links.snapshot()}), flush=True)
        self.session.close()
        _OPEN.discard(self)

    def abandon(self) -> None:
        """Close what :meth:`close` would, without its messages: for a node that an unexpected error
        stops. Zenoh's callback threads are not daemons, so a session left open keeps the process
        from exiting (it would hang, token and all, ignoring SIGTERM, since its handler only sets
        ``stop``)."""
        self.stop.set()
        for step in (self.links.stop, *(s.undeclare for s in self._subs),
                     *([self.token.undeclare] if self.token is not None else []), self.session.close):
            with contextlib.suppress(Exception):  # each step is tried; the error that stopped the node is reported
                step()
        self._subs.clear()
        self.token = None
        _OPEN.discard(self)


def _lease_seconds(spec) -> float:
    """The session's lease [s]: a config file's ``transport/link/tx/lease`` (ms), else Zenoh's
    default of 10 s."""
    try:
        from shared.session import build_config

        return float(json.loads(build_config(spec).get_json("transport/link/tx/lease"))) / 1000.0
    except Exception:  # noqa: BLE001 - a config that does not say: Zenoh's default
        return 10.0


def watch_parent(parent: int, stop: threading.Event, name: str, on_gone: Callable[[], None] | None = None) -> None:
    """Set ``stop``, as SIGTERM would, once this process's parent is no longer ``parent``: a node
    that `swarm up` started stops when the launcher is gone. A launcher killed (SIGKILL, an OOM
    kill) cannot stop its nodes, and they would fly on for nobody; they run in sessions of their
    own, so a terminal's signals never reach them (:data:`PARENT_ENV`)."""

    def watch() -> None:
        while not stop.wait(PARENT_POLL):
            if os.getppid() != parent:
                print(f"[{name}] the launcher (pid {parent}) is gone: stopping", file=sys.stderr, flush=True)
                if on_gone is not None:
                    on_gone()
                stop.set()
                return

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def abandon_open_nodes() -> int:
    """:meth:`Node.abandon` every node of this process that was not closed; returns how many."""
    nodes = list(_OPEN)
    for n in nodes:
        n.abandon()
    return len(nodes)
