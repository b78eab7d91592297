"""A follower node: one UAV by default, or ``--count N`` flown as one vectorised batch.

At every leader tick it builds z from its own state and the leader's broadcast, makes the
TD update of its previous step, acts ε-greedily and flies one step (swarm.lockstep), all
straight into the shared Q-table in OS shared memory, without locks. It publishes each
UAV's state and transition sample, and one acknowledgement per tick.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time

import numpy as np

from swarm.lockstep import LEARNS, FollowerBatch
from swarm.params import model_by_name
from swarm.trainer import LearnerConfig, Trainer

from .common import Node, add_attach_timeout, add_common, add_model_args, check_attach_timeout, stop_status


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_common(p, "follower")
    add_model_args(p)
    p.add_argument("--table", required=True, help="Name of the shared Q-table (created by the launcher or leader).")
    p.add_argument("--count", type=int, default=1, help="UAVs flown by this node as one batch.")
    p.add_argument("--first-id", type=int, default=0,
                   help="Global id of the first UAV (ids pick the random streams, as in `swarm train`).")
    p.add_argument("--alpha", default="var", help="Learning rate: a number in (0, 1] or 'var' (3.18).")
    p.add_argument("--epsilon", type=float, default=0.1, help="ε of ε-greedy.")
    add_attach_timeout(p)
    # --faults (add_common): faults on the leader's state key delay or drop its content, but the
    # tick itself still arrives, so lockstep never waits for a lost broadcast
    p.add_argument("--staleness", choices=["hold", "dead-reckon"], default="hold",
                   help="What to believe about the leader when its newest broadcast is old.")


def attach_table(name: str, run: str, timeout: float, writer: bool = True, node: Node | None = None):
    """Attach to the shared table ``name``, waiting up to ``timeout`` s for it to appear and for
    its creator to finish its header. A node stopped meanwhile (Ctrl-C, SIGTERM) closes and exits
    at once, with 128 + the signal's number (:func:`nodes.common.stop_status`)."""
    from shared.qtable import SharedQTable
    from shared.table_header import TableNotReady

    t0 = time.time()
    t_end, said = t0 + timeout, t0 - 8.0  # the first word after 2 s of waiting, then every 10 s
    while True:
        try:
            return SharedQTable.attach(name, run_id=run, writer=writer)
        except (FileNotFoundError, TableNotReady) as exc:
            if time.time() - said >= 10.0:
                who = f"[{node.name}] " if node is not None else ""
                print(f"{who}waiting for the shared Q-table {name!r} (up to {max(0.0, t_end - time.time()):.0f} s "
                      "more; the leader makes it with --create-table)", file=sys.stderr, flush=True)
                said = time.time()
            if node is not None and node.stop.is_set():
                print(f"[{node.name}] stopped while waiting for the shared Q-table {name!r}", file=sys.stderr)
                node.close()
                raise SystemExit(stop_status() or 130) from None
            if time.time() > t_end:
                what = "did not appear" if isinstance(exc, FileNotFoundError) else f"was not completed ({exc})"
                raise SystemExit(f"shared Q-table {name!r} {what} within {timeout:g} s") from None
            time.sleep(0.1)


