"""Seeded fault injection on the links of the swarm (issue 5).

A *link* is the path of one key from its publisher to one receiving node. Faults are
injected at the receiving end: :class:`ReceivingLinks` (used by ``nodes.common.Node.subscribe``,
so every node and every subscription gets it) keeps one :class:`FaultyLink` per key
received, faulted by the first matching rule of the configuration, and counts what each
link offered, dropped, delivered, duplicated, reordered and delayed. A :class:`FaultyLink`
decides, for every message offered to it, whether it is lost, how
late it arrives, whether it is duplicated and whether it overtakes its predecessor:

- **loss**: Bernoulli with probability ``loss``, or Gilbert–Elliott bursts (a two-state
  Markov chain, good ⇄ bad, with transition probabilities ``p_gb`` and ``p_bg`` per message
  and loss probabilities ``loss_good`` and ``loss_bad`` in each state);
- **latency**: fixed ``latency`` plus uniform jitter in [0, ``jitter``], in ticks or in
  milliseconds (``unit``);
- **reordering**: with probability ``reorder`` a message is held back by 1.5 extra units
  (:data:`REORDER_HOLD`), so that what arrives in the next unit overtakes it (in ticks: it is
  delivered at the end of the next tick; in milliseconds, jitter reorders more);
- **duplication**: with probability ``duplicate`` a second copy is delivered one unit later.

Every draw comes from a ``numpy.random.Generator`` seeded by (seed, link name), so a faulty
run repeats exactly. Each link counts what it injected and what it delivered.

Links are chosen by key expression (``key = "flock/*/leader/state"``, with ``*`` for one
segment and ``**`` for any) or by role pair (``link = "leader->follower"``, :data:`ROLE_PAIRS`),
optionally only at some receivers (``receiver = "planner"`` or a glob of node names). The
configuration is a TOML file, the ``FLOCK_FAULTS`` environment variable (a path or inline
TOML), or the ``--faults`` flag of ``swarm up`` and ``swarm node``; :func:`load_config`
validates it, rejects unknown settings and key expressions that match no message key.
"""

from __future__ import annotations

import fnmatch
import heapq
import os
import re
import sys
import threading
import time
import tomllib
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

UNITS = ("ticks", "ms")
REORDER_HOLD = 1.5
"""Extra delay of a reordered message, in the link's unit: more than one unit, so that the
next message (offered one tick later, with the same latency) is delivered before it. (With a
hold of exactly one unit a held message fell due together with its successor and, ties going
to the older message, was never overtaken.)"""
ROLE_PAIRS: dict[str, tuple[str, str | None]] = {
    "leader->follower": ("flock/*/leader/state", "follower"),
    "follower->leader": ("flock/*/follower/*/ack", "leader"),
    "follower->planner": ("flock/*/follower/*/transition", "planner"),
    "leader->planner": ("flock/*/leader/transition", "planner"),
    "evaluator->leader": ("flock/*/eval/gamma", "leader"),
    "planner->leader": ("flock/*/status/*", "leader"),
    "leader->all": ("flock/*/clock", None),
}
"""Role pairs: sender -> receiver, as (key expression, receiving role; None: every receiver).
``planner->leader`` is the status stream the leader reads for ``--plan-barrier``."""
RECEIVER_ROLES = ("leader", "follower", "planner", "evaluator")
COUNTERS = ("offered", "dropped", "delivered", "duplicated", "reordered", "delayed")
"""What each link counts: messages offered to it (received from Zenoh), dropped, delivered to
the node (duplicates included), and, as each message is offered: copies made of it (duplicated,
due one unit later), held back to be overtaken (reordered) and given a delay (delayed); those
three include what is still pending."""


