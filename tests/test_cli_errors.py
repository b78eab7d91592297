"""Bad values on the command line end with one clear line and exit status 2, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
    (["node", "evaluator", "--run", "r1", "--table", "t", "--stride", "0"], "--stride must be >= 1"),
    (["node", "evaluator", "--run", "r1", "--table", "t", "--trajectories", "1"], "--trajectories must be >= 2"),
    # NaN and inf pass every comparison click's FloatRange makes: refused before anything starts
    (["up", "--deadline", "nan"], "'nan' is not a finite number"),
    (["up", "--clock", "realtime", "--speed", "inf"], "'inf' is not a finite number"),
    (["up", "--planner-budget", "nan"], "'nan' is not a finite number"),
    (["compare", "x.npz", "--baseline", "y.npz", "--confidence", "nan"], "'nan' is not a finite number"),
    # seeds beyond what the kernels' 64-bit stream keys hold
    (["train", "--seed", str(2 ** 61)], "is not in the range 0<=x<=4294967295"),
    (["up", "--seed", str(2 ** 64)], "is not in the range 0<=x<=4294967295"),
    (["node", "leader", "--run", "r1", "--seed", str(2 ** 40)], "must be in 0..4294967295"),
    (["node", "follower", "--run", "r1", "--table", "t", "--attach-timeout", "nan"], "--attach-timeout must be"),
    (["node", "planner", "--run", "r1", "--table", "t", "--attach-timeout", "-1"], "--attach-timeout must be"),
    (["node", "evaluator", "--run", "r1", "--table", "t", "--attach-timeout", "inf"], "--attach-timeout must be"),
    # what Zenoh refuses is one line too
    (["node", "router", "--listen", "foo/bar"], "Zenoh: "),
    # a role misspelt, or one with no liveliness token, would be waited for in vain
    (["node", "leader", "--run", "r1", "--wait-nodes", "evaluater"], "evaluater is not a role a leader can wait for"),
    (["node", "leader", "--run", "r1", "--wait-nodes", "evaluator,router"], "router is not a role"),
])
def test_bad_values_get_a_clear_error(args, words, tmp_path):
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", *args], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr
    assert list(tmp_path.iterdir()) == []  # nothing started, nothing written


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


# --- policy files, and what swarm train does with its output ----------------------------------
def _bad_policy_files(tmp):
    """Malformed files, each with the words its error must hold."""
    import json

    import numpy as np

    from swarm.grid import Q_SHAPE, STATE_SHAPE

    meta = np.array(json.dumps({"format": "flocking-policy", "version": 1, "kind": "learned"}))
    qdp = np.array(json.dumps({"format": "flocking-policy", "version": 1, "kind": "qdp"}))
    one = np.ones((1, *STATE_SHAPE), np.uint8)
    files = {
        "wrongshape": ({"q": np.zeros((3, 3), np.float32), "meta": meta}, "must have shape"),
        "badmeta": ({"q": np.zeros(1, np.float32), "meta": np.array("not json")}, "JSONDecodeError"),
        "listmeta": ({"q": np.zeros(1, np.float32), "meta": np.array("[1, 2]")}, "is not a flocking-policy file"),
        "badversion": ({"q": np.zeros(1, np.float32), "meta": np.array(json.dumps(
            {"format": "flocking-policy", "version": "1.0"}))}, "malformed format version"),
        "complexq": ({"q": np.zeros(Q_SHAPE, np.complex64), "meta": meta}, "not floating point"),
        "nanq": ({"q": np.full(Q_SHAPE, np.nan, np.float32), "meta": meta}, "non-finite"),
        "nolabels": ({"actions": one, "meta": qdp}, "with their 'labels'"),
        "emptylabels": ({"actions": one[:0], "labels": np.zeros(0, np.int64), "meta": qdp}, "integer labels"),
        "mismatch": ({"actions": one, "labels": np.array([1, 2]), "meta": qdp}, "integer labels"),
        "int64actions": ({"actions": one.astype(np.int64), "labels": np.array([6]), "meta": qdp}, "must be uint8"),
    }
    out = {}
    for name, (arrays, words) in files.items():
        np.savez(tmp / f"{name}.npz", **arrays)
        out[tmp / f"{name}.npz"] = words
    np.save(tmp / "plain.npy", np.zeros(3))
    out[tmp / "plain.npy"] = "not a policy file: it is a bare .npy array"
    (tmp / "run.mcap").write_bytes(b"\x89MCAP0\r\n" + bytes(100))
    out[tmp / "run.mcap"] = "not a policy file: it is an MCAP recording"
    (tmp / "faults.toml").write_text("[[link]]\nloss = 0.1\n")
    out[tmp / "faults.toml"] = "not a policy file: it is not an .npz archive"
    return out


def test_malformed_policy_files_are_a_clear_error(tmp_path):
    from swarm_cli.storage import PolicyFileError, load_policies, load_q

    for path, words in _bad_policy_files(tmp_path).items():
        load = load_q if path.stem in ("wrongshape", "complexq", "nanq", "badversion", "badmeta", "listmeta") \
            else load_policies
        with pytest.raises(PolicyFileError, match=words):
            load(str(path))
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "evaluate", str(tmp_path / "nolabels.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "with their 'labels'" in r.stderr and "Traceback" not in r.stderr


def test_a_selection_names_each_policy_once_and_refuses_a_reversed_range():
    import numpy as np

    from swarm_cli.storage import PolicyFileError, _parse_selection

    labels = np.arange(1, 11)
    assert _parse_selection("6,6,2-3,3", labels) == [6, 2, 3]
    with pytest.raises(PolicyFileError, match="N <= M"):
        _parse_selection("10-1", labels)


def test_a_bad_selection_of_an_existing_file_is_called_a_bad_selection(tmp_path):
    from swarm_cli.storage import split_address

    f = tmp_path / "qdp.npz"
    f.write_bytes(b"")
    assert split_address(f"{f}:x") == (f, "x")  # then refused by the selection's parser, not as a missing file
    assert split_address(f"{tmp_path / 'none.npz'}:x") == (tmp_path / "none.npz:x", None)


def test_train_checks_its_output_before_it_trains(tmp_path):
    (tmp_path / "afile").write_text("x")
    for out, words in ((tmp_path / "afile" / "x.npz", "is not a folder"), (Path("/proc/x.npz"), "cannot write")):
        r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "train", "--episodes", "50", "--followers", "20",
                            "-o", str(out)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert "episode" not in r.stderr  # refused before the training, not after it


SAVE_WITH_SIGNALS = r'''
import os, signal, sys
import numpy as np
import swarm_cli.storage as st
real, calls = np.savez, []
def savez(*a, **k):
    calls.append(1)
    os.kill(os.getpid(), signal.SIGINT)  # a second Ctrl-C while the result is being written
    if len(calls) == 1 and os.environ.get("FAIL_FIRST"):
        raise OSError(28, "No space left on device")
    return real(*a, **k)
st.np.savez = savez
from swarm_cli.main import main
sys.argv = ["swarm", "train", "--episodes", "2", "--followers", "20", "--trajectories", "4", "--steps", "5",
            "-o", sys.argv[1]]
main()
'''


def test_train_saves_through_a_ctrl_c_and_rescues_what_it_learned_when_the_output_fails(tmp_path):
    import os

    from swarm_cli.storage import load_q

    out = tmp_path / "fq.npz"
    r = subprocess.run([sys.executable, "-c", SAVE_WITH_SIGNALS, str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert load_q(out)[1]["episodes_done"] == 2
    out2 = tmp_path / "fq2.npz"
    r = subprocess.run([sys.executable, "-c", SAVE_WITH_SIGNALS, str(out2)], capture_output=True, text=True,
                       timeout=300, env={**os.environ, "FAIL_FIRST": "1"})
    assert r.returncode == 1 and "what was learned is in" in r.stderr, r.stderr[-2000:]
    assert not out2.exists()
    rescued = [p for p in tmp_path.glob("fq2.unsaved-*.npz")]
    assert len(rescued) == 1 and load_q(rescued[0])[1]["episodes_done"] == 2


def test_evaluate_checks_its_gamma_file_before_it_flies_and_replaces_it_only_with_force(tmp_path):
    import numpy as np

    from swarm.grid import STATE_SHAPE
    from swarm_cli.storage import save_policies

    pol = save_policies(tmp_path / "p.npz", [np.ones(STATE_SHAPE, np.uint8)] * 2, [1, 2], {"kind": "qdp"})
    csv = tmp_path / "g.csv"
    csv.write_text("keep\n")
    base = [sys.executable, "-m", "swarm_cli.main", "evaluate", f"{pol}:1,1,2", "--trajectories", "5", "--steps",
            "5", "--save-gamma", str(csv)]
    r = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "exists; pass --force" in r.stderr and "Γ_Ave" not in r.stdout
    assert csv.read_text() == "keep\n"
    r = subprocess.run([*base, "--force"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    lines = csv.read_text().splitlines()
    assert lines[0].count(",") == 1 and len(lines) == 6  # two policies (the repeated one once), five trajectories


def test_swarm_node_help_lists_the_roles_and_each_roles_help_its_options():
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "Roles: leader, follower, planner, evaluator, recorder, router." in r.stdout
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Roles:" in r.stdout
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "router", "--help"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and "--listen" in r.stdout and "--run" not in r.stdout


def _policy(tmp_path):
    import numpy as np

    from swarm.grid import STATE_SHAPE
    from swarm_cli.storage import save_policies

    return save_policies(tmp_path / "p.npz", [np.ones(STATE_SHAPE, np.uint8)] * 2, [1, 2], {"kind": "qdp"})


def test_outputs_are_checked_before_the_work_and_never_replaced_without_force(tmp_path):
    """qdp, compare and plot refuse an output they could not write before computing anything, and
    compare replaces an existing table only with --force."""
    pol = _policy(tmp_path)
    (tmp_path / "afile").write_text("")
    swarm = [sys.executable, "-m", "swarm_cli.main"]
    for args in (["qdp", "--backups", "1", "--samples", "1", "-o", str(tmp_path / "afile" / "q.npz")],
                 ["compare", f"{pol}:1", "--baseline", f"{pol}:2", "--csv", str(tmp_path / "afile" / "t.csv")],
                 ["plot", "cost", "--out", str(tmp_path / "afile" / "figs")]):
        r = subprocess.run([*swarm, *args], capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "is not a folder" in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
        assert "sampling successors" not in r.stderr and "Γ_Ave" not in r.stdout, args  # nothing computed
    r = subprocess.run([*swarm, "qdp", "--backups", "2", "--keep", "5", "-o", str(tmp_path / "q.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "selects none of F_DP(1..2)" in r.stderr
    md = tmp_path / "t.md"
    md.write_text("PRECIOUS\n")
    base = [*swarm, "compare", f"{pol}:1", "--baseline", f"{pol}:2", "--trajectories", "5", "--steps", "5",
            "--markdown", str(md)]
    r = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "exists; pass --force" in r.stderr and md.read_text() == "PRECIOUS\n"
    r = subprocess.run([*base, "--force"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and md.read_text().startswith("### Two-sample t-tests"), r.stderr
    r = subprocess.run([*swarm, "plot", "qdp", "--qdp", str(tmp_path / "afile"), "--out", str(tmp_path / "f")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr and not (tmp_path / "f").exists(), r.stderr


def test_a_request_for_more_memory_than_there_is_is_one_clear_line(tmp_path):
    pol = _policy(tmp_path)
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "evaluate", f"{pol}:1", "--trajectories",
                        str(10 ** 12)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "not enough memory" in r.stderr and "Traceback" not in r.stderr, r.stderr[-2000:]


def _waiting_follower(tag: str, **popen) -> subprocess.Popen:
    """A follower node polling for a table nobody creates (up to 60 s)."""
    import os

    return subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", "follower", "--run", f"{tag}{os.getpid()}",
                             "--table", f"flocking-{tag}{os.getpid()}", "--attach-timeout", "60"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def _until_waiting(p: subprocess.Popen) -> str:
    """Standard error of a ``_waiting_follower`` up to its first "waiting for the shared Q-table"
    line, which it prints after 2 s of polling: the node is past its start (signal handlers set,
    session open) whatever the machine's load. A fixed sleep guessed that start, and lost under load."""
    seen = ""
    while "waiting for the shared Q-table" not in seen:
        line = p.stderr.readline()
        if not line:  # it ended before it waited
            raise AssertionError(seen + p.communicate(timeout=30)[1][-2000:])
        seen += line
    return seen


