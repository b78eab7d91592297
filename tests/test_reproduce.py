"""`swarm reproduce exp1|exp2|exp3 --quick` end to end (shortened with --episodes): every table
and figure is written, with the thesis's numbers beside ours, and finished runs are reused."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest


def _swarm(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarm_cli.main", *args], capture_output=True, text=True,
                          timeout=900)


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("repro")
    r = _swarm("reproduce", "exp1", "--quick", "--episodes", "3", "--out", str(d), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    return d, json.loads(r.stdout.strip().splitlines()[-1])


def test_exp1_writes_every_table_and_figure(out):
    d, summary = out
    tables = {p.name for p in (d / "exp1" / "tables").iterdir()}
    for n in ("4_2", "4_3", "4_4", "4_5", "4_6"):
        assert {f"table_{n}.md", f"table_{n}.csv"} <= tables
    names = {p.name for p in (d / "exp1" / "figures").iterdir()}
    for n in ("4_5", "4_7", "4_8", "4_9", "4_10", "4_11", "4_12", "4_13", "4_21", "4_22"):
        assert any(x.startswith(f"fig{n}_") for x in names), n
    rows = list(csv.DictReader(open(d / "exp1" / "tables" / "table_4_3.csv")))
    got = {r["policy"]: r for r in rows}
    assert float(got["F_Q(0.1)"]["thesis μ"]) == 3.768 and float(got["F_DP(6)"]["ours μ"]) > 0
    assert set(summary["policies"]) == {"F_Q(0.1)", "F_Q(0.8)", "F_Q(var)", "F_DQ50(0.1)", "F_DQ50(0.8)",
                                        "F_DQ50(var)", "F_DQ200(0.1)", "F_DQ200(0.8)", "F_DQ200(var)"}


def test_a_rerun_reuses_finished_runs_and_exp2_exp3_follow(out):
    d, _ = out
    r = _swarm("reproduce", "exp1", "--quick", "--episodes", "3", "--out", str(d))
    assert r.returncode == 0 and r.stderr.count("reusing") == 9
    r = _swarm("reproduce", "exp2", "--quick", "--episodes", "2", "--out", str(d), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    assert {f"table_{n}.{x}" for n in ("4_7", "4_8", "4_9", "4_10", "4_11") for x in ("md", "csv")} <= {
        p.name for p in (d / "exp2" / "tables").iterdir()}
    figs = {p.name for p in (d / "exp2" / "figures").iterdir()}
    for n in ("4_14", "4_15", "4_16", "4_17", "4_18", "4_19", "4_20", "4_23", "4_24"):  # Experiment II's figures
        assert any(x.startswith(f"fig{n}_") and (d / "exp2" / "figures" / x).stat().st_size > 0 for x in figs), n
    r = _swarm("reproduce", "exp3", "--quick", "--episodes", "3", "--out", str(d), "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    rows = summary["rows"]
    learning = {x["case"]: x for x in summary["learning"]}
    assert set(learning) == {"lossless", "30% burst loss, hold", "30% burst loss, dead-reckon"}
    assert learning["lossless"]["dropped"] == 0 and learning["30% burst loss, hold"]["dropped"] > 0
    assert (d / "exp3" / "figures" / "exp3_learning_curves.png").stat().st_size > 0
    assert (d / "exp3" / "figures" / "exp3_lossy_links.png").stat().st_size > 0
    assert "30% burst loss, hold" in (d / "exp3" / "tables" / "exp3_learning.md").read_text()
    assert len(rows) == 2 * 2 * 2 * 2  # policies × strategies × losses × latencies
    clean = {(x["policy"], x["strategy"]): x["gamma_ave"] for x in rows if x["loss"] == 0 and x["latency"] == 0}
    assert clean[("F_DP(6)", "hold")] == clean[("F_DP(6)", "dead-reckon")]


def test_exp2_needs_exp1(tmp_path):
    r = _swarm("reproduce", "exp2", "--quick", "--out", str(tmp_path / "empty"))
    assert r.returncode != 0 and f"run `swarm reproduce exp1 --quick --out {tmp_path / 'empty'}` first" in r.stderr


def test_exp2_refuses_an_interrupted_start_and_its_runs_record_the_table_they_started_from(out, tmp_path):
    """Experiment II starts from F_Q(0.1) of Experiment I: from an interrupted one (a Ctrl-C during
    it) it refuses to start; the runs it makes record that table (its SHA-256), so that a rerun
    after exp1's F_Q(0.1) has changed retrains them rather than reusing them."""
    import hashlib

    import numpy as np

    from swarm.params import M1
    from swarm_cli.reproduce import QUICK, conflicts, run_file, run_specs
    from swarm_cli.storage import load_q, save_q

    d, _ = out
    src_cfg = run_specs(QUICK, 0, None, "grid")[0]
    q_src, _ = load_q(run_file(d / "exp1", src_cfg))
    made = [run_file(d / "exp2", cfg) for cfg in run_specs(QUICK, 0, 2, "grid")]
    made = [p for p in made if p.exists()]  # by the test that ran exp2 in this folder (2 episodes)
    assert made
    for path in made:
        assert load_q(path)[1]["init"]["sha256"] == hashlib.sha256(q_src.tobytes()).hexdigest()
    cut = run_file(tmp_path / "exp1", src_cfg)
    save_q(cut, np.zeros_like(q_src), {"kind": "learned", "learner": src_cfg.to_dict(), "model": M1.to_dict(),
                                       "interrupted": True, "episodes_done": 7})
    found = conflicts("exp2", tmp_path, QUICK, 0, None, "grid")
    assert any("is an interrupted run (7 of 40 episodes)" in f for f in found), found