@dataclass(frozen=True)
class LinkFaults:
    """The faults of one link (all probabilities per message)."""

    loss: float = 0.0
    p_gb: float = 0.0
    """Gilbert–Elliott: probability of going from the good to the bad state (0: Bernoulli only)."""
    p_bg: float = 1.0
    loss_good: float = 0.0
    loss_bad: float = 1.0
    latency: float = 0.0
    jitter: float = 0.0
    unit: str = "ticks"
    reorder: float = 0.0
    duplicate: float = 0.0

    def __post_init__(self) -> None:
        for name in ("loss", "p_gb", "p_bg", "loss_good", "loss_bad", "reorder", "duplicate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("latency", "jitter"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= MAX_DELAY):
                raise ValueError(f"{name} must be in [0, {MAX_DELAY:g}] (ticks or ms), got {v!r}")
        if self.p_gb == 0:
            idle = [n for n, d in (("p_bg", 1.0), ("loss_good", 0.0), ("loss_bad", 1.0)) if getattr(self, n) != d]
            if idle:
                raise ValueError(f"{', '.join(idle)} apply only to Gilbert–Elliott bursts: give p_gb > 0 as well "
                                 "(or 'loss' for independent losses)")
        if self.unit not in UNITS:
            raise ValueError(f"unit must be one of {UNITS}, got {self.unit!r}")
        if self.p_gb > 0 and self.p_bg <= 0:
            raise ValueError("with bursts (p_gb > 0), p_bg must be > 0 or the link never recovers")
        if self.loss > 0 and self.p_gb > 0:
            raise ValueError("give either Bernoulli 'loss' or Gilbert–Elliott 'p_gb', not both")

    @property
    def delays(self) -> bool:
        """Whether a message can be delivered later than it is offered."""
        return bool(self.latency or self.jitter or self.reorder or self.duplicate)

    @property
    def mean_loss(self) -> float:
        """Long-run loss rate: Bernoulli ``loss``, or the Gilbert–Elliott stationary mixture."""
        if self.p_gb == 0:
            return self.loss
        bad = self.p_gb / (self.p_gb + self.p_bg)
        return (1 - bad) * self.loss_good + bad * self.loss_bad


MAX_DELAY = 1e6
"""The largest latency or jitter accepted (ticks or ms)."""


@dataclass
class FaultyLink:
    """One link's fault process; offer messages with :meth:`send`, collect them with :meth:`due`."""

    name: str
    faults: LinkFaults
    seed: int = 0
    counters: Counter = field(default_factory=Counter)

    def __post_init__(self) -> None:
        for c in COUNTERS:  # every counter exists from the start (a reader never sees the dict grow)
            self.counters.setdefault(c, 0)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, zlib.crc32(self.name.encode())]))
        self._bad = False
        self._queue: list[tuple[float, int, Any]] = []
        self._n = 0
        self._clean = self.faults == LinkFaults()
        """No fault at all: :meth:`pass_on` hands every message straight back."""

    def _lost(self) -> bool:
        f = self.faults
        u = self._rng.random()
        if f.p_gb > 0:
            move = self._rng.random()
            self._bad = (move >= f.p_bg) if self._bad else (move < f.p_gb)
            return u < (f.loss_bad if self._bad else f.loss_good)
        return u < f.loss

    def send(self, msg: Any, now: float) -> None:
        """Offer one message at time ``now`` (in the link's unit)."""
        f = self.faults
        self.counters["offered"] += 1
        if self._lost():
            self.counters["dropped"] += 1
            return
        delay = f.latency + (self._rng.random() * f.jitter if f.jitter else 0.0)
        if f.reorder and self._rng.random() < f.reorder:
            delay += REORDER_HOLD
            self.counters["reordered"] += 1
        if delay > 0:
            self.counters["delayed"] += 1
        self._push(now + delay, msg)
        if f.duplicate and self._rng.random() < f.duplicate:
            self.counters["duplicated"] += 1
            self._push(now + delay + 1.0, msg)

    def _push(self, t: float, msg: Any) -> None:
        heapq.heappush(self._queue, (t, self._n, msg))
        self._n += 1

    def pass_on(self, msg: Any, now: float) -> list[Any]:
        """:meth:`send` then :meth:`due` at ``now``; a link without faults gives the message straight
        back, counted as those two would count it, without queueing it."""
        if self._clean and not self._queue:
            self.counters["offered"] += 1
            self.counters["delivered"] += 1
            return [msg]
        self.send(msg, now)
        return self.due(now)

    def due(self, now: float) -> list[Any]:
        """Messages whose delivery time is ≤ ``now``, in delivery order."""
        out = []
        while self._queue and self._queue[0][0] <= now:
            out.append(heapq.heappop(self._queue)[2])
        self.counters["delivered"] += len(out)
        return out

    @property
    def pending(self) -> int:
        return len(self._queue)

    @property
    def next_due(self) -> float | None:
        """The delivery time of the earliest message in flight (None: nothing in flight)."""
        return self._queue[0][0] if self._queue else None


