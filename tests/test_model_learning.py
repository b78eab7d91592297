"""Model learning (3.19)–(3.22) and the learned model's step (3.23)–(3.25), against their plain references
and against a deterministic world that the learned sub-models must reproduce."""

from __future__ import annotations

import math

import numpy as np
import pytest
from learner_world import T, random_model

from swarm.episode import (
    learn_model,
    model_step,
    sector_of,
)
from swarm.episode_ref import (
    learn_model_ref,
    model_step_ref,
    valid_actions,
)
from swarm.grid import wrap_angle
from swarm.params import Model, RollLoop
from swarm.trainer import (
    PLANNER,
    PLANNER_LEADER,
    InternalModel,
    LearnerConfig,
    Trainer,
)
from swarm.transition import step as table_step

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# =====================================================================================
# Model learning (3.19)–(3.22)
# =====================================================================================


def _sample(psi: float, xi, p: int = 2, a: int = 1, x: float = 3.0, y: float = -4.0) -> np.ndarray:
    """A sample (x, y, ψ, p, a, x', y', ψ', φ') whose body-frame ξ is ``xi`` = (x_m, y_m, ψ_m, φ_m)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([x, y, psi, p, a, x + c * xi[0] - s * xi[1], y + s * xi[0] + c * xi[1],
                     wrap_angle(psi + xi[2]), xi[3]])


XI = [np.array([10.0, 1.0, -0.2, 0.26]), np.array([12.0, -1.0, -0.1, 0.25]), np.array([8.0, 3.0, 0.3, 0.27]),
      np.array([9.0, 0.5, 0.05, 0.28])]


def test_learn_model_mean_sequence_3_22():
    im = InternalModel.empty("mean", 1)
    got = []
    for xi in XI:
        im.learn(_sample(2.0, xi, p=3, a=2)[None, :])
        got.append(im.sub[3, 2, 3, 0].copy())
    j = sector_of(2.0)
    assert j == 3 and im.counts[3, 2, 3] == 4 and im.counts.sum() == 4
    expect = [XI[0], (XI[0] + XI[1]) / 2, ((XI[0] + XI[1]) / 2 + XI[2]) / 2]
    for k in range(1, 5):
        # (3.22): Ξ_k = 2^−(k−1) (ξ_1 + Σ_{h=2}^{k} 2^(h−2) ξ_h)
        closed = (XI[0] + sum(2.0 ** (h - 2) * XI[h - 1] for h in range(2, k + 1))) / 2.0 ** (k - 1)
        np.testing.assert_allclose(got[k - 1], closed, atol=1e-12)
        if k <= 3:
            np.testing.assert_allclose(got[k - 1], expect[k - 1], atol=1e-12)
    # Ξ_3 = (ξ1 + ξ2)/4 + ξ3/2: x 22/4 + 4 = 9.5, y 0/4 + 1.5, ψ −0.3/4 + 0.15 = 0.075, φ 0.51/4 + 0.135
    np.testing.assert_allclose(got[2], [9.5, 1.5, 0.075, 0.2625], atol=1e-12)


def test_learn_model_frames_sectors_and_nan_rows():
    im = InternalModel.empty("mean", 1)
    # heading change across ±π: ψ = 3.0, ψ_m = 0.3 → ψ' = −2.983..., learned ψ_m is still 0.3
    smp = np.stack([_sample(3.0, [9.0, 2.0, 0.3, 0.0], p=2, a=1),
                    _sample(-0.1, [11.0, -2.0, -0.4, -0.27], p=1, a=0),
                    np.full(9, np.nan)])
    smp[2, 3:5] = 0
    im.learn(smp)
    assert im.counts.sum() == 2
    assert im.counts[2, 1, 4] == 1 and im.counts[1, 0, 9] == 1
    np.testing.assert_allclose(im.sub[2, 1, 4, 0], [9.0, 2.0, 0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(im.sub[1, 0, 9, 0], [11.0, -2.0, -0.4, -0.27], atol=1e-12)


def test_learn_model_samples_ring():
    im = InternalModel.empty("samples", 3)
    assert im.kind == 1 and im.sub.shape == (5, 3, 10, 3, 4)
    xis = [np.array([float(h), 0.1 * h, 0.01 * h, 0.2]) for h in range(1, 6)]
    for xi in xis:
        im.learn(_sample(0.2, xi, p=2, a=2)[None, :])
    assert im.counts[2, 2, 0] == 5
    # slots n mod 3: ξ4, ξ5, ξ3 — the most recent three
    np.testing.assert_allclose(im.sub[2, 2, 0], np.stack([xis[3], xis[4], xis[2]]), atol=1e-12)


@pytest.mark.parametrize("kind", ["mean", "samples"])
def test_learn_model_matches_reference(kind):
    rng = np.random.default_rng(5)
    n = 400
    p = rng.integers(0, 5, n)
    a = np.where(p == 0, rng.integers(1, 3, n), np.where(p == 4, rng.integers(0, 2, n), rng.integers(0, 3, n)))
    smp = np.column_stack([rng.uniform(-200, 200, n), rng.uniform(-200, 200, n), rng.uniform(-math.pi, math.pi, n),
                           p, a, rng.uniform(-200, 200, n), rng.uniform(-200, 200, n),
                           rng.uniform(-math.pi, math.pi, n), rng.uniform(-0.6, 0.6, n)])
    smp[rng.random(n) < 0.1, 0] = np.nan
    im = InternalModel.empty(kind, 4)
    sub, counts = im.sub.copy(), im.counts.copy()
    learn_model(im.sub, im.counts, smp, im.kind)
    learn_model_ref(sub, counts, smp, im.kind)
    np.testing.assert_array_equal(im.counts, counts)
    np.testing.assert_allclose(im.sub, sub, rtol=0, atol=1e-9)
    assert im.counts.sum() == int((~np.isnan(smp[:, 0])).sum())


# --- a deterministic world: the learned model must reproduce it ----------------------

DET = Model(name="det", speed_sd=0.0, roll_loop=RollLoop(omega_n_sd=0.0, zeta_sd=0.0, rate0_sd=0.0, trajectories=50))


@pytest.fixture(scope="module")
def det_trainer() -> Trainer:
    tr = Trainer(DET, LearnerConfig(algorithm="dyna", followers=5, planner_agents=100, episodes=3, seed=3))
    tr.run(None)
    return tr


def _true_body_step(tr: Trainer, p: int, a: int):
    """The deterministic world's step from the origin at heading 0: (dx, dy, dψ, end roll)."""
    t = tr.table
    x, y, psi = table_step(0.0, 0.0, 0.0, DET.speed_mean, 0.0, 0.0, 0.0, p, a, 0, t.disp, t.t_end, t.s0,
                           t.inv_ds, t.eta0, t.g)
    return np.array([x, y, psi, tr.bank.end_roll[p, a, 0]])


