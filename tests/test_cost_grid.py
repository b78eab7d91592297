"""The cost (3.7)-(3.10), the grid lookup (open point 3), the action masks U(r) (3.4) and the
greedy / random policies."""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import pytest

from swarm.cost import g, g_ref
from swarm.grid import (
    N_ACT,
    N_PSI,
    N_ROLL,
    N_X,
    PSI_VALUES,
    Q_SHAPE,
    ROLL_VALUES,
    STATE_SHAPE,
    X_VALUES,
    inside,
    mod_two_pi,
    n_choices,
    pos_index,
    pos_index_ref,
    psi_index,
    psi_index_ref,
    roll_index,
    roll_index_ref,
    valid,
    valid_mask,
    wrap_angle,
    wrap_angle_ref,
)
from swarm.policy import check_policy, greedy, greedy_ref, policy_fault, policy_fault_ref, random_policy

B1, B2, BETA = 40.0, 65.0, 0.05
DEG = math.pi / 180.0


# --- cost -------------------------------------------------------------------------------


@pytest.mark.parametrize("params", [(40.0, 65.0, 0.05), (10.0, 30.0, 0.0), (0.0, 5.0, 1.0)])
def test_cost_kernel_matches_reference(params):
    rng = np.random.default_rng(1234)
    z = np.column_stack([rng.uniform(-220, 220, 1000), rng.uniform(-220, 220, 1000),
                         rng.uniform(-math.pi, math.pi, 1000)])
    for z1, z2, z3 in z:
        ref = g_ref(z1, z2, z3, *params)
        assert g(z1, z2, z3, *params) == pytest.approx(ref, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("z,expected", [
    ((50.0, 0.0, 0.0), 0.0),
    ((30.0, 40.0, 0.0), 0.0),          # ρ = 50, inside the annulus
    ((40.0, 0.0, 0.0), 0.0),           # on the inner edge
    ((0.0, 65.0, 0.0), 0.0),           # on the outer edge
    ((0.0, 0.0, 0.0), 40.0),           # ρ = 0: d = b1
    ((200.0, 0.0, 0.0), 135.0),        # far outside: ρ − b2
    ((0.0, -70.0, 0.0), 5.0),
    ((-120.0, 160.0, 0.0), 135.0),     # ρ = 200
    ((50.0, 0.0, math.pi / 2), 20.0),  # heading only: b1·(π/2)/π
    ((0.0, 0.0, math.pi / 2), 40.0),   # max(40, 40·0.5/(1 + 0.05·40)) = 40
    ((30.0, 0.0, math.pi), 40.0 / 1.5),  # d = 10, heading 40/(1 + 0.5) = 26.67
    ((50.0, 0.0, math.pi), 40.0),      # d = 0, heading b1
    ((100.0, 0.0, math.pi), max(35.0, 40.0 / (1 + 0.05 * 35))),
])
def test_cost_hand_values(z, expected):
    z1, z2, z3 = z
    assert g(z1, z2, z3, B1, B2, BETA) == pytest.approx(expected, abs=1e-9)
    assert g_ref(z1, z2, z3) == pytest.approx(expected, abs=1e-9)
    # |z3| enters: the cost is symmetric in the heading difference
    assert g(z1, z2, -z3, B1, B2, BETA) == pytest.approx(expected, abs=1e-9)


def test_cost_radially_symmetric_and_nonnegative():
    rng = np.random.default_rng(5)
    for _ in range(200):
        r = rng.uniform(0, 250)
        th, z3 = rng.uniform(-math.pi, math.pi, 2)
        v = g(r * math.cos(th), r * math.sin(th), z3, B1, B2, BETA)
        assert v == pytest.approx(g(r, 0.0, z3, B1, B2, BETA), rel=1e-12, abs=1e-12)
        assert v >= 0.0


# --- grid lookup ------------------------------------------------------------------------


def test_grid_constants():
    assert X_VALUES.shape == (61,) and X_VALUES[0] == -150.0 and X_VALUES[-1] == 150.0
    np.testing.assert_allclose(np.diff(X_VALUES), 5.0)
    np.testing.assert_allclose(np.degrees(PSI_VALUES), np.arange(0, 360, 15))
    np.testing.assert_allclose(np.degrees(ROLL_VALUES), [-30, -15, 0, 15, 30])
    assert STATE_SHAPE == (61, 61, 24, 5, 5, 3)
    assert int(np.prod(Q_SHAPE)) == 20_093_400


@pytest.mark.parametrize("z,idx", [
    (-150.0, 0), (150.0, 60), (-152.4, 0), (1000.0, 60), (-1000.0, 0), (2.4, 30), (2.6, 31),
    (0.0, 30), (-2.4, 30), (-2.6, 29), (147.6, 60), (147.4, 59), (-147.4, 1), (152.6, 60),
])
def test_pos_index_values(z, idx):
    assert pos_index(z) == idx
    assert pos_index_ref(z) == idx


def test_exact_midpoints_go_to_the_upper_cell_in_kernel_and_reference():
    """A position exactly halfway between two grid values (2.5 m is a float64) goes to the upper
    one, in the kernel (floor(x + 0.5)) and in the plain reference alike (the reference's argmin
    used to take the lower)."""
    for z, idx in ((2.5, 31), (-2.5, 30), (147.5, 60), (-147.5, 1), (-72.5, 16)):
        assert pos_index(z) == pos_index_ref(z) == idx, z


def test_pos_index_kernel_matches_reference():
    rng = np.random.default_rng(3)
    for z in rng.uniform(-170, 170, 2000):
        assert pos_index(z) == pos_index_ref(z)
        assert abs(X_VALUES[pos_index(z)] - np.clip(z, -150, 150)) <= 2.5 + 1e-12


@pytest.mark.parametrize("deg,idx", [
    (0.0, 0), (360.0, 0), (-15.0, 23), (345.0, 23), (352.0, 23), (353.0, 0), (7.4, 0), (7.6, 1),
    (180.0, 12), (-180.0, 12), (90.0, 6), (-90.0, 18), (720.0 + 30.0, 2), (-352.0, 1),
])
def test_psi_index_values(deg, idx):
    # 352° is 7° from 345° (index 23) and 8° from 360°: nearest is 23; 353° is nearer 360°.
    assert psi_index(deg * DEG) == idx
    assert psi_index_ref(deg * DEG) == idx


def test_psi_index_of_pi_and_minus_pi():
    assert psi_index(math.pi) == 12
    assert psi_index(-math.pi) == 12


def test_psi_index_kernel_matches_reference():
    rng = np.random.default_rng(4)
    for z3 in rng.uniform(-3 * math.pi, 3 * math.pi, 2000):
        j = psi_index(z3)
        assert j == psi_index_ref(z3)
        assert 0 <= j < N_PSI
        d = abs((PSI_VALUES[j] - z3 + math.pi) % (2 * math.pi) - math.pi)
        assert d <= 7.5 * DEG + 1e-12


def test_wrap_angle_kernel_matches_reference_and_range():
    rng = np.random.default_rng(6)
    vals = np.concatenate([rng.uniform(-50, 50, 2000), [0.0, math.pi, -math.pi, 2 * math.pi, 1e6]])
    for a in vals:
        w = wrap_angle(a)
        assert w == pytest.approx(wrap_angle_ref(a), abs=1e-9)
        assert -math.pi <= w < math.pi
        k = (a - w) / (2 * math.pi)  # differs from a by a whole number of turns
        assert k == pytest.approx(round(k), abs=1e-9)
    assert wrap_angle(math.pi) == -math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2, abs=1e-15)


