"""Peng's Q(λ) with a five-step trace and the variable learning rate (3.12)–(3.18).

With costs, min replaces max. For a step z_k →(r_k) z_{k+1} with cost g(z_{k+1}):

    δ  = g(z_{k+1}) + γ min_r Q(z_{k+1}, r) − Q(z_k, r_k)          (3.13)
    δ' = g(z_{k+1}) + γ min_r Q(z_{k+1}, r) − min_r Q(z_k, r)       (3.15)
    every pair in the trace:  Tr ← γλ Tr,  Q ← Q + α Tr δ'          (3.14), (3.16)
    Q(z_k, r_k) ← Q(z_k, r_k) + α δ,  then Tr(z_k, r_k) += 1         (3.12)

as Algorithm 1 orders them. The trace holds the last ``L`` (= 5) visited pairs, each with
weight (γλ)^age, and it is **not** cut after an exploratory action: that is what makes
this Peng's Q(λ) rather than Watkins's. A pair visited twice appears twice, which is an
accumulating trace. Tables are flat float32 arrays of rows of 3 actions; ``lo..hi`` are
the valid actions of the row (the U(r) mask).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .intrinsics import cube

ALPHA_STATIC = 0
ALPHA_VARIABLE = 1


@nb.njit(cache=True, inline="always")
def alpha_of(delta, mode, alpha_static, rho, power, floor):
    """(3.18): α(δ) = max(min(1, (|δ|/ϱ)^p), ς) when variable, else the static α.

    For the thesis's p = 3 the power is the correctly rounded cube (:func:`swarm.intrinsics.cube`,
    a few multiplications instead of libm's ``pow``, which is one ulp off for about 0.08 % of
    arguments); other p use ``pow``. The clamps are selects, not branches.
    """
    if mode == ALPHA_STATIC:
        return alpha_static
    x = abs(delta) / rho
    if power == 3.0:
        a = cube(x)
    else:
        a = x ** power
    a = 1.0 if a > 1.0 else a
    return a if a > floor else floor


@nb.njit(cache=True, inline="always")
def row_min(q, row, lo, hi):
    """min over valid actions lo..hi of Q(row, ·), taken in the order lo, …, hi (strict <).

    Valid ranges are 0..2, 1..2 and 0..1, so the three values of the row are read and the
    minimum is selected without branches; unsigned indices spare numba's negative-index fix-up.
    """
    ur = np.uint64(row)
    v0 = q[ur]
    v1 = q[ur + np.uint64(1)]
    v2 = q[ur + np.uint64(2)]
    m = v0 if lo == 0 else v1
    m = v1 if (lo == 0) & (v1 < m) else m
    return v2 if (hi == 2) & (v2 < m) else m


@nb.njit(cache=True, inline="always")
def update(q, row, a, lo, hi, cost, min_next, trace, n_trace, gamma, lam, mode, alpha_static, rho, power,
           floor):
    """One Peng's Q(λ) step on the flat table ``q`` (in place, no locks).

    ``trace`` holds up to len(trace) flat indices, newest first; ``n_trace`` of them are
    used. Returns the new trace length after (z_k, r_k) is pushed, and writes δ into
    nothing: callers that need δ recompute it. Non-finite targets are dropped, so a NaN
    never reaches the table.
    """
    target = cost + gamma * min_next
    ia = np.uint64(row + a)
    qa = q[ia]
    delta = target - qa
    delta2 = target - row_min(q, row, lo, hi)
    if not (np.isfinite(delta) and np.isfinite(delta2)):
        return n_trace
    alpha = alpha_of(delta, mode, alpha_static, rho, power, floor)
    w = 1.0
    decay = gamma * lam
    for j in range(n_trace):
        w *= decay
        idx = np.uint64(trace[j])
        q[idx] += alpha * w * delta2
    q[ia] += alpha * delta
    cap = trace.shape[0]
    keep = n_trace if n_trace < cap else cap - 1
    for j in range(keep, 0, -1):
        trace[j] = trace[j - 1]
    trace[0] = row + a
    return keep + 1


# --- plain reference ---------------------------------------------------------------


class PengReference:
    """Algorithm 1 written out literally, with an explicit Tr(z, r) over every pair.

    The trace keeps the ``length`` most recently visited pairs (the five-step backup);
    older pairs drop out. Q is a dict {(state, action): value}; states are any hashables.
    """

    def __init__(self, gamma: float, lam: float, length: int = 5, alpha: float | None = 0.1,
                 rho: float = 120.0, power: float = 3.0, floor: float = 0.005):
        self.gamma, self.lam, self.length = gamma, lam, length
        self.alpha, self.rho, self.power, self.floor = alpha, rho, power, floor
        self.q: dict = {}
        self.visits: list = []  # (state, action) in visit order, newest last

    def value(self, z, r) -> float:
        return self.q.get((z, r), 0.0)

    def alpha_of(self, delta: float) -> float:
        if self.alpha is not None:
            return self.alpha
        return max(min(1.0, (abs(delta) / self.rho) ** self.power), self.floor)

    def step(self, z, r, actions_z, cost: float, z_next, actions_next) -> float:
        """Apply one update; returns δ (3.13)."""
        target = cost + self.gamma * min(self.value(z_next, b) for b in actions_next)
        delta = target - self.value(z, r)
        delta2 = target - min(self.value(z, b) for b in actions_z)
        alpha = self.alpha_of(delta)
        recent = self.visits[-self.length:]
        tr: dict = {}
        for age, pair in enumerate(reversed(recent), start=1):
            tr[pair] = tr.get(pair, 0.0) + (self.gamma * self.lam) ** age
        for pair, weight in tr.items():
            self.q[pair] = self.value(*pair) + alpha * weight * delta2
        self.q[(z, r)] = self.value(z, r) + alpha * delta
        self.visits.append((z, r))
        return delta