@dataclass(frozen=True)
class FaultRule:
    pattern: str
    faults: LinkFaults
    receiver: str | None = None
    """Only at receiving nodes of this role, or whose name matches this glob (None: at every receiver)."""
    label: str = ""
    """The rule as written (``leader->follower`` or the key expression), for reports."""

    def matches(self, key: str, role: str | None = None, node: str | None = None) -> bool:
        """Whether the rule applies to ``key`` at a receiver of ``role`` named ``node`` (a receiver
        given as neither: only the key is checked)."""
        if not key_matches(self.pattern, key):
            return False
        if self.receiver is None or (role is None and node is None):
            return True
        return self.receiver == role or (node is not None and fnmatch.fnmatchcase(node, self.receiver))


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style key-expression match: ``*`` is one segment, ``**`` any number of segments."""
    p, k = pattern.split("/"), key.split("/")

    def rec(i: int, j: int) -> bool:
        if i == len(p):
            return j == len(k)
        if p[i] == "**":
            return any(rec(i + 1, jj) for jj in range(j, len(k) + 1))
        return j < len(k) and fnmatch.fnmatchcase(k[j], p[i]) and "/" not in k[j] and rec(i + 1, j + 1)

    return rec(0, 0)


def _intersects(p: list[str], t: list[str | None], every: bool = False, i: int = 0, j: int = 0) -> bool:
    """Whether pattern segments ``p`` can match a key of template ``t`` (None: any one segment), or,
    with ``every``, match every key of it."""
    if i == len(p):
        return j == len(t)
    if p[i] == "**":
        return any(_intersects(p, t, every, i + 1, jj) for jj in range(j, len(t) + 1))
    if j == len(t):
        return False
    ok = (p[i] == "*" or not every) if t[j] is None else fnmatch.fnmatchcase(t[j], p[i])
    return ok and _intersects(p, t, every, i + 1, j + 1)


def matches_some_message_key(pattern: str, run: str | None = None) -> bool:
    """Whether a key expression can match the key of some message of some run (``shared.keys``),
    or of run ``run`` if it is given."""
    from .keys import DATA_KEYS, ROOT

    segs = pattern.split("/")
    return any(_intersects(segs, [ROOT, run, *(None if x == "*" else x for x in rel.split("/"))])
               for rel in DATA_KEYS)


def rules_for_other_runs(config: FaultConfig, run: str | None) -> list[str]:
    """The rules of ``config`` whose key names a run other than ``run`` (None: a run id not yet
    known, drawn at random, which no key can name): they would fault nothing in this swarm."""
    out = []
    for i, r in enumerate(config.rules):
        if not matches_some_message_key(r.pattern, run if run else "\0"):
            out.append(f"[[link]] #{i} ({r.label}): key {r.pattern!r} names another run than this swarm's "
                       + (f"({run})" if run else "(its run id is drawn at random: give it with --run)"))
    return out


@dataclass(frozen=True)
class FaultConfig:
    seed: int = 0
    rules: tuple[FaultRule, ...] = ()

    def rule_for(self, key: str, role: str | None = None, node: str | None = None) -> FaultRule | None:
        """The first rule that applies to ``key`` at this receiver (None: a clean link)."""
        for r in self.rules:
            if r.matches(key, role, node):
                return r
        return None

    def for_key(self, key: str, role: str | None = None, node: str | None = None) -> LinkFaults | None:
        """The faults of the first rule that matches ``key`` (None: a clean link)."""
        r = self.rule_for(key, role, node)
        return None if r is None else r.faults

    def link(self, key: str, role: str | None = None, node: str | None = None) -> FaultyLink | None:
        f = self.for_key(key, role, node)
        return None if f is None else FaultyLink(key, f, self.seed)

    @property
    def delays_in_ticks(self) -> bool:
        """Some rule can hold a message back for ticks (then a receiver needs the leader's tick)."""
        return any(r.faults.unit == "ticks" and r.faults.delays for r in self.rules)


_FAULT_FIELDS = {f.name for f in fields(LinkFaults)}
_RECEIVER_GLOB = re.compile(r"[A-Za-z0-9_.*?\[\]!-]{1,64}")


def parse_config(data: dict[str, Any]) -> FaultConfig:
    """Validate a parsed TOML document: ``seed`` and ``[[link]]`` tables with ``key`` or ``link``,
    optionally ``receiver``, and the settings of :class:`LinkFaults`."""
    unknown = set(data) - {"seed", "link"}
    if unknown:
        raise ValueError(f"unknown fault settings {sorted(unknown)}; expected 'seed' and [[link]] tables")
    seed = data.get("seed", 0)
    if not (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0):
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    links = data.get("link", [])
    if not isinstance(links, list):
        raise ValueError("'link' must be an array of tables: write [[link]], not [link]")
    rules = []
    for i, t in enumerate(links):
        if not isinstance(t, dict):
            raise ValueError(f"[[link]] #{i} is not a table")
        t = dict(t)
        where = [x for x in ("key", "link") if x in t]
        if len(where) != 1:
            raise ValueError(f"[[link]] #{i} needs exactly one of 'key' (a key expression) or 'link' (a role pair)")
        sel = t.pop(where[0])
        receiver = t.pop("receiver", None)
        if receiver is not None and not (isinstance(receiver, str) and _RECEIVER_GLOB.fullmatch(receiver)):
            raise ValueError(f"[[link]] #{i}: receiver must be a role ({', '.join(RECEIVER_ROLES)}) or a glob of "
                             f"node names, got {receiver!r}")
        if receiver in ("recorder", "router", "launcher"):
            raise ValueError(f"[[link]] #{i}: the {receiver} is never faulted (the recorder records what was sent)")
        if where[0] == "link":
            if sel not in ROLE_PAIRS:
                raise ValueError(f"[[link]] #{i}: unknown role pair {sel!r}; choose one of {sorted(ROLE_PAIRS)}")
            pattern, pair_receiver = ROLE_PAIRS[sel]
            if receiver is not None and pair_receiver is not None:
                raise ValueError(f"[[link]] #{i}: the role pair {sel!r} names its receiver; 'receiver' goes with "
                                 "'key' or with a '...->all' pair")
            receiver = receiver if receiver is not None else pair_receiver
        else:
            pattern = sel
            if not (isinstance(pattern, str) and pattern and all(pattern.split("/"))):
                raise ValueError(f"[[link]] #{i}: key {pattern!r} is not a key expression (segments separated by "
                                 "'/', none empty)")
            glob = [seg for seg in pattern.split("/") if ("*" in seg or "$" in seg) and seg not in ("*", "**")]
            if glob:
                raise ValueError(f"[[link]] #{i}: key {pattern!r}: wildcards are whole segments, '*' (one) or "
                                 f"'**' (any number), not {glob[0]!r}")
        bad = set(t) - _FAULT_FIELDS
        if bad:
            raise ValueError(f"[[link]] #{i}: unknown settings {sorted(bad)}; known: {sorted(_FAULT_FIELDS)}, "
                             "receiver")
        try:
            faults = LinkFaults(**t)
        except ValueError as exc:
            raise ValueError(f"[[link]] #{i} ({sel}): {exc}") from None
        if not matches_some_message_key(pattern):
            from .keys import DATA_KEYS

            raise ValueError(f"[[link]] #{i}: key {pattern!r} matches no message key of a swarm; keys are "
                             f"flock/<run>/ followed by one of {', '.join(DATA_KEYS)} (liveliness tokens are never "
                             "faulted)")
        if not received_through_a_link(pattern, receiver):
            at = f" at {receiver}" if receiver in RECEIVER_ROLES else ""
            raise ValueError(f"[[link]] #{i} ({sel}): no node receives {pattern!r}{at} through a link, so it would "
                             "fault nothing; the links are " + ", ".join(
                                 f"{k.split('/', 2)[2]} at {r or 'follower, planner, evaluator'}"
                                 for k, r in ROLE_PAIRS.values())
                             + " (the other keys reach only the recorder, which is never faulted)")
        twin = next((j for j, r in enumerate(rules) if (r.pattern, r.receiver) == (pattern, receiver)), None)
        if twin is not None:
            raise ValueError(f"[[link]] #{i} ({sel}) can never apply: [[link]] #{twin} names the same links, and the "
                             "first rule that matches a link is the one that applies")
        shadows = _shadowing(rules, pattern, receiver)
        if shadows:
            raise ValueError(f"[[link]] #{i} ({sel}) can never apply: every link it names is named by "
                             + ", ".join(f"[[link]] #{j} ({rules[j].label})" for j in shadows)
                             + " before it, and the first rule that matches a link is the one that applies")
        rules.append(FaultRule(pattern, faults, receiver, sel))
    return FaultConfig(seed=seed, rules=tuple(rules))


def _link_classes() -> list[tuple[list[str | None], str]]:
    """Every kind of link a swarm has: (key template, None for one segment; receiving role)."""
    out = []
    for key, role in ROLE_PAIRS.values():
        for r in (("follower", "planner", "evaluator") if role is None else (role,)):
            out.append(([None if x == "*" else x for x in key.split("/")], r))
    return out


def _shadowing(earlier: list[FaultRule], pattern: str, receiver: str | None) -> list[int]:
    """The earlier rules that, between them, name every link a new rule (``pattern`` at
    ``receiver``) can name, each kind of link (:func:`_link_classes`) wholly by one of them; []
    if some link of the new rule is left to it. A glob of node names covers no kind wholly (its
    nodes' roles are not known here), and neither does a key naming one run, node or follower."""
    segs = pattern.split("/")
    by: list[int] = []
    for tmpl, role in _link_classes():
        if not _intersects(segs, tmpl) or (receiver is not None and receiver in RECEIVER_ROLES and receiver != role):
            continue  # not a link of the new rule (a glob of node names may be at any role)
        j = next((j for j, r in enumerate(earlier) if _intersects(r.pattern.split("/"), tmpl, every=True)
                  and (r.receiver is None or r.receiver == role)), None)
        if j is None:
            return []
        by.append(j)
    return sorted(set(by))


def received_through_a_link(pattern: str, receiver: str | None = None) -> bool:
    """Whether some node receives a key of ``pattern`` through a link (:data:`ROLE_PAIRS`: the keys
    nodes subscribe to, and who), at ``receiver`` if it is a role; a glob of node names, whose
    roles are not known here, is checked by the key alone."""
    segs = pattern.split("/")
    for key, role in ROLE_PAIRS.values():
        roles = ("follower", "planner", "evaluator") if role is None else (role,)
        if receiver in RECEIVER_ROLES and receiver not in roles:
            continue
        if _intersects(segs, [None if x == "*" else x for x in key.split("/")]):
            return True
    return False


def unmatched_receivers(config: FaultConfig, nodes: dict[str, str]) -> list[str]:
    """The rules of ``config`` whose ``receiver`` is neither a role (:data:`RECEIVER_ROLES`) nor a
    glob that matches the name of one of ``nodes`` (name → role, the nodes a fault may apply at):
    as written they can apply at no node of that swarm (a misspelt name, a follower it does not
    have), so nothing would be injected. A role is always accepted: a configuration may be written
    for swarms with or without, say, a planner."""
    out = []
    for i, r in enumerate(config.rules):
        if r.receiver is None or r.receiver in RECEIVER_ROLES:
            continue
        if not any(fnmatch.fnmatchcase(name, r.receiver) for name in nodes):
            out.append(f"[[link]] #{i} ({r.label}): receiver {r.receiver!r} is no node of this swarm "
                       f"({', '.join(sorted(nodes))}) and no role of one")
    return out


def load_config(source: str | Path | None = None) -> FaultConfig:
    """From a TOML file, inline TOML, or ``FLOCK_FAULTS`` (either); empty: no faults."""
    src = source if source is not None else os.environ.get("FLOCK_FAULTS", "")
    if not src:
        return FaultConfig()
    text = str(src)
    path = Path(text)
    if "\n" not in text and path.is_file():
        text = path.read_text()
    elif "\n" not in text and "=" not in text and "[" not in text:
        raise ValueError(f"fault configuration file not found: {text}")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"fault configuration is not valid TOML: {exc}") from None
    return parse_config(data)


