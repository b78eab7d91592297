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
    (["train", "--alpha-params", "120,3", "--episodes", "1"], "expected three numbers RHO,P,FLOOR"),
    (["train", "--alpha-params", "120,0.5,0.005", "--episodes", "1"], "power >= 1"),
    (["train", "--alpha-params", "inf,3,0.005", "--episodes", "1"], "rho > 0"),
    (["train", "--alpha", "0.1", "--alpha-params", "60,3,0.005", "--episodes", "1"], "only to the variable α"),
    (["up", "--wire", "pickle"], "'pickle' is not one of 'binary', 'json'"),
    (["train", "--train-start", "disc:-5", "--episodes", "1"], "disc"),
    (["up", "--restart", "-1"], "-1 is not in the range x>=0"),
    (["node", "follower", "--run", "r1", "--table", "t", "--wire", "pickle"], "invalid choice: 'pickle'"),
])
def test_bad_values_get_a_clear_error(args, words):
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", *args], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr


def test_train_keeps_the_variable_alpha_parameters_and_the_two_start_distributions_it_was_given(tmp_path):
    from swarm_cli.storage import load_q

    out = tmp_path / "fq.npz"
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "train", "--alpha-params", "60,2,0.01",
                        "--followers", "20", "--episodes", "2", "--trajectories", "4", "--steps", "5",
                        "--train-start", "disc:100", "--start", "annulus", "-o", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    _, meta = load_q(out)
    assert (meta["learner"]["rho"], meta["learner"]["power"], meta["learner"]["floor"]) == (60.0, 2.0, 0.01)
    # training from the disc, evaluation from the annulus: --start alone never changes the training
    assert meta["learner"]["start"] == "disc:100" and meta["evalset"]["start"] == "annulus"


def test_a_bad_wire_in_the_environment_is_refused_before_anything_starts():
    import os

    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1"], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "FLOCK_WIRE": "pickle"})
    assert r.returncode == 2 and "FLOCK_WIRE" in r.stderr and "must be binary or json" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
