"""Γ when the leader's broadcast is lost or late (issue 5, Experiment III, in process).

The thesis assumes the follower always has the leader's state and command of the current
tick (§3.2.1, §4.4). Here the broadcast of tick j reaches the follower at tick j + L (a fixed
latency of L ticks), unless it is lost (Bernoulli, probability ``loss``). At tick k the
follower builds z from the newest broadcast it has, from tick j ≤ k − L, and

- ``hold``: uses it as it is, stale by k − j ticks;
- ``dead-reckon``: flies it forward k − j steps with the nominal model (mean airspeed, the
  bank's mean roll response, no noise), the leader holding the command it announced for the
  first step and then holding its roll.

The cost is always that of the true state. Loss draws are seeded and common to every policy
and strategy (common random numbers), so comparisons are paired.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from swarm.cost import g as cost_g
from swarm.grid import pos_index, psi_index
from swarm.kinematics import fly
from swarm.params import SEED_MAX
from swarm.policy import check_policy
from swarm.staleness import HOLD, STRATEGIES, dead_reckon, nominal_rows
from swarm.state import absolute, relative

from .gamma import Evaluator


@nb.njit(cache=True)
def _estimate(lx, ly, lpsi, lq, lc, t, j, k, strategy, mean_rows, g, s_mean):
    """The follower's picture of the leader at tick k from the broadcast of tick j."""
    x, y, psi, q, c = lx[t, j], ly[t, j], lpsi[t, j], lq[t, j], lc[t, j]
    if strategy == HOLD or j == k:
        return x, y, psi, q, c
    return dead_reckon(x, y, psi, q, c, k - j, mean_rows, g, s_mean)


@nb.njit(cache=True, parallel=True)
def fly_lossy(policy, received, latency, strategy, mean_rows, z0, roll0, speed, bank_idx, eta, lx, ly, lpsi, lq, lc,
              tan_int, g, s_mean, s_sd, eta_mean, eta_sd, b1, b2, beta, out_staleness):
    """Υ_n of every trajectory with the lossy, late leader link; fills the mean staleness per trajectory."""
    n, steps = speed.shape
    out = np.empty(n)
    for t in nb.prange(n):
        x, y, psi = absolute(z0[t, 0], z0[t, 1], z0[t, 2], lx[t, 0], ly[t, 0], lpsi[t, 0])
        p = roll0[t]
        last = 0  # the start is known exactly
        total = 0.0
        stale = 0.0
        for k in range(steps):
            j_new = k - latency
            if j_new >= 0 and received[t, j_new]:
                last = j_new if j_new > last else last
            ex, ey, epsi, eq, ec = _estimate(lx, ly, lpsi, lq, lc, t, last, k, strategy, mean_rows, g, s_mean)
            stale += k - last
            z1, z2, z3 = relative(x, y, psi, ex, ey, epsi)
            a = policy[pos_index(z1), pos_index(z2), psi_index(z3), p, eq, ec]
            s = s_mean + s_sd * speed[t, k]
            x, y, psi = fly(x, y, psi, s, eta_mean[0] + eta_sd * eta[t, k, 0], eta_mean[1] + eta_sd * eta[t, k, 1],
                            eta_mean[2] + eta_sd * eta[t, k, 2], tan_int[p, a, bank_idx[t, k]], g)
            p = p + a - 1
            n1, n2, n3 = relative(x, y, psi, lx[t, k + 1], ly[t, k + 1], lpsi[t, k + 1])
            total += cost_g(n1, n2, n3, b1, b2, beta)
        out[t] = total / steps
        out_staleness[t] = stale / steps
    return out


MAX_LATENCY = 1000
"""Longest latency of a lossy link [ticks]."""


