"""nodes.idler: the leader's keep-awake spinners run at SCHED_IDLE and never outlive their parent."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from nodes import idler


def _gone(proc: subprocess.Popen, timeout: float) -> bool:
    try:
        proc.wait(timeout)
        return True
    except subprocess.TimeoutExpired:
        return False


def _policy_soon(pid: int, timeout: float = 5.0) -> int:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if os.sched_getscheduler(pid) == os.SCHED_IDLE:
            break
        time.sleep(0.02)
    return os.sched_getscheduler(pid)


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policies")
def test_spinners_run_at_idle_priority_and_stop_when_asked():
    procs = idler.start(2)
    try:
        assert len(procs) == 2
        for p in procs:
            assert _policy_soon(p.pid) == os.SCHED_IDLE
            assert p.poll() is None
    finally:
        idler.stop(procs)
    assert all(p.returncode is not None for p in procs)


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policies")
def test_a_spinner_exits_by_itself_when_its_parent_is_killed():
    """A leader killed with SIGKILL cannot stop its spinners: they notice and go."""
    code = ("import sys, time; from nodes import idler; ps = idler.start(1); print(ps[0].pid, flush=True); "
            "time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        pid = int(parent.stdout.readline())
        assert _policy_soon(pid) == os.SCHED_IDLE
        parent.kill()
        parent.wait()
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end and os.path.exists(f"/proc/{pid}") and \
                open(f"/proc/{pid}/stat").read().split(") ")[1][0] != "Z":
            time.sleep(0.02)
        alive = os.path.exists(f"/proc/{pid}") and open(f"/proc/{pid}/stat").read().split(") ")[1][0] != "Z"
        assert not alive, "the spinner outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()


def test_the_spinner_refuses_a_bad_command_line():
    assert idler.main([]) == 2 and idler.main(["x"]) == 2
