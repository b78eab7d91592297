"""The evaluator node, alone against a hand-driven run: at the clock's 'done' it waits for the
nodes that write into the table (a planner in the middle of a pass) to leave, and flies the
table they leave."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from shared.keys import Keys
from shared.messages import decode, encode
from shared.qtable import SharedQTable
from shared.session import SessionSpec, free_port, open_session

N_TRAJ = 50


def _clock(run: str, phase: str, episode: int) -> bytes:
    return encode("clock", run, episode=episode, tick=0, phase=phase, episodes=1, steps=30, followers=0)


def test_the_final_table_is_flown_once_the_planner_has_left():
    from evaluation.evalset import make_evalset
    from evaluation.gamma import Evaluator
    from swarm.params import M1

    run = f"ev{os.getpid()}"
    keys = Keys(run)
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(SessionSpec(listen=(ep,)))
    table = SharedQTable.create(f"flocking-{run}", run_id=run)
    got: list[dict] = []
    sub = session.declare_subscriber(keys.gamma, lambda s: got.append(decode(s.payload.to_bytes(), "gamma", run)))
    token = session.liveliness().declare_token(keys.alive("planner", "p1"))  # a planner, mid-pass
    proc = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", "evaluator", "--run", run, "--node", "ev",
                             "--zenoh-connect", ep, "--zenoh-listen", "tcp/127.0.0.1:0", "--table", table.name,
                             "--trajectories", str(N_TRAJ), "--settle-timeout", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.time() + 120
        while time.time() < t_end and not [r for r in session.liveliness().get(keys.alive("evaluator", "ev"),
                                                                                  timeout=1.0) if r.ok]:
            time.sleep(0.2)
        session.put(keys.clock, _clock(run, "start", 0))
        while time.time() < t_end and not got:
            time.sleep(0.05)
        assert [p["episode"] for p in got] == [0]
        session.put(keys.clock, _clock(run, "done", 1))
        time.sleep(1.5)
        assert len(got) == 1, "the final point came while the planner was still alive"
        # the planner's pass ends: it writes, then leaves
        table.q[:] = np.random.default_rng(3).random(table.q.shape, dtype=np.float32)
        token.undeclare()
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err[-2000:]
        assert [p["episode"] for p in got] == [0, 1]
        g = Evaluator.build(M1, evalset=make_evalset(n=N_TRAJ)).gamma_q(table.q)
        assert got[1]["gamma_ave"] == float(g.mean()) and got[0]["gamma_ave"] != got[1]["gamma_ave"]
        summary = json.loads(out.strip().splitlines()[-1])
        assert summary["settled"] is True and summary["curve"][-1]["episode"] == 1
        # its terminal shows the curve as it grows
        assert f"[ev] episode 1: Γ_Ave {got[1]['gamma_ave']:.3f} (σ {got[1]['sigma']:.3f})" in err.splitlines()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()
        session.close()
        table.close()
        table.unlink()
