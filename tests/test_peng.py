"""Peng's Q(λ) (3.12)–(3.18) on hand-made chains, the variable learning rate and its exact cube,
and the kernels' grid helpers (their branch-free forms against plain loops)."""

from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numba as nb
import numpy as np
import pytest

from swarm.episode import (
    action_range,
    greedy_action,
    sector_of,
    state_row,
)
from swarm.episode_ref import (
    alpha_ref,
    row_of,
    sector_ref,
)
from swarm.grid import N_ROLL, Q_SHAPE
from swarm.intrinsics import cube
from swarm.peng import ALPHA_STATIC, ALPHA_VARIABLE, PengReference, alpha_of, row_min, update

G, LAM = 0.8, 0.9
GL = G * LAM  # γλ = 0.72


# =====================================================================================
# Peng's Q(λ): swarm.peng.update on hand-made chains
# =====================================================================================

A = 0.5  # static α of the hand computations


def _peng(q, s, a, cost, s_next, trace, n, alpha=A, lam=LAM, mode=ALPHA_STATIC):
    """One kernel update on a table of rows of 3 actions, all actions valid."""
    min_next = float(q[3 * s_next:3 * s_next + 3].min())
    return update(q, 3 * s, a, 0, 2, float(cost), min_next, trace, n, G, lam, mode, alpha, 120.0, 3.0, 0.005)


