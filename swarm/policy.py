"""Policies as action tables over the grid, and the greedy policy of a Q-table.

A policy is a ``uint8`` array of shape :data:`swarm.grid.STATE_SHAPE` holding the
relative action a ∈ {0, 1, 2} (−15°, hold, +15°) for every cell. Only actions in
U(r) are ever stored (open point 2).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .grid import N_ACT, N_ROLL, Q_SHAPE, STATE_SHAPE, TIE_ORDER, valid_mask


@nb.njit(cache=True, inline="always")
def greedy_action(q, i1, i2, i3, p, qq, c):
    """argmin_a Q(z, a) over the valid a of one cell; ties go to hold, then −15°, then +15°
    (:data:`swarm.grid.TIE_ORDER`). The one rule of :func:`greedy` and of the evaluation
    straight from a Q-table (``evaluation.gamma``)."""
    best = 1
    bv = q[i1, i2, i3, p, qq, c, 1]
    for a in (0, 2):
        if p + a - 1 < 0 or p + a - 1 > N_ROLL - 1:
            continue
        v = q[i1, i2, i3, p, qq, c, a]
        if v < bv:
            bv = v
            best = a
    return best


@nb.njit(cache=True, parallel=True)
def greedy(q):
    """argmin_a Q(z, a) over valid a, for a table shaped (..., 5 [p], 5, 3, 3 [a]).

    Ties go to hold, then −15°, then +15° (:data:`swarm.grid.TIE_ORDER`).
    """
    n1, n2, n3, n4, n5, n6, _ = q.shape
    out = np.empty((n1, n2, n3, n4, n5, n6), dtype=np.uint8)
    for i1 in nb.prange(n1):
        for i2 in range(n2):
            for i3 in range(n3):
                for p in range(n4):
                    for qq in range(n5):
                        for c in range(n6):
                            out[i1, i2, i3, p, qq, c] = greedy_action(q, i1, i2, i3, p, qq, c)
    return out


def greedy_ref(q: np.ndarray) -> np.ndarray:
    """NumPy reference of :func:`greedy`."""
    mask = valid_mask()[None, None, None, :, None, None, :]
    qm = np.where(np.broadcast_to(mask, q.shape), q, np.inf)
    order = np.array(TIE_ORDER)
    # argmin over the actions permuted into tie order picks the first minimum in that order
    idx = np.argmin(qm[..., order], axis=-1)
    return order[idx].astype(np.uint8)


def random_policy(seed: int) -> np.ndarray:
    """A uniformly random valid action in every cell (the 'random policy' baseline)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A7D]))
    u = rng.random(STATE_SHAPE)
    mask = valid_mask()  # (p, a)
    n_valid = mask.sum(axis=1)[None, None, None, :, None, None]
    k = np.floor(u * n_valid).astype(np.uint8)
    first = (~mask[:, 0]).astype(np.uint8)[None, None, None, :, None, None]  # p = 0 starts at a = 1
    return (k + first).astype(np.uint8)


@nb.njit(cache=True, parallel=True)
def policy_fault(actions):
    """0 if every action of a (61, 61, 24, 5 [p], 5, 3) uint8 table lies in U(r); 1 if one is not an
    action index {0, 1, 2}; 2 if one leaves the roll range (beyond ±30°). One pass over the
    table, without temporaries; :func:`policy_fault_ref` is its NumPy reference."""
    n1, n2, n3, n4, n5, n6 = actions.shape
    worst = np.zeros(n1, dtype=np.int64)
    for i1 in nb.prange(n1):
        w = 0
        for i2 in range(n2):
            for i3 in range(n3):
                for p in range(n4):
                    for qq in range(n5):
                        for c in range(n6):
                            a = actions[i1, i2, i3, p, qq, c]
                            if a >= N_ACT:
                                w = 1
                            elif w == 0 and (p + a < 1 or p + a > N_ROLL):
                                w = 2
        worst[i1] = w
    fault = 0
    for i1 in range(n1):  # an index outside {0, 1, 2} wins over a roll out of range
        if worst[i1] == 1:
            return 1
        fault = max(fault, worst[i1])
    return fault


def policy_fault_ref(actions: np.ndarray) -> int:
    """NumPy reference of :func:`policy_fault`."""
    if actions.max(initial=0) >= N_ACT:
        return 1
    p = np.arange(N_ROLL)[None, None, None, :, None, None]
    new = p + actions.astype(np.int16) - 1
    return 2 if (new < 0).any() or (new >= N_ROLL).any() else 0


def check_policy(actions: np.ndarray) -> np.ndarray:
    """Validate an action table: shape, dtype and that every action lies in U(r)."""
    if not isinstance(actions, np.ndarray) or actions.shape != STATE_SHAPE:
        raise ValueError(f"policy must be an array of shape {STATE_SHAPE}, got "
                         f"{getattr(actions, 'shape', type(actions).__name__)}")
    if actions.dtype != np.uint8:
        raise ValueError(f"policy must be uint8, got {actions.dtype}")
    fault = policy_fault(actions)
    if fault == 1:
        raise ValueError("policy holds action indices outside {0, 1, 2}")
    if fault == 2:
        raise ValueError("policy holds actions outside U(r) (beyond ±30°)")
    return actions


def check_q(q: np.ndarray) -> np.ndarray:
    if not isinstance(q, np.ndarray) or q.shape != Q_SHAPE:
        raise ValueError(f"Q-table must have shape {Q_SHAPE}, got {getattr(q, 'shape', None)}")
    return q


def greedy_cell_ref(q: np.ndarray, cell: tuple[int, int, int, int, int, int]) -> int:
    """Plain-Python reference of one cell of :func:`greedy`: the valid action of least value,
    ties broken in :data:`swarm.grid.TIE_ORDER`."""
    p = cell[3]
    best, best_v = None, None
    for a in TIE_ORDER:
        if not 0 <= p + a - 1 <= N_ROLL - 1:
            continue
        v = float(q[cell + (a,)])
        if best_v is None or v < best_v:
            best, best_v = a, v
    return int(best)