def test_exp3_refuses_an_interrupted_f_q_var_of_exp1(out, tmp_path):
    """exp3 flies exp1's F_Q(var): an interrupted one (a Ctrl-C during exp1) is not that policy, and
    exp3 says so and stops, as exp2 does for its start, before it flies anything."""
    import shutil

    from swarm_cli.storage import load_q, save_q

    d, _ = out
    copy = tmp_path / "res"
    (copy / "exp1" / "runs").mkdir(parents=True)
    shutil.copy(d / "exp1" / "qdp_M1.npz", copy / "exp1" / "qdp_M1.npz")
    q, meta = load_q(d / "exp1" / "runs" / "Q_var.npz")
    save_q(copy / "exp1" / "runs" / "Q_var.npz", q, {**meta, "interrupted": True, "episodes_done": 2})
    r = _swarm("reproduce", "exp3", "--quick", "--episodes", "2", "--out", str(copy))
    assert r.returncode == 1 and "is an interrupted run (2 of 3 episodes)" in r.stderr, r.stderr[-2000:]
    assert f"`swarm reproduce exp1 --quick --out {copy}` first" in r.stderr
    assert not (copy / "exp3").exists()


def test_a_ctrl_c_during_qdp_stops_it_after_the_current_backup_and_keeps_nothing(tmp_path):
    import dataclasses

    from evaluation.evalset import make_evalset
    from evaluation.gamma import Evaluator
    from swarm_cli.reproduce import QUICK, _run_qdp

    class Stopped:
        stop = True

    lines: list[str] = []
    scale = dataclasses.replace(QUICK, qdp_backups=3, qdp_samples=1)
    with pytest.raises(KeyboardInterrupt, match="after F_DP\\(1\\)"):
        _run_qdp(tmp_path / "qdp_M1.npz", scale, lambda m: Evaluator.build(m, evalset=make_evalset(n=4, steps=5)),
                 lines.append, Stopped())
    assert len(lines) == 1 and not (tmp_path / "qdp_M1.npz").exists()
    # a stop that comes during the last backup leaves a finished QDP: it is saved (the learners' loop stops next)
    _run_qdp(tmp_path / "qdp_M1.npz", dataclasses.replace(scale, qdp_backups=1),
             lambda m: Evaluator.build(m, evalset=make_evalset(n=4, steps=5)), lines.append, Stopped())
    assert (tmp_path / "qdp_M1.npz").exists()


def test_a_rerun_reuses_a_run_only_if_its_settings_match():
    from swarm.params import M1, M2
    from swarm.trainer import LearnerConfig
    from swarm_cli.reproduce import _config_differences

    cfg = LearnerConfig(alpha="0.1", followers=50_000, episodes=1000)
    meta = {"learner": cfg.to_dict(), "model": M1.to_dict()}
    assert _config_differences(json.loads(json.dumps(meta)), M1, cfg) == ""
    short = {"learner": cfg.with_(episodes=300).to_dict(), "model": M1.to_dict()}
    assert "episodes 300 ≠ 1000" in _config_differences(short, M1, cfg)
    assert "model 'M1' ≠ 'M2'" in _config_differences(meta, M2, cfg)


def test_a_start_distribution_applies_to_every_learner_and_the_evaluation_and_folders_do_not_mix(out, tmp_path):
    d, grid_summary = out
    r = _swarm("reproduce", "exp1", "--quick", "--episodes", "3", "--out", str(d), "--start", "disc:100")
    assert r.returncode == 1 and "evaluated from 'grid' starts, not 'disc:100'" in r.stderr, r.stderr[-2000:]
    r = _swarm("reproduce", "exp1", "--quick", "--episodes", "2", "--out", str(tmp_path), "--start", "disc:100",
               "--json")
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["start"] == "disc:100" and grid_summary["start"] == "grid"
    from swarm_cli.storage import read_meta

    meta = read_meta(tmp_path / "exp1" / "runs" / "Q_var.npz")
    assert meta["learner"]["start"] == "disc:100" and meta["evalset"]["start"] == "disc:100"
    assert read_meta(tmp_path / "exp1" / "qdp_M1.npz")["evalset"]["start"] == "disc:100"
    # the same F_DP(6) flies much better from the disc than from the whole grid (3.5 against 6.9 at full scale)
    assert s["benchmark_gamma_ave"] < 0.75 * grid_summary["benchmark_gamma_ave"]
    bad = _swarm("reproduce", "exp1", "--quick", "--start", "disc:-3", "--out", str(tmp_path / "x"))
    assert bad.returncode == 2 and "--start" in bad.stderr


