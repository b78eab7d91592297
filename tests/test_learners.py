"""The learners: model learning (3.19)–(3.22), planning (3.23)–(3.25), the episode kernels
against the plain references of swarm.episode_ref, and the trainers (Peng's Q(λ) itself: test_peng.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from benchmarks import learners_v1
from evaluation.gamma import Evaluator
from swarm.episode import (
    SECTORS,
    follower_episodes,
    leader_episode,
    learn_model,
    model_step,
    sector_of,
)
from swarm.episode_ref import (
    EnvRef,
    LearnRef,
    follower_episodes_ref,
    leader_episode_ref,
    learn_model_ref,
    model_step_ref,
    valid_actions,
)
from swarm.grid import N_ACT, N_Q, N_ROLL, Q_SHAPE, wrap_angle
from swarm.kinematics import fly
from swarm.params import M1, M2, Cost, Model, RollLoop
from swarm.peng import ALPHA_STATIC, ALPHA_VARIABLE
from swarm.policy import greedy
from swarm.rng import key_of_ref, normal_ref, uniform_ref
from swarm.roll import build_bank
from swarm.trainer import (
    LEADER,
    ONLINE,
    PLANNER,
    PLANNER_LEADER,
    InternalModel,
    LearnerConfig,
    Trainer,
    episodes_to_benchmark,
    leader_samples,
    set_threads,
)
from swarm.transition import build_table
from swarm.transition import step as table_step

T = 30
G, LAM = 0.8, 0.9
GL = G * LAM  # γλ = 0.72


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """Single-threaded kernels: followers then run in order and results are reproducible."""
    before = set_threads(None)
    set_threads(1)
    yield
    set_threads(before)


@dataclass
class World:
    model: Model
    bank: object
    table: object
    leader_table: object = None

    @property
    def end_roll(self) -> np.ndarray:
        return np.nan_to_num(self.bank.end_roll)

    def env(self, use_model: bool = False, im: InternalModel | None = None) -> EnvRef:
        if im is None:
            return EnvRef(self.model, self.table, self.end_roll, leader_table=self.leader_table)
        return EnvRef(self.model, self.table, self.end_roll, use_model, im.sub, im.counts, im.kind,
                      leader_table=self.leader_table)


@pytest.fixture(scope="module")
def worlds() -> dict[str, World]:
    out = {}
    for m in (M1, M2):
        bank = build_bank(m)
        leader_table = build_table(m.with_(eta_psi_mean=0.0), bank) if m.eta_psi_mean else None
        out[m.name] = World(m, bank, build_table(m, bank), leader_table)
    return out


@pytest.fixture(scope="module")
def q_random() -> np.ndarray:
    """A seeded random flat Q-table of values 0, 10, 20, 30: greedy choices and δ are not trivial,
    and ties between actions are common, so the tie order (hold, −15°, +15°) matters."""
    return (np.random.default_rng(11).integers(0, 4, N_Q, dtype=np.int8) * 10).astype(np.float32)


def _keys(seed: int, role: int, episode: int) -> tuple[int, int]:
    """The trainer's stream keys of (seed, role, episode), from the plain RNG."""
    base = seed * 8 + role
    return key_of_ref(base, 2 * episode), key_of_ref(base, 2 * episode + 1)


def _kernel_leader(world: World, ku: int, kn: int, im: InternalModel | None = None, steps: int = T):
    use_model = im is not None
    im = im or InternalModel.empty("mean", 1)
    t, m = world.leader_table or world.table, world.model
    out = np.zeros((steps + 1, 6))
    leader_episode(np.uint64(ku), np.uint64(kn), steps, use_model, t.disp, t.t_end, world.end_roll, t.s0, t.inv_ds,
                   t.eta0, m.g, m.speed_mean, m.speed_sd, world.bank.trajectories, im.sub, im.counts, im.kind, out)
    return out


