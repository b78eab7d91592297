"""Γ (4.1): fly a policy over the controlled set and average its costs.

Υ_n is the mean of g(z_k), k = 1..T, along trajectory n (the cost of each state the
follower reaches, from the continuous state); Γ is the set of all Υ_n and Γ_Ave their
mean. Outside X² the policy reads the nearest edge cell and the cost keeps accruing
(open point 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from numba.extending import overload

from swarm.cost import g as cost_g
from swarm.grid import pos_index, psi_index
from swarm.kinematics import fly
from swarm.params import Cost, Model
from swarm.policy import check_policy, check_q, greedy_action
from swarm.roll import RollBank, build_bank
from swarm.state import absolute, relative

from .evalset import EvalSet, LeaderTrack, leader_track, make_evalset


def action_of(table, i1, i2, i3, p, qq, c):
    """The action of cell (i1, i2, i3, p, qq, c): read from an action table (6-D), or the
    greedy one of a Q-table (7-D), with :func:`swarm.policy.greedy`'s very rule. Flying the
    Q-table itself gives Γ(greedy(Q)) exactly, without building the 20-M-cell action table
    (and checking it) for the few cells the controlled set visits."""
    if table.ndim == 7:
        return int(greedy_action(table, i1, i2, i3, p, qq, c))
    return int(table[i1, i2, i3, p, qq, c])


@overload(action_of, inline="always")
def _action_of(table, i1, i2, i3, p, qq, c):
    if table.ndim == 7:
        return lambda table, i1, i2, i3, p, qq, c: greedy_action(table, i1, i2, i3, p, qq, c)
    return lambda table, i1, i2, i3, p, qq, c: table[i1, i2, i3, p, qq, c]


@nb.njit(cache=True)
def fly_one(policy, t, z0, roll0, speed, bank_idx, eta, lx, ly, lpsi, lq, lc, tan_int, g, s_mean, s_sd,
            eta_mean, eta_sd, b1, b2, beta, trace):
    """Fly the follower of trajectory t under ``policy`` (an action table, or a Q-table flown
    greedily: :func:`action_of`); returns Υ_t. Fills ``trace`` (T+1, 4) with (x, y, ψ, roll
    index) when it has T+1 rows."""
    steps = speed.shape[1]
    x, y, psi = absolute(z0[t, 0], z0[t, 1], z0[t, 2], lx[t, 0], ly[t, 0], lpsi[t, 0])
    p = roll0[t]
    record = trace.shape[0] == steps + 1
    if record:
        trace[0, 0], trace[0, 1], trace[0, 2], trace[0, 3] = x, y, psi, p
    total = 0.0
    for k in range(steps):
        z1, z2, z3 = relative(x, y, psi, lx[t, k], ly[t, k], lpsi[t, k])
        a = action_of(policy, pos_index(z1), pos_index(z2), psi_index(z3), p, lq[t, k], lc[t, k])
        s = s_mean + s_sd * speed[t, k]
        ex = eta_mean[0] + eta_sd * eta[t, k, 0]
        ey = eta_mean[1] + eta_sd * eta[t, k, 1]
        ep = eta_mean[2] + eta_sd * eta[t, k, 2]
        x, y, psi = fly(x, y, psi, s, ex, ey, ep, tan_int[p, a, bank_idx[t, k]], g)
        p = p + a - 1
        z1, z2, z3 = relative(x, y, psi, lx[t, k + 1], ly[t, k + 1], lpsi[t, k + 1])
        total += cost_g(z1, z2, z3, b1, b2, beta)
        if record:
            trace[k + 1, 0], trace[k + 1, 1], trace[k + 1, 2], trace[k + 1, 3] = x, y, psi, p
    return total / steps


@nb.njit(cache=True, parallel=True)
def fly_all(policy, z0, roll0, speed, bank_idx, eta, lx, ly, lpsi, lq, lc, tan_int, g, s_mean, s_sd,
            eta_mean, eta_sd, b1, b2, beta):
    """Υ_n for every trajectory n, in parallel over trajectories."""
    n = z0.shape[0]
    out = np.empty(n)
    for t in nb.prange(n):
        dummy = np.empty((1, 4))
        out[t] = fly_one(policy, t, z0, roll0, speed, bank_idx, eta, lx, ly, lpsi, lq, lc, tan_int, g,
                         s_mean, s_sd, eta_mean, eta_sd, b1, b2, beta, dummy)
    return out


@dataclass
class Evaluator:
    """Everything needed to compute Γ for one model on one controlled set, built once."""

    model: Model
    cost: Cost
    evalset: EvalSet
    bank: RollBank
    leader: LeaderTrack

    @classmethod
    def build(cls, model: Model, cost: Cost | None = None, evalset: EvalSet | None = None,
              bank: RollBank | None = None) -> Evaluator:
        cost = cost or Cost()
        evalset = evalset or make_evalset()
        bank = bank or build_bank(model)
        if bank.substeps != model.substeps:
            raise ValueError("bank was built for a different number of sub-steps")
        return cls(model, cost, evalset, bank, leader_track(evalset, model, bank))

    def _args(self):
        m, es, lt, c = self.model, self.evalset, self.leader, self.cost
        follower_bank = es.follower_bank.astype(np.int64)
        if follower_bank.max() >= self.bank.trajectories:
            raise ValueError("evaluation set refers to more bank trajectories than the bank holds")
        eta_mean = np.array([m.eta_x_mean, m.eta_y_mean, m.eta_psi_mean])
        return (es.follower_z0, es.follower_roll0.astype(np.int64), es.follower_speed, follower_bank,
                es.follower_eta, lt.x, lt.y, lt.psi, lt.q, lt.c, self.bank.tan_integral, m.g,
                m.speed_mean, m.speed_sd, eta_mean, m.eta_sd, c.b1, c.b2, c.beta)

    def gamma(self, policy: np.ndarray) -> np.ndarray:
        """Γ(F): the 1000 values Υ_n for the action table ``policy``."""
        check_policy(policy)
        return fly_all(policy, *self._args())

    def gamma_q(self, q: np.ndarray) -> np.ndarray:
        """Γ of the greedy policy of the Q-table ``q``: exactly ``gamma(greedy(q))``, but only
        the cells the controlled set visits are ever read: no action table is built or checked
        (docs/benchmarks.md: 24.5 ms against 33.6 ms for greedy + check + Γ)."""
        check_q(q)
        return fly_all(q, *self._args())

    def trace(self, policy: np.ndarray, t: int) -> tuple[np.ndarray, float]:
        """The follower's (x, y, ψ, roll index) along trajectory t, and its Υ_t."""
        check_policy(policy)
        if not 0 <= t < self.evalset.n:
            raise ValueError(f"trajectory index must be in [0, {self.evalset.n}), got {t}")
        tr = np.empty((self.evalset.steps + 1, 4))
        ups = fly_one(policy, t, *self._args(), tr)
        return tr, ups