@nb.njit
def _wrap_fmod(a):
    """The wrap as first written, through libm's fmod (numba's float % follows Python's)."""
    r = (a + math.pi) % (2.0 * math.pi) - math.pi
    return r - 2.0 * math.pi if r >= math.pi else r


@nb.njit
def _mod_fmod(a):
    return a % (2.0 * math.pi)


def _bits(x: float) -> int:
    return int(np.array([x]).view(np.uint64)[0])


def test_wrap_angle_and_mod_two_pi_are_bit_identical_to_fmod():
    """The fast paths (no fmod for −2π < a < 4π) must give every bit of the fmod form, signed zeros included."""
    rng = np.random.default_rng(12)
    two = 2 * math.pi
    edges = [0.0, -0.0, math.pi, -math.pi, two, -two, 2 * two, -2 * two, 3 * math.pi, -3 * math.pi, 1e-300,
             -1e-300, 5e-324, -5e-324, 1e6, -1e6, 1e300, math.inf, -math.inf, math.nan]
    near = [float(np.nextafter(e, d)) for e in edges[:10] for d in (-np.inf, np.inf)]
    vals = np.concatenate([rng.uniform(-20, 20, 20000), rng.uniform(-2 * two, 3 * two, 20000), edges, near])
    for a in vals:
        for fast, slow in ((wrap_angle, _wrap_fmod), (mod_two_pi, _mod_fmod)):
            got, want = fast(a), slow(a)
            if math.isnan(want):
                assert math.isnan(got), (fast, a)
            else:
                assert _bits(got) == _bits(want), (fast, a, got, want)
        if math.isfinite(a):
            assert _bits(mod_two_pi(a)) == _bits(a % (2 * math.pi)), a  # Python's own float %


