"""What the learner tests share: the worlds' type, the kernels called with a world's arguments, the
trainer's stream keys from the plain RNG, a learned-looking internal model, and a single-thread
scope (the worlds and the random table are fixtures of conftest.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from swarm.episode import follower_episodes, leader_episode
from swarm.episode_ref import EnvRef
from swarm.grid import N_ACT, N_ROLL
from swarm.params import Cost, Model
from swarm.rng import key_of_ref
from swarm.trainer import InternalModel, LearnerConfig, set_threads

T = 30
"""Steps of an episode (T_sim)."""


def single_thread():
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



def keys_ref(seed: int, role: int, episode: int) -> tuple[int, int]:
    """The trainer's stream keys of (seed, role, episode), from the plain RNG."""
    base = seed * 8 + role
    return key_of_ref(base, 2 * episode), key_of_ref(base, 2 * episode + 1)


def kernel_leader(world: World, ku: int, kn: int, im: InternalModel | None = None, steps: int = T):
    use_model = im is not None
    im = im or InternalModel.empty("mean", 1)
    t, m = world.leader_table or world.table, world.model
    out = np.zeros((steps + 1, 6))
    leader_episode(np.uint64(ku), np.uint64(kn), steps, use_model, t.disp, t.t_end, world.end_roll, t.s0, t.inv_ds,
                   t.eta0, m.g, m.speed_mean, m.speed_sd, world.bank.trajectories, im.sub, im.counts, im.kind, out)
    return out


def kernel_followers(qflat, f0, f1, ku, kn, leader, world: World, cfg: LearnerConfig, im=None, n_rec=0,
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
                      cfg.trace_len, cfg.exit_update, cfg.fly_out, *cfg.start_bounds, width, record, stats)
    return stats, record


def random_model(kind: str, seed: int) -> InternalModel:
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
