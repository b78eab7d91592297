"""Bad values on the command line end with one clear line and exit status 2, no traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args, words", [
    (["node", "leader", "--run", "bad run"], "run id must match"),
    (["node", "planner", "--run", "r1", "--table", "t", "--budget", "-1"], "planner_budget must be > 0"),
    (["node", "recorder", "--run", "r1", "--out", "/proc/no/such/dir/x.mcap"], "No such file or directory"),
    (["up", "--faults", "x = 1"], "unknown fault settings"),
    (["train", "--alpha", "2", "--episodes", "1"], "alpha must be in (0, 1]"),
])
def test_bad_values_get_a_clear_error(args, words):
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr
