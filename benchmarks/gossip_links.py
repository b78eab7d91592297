"""Do sessions joining a running swarm link with every node? Zenoh's gossip, with and without
the ``greater-zid`` autoconnect strategy of a config file (docs/emulator.md, "Access: TLS and
authentication").

For each arm, one ``swarm up --zenoh-config FILE`` runs (1 follower, a slow real-time clock, so
that the swarm stays up), and SESSIONS plain sessions with the same file join it one after the
other through the leader's endpoint. Each is watched for WATCH seconds: how many of the swarm's
six sessions (leader, follower, planner, evaluator, recorder, the launcher's own) it linked
with, and whether it heard the follower. The arms are the file as it is and a copy without its
``autoconnect_strategy`` line (Zenoh's default, ``always``: both peers open a link at once).
Ends with one JSON line.

    python benchmarks/gossip_links.py [--config docs/zenoh/usrpwd.json5] [--sessions 40] [--watch 6]

Run from anywhere; the config's relative paths (the usrpwd dictionary) are taken from its folder.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shared.keys import Keys  # noqa: E402
from shared.session import SessionSpec, open_session  # noqa: E402

SWARM_SESSIONS = 6


def arm(work: Path, cfg: Path, sessions: int, watch: float) -> dict:
    run = f"gossip{os.getpid()}{cfg.stem.replace('-', '')}"
    up = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "up", "--zenoh-config", cfg.name, "--episodes", "3",
                           "--followers", "1", "--planner-agents", "2000", "--clock", "realtime", "--speed", "0.2",
                           "--run", run, "--out", str(work / "runs"), "--json"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=work)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        for line in up.stderr:
            lines.append(line)
            if "leader on" in line:
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    rows = []
    try:
        if not ready.wait(120):
            raise SystemExit("the swarm did not start:\n" + "".join(lines)[-2000:])
        endpoint = re.search(r"leader on (\S+);", "".join(lines)).group(1)
        time.sleep(8)  # every node up and linked
        cwd = os.getcwd()
        os.chdir(work)  # the file's relative paths
        try:
            for i in range(sessions):
                heard: list[str] = []
                t0 = time.time()
                s = open_session(SessionSpec(config_file=cfg, listen=("tcp/127.0.0.1:0",), connect=(endpoint,),
                                             override=("mode", "listen", "connect")))
                sub = s.declare_subscriber(Keys(run).all, lambda m, heard=heard: heard.append(str(m.key_expr)))
                linked = fol = None
                while time.time() - t0 < watch and not (linked and fol):
                    if linked is None and len(list(s.info.peers_zid())) >= SWARM_SESSIONS:
                        linked = time.time() - t0
                    if fol is None and any("/follower-0" in k for k in list(heard)):
                        fol = time.time() - t0
                    time.sleep(0.02)
                peers = len(list(s.info.peers_zid()))
                sub.undeclare()
                s.close()
                rows.append({"peers": peers, "linked_s": linked, "follower_s": fol})
                print(f"  {cfg.name} session {i + 1}: linked with {peers} of {SWARM_SESSIONS}"
                      + ("" if fol is not None else "; heard nothing of the follower"), flush=True)
        finally:
            os.chdir(cwd)
    finally:
        up.terminate()
        up.communicate(timeout=60)
    short = sum(r["peers"] < SWARM_SESSIONS for r in rows)
    deaf = sum(r["follower_s"] is None for r in rows)
    return {"config": cfg.name, "sessions": len(rows), "unlinked": short, "follower_unheard": deaf}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", type=Path, default=ROOT / "docs" / "zenoh" / "usrpwd.json5",
                   help="A Zenoh config file with a gossip autoconnect_strategy line (default: the usrpwd example).")
    p.add_argument("--sessions", type=int, default=40, help="Sessions joined in turn, per arm (default 40).")
    p.add_argument("--watch", type=float, default=6.0, help="Seconds each session is watched (default 6).")
    a = p.parse_args()
    if a.sessions < 1 or not a.watch > 0:
        p.error("--sessions must be >= 1 and --watch > 0")
    text = a.config.read_text()
    if "autoconnect_strategy" not in text:
        p.error(f"{a.config} sets no autoconnect_strategy: nothing to compare")
    with tempfile.TemporaryDirectory(prefix="gossip-") as tmp:
        work = Path(tmp)
        for f in a.config.parent.iterdir():  # the file's companions (the usrpwd dictionary, certificates)
            if f.is_file():
                shutil.copy(f, work / f.name)
        strategy = work / a.config.name
        default = work / f"{a.config.stem}-default{a.config.suffix}"
        default.write_text("\n".join(ln for ln in text.splitlines() if "autoconnect_strategy" not in ln) + "\n")
        results = []
        for cfg, what in ((default, "Zenoh's default strategy (always)"), (strategy, "the file as it is")):
            print(f"{what}: {cfg.name}", flush=True)
            results.append(arm(work, cfg, a.sessions, a.watch))
    for r in results:
        print(f"{r['config']}: {r['unlinked']} of {r['sessions']} sessions not linked with all {SWARM_SESSIONS} of "
              f"the swarm's sessions; {r['follower_unheard']} heard nothing of the follower")
    print(json.dumps({"bench": "gossip_links", "arms": results}))


if __name__ == "__main__":
    main()
