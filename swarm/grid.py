"""The discretised system state (§3.2.1) and the action masks of U(r) (3.4).

Layout of every table (policy, value, Q):
``(i1, i2, i3, p, q, c[, a])`` with shape ``61 × 61 × 24 × 5 × 5 × 3 [× 3]``:

- ``i1, i2``: z1, z2 on X = {−150, −145, …, 150} (nearest value, clipped to the edge);
- ``i3``: z3 on Ψ = {0°, 15°, …, 345°}, z3 wrapped to [−π, π) first;
- ``p``: z4 = φ_f, the follower's roll, on C = {−30°, −15°, 0°, 15°, 30°};
- ``q``: z5 = φ_l, the leader's roll, on C;
- ``c``: z6 = r_l stored relative to φ_l: r_l = C[q] + (c − 1)·15°;
- ``a``: the follower's action, relative to φ_f: r_f = C[p] + (a − 1)·15°.

Actions and leader commands that leave C are masked (open point 2).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

X_HALF = 150.0
"""Half-width of X [m]."""
X_STEP = 5.0
"""Spacing of X [m]."""
N_X = 61
N_PSI = 24
PSI_STEP = 2.0 * math.pi / N_PSI
"""15° in radians."""
N_ROLL = 5
N_ACT = 3
ROLL_STEP = math.radians(15.0)
ROLL_VALUES = np.radians(np.array([-30.0, -15.0, 0.0, 15.0, 30.0]))
"""C, in radians, index 0..4."""
X_VALUES = np.linspace(-X_HALF, X_HALF, N_X)
PSI_VALUES = np.arange(N_PSI) * PSI_STEP
STATE_SHAPE = (N_X, N_X, N_PSI, N_ROLL, N_ROLL, N_ACT)
Q_SHAPE = STATE_SHAPE + (N_ACT,)
N_STATES = int(np.prod(STATE_SHAPE))
N_Q = int(np.prod(Q_SHAPE))
HOLD = 1
"""Action index of 'keep the current roll'."""
TIE_ORDER = (1, 0, 2)
"""Greedy ties are broken in this order: hold, then −15°, then +15°."""


TWO_PI = 2.0 * math.pi


@nb.njit(cache=True, inline="always")
def mod_two_pi(a):
    """``a % (2π)`` with Python's float semantics, bit for bit, without fmod when −2π < a < 4π.

    In that range fmod's exact result is a, a − 2π (exact by Sterbenz's lemma) or, for a < 0,
    Python's adjusted a + 2π; ``a + 0.0`` turns −0.0 into Python's +0.0. The three are
    computed and selected without branches; anything else goes through ``%``.
    """
    if -TWO_PI < a < 2.0 * TWO_PI:
        mid = a + 0.0
        high = a - TWO_PI
        low = a + TWO_PI
        r = high if a >= TWO_PI else mid
        return low if a < 0.0 else r
    return a % TWO_PI


@nb.njit(cache=True, inline="always")
def wrap_angle(a):
    """Wrap an angle to [−π, π) (open point 3): ``(a + π) % 2π − π``, then −π for a rounded +π."""
    r = mod_two_pi(a + math.pi) - math.pi
    r2 = r - TWO_PI
    return r2 if r >= math.pi else r


@nb.njit(cache=True)
def pos_index(z):
    """Nearest index of z on X, clipped to the edge cell."""
    i = int(math.floor((z + X_HALF) / X_STEP + 0.5))
    if i < 0:
        return 0
    if i > N_X - 1:
        return N_X - 1
    return i


@nb.njit(cache=True)
def psi_index(z3):
    """Index of z3 on Ψ after wrapping; Ψ[j] = 15°·j, so −15° is index 23."""
    j = int(math.floor(wrap_angle(z3) / PSI_STEP + 0.5))
    return j % N_PSI


@nb.njit(cache=True)
def roll_index(phi):
    """Nearest index of a roll angle on C."""
    i = int(math.floor(phi / ROLL_STEP + 0.5)) + 2
    if i < 0:
        return 0
    if i > N_ROLL - 1:
        return N_ROLL - 1
    return i


@nb.njit(cache=True)
def inside(z1, z2):
    """True while (z1, z2) lies in the square X² (the perimeter rule)."""
    return abs(z1) <= X_HALF and abs(z2) <= X_HALF


@nb.njit(cache=True)
def valid(p, a):
    """True if relative action a (0, 1, 2) keeps the command C[p] + (a−1)·15° in C."""
    n = p + a - 1
    return n >= 0 and n <= N_ROLL - 1


def valid_mask() -> np.ndarray:
    """Boolean (5, 3) table of valid (roll index, relative action) pairs, from U(r)."""
    return np.array([[0 <= p + a - 1 <= N_ROLL - 1 for a in range(N_ACT)] for p in range(N_ROLL)])


def n_choices(p: int) -> int:
    """|U(C[p])|: 2 at ±30°, 3 elsewhere."""
    return int(valid_mask()[p].sum())


# --- plain references (tests compare the kernels with these) -------------------


def wrap_angle_ref(a: float) -> float:
    a = math.fmod(a + math.pi, 2 * math.pi)
    if a < 0:
        a += 2 * math.pi
    a -= math.pi
    return a - 2 * math.pi if a >= math.pi else a


def _nearest_up(d: np.ndarray, above: np.ndarray) -> int:
    """The index of the smallest distance ``d``; of two equally near, the one ``above`` the value
    (what the kernels' floor(x + 0.5) gives on an exact midpoint)."""
    near = np.flatnonzero(d == d.min())
    up = [int(i) for i in near if above[i]]
    return up[0] if len(near) > 1 and up else int(near[0])


def pos_index_ref(z: float) -> int:
    return _nearest_up(np.abs(X_VALUES - z), X_VALUES > z)


def psi_index_ref(z3: float) -> int:
    # no tie rule: a midpoint between two headings (or rolls) is not a float64, and the kernel's
    # division and this subtraction round it differently anyway
    return int(np.argmin(np.abs(wrap_angle_vec(PSI_VALUES - z3))))


def roll_index_ref(phi: float) -> int:
    return int(np.argmin(np.abs(ROLL_VALUES - phi)))


def wrap_angle_vec(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