def _kernel_followers(qflat, f0, f1, ku, kn, leader, world: World, cfg: LearnerConfig, im=None, n_rec=0,
                      cost: Cost | None = None, width: int = 1):
    use_model = im is not None
    im = im or InternalModel.empty("mean", 1)
    t, m, co = world.table, world.model, cost or Cost()
    record = np.zeros((n_rec, cfg.steps, 9))
    stats = np.zeros((f1 - f0, 3))
    eta_mean = np.array([m.eta_x_mean, m.eta_y_mean, m.eta_psi_mean])
    follower_episodes(qflat, f0, f1, np.uint64(ku), np.uint64(kn), cfg.steps, leader, use_model, t.disp, t.t_end,
                      world.end_roll, t.s0, t.inv_ds, t.eta0, m.g, m.speed_mean, m.speed_sd, eta_mean, m.eta_sd,
                      world.bank.trajectories, im.sub, im.counts, im.kind, co.b1, co.b2, co.beta, cfg.gamma,
                      cfg.lam, cfg.epsilon, cfg.alpha_mode, cfg.alpha_static, cfg.rho, cfg.power, cfg.floor,
                      cfg.trace_len, cfg.exit_update, *cfg.start_bounds, width, record, stats)
    return stats, record


def _random_model(kind: str, seed: int) -> InternalModel:
    """A learned-looking internal model: plausible sub-models, some never learned (count 0)."""
    rng = np.random.default_rng(seed)
    im = InternalModel.empty(kind, 4)
    shape = im.sub.shape[:4]
    im.sub[..., 0] = rng.uniform(7.0, 12.0, shape)
    im.sub[..., 1] = rng.uniform(-3.0, 3.0, shape)
    im.sub[..., 2] = rng.uniform(-0.6, 0.6, shape)
    for p in range(N_ROLL):
        for a in range(N_ACT):
            im.sub[p, a, ..., 3] = math.radians(15.0) * (p + a - 3) + rng.uniform(-0.05, 0.05, shape[2:])
    im.counts[:] = rng.integers(0, 7, im.counts.shape)
    im.counts[rng.random(im.counts.shape) < 0.2] = 0
    return im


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
        assert 3 * 5 < im.counts.sum() <= 3 * 5 * T  # the steps the 5 on-line followers flew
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


@pytest.mark.parametrize("kind", ["mean", "samples"])
def test_model_step_matches_reference(kind):
    im = _random_model(kind, 4)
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


# =====================================================================================
# Kernels against the plain references (single thread, followers in order)
# =====================================================================================


def _assert_same_run(qk, qr, q0, sk, sr, rk, rr):
    changed = np.flatnonzero(qk != q0)
    assert changed.size > 0
    np.testing.assert_array_equal(np.flatnonzero(qr != q0), changed)
    np.testing.assert_allclose(qk[changed], qr[changed], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(sk, sr, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(rk, rr, rtol=0, atol=1e-9)  # NaN where equal


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_leader_episode_matches_reference(worlds, name):
    w = worlds[name]
    for s in range(3):
        ku, kn = _keys(s, LEADER, 4)
        got = _kernel_leader(w, ku, kn)
        ref = leader_episode_ref(ku, kn, T, w.env())
        # 1e-7 m: the kernel interpolates the float32 table in float32 (step_ref in float64), which
        # the M2 leader's large η_ψ − η̄_ψ = −0.1π amplifies to ~2e-9 m over 30 steps
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-7)
        assert set(np.unique(got[:, 4])) <= {0.0, 1.0, 2.0}
        np.testing.assert_array_equal(got[1:, 3], got[:-1, 3] + got[:-1, 4] - 1)


@pytest.mark.parametrize("kind", ["mean", "samples"])
def test_leader_episode_learned_model_matches_reference(worlds, kind):
    w = worlds["M1"]
    im = _random_model(kind, 12)
    ku, kn = _keys(2, PLANNER_LEADER, 1)
    got = _kernel_leader(w, ku, kn, im)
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
    ku, kn = _keys(1, ONLINE, 2)
    leader = _kernel_leader(w, *_keys(1, LEADER, 2))
    qk, qr = q_random.copy(), q_random.copy()
    n_rec = min(f1 - f0, 10)
    sk, rk = _kernel_followers(qk, f0, f1, ku, kn, leader, w, cfg, n_rec=n_rec, width=width)
    sr, rr = follower_episodes_ref(qr, f0, f1, ku, kn, leader, w.env(), LearnRef.from_config(cfg), n_rec=n_rec,
                                   width=width)
    _assert_same_run(qk, qr, q_random, sk, sr, rk, rr)
    if f1 - f0 > 30:
        assert (sk[:, 1] < T).any()  # some followers left X² (the perimeter rule was exercised)
        if exit_update:
            np.testing.assert_array_equal(sk[:, 0], sk[:, 1])
        else:
            assert (sk[:, 0] < sk[:, 1]).any() and (sk[:, 0] >= sk[:, 1] - 1).all()


@pytest.mark.parametrize("kind,width", [("mean", 1), ("samples", 1), ("mean", 5), ("samples", 16)])
def test_follower_episodes_learned_model_match_reference(worlds, q_random, kind, width):
    w = worlds["M1"]
    im = _random_model(kind, 21)
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2, alpha="0.1")
    ku, kn = _keys(4, PLANNER, 0)
    leader = _kernel_leader(w, *_keys(4, PLANNER_LEADER, 0), im=_random_model(kind, 22))
    qk, qr = q_random.copy(), q_random.copy()
    sk, rk = _kernel_followers(qk, 0, 12, ku, kn, leader, w, cfg, im=im, n_rec=4, width=width)
    sr, rr = follower_episodes_ref(qr, 0, 12, ku, kn, leader, w.env(True, im), LearnRef.from_config(cfg), n_rec=4,
                                   width=width)
    _assert_same_run(qk, qr, q_random, sk, sr, rk, rr)


