"""Episode kernels shared by Q-flocking and Dyna-Q-flocking (Algorithms 1 and 2).

One episode: a leader picks random commands from U(r) and flies T = 30 steps; every
follower starts at a random state, acts ε-greedily on the shared table and makes Peng's
Q(λ) updates (:mod:`swarm.peng`) at every step. The leader's flight does not depend on
the followers, so it is computed first (:func:`leader_episode`); then the followers fly in
groups of ``width`` (LearnerConfig.interleave), in parallel over groups, writing into the one
shared table without locks (Hogwild). A group advances in lockstep, tick by tick, as a batch of
:mod:`swarm.lockstep` does, so that each follower's random table read is prefetched while the
others of its group take their turn; groups do not wait for each other, and each follower sees
the others' updates as they land.

The same kernels fly either the true stochastic model (the tabulated step of
:mod:`swarm.transition`) or, for the planner, the learned internal model of
(3.23)–(3.25) (:func:`model_step`; the models are :class:`swarm.trainer.InternalModel`, learned
by :func:`learn_model`).

Random numbers come from the counter-based generator of :mod:`swarm.rng`, keyed by
(seed, episode, role), so a follower's draws do not depend on threads or scheduling.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .cost import g as cost_g
from .grid import N_ACT, N_PSI, N_ROLL, N_X, X_HALF, mod_two_pi, pos_index, psi_index, roll_index, wrap_angle
from .intrinsics import prefetch
from .peng import row_min, update
from .rng import normal, uniform
from .state import absolute
from .transition import step as table_step

SECTORS = 10
"""Heading sectors of the internal model (36° each)."""
SLOTS_PER_STEP = 4
"""Counters reserved per (agent, step) in each random stream."""


@nb.njit(cache=True, inline="always")
def sector_of(psi):
    """Heading sector (0..9) of an absolute heading, 36° wide, counted from 0 rad."""
    a = mod_two_pi(psi)
    j = int(a / (2.0 * math.pi / SECTORS))
    return j if j < SECTORS else SECTORS - 1


@nb.njit(cache=True, inline="always")
def state_row(z1, z2, z3, p, q, c):
    """Flat offset of the row of 3 action values for the cell of z (public table layout)."""
    s = ((((pos_index(z1) * N_X + pos_index(z2)) * N_PSI + psi_index(z3)) * N_ROLL + p) * N_ROLL + q) * N_ACT + c
    return s * N_ACT


@nb.njit(cache=True, inline="always")
def action_range(p):
    """Valid relative actions lo..hi at roll index p (the U(r) mask)."""
    lo = 1 if p == 0 else 0
    hi = 1 if p == N_ROLL - 1 else 2
    return lo, hi


@nb.njit(cache=True, inline="always")
def greedy_action(q, row, lo, hi):
    """argmin over lo..hi, ties broken hold, −15°, +15° (swarm.grid.TIE_ORDER).

    Hold wins unless −15° (if valid) is strictly lower, and that winner unless +15° (if
    valid) is strictly lower still; the whole row is read and the choice is made by selects.
    """
    ur = np.uint64(row)
    v0 = q[ur]
    v1 = q[ur + np.uint64(1)]
    v2 = q[ur + np.uint64(2)]
    c0 = (lo == 0) & (v0 < v1)
    best = 0 if c0 else 1
    bv = v0 if c0 else v1
    return 2 if (hi == 2) & (v2 < bv) else best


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
def leader_episode(key_u, key_n, steps, use_model, disp, t_end, end_roll, s0, inv_ds, eta0, g, s_mean, s_sd,
                   n_bank, sub, counts, kind, out):
    """Fly one leader for ``steps`` steps from the origin; fills ``out`` (steps + 1, 6):
    x, y, ψ, roll index q, relative command c (held over [k, k+1)), end roll φ."""
    base = (steps + 1) * SLOTS_PER_STEP  # past every command counter k * SLOTS_PER_STEP, k <= steps
    psi = uniform(key_u, base) * 2.0 * math.pi - math.pi
    q = int(uniform(key_u, base + 1) * N_ROLL)
    x = 0.0
    y = 0.0
    for k in range(steps + 1):
        lo, hi = action_range(q)
        c = lo + int(uniform(key_u, k * SLOTS_PER_STEP) * (hi - lo + 1))
        if c > hi:
            c = hi
        out[k, 0] = x
        out[k, 1] = y
        out[k, 2] = psi
        out[k, 3] = q
        out[k, 4] = c
        if k == steps:
            break
        if use_model:
            x, y, psi, q2 = model_step(x, y, psi, q, c, sub, counts, uniform(key_u, k * SLOTS_PER_STEP + 2), kind)
            out[k + 1, 5] = 0.0
        else:
            i = int(uniform(key_u, k * SLOTS_PER_STEP + 1) * n_bank)
            s = s_mean + s_sd * normal(key_n, k * SLOTS_PER_STEP)
            x, y, psi = table_step(x, y, psi, s, 0.0, 0.0, 0.0, q, c, i, disp, t_end, s0, inv_ds, eta0, g)
            out[k + 1, 5] = end_roll[q, c, i]
            q2 = q + c - 1
        q = q2
    return out


@nb.njit(cache=True)
def draw_start(f, key_u, steps, start_lo, start_hi):
    """Follower f's start (z1, z2, z3, roll index), drawn at the counters of its unused slot k = T:
    uniform over X² when ``start_hi < 0``, else uniform over start_lo ≤ ρ ≤ start_hi (swarm.starts)."""
    base = (f * (steps + 1) + steps) * SLOTS_PER_STEP
    if start_hi < 0.0:
        z1 = uniform(key_u, base) * 2.0 * X_HALF - X_HALF
        z2 = uniform(key_u, base + 1) * 2.0 * X_HALF - X_HALF
    else:
        rr = math.sqrt(start_lo * start_lo + uniform(key_u, base) * (start_hi * start_hi - start_lo * start_lo))
        th = uniform(key_u, base + 1) * 2.0 * math.pi - math.pi
        z1 = rr * math.cos(th)
        z2 = rr * math.sin(th)
    z3 = uniform(key_u, base + 2) * 2.0 * math.pi - math.pi
    p = int(uniform(key_u, base + 3) * N_ROLL)
    if p > N_ROLL - 1:
        p = N_ROLL - 1
    return z1, z2, z3, p


@nb.njit(cache=True, inline="always")
def epsilon_greedy(qt, row, lo, hi, key_u, ctr, epsilon):
    """ε-greedy choice over the valid actions lo..hi, from the counters ctr and ctr + 1."""
    if uniform(key_u, ctr) < epsilon:
        a = lo + int(uniform(key_u, ctr + 1) * (hi - lo + 1))
        return a if a <= hi else hi
    return greedy_action(qt, row, lo, hi)


@nb.njit(cache=True, inline="always")
def step_draws(key_u, key_n, ctr, disturbed, s_mean, s_sd, eta_mean, eta_sd, n_bank):
    """The true model's draws of one step at counter ``ctr``: bank trajectory i, airspeed s, η."""
    i = int(uniform(key_u, ctr + 2) * n_bank)
    s = s_mean + s_sd * normal(key_n, ctr)
    ex = 0.0
    ey = 0.0
    ep = 0.0
    if disturbed:
        ex = eta_mean[0] + eta_sd * normal(key_n, ctr + 1)
        ey = eta_mean[1] + eta_sd * normal(key_n, ctr + 2)
        ep = eta_mean[2] + eta_sd * normal(key_n, ctr + 3)
    return i, s, ex, ey, ep