@pytest.mark.parametrize("sig", ["SIGTERM", "SIGHUP"])  # SIGHUP: the node's terminal was closed
def test_a_node_waiting_for_its_table_stops_on_sigterm_and_sighup(tmp_path, sig):
    import signal
    import time

    p = _waiting_follower("w")
    first = _until_waiting(p)  # the wait is not silent, and the node is polling for the table
    t0 = time.monotonic()
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=30)
    assert time.monotonic() - t0 < 10, "the node waited on for its table"
    err = first + err
    # 128 + the signal's number: 143 for SIGTERM, 129 for SIGHUP
    assert p.returncode == 128 + getattr(signal, sig), err[-2000:]
    assert "stopped while waiting for the shared Q-table" in err, err[-2000:]


def test_a_leader_whose_startup_wait_runs_out_says_what_it_flies_without():
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "leader", "--run", "sw1", "--episodes", "1",
                        "--steps", "2", "--wait-nodes", "evaluator", "--wait-followers", "1", "--startup-timeout", "1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "still missing after --startup-timeout 1 s: 1 of 1 followers, evaluator; flying without them" in r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["startup_missing"] == ["1 of 1 followers", "evaluator"]


def test_a_node_started_under_nohup_keeps_on_through_sighup():
    """SIGHUP ignored (nohup) stays ignored: the node waits on, and SIGTERM still stops it."""
    import signal
    import time

    p = _waiting_follower("nh", preexec_fn=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    try:
        _until_waiting(p)
        p.send_signal(signal.SIGHUP)
        time.sleep(1.5)
        assert p.poll() is None, p.communicate()[1][-2000:]
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    assert p.returncode == 143 and "stopped while waiting for the shared Q-table" in err, err[-2000:]  # SIGTERM


def test_node_help_gives_the_defaults():
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "node", "follower", "--help"], capture_output=True,
                       text=True, timeout=60)
    text = " ".join(r.stdout.split())
    assert r.returncode == 0
    for words in ("(default: 0.1)", "(default: var)", "(default: 30.0)", "(default: M1)", "(default: 0)"):
        assert words in text, words