@pytest.mark.parametrize("use_model", [False, True], ids=["true-model", "learned-model"])
def test_interleaving_order_matters_and_the_reference_follows_it(worlds, use_model):
    """200 followers started within 10 m of the leader share table rows, so the order in which their updates
    land shows: groups of 8 differ from one after the other, and each matches the reference of its order
    (on the learned model, which has no float32 interpolation, bit for bit)."""
    w = worlds["M1"]
    im = _random_model("mean", 23) if use_model else None
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2, start="disc:10")
    ku, kn = _keys(5, PLANNER if use_model else ONLINE, 1)
    leader = _kernel_leader(w, *_keys(5, LEADER, 1))
    env = w.env(True, im) if use_model else w.env()
    q0 = np.zeros(N_Q, dtype=np.float32)
    tables = {}
    for width in (1, 8):
        qk, qr = q0.copy(), q0.copy()
        sk, rk = _kernel_followers(qk, 0, 200, ku, kn, leader, w, cfg, im=im, n_rec=24, width=width)
        sr, rr = follower_episodes_ref(qr, 0, 200, ku, kn, leader, env, LearnRef.from_config(cfg), n_rec=24,
                                       width=width)
        _assert_same_run(qk, qr, q0, sk, sr, rk, rr)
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
    """With width 1 the new kernel makes the previous kernel's run bit for bit: same table, stats and samples
    (the cube of (3.18) could differ from libm's pow by an ulp of α, which seldom reaches a float32 value)."""
    w = worlds[name]
    im = _random_model("samples", 24) if use_model else None
    cfg = LearnerConfig(algorithm="dyna", epsilon=0.2)
    ku, kn = _keys(6, PLANNER if use_model else ONLINE, 3)
    leader = _kernel_leader(w, *_keys(6, LEADER, 3))
    qa, qb = q_random.copy(), q_random.copy()
    sa, ra = _kernel_followers(qa, 0, 300, ku, kn, leader, w, cfg, im=im, n_rec=20, width=1)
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
        leader = leader_episode_ref(*_keys(7, LEADER, e), T, w.env())
        stats, _ = follower_episodes_ref(qr, 0, 4, *_keys(7, ONLINE, e), leader, w.env(), learn,
                                         width=cfg.interleave)
        assert rep.episode == e and rep.online_updates == int(stats[:, 0].sum())
        assert rep.online_mean_cost == pytest.approx(stats[:, 2].sum() / stats[:, 1].sum(), rel=1e-9)
    assert tr.episode == 2
    _assert_same_run(tr.flat, qr, q_random, 0, 0, 0, 0)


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
    leader = leader_episode_ref(*_keys(2, LEADER, 0), T, w.env())
    stats, record = follower_episodes_ref(qr, 0, 3, *_keys(2, ONLINE, 0), leader, w.env(), learn, n_rec=3,
                                          width=cfg.interleave)
    learn_model_ref(mf.sub, mf.counts, record.transpose(1, 0, 2).reshape(-1, 9), 1)  # step order
    learn_model_ref(ml.sub, ml.counts, _leader_samples_ref(leader), 1)
    p_leader = leader_episode_ref(*_keys(2, PLANNER_LEADER, 0), T, w.env(True, ml))
    # the planner's chunks of 16 start new groups of cfg.interleave (8): the reference's groups of 8 from 0
    p_stats, _ = follower_episodes_ref(qr, 0, 40, *_keys(2, PLANNER, 0), p_leader, w.env(True, mf), learn,
                                       width=cfg.interleave)
    for got, ref in ((tr.model_f, mf), (tr.model_l, ml)):
        np.testing.assert_array_equal(got.counts, ref.counts)
        # 1e-7: the kernel interpolates the float32 transition table in float32, step_ref in float64
        np.testing.assert_allclose(got.sub, ref.sub, rtol=0, atol=1e-7)
    assert rep.online_updates == int(stats[:, 0].sum())
    assert rep.planner_followers == 40 and rep.planner_complete
    assert rep.planner_updates == int(p_stats[:, 0].sum()) > 0
    _assert_same_run(tr.flat, qr, q_random, 0, 0, 0, 0)