def _peng_ref_run(q0: np.ndarray, script, alpha=A, lam=LAM) -> np.ndarray:
    ref = PengReference(G, lam, 5, alpha=alpha)
    for i, v in enumerate(q0):
        if v != 0:
            ref.q[(i // 3, i % 3)] = float(v)
    for s, a, cost, s2 in script:
        ref.step(s, a, (0, 1, 2), cost, s2, (0, 1, 2))
    return np.array([ref.value(i // 3, i % 3) for i in range(q0.size)])


def _watkins(q0: np.ndarray, script, alpha=A, lam=LAM) -> np.ndarray:
    """Watkins's Q(λ) (Sutton & Barto 1998, §7.6) with min for costs: one δ for every pair,
    and the trace is cut when the next action taken is not greedy."""
    q = q0.astype(np.float64).copy()
    e = np.zeros_like(q)
    for k, (s, a, cost, s2) in enumerate(script):
        delta = cost + G * q[3 * s2:3 * s2 + 3].min() - q[3 * s + a]
        e[3 * s + a] += 1.0
        q += alpha * delta * e
        if k + 1 < len(script):
            s_next, a_next = script[k + 1][0], script[k + 1][1]
            row = q[3 * s_next:3 * s_next + 3]
            a_star = min((1, 0, 2), key=lambda b: row[b])  # ties: hold, −15°, +15°
            e = GL * e if row[a_next] == row[a_star] else np.zeros_like(e)
    return q


# A 4-state chain; at s2 the action +15° (a = 2) is exploratory: Q(s2) = [1, 0, 3], greedy is hold.
CHAIN = [(0, 1, 10.0, 1), (1, 0, 4.0, 2), (2, 2, 2.0, 3), (3, 1, 6.0, 0)]


def _chain_q0() -> np.ndarray:
    q = np.zeros(12, dtype=np.float32)
    q[6:9] = [1.0, 0.0, 3.0]
    return q


def test_peng_chain_hand_computed():
    # α = 0.5, γ = 0.8, λ = 0.9, γλ = 0.72; targets are g + 0.8·min Q(next) and every min Q(next) is 0.
    # step 1 (s0, hold, g = 10 → s1): δ = 10 − 0 = 10, δ' = 10 − 0 = 10, empty trace.
    #   Q(s0,1) = 0 + 0.5·10 = 5.
    # step 2 (s1, −15°, g = 4 → s2): δ = 4, δ' = 4.
    #   Q(s0,1) = 5 + 0.5·0.72·4 = 6.44;  Q(s1,0) = 0.5·4 = 2.
    # step 3 (s2, +15° exploratory, g = 2 → s3): δ = 2 − Q(s2,2) = 2 − 3 = −1, δ' = 2 − min Q(s2) = 2 − 0 = 2.
    #   Q(s1,0) = 2 + 0.5·0.72·2 = 2.72;  Q(s0,1) = 6.44 + 0.5·0.72²·2 = 6.44 + 0.5184 = 6.9584;
    #   Q(s2,2) = 3 + 0.5·(−1) = 2.5.
    # step 4 (s3, hold, g = 6 → s0): min Q(s0) = 0 → target 6; δ = 6, δ' = 6.
    #   Q(s2,2) = 2.5 + 0.5·0.72·6 = 4.66;  Q(s1,0) = 2.72 + 0.5·0.5184·6 = 4.2752;
    #   Q(s0,1) = 6.9584 + 0.5·0.373248·6 = 8.078144;  Q(s3,1) = 0.5·6 = 3.
    q = _chain_q0()
    trace = np.zeros(5, dtype=np.int64)
    n = 0
    lengths = []
    for s, a, cost, s2 in CHAIN:
        n = _peng(q, s, a, cost, s2, trace, n)
        lengths.append(n)
    hand = np.zeros(12)
    hand[1], hand[3], hand[6], hand[7], hand[8], hand[10] = 8.078144, 4.2752, 1.0, 0.0, 4.66, 3.0
    np.testing.assert_allclose(q, hand, rtol=1e-6, atol=1e-6)
    assert lengths == [1, 2, 3, 4]
    assert list(trace[:4]) == [3 * 3 + 1, 3 * 2 + 2, 3 * 1 + 0, 3 * 0 + 1]  # newest first
    np.testing.assert_allclose(q, _peng_ref_run(_chain_q0(), CHAIN), rtol=1e-6, atol=1e-6)


def test_peng_differs_from_watkins_after_exploration():
    # Watkins cuts the trace before the exploratory step 3, so (s0,1) and (s1,0) keep their values
    # after step 2: Q(s0,1) = 6.44 and Q(s1,0) = 2; (s2,2) and (s3,1) agree with Peng (4.66 and 3).
    w = _watkins(_chain_q0(), CHAIN)
    assert w[1] == pytest.approx(6.44) and w[3] == pytest.approx(2.0)
    assert w[8] == pytest.approx(4.66) and w[10] == pytest.approx(3.0)
    q = _chain_q0()
    trace, n = np.zeros(5, dtype=np.int64), 0
    for s, a, cost, s2 in CHAIN:
        n = _peng(q, s, a, cost, s2, trace, n)
    assert q[1] == pytest.approx(8.078144, rel=1e-6) and q[3] == pytest.approx(4.2752, rel=1e-6)
    assert abs(q[1] - w[1]) > 1.0 and abs(q[3] - w[3]) > 1.0
    assert q[8] == pytest.approx(w[8], rel=1e-6) and q[10] == pytest.approx(w[10], rel=1e-6)


def test_peng_lambda_zero_is_one_step_q_learning():
    # λ = 0: no trace updates, Q(s,a) += α(g + γ min Q(s') − Q(s,a)):
    # Q(s0,1) = 5, Q(s1,0) = 2, Q(s2,2) = 3 + 0.5·(2 − 3) = 2.5, Q(s3,1) = 0.5·(6 + 0.8·min(0, 5, 0)) = 3.
    q0 = _chain_q0()
    q = q0.copy()
    trace, n = np.zeros(5, dtype=np.int64), 0
    for s, a, cost, s2 in CHAIN:
        n = _peng(q, s, a, cost, s2, trace, n, lam=0.0)
    hand = np.zeros(12)
    hand[1], hand[3], hand[6], hand[8], hand[10] = 5.0, 2.0, 1.0, 2.5, 3.0
    np.testing.assert_array_equal(q, hand.astype(np.float32))
    np.testing.assert_allclose(q, _peng_ref_run(q0, CHAIN, lam=0.0), atol=1e-6)
    q9 = q0.copy()
    trace, n = np.zeros(5, dtype=np.int64), 0
    for s, a, cost, s2 in CHAIN:
        n = _peng(q9, s, a, cost, s2, trace, n, lam=0.9)
    assert q9[1] == pytest.approx(8.078144, rel=1e-6) and q9[1] != q[1]


def test_peng_trace_holds_five_pairs():
    # 8 states, step k visits (s_{k−1}, hold) → s_k with g = 1; every row visited is still all zero,
    # so δ = δ' = 1 at every step. Pair (s0,1) gets α = 0.5 at step 1 and α·0.72^(k−1) at step k while
    # its age k − 1 ≤ 5: after 6 steps Q(s0,1) = 0.5·(1 + 0.72 + 0.5184 + 0.373248 + 0.26873856
    # + 0.1934917632) = 0.5·3.0738783232 = 1.5369391616; at step 7 it is 6 steps old and gets nothing.
    q = np.zeros(24, dtype=np.float32)
    trace, n = np.zeros(5, dtype=np.int64), 0
    seen = []
    for k in range(1, 8):
        n = _peng(q, k - 1, 1, 1.0, k, trace, n)
        seen.append((float(q[1]), n))
    assert seen[4][0] == pytest.approx(0.5 * (1 + 0.72 + 0.5184 + 0.373248 + 0.26873856), rel=1e-6)
    assert seen[5][0] == pytest.approx(1.5369391616, rel=1e-6)
    assert seen[6][0] == seen[5][0]  # older than five steps: no more δ'
    assert [s[1] for s in seen] == [1, 2, 3, 4, 5, 5, 5]
    # (s1,1) is still within reach at step 7 (age 5): 0.5·(1 + Σ_{j=1..5} 0.72^j) as well
    assert q[4] == pytest.approx(1.5369391616, rel=1e-6)
    script = [(k - 1, 1, 1.0, k) for k in range(1, 8)]
    np.testing.assert_allclose(q, _peng_ref_run(np.zeros(24, np.float32), script), rtol=1e-6)


def test_peng_accumulating_duplicates():
    # s0 →hold s1 →hold s0 →hold s1 →(−15°) s2, α = 0.5, g = 2, 2, 2, 4.
    # 1: δ = δ' = 2: Q(s0,1) = 1.
    # 2: min Q(s0) = 0, δ = δ' = 2: Q(s0,1) = 1 + 0.5·0.72·2 = 1.72; Q(s1,1) = 1.
    # 3: min Q(s1) = 0 → target 2; δ = 2 − 1.72 = 0.28, δ' = 2 − min Q(s0) = 2.
    #    Q(s1,1) = 1 + 0.72 = 1.72; Q(s0,1) = 1.72 + 0.5·0.5184·2 = 2.2384, then + 0.5·0.28 = 2.3784.
    # 4: δ = 4 − Q(s1,0) = 4, δ' = 4 − min Q(s1) = 4; trace (s0,1) age 1, (s1,1) age 2, (s0,1) age 3:
    #    Q(s0,1) = 2.3784 + 0.5·4·(0.72 + 0.373248) = 2.3784 + 2.186496 = 4.564896;
    #    Q(s1,1) = 1.72 + 0.5·4·0.5184 = 2.7568;  Q(s1,0) = 2.
    # A replacing trace would give Q(s0,1) = 2.3784 + 1.44 = 3.8184 instead.
    script = [(0, 1, 2.0, 1), (1, 1, 2.0, 0), (0, 1, 2.0, 1), (1, 0, 4.0, 2)]
    q = np.zeros(9, dtype=np.float32)
    trace, n = np.zeros(5, dtype=np.int64), 0
    for s, a, cost, s2 in script:
        n = _peng(q, s, a, cost, s2, trace, n)
    assert q[1] == pytest.approx(4.564896, rel=1e-6)
    assert q[4] == pytest.approx(2.7568, rel=1e-6)
    assert q[3] == pytest.approx(2.0, rel=1e-6)
    assert abs(q[1] - 3.8184) > 0.5
    np.testing.assert_allclose(q, _peng_ref_run(np.zeros(9, np.float32), script), rtol=1e-6)


def test_peng_variable_alpha_uses_delta_and_masks():
    # Q(s0) = [30, 60, 30], trace holds (s2,1); step (s0, hold) with g = 0 to a zero row:
    # δ = 0 − 60 = −60 → α = (60/120)³ = 0.125; δ' = 0 − 30 = −30.
    # Q(s2,1) = 0 + 0.125·0.72·(−30) = −2.7;  Q(s0,1) = 60 + 0.125·(−60) = 52.5.
    q = np.zeros(12, dtype=np.float32)
    q[0:3] = [30.0, 60.0, 30.0]
    trace = np.zeros(5, dtype=np.int64)
    trace[0] = 7
    n = update(q, 0, 1, 0, 2, 0.0, 0.0, trace, 1, G, LAM, ALPHA_VARIABLE, 0.0, 120.0, 3.0, 0.005)
    assert n == 2 and list(trace[:2]) == [1, 7]
    assert q[7] == pytest.approx(-2.7, rel=1e-6) and q[1] == pytest.approx(52.5, rel=1e-6)
    ref = PengReference(G, LAM, 5, alpha=None)
    ref.q.update({(0, 0): 30.0, (0, 1): 60.0, (0, 2): 30.0})
    ref.visits = [(2, 1)]
    assert ref.step(0, 1, (0, 1, 2), 0.0, 3, (0, 1, 2)) == pytest.approx(-60.0)
    assert ref.value(2, 1) == pytest.approx(q[7]) and ref.value(0, 1) == pytest.approx(q[1])
    # δ' takes min over the valid actions only: at p = 0 (lo = 1) Q = [−100, 5, 7], action +15°, g = 10:
    # δ' = 10 − min(5, 7) = 5, so the traced pair gets 0.5·0.72·5 = 1.8 (not 0.5·0.72·110).
    q = np.zeros(6, dtype=np.float32)
    q[0:3] = [-100.0, 5.0, 7.0]
    trace[0] = 4
    update(q, 0, 2, 1, 2, 10.0, 0.0, trace, 1, G, LAM, ALPHA_STATIC, 0.5, 120.0, 3.0, 0.005)
    assert q[4] == pytest.approx(1.8, rel=1e-6) and q[2] == pytest.approx(7.0 + 0.5 * 3.0, rel=1e-6)


@pytest.mark.parametrize("cost,min_next", [(math.nan, 0.0), (math.inf, 0.0), (1.0, math.inf), (1.0, -math.inf)])
def test_peng_non_finite_target_leaves_table(cost, min_next):
    q = np.arange(12, dtype=np.float32)
    before = q.copy()
    trace = np.array([3, 5, 0, 0, 0], dtype=np.int64)
    tr0 = trace.copy()
    n = update(q, 6, 1, 0, 2, cost, min_next, trace, 2, G, LAM, ALPHA_VARIABLE, 0.1, 120.0, 3.0, 0.005)
    assert n == 2
    np.testing.assert_array_equal(q, before)
    np.testing.assert_array_equal(trace, tr0)


@pytest.mark.parametrize("delta,alpha", [(0.0, 0.005), (120.0, 1.0), (60.0, 0.125), (-60.0, 0.125),
                                         (1000.0, 1.0), (-1000.0, 1.0), (12.0, 0.005), (30.0, 0.015625)])
def test_variable_alpha_3_18(delta, alpha):
    # (12/120)³ = 0.001 < ς = 0.005; (30/120)³ = 1/64
    assert alpha_of(delta, ALPHA_VARIABLE, 0.0, 120.0, 3.0, 0.005) == pytest.approx(alpha, rel=1e-12)


@pytest.mark.parametrize("delta", [0.0, 12.0, -60.0, 1000.0])
def test_static_alpha(delta):
    assert alpha_of(delta, ALPHA_STATIC, 0.1, 120.0, 3.0, 0.005) == 0.1
    assert alpha_of(delta, ALPHA_STATIC, 0.8, 120.0, 3.0, 0.005) == 0.8


@nb.njit
def _cube(x):
    return cube(x)


def test_cube_is_correctly_rounded():
    # (3.18) with p = 3 takes x³ from two FMAs: it must be the exact cube rounded once (libm's pow is
    # one ulp off for about 0.08 % of arguments, so x ** 3.0 is not the reference)
    rng = np.random.default_rng(13)
    xs = np.concatenate([rng.uniform(0, 1, 4000), rng.uniform(0, 10, 1000), 10.0 ** rng.uniform(-5, 2, 1000),
                         [0.0, 1.0, 0.5, 0.25, 1 / 3, 0.1, 2.0, 1e-100, 123.456, float(2 ** 18 + 1)]])
    for x in xs:
        assert _cube(x) == float(Fraction(float(x)) ** 3), x


@pytest.mark.parametrize("power", [3.0, 2.5, 1.0])
def test_alpha_of_matches_reference(power):
    rng = np.random.default_rng(14)
    for d in np.concatenate([rng.uniform(-300, 300, 3000), [0.0, -0.0, 120.0, -120.0, 20.5, 1e9]]):
        assert alpha_of(d, ALPHA_VARIABLE, 0.0, 120.0, power, 0.005) == alpha_ref(d, True, 0.0, 120.0, power,
                                                                                    0.005), d


def _greedy_loop(q, row, lo, hi):
    """greedy_action as first written: a loop over −15°, +15° with branches."""
    best, bv = 1, q[row + 1]
    for a in (0, 2):
        if lo <= a <= hi and q[row + a] < bv:
            best, bv = a, q[row + a]
    return best


def _row_min_loop(q, row, lo, hi):
    m = q[row + lo]
    for a in range(lo + 1, hi + 1):
        if q[row + a] < m:
            m = q[row + a]
    return m


def test_branchless_greedy_and_row_min_equal_the_loops():
    # every row over {−1, −0, +0, 2}³ (ties and signed zeros) at every roll index
    q = np.array(list(itertools.product([-1.0, -0.0, 0.0, 2.0], repeat=3)), dtype=np.float32).reshape(-1)
    for r in range(0, q.size, 3):
        for p in range(N_ROLL):
            lo, hi = action_range(p)
            assert greedy_action(q, r, lo, hi) == _greedy_loop(q, r, lo, hi)
            got, want = row_min(q, r, lo, hi), _row_min_loop(q, r, lo, hi)
            assert got == want and math.copysign(1.0, got) == math.copysign(1.0, want)


# =====================================================================================
# Grid helpers of the kernels
# =====================================================================================


def test_action_range_and_greedy_ties():
    assert [action_range(p) for p in range(5)] == [(1, 2), (0, 2), (0, 2), (0, 2), (0, 1)]
    q = np.array([1, 1, 1, 0, 1, 0, 5, 1, 0, 0, 1, 2, 3, 2, 0, -1, -1, -1], dtype=np.float32)
    assert greedy_action(q, 0, 0, 2) == 1   # all tied: hold
    assert greedy_action(q, 3, 0, 2) == 0   # −15° and +15° tied: −15°
    assert greedy_action(q, 6, 0, 2) == 2
    assert greedy_action(q, 9, 1, 2) == 1   # a = 0 masked at p = 0
    assert greedy_action(q, 12, 0, 1) == 1  # a = 2 masked at p = 4
    assert greedy_action(q, 15, 1, 2) == 1


def test_state_row_and_sector():
    rng = np.random.default_rng(3)
    for _ in range(300):
        z = rng.uniform(-170, 170, 2)
        z3 = rng.uniform(-7, 7)
        p, q, c = (int(v) for v in rng.integers(0, [5, 5, 3]))
        assert state_row(z[0], z[1], z3, p, q, c) == row_of(z[0], z[1], z3, p, q, c)
        assert sector_of(z3) == sector_ref(z3)
    # the row of the origin cell (i1 = i2 = 30, ψ index 0, p = q = 2, c = 1)
    assert state_row(0.4, -0.3, 0.01, 2, 2, 1) == 3 * int(np.ravel_multi_index((30, 30, 0, 2, 2, 1), Q_SHAPE[:-1]))
    cases = {35.9: 0, 36.1: 1, -0.5: 9, 200.0: 5, 359.9: 9, 730.0: 0, -180.5: 4, 179.5: 4}
    for deg, j in cases.items():
        assert sector_of(math.radians(deg)) == j, deg
