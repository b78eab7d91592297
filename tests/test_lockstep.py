"""The follower nodes' tick kernel makes exactly the in-process trainer's updates."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.grid import Q_SHAPE
from swarm.lockstep import FollowerBatch
from swarm.params import M1, M2
from swarm.trainer import LEADER, ONLINE, LearnerConfig, Trainer, set_threads


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = set_threads(None)
    set_threads(1)
    yield
    set_threads(before)


@pytest.mark.parametrize("model", [M1, M2], ids=["M1", "M2"])
@pytest.mark.parametrize("start", ["grid", "disc:100"])
def test_ticks_equal_one_trainer_episode(model, start):
    cfg = LearnerConfig(algorithm="q", followers=1, episodes=4, epsilon=0.3, start=start)
    q0 = (np.random.default_rng(0).integers(0, 4, size=Q_SHAPE) * 10).astype(np.float32)
    a = Trainer(model, cfg, q=q0.copy())
    b = Trainer(model, cfg, q=q0.copy(), bank=a.bank, table=a.table)
    for e in range(4):
        a.episode = e
        lead = a._fly_leader(LEADER, False)
        stats = a._fly_followers(ONLINE, lead, 0, 1, False, a._no_record)
        batch = FollowerBatch(b, np.array([0]), b.flat)
        batch.begin(e, lead[0, 0], lead[0, 1], lead[0, 2])
        updates = sum(batch.step(k, lead[k, 0], lead[k, 1], lead[k, 2], int(lead[k, 3]), int(lead[k, 4]))
                      for k in range(cfg.steps + 1))
        assert updates == int(stats[0, 0])
        np.testing.assert_array_equal(a.q, b.q)
    assert (a.q != q0).sum() > 0


@pytest.mark.parametrize("fly_out", [True, False])
@pytest.mark.parametrize("exit_update", [True, False])
def test_ticks_fly_on_after_leaving_as_the_trainers_recorded_followers_do(exit_update, fly_out):
    """A follower node's UAVs fly on after leaving X² without learning (fly_out), as the in-process
    trainer's recorded (Dyna on-line) followers do: the transitions they publish are the trainer's
    samples, step for step, and the table is the same; learning (out_z, LEARNS) stops on leaving.
    Without fly_out both stop flying there."""
    from swarm.lockstep import LEARNS

    cfg = LearnerConfig(algorithm="q", followers=6, episodes=6, epsilon=0.3, exit_update=exit_update,
                        fly_out=fly_out)
    a, left, short = Trainer(M1, cfg), 0, 0
    b = Trainer(M1, cfg, bank=a.bank, table=a.table)
    for e in range(6):
        a.episode = e
        lead = a._fly_leader(LEADER, False)
        record = np.zeros((6, cfg.steps, 9))
        stats = a._fly_followers(ONLINE, lead, 0, 6, False, record)
        batch = FollowerBatch(b, np.arange(6), b.flat)
        batch.begin(e, lead[0, 0], lead[0, 1], lead[0, 2])
        learned = np.zeros(6)
        for k in range(cfg.steps + 1):
            batch.step(k, lead[k, 0], lead[k, 1], lead[k, 2], int(lead[k, 3]), int(lead[k, 4]))
            learned += batch.out_z[:, 4]
            if k < cfg.steps:  # the same UAVs flew this step (x is NaN for the others), the same steps
                flew = ~np.isnan(record[:, k, 0])
                np.testing.assert_array_equal(~np.isnan(batch.out_tr[:, 0]), flew)
                np.testing.assert_allclose(batch.out_tr[flew], record[flew, k], rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(learned, stats[:, 0])
        np.testing.assert_array_equal(a.q, b.q)
        left += int((batch.ints[:, LEARNS] == 0).sum())
        short += int((stats[:, 1] < cfg.steps).sum())
    assert left >= 3  # some left X² (and stopped learning) in these episodes
    assert short == 0 if fly_out else short == left  # with fly_out every UAV flew every step


def test_batch_of_followers_learns_every_uav():
    cfg = LearnerConfig(algorithm="q", followers=8, episodes=1)
    tr = Trainer(M1, cfg)
    lead = tr._fly_leader(LEADER, False)
    batch = FollowerBatch(tr, np.arange(8), tr.flat)
    batch.begin(0, lead[0, 0], lead[0, 1], lead[0, 2])
    flown = np.zeros(8, dtype=int)
    for k in range(cfg.steps + 1):
        batch.step(k, lead[k, 0], lead[k, 1], lead[k, 2], int(lead[k, 3]), int(lead[k, 4]))
        flown += ~np.isnan(batch.out_tr[:, 0])
    assert (flown >= 1).all() and flown.max() <= cfg.steps
    assert np.isfinite(tr.q).all() and (tr.q != 0).sum() > 8


def _lockstep_batches(tr: Trainer, lead: np.ndarray, episode: int, n: int, width: int) -> int:
    """Followers 0..n−1 as FollowerBatches of ``width``, one batch's whole episode after the other."""
    updates = 0
    for g0 in range(0, n, width):
        batch = FollowerBatch(tr, np.arange(g0, min(g0 + width, n)), tr.flat)
        batch.begin(episode, lead[0, 0], lead[0, 1], lead[0, 2])
        updates += sum(batch.step(k, lead[k, 0], lead[k, 1], lead[k, 2], int(lead[k, 3]), int(lead[k, 4]))
                       for k in range(tr.cfg.steps + 1))
    return updates


@pytest.mark.parametrize("model", [M1, M2], ids=["M1", "M2"])
def test_interleaved_groups_equal_lockstep_batches(model):
    """The trainer flies followers in groups of ``interleave`` that take turns tick by tick: with one
    thread, that is one FollowerBatch per group, the batches one after the other, update for update.
    120 followers start within 10 m on an all-zero table, so they share rows and the order shows:
    one after the other (interleave 1) is a different run."""
    width, n = 8, 120
    tables = {}
    for interleave in (width, 1):
        cfg = LearnerConfig(algorithm="q", followers=n, episodes=2, epsilon=0.3, start="disc:10",
                            interleave=interleave)
        a = Trainer(model, cfg)
        b = Trainer(model, cfg, bank=a.bank, table=a.table)
        for e in range(2):
            a.episode = e
            lead = a._fly_leader(LEADER, False)
            stats = a._fly_followers(ONLINE, lead, 0, n, False, a._no_record)
            updates = _lockstep_batches(b, lead, e, n, width)
            if interleave == width:
                assert updates == int(stats[:, 0].sum())
                np.testing.assert_array_equal(a.q, b.q)
        tables[interleave] = (a.q, b.q)
    assert (tables[width][0] != 0).sum() > n
    assert not np.array_equal(*tables[1])


def test_warm_up_leaves_the_table_and_the_batch_untouched():
    cfg = LearnerConfig(algorithm="q", followers=4, episodes=1)
    tr = Trainer(M1, cfg)
    batch = FollowerBatch(tr, np.arange(4), tr.flat)
    tr.episode = 7
    batch.warm_up()
    assert tr.episode == 7 and batch.episode == -1
    assert not tr.q.any() and not batch.traces.any()
