"""nodes.common.Node: messages given to a handler on the receiving thread instead of the inbox."""

from __future__ import annotations

import argparse
import threading
import time

import pytest

from nodes.common import Node
from shared.messages import pack

RUN = "nodetest"


def _node(name: str) -> Node:
    args = argparse.Namespace(run=RUN, node=name, zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                              zenoh_connect=None, zenoh_config=None, faults=None, wire=None)
    return Node(args, "leader")


def _wait(pred, timeout: float = 5.0) -> bool:
    t_end = time.time() + timeout
    while time.time() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_a_handler_gets_the_messages_on_another_thread_through_the_link_and_not_the_inbox():
    node = _node("n1")
    try:
        got = []
        node.subscribe(node.keys.acks, "ack", handler=lambda m, k: got.append((m["tick"], k, threading.get_ident())))
        node.subscribe(node.keys.clock, "clock")
        pub = node.session.declare_publisher(node.keys.ack("f0"))
        time.sleep(0.2)
        for t in range(5):
            pub.put(pack("ack", RUN, node="f0", episode=0, tick=t, followers=1, learning=1))
        assert _wait(lambda: len(got) == 5), got
        assert [t for t, _, _ in got] == list(range(5))  # in order
        assert all(k == node.keys.ack("f0") for _, k, _ in got)
        assert threading.get_ident() not in {th for _, _, th in got}
        assert node.inbox.empty()
        row = next(r for r in node.links.snapshot() if r["key"] == node.keys.ack("f0"))
        assert row["offered"] == row["delivered"] == 5  # through the (clean) link, counted
        assert node.error is None and not node.stop.is_set()
    finally:
        node.close()


def test_an_ack_on_the_key_of_another_follower_is_dropped_and_counted():
    node = _node("n4")
    try:
        got = []
        node.subscribe(node.keys.acks, "ack", handler=lambda m, k: got.append((m["node"], m["tick"])))
        pub = node.session.declare_publisher(node.keys.ack("f0"))
        time.sleep(0.2)
        pub.put(pack("ack", RUN, node="f9", episode=0, tick=0, followers=1, learning=1))  # f9's ack on f0's key
        pub.put(pack("ack", RUN, node="f0", episode=0, tick=1, followers=1, learning=1))
        assert _wait(lambda: len(got) == 1), got
        time.sleep(0.1)
        assert got == [("f0", 1)] and node.rejected["ack"] == 1
    finally:
        node.close()


def test_an_exception_in_a_handler_stops_the_node_and_is_kept():
    node = _node("n2")
    try:
        calls = []

        def bad(m, k):
            calls.append(m["tick"])
            raise RuntimeError("boom")

        node.subscribe(node.keys.acks, "ack", handler=bad)
        pub = node.session.declare_publisher(node.keys.ack("f0"))
        time.sleep(0.2)
        pub.put(pack("ack", RUN, node="f0", episode=0, tick=0, followers=1, learning=1))
        assert _wait(node.stop.is_set)
        assert isinstance(node.error, RuntimeError) and str(node.error) == "boom"
        pub.put(pack("ack", RUN, node="f0", episode=0, tick=1, followers=1, learning=1))
        time.sleep(0.3)
        assert calls == [0]  # a stopped node's handler is not called again
    finally:
        node.close()


def test_a_handler_gets_messages_that_a_faulty_link_held_back_on_the_links_thread():
    """Acks delayed 80 ms by a fault reach the handler later, in order, under the links' lock, on
    the links' delivery thread, and still never through the inbox."""
    args = argparse.Namespace(run=RUN, node="n3", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                              zenoh_connect=None, zenoh_config=None, wire=None,
                              faults='[[link]]\nlink = "follower->leader"\nlatency = 80\nunit = "ms"\n')
    node = Node(args, "leader")
    try:
        got = []

        def on_ack(m, k):
            assert node.links.lock._is_owned()  # delivered under the links' lock
            got.append((m["tick"], time.monotonic(), threading.current_thread().name))

        node.subscribe(node.keys.acks, "ack", handler=on_ack)
        pub = node.session.declare_publisher(node.keys.ack("f0"))
        time.sleep(0.2)
        sent = {}
        for t in range(4):
            sent[t] = time.monotonic()
            pub.put(pack("ack", RUN, node="f0", episode=0, tick=t, followers=1, learning=1))
        assert _wait(lambda: len(got) == 4), got
        assert [t for t, _, _ in got] == [0, 1, 2, 3]
        assert all(at - sent[t] >= 0.075 for t, at, _ in got), [(t, at - sent[t]) for t, at, _ in got]
        # released by the links' thread, or (for one held back until the next message came in, under
        # load) by the thread that offered that message: never by this one, never through the inbox
        assert threading.current_thread().name not in {name for _, _, name in got}
        assert node.inbox.empty() and node.error is None
        row = next(r for r in node.links.snapshot() if r["key"] == node.keys.ack("f0"))
        assert row["offered"] == row["delivered"] == row["delayed"] == 4 and row["rule"]
    finally:
        node.close()