@nb.njit(cache=True, inline="always")
def true_step(x, y, psi, p, a, key_u, key_n, ctr, disturbed, disp, t_end, end_roll, s0, inv_ds, eta0, g, s_mean,
              s_sd, eta_mean, eta_sd, n_bank):
    """One step of the true stochastic model (3.5) with this step's draws: (x', y', ψ', φ' at the end)."""
    i, s, ex, ey, ep = step_draws(key_u, key_n, ctr, disturbed, s_mean, s_sd, eta_mean, eta_sd, n_bank)
    x2, y2, psi2 = table_step(x, y, psi, s, ex, ey, ep, p, a, i, disp, t_end, s0, inv_ds, eta0, g)
    return x2, y2, psi2, end_roll[p, a, i]


@nb.njit(cache=True, inline="always")
def _prefetch_disp(dflat, p, lo, hi, i, s, s0, inv_ds, n_bank, n_speed):
    """Prefetch the two speed nodes of disp[p, a, i] that table_step will read, for every valid a."""
    k = int(math.floor((s - s0) * inv_ds))
    k = 0 if k < 0 else k
    k = n_speed - 2 if k > n_speed - 2 else k
    for a in range(lo, hi + 1):
        off = (((p * N_ACT + a) * n_bank + i) * n_speed + k) * 4
        prefetch(dflat, off)
        prefetch(dflat, off + 7)


