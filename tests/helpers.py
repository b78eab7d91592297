"""Helpers shared by the tests that start real processes."""

from __future__ import annotations

import os
import signal
import subprocess
import time


def procs_of(run: str) -> list[str]:
    """``pid command-line`` of every live process of ``run`` (its nodes all carry ``--run RUN``)."""
    res = subprocess.run(["pgrep", "-af", "--", f"--run {run} "], capture_output=True, text=True)
    if res.returncode not in (0, 1):  # 1: no process matched; anything else is pgrep failing
        raise RuntimeError(f"pgrep failed ({res.returncode}): {res.stderr.strip()}")
    return [line for line in res.stdout.splitlines() if int(line.split()[0]) != os.getpid() and "pgrep" not in line]


def pid_of(run: str, node: str) -> int:
    """The pid of node ``node`` of ``run`` (exactly one must be alive)."""
    pids = [int(line.split()[0]) for line in procs_of(run) if f" --node {node} " in line + " "]
    assert len(pids) == 1, (node, pids)
    return pids[0]


def wait_for(pred, timeout: float, what: str) -> None:
    """Poll ``pred`` until it holds; an AssertionError naming ``what`` after ``timeout`` s."""
    t_end = time.time() + timeout
    while not pred():
        if time.time() > t_end:
            raise AssertionError(f"timed out ({timeout:g} s) waiting for {what}")
        time.sleep(0.05)


def sigkill(p: subprocess.Popen) -> None:
    """SIGKILL ``p`` and reap it."""
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL


def unlink_segment(name: str) -> None:
    """Last-resort removal of /dev/shm/``name`` (tests must leave nothing behind)."""
    from shared.qtable import SHM_DIR

    try:
        os.unlink(SHM_DIR / name)
    except FileNotFoundError:
        pass