def test_heard_follows_the_subscribers_of_a_key_in_other_sessions():
    """Node.heard is Zenoh's matching status: False while nobody subscribes to the key, True
    once a subscriber of another session matches it, False again when it is undeclared."""
    from shared.session import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    a = Node(argparse.Namespace(run=RUN, node="h1", zenoh_mode=None, zenoh_listen=ep, zenoh_connect=None,
                                zenoh_config=None, faults=None, wire=None), "follower")
    b = None
    try:
        key = a.keys.follower_state("f0")
        assert not a.heard(key)
        args = argparse.Namespace(run=RUN, node="h2", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                                  zenoh_connect=ep, zenoh_config=None, faults=None, wire=None)
        b = Node(args, "follower")
        time.sleep(0.5)
        assert not a.heard(key)  # b exists but does not subscribe
        sub = b.subscribe(f"{b.keys.base}/follower/*/state", "follower_state")
        assert _wait(lambda: a.heard(key)), "the subscriber of the other session was never seen"
        assert not a.heard(a.keys.follower_transition("f0"))  # another key stays unheard
        b.unsubscribe(sub)
        assert _wait(lambda: not a.heard(key))
    finally:
        a.close()
        if b is not None:
            b.close()


_LEFT_OPEN = """
import argparse, sys
from nodes.common import Node, abandon_open_nodes
args = argparse.Namespace(run="{run}", node="n1", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                          zenoh_connect=None, zenoh_config=None, faults=None, wire=None)
n = Node(args, "leader")
n.subscribe(n.keys.clock, "clock", handler=lambda m, k: None)
n.ready()
print("abandoned", abandon_open_nodes(), flush=True)
raise SystemExit(3)  # as an error escaping run_from_args would: the process must still end
"""