# columns of a group's per-follower state in follower_episodes
_X, _Y, _PSI, _S, _EX, _EY, _EP, _COST = range(8)            # float: pose, next step's draws, pending cost
_P, _ROW, _LO, _HI, _PROW, _PA, _PLO, _PHI, _I, _PEND, _NTR, _LRN = range(12)  # int (_LRN: still learning)
_NONE, _LEARN, _LEARN_LAST = 0, 1, 2                          # pending update of the previous step


@nb.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def follower_episodes(qt, f0, f1, key_u, key_n, steps, leader, use_model, disp, t_end, end_roll, s0, inv_ds,
                      eta0, g, s_mean, s_sd, eta_mean, eta_sd, n_bank, sub, counts, kind, b1, b2, beta, gamma, lam,
                      epsilon, mode, alpha_static, rho, power, floor, trace_len, exit_update, fly_out, start_lo,
                      start_hi, width, record, stats):
    """Followers f0..f1−1 each fly and learn one episode against ``leader`` (Hogwild on ``qt``).

    Followers go in groups of ``width`` (f0, f0 + width, …), in parallel over groups. Within a
    group they advance in lockstep, tick by tick, exactly as :func:`swarm.lockstep.tick` moves a
    batch: at tick k each follower in turn makes the TD update of its step k − 1 (with g(z_k)),
    then chooses r_k ε-greedily and flies. Between computing z_k and using it, a follower
    prefetches the table row of z_k (and, on the true model, the transition-table entries of
    its next step), so the group's random table reads overlap instead of following each other.
    ``width`` 1 is one follower after the other, the order of the first version of this kernel.

    It runs without the GIL (declared ``nogil``; numba's parallel launch releases it as well,
    a serial build without ``nogil`` would not): while a pass plans, the other threads of its
    process (a planner node's Zenoh callbacks and links) keep running (tests/test_learners.py
    checks both the declaration and that another thread runs during a pass).

    ``record`` (n_rec, steps, 9) receives (x, y, ψ, p, a, x', y', ψ', φ') of the first n_rec
    followers for model learning (NaN where a follower no longer flies). A follower stops learning
    once it leaves X² (the perimeter rule, after the update of the step that left with
    ``exit_update``); a recorded one then flies on to the episode's end when ``fly_out``, so that
    its transitions keep feeding the model, and the others stop flying. Followers start uniformly
    over X² when ``start_hi < 0``, else uniformly over start_lo ≤ ρ ≤ start_hi (swarm.starts).
    ``stats`` (f1 − f0, 3) receives per follower: updates made, steps flown, summed cost.
    """
    n_rec = record.shape[0]
    width = max(width, 1)
    n_groups = (f1 - f0 + width - 1) // width
    cl = np.cos(leader[:, 2])
    sl = np.sin(leader[:, 2])
    disturbed = eta_sd > 0.0 or eta_mean[0] != 0.0 or eta_mean[1] != 0.0 or eta_mean[2] != 0.0
    n_speed = disp.shape[3]
    dflat = disp.reshape(-1)
    roll_of = np.empty(sub.shape[:4], dtype=np.int64)  # the learned models' end-roll indices (3.25)
    for p in range(sub.shape[0]):
        for a in range(sub.shape[1]):
            for j in range(sub.shape[2]):
                for m in range(sub.shape[3]):
                    roll_of[p, a, j, m] = roll_index(sub[p, a, j, m, 3])
    n_keep = sub.shape[3]
    fly_any = fly_out and n_rec > 0  # loop-invariant: without recorded followers nobody flies on
    lq0 = int(leader[0, 3])
    lc0 = int(leader[0, 4])
    for grp in nb.prange(n_groups):
        g0 = f0 + grp * width
        n = min(width, f1 - g0)
        xs = np.empty((n, 8))
        ints = np.zeros((n, 12), dtype=np.int64)
        active = np.ones(n, dtype=np.bool_)
        traces = np.empty((n, trace_len), dtype=np.int64)
        for j in range(n):
            f = g0 + j
            z1, z2, z3, p = draw_start(f, key_u, steps, start_lo, start_hi)
            xs[j, _X], xs[j, _Y], xs[j, _PSI] = absolute(z1, z2, z3, leader[0, 0], leader[0, 1], leader[0, 2])
            row = state_row(z1, z2, z3, p, lq0, lc0)
            prefetch(qt, row)
            prefetch(qt, row + 2)  # a row may straddle two cache lines
            lo, hi = action_range(p)
            ints[j, _P], ints[j, _ROW], ints[j, _LO], ints[j, _HI] = p, row, lo, hi
            ints[j, _LRN] = 1
            if not use_model:
                i, s, ex, ey, ep = step_draws(key_u, key_n, f * (steps + 1) * SLOTS_PER_STEP, disturbed, s_mean,
                                              s_sd, eta_mean, eta_sd, n_bank)
                ints[j, _I] = i
                xs[j, _S], xs[j, _EX], xs[j, _EY], xs[j, _EP] = s, ex, ey, ep
                _prefetch_disp(dflat, p, lo, hi, i, s, s0, inv_ds, n_bank, n_speed)
            stats[f - f0, 0] = 0.0
            stats[f - f0, 1] = 0.0
            stats[f - f0, 2] = 0.0
            if f - f0 < n_rec:
                for k in range(steps):
                    record[f - f0, k, 0] = np.nan
        for k in range(steps + 1):
            k1 = min(k + 1, steps)
            lx, ly, lpsi = leader[k1, 0], leader[k1, 1], leader[k1, 2]
            lq1 = int(leader[k1, 3])
            lc1 = int(leader[k1, 4])
            c1 = cl[k1]
            s1 = sl[k1]
            for j in range(n):
                if not active[j]:
                    continue
                f = g0 + j
                row = ints[j, _ROW]
                lo = ints[j, _LO]
                hi = ints[j, _HI]
                pend = ints[j, _PEND]
                if pend != _NONE:  # the update of step k − 1, now that the row of z_k has arrived
                    ints[j, _NTR] = update(qt, ints[j, _PROW], ints[j, _PA], ints[j, _PLO], ints[j, _PHI],
                                           xs[j, _COST], row_min(qt, row, lo, hi), traces[j], ints[j, _NTR], gamma,
                                           lam, mode, alpha_static, rho, power, floor)
                    stats[f - f0, 0] += 1.0
                    if pend == _LEARN_LAST:
                        if not (fly_any and f - f0 < n_rec):
                            active[j] = False
                            continue
                        ints[j, _PEND] = _NONE  # flies on, learning no more
                if k == steps:
                    continue
                ctr = (f * (steps + 1) + k) * SLOTS_PER_STEP
                a = epsilon_greedy(qt, row, lo, hi, key_u, ctr, epsilon)
                x, y, psi = xs[j, _X], xs[j, _Y], xs[j, _PSI]
                p = ints[j, _P]
                if use_model:  # model_step, with the end-roll indices looked up once
                    sec = sector_of(psi)
                    m = 0
                    if kind == 1:
                        cnt = counts[p, a, sec]
                        if cnt > 0:
                            top = cnt if cnt < n_keep else n_keep
                            m = int(uniform(key_u, ctr + 2) * top)
                            m = top - 1 if m >= top else m
                    up, ua, us, um = np.uint64(p), np.uint64(a), np.uint64(sec), np.uint64(m)
                    xm = sub[up, ua, us, um, 0]
                    ym = sub[up, ua, us, um, 1]
                    c = math.cos(psi)
                    sn = math.sin(psi)
                    x2 = x + c * xm - sn * ym
                    y2 = y + sn * xm + c * ym
                    psi2 = wrap_angle(psi + sub[up, ua, us, um, 2])
                    p2 = roll_of[up, ua, us, um]
                    phi_end = 0.0
                else:  # true_step, with the draws made (and the table entries prefetched) a tick ago
                    i = ints[j, _I]
                    x2, y2, psi2 = table_step(x, y, psi, xs[j, _S], xs[j, _EX], xs[j, _EY], xs[j, _EP], p, a, i,
                                              disp, t_end, s0, inv_ds, eta0, g)
                    phi_end = end_roll[p, a, i]
                    p2 = p + a - 1
                stats[f - f0, 1] += 1.0
                if f - f0 < n_rec:
                    r = record[f - f0, k]
                    r[0], r[1], r[2], r[3], r[4] = x, y, psi, p, a
                    r[5], r[6], r[7], r[8] = x2, y2, psi2, phi_end
                dx = x2 - lx
                dy = y2 - ly
                n1 = c1 * dx + s1 * dy
                n2 = -s1 * dx + c1 * dy
                n3 = wrap_angle(psi2 - lpsi)
                cost = cost_g(n1, n2, n3, b1, b2, beta)
                stats[f - f0, 2] += cost
                out = abs(n1) > X_HALF or abs(n2) > X_HALF
                keep = fly_any and f - f0 < n_rec
                learning = (not fly_any) or ints[j, _LRN] == 1  # only a kept follower flies unlearning
                if out and learning and not exit_update and not keep:
                    active[j] = False
                    continue
                row2 = state_row(n1, n2, n3, p2, lq1, lc1)
                prefetch(qt, row2)
                prefetch(qt, row2 + 2)
                lo2, hi2 = action_range(p2)
                if not use_model and (keep or not out) and k + 1 < steps:
                    i, s, ex, ey, ep = step_draws(key_u, key_n, ctr + SLOTS_PER_STEP, disturbed, s_mean, s_sd,
                                                  eta_mean, eta_sd, n_bank)
                    ints[j, _I] = i
                    xs[j, _S], xs[j, _EX], xs[j, _EY], xs[j, _EP] = s, ex, ey, ep
                    _prefetch_disp(dflat, p2, lo2, hi2, i, s, s0, inv_ds, n_bank, n_speed)
                xs[j, _X], xs[j, _Y], xs[j, _PSI], xs[j, _COST] = x2, y2, psi2, cost
                ints[j, _P], ints[j, _ROW], ints[j, _LO], ints[j, _HI] = p2, row2, lo2, hi2
                ints[j, _PROW], ints[j, _PA], ints[j, _PLO], ints[j, _PHI] = row, a, lo, hi
                if not learning:
                    ints[j, _PEND] = _NONE
                elif out:  # the step that leaves X²: learned (exit_update) or not, and the last learned
                    ints[j, _PEND] = _LEARN_LAST if exit_update else _NONE
                    ints[j, _LRN] = 0
                else:
                    ints[j, _PEND] = _LEARN