# --- the receiving side of a node's links -------------------------------------------------
@dataclass
class _Rx:
    key: str
    rule: FaultRule | None
    link: FaultyLink
    manual: bool = False
    seen: dict[int, set] = field(default_factory=dict)
    last: dict[tuple, tuple] = field(default_factory=dict)
    seen_duplicates: int = 0
    seen_out_of_order: int = 0
    exempt: int = 0


class ReceivingLinks:
    """The receiving ends of every link of one node, with their faults and counters.

    A link is one key as received by one node (``flock/r/follower/f0/ack`` at the leader). The
    first message of a key creates its link: the first rule of the configuration that matches
    the key and this receiver gives its faults, none a clean link (counted, never touched). The
    draws of a link are seeded by (seed, key without the run segment, receiver), so the same
    configuration gives the same faults in every run and independent faults at each receiver.

    Offered messages are delivered (``deliver(item)``) at once, later, twice or never. Latency
    in ticks counts the leader's ticks as this node sees them (:meth:`advance_tick`: the
    leader's own broadcasts at the leader, their arrival elsewhere); latency in milliseconds is
    served by a delivery thread (:meth:`start`), which also calls ``on_period`` periodically
    (to publish the counters). What a link delivers is also checked for duplicate and
    out-of-order (episode, tick) identities: the observed counts. All methods are thread-safe
    (Zenoh callbacks run on Zenoh's threads).
    """

    def __init__(self, config: FaultConfig, node: str, role: str, base: str, deliver: Callable[[Any], None]):
        self.config = config
        self.node = node
        self.role = role
        self.base = base.rstrip("/") + "/"
        self._deliver = deliver
        self.lock = threading.RLock()
        self._wake = threading.Condition(self.lock)
        self._links: dict[str, _Rx] = {}
        self.tick = 0
        """Leader ticks seen so far: the time of links whose unit is ticks."""
        self._last_tick: tuple[int, int] | None = None
        self._faulty = 0
        """How many links have a rule (none: advance_tick has nothing to release)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def relative(self, key: str) -> str:
        return key[len(self.base):] if key.startswith(self.base) else key

    def rule_of(self, key: str) -> FaultRule | None:
        return self.config.rule_for(key, self.role, self.node)

    def delays_in_ticks(self, key: str) -> bool:
        """Whether the link of ``key`` can hold a message until a later tick: what it holds at an
        episode's last tick comes out only with the next episode's ticks."""
        rule = self.rule_of(key)
        return rule is not None and rule.faults.unit == "ticks" and rule.faults.delays

    def _rx(self, key: str) -> _Rx:
        rx = self._links.get(key)
        if rx is None:
            rule = self.rule_of(key)
            link = FaultyLink(f"{self.relative(key)}@{self.node}", rule.faults if rule else LinkFaults(),
                              self.config.seed)
            rx = self._links[key] = _Rx(key, rule, link)
            self._faulty += rule is not None
        return rx

    def manual(self, key: str) -> FaultyLink:
        """A link the node drives itself with ``send``/``due`` under :attr:`lock` (the follower's
        view of the leader's broadcast, whose tick always arrives); it is counted and reported."""
        with self.lock:
            rx = self._rx(key)
            rx.manual = True
            return rx.link

    def took(self, key: str, msg: Any, exempt: bool = False) -> None:
        """What a node that drives a :meth:`manual` link took from it (call under :attr:`lock`):
        observed for the seen-duplicate and seen-out-of-order counts. ``exempt``: a message that
        bypassed the link's faults (the follower's tick 0, whose start it always knows), counted
        apart (``exempt``), not as offered or delivered, so that dropped / offered is the loss of
        what went through the faults."""
        rx = self._rx(key)
        if exempt:
            rx.exempt += 1
        self._observe(rx, msg)

    def _now(self, rx: _Rx) -> float:
        return float(self.tick) if rx.link.faults.unit == "ticks" else time.monotonic() * 1000.0

    def offer(self, key: str, msg: Any, item: Any) -> None:
        """One message received on ``key`` (``msg`` decoded, ``item`` what to deliver)."""
        with self.lock:
            rx = self._rx(key)
            if rx.rule is None:  # a clean link: straight through, counted
                c = rx.link.counters
                c["offered"] += 1
                c["delivered"] += 1
                self._observe(rx, msg)
                self._deliver(item)
                return
            now = self._now(rx)
            rx.link.send((msg, item), now)
            self._release(rx, now)
            if rx.link.pending and rx.link.faults.unit == "ms":
                self._wake.notify()

    def _release(self, rx: _Rx, now: float) -> None:
        for msg, item in rx.link.due(now):
            self._observe(rx, msg)
            self._deliver(item)

    @staticmethod
    def _observe(rx: _Rx, msg: Any) -> None:
        if not isinstance(msg, dict) or not isinstance(msg.get("episode"), int):
            return
        e, t = msg["episode"], msg.get("tick")
        ident = (e, t, msg.get("phase"), msg.get("follower"), msg.get("agent"))
        seen = rx.seen.setdefault(e, set())
        if ident in seen:
            rx.seen_duplicates += 1
            return
        seen.add(ident)
        if len(rx.seen) > 2:  # identities of the last two episodes are enough to see duplicates
            del rx.seen[min(rx.seen)]
        if isinstance(t, int):
            stream = (msg.get("follower"), msg.get("agent"))
            last = rx.last.get(stream)
            if last is not None and (e, t) < last:
                rx.seen_out_of_order += 1
            else:
                rx.last[stream] = (e, t)

    def advance_tick(self, episode: int, tick: int) -> bool:
        """The leader's tick (episode, tick) happened; releases what links in ticks hold for it."""
        with self.lock:
            last = self._last_tick
            # a restarted leader (--resume) flies its interrupted episode again from tick 0: a new flight
            new_flight = tick == 0 and last is not None and episode >= last[0] and (episode, tick) != last
            if last is not None and (episode, tick) <= last and not new_flight:
                return False
            self._last_tick = (episode, tick)
            self.tick += 1
            if not self._faulty:
                return True
            for rx in self._links.values():
                if rx.rule is not None and not rx.manual and rx.link.faults.unit == "ticks" and rx.link.pending:
                    self._release(rx, float(self.tick))
            return True

    def release_ms(self, now_ms: float | None = None) -> float | None:
        """Deliver what links in milliseconds hold until ``now_ms`` (default: now); returns the
        next delivery time (ms, ``time.monotonic`` scale) or None."""
        with self.lock:
            now = time.monotonic() * 1000.0 if now_ms is None else now_ms
            nxt = None
            for rx in self._links.values():
                if rx.rule is None or rx.manual or rx.link.faults.unit != "ms":
                    continue
                if rx.link.pending:
                    self._release(rx, now)
                d = rx.link.next_due
                if d is not None and (nxt is None or d < nxt):
                    nxt = d
            return nxt

    def next_due_ms(self) -> float | None:
        """When (ms, ``time.monotonic`` scale) the links in milliseconds next deliver something
        they hold, or None if they hold nothing."""
        with self.lock:
            dues = [rx.link.next_due for rx in self._links.values()
                    if rx.rule is not None and not rx.manual and rx.link.faults.unit == "ms" and rx.link.pending]
            dues = [d for d in dues if d is not None]
            return min(dues) if dues else None

    def snapshot(self) -> list[dict[str, Any]]:
        """The counters of every link, sorted by key (one consistent instant)."""
        with self.lock:
            rows = []
            for key in sorted(self._links):
                rx = self._links[key]
                row = {"key": key, "rule": rx.rule.label if rx.rule else "", "unit": rx.link.faults.unit}
                row.update({c: int(rx.link.counters[c]) for c in COUNTERS})
                row.update(pending=rx.link.pending, seen_duplicates=rx.seen_duplicates,
                           seen_out_of_order=rx.seen_out_of_order, exempt=rx.exempt)
                rows.append(row)
            return rows

    def start(self, period: float, on_period: Callable[[], None]) -> None:
        """Start the delivery thread: it serves links in milliseconds, and calls ``on_period``
        every ``period`` seconds (outside the lock)."""
        if self._thread is not None:
            return

        def loop() -> None:
            next_call = time.monotonic() + period
            while not self._stop.is_set():
                nxt = self.release_ms()
                now = time.monotonic()
                if now >= next_call:
                    try:
                        on_period()
                    except Exception as exc:  # a closed session at shutdown: nothing to publish to
                        print(f"[links {self.node}] {exc!r}", file=sys.stderr)
                    next_call = now + period
                wait = next_call - now
                if nxt is not None:
                    wait = min(wait, nxt / 1000.0 - now)
                with self._wake:
                    if not self._stop.is_set():
                        self._wake.wait(timeout=max(0.0005, wait))

        self._thread = threading.Thread(target=loop, name=f"links-{self.node}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._wake:
            self._wake.notify_all()
        if self._thread is not None:
            self._thread.join(5.0)