# --- properties of the kernels that the references share -----------------------------


def test_leader_last_command_independent_of_initial_heading(worlds):
    """The leader's random draws must not share counters. Its initial heading is ψ_0 = 2π·u − π and
    its last command c_T = lo + ⌊u'·|U|⌋; if u' is the same draw as u, c_T is a function of ψ_0."""
    w = worlds["M1"]
    matches = 0
    n = 300
    for s in range(n):
        ku, kn = key_of_ref(99, 2 * s), key_of_ref(99, 2 * s + 1)
        out = _kernel_leader(w, ku, kn)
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
        ku, kn = _keys(s, LEADER, 0)
        out = _kernel_leader(w, ku, kn)
        for k in range(T):
            q, c = int(out[k, 3]), int(out[k, 4])
            i = int(uniform_ref(ku, 4 * k + 1) * w.bank.trajectories)
            speed = m.speed_mean + m.speed_sd * normal_ref(kn, 4 * k)
            x, y, psi = fly(out[k, 0], out[k, 1], out[k, 2], speed, 0.0, 0.0, 0.0, w.bank.tan_integral[q, c, i], m.g)
            worst = max(worst, math.hypot(x - out[k + 1, 0], y - out[k + 1, 1]))
            assert abs(wrap_angle(psi - out[k + 1, 2])) < 1e-9
    assert worst < 2e-3, f"{name} leader drifts {worst:.4f} m per step from (3.5)"


# =====================================================================================
# Learning, determinism and the trainer
# =====================================================================================


@pytest.fixture(scope="module")
def evaluator_m1():
    return Evaluator.build(M1)


@pytest.fixture(scope="module")
def gamma_zero(evaluator_m1):
    return evaluator_m1.gamma(greedy(np.zeros(Q_SHAPE, dtype=np.float32)))


def _learning_drop(evaluator, gamma0, cfg):
    tr = Trainer(M1, cfg, bank=evaluator.bank)
    tr.run(None)
    d = evaluator.gamma(greedy(tr.q)) - gamma0
    return d.mean(), d.std(ddof=1) / math.sqrt(d.size)


def test_q_flocking_learns(evaluator_m1, gamma_zero):
    # measured (1 thread, seed 0, interleave 16): Γ_Ave 218.0 → 131.7, mean diff −86.3 (−40 %), SE 6.4,
    # mean + 4·SE = −60.7 (interleave 1, the order before groups: 131.5, −86.5, SE 6.5)
    cfg = LearnerConfig(algorithm="q", alpha="var", followers=50_000, episodes=15, seed=0)
    mean, se = _learning_drop(evaluator_m1, gamma_zero, cfg)
    assert mean + 4 * se < 0
    assert -mean > 0.30 * gamma_zero.mean()


def test_dyna_q_flocking_learns(evaluator_m1, gamma_zero):
    # measured (1 thread, seed 0, interleave 16): Γ_Ave 218.0 → 162.2, mean diff −55.8 (−26 %), SE 6.2,
    # mean + 4·SE = −30.9 (interleave 1, the order before groups: 162.4, −55.6, SE 6.2)
    cfg = LearnerConfig(algorithm="dyna", alpha="var", planner_agents=50_000, episodes=10, seed=0)
    mean, se = _learning_drop(evaluator_m1, gamma_zero, cfg)
    assert mean + 4 * se < 0
    assert -mean > 0.20 * gamma_zero.mean()