def newer(m: dict, episode: int, tick: int, newest: dict) -> bool:
    """Whether a leader broadcast ``m``, delivered by the link at ``tick`` of ``episode``, is newer
    than the one the follower holds. A broadcast of a later tick than the current one cannot be of
    this flight: it is a late copy from an earlier flight of the same episode (a leader restarted
    with --resume flies its interrupted episode again), and believing it would make the follower
    act on where the old leader was going to be (and its staleness negative)."""
    return m["episode"] == episode and newest["tick"] < m["tick"] <= tick


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def run_from_args(args: argparse.Namespace) -> int:
    if args.count < 1 or args.first_id < 0:
        raise ValueError("--count must be >= 1 and --first-id >= 0")
    check_attach_timeout(args)
    model = model_by_name(args.model)
    cfg = LearnerConfig(algorithm="q", alpha=args.alpha, epsilon=args.epsilon, followers=args.count,
                        episodes=args.episodes, steps=args.steps, seed=args.seed)
    node = Node(args, "follower")  # checks --faults before anything starts
    table = attach_table(args.table, args.run, args.attach_timeout, node=node)
    tr = Trainer(model, cfg, q=table.q)
    batch = FollowerBatch(tr, np.arange(args.first_id, args.first_id + args.count), table.flat)
    from swarm.staleness import believe, nominal_rows

    # The leader's broadcast: every tick is acted on, but its content goes through this link
    # (clean unless a rule matches), driven here rather than in Node.subscribe
    link = node.links.manual(node.keys.leader_state)
    rows = nominal_rows(tr.bank.tan_integral)
    state_key = node.keys.follower_state(node.name)
    trans_key = node.keys.follower_transition(node.name)
    ack_key = node.keys.ack(node.name)
    st = {"newest": None, "updates": 0, "ticks": 0, "cpu0": None}
    busy = threading.Lock()

    def on_tick(msg: dict, _key: str) -> None:
        """One leader tick, on the subscription's callback thread (no hop to the main thread)."""
        with busy:
            if node.stop.is_set() or not node.acting:  # not ready (its name checked), or stopping
                return
            e, k = msg["episode"], msg["tick"]
            if st["cpu0"] is None:
                st["cpu0"] = time.process_time()
            if k == 0:  # a new episode, or one flown again by a restarted leader (--resume)
                batch.begin(e, msg["x"], msg["y"], msg["psi"])
                st["newest"] = msg  # the start is known exactly: past the link's faults, counted
                with node.links.lock:
                    node.links.took(node.keys.leader_state, msg, exempt=True)
            elif e != batch.episode:
                return  # joined mid-episode: wait for the next episode's first tick
            else:
                with node.links.lock:
                    # the link's time runs on across episodes (the leader's ticks as this node counts them),
                    # so what is still in flight at an episode's end comes out, stale, in the next one
                    now = float(node.links.tick) if link.faults.unit == "ticks" else time.time() * 1000.0
                    for m in link.pass_on(msg, now):
                        node.links.took(node.keys.leader_state, m)
                        if newer(m, e, k, st["newest"]):
                            st["newest"] = m
            newest = st["newest"]
            est, stale = believe(newest, k, args.staleness, rows, model.g, model.speed_mean)
            node.counters["staleness_sum"] += stale
            n_up = batch.step(k, est[0], est[1], est[2], int(est[3]), int(est[4]))
            st["updates"] += n_up
            st["ticks"] += 1
            # the acknowledgement first: it is all the leader waits for, the samples follow
            node.put(ack_key, "ack", node=node.name, episode=e, tick=k, followers=args.count,
                     learning=int(np.count_nonzero(batch.ints[:, LEARNS])))
            # the samples only if someone listens (recorder, planner, a plain subscriber): building and
            # validating them is a third of a tick's Python, and Zenoh would route them nowhere
            send_state, send_tr = node.heard(state_key), node.heard(trans_key)
            for j, fid in enumerate(batch.ids):
                z = batch.out_z[j]
                r = batch.out_tr[j]
                if send_state and not math.isnan(z[0]):
                    # the state z was built from: before this tick's step (the transition's start), or
                    # where the UAV is if it did not step (the episode's last tick)
                    x, y, psi, roll = ((r[0], r[1], r[2], r[3]) if not math.isnan(r[0]) else
                                       (batch.xs[j, 0], batch.xs[j, 1], batch.xs[j, 2], batch.ints[j, 0]))
                    node.put(state_key, "follower_state", node=node.name, follower=int(fid), episode=e, tick=k,
                             x=float(x), y=float(y), psi=_wrap(float(psi)),
                             roll=int(roll), z1=float(z[0]), z2=float(z[1]), z3=float(z[2]),
                             cost=float(z[3]), learning=bool(batch.ints[j, LEARNS]), leader_tick=int(newest["tick"]),
                             staleness=int(stale))
                if send_tr and not math.isnan(r[0]):
                    node.put(trans_key, "transition", node=node.name, agent="follower", follower=int(fid),
                             episode=e, tick=k, x=float(r[0]), y=float(r[1]), psi=_wrap(float(r[2])),
                             roll=int(r[3]), action=int(r[4]), x2=float(r[5]), y2=float(r[6]),
                             psi2=_wrap(float(r[7])), end_roll=float(r[8]))
            node.counters["updates"] = st["updates"]
            node.counters["ticks"] = st["ticks"]

    batch.warm_up()  # compile before the leader counts on this node's acks
    ticks_sub = node.subscribe(node.keys.leader_state, "leader_state", faults=False, handler=on_tick)
    node.subscribe(node.keys.clock, "clock")
    for key in (ack_key, state_key, trans_key):  # declared now: their matching status (Node.heard) is
        node.publisher(key)                      # settled by the first tick, not asked of a new publisher
    try:
        node.ready()
    except BaseException:
        table.close()  # refused (its name taken): the writer count it took goes back
        raise
    last_status = time.time()
    mismatch = None
    while not node.stop.is_set():
        item = node.get(0.2)
        if time.time() - last_status > 1.0:
            node.status("running")
            last_status = time.time()
        if item is not None and item[0] == "clock" and item[1]["steps"] != args.steps:
            # the random streams and the episode's end depend on T: a follower flying another T learns
            # against a run that is not the one it was asked for
            mismatch = (f"the leader flies {item[1]['steps']} steps per episode; this follower was started "
                        f"with --steps {args.steps}")
            break
        if item is not None and item[0] == "clock" and item[1]["phase"] == "done":
            break
    node.unsubscribe(ticks_sub)  # no tick starts after this ...
    with busy:  # ... and the one in progress, if any, has ended: the table can go
        node.stop.set()
    updates, ticks = st["updates"], st["ticks"]
    table.close()
    cpu = time.process_time() - st["cpu0"] if st["cpu0"] is not None else 0.0
    exempt = next((r["exempt"] for r in node.links.snapshot() if r["key"] == node.keys.leader_state), 0)
    node.close({"node": node.name, "role": "follower", "ticks": ticks, "updates": updates, "cpu_seconds": cpu,
                "rejected": sum(node.rejected.values()),
                "mean_staleness": node.counters["staleness_sum"] / max(1, ticks),
                "link": {**link.counters, "pending": link.pending, "exempt": exempt}})
    if mismatch is not None:
        raise SystemExit(f"[{node.name}] stopped: {mismatch}")
    if node.error is not None:
        raise SystemExit(f"[{node.name}] stopped by an error while flying a tick: {node.error!r}")
    return 0
