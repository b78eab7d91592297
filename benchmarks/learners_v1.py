"""The learner kernel as it was before the interleaved version (commit ccd3e47), frozen as the
benchmark's same-run baseline: one follower after the other, libm ``fmod`` in the angle
wraps and ``pow`` in (3.18), no prefetch. Only the benchmark and a test use it.

``follower_episodes`` here takes the same arguments as :func:`swarm.episode.follower_episodes`
without ``width``; with one thread its results equal the new kernel's with ``width`` 1.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from swarm.cost import g as cost_g
from swarm.episode import SECTORS, SLOTS_PER_STEP, draw_start
from swarm.grid import N_ACT, N_PSI, N_ROLL, N_X, PSI_STEP, X_HALF, pos_index, roll_index
from swarm.rng import normal, uniform

ALPHA_STATIC = 0


@nb.njit(cache=True)
def wrap_angle(a):
    """Wrap an angle to [−π, π) (open point 3)."""
    r = (a + math.pi) % (2.0 * math.pi) - math.pi
    return r - 2.0 * math.pi if r >= math.pi else r


@nb.njit(cache=True)
def psi_index(z3):
    """Index of z3 on Ψ after wrapping; Ψ[j] = 15°·j, so −15° is index 23."""
    j = int(math.floor(wrap_angle(z3) / PSI_STEP + 0.5))
    return j % N_PSI


@nb.njit(cache=True)
def absolute(z1, z2, z3, xl, yl, psil):
    """Inverse of :func:`relative`: the follower's (x, y, ψ) from z and the leader's pose."""
    c = math.cos(psil)
    s = math.sin(psil)
    return xl + c * z1 - s * z2, yl + s * z1 + c * z2, wrap_angle(psil + z3)


@nb.njit(cache=True)
def alpha_of(delta, mode, alpha_static, rho, power, floor):
    """(3.18): α(δ) = max(min(1, (|δ|/ϱ)^p), ς) when variable, else the static α."""
    if mode == ALPHA_STATIC:
        return alpha_static
    a = (abs(delta) / rho) ** power
    if a > 1.0:
        a = 1.0
    return a if a > floor else floor


@nb.njit(cache=True)
def row_min(q, row, lo, hi):
    """min over valid actions lo..hi of Q(row, ·)."""
    m = q[row + lo]
    for a in range(lo + 1, hi + 1):
        v = q[row + a]
        if v < m:
            m = v
    return m


@nb.njit(cache=True)
def update(q, row, a, lo, hi, cost, min_next, trace, n_trace, gamma, lam, mode, alpha_static, rho, power,
           floor):
    """One Peng's Q(λ) step on the flat table ``q`` (in place, no locks).

    ``trace`` holds up to len(trace) flat indices, newest first; ``n_trace`` of them are
    used. Returns the new trace length after (z_k, r_k) is pushed, and writes δ into
    nothing: callers that need δ recompute it. Non-finite targets are dropped, so a NaN
    never reaches the table.
    """
    target = cost + gamma * min_next
    qa = q[row + a]
    delta = target - qa
    delta2 = target - row_min(q, row, lo, hi)
    if not (np.isfinite(delta) and np.isfinite(delta2)):
        return n_trace
    alpha = alpha_of(delta, mode, alpha_static, rho, power, floor)
    w = 1.0
    decay = gamma * lam
    for j in range(n_trace):
        w *= decay
        idx = trace[j]
        q[idx] += alpha * w * delta2
    q[row + a] += alpha * delta
    cap = trace.shape[0]
    keep = n_trace if n_trace < cap else cap - 1
    for j in range(keep, 0, -1):
        trace[j] = trace[j - 1]
    trace[0] = row + a
    return keep + 1


@nb.njit(cache=True)
def step(x, y, psi, s, eta_x, eta_y, eta_psi, p, a, i, disp, t_end, s0, inv_ds, eta0, g):
    """One step of (3.5) from the table: returns (x', y', ψ')."""
    u = (s - s0) * inv_ds
    k = int(math.floor(u))
    if k < 0:
        k = 0
    elif k > disp.shape[3] - 2:
        k = disp.shape[3] - 2
    f = u - k
    de = eta_psi - eta0
    r0 = disp[p, a, i, k]
    r1 = disp[p, a, i, k + 1]
    dx = r0[0] + f * (r1[0] - r0[0]) + de * (r0[2] + f * (r1[2] - r0[2]))
    dy = r0[1] + f * (r1[1] - r0[1]) + de * (r0[3] + f * (r1[3] - r0[3]))
    c = math.cos(psi)
    sn = math.sin(psi)
    return (x + c * dx - sn * dy + eta_x, y + sn * dx + c * dy + eta_y,
            wrap_angle(psi - g / s * t_end[p, a, i] + eta_psi))


@nb.njit(cache=True)
def sector_of(psi):
    """Heading sector (0..9) of an absolute heading, 36° wide, counted from 0 rad."""
    a = psi % (2.0 * math.pi)
    j = int(a / (2.0 * math.pi / SECTORS))
    return j if j < SECTORS else SECTORS - 1


@nb.njit(cache=True)
def state_row(z1, z2, z3, p, q, c):
    """Flat offset of the row of 3 action values for the cell of z (public table layout)."""
    s = ((((pos_index(z1) * N_X + pos_index(z2)) * N_PSI + psi_index(z3)) * N_ROLL + p) * N_ROLL + q) * N_ACT + c
    return s * N_ACT


@nb.njit(cache=True)
def action_range(p):
    """Valid relative actions lo..hi at roll index p (the U(r) mask)."""
    lo = 1 if p == 0 else 0
    hi = 1 if p == N_ROLL - 1 else 2
    return lo, hi


@nb.njit(cache=True)
def greedy_action(q, row, lo, hi):
    """argmin over lo..hi, ties broken hold, −15°, +15° (swarm.grid.TIE_ORDER)."""
    best = 1
    bv = q[row + 1]
    for a in (0, 2):
        if a < lo or a > hi:
            continue
        v = q[row + a]
        if v < bv:
            bv = v
            best = a
    return best


@nb.njit(cache=True)
def model_step(x, y, psi, p, a, sub, counts, slot_u, kind):
    """(3.23)–(3.25): successor from the learned sub-model of (p, a, heading sector)."""
    j = sector_of(psi)
    n = counts[p, a, j]
    slot = 0
    if kind == 1 and n > 0:
        m = n if n < sub.shape[3] else sub.shape[3]
        slot = int(slot_u * m)
        if slot >= m:
            slot = m - 1
    xm = sub[p, a, j, slot, 0]
    ym = sub[p, a, j, slot, 1]
    c = math.cos(psi)
    s = math.sin(psi)
    return x + c * xm - s * ym, y + s * xm + c * ym, wrap_angle(psi + sub[p, a, j, slot, 2]), roll_index(
        sub[p, a, j, slot, 3])


@nb.njit(cache=True)
def epsilon_greedy(qt, row, lo, hi, key_u, ctr, epsilon):
    """ε-greedy choice over the valid actions lo..hi, from the counters ctr and ctr + 1."""
    if uniform(key_u, ctr) < epsilon:
        a = lo + int(uniform(key_u, ctr + 1) * (hi - lo + 1))
        return a if a <= hi else hi
    return greedy_action(qt, row, lo, hi)


@nb.njit(cache=True)
def true_step(x, y, psi, p, a, key_u, key_n, ctr, disturbed, disp, t_end, end_roll, s0, inv_ds, eta0, g, s_mean,
              s_sd, eta_mean, eta_sd, n_bank):
    """One step of the true stochastic model (3.5) with this step's draws: (x', y', ψ', φ' at the end)."""
    i = int(uniform(key_u, ctr + 2) * n_bank)
    s = s_mean + s_sd * normal(key_n, ctr)
    ex = 0.0
    ey = 0.0
    ep = 0.0
    if disturbed:
        ex = eta_mean[0] + eta_sd * normal(key_n, ctr + 1)
        ey = eta_mean[1] + eta_sd * normal(key_n, ctr + 2)
        ep = eta_mean[2] + eta_sd * normal(key_n, ctr + 3)
    x2, y2, psi2 = step(x, y, psi, s, ex, ey, ep, p, a, i, disp, t_end, s0, inv_ds, eta0, g)
    return x2, y2, psi2, end_roll[p, a, i]


@nb.njit(cache=True, parallel=True)
def follower_episodes(qt, f0, f1, key_u, key_n, steps, leader, use_model, disp, t_end, end_roll, s0, inv_ds,
                      eta0, g, s_mean, s_sd, eta_mean, eta_sd, n_bank, sub, counts, kind, b1, b2, beta, gamma, lam,
                      epsilon, mode, alpha_static, rho, power, floor, trace_len, exit_update, start_lo, start_hi,
                      record, stats):
    """Followers f0..f1−1 each fly and learn one episode against ``leader`` (Hogwild on ``qt``).

    ``record`` (n_rec, steps, 9) receives (x, y, ψ, p, a, x', y', ψ', φ') of the first n_rec
    followers for model learning (NaN where a follower no longer flies). Followers start uniformly
    over X² when ``start_hi < 0``, else uniformly over start_lo ≤ ρ ≤ start_hi (swarm.starts).
    ``stats`` (f1 − f0, 3)
    receives per follower: updates made, steps flown, summed cost.
    """
    n_rec = record.shape[0]
    lq = leader[:, 3]
    lc = leader[:, 4]
    cl = np.cos(leader[:, 2])
    sl = np.sin(leader[:, 2])
    disturbed = eta_sd > 0.0 or eta_mean[0] != 0.0 or eta_mean[1] != 0.0 or eta_mean[2] != 0.0
    for f in nb.prange(f0, f1):
        trace = np.empty(trace_len, dtype=np.int64)
        n_tr = 0
        z1, z2, z3, p = draw_start(f, key_u, steps, start_lo, start_hi)
        x, y, psi = absolute(z1, z2, z3, leader[0, 0], leader[0, 1], leader[0, 2])
        n_up = 0
        n_fly = 0
        total = 0.0
        if f - f0 < n_rec:
            for k in range(steps):
                record[f - f0, k, 0] = np.nan
        row = state_row(z1, z2, z3, p, int(lq[0]), int(lc[0]))
        lo, hi = action_range(p)
        for k in range(steps):
            ctr = (f * (steps + 1) + k) * SLOTS_PER_STEP
            a = epsilon_greedy(qt, row, lo, hi, key_u, ctr, epsilon)
            x0, y0, psi0, p0 = x, y, psi, p
            if use_model:
                x, y, psi, p = model_step(x, y, psi, p, a, sub, counts, uniform(key_u, ctr + 2), kind)
                phi_end = 0.0
            else:
                x, y, psi, phi_end = true_step(x, y, psi, p, a, key_u, key_n, ctr, disturbed, disp, t_end, end_roll,
                                               s0, inv_ds, eta0, g, s_mean, s_sd, eta_mean, eta_sd, n_bank)
                p = p + a - 1
            n_fly += 1
            if f - f0 < n_rec:
                r = record[f - f0, k]
                r[0], r[1], r[2], r[3], r[4] = x0, y0, psi0, p0, a
                r[5], r[6], r[7], r[8] = x, y, psi, phi_end
            dx = x - leader[k + 1, 0]
            dy = y - leader[k + 1, 1]
            n1 = cl[k + 1] * dx + sl[k + 1] * dy
            n2 = -sl[k + 1] * dx + cl[k + 1] * dy
            n3 = wrap_angle(psi - leader[k + 1, 2])
            cost = cost_g(n1, n2, n3, b1, b2, beta)
            total += cost
            out = abs(n1) > X_HALF or abs(n2) > X_HALF
            if out and not exit_update:
                break
            row2 = state_row(n1, n2, n3, p, int(lq[k + 1]), int(lc[k + 1]))
            lo2, hi2 = action_range(p)
            n_tr = update(qt, row, a, lo, hi, cost, row_min(qt, row2, lo2, hi2), trace, n_tr, gamma, lam, mode,
                          alpha_static, rho, power, floor)
            n_up += 1
            if out:
                break
            row = row2
            lo = lo2
            hi = hi2
        stats[f - f0, 0] = n_up
        stats[f - f0, 1] = n_fly
        stats[f - f0, 2] = total