def test_seeded_runs_are_reproducible(worlds):
    w = worlds["M1"]

    def run(seed):
        tr = Trainer(M1, LearnerConfig(followers=2000, episodes=2, seed=seed), bank=w.bank, table=w.table)
        tr.run(None)
        return tr.q

    a, b = run(5), run(5)
    assert np.count_nonzero(a) > 1000
    np.testing.assert_array_equal(a, b)
    del b
    c = run(6)
    assert not np.array_equal(a, c)


def test_trainer_learns_into_any_initial_table(worlds):
    """A Fortran-ordered (not C-contiguous) initial table of the right shape and dtype: either the
    trainer rejects it, or learning must land in trainer.q, the table that is evaluated and saved."""
    w = worlds["M1"]
    q = np.asfortranarray(np.zeros(Q_SHAPE, dtype=np.float32))
    try:
        tr = Trainer(M1, LearnerConfig(followers=200, episodes=1), q=q, bank=w.bank, table=w.table)
    except ValueError:
        return
    tr.run_episode()
    assert np.count_nonzero(tr.flat) > 0
    assert np.count_nonzero(tr.q) == np.count_nonzero(tr.flat)


def test_planner_budget_stops_between_chunks(worlds):
    w = worlds["M1"]
    cfg = LearnerConfig(algorithm="dyna", planner_agents=10_000, planner_chunk=1000, planner_budget=1e-6)
    rep = Trainer(M1, cfg, bank=w.bank, table=w.table).run_episode()
    assert rep.planner_complete is False
    assert rep.planner_followers == 1000
    assert 0 < rep.planner_updates <= 1000 * T
    cfg = cfg.with_(planner_budget=60.0, planner_agents=3000)
    rep = Trainer(M1, cfg, bank=w.bank, table=w.table).run_episode()
    assert rep.planner_complete is True and rep.planner_followers == 3000


def test_run_curve_and_stride(worlds):
    w = worlds["M1"]
    calls = []

    def evaluate(q):
        calls.append(float(q.sum()))
        return float(len(calls)), 0.0

    tr = Trainer(M1, LearnerConfig(followers=50, episodes=5), bank=w.bank, table=w.table)
    curve = tr.run(evaluate, stride=2)
    assert [pt["episode"] for pt in curve] == [0, 2, 4, 5]
    assert [pt["gamma_ave"] for pt in curve] == [1.0, 2.0, 3.0, 4.0]
    assert calls[0] == 0.0 and calls[-1] != 0.0
    with pytest.raises(ValueError):
        tr.run(evaluate, stride=0)


# --- episodes_to_benchmark ---------------------------------------------------------


def _curve(values, start=0, step=10):
    return [{"episode": start + step * i, "gamma_ave": v, "sigma": 0.0} for i, v in enumerate(values)]


def test_episodes_to_benchmark():
    assert episodes_to_benchmark(_curve([9, 8, 7, 6]), 5.0) is None          # never below
    assert episodes_to_benchmark(_curve([1, 2, 3], start=3), 5.0) == 3       # always below: first episode
    assert episodes_to_benchmark(_curve([9, 4, 6, 4, 3, 2]), 5.0) == 30      # below, above at 20, below from 30
    assert episodes_to_benchmark(_curve([9, 4, 3, 6]), 5.0) is None          # ends above
    assert episodes_to_benchmark(_curve([9, 5, 4]), 5.0) == 20               # equal counts as not below
    assert episodes_to_benchmark([], 5.0) is None


# --- LearnerConfig ---------------------------------------------------------------


@pytest.mark.parametrize("kw", [dict(algorithm="sarsa"), dict(alpha="2"), dict(alpha="x"), dict(alpha="0"),
                                dict(alpha="-0.1"), dict(epsilon=1.5), dict(epsilon=-0.1), dict(gamma=1.2),
                                dict(lam=-0.5), dict(rho=0.0), dict(power=0.5), dict(floor=0.0),
                                dict(trace_len=0), dict(followers=-1), dict(planner_agents=1.5), dict(steps=0),
                                dict(planner_chunk=0), dict(planner_budget=0.0), dict(model_kind="last"),
                                dict(model_samples=0), dict(episodes=-3), dict(seed=-1), dict(interleave=0),
                                dict(interleave=2.0)])
