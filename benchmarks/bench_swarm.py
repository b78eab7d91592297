"""Benchmark of the swarm emulator on this machine, measured in one run:

- the Zenoh round-trip floor between two processes on loopback (ping → pong);
- the fan-out floor: one process publishes a ping that 5 echo processes answer from their
  Zenoh callbacks, and waits for all 5 pongs (no decoding, no work, no main-thread hop): the
  most a lockstep tick with 5 follower processes could reach with this stack on this machine;
- the lockstep tick rate of `swarm up` with 5 follower processes (no evaluator, no
  recorder, no planner), beside those floors: three swarms one after the other (the load of
  this shared machine changes from minute to minute), their median against the target, each
  followed by a swarm whose leader keeps the CPUs from halting (``--keep-awake``, one
  SCHED_IDLE spinner per CPU, nodes/idler.py), and the ratio of each such pair;
- the planner node's throughput (TD updates per second) against the in-process planner's,
  like for like: the swarm with --plan-barrier (the planner plans while on-line flight
  waits, as Algorithm 2 does in process) against the in-process trainer flying the same
  episodes with the same settings, alternated pair by pair (``--planner-pairs``, 3), each
  pair's ratio reported and their median against the target; and, for information, the
  concurrent planner (no barrier), which shares the two cores with the lockstep swarm;
- resident memory per node and for the whole swarm, with the shared table counted once.

    python benchmarks/bench_swarm.py [--episodes 40] [--planner-agents 2000000] [--planner-episodes 6]

Ends with one JSON line. Targets (issue 4): ≥ 1000 lockstep ticks/s; the planner keeps
≥ 90% of its in-process throughput; the Q-table is held once.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ECHO = """
import sys, time, zenoh, json
from shared.session import SessionSpec, build_config
s = zenoh.open(build_config(SessionSpec(listen=("tcp/127.0.0.1:0",), connect=(sys.argv[1],))))
pub = s.declare_publisher("bench/pong")
sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
print("ready", flush=True)
sys.stdin.read()
import os
os._exit(0)
"""


def zenoh_rtt(n: int = 2000) -> dict[str, float]:
    import zenoh

    from shared.session import SessionSpec, build_config, free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(build_config(SessionSpec(listen=(ep,))))
    got = threading.Event()
    sub = s.declare_subscriber("bench/pong", lambda smp: got.set())
    child = subprocess.Popen([sys.executable, "-c", ECHO, ep], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True, env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    child.stdout.readline()
    pub = s.declare_publisher("bench/ping")
    t_end = time.time() + 15
    while time.time() < t_end:  # until the route is up
        got.clear()
        pub.put(b"{}")
        if got.wait(0.2):
            break
    rtts = []
    for i in range(n):
        got.clear()
        t = time.perf_counter()
        pub.put(b'{"i":%d}' % i)
        if got.wait(1.0):
            rtts.append(time.perf_counter() - t)
    child.stdin.close()
    child.wait(10)
    sub.undeclare()
    s.close()
    med = statistics.median(rtts)
    return {"median_s": med, "p90_s": sorted(rtts)[int(0.9 * len(rtts))], "floor_ticks_per_s": 1.0 / med,
            "samples": len(rtts)}


def fan_floor(n_echo: int = 5, rounds: int = 3000) -> dict[str, float]:
    """Rounds per second of ping → ``n_echo`` pongs, each echo answering from its callback
    with no decoding and no work (benchmarks/fan_variants.py, variant ``none``)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from fan_variants import measure

    rate, cpu = measure("none", n_echo, rounds)
    return {"echo_processes": n_echo, "rounds": rounds, "complete": rounds, "rounds_per_s": rate,
            "cpu_s_per_round": {**cpu, "all": cpu["pinger"] + n_echo * cpu["echo_mean"]}}