def test_finished_work_made_with_other_settings_is_never_replaced_silently(tmp_path):
    """A finished full-scale run and a QDP file of other settings in the folder of a quick run:
    refused before anything runs, the files untouched, unless --force; and Experiment II refuses
    to start from an F_Q(0.1) trained with other settings."""
    import numpy as np

    from swarm.grid import Q_SHAPE, STATE_SHAPE
    from swarm.params import M1
    from swarm_cli.reproduce import FULL, QUICK, conflicts, run_file, run_specs
    from swarm_cli.storage import load_q, save_policies, save_q

    full = run_specs(FULL, 0)[0]  # F_Q(0.1): 50,000 followers x 1000 episodes
    run = run_file(tmp_path / "exp1", full)
    save_q(run, np.full(Q_SHAPE, 7, np.float32), {"kind": "learned", "learner": full.to_dict(),
                                                  "model": M1.to_dict(), "interrupted": False})
    qdp = tmp_path / "exp1" / "qdp_M1.npz"
    save_policies(qdp, [np.ones(STATE_SHAPE, np.uint8)] * 6, list(range(1, 7)),
                  {"kind": "qdp", "qdp": {"backups": 6, "samples": 2, "seed": 0}, "evalset": {"start": "grid"}})
    found = conflicts("exp1", tmp_path, QUICK, 0, 1, "grid")
    assert any(str(qdp) in f and "other settings" in f for f in found)
    assert any(str(run) in f and "followers 50000 ≠ 5000" in f for f in found)
    r = _swarm("reproduce", "exp1", "--quick", "--episodes", "1", "--out", str(tmp_path))
    assert r.returncode == 1 and "finished run with other settings" in r.stderr and "--force" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and float(load_q(run)[0].flat[0]) == 7.0
    assert any("Experiment II starts from" in f for f in conflicts("exp2", tmp_path, QUICK, 0, 1, "grid"))
    r = _swarm("reproduce", "exp2", "--quick", "--episodes", "1", "--out", str(tmp_path), "--force")
    assert r.returncode == 1 and "Experiment II starts from" in r.stderr and "--force to replace" not in r.stderr


def test_table_cells_say_nan_for_an_undefined_statistic():
    """A NaN cell says NaN, not Inf (which would read as infinitely significant). A policy that
    flies exactly as the benchmark (its paired t is 0/0) gets t = 0, p = 1 (evaluation.stats)."""
    import numpy as np

    from evaluation.stats import paired_rows
    from swarm_cli.reproduce import _fmt

    y = np.linspace(1.0, 9.0, 50)
    p1, _ = paired_rows("F", y, y.copy())
    assert [_fmt(p1.t), _fmt(p1.p)] == ["0.000", "1.000"]
    assert _fmt(float("nan")) == "NaN"
    assert [_fmt(float("inf")), _fmt(float("-inf")), _fmt(1e-5), _fmt(2.0)] == ["Inf", "-Inf", "1.000E-05", "2.000"]


def test_exp3_refuses_to_replace_runs_learned_with_other_settings(tmp_path):
    """A full Experiment III pointed at a folder of quick runs (or the other way round) would mix two
    studies in one folder: it names the runs it would replace and stops before learning anything."""
    import json

    import numpy as np

    from evaluation.exp3 import LEARNING_CASES, _learning_runs, learning_conflicts, learning_study

    _, cases = _learning_runs(tmp_path, 5_000, 40, 2, 0, 5, 5.0)
    (tmp_path / "runs").mkdir()
    name, _, _, settings, path = cases[0]
    with open(path, "wb") as fh:  # a finished quick run: same case, 40 episodes
        np.savez(fh, q=np.zeros(1, np.float32),
                 meta=np.array(json.dumps({"format": "flocking-policy", "version": 1, "kind": "learned",
                                           "settings": settings})))
    before = path.read_bytes()
    assert learning_conflicts(tmp_path, 5_000, 40, 2, 0) == []  # the same settings: reused, no conflict
    found = learning_conflicts(tmp_path, 50_000, 1000, 10, 0)  # the full study's settings
    assert found == [f"{path} was learned with other settings"] and len(LEARNING_CASES) == 3
    with pytest.raises(FileExistsError, match="--force"):
        learning_study(tmp_path, 50_000, 1000, 10, 0)
    assert path.read_bytes() == before and sorted(p.name for p in (tmp_path / "runs").iterdir()) == [path.name]