def test_learner_config_rejects(kw):
    with pytest.raises(ValueError):
        LearnerConfig(**kw)


def test_learner_config_labels_and_defaults():
    assert LearnerConfig(algorithm="q", alpha="0.1").label == "F_Q(0.1)"
    assert LearnerConfig(algorithm="q").label == "F_Q(var)"
    assert LearnerConfig(algorithm="dyna", planner_agents=200_000).label == "F_DQ200(var)"
    assert LearnerConfig(algorithm="dyna", alpha="0.8").label == "F_DQ50(0.8)"
    assert LearnerConfig(algorithm="q").online_followers == 50_000
    assert LearnerConfig(algorithm="dyna").online_followers == 5
    assert LearnerConfig(algorithm="dyna", followers=7).online_followers == 7
    c = LearnerConfig(alpha="0.8")
    assert (c.alpha_mode, c.alpha_static) == (ALPHA_STATIC, 0.8)
    c = LearnerConfig()
    assert (c.alpha_mode, c.gamma, c.lam, c.trace_len, c.steps, c.rho, c.power, c.floor) == (
        ALPHA_VARIABLE, 0.8, 0.9, 5, 30, 120.0, 3.0, 0.005)
    assert LearnerConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError):
        LearnerConfig.from_dict({"bogus": 1})


def test_internal_model_shapes():
    im = InternalModel.empty("mean", 32)
    assert im.sub.shape == (5, 3, SECTORS, 1, 4) and im.kind == 0 and im.counts.dtype == np.int64
    # 13 valid roll transitions × 10 sectors = 130 sub-models
    valid = sum(len(valid_actions(p)) for p in range(N_ROLL))
    assert valid == 13 and valid * SECTORS == 130


def test_the_planner_warm_up_touches_neither_table_nor_models():
    """Trainer.warm_up_planner (the planner node's) flies on a scratch table: the shared table,
    the internal models and the table view the kernels write into are as they were."""
    tr = Trainer(M1, LearnerConfig(algorithm="dyna", followers=5, planner_agents=50, episodes=3))
    tr.run_episode()  # a table and models with something in them
    q0, mf, ml = tr.q.copy(), tr.model_f.sub.copy(), tr.model_l.sub.copy()
    tr.warm_up_planner()
    assert np.array_equal(tr.q, q0) and np.array_equal(tr.model_f.sub, mf) and np.array_equal(tr.model_l.sub, ml)
    assert np.shares_memory(tr.flat, tr.q)
    tr.run_episode()
    assert not np.array_equal(tr.q, q0)  # the kernels still write into tr.q


def test_planning_releases_the_gil_so_the_planner_nodes_other_threads_keep_running():
    """follower_episodes runs without the GIL: a Python thread (in a planner node: its Zenoh
    callbacks and links) keeps running while a pass plans, not only between its chunks. (numba's
    parallel launch releases the GIL by itself; the kernel is also declared nogil, so that a
    one-thread or serial build would too.)"""
    from swarm.episode import follower_episodes

    assert follower_episodes.targetoptions.get("nogil") is True
    import threading
    import time

    from swarm.trainer import EpisodeReport

    tr = Trainer(M1, LearnerConfig(algorithm="dyna", followers=5, planner_agents=4 * 65_536, planner_budget=60.0,
                                   episodes=3))
    tr.run_episode()  # compiled, and models with something in them
    beats: list[float] = []
    stop = threading.Event()

    def beat() -> None:
        while not stop.is_set():
            beats.append(time.perf_counter())
            time.sleep(0.0005)

    th = threading.Thread(target=beat)
    th.start()
    time.sleep(0.05)
    rep = EpisodeReport(tr.episode, 0, 0.0)
    t0 = time.perf_counter()
    tr._plan(rep)
    t1 = time.perf_counter()
    stop.set()
    th.join()
    chunks = -(-tr.cfg.planner_agents // tr.cfg.planner_chunk)
    inside = [t for t in beats if t0 < t < t1]
    assert rep.planner_followers == tr.cfg.planner_agents and t1 - t0 > 0.05
    # holding the GIL, the thread would get a turn only between chunks (a few beats each)
    assert len(inside) >= 10 * chunks, (len(inside), chunks, t1 - t0)