@pytest.mark.parametrize("content, why", [(b"", "the file is empty"),
                                          (b"\x89MCAP0\r\n", "only the 8-byte MCAP magic")])
def test_analyze_of_a_recording_with_no_message_is_an_error(content, why, tmp_path):
    """What a recorder killed at once leaves behind is reported (a cut file), and ends with exit 1:
    nothing could be analysed. With --json the JSON still comes first, alone on standard output."""
    import json

    path = tmp_path / "run.mcap"
    path.write_bytes(content)
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "analyze", str(path), "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert f"no message could be read from {path}" in r.stderr and why in r.stderr
    assert json.loads(r.stdout)["messages"] == 0


@pytest.mark.parametrize("args, words", [
    (["--qdp", "none.npz", "--learned", "none2.npz"], "no such policy file: none.npz"),
    (["--qdp", "x", "--learned", "y", "--latencies", "1.5"], "expected latencies in ticks, 0..1000"),
    (["--qdp", "x", "--learned", "y", "--losses", "1"], "expected loss probabilities in [0, 1)"),
    (["--qdp", "x", "--learned", "y", "--latencies", "0,2000"], "expected latencies in ticks, 0..1000"),
    (["--qdp", "x", "--learned", "y", "--seed", "-1"], "argument --seed: must be in 0.."),
    (["--qdp", "x", "--learned", "y", "--losses", "0.1,0.1"], "'0.1,0.1': a value is given twice"),
])
def test_the_exp3_module_refuses_mistakes_in_one_line(args, words, tmp_path):
    r = subprocess.run([sys.executable, "-m", "evaluation.exp3", *args], capture_output=True, text=True, timeout=120,
                       cwd=tmp_path)
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_compare_keeps_two_policies_of_one_name_apart(tmp_path):
    """Two runs of one learner share a name (F_Q(var)): compare listed one of them only, and its
    t-test rows could not be told apart. Each policy named twice now carries its address."""
    import json

    import numpy as np

    from swarm.grid import STATE_SHAPE
    from swarm_cli.storage import save_policies

    pol = _policy(tmp_path)
    (tmp_path / "b").mkdir()
    other = save_policies(tmp_path / "b" / "p.npz", [np.ones(STATE_SHAPE, np.uint8)] * 2, [1, 2], {"kind": "qdp"})
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "compare", f"{pol}:1", f"{other}:1", f"{pol}:1",
                        "--baseline", f"{pol}:2", "--trajectories", "5", "--steps", "5", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    labels = [row["policy"] for row in out["two_sample"] if row["hypothesis"] == "H1"]
    assert len(labels) == 3 and len(set(labels)) == 3 and set(out["gamma"]) == {out["baseline"], *labels}
    assert labels[0].endswith(f"[{pol}:1]") and labels[1].endswith(f"[{other}:1]") and labels[2].endswith("#2")
    assert [row["test"] for row in out["paired"]] == ["paired"] * 6


