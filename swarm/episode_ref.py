"""Plain-Python references of the episode kernels of :mod:`swarm.episode` (for tests).

Nothing here is compiled: every step of Algorithms 1 and 2 is written out with ``math``
and NumPy scalars so that the tests can compare the numba kernels with it line by line.
The references draw the same random numbers as the kernels — the counter-based streams of
:mod:`swarm.rng`, through :func:`swarm.rng.uniform_ref` and :func:`swarm.rng.normal_ref`,
at the same counters — so a seeded kernel run and a reference run must agree.

- :func:`follower_episode_ref`: one follower's episode of
  :func:`swarm.episode.follower_episodes` (start draw, ε-greedy, transition, cost, the
  perimeter rule, Peng's Q(λ) update on a flat float32 table);
- :func:`follower_episodes_ref`: followers f0..f1−1 in groups of ``width``, each group's
  followers taking turns tick by tick (the order a single-threaded kernel runs them in;
  ``width`` 1 is one follower after the other);
- :func:`leader_episode_ref`: :func:`swarm.episode.leader_episode`;
- :func:`learn_model_ref`: :func:`swarm.episode.learn_model`, (3.19)–(3.22);
- :func:`model_step_ref`: :func:`swarm.episode.model_step`, (3.23)–(3.25);
- :func:`peng_update_ref`: :func:`swarm.peng.update`, (3.12)–(3.18).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from .cost import g_ref
from .grid import N_ACT, N_PSI, N_ROLL, N_X, X_HALF, pos_index_ref, psi_index_ref, roll_index_ref, wrap_angle_ref
from .params import Cost, Model
from .rng import normal_ref, uniform_ref
from .transition import TransitionTable, step_ref

SECTORS = 10
SLOTS = 4
"""Counters per (agent, step) in each stream, as in :data:`swarm.episode.SLOTS_PER_STEP`."""
TWO_PI = 2.0 * math.pi


# --- the grid -----------------------------------------------------------------------


def sector_ref(psi: float) -> int:
    """Heading sector of the internal model: 10 sectors of 36°, counted from 0 rad."""
    a = psi % TWO_PI
    return min(int(a / (TWO_PI / SECTORS)), SECTORS - 1)


def row_of(z1: float, z2: float, z3: float, p: int, q: int, c: int) -> int:
    """Flat offset of the row of 3 action values of the cell of z (swarm.grid layout)."""
    cell = (pos_index_ref(z1), pos_index_ref(z2), psi_index_ref(z3), p, q, c)
    s = int(np.ravel_multi_index(cell, (N_X, N_X, N_PSI, N_ROLL, N_ROLL, N_ACT)))
    return s * N_ACT


def valid_actions(p: int) -> list[int]:
    """U(r) (3.4) as relative actions 0, 1, 2 (−15°, hold, +15°) at roll index p."""
    return [a for a in range(N_ACT) if 0 <= p + a - 1 <= N_ROLL - 1]


def greedy_ref(q: np.ndarray, row: int, actions: list[int]) -> int:
    """argmin_r Q(z, r) over U(r); ties go to hold, then −15°, then +15°."""
    best = None
    for a in (1, 0, 2):
        if a in actions and (best is None or q[row + a] < q[row + best]):
            best = a
    return best


def absolute_ref(z1: float, z2: float, z3: float, xl: float, yl: float, psil: float):
    """The follower's pose from z and the leader's pose (inverse of (3.2)–(3.3))."""
    c, s = math.cos(psil), math.sin(psil)
    return xl + c * z1 - s * z2, yl + s * z1 + c * z2, wrap_angle_ref(psil + z3)


def relative_ref(x: float, y: float, psi: float, xl: float, yl: float, psil: float):
    """(3.2) and z3 of (3.3): the follower in the leader's frame."""
    c, s = math.cos(psil), math.sin(psil)
    dx, dy = x - xl, y - yl
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle_ref(psi - psil)


# --- Peng's Q(λ) ----------------------------------------------------------------------


def power_ref(x: float, power: float) -> float:
    """x^p as the kernels take it: for p = 3 the exact cube rounded once to a float, else ``**``."""
    if power == 3.0:
        return float(Fraction(x) ** 3)
    return x ** power


def alpha_ref(delta: float, variable: bool, alpha_static: float, rho: float, power: float, floor: float) -> float:
    """(3.18): α(δ) = max(min(1, (|δ|/ϱ)^p), ς), or the static α."""
    if not variable:
        return alpha_static
    return max(min(1.0, power_ref(abs(delta) / rho, power)), floor)


