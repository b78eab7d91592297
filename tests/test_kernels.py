"""The episode kernels (swarm.episode) against the plain references of swarm.episode_ref, single-threaded
and seeded: leader and followers, true and learned models, interleaved groups, the previous kernel,
and the trainers' episodes; and properties of the kernels that the references share."""

from __future__ import annotations

import math

import numpy as np
import pytest
from learner_world import T, World, kernel_followers, kernel_leader, keys_ref, random_model

from benchmarks import learners_v1
from swarm.episode_ref import (
    LearnRef,
    follower_episodes_ref,
    leader_episode_ref,
    learn_model_ref,
    valid_actions,
)
from swarm.grid import N_Q, Q_SHAPE, wrap_angle
from swarm.kinematics import fly
from swarm.params import M1, M2, Cost
from swarm.rng import key_of_ref, normal_ref, uniform_ref
from swarm.trainer import (
    LEADER,
    ONLINE,
    PLANNER,
    PLANNER_LEADER,
    InternalModel,
    LearnerConfig,
    Trainer,
    leader_samples,
)

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# =====================================================================================
# Kernels against the plain references (single thread, followers in order)
# =====================================================================================


def assert_same_run(qk, qr, q0, sk, sr, rk, rr):
    changed = np.flatnonzero(qk != q0)
    assert changed.size > 0
    np.testing.assert_array_equal(np.flatnonzero(qr != q0), changed)
    np.testing.assert_allclose(qk[changed], qr[changed], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(sk, sr, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(rk, rr, rtol=1e-10, atol=1e-9)  # NaN where equal; 30 steps of FMA drift


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_leader_episode_matches_reference(worlds, name):
    w = worlds[name]
    for s in range(3):
        ku, kn = keys_ref(s, LEADER, 4)
        got = kernel_leader(w, ku, kn)
        ref = leader_episode_ref(ku, kn, T, w.env())
        # 1e-7 m: the kernel interpolates the float32 table in float32 (step_ref in float64), which
        # the M2 leader's large η_ψ − η̄_ψ = −0.1π amplifies to ~2e-9 m over 30 steps
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7)
        assert set(np.unique(got[:, 4])) <= {0.0, 1.0, 2.0}
        np.testing.assert_array_equal(got[1:, 3], got[:-1, 3] + got[:-1, 4] - 1)


@pytest.mark.parametrize("kind", ["mean", "samples"])
def test_leader_episode_learned_model_matches_reference(worlds, kind):
    w = worlds["M1"]
    im = random_model(kind, 12)
    ku, kn = keys_ref(2, PLANNER_LEADER, 1)
    got = kernel_leader(w, ku, kn, im)
    ref = leader_episode_ref(ku, kn, T, w.env(True, im))
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    assert np.ptp(got[:, 0]) > 10  # it moved


@pytest.mark.parametrize("name,exit_update,f0,f1,width", [("M1", True, 0, 3, 1), ("M2", True, 0, 3, 1),
                                                          ("M1", False, 5, 40, 1), ("M2", True, 5, 40, 1),
                                                          ("M1", True, 5, 40, 4), ("M2", False, 5, 40, 7),
                                                          ("M1", True, 0, 3, 16)])
def test_follower_episodes_true_model_match_reference(worlds, q_random, name, exit_update, f0, f1, width):
    w = worlds[name]
    cfg = LearnerConfig(epsilon=0.3, exit_update=exit_update)
    ku, kn = keys_ref(1, ONLINE, 2)
    leader = kernel_leader(w, *keys_ref(1, LEADER, 2))
    qk, qr = q_random.copy(), q_random.copy()
    n_rec = min(f1 - f0, 10)
    sk, rk = kernel_followers(qk, f0, f1, ku, kn, leader, w, cfg, n_rec=n_rec, width=width)
    sr, rr = follower_episodes_ref(qr, f0, f1, ku, kn, leader, w.env(), LearnRef.from_config(cfg), n_rec=n_rec,
                                   width=width)
    assert_same_run(qk, qr, q_random, sk, sr, rk, rr)
    if f1 - f0 > 30:
        rec, rest = sk[:n_rec], sk[n_rec:]
        np.testing.assert_array_equal(rec[:, 1], T)  # the recorded followers fly every step (fly_out) ...
        assert (rec[:, 0] < T - 1).any()  # ... though some stopped learning on leaving X²
        assert (rest[:, 1] < T).any()  # the others that left stopped flying (the perimeter rule was exercised)
        if exit_update:
            np.testing.assert_array_equal(rest[:, 0], rest[:, 1])
        else:
            assert (rest[:, 0] < rest[:, 1]).any() and (rest[:, 0] >= rest[:, 1] - 1).all()


@pytest.mark.parametrize("exit_update", [True, False])
def test_recorded_followers_fly_on_after_leaving_without_learning(worlds, q_random, exit_update):
    """fly_out: a recorded follower (its transitions feed the model) that leaves X² flies every step of
    the episode, but learns exactly what it learns when it stops there: the tables are equal, and the
    samples agree up to the step that left, after which only the fly-on run has samples."""
    w = worlds["M1"]
    ku, kn = keys_ref(3, ONLINE, 4)
    leader = kernel_leader(w, *keys_ref(3, LEADER, 4))
    runs = {}
    for fly_out in (True, False):
        cfg = LearnerConfig(epsilon=0.3, exit_update=exit_update, fly_out=fly_out)
        q = q_random.copy()
        stats, record = kernel_followers(q, 0, 40, ku, kn, leader, w, cfg, n_rec=40, width=8)
        sr, rr = follower_episodes_ref(q_random.copy(), 0, 40, ku, kn, leader, w.env(), LearnRef.from_config(cfg),
                                       n_rec=40, width=8)
        np.testing.assert_array_equal(stats[:, 0], sr[:, 0])
        np.testing.assert_allclose(record, rr, rtol=1e-10, atol=1e-9)
        runs[fly_out] = (q, stats, record)
    (q_on, s_on, r_on), (q_off, s_off, r_off) = runs[True], runs[False]
    np.testing.assert_array_equal(q_on, q_off)
    np.testing.assert_array_equal(s_on[:, 0], s_off[:, 0])
    left = s_off[:, 1] < T
    assert left.sum() >= 5 and (s_on[:, 1] == T).all() and not np.isnan(r_on[:, :, 0]).any()
    flown = ~np.isnan(r_off[:, :, 0])
    np.testing.assert_array_equal(r_on[flown], r_off[flown])
    assert np.isnan(r_off[left, T - 1, 0]).all()


@pytest.mark.parametrize("kind,width", [("mean", 1), ("samples", 1), ("mean", 5), ("samples", 16)])
def test_follower_episodes_learned_model_match_reference(worlds, q_random, kind, width):
    w = worlds["M1"]
    im = random_model(kind, 21)
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2, alpha="0.1")
    ku, kn = keys_ref(4, PLANNER, 0)
    leader = kernel_leader(w, *keys_ref(4, PLANNER_LEADER, 0), im=random_model(kind, 22))
    qk, qr = q_random.copy(), q_random.copy()
    sk, rk = kernel_followers(qk, 0, 12, ku, kn, leader, w, cfg, im=im, n_rec=4, width=width)
    sr, rr = follower_episodes_ref(qr, 0, 12, ku, kn, leader, w.env(True, im), LearnRef.from_config(cfg), n_rec=4,
                                   width=width)
    assert_same_run(qk, qr, q_random, sk, sr, rk, rr)


