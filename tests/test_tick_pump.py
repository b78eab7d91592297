"""nodes.leader.TickPump: lockstep ticks advanced by the thread that completes them, fed by
TickPump.book as the leader's ack handler feeds it."""

from __future__ import annotations

import queue
import threading
import time

from nodes.common import Inbox
from nodes.leader import TickPump

STEPS = 6


class _Node:
    def __init__(self):
        self.inbox: queue.Queue = Inbox()
        self.stop = threading.Event()

    def get(self, timeout):
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None


class _Swarm:
    """A pump, the acks it waits for, and followers that answer each published tick on threads
    of their own (``answer``: the followers that answer; ``inline``: one answers inside publish,
    as an ack released by a fault in ticks does inside the leader's put)."""

    def __init__(self, followers=("f0", "f1"), deadline=2.0, answer=None, inline=None):
        self.node = _Node()
        self.followers = set(followers)
        self.answer = set(followers) if answer is None else set(answer)
        self.inline = inline
        self.published: list[tuple[int, int]] = []
        self.threads: set[int] = set()
        self.pump = TickPump(self.node, self.publish, self.followers, STEPS, deadline, 0)

    def ack(self, name, e, k):
        self.pump.book({"node": name, "episode": e, "tick": k})  # what the leader's ack handler does

    def publish(self, e, k):
        self.published.append((e, k))
        self.threads.add(threading.get_ident())
        for name in sorted(self.answer):
            if name == self.inline:
                self.ack(name, e, k)
            else:
                threading.Thread(target=self.later, args=(name, e, k)).start()

    def later(self, name, e, k):
        time.sleep(0.005)  # a network's round trip: the publishing thread has let go of the pump
        self.ack(name, e, k)


def test_every_tick_is_published_once_in_order():
    sw = _Swarm()
    for e in range(3):
        assert sw.pump.fly(e, set(sw.followers), handle=lambda item: None)
    assert sw.published == [(e, k) for e in range(3) for k in range(STEPS + 1)]
    assert sw.pump.ticks == 3 * (STEPS + 1) and sw.pump.timeouts == 0
    assert sw.pump.acks == {}  # every tick's acks were dropped once it was done


def test_the_acking_threads_advance_the_ticks_while_the_main_thread_sleeps():
    """With the main thread's inbox wait taking a whole second each time, the episode still ends
    within about one such wait: its ticks went out from the threads that completed them."""
    sw = _Swarm()
    slow = sw.node.get

    def get(timeout):
        time.sleep(1.0)
        return slow(0.0)

    sw.node.get = get
    t = time.perf_counter()
    assert sw.pump.fly(0, set(sw.followers), handle=lambda item: None)
    assert time.perf_counter() - t < 2.5  # the main thread would have needed STEPS + 1 waits
    assert sw.published == [(0, k) for k in range(STEPS + 1)] and sw.pump.timeouts == 0
    assert sw.threads - {threading.get_ident()}


def test_an_ack_released_inside_publish_advances_without_recursion_or_deadlock():
    sw = _Swarm(inline="f0")
    assert sw.pump.fly(0, set(sw.followers), handle=lambda item: None)
    assert sw.published == [(0, k) for k in range(STEPS + 1)] and sw.pump.timeouts == 0


def test_a_silent_follower_costs_the_deadline_and_one_that_leaves_costs_nothing():
    sw = _Swarm(deadline=0.05, answer={"f0"})
    t = time.perf_counter()
    assert sw.pump.fly(0, set(sw.followers), handle=lambda item: None)
    assert sw.pump.timeouts == STEPS + 1 and time.perf_counter() - t >= 0.05 * (STEPS + 1)
    sw.followers.discard("f1")  # its liveliness token went: no longer awaited
    t = time.perf_counter()
    assert sw.pump.fly(1, {"f0", "f1"}, handle=lambda item: None)
    assert sw.pump.timeouts == STEPS + 1 and time.perf_counter() - t < 0.05 * (STEPS + 1)
    assert sw.published[-(STEPS + 1):] == [(1, k) for k in range(STEPS + 1)]