def shm_huge() -> str:
    """The ``huge=`` option of the /dev/shm mount (tmpfs): ``never`` (its default) gives files 4-kB
    pages, ``within_size`` or ``always`` 2-MB pages; the shared table asks for 2-MB pages on any
    mount (``MADV_COLLAPSE``), and the per-node ``ShmemPmdMapped`` says what it got."""
    try:
        mounts = [line.split() for line in Path("/proc/mounts").read_text().splitlines()]
    except OSError:
        return "unknown"
    opts = [m[3] for m in mounts if len(m) > 3 and m[1] == "/dev/shm"]
    if not opts:
        return "unknown"
    huge = [o.split("=", 1)[1] for o in opts[-1].split(",") if o.startswith("huge=")]  # the last mount wins
    return huge[0] if huge else "never"


def _pmd_mapped_kb(pid: str) -> int:
    """kB of shared memory this process maps in 2-MB pages (ShmemPmdMapped), 0 if unknown."""
    with contextlib.suppress(OSError, ValueError, IndexError):  # a process gone, or a kernel without the field
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("ShmemPmdMapped:"):
                return int(line.split()[1])
    return 0


def rss_sampler(run: str, stop: threading.Event, peak: dict) -> None:
    while not stop.is_set():
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                if b"--run" not in cmd or run.encode() not in cmd or b"node" not in cmd:
                    continue
                role = cmd[cmd.index(b"node") + 1].decode()
                name = cmd[cmd.index(b"--node") + 1].decode() if b"--node" in cmd else role
                st = {k: int(v.split()[0]) for k, v in (line.split(":", 1) for line in
                      Path(f"/proc/{pid}/status").read_text().splitlines()) if k in ("VmRSS", "RssAnon", "RssShmem",
                                                                                       "RssFile")}
                st["ShmemPmdMapped"] = _pmd_mapped_kb(pid)
            except (OSError, ValueError, IndexError):
                continue
            cur = peak.setdefault(name, {"VmRSS": 0, "RssAnon": 0, "RssShmem": 0, "RssFile": 0, "ShmemPmdMapped": 0})
            for k, v in st.items():
                cur[k] = max(cur[k], v)
        time.sleep(0.2)