@pytest.mark.parametrize("use_model", [False, True], ids=["true-model", "learned-model"])
def test_interleaving_order_matters_and_the_reference_follows_it(worlds, use_model):
    """200 followers started within 10 m of the leader share table rows, so the order in which their updates
    land shows: groups of 8 differ from one after the other, and each matches the reference of its order
    (on the learned model, which has no float32 interpolation, bit for bit)."""
    w = worlds["M1"]
    im = random_model("mean", 23) if use_model else None
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2, start="disc:10")
    ku, kn = keys_ref(5, PLANNER if use_model else ONLINE, 1)
    leader = kernel_leader(w, *keys_ref(5, LEADER, 1))
    env = w.env(True, im) if use_model else w.env()
    q0 = np.zeros(N_Q, dtype=np.float32)
    tables = {}
    for width in (1, 8):
        qk, qr = q0.copy(), q0.copy()
        sk, rk = kernel_followers(qk, 0, 200, ku, kn, leader, w, cfg, im=im, n_rec=24, width=width)
        sr, rr = follower_episodes_ref(qr, 0, 200, ku, kn, leader, env, LearnRef.from_config(cfg), n_rec=24,
                                       width=width)
        assert_same_run(qk, qr, q0, sk, sr, rk, rr)
        if use_model:
            np.testing.assert_array_equal(qk, qr)
        tables[width] = qk
    assert not np.array_equal(tables[1], tables[8])


