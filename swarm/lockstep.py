"""One tick for a batch of followers: the step form of :func:`swarm.episode.follower_episodes`.

The emulator's follower nodes cannot run a whole episode at once: they learn tick by tick
from the leader's broadcasts (open point 2). At tick k a follower receives the leader's
state and the command r_l,k it holds over [k, k+1), builds z_k, makes the TD update of its
previous step with g(z_k), chooses r_f,k ε-greedily and flies one step. With the same
leader, the same random counters and one follower, ``steps + 1`` calls of :func:`tick`
make exactly the updates that :func:`swarm.episode.follower_episodes` makes in one call
(tested); with several followers only the order in which their updates land differs.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .cost import g as cost_g
from .episode import SLOTS_PER_STEP, action_range, draw_start, epsilon_greedy, state_row, true_step
from .grid import X_HALF, wrap_angle
from .peng import row_min, update
from .state import absolute

# columns of the per-follower integer state (ACTIVE: flies; LEARNS: still learns this episode)
P, ACTIVE, HAS_PREV, PREV_ROW, PREV_A, PREV_LO, PREV_HI, N_TR, LEARNS = range(9)
N_INT = 9


@nb.njit(cache=True)
def start(ids, key_u, steps, lx, ly, lpsi, start_lo, start_hi, xs, ints):
    """Draw every follower's start (as follower_episodes does) relative to the leader's pose."""
    for j in range(ids.shape[0]):
        z1, z2, z3, p = draw_start(ids[j], key_u, steps, start_lo, start_hi)
        xs[j, 0], xs[j, 1], xs[j, 2] = absolute(z1, z2, z3, lx, ly, lpsi)
        ints[j, P] = p
        ints[j, ACTIVE] = 1
        ints[j, LEARNS] = 1
        ints[j, HAS_PREV] = 0
        ints[j, N_TR] = 0


@nb.njit(cache=True)
def tick(qt, ids, key_u, key_n, k, steps, lx, ly, lpsi, lq, lc, xs, ints, traces, disp, t_end, end_roll, s0,
         inv_ds, eta0, g, s_mean, s_sd, eta_mean, eta_sd, n_bank, b1, b2, beta, gamma, lam, epsilon, mode,
         alpha_static, rho, power, floor, exit_update, fly_out, out_z, out_tr):
    """Advance every follower of the batch by one tick against the leader's broadcast.

    ``xs`` (n, 3) holds x, y, ψ; ``ints`` (n, 8) the columns named above; ``traces`` (n, L).
    Fills ``out_z`` (n, 5): z1, z2, z3, g(z), learned (1/0) and ``out_tr`` (n, 9): the
    transition (x, y, ψ, p, a, x', y', ψ', φ') flown this tick (NaN x when none).
    A follower stops learning once it leaves X²; with ``fly_out`` it flies on to the episode's
    end (its transitions still feed the planner's model), else it stops flying there.
    Returns the number of TD updates made.
    """
    n_up = 0
    cl = math.cos(lpsi)
    sl = math.sin(lpsi)
    disturbed = eta_sd > 0.0 or eta_mean[0] != 0.0 or eta_mean[1] != 0.0 or eta_mean[2] != 0.0
    for j in range(ids.shape[0]):
        out_tr[j, 0] = np.nan
        out_z[j, 4] = 0.0
        if ints[j, ACTIVE] == 0:
            out_z[j, 0] = np.nan
            continue
        f = ids[j]
        x, y, psi = xs[j, 0], xs[j, 1], xs[j, 2]
        p = ints[j, P]
        dx = x - lx
        dy = y - ly
        z1 = cl * dx + sl * dy
        z2 = -sl * dx + cl * dy
        z3 = wrap_angle(psi - lpsi)
        row = state_row(z1, z2, z3, p, lq, lc)
        lo, hi = action_range(p)
        cost = cost_g(z1, z2, z3, b1, b2, beta)
        out_z[j, 0], out_z[j, 1], out_z[j, 2], out_z[j, 3] = z1, z2, z3, cost
        if ints[j, HAS_PREV] == 1 and ints[j, LEARNS] == 1:
            outside = abs(z1) > X_HALF or abs(z2) > X_HALF
            if not outside or exit_update:
                ints[j, N_TR] = update(qt, ints[j, PREV_ROW], ints[j, PREV_A], ints[j, PREV_LO], ints[j, PREV_HI],
                                       cost, row_min(qt, row, lo, hi), traces[j], ints[j, N_TR], gamma, lam, mode,
                                       alpha_static, rho, power, floor)
                n_up += 1
                out_z[j, 4] = 1.0
            if outside:  # the perimeter rule: no more learning this episode
                ints[j, LEARNS] = 0
                if not fly_out:
                    ints[j, ACTIVE] = 0
                    continue
        if k >= steps:
            ints[j, HAS_PREV] = 0
            continue
        ctr = (f * (steps + 1) + k) * SLOTS_PER_STEP
        a = epsilon_greedy(qt, row, lo, hi, key_u, ctr, epsilon)
        x2, y2, psi2, phi_end = true_step(x, y, psi, p, a, key_u, key_n, ctr, disturbed, disp, t_end, end_roll, s0,
                                          inv_ds, eta0, g, s_mean, s_sd, eta_mean, eta_sd, n_bank)
        r = out_tr[j]
        r[0], r[1], r[2], r[3], r[4] = x, y, psi, p, a
        r[5], r[6], r[7], r[8] = x2, y2, psi2, phi_end
        xs[j, 0], xs[j, 1], xs[j, 2] = x2, y2, psi2
        ints[j, P] = p + a - 1
        ints[j, HAS_PREV] = 1
        ints[j, PREV_ROW] = row
        ints[j, PREV_A] = a
        ints[j, PREV_LO] = lo
        ints[j, PREV_HI] = hi
    return n_up


class FollowerBatch:
    """A batch of followers with global ids, learning into a shared flat table tick by tick.

    Uses the same random streams as :class:`swarm.trainer.Trainer` (role ONLINE), so a
    follower with global id f draws what follower f of the in-process trainer draws.
    """

    def __init__(self, trainer, ids: np.ndarray, qt: np.ndarray):
        self.tr = trainer
        self.ids = np.asarray(ids, dtype=np.int64)
        self.qt = qt
        n = len(self.ids)
        self.xs = np.zeros((n, 3))
        self.ints = np.zeros((n, N_INT), dtype=np.int64)
        self.traces = np.zeros((n, trainer.cfg.trace_len), dtype=np.int64)
        self.out_z = np.zeros((n, 5))
        self.out_tr = np.zeros((n, 9))
        self.episode = -1
        self.keys = (np.uint64(0), np.uint64(0))

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the start and tick kernels before the first real
        tick, on a scratch table, so that a node's first tick does not wait for the compiler.
        The scratch table comes from calloc: only the few pages it touches are ever mapped."""
        from .grid import N_Q

        scratch = FollowerBatch(self.tr, self.ids[:1], np.zeros(N_Q, dtype=self.qt.dtype))
        episode = self.tr.episode
        scratch.begin(0, 0.0, 0.0, 0.0)
        scratch.step(0, 0.0, 0.0, 0.0, 2, 1)
        scratch.step(1, 10.0, 0.0, 0.0, 2, 1)
        self.tr.episode = episode

    def begin(self, episode: int, lx: float, ly: float, lpsi: float) -> None:
        from .trainer import ONLINE

        self.tr.episode = episode
        self.episode = episode
        self.keys = self.tr._keys(ONLINE)
        cfg = self.tr.cfg
        start(self.ids, self.keys[0], cfg.steps, lx, ly, lpsi, *cfg.start_bounds, self.xs, self.ints)
        # the arguments of tick() that do not change within the episode, looked up once (a follower
        # node calls step() on every tick, on its receiving thread)
        tr, m, co = self.tr, self.tr.model, self.tr.cost
        t = tr.table
        self._head = (self.qt, self.ids, self.keys[0], self.keys[1])
        self._tail = (self.xs, self.ints, self.traces, t.disp, t.t_end, tr._end_roll, t.s0, t.inv_ds, t.eta0, m.g,
                      m.speed_mean, m.speed_sd, tr._eta_mean, m.eta_sd, tr.bank.trajectories, co.b1, co.b2, co.beta,
                      cfg.gamma, cfg.lam, cfg.epsilon, cfg.alpha_mode, cfg.alpha_static, cfg.rho, cfg.power,
                      cfg.floor, cfg.exit_update, cfg.fly_out, self.out_z, self.out_tr)

    def step(self, k: int, lx: float, ly: float, lpsi: float, lq: int, lc: int) -> int:
        """Tick k of the episode begun by :meth:`begin`, against the leader's (x, y, ψ, roll, command)."""
        return tick(*self._head, k, self.tr.cfg.steps, lx, ly, lpsi, lq, lc, *self._tail)