@dataclass
class LossyLink:
    loss: float = 0.0
    latency: int = 0
    strategy: str = "hold"
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss!r}")
        if not (isinstance(self.latency, int) and 0 <= self.latency <= MAX_LATENCY):
            raise ValueError(f"latency must be an int number of ticks in 0..{MAX_LATENCY}, got {self.latency!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed <= SEED_MAX):
            raise ValueError(f"seed must be an int in 0..{SEED_MAX}, got {self.seed!r}")
        if self.strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {self.strategy!r}")


def received_mask(n: int, steps: int, loss: float, seed: int) -> np.ndarray:
    """Which broadcasts arrive: common to every policy and strategy for a (loss, seed)."""
    u = np.random.default_rng(np.random.SeedSequence([seed, 0x1055])).random((n, steps + 1))
    return u >= loss


def gamma_lossy(ev: Evaluator, policy: np.ndarray, link: LossyLink) -> tuple[np.ndarray, np.ndarray]:
    """Γ(F) and the per-trajectory mean staleness [ticks] under ``link``."""
    check_policy(policy)
    es, lt, m, c = ev.evalset, ev.leader, ev.model, ev.cost
    rec = received_mask(es.n, es.steps, link.loss, link.seed)
    mean_rows = nominal_rows(ev.bank.tan_integral)
    stale = np.empty(es.n)
    eta_mean = np.array([m.eta_x_mean, m.eta_y_mean, m.eta_psi_mean])
    gam = fly_lossy(policy, rec, link.latency, STRATEGIES[link.strategy], mean_rows, es.follower_z0,
                    es.follower_roll0.astype(np.int64), es.follower_speed, es.follower_bank.astype(np.int64),
                    es.follower_eta, lt.x, lt.y, lt.psi, lt.q, lt.c, ev.bank.tan_integral, m.g, m.speed_mean,
                    m.speed_sd, eta_mean, m.eta_sd, c.b1, c.b2, c.beta, stale)
    return gam, stale


def fly_lossy_ref(ev: Evaluator, policy: np.ndarray, link: LossyLink, t: int) -> tuple[float, float]:
    """Plain-Python reference of :func:`fly_lossy` for trajectory t: (Υ_t, mean staleness)."""
    import math

    from swarm.cost import g_ref
    from swarm.grid import pos_index_ref, psi_index_ref
    from swarm.kinematics import fly_ref
    from swarm.staleness import dead_reckon_ref
    from swarm.state import relative_ref

    es, lt, m, c = ev.evalset, ev.leader, ev.model, ev.cost
    rec = received_mask(es.n, es.steps, link.loss, link.seed)
    rows = nominal_rows(ev.bank.tan_integral)
    z1, z2, z3 = es.follower_z0[t]
    cl, sl = math.cos(lt.psi[t, 0]), math.sin(lt.psi[t, 0])
    x, y, psi = lt.x[t, 0] + cl * z1 - sl * z2, lt.y[t, 0] + sl * z1 + cl * z2, lt.psi[t, 0] + z3
    p, last, total, stale = int(es.follower_roll0[t]), 0, 0.0, 0.0
    for k in range(es.steps):
        j = k - link.latency
        if j >= 0 and rec[t, j]:
            last = max(last, j)
        est = (lt.x[t, last], lt.y[t, last], lt.psi[t, last], int(lt.q[t, last]), int(lt.c[t, last]))
        if link.strategy == "dead-reckon" and last < k:
            est = dead_reckon_ref(*est, k - last, rows, m.g, m.speed_mean)
        stale += k - last
        e1, e2, e3 = relative_ref(x, y, psi, est[0], est[1], est[2])
        a = int(policy[pos_index_ref(e1), pos_index_ref(e2), psi_index_ref(e3), p, est[3], est[4]])
        eta = es.follower_eta[t, k]
        x, y, psi = fly_ref(x, y, psi, m.speed_mean + m.speed_sd * es.follower_speed[t, k],
                            m.eta_x_mean + m.eta_sd * eta[0], m.eta_y_mean + m.eta_sd * eta[1],
                            m.eta_psi_mean + m.eta_sd * eta[2], ev.bank.tan_integral[p, a, es.follower_bank[t, k]], m.g)
        p += a - 1
        n1, n2, n3 = relative_ref(x, y, psi, lt.x[t, k + 1], lt.y[t, k + 1], lt.psi[t, k + 1])
        total += g_ref(n1, n2, n3, c.b1, c.b2, c.beta)
    return total / es.steps, stale / es.steps
