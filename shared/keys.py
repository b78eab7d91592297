"""Key expressions of a run. Everything sits under ``flock/<run>/`` so that two swarms on
one network never mix; a subscriber to ``flock/<run>/**`` sees the whole run.

| key | schema | publisher |
|---|---|---|
| ``flock/<run>/leader/state`` | leader_state | leader, every tick |
| ``flock/<run>/leader/transition`` | transition | leader, every step |
| ``flock/<run>/clock`` | clock | leader, episode start / end / done |
| ``flock/<run>/follower/<node>/state`` | follower_state | each follower UAV, every tick |
| ``flock/<run>/follower/<node>/transition`` | transition | each follower UAV, every step |
| ``flock/<run>/follower/<node>/ack`` | ack | each follower node, every tick |
| ``flock/<run>/eval/gamma`` | gamma | evaluator |
| ``flock/<run>/status/<node>`` | status | every node |
| ``flock/<run>/links/<node>`` | link_counts | every node: its receiving links' counters, every second and at the end |
| ``flock/<run>/alive/<role>/<node>`` | (liveliness token) | every node |
| ``flock/<run>/flush/<node>`` | (queryable) | each recorder: answers when all a node sent before has come |
"""

from __future__ import annotations

import functools
import re

from .schemas import NODE_PATTERN, RUN_PATTERN

ROOT = "flock"
DATA_KEYS = ("leader/state", "leader/transition", "clock", "follower/*/state", "follower/*/transition",
             "follower/*/ack", "eval/gamma", "status/*", "links/*")
"""The keys of the messages of a run, after ``flock/<run>/`` (``*``: a node name)."""


def check_run(run: str) -> str:
    if not isinstance(run, str) or not re.fullmatch(RUN_PATTERN.strip("^$"), run):
        raise ValueError(f"run id must match {RUN_PATTERN}, got {run!r}")
    return run


def check_node(node: str) -> str:
    if not isinstance(node, str) or not re.fullmatch(NODE_PATTERN.strip("^$"), node):
        raise ValueError(f"node name must match {NODE_PATTERN}, got {node!r}")
    return node


class Keys:
    """The key expressions of one run."""

    def __init__(self, run: str):
        self.run = check_run(run)
        self.base = f"{ROOT}/{run}"

    @property
    def all(self) -> str:
        return f"{self.base}/**"

    @property
    def leader_state(self) -> str:
        return f"{self.base}/leader/state"

    @property
    def leader_transition(self) -> str:
        return f"{self.base}/leader/transition"

    @property
    def clock(self) -> str:
        return f"{self.base}/clock"

    def follower_state(self, node: str) -> str:
        return f"{self.base}/follower/{check_node(node)}/state"

    def follower_transition(self, node: str) -> str:
        return f"{self.base}/follower/{check_node(node)}/transition"

    def ack(self, node: str) -> str:
        return f"{self.base}/follower/{check_node(node)}/ack"

    @property
    def acks(self) -> str:
        return f"{self.base}/follower/*/ack"

    @property
    def follower_transitions(self) -> str:
        """Every follower's transitions (with :attr:`leader_transition`, what the planner learns
        from). Not ``*/**/transition``: that would match ``status/transition`` and
        ``links/transition`` too, the keys of a node named ``transition``."""
        return f"{self.base}/follower/*/transition"

    @property
    def gamma(self) -> str:
        return f"{self.base}/eval/gamma"

    def status(self, node: str) -> str:
        return f"{self.base}/status/{check_node(node)}"

    def links(self, node: str) -> str:
        return f"{self.base}/links/{check_node(node)}"

    def alive(self, role: str, node: str) -> str:
        return f"{self.base}/alive/{role}/{check_node(node)}"

    def alive_role(self, role: str) -> str:
        return f"{self.base}/alive/{role}/*"

    def flush(self, node: str) -> str:
        """A recorder's queryable: it answers a query once the query has arrived, so a node that
        asks before it closes knows that everything it sent before, on the same link, has too."""
        return f"{self.base}/flush/{check_node(node)}"

    @property
    def flushes(self) -> str:
        return f"{self.base}/flush/*"


def schema_of(key: str) -> str:
    """The message schema of a data key of any run (raises ValueError for other keys)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"not a flocking key: {key!r}")
    rest = parts[2:]
    table = {("leader", "state"): "leader_state", ("leader", "transition"): "transition", ("clock",): "clock",
             ("eval", "gamma"): "gamma"}
    if tuple(rest) in table:
        return table[tuple(rest)]
    if len(rest) == 3 and rest[0] == "follower":
        schema = {"state": "follower_state", "transition": "transition", "ack": "ack"}.get(rest[2])
        if schema is not None:
            return schema
    if len(rest) == 2 and rest[0] == "status":
        return "status"
    if len(rest) == 2 and rest[0] == "links":
        return "link_counts"
    raise ValueError(f"key {key!r} carries no message schema")


@functools.lru_cache(maxsize=4096)
def sender_of(key: str) -> str | None:
    """The node a data key names (``follower/<node>/...``, ``status/<node>``, ``links/<node>``),
    whose messages must carry that name in their ``node`` field; None for a key that names none
    (the leader's and the evaluator's keys, the clock). Raises ValueError as :func:`schema_of`."""
    schema_of(key)
    rest = key.split("/")[2:]
    return rest[1] if rest[0] in ("follower", "status", "links") else None


def node_of(key: str) -> str:
    """The publishing node of a data key (``leader``, ``evaluator``, or the node segment);
    raises ValueError for a key that is not one (as :func:`schema_of` does)."""
    schema_of(key)
    rest = key.split("/")[2:]
    if rest[0] in ("follower", "status", "links"):
        return rest[1]
    if rest[0] in ("leader", "clock"):
        return "leader"
    if rest[0] == "eval":
        return "evaluator"
    return rest[0]