def test_a_node_stopped_by_an_error_before_its_close_still_lets_its_process_exit():
    """Zenoh's callback threads are not daemons: a node left open keeps its process alive for ever
    (it ignores SIGTERM too, whose handler only sets ``stop``). ``swarm node`` abandons every open
    node when an error ends it; without that this script does not end."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", _LEFT_OPEN.format(run=f"{RUN}x")], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        p.kill()
        p.communicate()
        raise AssertionError("the process did not end after its node was abandoned") from None
    assert p.returncode == 3 and out.strip() == "abandoned 1", err[-2000:]


def test_drain_waits_for_what_a_link_in_milliseconds_still_holds(tmp_path):
    """A node ending on 'done' drains its inbox: past the 0.3 s of quiet it goes on while a link in
    milliseconds holds something due within the drain's limit (transitions delayed 800 ms reached a
    planner never before)."""
    cfg = tmp_path / "faults.toml"
    cfg.write_text('seed = 1\n[[link]]\nkey = "flock/*/eval/gamma"\nlatency = 800\nunit = "ms"\n')
    args = argparse.Namespace(run=RUN, node="drainer", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                              zenoh_connect=None, zenoh_config=None, faults=str(cfg), wire=None)
    n = Node(args, "evaluator")
    try:
        key = n.keys.gamma
        msg = {"node": "evaluator", "episode": 3, "gamma_ave": 1.0, "sigma": 0.0, "n": 2}
        n.links.offer(key, msg, ("gamma", msg, key))
        assert n.links.next_due_ms() is not None
        t0 = time.monotonic()
        got = list(n.drain(quiet=0.3, limit=3.0))
        assert [g[1]["episode"] for g in got] == [3] and 0.7 < time.monotonic() - t0 < 2.5
        assert n.links.next_due_ms() is None
        n.links.offer(key, msg, ("gamma", msg, key))  # due after the limit: the drain does not wait for it
        t0 = time.monotonic()
        assert list(n.drain(quiet=0.1, limit=0.5)) == [] and time.monotonic() - t0 < 0.7
    finally:
        n.close()


def test_a_repeated_clock_message_is_acted_on_once_until_a_leader_has_left():
    """A duplicating link (or network) hands the same 'start' over twice: the planner planned and
    the evaluator measured that episode twice. The copy is dropped and counted. Once a leader's
    liveliness token has gone (a crash), the same announcement is delivered again: a leader
    restarted with --resume flies its interrupted episode again, and that start is acted on."""
    from shared.session import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    n = Node(argparse.Namespace(run=RUN, node="clocked", zenoh_mode=None, zenoh_listen=ep, zenoh_connect=None,
                                zenoh_config=None, faults=None, wire=None), "evaluator")
    lead = None
    try:
        n.subscribe(n.keys.clock, "clock")
        start = {"episode": 4, "tick": 0, "phase": "start", "episodes": 9, "steps": 30, "followers": 1}
        end = {**start, "phase": "end", "tick": 30}
        key = n.keys.clock
        for m in (start, start, end, start):
            n._deliver(("clock", m, key))
        got = [n.inbox.get_nowait()[1]["phase"] for _ in range(n.inbox.qsize())]
        assert got == ["start", "end"] and n.counters["clock_repeats_ignored"] == 2
        lead = Node(argparse.Namespace(run=RUN, node="leader", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                                       zenoh_connect=ep, zenoh_config=None, faults=None, wire=None), "leader")
        leaders = n._track_alive("leader", lambda *_: None)
        lead.ready()
        assert _wait(lambda: "leader" in leaders), "the leader's token never reached the other session"
        n._deliver(("clock", start, key))  # a leader came, but none left: still a copy
        assert n.counters["clock_repeats_ignored"] == 3
        # what a faulty link still holds of this leader comes out after it has gone: received before,
        # it counts as this leader's (a held first copy is delivered, a held second copy is not)
        held_start = {**start, "episode": 5}
        held_copy = end  # delivered above: this is its second copy, still in a link
        n._stamp_clock(held_start)
        n._stamp_clock(held_copy)
        lead.close()
        lead = None
        assert _wait(lambda: n._leaders_gone == 1), "the leader's token was never seen to go"
        n._deliver(("clock", held_start, key))
        n._deliver(("clock", held_copy, key))
        assert n.counters["clock_repeats_ignored"] == 4
        # the restarted leader's announcements of episodes 4 and 5, received now: delivered, once each
        again4, again5 = dict(start), dict(held_start)
        for m in (again4, again5):
            n._stamp_clock(m)
        for m in (again4, again4, again5):
            n._deliver(("clock", m, key))
        got = [n.inbox.get_nowait()[1] for _ in range(n.inbox.qsize())]
        assert got == [held_start, start, held_start] and n.counters["clock_repeats_ignored"] == 5
    finally:
        n.close()
        if lead is not None:
            lead.close()


def test_a_node_acts_from_the_moment_its_token_can_be_seen():
    """A leader that sees a follower's token may send tick 0 before ``declare_token`` has returned in
    the follower: ``acting`` (what the follower's tick handler asks) is set before the token is
    declared, so that tick is not ignored (it was: under load a follower skipped whole episodes);
    and a declaration that fails leaves the node not acting."""
    args = argparse.Namespace(run=RUN, node="f-act", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                              zenoh_connect=None, zenoh_config=None, faults=None, wire=None)
    node = Node(args, "evaluator")
    real = node.session

    class Liveliness:
        def __init__(self, fail: bool):
            self.fail = fail

        def declare_token(self, key):
            seen.append(node.acting)  # what a tick arriving on another thread right now would see
            if self.fail:
                raise RuntimeError("refused")
            return real.liveliness().declare_token(key)

        def get(self, *a, **kw):
            return real.liveliness().get(*a, **kw)

    class Session:
        def __init__(self, fail: bool):
            self.fail = fail

        def liveliness(self):
            return Liveliness(self.fail)

        def __getattr__(self, name):
            return getattr(real, name)

    seen: list[bool] = []
    try:
        assert not node.acting
        node.session = Session(fail=True)
        with pytest.raises(RuntimeError, match="refused"):
            node.ready()
        assert seen == [True] and not node.acting and node.token is None
        node.session = Session(fail=False)
        node.ready()
        assert seen == [True, True] and node.acting and node.token is not None
    finally:
        node.session = real
        node.close({})


def test_wait_peers_waits_for_a_link_to_each_role_named(capsys):
    """--wait-peers: a node waits, before it is ready, until it sees a token of each role named (in a
    mesh of peers, once the two are linked); with none to be seen it goes on after the wait and says
    so; a name that is no role is refused."""
    from nodes.common import peer_roles

    assert peer_roles("recorder,planner") == ("recorder", "planner") and peer_roles("") == ()
    with pytest.raises(ValueError, match="--wait-peers: recordr is no role"):
        peer_roles("recordr")
    args = argparse.Namespace(run=RUN, node="wp", zenoh_mode=None, zenoh_listen="tcp/127.0.0.1:0",
                              zenoh_connect=None, zenoh_config=None, faults=None, wire=None, wait_peers="recorder")
    node = Node(args, "follower")
    try:
        t0 = time.monotonic()
        assert node.link_peers(wait=0.5) == ["recorder"] and time.monotonic() - t0 >= 0.5
        assert "no link to a recorder after 0.5 s (--wait-peers): going on" in capsys.readouterr().err
        tok = node.session.liveliness().declare_token(node.keys.alive("recorder", "rec"))  # seen as soon as it exists
        try:
            t0 = time.monotonic()
            assert node.link_peers(wait=5.0) == [] and time.monotonic() - t0 < 2.0
        finally:
            tok.undeclare()
    finally:
        node.close({})
