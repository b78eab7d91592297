"""The link fault model: loss rates within binomial bounds, exact repetition under a seed,
latency shifts, bursts, reordering, duplication, and configuration errors."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
from scipy import stats

from shared.faults import FaultyLink, LinkFaults, key_matches, load_config, parse_config

REPO = Path(__file__).resolve().parents[1]


def _run(link: FaultyLink, n: int, until_extra: float = 100.0) -> list[tuple[float, int]]:
    out = []
    for t in range(n):
        link.send(t, float(t))
        out += [(float(t), m) for m in link.due(float(t))]
    out += [(n + until_extra, m) for m in link.due(n + until_extra)]
    return out


@pytest.mark.parametrize("p", [0.1, 0.3, 0.5])
def test_bernoulli_loss_rate_within_binomial_bounds(p):
    n = 20_000
    link = FaultyLink("flock/r/leader/state", LinkFaults(loss=p), seed=3)
    got = _run(link, n)
    dropped = link.counters["dropped"]
    lo, hi = stats.binom.interval(0.9999, n, p)
    assert lo <= dropped <= hi
    assert len(got) == n - dropped == link.counters["delivered"]


def test_same_seed_same_faults_and_other_seed_differs():
    f = LinkFaults(loss=0.3, jitter=2.0, reorder=0.1, duplicate=0.05)
    a = _run(FaultyLink("k", f, seed=7), 2000)
    b = _run(FaultyLink("k", f, seed=7), 2000)
    c = _run(FaultyLink("k", f, seed=8), 2000)
    assert a == b and a != c


def test_latency_shifts_arrival_by_the_stated_amount():
    link = FaultyLink("k", LinkFaults(latency=5))
    arrivals = {}
    for t in range(50):
        link.send(t, float(t))
        for m in link.due(float(t)):
            arrivals[m] = t
    assert all(arrivals[m] - m == 5 for m in arrivals) and len(arrivals) == 45
    jittered = FaultyLink("k", LinkFaults(latency=2, jitter=3), seed=1)
    delays = []
    for t in range(2000):
        jittered.send(t, float(t))
        delays += [t - m for m in jittered.due(float(t))]
    # whole ticks: a message due at 2 + 3u arrives at the next tick, ceil(2 + 3u) ∈ {3, 4, 5}, mean 4
    assert min(delays) >= 3 and max(delays) <= 5 and 3.9 < sum(delays) / len(delays) < 4.1


def test_gilbert_elliott_bursts_match_the_stationary_loss_and_cluster():
    f = LinkFaults(p_gb=0.05, p_bg=0.25, loss_good=0.0, loss_bad=0.9)
    n = 60_000
    link = FaultyLink("k", f, seed=11)
    delivered = {m for _, m in _run(link, n)}
    lost = [m not in delivered for m in range(n)]
    rate = sum(lost) / n
    assert abs(rate - f.mean_loss) < 0.02  # mean_loss = 0.05 / 0.30 · 0.9 = 0.15
    # bursts: a loss is followed by a loss far more often than the mean rate
    after_loss = sum(1 for i in range(n - 1) if lost[i] and lost[i + 1]) / max(1, sum(lost[:-1]))
    assert after_loss > 2 * rate


def test_reordering_and_duplication():
    link = FaultyLink("k", LinkFaults(reorder=0.2, duplicate=0.1), seed=2)
    got = [m for _, m in _run(link, 5000)]
    assert len(got) == 5000 + link.counters["duplicated"] and link.counters["duplicated"] > 0
    inversions = sum(1 for i in range(len(got) - 1) if got[i] > got[i + 1])
    assert inversions > 0 and link.counters["reordered"] > 0


def test_reordering_alone_lets_the_next_message_overtake():
    link = FaultyLink("k", LinkFaults(reorder=0.2), seed=5)
    got = [m for _, m in _run(link, 3000)]
    assert sorted(got) == list(range(3000)) and link.counters["reordered"] > 0
    overtaken = sum(1 for i in range(len(got) - 1) if got[i] > got[i + 1])
    # a held message goes after its successor unless that one is held too (probability 0.2)
    lo, hi = stats.binom.interval(0.9999, link.counters["reordered"], 0.8)
    assert lo <= overtaken <= hi


def test_key_expressions_and_role_pairs():
    assert key_matches("flock/*/leader/state", "flock/r1/leader/state")
    assert not key_matches("flock/*/leader/state", "flock/r1/leader/transition")
    assert key_matches("flock/**", "flock/r1/follower/f0/ack")
    assert key_matches("flock/*/follower/*/ack", "flock/r1/follower/f0/ack")
    cfg = load_config('seed = 4\n[[link]]\nlink = "leader->follower"\nloss = 0.2\n'
                      '[[link]]\nkey = "flock/*/follower/*/ack"\nlatency = 2\n')
    assert cfg.seed == 4
    assert cfg.for_key("flock/r/leader/state").loss == 0.2
    assert cfg.for_key("flock/r/follower/f1/ack").latency == 2
    assert cfg.for_key("flock/r/clock") is None


@pytest.mark.parametrize("text, msg", [
    ("[[link]]\nloss = 0.1\n", "exactly one"),
    ('[[link]]\nkey = "a"\nlos = 0.1\n', "unknown settings"),
    ('[[link]]\nkey = "a"\nloss = 1.5\n', "probability"),
    ('[[link]]\nlink = "planner->moon"\n', "role pair"),
    ("sede = 1\n", "unknown fault settings"),
    ("seed = [\n", "TOML"),
    ('[[link]]\nkey = "a"\nloss = 0.1\np_gb = 0.1\n', "not both"),
    ('[[link]]\nkey = "a"\nunit = "hours"\n', "unit"),
])
def test_bad_configuration_is_a_clear_error(text, msg):
    with pytest.raises(ValueError, match=msg):
        load_config(text)


def test_config_from_file_and_environment(tmp_path, monkeypatch):
    p = tmp_path / "faults.toml"
    p.write_text('[[link]]\nkey = "flock/**"\nloss = 0.5\n')
    assert load_config(p).for_key("flock/x/clock").loss == 0.5
    monkeypatch.setenv("FLOCK_FAULTS", str(p))
    assert load_config().for_key("flock/x/clock").loss == 0.5
    monkeypatch.delenv("FLOCK_FAULTS")
    assert load_config().rules == ()
    assert parse_config({}).seed == 0 and math.isclose(LinkFaults(loss=0.25).mean_loss, 0.25)


def test_a_leader_that_flies_an_episode_again_restarts_the_tick_clock():
    """A restarted leader (--resume) flies its interrupted episode from tick 0 again: links in
    ticks go on releasing, instead of holding everything until the new flight passes the old one."""
    from shared.faults import ReceivingLinks

    got = []
    rl = ReceivingLinks(load_config('[[link]]\nlink = "follower->planner"\nlatency = 1'), "planner", "planner",
                        "flock/r", got.append)
    key = "flock/r/follower/f0/transition"
    for k in range(41):  # episode 5 up to tick 40, then the leader crashes
        rl.advance_tick(5, k)
    for k in range(30):  # and flies episode 5 again
        assert rl.advance_tick(5, k)  # tick 0 of the new flight too
        rl.offer(key, {"episode": 5, "tick": k}, k)
    assert len(got) == 29 and rl.snapshot()[0]["pending"] == 1
    assert not rl.advance_tick(5, 29) and not rl.advance_tick(4, 3)  # a repeat, or an older tick: nothing


def test_a_link_delayed_in_ticks_is_told_from_one_in_ms_or_a_lossy_one():
    """ReceivingLinks.delays_in_ticks: what the planner's pass does not wait for at an episode's end."""
    from shared.faults import ReceivingLinks

    def links(text):
        return ReceivingLinks(load_config(text), "planner", "planner", "flock/r", lambda item: None)

    f0, lead = "flock/r/follower/f0/transition", "flock/r/leader/transition"
    rl = links('[[link]]\nlink = "follower->planner"\nlatency = 1')
    assert rl.delays_in_ticks(f0) and not rl.delays_in_ticks(lead)
    assert not links('[[link]]\nlink = "follower->planner"\nlatency = 1\nunit = "ms"').delays_in_ticks(f0)
    assert not links('[[link]]\nlink = "follower->planner"\nloss = 0.3').delays_in_ticks(f0)
    assert links('[[link]]\nlink = "follower->planner"\nreorder = 0.1').delays_in_ticks(f0)
    assert not links("").delays_in_ticks(f0)


@pytest.mark.parametrize("text, words", [
    ('[[link]]\nlink = "leader->follower"\nloss_bad = 0.5', "apply only to Gilbert–Elliott bursts"),
    ('[[link]]\nlink = "leader->follower"\np_bg = 0.2', "apply only to Gilbert–Elliott bursts"),
    ('[[link]]\nlink = "leader->follower"\nloss = true', "must be a probability"),
    ('[[link]]\nlink = "leader->follower"\nlatency = true', "latency must be in"),
    ('[[link]]\nlink = "leader->follower"\nlatency = 1e7', "latency must be in [0, 1e+06]"),
    ('[[link]]\nkey = "flock/*/follower/$*/ack"', "wildcards are whole segments"),
    ('[[link]]\nkey = "flock/*/follower/zz*/ack"', "wildcards are whole segments"),
    # a second rule for exactly the links of an earlier one is shadowed by it: the first that matches applies
    ('[[link]]\nlink = "follower->leader"\nloss = 0.1\n[[link]]\nlink = "follower->leader"\nloss = 0.5',
     "[[link]] #1 (follower->leader) can never apply: [[link]] #0 names the same links"),
    ('[[link]]\nkey = "flock/*/clock"\nreceiver = "f1"\nloss = 0.1\n[[link]]\nkey = "flock/*/clock"\n'
     'receiver = "f1"\nduplicate = 0.5', "#1 (flock/*/clock) can never apply"),
    # ... and so is one whose every link an earlier, broader rule names
    ('[[link]]\nkey = "flock/*/follower/*/ack"\nloss = 0.1\n[[link]]\nlink = "follower->leader"\nloss = 0.5',
     "[[link]] #1 (follower->leader) can never apply: every link it names is named by [[link]] #0 "
     "(flock/*/follower/*/ack)"),
    ('[[link]]\nlink = "leader->all"\nloss = 0.1\n[[link]]\nkey = "flock/*/clock"\nreceiver = "follower"\nloss = 0.5',
     "#1 (flock/*/clock) can never apply: every link it names is named by [[link]] #0 (leader->all)"),
    ('[[link]]\nlink = "leader->all"\nloss = 0.1\n[[link]]\nkey = "flock/*/clock"\nreceiver = "follower-1"\n'
     'loss = 0.5', "#1 (flock/*/clock) can never apply"),
    ('[[link]]\nlink = "follower->leader"\n[[link]]\nlink = "follower->planner"\n[[link]]\n'
     'key = "flock/*/follower/*/*"\nloss = 0.5',
     "named by [[link]] #0 (follower->leader), [[link]] #1 (follower->planner)"),
    ('[[link]]\nkey = "flock/**"\nloss = 0.1\n[[link]]\nlink = "leader->follower"\nlatency = 2',
     "#1 (leader->follower) can never apply"),
    # a setting out of range names its rule
    ('[[link]]\nlink = "leader->follower"\n[[link]]\nlink = "follower->leader"\nloss = 1.5',
     "[[link]] #1 (follower->leader): loss must be a probability"),
    # keys that no node receives through a link (at that role): they would fault nothing
    ('[[link]]\nkey = "flock/*/follower/*/ack"\nreceiver = "follower"\nloss = 0.1',
     "no node receives 'flock/*/follower/*/ack' at follower through a link"),
    ('[[link]]\nkey = "flock/*/clock"\nreceiver = "leader"\nloss = 0.1', "receives 'flock/*/clock' at leader"),
    ('[[link]]\nkey = "flock/*/links/*"\nloss = 0.1', "the other keys reach only the recorder"),
    ('[[link]]\nkey = "flock/*/follower/*/state"\nloss = 0.1', "no node receives 'flock/*/follower/*/state'"),
])
def test_settings_that_would_do_nothing_or_never_match_are_refused(text, words):
    with pytest.raises(ValueError) as exc:
        load_config(text)
    assert words in str(exc.value)


def test_a_receiver_that_is_no_node_of_the_swarm_is_named():
    """A misspelt node name, or a follower the swarm does not have, would inject nothing: swarm up
    refuses such a rule (``unmatched_receivers``); roles are always accepted, and so are the same
    links at two receivers, or a clean rule that exempts some links from a later one."""
    from shared.faults import unmatched_receivers

    nodes = {"leader": "leader", "follower-0": "follower", "follower-1": "follower", "evaluator": "evaluator"}
    cfg = load_config('[[link]]\nkey = "flock/*/clock"\nreceiver = "folower-*"\nloss = 0.1\n'
                      '[[link]]\nkey = "flock/*/clock"\nreceiver = "follower-1*"\nloss = 0.1\n'
                      '[[link]]\nkey = "flock/*/clock"\nreceiver = "follower-7"\nloss = 0.1\n'
                      '[[link]]\nkey = "flock/*/clock"\nreceiver = "planner"\nloss = 0.1\n'
                      '[[link]]\nkey = "flock/*/follower/follower-0/ack"\n'
                      '[[link]]\nlink = "follower->leader"\nloss = 0.2')
    bad = unmatched_receivers(cfg, nodes)
    assert len(bad) == 2 and "#0" in bad[0] and "'folower-*'" in bad[0] and "#2" in bad[1]
    assert unmatched_receivers(load_config(""), nodes) == []


def test_a_later_rule_that_still_names_some_link_of_its_own_is_accepted():
    """Rules after a broader one that leave it links of its own (another receiver, a narrower
    earlier rule, one follower exempted first) apply there, so they are not refused."""
    for text in ('[[link]]\nkey = "flock/*/clock"\nreceiver = "follower"\nloss = 0.1\n[[link]]\nlink = "leader->all"',
                 '[[link]]\nkey = "flock/*/follower/f0/ack"\nloss = 0.1\n[[link]]\nlink = "follower->leader"',
                 '[[link]]\nkey = "flock/*/clock"\nreceiver = "follower-1"\n[[link]]\nlink = "leader->all"\nloss = 0.2',
                 '[[link]]\nkey = "flock/r7/clock"\n[[link]]\nlink = "leader->all"\nloss = 0.2',
                 '[[link]]\nlink = "leader->all"\nreceiver = "planner"\n[[link]]\nkey = "flock/**"\nloss = 0.2'):
        assert len(load_config(text).rules) == 2, text


def test_keys_received_through_links_are_accepted_at_their_receivers():
    from shared.faults import ROLE_PAIRS, received_through_a_link

    for key, role in ROLE_PAIRS.values():
        assert received_through_a_link(key, role) and received_through_a_link(key)
    assert received_through_a_link("flock/**") and received_through_a_link("flock/*/clock", "evaluator")
    assert received_through_a_link("flock/*/follower/*/transition", "follower-1*")  # a glob: by the key alone
    assert not received_through_a_link("flock/*/leader/state", "planner")  # its ticks only, never faulted


def test_a_rule_for_another_run_is_named():
    """A key naming a run fault nothing in a swarm of another run (or one whose id is drawn at
    random): swarm up and every node refuse it (rules_for_other_runs)."""
    from nodes.common import load_faults
    from shared.faults import rules_for_other_runs

    cfg = load_config('[[link]]\nkey = "flock/rf5/follower/*/ack"\nloss = 0.9\n[[link]]\nlink = "leader->all"\n'
                      '[[link]]\nkey = "flock/*/follower/f0/transition"\nloss = 0.5')
    assert rules_for_other_runs(cfg, "rf5") == []
    (bad,) = rules_for_other_runs(cfg, "rf4")
    assert bad.startswith("[[link]] #0 (flock/rf5/follower/*/ack)") and "(rf4)" in bad
    (bad,) = rules_for_other_runs(cfg, None)
    assert "drawn at random: give it with --run" in bad
    with pytest.raises(ValueError, match="bad fault configuration: .*names another run"):
        load_faults('[[link]]\nkey = "flock/rf5/clock"\nloss = 0.1', "rf4")
    assert load_faults('[[link]]\nkey = "flock/rf5/clock"\nloss = 0.1', "rf5").rules


def test_swarm_up_refuses_a_rule_for_another_run_before_it_launches():
    faults = '[[link]]\nkey = "flock/rf5/follower/*/ack"\nloss = 0.9'
    for run in (["--run", "rf4"], []):
        res = subprocess.run([sys.executable, "-m", "swarm_cli.main", "up", "--episodes", "1", *run, "--faults",
                              faults], capture_output=True, text=True, timeout=120, cwd=REPO)
        assert res.returncode == 2 and "names another run" in res.stderr, res.stderr
