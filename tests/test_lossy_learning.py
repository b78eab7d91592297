"""Learning with a lossy leader → follower link, in process (evaluation.lossy_learning)."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.evalset import make_evalset
from evaluation.gamma import Evaluator
from evaluation.lossy_learning import burst_faults, train_lossy
from shared.faults import LinkFaults
from swarm.params import M1
from swarm.staleness import believe, dead_reckon_ref, nominal_rows
from swarm.trainer import LearnerConfig, Trainer, set_threads


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = set_threads(None)
    set_threads(1)
    yield
    set_threads(before)


@pytest.fixture(scope="module")
def ev():
    return Evaluator.build(M1, evalset=make_evalset(n=20, steps=30))


def test_a_clean_link_learns_exactly_what_the_trainer_learns(ev):
    cfg = LearnerConfig(algorithm="q", followers=1, episodes=5, epsilon=0.3)
    res = train_lossy(M1, cfg, ev, None, groups=1, stride=5)
    tr = Trainer(M1, cfg, bank=ev.bank)
    for _ in range(cfg.episodes):
        tr.run_episode()
    assert (tr.q != 0).sum() > 0
    np.testing.assert_array_equal(res.q, tr.q)
    assert res.link["dropped"] == 0 and res.mean_staleness == 0.0
    assert [p["episode"] for p in res.curve] == [0, 5]


def test_burst_loss_drops_what_it_says_and_changes_what_is_learned(ev):
    cfg = LearnerConfig(algorithm="q", followers=40, episodes=6)
    faults = burst_faults(0.3, burst=5)
    assert faults.mean_loss == pytest.approx(0.3)
    lossy = train_lossy(M1, cfg, ev, faults, groups=4, fault_seed=3, stride=6)
    again = train_lossy(M1, cfg, ev, faults, groups=4, fault_seed=3, stride=6)
    clean = train_lossy(M1, cfg, ev, None, groups=4, stride=6)
    offered = cfg.episodes * cfg.steps * 4
    assert lossy.link["offered"] == offered
    assert lossy.link["delivered"] + lossy.link["dropped"] == offered
    assert 0.1 < lossy.link["dropped"] / offered < 0.5  # 720 bursty messages at a 30% mean rate
    assert lossy.mean_staleness > 0.1
    np.testing.assert_array_equal(lossy.q, again.q)  # same fault seed, same run
    assert lossy.link == again.link
    assert (lossy.q != clean.q).any()


def test_believe_holds_or_dead_reckons_the_newest_broadcast():
    rows = nominal_rows(Trainer(M1, LearnerConfig(followers=1)).bank.tan_integral)
    newest = {"tick": 3, "x": 10.0, "y": -5.0, "psi": 0.4, "roll": 3, "command": 2}
    assert believe(newest, 3, "dead-reckon", rows, M1.g, M1.speed_mean) == ((10.0, -5.0, 0.4, 3, 2), 0)
    assert believe(newest, 5, "hold", rows, M1.g, M1.speed_mean) == ((10.0, -5.0, 0.4, 3, 2), 2)
    est, stale = believe(newest, 5, "dead-reckon", rows, M1.g, M1.speed_mean)
    ref = dead_reckon_ref(10.0, -5.0, 0.4, 3, 2, 2, rows, M1.g, M1.speed_mean)
    assert stale == 2 and est[3:] == ref[3:] == (4, 1)
    np.testing.assert_allclose(est[:3], ref[:3], rtol=1e-12)
    with pytest.raises(ValueError, match="strategy"):
        believe(newest, 5, "guess", rows, M1.g, M1.speed_mean)


def test_bad_settings_are_refused(ev):
    with pytest.raises(ValueError, match="Q-flocking"):
        train_lossy(M1, LearnerConfig(algorithm="dyna", episodes=1), ev, None)
    with pytest.raises(ValueError, match="groups"):
        train_lossy(M1, LearnerConfig(followers=2, episodes=1), ev, None, groups=3)
    with pytest.raises(ValueError, match="burst"):
        burst_faults(0.3, burst=0.5)
    assert LinkFaults().mean_loss == 0.0