def peng_update_ref(q: np.ndarray, row: int, a: int, actions: list[int], cost: float, min_next: float,
                    trace: list[int], gamma: float, lam: float, alpha_fn, length: int) -> list[int]:
    """One Peng's Q(λ) step on the flat float32 table ``q``; returns the new trace.

    ``trace`` lists the flat indices of the previously visited pairs, newest first (a pair
    visited twice appears twice: an accumulating trace). Values are computed in float64
    and stored as float32, as the kernel does.
    """
    target = cost + gamma * min_next                               # g(z_{k+1}) + γ min Q(z_{k+1}, ·)
    delta = target - float(q[row + a])                             # δ (3.13)
    delta2 = target - min(float(q[row + b]) for b in actions)      # δ' (3.15)
    if not (math.isfinite(delta) and math.isfinite(delta2)):
        return trace                                               # a NaN never reaches the table
    alpha = alpha_fn(delta)                                        # (3.18) uses δ
    w = 1.0
    for idx in trace:                                              # Tr ← γλ Tr; Q ← Q + α Tr δ' (3.14), (3.16)
        w *= gamma * lam
        q[idx] = np.float32(float(q[idx]) + alpha * w * delta2)
    q[row + a] = np.float32(float(q[row + a]) + alpha * delta)     # (3.12)
    return ([row + a] + trace)[:length]                            # Tr(z_k, r_k) += 1, keep the last L


# --- transitions -------------------------------------------------------------------


def model_step_ref(x: float, y: float, psi: float, p: int, a: int, sub: np.ndarray, counts: np.ndarray,
                   slot_u: float, kind: int):
    """(3.23)–(3.25): the successor from the learned sub-model of (p, a, heading sector)."""
    j = sector_ref(psi)
    n = int(counts[p, a, j])
    slot = 0
    if kind == 1 and n > 0:                                        # one of the most recent samples
        m = min(n, sub.shape[3])
        slot = min(int(slot_u * m), m - 1)
    xm, ym, psim, phim = (float(v) for v in sub[p, a, j, slot])
    c, s = math.cos(psi), math.sin(psi)
    x2 = x + c * xm - s * ym                                       # (3.23)
    y2 = y + s * xm + c * ym
    return x2, y2, wrap_angle_ref(psi + psim), roll_index_ref(phim)   # (3.24), (3.25)


@dataclass
class EnvRef:
    """What a reference episode flies through: the true model (``table``) or a learned one."""

    model: Model
    table: TransitionTable
    end_roll: np.ndarray              # (5, 3, n) φ at the end of each bank trajectory (NaN → 0)
    use_model: bool = False
    sub: np.ndarray | None = None     # learned sub-models, when use_model
    counts: np.ndarray | None = None
    kind: int = 0
    leader_table: TransitionTable | None = None   # the leader's table (η = 0); None: ``table``

    @property
    def n_bank(self) -> int:
        return self.end_roll.shape[2]


@dataclass
class LearnRef:
    """The learner's settings (swarm.trainer.LearnerConfig's fields the kernels read)."""

    gamma: float = 0.8
    lam: float = 0.9
    epsilon: float = 0.1
    variable: bool = True
    alpha_static: float = 0.0
    rho: float = 120.0
    power: float = 3.0
    floor: float = 0.005
    trace_len: int = 5
    exit_update: bool = True
    fly_out: bool = True                           # recorded followers fly on after leaving X²
    steps: int = 30
    cost: Cost = field(default_factory=Cost)
    start_lo: float = 0.0
    start_hi: float = -1.0                         # < 0: starts uniform over X²

    @classmethod
    def from_config(cls, cfg, cost: Cost | None = None) -> LearnRef:
        """The settings of a :class:`swarm.trainer.LearnerConfig`."""
        return cls(gamma=cfg.gamma, lam=cfg.lam, epsilon=cfg.epsilon, variable=cfg.alpha == "var",
                   alpha_static=cfg.alpha_static, rho=cfg.rho, power=cfg.power, floor=cfg.floor,
                   trace_len=cfg.trace_len, exit_update=cfg.exit_update, fly_out=cfg.fly_out, steps=cfg.steps,
                   cost=cost or Cost(),
                   start_lo=cfg.start_bounds[0], start_hi=cfg.start_bounds[1])

    def alpha(self, delta: float) -> float:
        return alpha_ref(delta, self.variable, self.alpha_static, self.rho, self.power, self.floor)


# --- episodes ----------------------------------------------------------------------