def test_wrap_angle_just_below_minus_pi_stays_in_range():
    # the contract is [−π, π); an angle one ulp below −π must not come back as +π
    a = float(np.nextafter(-math.pi, -np.inf))
    assert -math.pi <= wrap_angle(a) < math.pi
    assert -math.pi <= wrap_angle_ref(a) < math.pi


@pytest.mark.parametrize("deg,idx", [
    (0.0, 2), (-30.0, 0), (30.0, 4), (15.0, 3), (-15.0, 1), (7.4, 2), (7.6, 3), (-7.6, 1),
    (-60.0, 0), (60.0, 4), (22.0, 3), (23.0, 4),
])
def test_roll_index_values(deg, idx):
    assert roll_index(deg * DEG) == idx
    assert roll_index_ref(deg * DEG) == idx


def test_roll_index_kernel_matches_reference():
    rng = np.random.default_rng(8)
    for phi in rng.uniform(-1.0, 1.0, 1000):
        assert roll_index(phi) == roll_index_ref(phi)


def test_action_masks():
    assert valid(0, 0) is False
    assert valid(0, 1) is True
    assert valid(0, 2) is True
    assert valid(4, 2) is False
    assert valid(4, 0) is True
    assert valid(2, 0) and valid(2, 2)
    m = valid_mask()
    assert m.shape == (N_ROLL, N_ACT) and m.dtype == bool
    assert [n_choices(p) for p in range(N_ROLL)] == [2, 3, 3, 3, 2]
    for p in range(N_ROLL):
        for a in range(N_ACT):
            assert m[p, a] == valid(p, a)
            # U(r) = {r, r ± 15°} ∩ C
            r = ROLL_VALUES[p] + (a - 1) * 15 * DEG
            assert m[p, a] == bool(np.any(np.isclose(ROLL_VALUES, r)))


@pytest.mark.parametrize("z1,z2,expected", [
    (0.0, 0.0, True), (150.0, -150.0, True), (150.01, 0.0, False), (0.0, -150.01, False),
    (-149.9, 149.9, True), (200.0, 200.0, False),
])
def test_inside(z1, z2, expected):
    assert inside(z1, z2) is expected


# --- policies ---------------------------------------------------------------------------

SMALL = (4, 3, 2, N_ROLL, N_ROLL, N_ACT, N_ACT)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_greedy_matches_reference_with_ties(seed):
    rng = np.random.default_rng(seed)
    q = rng.integers(0, 3, SMALL).astype(np.float32)  # quantized: many ties
    got = greedy(q)
    ref = greedy_ref(q)
    assert got.dtype == np.uint8 and got.shape == SMALL[:-1]
    np.testing.assert_array_equal(got, ref)
    # got really is an argmin over the valid actions
    qm = np.where(valid_mask()[None, None, None, :, None, None, :], q, np.inf)
    chosen = np.take_along_axis(qm, got[..., None].astype(np.int64), axis=-1)[..., 0]
    np.testing.assert_array_equal(chosen, qm.min(axis=-1))
    # continuous values too
    q2 = rng.standard_normal(SMALL).astype(np.float32)
    np.testing.assert_array_equal(greedy(q2), greedy_ref(q2))


def test_greedy_never_picks_masked_actions():
    rng = np.random.default_rng(42)
    q = rng.standard_normal(SMALL).astype(np.float32)
    q[:, :, :, 0, :, :, 0] = -1e9  # cheapest but outside U(−30°)
    q[:, :, :, 4, :, :, 2] = -1e9  # cheapest but outside U(+30°)
    for out in (greedy(q), greedy_ref(q)):
        assert (out[:, :, :, 0] != 0).all()
        assert (out[:, :, :, 4] != 2).all()
        assert out.max() <= 2


