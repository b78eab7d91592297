"""Helpers shared by the tests that start real processes."""

from __future__ import annotations

import os
import subprocess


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