def leader_episode_ref(key_u: int, key_n: int, steps: int, env: EnvRef) -> np.ndarray:
    """The leader's flight: (steps + 1, 6) rows of x, y, ψ, roll index q, command c, end roll."""
    key_u, key_n = int(key_u), int(key_n)
    out = np.zeros((steps + 1, 6))
    base = (steps + 1) * SLOTS
    psi = uniform_ref(key_u, base) * TWO_PI - math.pi
    q = int(uniform_ref(key_u, base + 1) * N_ROLL)
    x = y = 0.0
    for k in range(steps + 1):
        acts = valid_actions(q)
        c = min(acts[0] + int(uniform_ref(key_u, k * SLOTS) * len(acts)), acts[-1])   # r_l ∈ U(r) at random
        out[k, :5] = x, y, psi, q, c
        if k == steps:
            break
        if env.use_model:
            x, y, psi, q2 = model_step_ref(x, y, psi, q, c, env.sub, env.counts,
                                           uniform_ref(key_u, k * SLOTS + 2), env.kind)
            out[k + 1, 5] = 0.0
        else:
            i = int(uniform_ref(key_u, k * SLOTS + 1) * env.n_bank)
            s = env.model.speed_mean + env.model.speed_sd * normal_ref(key_n, k * SLOTS)
            x, y, psi = step_ref(x, y, psi, s, (0.0, 0.0, 0.0), q, c, i,
                                 env.leader_table or env.table)   # (3.5), no η
            out[k + 1, 5] = env.end_roll[q, c, i]
            q2 = q + c - 1
        q = q2
    return out


def follower_ticks_ref(q: np.ndarray, f: int, key_u: int, key_n: int, leader: np.ndarray, env: EnvRef,
                      learn: LearnRef, out: dict, fly_on: bool = False):
    """Follower ``f``'s episode against ``leader`` as a generator, one tick per ``next``.

    Each tick makes the TD update of the previous step (Peng's Q(λ) on the flat table ``q``,
    in place), then the ε-greedy choice and the flight of this step, and yields before the
    table row of the new state is read: other followers of a group take their turn there.
    When the episode ends, ``out`` holds the stats (updates made, steps flown, summed cost)
    and the samples (x, y, ψ, p, a, x', y', ψ', φ') of the steps flown. The follower stops
    learning once it leaves X²; with ``fly_on`` it then flies on to the episode's end, else it
    stops there.
    """
    key_u, key_n = int(key_u), int(key_n)
    steps = learn.steps
    m = env.model
    disturbed = m.eta_sd > 0 or m.eta_x_mean != 0 or m.eta_y_mean != 0 or m.eta_psi_mean != 0
    # Start: z uniform over X² × [−π, π), roll uniform over C, at counters of the unused slot k = T.
    base = (f * (steps + 1) + steps) * SLOTS
    if learn.start_hi < 0:
        z1 = uniform_ref(key_u, base) * 2 * X_HALF - X_HALF
        z2 = uniform_ref(key_u, base + 1) * 2 * X_HALF - X_HALF
    else:
        lo, hi = learn.start_lo, learn.start_hi
        rr = math.sqrt(lo * lo + uniform_ref(key_u, base) * (hi * hi - lo * lo))
        th = uniform_ref(key_u, base + 1) * TWO_PI - math.pi
        z1, z2 = rr * math.cos(th), rr * math.sin(th)
    z3 = uniform_ref(key_u, base + 2) * TWO_PI - math.pi
    p = min(int(uniform_ref(key_u, base + 3) * N_ROLL), N_ROLL - 1)
    x, y, psi = absolute_ref(z1, z2, z3, leader[0, 0], leader[0, 1], leader[0, 2])
    row = row_of(z1, z2, z3, p, int(leader[0, 3]), int(leader[0, 4]))
    acts = valid_actions(p)
    trace: list[int] = []
    learning = True
    n_up = n_fly = 0
    total = 0.0
    samples: list[tuple] = []
    out["stats"], out["samples"] = (0, 0, 0.0), samples
    for k in range(steps):
        ctr = (f * (steps + 1) + k) * SLOTS
        if uniform_ref(key_u, ctr) < learn.epsilon:                          # ε-greedy
            a = min(acts[0] + int(uniform_ref(key_u, ctr + 1) * len(acts)), acts[-1])
        else:
            a = greedy_ref(q, row, acts)
        x0, y0, psi0, p0 = x, y, psi, p
        if env.use_model:                                                    # planner: (3.23)–(3.25)
            x, y, psi, p = model_step_ref(x, y, psi, p, a, env.sub, env.counts, uniform_ref(key_u, ctr + 2),
                                          env.kind)
            phi_end = 0.0
        else:                                                                # real UAV: (3.5)
            i = int(uniform_ref(key_u, ctr + 2) * env.n_bank)
            s = m.speed_mean + m.speed_sd * normal_ref(key_n, ctr)
            eta = (0.0, 0.0, 0.0)
            if disturbed:
                eta = (m.eta_x_mean + m.eta_sd * normal_ref(key_n, ctr + 1),
                       m.eta_y_mean + m.eta_sd * normal_ref(key_n, ctr + 2),
                       m.eta_psi_mean + m.eta_sd * normal_ref(key_n, ctr + 3))
            x, y, psi = step_ref(x, y, psi, s, eta, p, a, i, env.table)
            phi_end = float(env.end_roll[p, a, i])
            p = p + a - 1
        n_fly += 1
        samples.append((x0, y0, psi0, p0, a, x, y, psi, phi_end))
        n1, n2, n3 = relative_ref(x, y, psi, leader[k + 1, 0], leader[k + 1, 1], leader[k + 1, 2])
        cost = g_ref(n1, n2, n3, learn.cost.b1, learn.cost.b2, learn.cost.beta)   # (3.7)
        total += cost
        out["stats"] = (n_up, n_fly, total)
        leaving = learning and (abs(n1) > X_HALF or abs(n2) > X_HALF)       # the perimeter rule
        if leaving and not learn.exit_update and not fly_on:
            break
        row2 = row_of(n1, n2, n3, p, int(leader[k + 1, 3]), int(leader[k + 1, 4]))
        acts2 = valid_actions(p)
        yield                                                                # end of tick k
        if learning and not (leaving and not learn.exit_update):
            min_next = min(float(q[row2 + b]) for b in acts2)
            trace = peng_update_ref(q, row, a, acts, cost, min_next, trace, learn.gamma, learn.lam, learn.alpha,
                                    learn.trace_len)
            n_up += 1
            out["stats"] = (n_up, n_fly, total)
        if leaving:
            if not fly_on:
                break
            learning = False                                                 # flies on, learning no more
        row, acts = row2, acts2