def _v1_followers(qflat, f0, f1, ku, kn, leader, world: World, cfg: LearnerConfig, im=None, n_rec=0):
    """The previous kernel (benchmarks/learners_v1.py): one follower after the other, fmod and pow."""
    use_model = im is not None
    im = im or InternalModel.empty("mean", 1)
    t, m, co = world.table, world.model, Cost()
    record = np.zeros((n_rec, cfg.steps, 9))
    stats = np.zeros((f1 - f0, 3))
    eta_mean = np.array([m.eta_x_mean, m.eta_y_mean, m.eta_psi_mean])
    learners_v1.follower_episodes(qflat, f0, f1, np.uint64(ku), np.uint64(kn), cfg.steps, leader, use_model, t.disp,
                                  t.t_end, world.end_roll, t.s0, t.inv_ds, t.eta0, m.g, m.speed_mean, m.speed_sd,
                                  eta_mean, m.eta_sd, world.bank.trajectories, im.sub, im.counts, im.kind, co.b1,
                                  co.b2, co.beta, cfg.gamma, cfg.lam, cfg.epsilon, cfg.alpha_mode, cfg.alpha_static,
                                  cfg.rho, cfg.power, cfg.floor, cfg.trace_len, cfg.exit_update, *cfg.start_bounds,
                                  record, stats)
    return stats, record


@pytest.mark.parametrize("name,use_model", [("M1", False), ("M2", False), ("M1", True)])
def test_width_one_reproduces_the_previous_kernel(worlds, q_random, name, use_model):
    """With width 1 (and fly_out off: the previous kernel stopped every follower on leaving X²) the new
    kernel makes the previous kernel's run bit for bit: same table, stats and samples (the cube of
    (3.18) could differ from libm's pow by an ulp of α, which seldom reaches a float32 value)."""
    w = worlds[name]
    im = random_model("samples", 24) if use_model else None
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2, fly_out=False)
    ku, kn = keys_ref(6, PLANNER if use_model else ONLINE, 3)
    leader = kernel_leader(w, *keys_ref(6, LEADER, 3))
    qa, qb = q_random.copy(), q_random.copy()
    sa, ra = kernel_followers(qa, 0, 300, ku, kn, leader, w, cfg, im=im, n_rec=20, width=1)
    sb, rb = _v1_followers(qb, 0, 300, ku, kn, leader, w, cfg, im=im, n_rec=20)
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(sa, sb)
    np.testing.assert_array_equal(ra, rb)
    assert (qa != q_random).sum() > 1000


def _leader_samples_ref(leader: np.ndarray) -> np.ndarray:
    return np.column_stack([leader[:-1, :5], leader[1:, :3], leader[1:, 5]])


def test_leader_samples():
    leader = np.arange(31 * 6, dtype=float).reshape(31, 6)
    np.testing.assert_array_equal(leader_samples(leader), _leader_samples_ref(leader))


def test_q_trainer_episodes_match_reference(worlds, q_random):
    """Two Q-flocking episodes through the Trainer == the plain references with the trainer's keys."""
    w = worlds["M1"]
    cfg = LearnerConfig(algorithm="q", followers=4, epsilon=0.3, seed=7, episodes=2)
    tr = Trainer(M1, cfg, q=q_random.reshape(Q_SHAPE).copy(), bank=w.bank, table=w.table)
    qr = q_random.copy()
    learn = LearnRef.from_config(cfg)
    for e in range(2):
        rep = tr.run_episode()
        leader = leader_episode_ref(*keys_ref(7, LEADER, e), T, w.env())
        stats, _ = follower_episodes_ref(qr, 0, 4, *keys_ref(7, ONLINE, e), leader, w.env(), learn,
                                         width=cfg.interleave)
        assert rep.episode == e and rep.online_updates == int(stats[:, 0].sum())
        assert rep.online_mean_cost == pytest.approx(stats[:, 2].sum() / stats[:, 1].sum(), rel=1e-9)
    assert tr.episode == 2
    assert_same_run(tr.flat, qr, q_random, 0, 0, 0, 0)


def test_dyna_trainer_episode_matches_reference(worlds, q_random):
    """One Dyna-Q-flocking episode (Algorithm 2): on line, model learning, planner leader and chunked planner."""
    w = worlds["M2"]
    cfg = LearnerConfig(algorithm="dyna", followers=3, planner_agents=40, planner_chunk=16, epsilon=0.2, seed=2,
                        model_kind="samples", model_samples=3, interleave=8)
    tr = Trainer(M2, cfg, q=q_random.reshape(Q_SHAPE).copy(), bank=w.bank, table=w.table)
    rep = tr.run_episode()
    qr = q_random.copy()
    learn = LearnRef.from_config(cfg)
    mf, ml = InternalModel.empty("samples", 3), InternalModel.empty("samples", 3)
    leader = leader_episode_ref(*keys_ref(2, LEADER, 0), T, w.env())
    stats, record = follower_episodes_ref(qr, 0, 3, *keys_ref(2, ONLINE, 0), leader, w.env(), learn, n_rec=3,
                                          width=cfg.interleave)
    learn_model_ref(mf.sub, mf.counts, record.transpose(1, 0, 2).reshape(-1, 9), 1)  # step order
    learn_model_ref(ml.sub, ml.counts, _leader_samples_ref(leader), 1)
    p_leader = leader_episode_ref(*keys_ref(2, PLANNER_LEADER, 0), T, w.env(True, ml))
    # the planner's chunks of 16 start new groups of cfg.interleave (8): the reference's groups of 8 from 0
    p_stats, _ = follower_episodes_ref(qr, 0, 40, *keys_ref(2, PLANNER, 0), p_leader, w.env(True, mf), learn,
                                       width=cfg.interleave)
    for got, ref in ((tr.model_f, mf), (tr.model_l, ml)):
        np.testing.assert_array_equal(got.counts, ref.counts)
        # 1e-7: the kernel interpolates the float32 transition table in float32, step_ref in float64
        np.testing.assert_allclose(got.sub, ref.sub, rtol=0, atol=1e-7)
    assert rep.online_updates == int(stats[:, 0].sum())
    assert rep.planner_followers == 40 and rep.planner_complete
    assert rep.planner_updates == int(p_stats[:, 0].sum()) > 0
    assert_same_run(tr.flat, qr, q_random, 0, 0, 0, 0)


