"""What the messages on a lockstep tick's path cost: the 5-process fan-out of
bench_swarm.py, with each echo doing a follower's work in its Zenoh callback, measured in one
run beside the bare fan-out (no decoding, no work).

Variants (each echo, per round):
  json3   decode the ping as a `leader_state` (shared.messages), a 15-µs busy kernel, then
          encode and publish an `ack`, a `follower_state` and a `transition` (what a follower
          node does per tick), the leader decoding the acks;
  json1   the same with the ack only;
  binary3 a struct-packed ping, the 15-µs kernel, then a struct-packed ack, state and
          transition (the three messages a follower node sends per tick, in about the sizes
          of their binary layouts in shared.messages, without its validation);
  binary2 the same with the state and the transition in one message;
  binary1 the same with the ack only.

    python benchmarks/fan_variants.py [--rounds 3000] [--echoes 5]

Ends with one JSON line. The emulator's follower nodes correspond to binary3 with validation
(before the binary layout, to json3 plus a hop from the callback to the node's main thread).
"""

from __future__ import annotations

import argparse
import json
import os
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ECHO = r'''
import os, struct, sys, time, zenoh
from shared.messages import decode, encode
from shared.session import SessionSpec, build_config
s = zenoh.open(build_config(SessionSpec(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],))))
name, variant = "f" + sys.argv[2], sys.argv[3]
ack = s.declare_publisher("bench/fv/pong/" + name)
p_state = s.declare_publisher("bench/fv/state/" + name)
p_tr = s.declare_publisher("bench/fv/tr/" + name)
st = dict(follower=0, x=1.0, y=2.0, psi=0.3, roll=1, z1=1.0, z2=2.0, z3=0.1, cost=3.0, learning=True,
          leader_tick=5, staleness=0)
tr = dict(agent="follower", follower=0, x=1.0, y=2.0, psi=0.3, roll=1, action=2, x2=1.0, y2=2.0, psi2=0.3,
          end_roll=1.0)

def kernel():
    t = time.perf_counter()
    while time.perf_counter() - t < 15e-6:
        pass

def on_ping(smp):
    b = smp.payload.to_bytes()
    if variant == "none":
        ack.put(b)
    elif variant.startswith("json"):
        m = decode(b, "leader_state", "r")
        kernel()
        ack.put(encode("ack", "r", node=name, episode=m["episode"], tick=m["tick"], followers=1, learning=1))
        if variant == "json3":
            p_state.put(encode("follower_state", "r", node=name, episode=m["episode"], tick=m["tick"], **st))
            p_tr.put(encode("transition", "r", node=name, episode=m["episode"], tick=m["tick"], **tr))
    else:
        e, k, *_ = struct.unpack("<iidddbbd", b)
        kernel()
        ack.put(struct.pack("<iii", e, k, 1))
        if variant == "binary2":
            p_state.put(struct.pack("<iii16d", e, k, 0, *([1.0] * 16)))
        elif variant == "binary3":
            p_state.put(struct.pack("<iii8d", e, k, 0, *([1.0] * 8)))
            p_tr.put(struct.pack("<iii8d", e, k, 0, *([1.0] * 8)))

sub = s.declare_subscriber("bench/fv/ping", on_ping)
print("ready", flush=True)
sys.stdin.read()
os._exit(0)
'''


def measure(variant: str, n_echo: int, rounds: int) -> float:
    import zenoh

    from shared.messages import decode, encode
    from shared.session import SessionSpec, build_config, free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(build_config(SessionSpec(listen=(ep,))))
    lock, state, done = threading.Lock(), {"round": -1, "got": 0}, threading.Event()

    def on_pong(smp) -> None:
        b = smp.payload.to_bytes()
        if variant == "none":
            r = int(b)
        elif variant.startswith("json"):
            m = decode(b, "ack", "r")
            r = m["episode"] * 31 + m["tick"]
        else:
            e, k, _ = struct.unpack("<iii", b)
            r = e * 31 + k
        with lock:
            if r == state["round"]:
                state["got"] += 1
                if state["got"] >= n_echo:
                    done.set()

    sub = s.declare_subscriber("bench/fv/pong/*", on_pong)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    kids = [subprocess.Popen([sys.executable, "-c", ECHO, ep, str(i), variant], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True, env=env) for i in range(n_echo)]
    for k in kids:
        if k.stdout.readline().strip() != "ready":
            raise SystemExit(f"an echo process failed to start (exit {k.wait(10)})")
    pub = s.declare_publisher("bench/fv/ping")
    i = [0]

    def one(timeout: float) -> bool:
        i[0] += 1
        e, k = divmod(i[0], 31)
        with lock:
            state["round"], state["got"] = i[0], 0
            done.clear()
        if variant == "none":
            pub.put(b"%d" % i[0])
        elif variant.startswith("json"):
            pub.put(encode("leader_state", "r", episode=e, tick=k, x=1.0, y=2.0, psi=0.3, roll=1, command=2,
                           time=time.time()))
        else:
            pub.put(struct.pack("<iidddbbd", e, k, 1.0, 2.0, 0.3, 1, 2, time.time()))
        return done.wait(timeout)

    t_end = time.time() + 15
    while time.time() < t_end and not one(0.2):
        pass
    for _ in range(200):
        one(1.0)
    c0, s0 = [_cpu_seconds(k.pid) for k in kids], time.process_time()
    t0 = time.perf_counter()
    complete = sum(one(1.0) for _ in range(rounds))
    dt = time.perf_counter() - t0
    cpu = {"pinger": (time.process_time() - s0) / rounds,
           "echo_mean": sum(_cpu_seconds(k.pid) - c for k, c in zip(kids, c0, strict=True)) / len(kids) / rounds}
    for k in kids:
        k.stdin.close()
        k.wait(10)
    sub.undeclare()
    s.close()
    if complete < rounds:
        raise SystemExit(f"{variant}: only {complete} of {rounds} rounds heard all {n_echo} echoes")
    return rounds / dt, cpu


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far [s] (/proc/PID/stat), all its threads."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3000, help="ping rounds per variant")
    ap.add_argument("--echoes", type=int, default=5, help="echo processes (as follower processes)")
    a = ap.parse_args()
    res, cpus = {}, {}
    for v in ("none", "json3", "json1", "binary3", "binary2", "binary1"):
        res[v], cpus[v] = measure(v, a.echoes, a.rounds)
        c = cpus[v]
        print(f"{v:8s} {res[v]:7.0f} rounds/s  ({res[v] / res['none']:.2f} of the bare fan-out); CPU per round: "
              f"pinger {c['pinger'] * 1e6:4.0f} µs, each echo {c['echo_mean'] * 1e6:4.0f} µs, all "
              f"{(c['pinger'] + a.echoes * c['echo_mean']) * 1e3:.2f} ms", flush=True)
    print(json.dumps({"echoes": a.echoes, "rounds": a.rounds, "rounds_per_s": res, "cpu_s_per_round": cpus}))


if __name__ == "__main__":
    main()