def swarm(args: list[str], run: str, out: str, sample: bool = False) -> tuple[dict, dict]:
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--run", run, "--out", out, "--json", *args]
    peak: dict = {}
    stop = threading.Event()
    th = threading.Thread(target=rss_sampler, args=(run, stop, peak), daemon=True)
    if sample:
        th.start()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    stop.set()
    if res.returncode != 0:
        raise SystemExit(f"swarm up failed:\n{res.stderr[-2000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1]), peak


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=40, help="episodes of each lockstep swarm")
    ap.add_argument("--planner-agents", type=int, default=2_000_000, help="N_p, planner agents per pass")
    ap.add_argument("--planner-episodes", type=int, default=6, help="episodes (one pass each) of every planner run")
    ap.add_argument("--lockstep-runs", type=int, default=3, help="lockstep swarms flown one after the other")
    ap.add_argument("--planner-pairs", type=int, default=3,
                    help="in-process planner runs and planner-node swarms, alternated; the ratio is their median")
    a = ap.parse_args()
    out = tempfile.mkdtemp(prefix="bench-swarm-")
    res: dict = {}
    res["shm_huge"] = shm_huge()
    print(f"/dev/shm is mounted with huge={res['shm_huge']}; the shared table asks for 2-MB pages on any mount "
          "(docs/emulator.md, \"Huge pages\"): see \"in 2-MB pages\" per node at the end")
    rtt = zenoh_rtt()
    res["zenoh_rtt"] = rtt
    print(f"Zenoh round trip on loopback: median {rtt['median_s'] * 1e3:.3f} ms, p90 {rtt['p90_s'] * 1e3:.3f} ms "
          f"-> floor {rtt['floor_ticks_per_s']:.0f} ticks/s")

    from nodes import idler

    spinners = idler.start(os.cpu_count() or 2)
    try:
        rtt_awake = zenoh_rtt()
    finally:
        idler.stop(spinners)
    res["zenoh_rtt_keep_awake"] = rtt_awake
    print(f"the same with a SCHED_IDLE spinner per CPU (nodes/idler.py): median {rtt_awake['median_s'] * 1e3:.3f} ms, "
          f"p90 {rtt_awake['p90_s'] * 1e3:.3f} ms")

    fan = fan_floor(5)
    res["fan_out_floor"] = fan
    fc = fan["cpu_s_per_round"]
    print(f"fan-out floor, ping -> 5 echo processes -> 5 pongs: {fan['rounds_per_s']:.0f} rounds/s "
          f"({fan['complete']}/{fan['rounds']} complete); CPU per round: pinger {fc['pinger'] * 1e6:.0f} µs, "
          f"each echo {fc['echo_mean'] * 1e6:.0f} µs, all {fc['all'] * 1e3:.2f} ms")

    # lockstep swarms one after the other (the machine's load changes from run to run), each plain
    # swarm followed by one whose leader keeps the CPUs awake (--keep-awake, SCHED_IDLE spinners)
    spin = os.cpu_count() or 2
    runs: dict[str, list] = {"plain": [], "keep_awake": []}
    for i in range(a.lockstep_runs):
        for mode, extra in (("plain", []), ("keep_awake", ["--keep-awake", str(spin)])):
            s, _ = swarm(["--episodes", str(a.episodes), "--followers", "5", "--planner-agents", "0", "--no-recorder",
                          "--no-evaluator", *extra], f"bl{os.getpid()}x{i}{mode[0]}", out)
            lead = s["leader"]
            fol = [v for k, v in s["node_summaries"].items() if k.startswith("follower")]
            cpu = {"leader": lead["cpu_seconds"] / lead["ticks"],
                   "follower_mean": sum(f["cpu_seconds"] / max(1, f["ticks"]) for f in fol) / len(fol)}
            cpu["all"] = cpu["leader"] + len(fol) * cpu["follower_mean"]
            runs[mode].append({"ticks_per_s": lead["ticks_per_s"], "ticks": lead["ticks"],
                               "timeouts": lead["tick_timeouts"], "cpu_s_per_tick": cpu})
            label = "" if mode == "plain" else f", --keep-awake {spin}"
            print(f"lockstep run {i + 1}, 5 follower processes{label}: {lead['ticks_per_s']:.0f} ticks/s over "
                  f"{lead['ticks']} ticks; CPU per tick: leader {cpu['leader'] * 1e6:.0f} µs, each follower "
                  f"{cpu['follower_mean'] * 1e6:.0f} µs, all {cpu['all'] * 1e3:.2f} ms", flush=True)
    res["lockstep"] = {}
    for mode, rs in runs.items():
        med = statistics.median(r["ticks_per_s"] for r in rs)
        res["lockstep"][mode] = {"runs": rs, "median_ticks_per_s": med,
                                 "ratio_to_rtt_floor": med / rtt["floor_ticks_per_s"],
                                 "ratio_to_fan_out_floor": med / fan["rounds_per_s"]}
        label = "" if mode == "plain" else f" with --keep-awake {spin}"
        print(f"lockstep, 5 follower processes{label}: median {med:.0f} ticks/s over {len(rs)} runs "
              f"({min(r['ticks_per_s'] for r in rs):.0f}-{max(r['ticks_per_s'] for r in rs):.0f}; "
              f"{res['lockstep'][mode]['ratio_to_rtt_floor']:.2f} of the round-trip floor, "
              f"{res['lockstep'][mode]['ratio_to_fan_out_floor']:.2f} of the fan-out floor); target >= 1000"
              + (" (at 1000 ticks/s two cores allow at most 2 ms of CPU per tick)" if mode == "plain" else ""))
    pairs = [k["ticks_per_s"] / p["ticks_per_s"] for p, k in zip(runs["plain"], runs["keep_awake"], strict=True)]
    res["lockstep"]["keep_awake_over_plain"] = pairs
    print("lockstep with --keep-awake over the plain swarm flown just before it: "
          + ", ".join(f"{r:.2f}" for r in pairs) + f" (median {statistics.median(pairs):.2f})")

    # planner throughput, like for like: the same episodes, settings and seed in process and in
    # the swarm with --plan-barrier (planning while on-line flight waits, as Algorithm 2 does)
    from swarm.params import M1
    from swarm.trainer import LearnerConfig, Trainer

    n_ep = a.planner_episodes

    def in_process() -> float:
        tr = Trainer(M1, LearnerConfig(algorithm="dyna", followers=5, planner_agents=a.planner_agents, episodes=n_ep))
        ups, secs = 0, 0.0
        for _ in range(n_ep):
            rep = tr.run_episode()
            ups += rep.planner_updates
            secs += rep.planner_seconds
        return ups / secs

    common = ["--episodes", str(n_ep), "--followers", "5", "--planner-agents", str(a.planner_agents), "--stride",
              "1000"]
    pairs, peak = [], {}
    for i in range(a.planner_pairs):  # in process, then the node, pair after pair: each ratio under one load
        inproc = in_process()
        s, pk = swarm([*common, "--plan-barrier"], f"bp{os.getpid()}x{i}", out, sample=i == 0)
        peak = peak or pk
        node = s["node_summaries"]["planner"]
        pairs.append({"in_process_updates_per_s": inproc, "node_updates_per_s": node["updates_per_s"],
                      "ratio": node["updates_per_s"] / inproc, "node_passes": node["passes"]})
        print(f"planner pair {i + 1}, {n_ep} episodes x {a.planner_agents:,} agents: node (--plan-barrier) "
              f"{node['updates_per_s'] / 1e6:.2f} M updates/s over {node['passes']} passes, in process "
              f"{inproc / 1e6:.2f} M/s -> {pairs[-1]['ratio']:.2f}", flush=True)
    ratio = statistics.median(p["ratio"] for p in pairs)
    inproc = statistics.median(p["in_process_updates_per_s"] for p in pairs)
    s_conc, _ = swarm(common, f"bc{os.getpid()}", out)
    conc = s_conc["node_summaries"]["planner"]
    res["planner"] = {"pairs": pairs, "ratio": ratio, "in_process_updates_per_s": inproc,
                      "concurrent_node_updates_per_s": conc["updates_per_s"], "concurrent_passes": conc["passes"],
                      "concurrent_ratio": conc["updates_per_s"] / inproc}
    print(f"planner node against the in-process planner: median ratio {ratio:.2f} over {len(pairs)} pairs "
          f"({min(p['ratio'] for p in pairs):.2f}-{max(p['ratio'] for p in pairs):.2f}; target >= 0.90)")
    print(f"planner node without the barrier (planning beside the lockstep swarm): {conc['updates_per_s'] / 1e6:.2f} "
          f"M/s over {conc['passes']} passes -> {res['planner']['concurrent_ratio']:.2f} of the median in-process rate")
    total_anon = sum(v["RssAnon"] for v in peak.values())
    max_shm = max((v["RssShmem"] for v in peak.values()), default=0)
    res["memory_kb"] = {"per_node": peak, "sum_private_kb": total_anon, "shared_table_kb_max_mapped": max_shm,
                        "swarm_total_kb": total_anon + max_shm}
    print("resident memory per node (peak, kB): private (RssAnon), shared (RssShmem), of it in 2-MB pages "
          "(ShmemPmdMapped):")
    for name, v in sorted(peak.items()):
        print(f"  {name:12s} private {v['RssAnon']:>8,}  shared {v['RssShmem']:>8,}  in 2-MB pages "
              f"{v['ShmemPmdMapped']:>8,}")
    print(f"whole swarm: {total_anon:,} kB private + {max_shm:,} kB of shared table counted once "
          f"= {total_anon + max_shm:,} kB (one table is {61 * 61 * 24 * 5 * 5 * 9 * 4 // 1024:,} kB)")
    print(json.dumps(res))


if __name__ == "__main__":
    main()