def follower_episode_ref(q: np.ndarray, f: int, key_u: int, key_n: int, leader: np.ndarray, env: EnvRef,
                         learn: LearnRef) -> tuple[tuple[int, int, float], list[tuple]]:
    """Follower ``f``'s whole episode against ``leader``, updating the flat table ``q`` in place.

    Returns the stats (updates made, steps flown, summed cost) and the samples
    (x, y, ψ, p, a, x', y', ψ', φ') of the steps flown.
    """
    out: dict = {}
    for _ in follower_ticks_ref(q, f, key_u, key_n, leader, env, learn, out):
        pass
    return out["stats"], out["samples"]


def follower_episodes_ref(q: np.ndarray, f0: int, f1: int, key_u: int, key_n: int, leader: np.ndarray,
                          env: EnvRef, learn: LearnRef, n_rec: int = 0,
                          width: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Followers f0..f1−1 on one table; returns (stats, record) shaped like the kernel's.

    Followers go in groups f0.., f0 + width.., one group after the other; within a group they
    take turns tick by tick, in order (the lockstep of swarm.lockstep). ``record`` is
    (n_rec, steps, 9) as the kernel fills a zeroed array: x is NaN at steps not flown.
    """
    stats = np.zeros((f1 - f0, 3))
    record = np.zeros((n_rec, learn.steps, 9))
    record[:, :, 0] = np.nan
    for g0 in range(f0, f1, width):
        group = range(g0, min(g0 + width, f1))
        outs = [{} for _ in group]
        ticks = [follower_ticks_ref(q, f, key_u, key_n, leader, env, learn, o, learn.fly_out and f - f0 < n_rec)
                 for f, o in zip(group, outs, strict=True)]
        while ticks:
            ticks = [t for t in ticks if next(t, StopIteration) is not StopIteration]
        for f, o in zip(group, outs, strict=True):
            stats[f - f0] = o["stats"]
            if f - f0 < n_rec:
                for k, r in enumerate(o["samples"]):
                    record[f - f0, k] = r
    return stats, record


# --- model learning ----------------------------------------------------------------


def learn_model_ref(sub: np.ndarray, counts: np.ndarray, samples: np.ndarray, kind: int) -> None:
    """(3.19)–(3.22): fold samples (x, y, ψ, p, a, x', y', ψ', φ') into the sub-models, in order."""
    K = sub.shape[3]
    for smp in samples:
        x, y, psi, p, a, x2, y2, psi2, phi2 = (float(v) for v in smp)
        if math.isnan(x):
            continue
        p, a, j = int(p), int(a), sector_ref(psi)
        rot = np.array([[math.cos(psi), math.sin(psi)], [-math.sin(psi), math.cos(psi)]])
        xm, ym = rot @ np.array([x2 - x, y2 - y])                  # (3.19)
        xi = np.array([xm, ym, wrap_angle_ref(psi2 - psi), phi2])  # (3.20), (3.21)
        n = int(counts[p, a, j])
        if kind == 0:
            # (3.22): Ξ_k = 2^−(k−1) (ξ_1 + Σ_{h=2..k} 2^(h−2) ξ_h), i.e. Ξ_1 = ξ_1, Ξ_k = (Ξ_{k−1} + ξ_k)/2
            sub[p, a, j, 0] = xi if n == 0 else 0.5 * (sub[p, a, j, 0] + xi)
        else:
            sub[p, a, j, n % K] = xi                               # ring of the most recent K
        counts[p, a, j] = n + 1
