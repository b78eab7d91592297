"""Keep-awake spinners for the lockstep clock (``swarm node leader --keep-awake N``).

A lockstep tick is a chain of short wake-ups: the leader's broadcast wakes five followers, their
acks wake the leader. On a virtual machine a vCPU that found nothing to run halts, and waking it
again costs far more than the work of a tick (measured on this 2-core VM: a Zenoh round trip of
0.45 ms with the vCPUs idle, 0.13 ms with both kept busy; docs/benchmarks.md). A spinner is a
process that keeps one CPU busy at the lowest priority Linux has, ``SCHED_IDLE``: it runs only
when nothing else on that CPU wants to, and any node that wakes up preempts it at once, so the
CPU never halts between two messages of a tick.

What it costs: the CPUs it spins on show as busy (power, heat, and on a machine shared through
autogroups, a share against other sessions' CPU-bound work: the scheduler weighs a session's
group as a whole, whatever its tasks' policy). It is off by default; the leader starts the
spinners for a lockstep run only when asked and stops them when the run ends, and each spinner
exits by itself within :data:`CHECK_EVERY` s of its parent's end, so a leader killed with SIGKILL
leaves none behind.

Run as ``python -m nodes.idler PARENT_PID``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import time

CHECK_EVERY = 0.05
"""Seconds between two checks that the parent is still alive."""


def set_idle_priority() -> str:
    """Put this process in ``SCHED_IDLE`` (no privilege needed); "idle", or "nice" where the
    policy is missing (the lowest nice value instead)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        return "idle"
    except (AttributeError, OSError):
        os.nice(19)
        return "nice"


def spin(parent: int) -> None:
    """Busy until ``parent`` has gone (this process re-parented, or ``parent`` no longer exists)."""
    ppid = os.getppid()
    while True:
        t_next = time.monotonic() + CHECK_EVERY
        while time.monotonic() < t_next:  # the spinning itself
            continue
        if os.getppid() != ppid:
            return
        try:
            os.kill(parent, 0)
        except ProcessLookupError:
            return


def start(n: int) -> list[subprocess.Popen]:
    """Start ``n`` spinners that watch this process."""
    return [subprocess.Popen([sys.executable, "-m", "nodes.idler", str(os.getpid())], stdin=subprocess.DEVNULL,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, close_fds=True)
            for _ in range(n)]


def stop(procs: list[subprocess.Popen], timeout: float = 2.0) -> None:
    """Stop the spinners of :func:`start` and reap them."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    t_end = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(max(0.0, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not argv[0].isdigit():
        print("usage: python -m nodes.idler PARENT_PID", file=sys.stderr)
        return 2
    set_idle_priority()
    with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C in the leader's terminal reaches its spinners too
        spin(int(argv[0]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