def test_a_zenoh_config_zenoh_cannot_read_is_named_in_a_short_line(tmp_path):
    """Zenoh's own message quotes the whole file and its Rust source location: the user gets the
    reason alone (tested on a fault configuration given as a Zenoh configuration)."""
    cfg = tmp_path / "faults.toml"
    cfg.write_text('[[link]]\nlink = "follower->leader"\nloss = 0.5\n' + "# padding\n" * 200)
    r = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--zenoh-config", str(cfg), "--episodes", "1",
                        "--out", str(tmp_path / "runs")], capture_output=True, text=True, timeout=120)
    line = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2 and "unknown field `link`" in line and len(line) < 500, r.stderr
    assert ".rs:" not in r.stderr and "padding" not in r.stderr and not (tmp_path / "runs").exists()


def test_zenoh_error_text_keeps_the_reason_of_each_kind_of_error(tmp_path):
    import zenoh

    from shared.session import zenoh_error_text

    (tmp_path / "cut.json5").write_text('{ mode: "peer",\n')
    (tmp_path / "bad.json5").write_text('{ mode: "peer", nonsense: 3 }\n')
    texts = []
    for name in ("cut.json5", "bad.json5"):
        with pytest.raises(zenoh.ZError) as exc:
            zenoh.Config.from_file(str(tmp_path / name))
        texts.append(zenoh_error_text(exc.value))
    assert texts[0].startswith("expected identifier or string (line 2, column 1)"), texts
    assert "nonsense" in texts[1] and all(".rs:" not in t and "\n" not in t for t in texts), texts