# --- properties of the kernels that the references share -----------------------------


def test_leader_last_command_independent_of_initial_heading(worlds):
    """The leader's random draws must not share counters. Its initial heading is ψ_0 = 2π·u − π and
    its last command c_T = lo + ⌊u'·|U|⌋; if u' is the same draw as u, c_T is a function of ψ_0."""
    w = worlds["M1"]
    matches = 0
    n = 300
    for s in range(n):
        ku, kn = key_of_ref(99, 2 * s), key_of_ref(99, 2 * s + 1)
        out = kernel_leader(w, ku, kn)
        acts = valid_actions(int(out[T, 3]))
        u = (out[0, 2] + math.pi) / (2 * math.pi)
        predicted = min(acts[0] + int(u * len(acts)), acts[-1])
        matches += predicted == out[T, 4]
    # independent draws agree about 1/3–1/2 of the time
    assert matches < 0.7 * n, f"last command predicted from the initial heading in {matches}/{n} episodes"


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_leader_flies_kinematics(worlds, name):
    """The leader (η = 0 in both experiments) must follow (3.5) as swarm.kinematics.fly does, to the
    transition table's documented accuracy (< 2 mm per step)."""
    w = worlds[name]
    m = w.model
    worst = 0.0
    for s in range(4):
        ku, kn = keys_ref(s, LEADER, 0)
        out = kernel_leader(w, ku, kn)
        for k in range(T):
            q, c = int(out[k, 3]), int(out[k, 4])
            i = int(uniform_ref(ku, 4 * k + 1) * w.bank.trajectories)
            speed = m.speed_mean + m.speed_sd * normal_ref(kn, 4 * k)
            x, y, psi = fly(out[k, 0], out[k, 1], out[k, 2], speed, 0.0, 0.0, 0.0, w.bank.tan_integral[q, c, i], m.g)
            worst = max(worst, math.hypot(x - out[k + 1, 0], y - out[k + 1, 1]))
            assert abs(wrap_angle(psi - out[k + 1, 2])) < 1e-9
    assert worst < 2e-3, f"{name} leader drifts {worst:.4f} m per step from (3.5)"


def test_the_planner_phase_benchmark_times_the_kernels_arithmetic(worlds):
    """benchmarks/planner_phases.py times a part of the planner step alone: on steps the kernel flew it
    must give the kernel's recorded successors bit for bit, its rows and costs must be those of the
    state it reaches, and its check must fail on a successor that is off by one ulp."""
    from benchmarks import planner_phases as pp
    from swarm.cost import g_ref
    from swarm.episode import state_row

    w = worlds["M1"]
    tr = Trainer(M1, LearnerConfig(algorithm="dyna", followers=5, planner_agents=300, episodes=3), bank=w.bank,
                 table=w.table)
    for _ in range(2):
        tr.run_episode()
    inp = pp.flown_inputs(tr, 200)
    n = inp["x"].shape[0]
    assert n > 1000
    out = pp.check(inp, tr)
    lead = inp["leader"]
    for i in range(0, n, 97):
        k1 = inp["k"][i] + 1
        x2, y2, psi2, p2 = out["succ"][i]
        dx, dy = x2 - lead[k1, 0], y2 - lead[k1, 1]
        c, s = math.cos(lead[k1, 2]), math.sin(lead[k1, 2])
        z1, z2, z3 = c * dx + s * dy, -s * dx + c * dy, wrap_angle(psi2 - lead[k1, 2])
        assert out["costs"][i] == pytest.approx(g_ref(z1, z2, z3), abs=1e-9)
        assert out["rows"][i] == state_row(z1, z2, z3, int(p2), int(lead[k1, 3]), int(lead[k1, 4]))
    inp["succ"][n // 2, 1] = np.nextafter(inp["succ"][n // 2, 1], np.inf)
    with pytest.raises(AssertionError, match="1 of"):
        pp.check(inp, tr)