def test_a_completed_tick_wakes_the_main_thread_once_when_it_paces_the_ticks():
    """With --max-rate or the real-time clock the pump is not flying: book() puts one
    ("tick_acked", ...) in the inbox when the awaited tick is complete, and nothing before."""
    sw = _Swarm()
    assert sw.pump.settle((0, 3), {"f0", "f1"}, time.perf_counter() + 30) is None  # now awaited, as the paced loop does
    sw.pump.book({"node": "f0", "episode": 0, "tick": 3})
    sw.pump.book({"node": "f1", "episode": 0, "tick": 2})  # an old tick: booked, wakes nobody
    assert sw.node.inbox.empty()
    sw.pump.book({"node": "f1", "episode": 0, "tick": 3})
    assert sw.node.inbox.get_nowait() == ("tick_acked", {"episode": 0, "tick": 3}, "") and sw.node.inbox.empty()
    assert sw.published == []


def test_settle_tells_complete_nobody_and_late_and_drops_the_acks_of_a_tick_that_is_over():
    sw = _Swarm(followers=("f0", "f1"))
    far = time.perf_counter() + 30
    sw.pump.book({"node": "f0", "episode": 0, "tick": 1})
    assert sw.pump.settle((0, 1), {"f0", "f1"}, far) is None
    sw.pump.book({"node": "f1", "episode": 0, "tick": 1})
    assert sw.pump.settle((0, 1), {"f0", "f1"}, far) == "complete" and (0, 1) not in sw.pump.acks
    assert sw.pump.settle((0, 2), {"f0", "f1"}, time.perf_counter() - 1) == "late"
    sw.followers.clear()  # every awaited follower has gone
    assert sw.pump.settle((0, 3), {"f0", "f1"}, far) == "nobody"
    sw.pump.book({"node": "f0", "episode": 0, "tick": 9})
    sw.pump.book({"node": "f0", "episode": 1, "tick": 0})
    sw.pump.forget_before(1)
    assert list(sw.pump.acks) == [(1, 0)]


def test_other_inbox_items_are_handled_and_a_stop_ends_the_episode_early():
    sw = _Swarm(answer=set(), deadline=30.0)  # nobody answers: the pump waits at tick 0
    handled = []
    sw.node.inbox.put(("gamma", {"episode": 0}, ""))
    threading.Timer(0.3, sw.node.stop.set).start()
    assert not sw.pump.fly(0, set(sw.followers), handle=handled.append)
    assert handled == [("gamma", {"episode": 0}, "")] and sw.published == [(0, 0)]
    assert not sw.pump.active


_TINY_TIMEOUTS = """
import contextlib
import queue
from nodes.common import Inbox
q = Inbox()
for _ in range(20_000):  # as the max-rate leader's: a message, taken, then a wait of a few µs
    q.put(1)
    q.get()
    with contextlib.suppress(queue.Empty):  # the wait runs out at once: what is tested is that it returns
        q.get(timeout=1e-6)
print("no hang")
"""


def test_the_inbox_never_hangs_on_a_timeout_that_runs_out_at_once():
    """CPython 3.11's SimpleQueue.get(timeout=1e-6) waits for ever here within a few iterations
    (its lock is free after a put and a get; it takes it, then its second look finds a negative
    time left, which means no limit): a leader under --max-rate hung so, SIGTERM and all. The
    nodes' inbox must return (20,000 rounds take about 2 s)."""
    import subprocess
    import sys

    try:
        out = subprocess.run([sys.executable, "-c", _TINY_TIMEOUTS], capture_output=True, text=True, timeout=60)
    except subprocess.TimeoutExpired:
        raise AssertionError("the inbox's get(timeout=1e-6) hung") from None
    assert out.returncode == 0 and out.stdout.strip() == "no hang", out.stderr