@pytest.mark.parametrize("ending, code", [({"interrupted": True}, 130), ({"failed": "the leader died"}, 1), ({}, 1)])
def test_swarm_up_says_what_it_could_not_keep_however_the_run_ended(monkeypatch, ending, code, tmp_path):
    """A final table a full disk refused is said on standard error whether the run ended, failed or
    was interrupted (interrupted, it used to be in the JSON only)."""
    from click.testing import CliRunner

    import swarm_cli.swarm_up as up_mod
    from swarm_cli.main import main

    summary = {"curve": [], "recording": "r.mcap", "errors": ["cannot save the final table to x (disk full)"],
               **ending}
    monkeypatch.setattr(up_mod, "launch", lambda cfg, say: summary)
    r = CliRunner().invoke(main, ["up", "--episodes", "1", "--out", str(tmp_path)])
    assert r.exit_code == code and "swarm up: cannot save the final table to x (disk full)" in r.output, r.output


def test_the_equivalence_comparison_checks_its_arguments_and_never_replaces_results_without_force(tmp_path):
    """`python -m evaluation.equivalence` used to overwrite an earlier comparison's results, and
    to find a bad value only after its in-process run; its --help said --concurrent was on."""
    def run(*args):
        return subprocess.run([sys.executable, "-m", "evaluation.equivalence", *args], capture_output=True,
                              text=True, timeout=120)

    out = tmp_path / "eq"
    out.mkdir()
    (out / "equivalence.json").write_text("{}")
    p = run("--out", str(out))
    assert p.returncode == 2 and "holds the results of an earlier comparison (equivalence.json)" in p.stderr
    assert (out / "equivalence.json").read_text() == "{}" and sorted(x.name for x in out.iterdir()) == [
        "equivalence.json"]
    (tmp_path / "f").write_text("x")
    for args, words in ((["--out", str(tmp_path / "f")], "is a file, not a folder"),
                        (["--episodes", "0", "--out", str(tmp_path / "new")], "--episodes and --followers must be")):
        p = run(*args)
        assert p.returncode == 2 and words in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "new").exists()
    h = run("--help").stdout
    assert "Algorithm 2's order (each episode planned before the next starts). (default: False)" in " ".join(h.split())