@pytest.mark.parametrize("which", ["model_f", "model_l"])
def test_learned_submodels_reproduce_deterministic_world(det_trainer, which):
    im = getattr(det_trainer, which)
    learned = np.argwhere(im.counts > 0)
    assert len(learned) >= 10
    if which == "model_l":
        assert im.counts.sum() == 3 * T  # every leader step of 3 episodes
    else:
        # every step of the 5 on-line followers: they fly on after leaving X² (fly_out), feeding the model
        assert im.counts.sum() == 3 * 5 * T
    for p, a, j in learned:
        np.testing.assert_allclose(im.sub[p, a, j, 0], _true_body_step(det_trainer, p, a), rtol=0, atol=1e-6)
    # masked pairs (beyond ±30°) are never learned
    assert im.counts[0, 0].sum() == 0 and im.counts[4, 2].sum() == 0


def test_planner_with_perfect_model_equals_environment(det_trainer):
    tr = det_trainer
    im, t = tr.model_f, tr.table
    rng = np.random.default_rng(8)
    learned = np.argwhere(im.counts > 0)
    for p, a, j in learned:
        for _ in range(3):
            psi = wrap_angle(math.radians(36.0 * (j + rng.uniform(0.05, 0.95))))
            x, y = rng.uniform(-500, 500, 2)
            got = model_step(x, y, psi, p, a, im.sub, im.counts, rng.random(), im.kind)
            env = table_step(x, y, psi, DET.speed_mean, 0.0, 0.0, 0.0, p, a, 0, t.disp, t.t_end, t.s0, t.inv_ds,
                             t.eta0, t.g)
            np.testing.assert_allclose(got[:3], env, rtol=0, atol=1e-6)
            assert got[3] == p + a - 1


def test_the_planners_followers_fly_the_environments_transitions_with_a_perfect_model(det_trainer):
    """The planner's own kernel (follower_episodes on the learned model, whose step is inlined, not
    model_step): in the deterministic world, every recorded step through a learned sub-model is
    the environment's step from the same state."""
    tr = det_trainer
    im, t = tr.model_f, tr.table
    lead = tr._fly_leader(PLANNER_LEADER, use_model=True)
    n = 40
    record = np.full((n, tr.cfg.steps, 9), np.nan)
    tr._fly_followers(PLANNER, lead, 0, n, True, record)
    checked = 0
    for x, y, psi, p, a, x2, y2, psi2, _ in record.reshape(-1, 9):
        if np.isnan(x):
            continue
        p, a = int(p), int(a)
        if im.counts[p, a, sector_of(psi)] == 0:  # an unlearned sub-model: the planner stands still
            assert (x2, y2, psi2) == (x, y, psi)
            continue
        env = table_step(x, y, psi, DET.speed_mean, 0.0, 0.0, 0.0, p, a, 0, t.disp, t.t_end, t.s0, t.inv_ds,
                         t.eta0, t.g)
        np.testing.assert_allclose((x2, y2, psi2), env, rtol=0, atol=1e-6)
        checked += 1
    assert checked >= 200