def summary(gamma: np.ndarray) -> dict[str, float]:
    """Γ_Ave (4.1) and σ (sample standard deviation, ddof = 1) of Γ."""
    return {"gamma_ave": float(np.mean(gamma)), "sigma": float(np.std(gamma, ddof=1)), "n": int(gamma.size)}


def fly_one_ref(policy: np.ndarray, ev: Evaluator, t: int) -> float:
    """Plain-Python reference of :func:`fly_one` for trajectory t (slow; for tests)."""
    from swarm.cost import g_ref
    from swarm.grid import pos_index_ref, psi_index_ref
    from swarm.kinematics import fly_ref
    from swarm.state import relative_ref

    m, es, lt, c = ev.model, ev.evalset, ev.leader, ev.cost
    z1, z2, z3 = es.follower_z0[t]
    cl, sl = math.cos(lt.psi[t, 0]), math.sin(lt.psi[t, 0])
    x, y, psi = lt.x[t, 0] + cl * z1 - sl * z2, lt.y[t, 0] + sl * z1 + cl * z2, lt.psi[t, 0] + z3
    p = int(es.follower_roll0[t])
    total = 0.0
    for k in range(es.steps):
        z1, z2, z3 = relative_ref(x, y, psi, lt.x[t, k], lt.y[t, k], lt.psi[t, k])
        a = int(policy[pos_index_ref(z1), pos_index_ref(z2), psi_index_ref(z3), p, lt.q[t, k], lt.c[t, k]])
        eta = es.follower_eta[t, k]
        x, y, psi = fly_ref(x, y, psi, m.speed_mean + m.speed_sd * es.follower_speed[t, k],
                            m.eta_x_mean + m.eta_sd * eta[0], m.eta_y_mean + m.eta_sd * eta[1],
                            m.eta_psi_mean + m.eta_sd * eta[2],
                            ev.bank.tan_integral[p, a, es.follower_bank[t, k]], m.g)
        p += a - 1
        z1, z2, z3 = relative_ref(x, y, psi, lt.x[t, k + 1], lt.y[t, k + 1], lt.psi[t, k + 1])
        total += g_ref(z1, z2, z3, c.b1, c.b2, c.beta)
    return total / es.steps