@nb.njit(cache=True)
def learn_model(sub, counts, samples, kind):
    """(3.19)–(3.22): fold samples (x, y, ψ, p, a, x', y', ψ', φ') into the sub-models, in order.

    ``kind`` 0 keeps the cumulative weighted average of (3.22), Ξ_1 = ξ_1 and
    Ξ_k = (Ξ_{k−1} + ξ_k)/2; ``kind`` 1 keeps the most recent K samples (future work 2).
    Rows whose x is NaN are skipped.
    """
    K = sub.shape[3]
    for r in range(samples.shape[0]):
        smp = samples[r]
        if np.isnan(smp[0]):
            continue
        psi = smp[2]
        p = int(smp[3])
        a = int(smp[4])
        j = sector_of(psi)
        dx = smp[5] - smp[0]
        dy = smp[6] - smp[1]
        c = math.cos(psi)
        s = math.sin(psi)
        xm = c * dx + s * dy
        ym = -s * dx + c * dy
        pm = wrap_angle(smp[7] - psi)
        phm = smp[8]
        n = counts[p, a, j]
        if kind == 0:
            if n == 0:
                sub[p, a, j, 0, 0], sub[p, a, j, 0, 1], sub[p, a, j, 0, 2], sub[p, a, j, 0, 3] = xm, ym, pm, phm
            else:
                sub[p, a, j, 0, 0] = 0.5 * (sub[p, a, j, 0, 0] + xm)
                sub[p, a, j, 0, 1] = 0.5 * (sub[p, a, j, 0, 1] + ym)
                sub[p, a, j, 0, 2] = 0.5 * (sub[p, a, j, 0, 2] + pm)
                sub[p, a, j, 0, 3] = 0.5 * (sub[p, a, j, 0, 3] + phm)
        else:
            slot = n % K
            sub[p, a, j, slot, 0], sub[p, a, j, slot, 1], sub[p, a, j, slot, 2], sub[p, a, j, slot, 3] = (
                xm, ym, pm, phm)
        counts[p, a, j] = n + 1