@pytest.mark.parametrize("p,vals,expected", [
    (2, (1.0, 1.0, 1.0), 1),   # all tied: hold
    (2, (0.0, 0.0, 1.0), 1),   # −15 ties hold: hold
    (2, (1.0, 0.0, 0.0), 1),   # +15 ties hold: hold
    (2, (0.0, 1.0, 0.0), 0),   # −15 ties +15: −15
    (2, (1.0, 1.0, 0.0), 2),
    (2, (0.0, 1.0, 2.0), 0),
    (0, (-5.0, 1.0, 1.0), 1),  # at −30°: −15 is masked; hold ties +15
    (0, (-5.0, 1.0, 0.5), 2),
    (4, (1.0, 1.0, -5.0), 1),  # at +30°: +15 is masked
    (4, (0.5, 1.0, -5.0), 0),
])
def test_greedy_tie_order(p, vals, expected):
    q = np.zeros((1, 1, 1, N_ROLL, N_ROLL, N_ACT, N_ACT), dtype=np.float32)
    q[0, 0, 0, p, 3, 2] = vals
    assert greedy(q)[0, 0, 0, p, 3, 2] == expected
    assert greedy_ref(q)[0, 0, 0, p, 3, 2] == expected


def test_check_policy():
    good = np.ones(STATE_SHAPE, dtype=np.uint8)
    assert check_policy(good) is good
    with pytest.raises(ValueError):
        check_policy(np.ones(STATE_SHAPE[:-1], dtype=np.uint8))
    with pytest.raises(ValueError):
        check_policy(np.ones(STATE_SHAPE, dtype=np.int64))
    with pytest.raises(ValueError):
        check_policy(good.tolist())
    bad = good.copy()
    bad[3, 4, 5, 2, 1, 0] = 3
    with pytest.raises(ValueError):
        check_policy(bad)
    bad = good.copy()
    bad[0, 0, 0, 0, 2, 1] = 0  # −15° from −30°
    with pytest.raises(ValueError):
        check_policy(bad)
    bad = good.copy()
    bad[60, 60, 23, 4, 0, 2] = 2  # +15° from +30°
    with pytest.raises(ValueError):
        check_policy(bad)
    ok = good.copy()
    ok[:, :, :, 4] = 0
    ok[:, :, :, 0] = 2
    assert check_policy(ok) is ok


@pytest.mark.parametrize("seed", range(6))
def test_policy_fault_kernel_agrees_with_reference(seed):
    """The one-pass numba check (policy_fault) against its NumPy reference, on seeded valid
    tables with seeded faults injected: none, a bad index, a roll out of range, or both."""
    rng = np.random.default_rng(seed)
    a = random_policy(seed)
    kind = seed % 4
    if kind in (1, 3):  # an index outside {0, 1, 2} somewhere
        a[tuple(int(rng.integers(n)) for n in STATE_SHAPE)] = int(rng.integers(3, 256))
    if kind in (2, 3):  # −15° from −30° or +15° from +30°
        cell = [int(rng.integers(n)) for n in STATE_SHAPE]
        cell[3] = int(rng.choice([0, 4]))
        a[tuple(cell)] = 0 if cell[3] == 0 else 2
    expected = {0: 0, 1: 1, 2: 2, 3: 1}[kind]
    assert policy_fault_ref(a) == expected
    assert policy_fault(a) == expected


def test_random_policy_valid_deterministic_and_seeded():
    a = random_policy(0)
    assert a.shape == STATE_SHAPE and a.dtype == np.uint8
    check_policy(a)
    np.testing.assert_array_equal(a, random_policy(0))
    b = random_policy(1)
    assert not np.array_equal(a, b)
    assert np.mean(a != b) > 0.5
    # uniform over U(r): 1/3 each in the middle, 1/2 each at ±30°
    for p in range(1, 4):
        frac = np.bincount(a[:, :, :, p].ravel(), minlength=3) / a[:, :, :, p].size
        np.testing.assert_allclose(frac, 1 / 3, atol=0.01)
    f0 = np.bincount(a[:, :, :, 0].ravel(), minlength=3) / a[:, :, :, 0].size
    f4 = np.bincount(a[:, :, :, 4].ravel(), minlength=3) / a[:, :, :, 4].size
    np.testing.assert_allclose(f0, [0, 0.5, 0.5], atol=0.01)
    np.testing.assert_allclose(f4, [0.5, 0.5, 0], atol=0.01)


def test_tables_have_documented_sizes():
    assert N_X == 61 and N_PSI == 24 and N_ROLL == 5 and N_ACT == 3


def test_greedy_matches_the_plain_per_cell_reference():
    from swarm.policy import greedy, greedy_cell_ref

    rng = np.random.default_rng(5)
    q = (rng.integers(0, 3, size=(61, 61, 24, 5, 5, 3, 3)) * 1.0).astype(np.float32)  # many ties
    pol = greedy(q)
    for _ in range(3000):
        cell = tuple(int(rng.integers(0, n)) for n in (61, 61, 24, 5, 5, 3))
        assert pol[cell] == greedy_cell_ref(q, cell)