@pytest.mark.parametrize("kind", ["mean", "samples"])
def test_model_step_matches_reference(kind):
    im = random_model(kind, 4)
    rng = np.random.default_rng(9)
    for _ in range(500):
        p = int(rng.integers(0, 5))
        a = int(rng.choice(valid_actions(p)))
        x, y, psi, u = rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(-4, 4), rng.random()
        got = model_step(x, y, psi, p, a, im.sub, im.counts, u, im.kind)
        ref = model_step_ref(x, y, psi, p, a, im.sub, im.counts, u, im.kind)
        np.testing.assert_allclose(got[:3], ref[:3], rtol=0, atol=1e-9)
        assert got[3] == ref[3]


def test_model_step_unlearned_submodel_stands_still():
    im = InternalModel.empty("mean", 1)
    assert model_step(5.0, 6.0, 1.0, 1, 2, im.sub, im.counts, 0.3, 0) == (5.0, 6.0, 1.0, 2)


def test_the_planner_node_folds_transitions_in_the_trainers_order_whatever_their_arrival(worlds):
    """nodes.planner.Samples: the on-line transitions of two episodes, delivered shuffled (as Zenoh
    may deliver five followers' streams), build exactly the models the in-process trainer builds;
    folded in arrival order they would not (the order of (3.22) matters); an episode counts as
    complete only once every UAV's last step has come."""
    from nodes.planner import Samples
    from swarm.params import M1
    from swarm.trainer import LEADER, ONLINE, InternalModel, LearnerConfig, Trainer, leader_samples

    fields = ("x", "y", "psi", "roll", "action", "x2", "y2", "psi2", "end_roll")

    cfg = LearnerConfig(algorithm="dyna", followers=5, planner_agents=1000, episodes=2)
    tr = Trainer(M1, cfg, bank=worlds["M1"].bank, table=worlds["M1"].table)
    want_f, want_l = InternalModel.empty("mean", 1), InternalModel.empty("mean", 1)
    msgs = []
    for e in range(2):
        tr.episode = e
        lead = tr._fly_leader(LEADER, False)
        record = np.zeros((5, cfg.steps, 9))
        tr._fly_followers(ONLINE, lead, 0, 5, False, record)
        want_f.learn(np.ascontiguousarray(record.transpose(1, 0, 2)))  # as Trainer.run_episode folds them
        want_l.learn(leader_samples(lead))
        for j in range(5):
            for k in range(cfg.steps):
                r = record[j, k]
                msgs.append({"agent": "follower", "node": f"follower-{j}", "follower": j, "episode": e, "tick": k,
                             **dict(zip(fields, r, strict=True))})
        for k, r in enumerate(leader_samples(lead)):
            msgs.append({"agent": "leader", "node": "leader", "follower": 0, "episode": e, "tick": k,
                         **dict(zip(fields, r, strict=True))})
    assert not np.isnan([m["x"] for m in msgs]).any()  # every UAV flew every step (fly_out)
    order = np.random.default_rng(5).permutation(len(msgs))
    buf, got_f, got_l = Samples(), InternalModel.empty("mean", 1), InternalModel.empty("mean", 1)
    last = max(i for i in range(len(msgs)) if msgs[order[i]]["episode"] == 0 and msgs[order[i]]["tick"] == T - 1)
    for n, i in enumerate(order):
        if n == last:
            assert not buf.complete(0, T)  # one UAV's last step of episode 0 is still to come
            uav = (msgs[order[last]]["agent"], msgs[order[last]]["node"])
            # unless its link holds it until the next episode (a delay in ticks): not waited for
            assert buf.complete(0, T, held=lambda agent, name, u=uav: (agent, name) == u)
            assert not buf.complete(0, T, held=lambda agent, name, u=uav: (agent, name) != u)
        buf.add(msgs[i])
    assert buf.complete(0, T) and buf.complete(1, T)
    assert buf.fold(got_f, got_l, upto=0) == 6 * T
    assert buf.fold(got_f, got_l, upto=1) == 6 * T and buf.fold(got_f, got_l) == 0
    assert not buf.last_tick and not buf.pending[True] and not buf.pending[False]  # nothing kept
    buf.add(msgs[0])
    scratch = InternalModel.empty("mean", 1)
    assert buf.fold(scratch, scratch) == 1 and not buf.last_tick  # continuous mode too
    np.testing.assert_array_equal(got_f.sub, want_f.sub)
    np.testing.assert_array_equal(got_f.counts, want_f.counts)
    np.testing.assert_array_equal(got_l.sub, want_l.sub)
    arrival = InternalModel.empty("mean", 1)  # what folding in arrival order would have built
    arrival.learn(np.array([[msgs[i][f] for f in fields] for i in order if msgs[i]["agent"] == "follower"]))
    assert not np.array_equal(arrival.sub, want_f.sub)
