"""QDP (sampled value iteration) kernels against their references, the controlled evaluation
set, Γ (4.1) against its plain reference, and a statistical sanity check of F_DP."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from evaluation.evalset import choose_command, make_evalset
from evaluation.gamma import Evaluator, fly_one_ref
from swarm.cost import g_ref
from swarm.grid import N_ACT, N_PSI, N_ROLL, N_X, PSI_STEP, Q_SHAPE, X_VALUES, valid_mask
from swarm.kinematics import fly_ref
from swarm.params import M1, M2
from swarm.policy import greedy, greedy_ref, random_policy
from swarm.qdp import (
    N_SLICES,
    QDPConfig,
    ValueIteration,
    backup_slice_ref,
    next_values,
    next_values_ref,
    slice_index,
    successor_map_ref,
    valid_slices,
)
from swarm.roll import build_bank
from swarm.state import absolute, relative_ref

SMALL = QDPConfig(backups=2, samples=3)

# slices (i3, p, q, c, a) including the edge rolls and the masked-at-the-edge neighbours
SLICES = [(0, 2, 2, 1, 1), (5, 0, 4, 0, 2), (23, 4, 0, 2, 0), (12, 1, 3, 2, 1), (7, 3, 1, 0, 2),
          (18, 4, 4, 1, 0), (3, 0, 0, 2, 1)]


@pytest.fixture(scope="module")
def banks():
    return {"M1": build_bank(M1), "M2": build_bank(M2)}


@pytest.fixture(scope="module")
def vis(banks):
    return {"M1": ValueIteration(M1, SMALL, bank=banks["M1"]),
            "M2": ValueIteration(M2, SMALL, bank=banks["M2"])}


@pytest.fixture(scope="module")
def stepped(banks):
    """A run taken one backup further, keeping Q_1 and W(Q_1) for the reference backups."""
    out = {}
    for name, m in (("M1", M1), ("M2", M2)):
        vi = ValueIteration(m, SMALL, bank=banks[name])
        q1 = vi.q.copy()
        w1 = next_values(q1)
        vi.step()
        out[name] = (vi, q1, w1)
    return out


@pytest.fixture(scope="module")
def evaluators(banks):
    return {"M1": Evaluator.build(M1, bank=banks["M1"]),
            "M2": Evaluator.build(M2, bank=banks["M2"])}


def _public(q_int):
    """Internal (i3, p, q, c, a, i1, i2) layout → public (i1, i2, i3, p, q, c, a)."""
    q7 = q_int.reshape(N_PSI, N_ROLL, N_ROLL, N_ACT, N_ACT, N_X, N_X)
    return q7.transpose(5, 6, 0, 1, 2, 3, 4)


# --- QDP kernels against references -------------------------------------------------------


def test_valid_slices():
    sl = valid_slices()
    # 13 valid (p, a) pairs × 13 valid (q, c) pairs per heading cell
    assert sl.size == N_PSI * 13 * 13
    assert len(np.unique(sl)) == sl.size and sl.max() < N_SLICES
    assert slice_index(23, 4, 4, 2, 2) == N_SLICES - 1
    assert slice_index(0, 0, 2, 1, 0) not in set(sl.tolist())  # a = 0 at −30° is masked
    assert slice_index(0, 2, 4, 2, 1) not in set(sl.tolist())  # c = 2 at +30° is masked
    assert slice_index(0, 2, 4, 1, 1) in set(sl.tolist())


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_successor_maps_match_reference(vis, name):
    vi = vis[name]
    assert vi.maps.shape == (N_SLICES, SMALL.samples, 5)
    for i3, p, q, c, a in SLICES:
        sl = slice_index(i3, p, q, c, a)
        for s in range(SMALL.samples):
            ref = successor_map_ref(vi, i3, p, q, c, a, s)
            np.testing.assert_allclose(vi.maps[sl, s], ref, rtol=0, atol=1e-9)
        # cos² + sin² = 1 for the leader's heading change
        np.testing.assert_allclose(vi.maps[sl, :, 0] ** 2 + vi.maps[sl, :, 1] ** 2, 1.0, atol=1e-12)
    # masked slices are never computed
    assert not vi.maps[slice_index(0, 0, 2, 1, 0)].any()


def test_successor_maps_differ_between_models(vis):
    sl = slice_index(0, 2, 2, 1, 1)
    # M2's wind moves the follower by ≈ (5, 5) m per step: the translation part differs
    d = vis["M2"].maps[sl, :, 2:4] - vis["M1"].maps[sl, :, 2:4]
    assert np.all(np.hypot(d[:, 0], d[:, 1]) > 5.0)


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_next_values_match_reference(stepped, name):
    vi, q1, w1 = stepped[name]
    np.testing.assert_allclose(w1, next_values_ref(q1), rtol=1e-5, atol=1e-5)
    w2 = next_values(vi.q)
    assert w2.shape == (N_PSI, N_ROLL, N_ROLL, N_X, N_X) and w2.dtype == np.float32
    np.testing.assert_allclose(w2, next_values_ref(vi.q), rtol=1e-5, atol=1e-5)
    assert np.isfinite(w2).all()


def test_next_values_hand_cell(stepped):
    vi, _, _ = stepped["M1"]
    q6 = vi.q.reshape(N_PSI, N_ROLL, N_ROLL, N_ACT, N_ACT, N_X, N_X)
    w = next_values(vi.q)
    i3, i1, i2 = 4, 10, 50
    # p = 0 (only a ∈ {1, 2}), q = 4 (only c ∈ {0, 1})
    expect = np.mean([min(q6[i3, 0, 4, c, 1, i1, i2], q6[i3, 0, 4, c, 2, i1, i2]) for c in (0, 1)])
    assert w[i3, 0, 4, i1, i2] == pytest.approx(expect, rel=1e-6)
    # p = 2, q = 2: all three commands and actions
    expect = np.mean([q6[i3, 2, 2, c, :, i1, i2].min() for c in range(3)])
    assert w[i3, 2, 2, i1, i2] == pytest.approx(expect, rel=1e-6)


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_backup_matches_reference(stepped, name):
    vi, q1, w1 = stepped[name]
    assert vi.n == 2
    for i3, p, q, c, a in SLICES:
        sl = slice_index(i3, p, q, c, a)
        ref = backup_slice_ref(vi, w1, i3, p, q, c, a)
        np.testing.assert_allclose(vi.q[sl], ref, rtol=1e-5, atol=1e-4)
        # Q_2 = Ḡ + mean W(Q_1) ≥ Ḡ because W ≥ 0
        assert (vi.q[sl] >= vi.gbar[sl] - 1e-4).all()
        assert (vi.q[sl] > vi.gbar[sl] + 1e-3).any()
    # masked slices are filled with +inf, never read
    assert np.isinf(vi.q[slice_index(0, 0, 2, 1, 0)]).all()


def test_q1_is_expected_cost_and_greedy_internal_matches_reference(stepped, vis):
    vi1 = vis["M1"]
    assert vi1.n == 1
    np.testing.assert_array_equal(vi1.q, vi1.gbar)
    np.testing.assert_array_equal(vi1.policy(), greedy_ref(_public(vi1.q)))
    vi2, _, _ = stepped["M1"]
    pol = vi2.policy()
    np.testing.assert_array_equal(pol, greedy_ref(_public(vi2.q)))
    assert pol.shape == (N_X, N_X, N_PSI, N_ROLL, N_ROLL, N_ACT) and pol.dtype == np.uint8


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_expected_cost_slice_matches_numpy(vis, name):
    vi = vis[name]
    z1g, z2g = np.meshgrid(X_VALUES, X_VALUES, indexing="ij")
    g_vec = np.vectorize(g_ref)
    for i3, p, q, c, a in SLICES[:3]:
        sl = slice_index(i3, p, q, c, a)
        acc = np.zeros((N_X, N_X))
        for s in range(SMALL.samples):
            co, si, c1, c2, z3 = vi.maps[sl, s]
            n1 = co * z1g + si * z2g + c1
            n2 = -si * z1g + co * z2g + c2
            acc += g_vec(n1, n2, z3)
        np.testing.assert_allclose(vi.gbar[sl], acc / SMALL.samples, rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_expected_cost_equals_world_frame_simulation(vis, name):
    """Ḡ from the affine leader-frame maps equals flying both UAVs in the world frame."""
    vi = vis[name]
    m, sm, T = vi.model, vi.samples, vi.bank.tan_integral
    xl0, yl0 = 123.0, -45.0  # any leader position: the model is translation invariant
    for i3, p, q, c, a in SLICES[:4]:
        sl = slice_index(i3, p, q, c, a)
        for i1, i2 in [(0, 0), (30, 30), (12, 47), (60, 5)]:
            costs = []
            for s in range(SMALL.samples):
                psil = sm.leader_psi[s]
                xf, yf, psif = absolute(X_VALUES[i1], X_VALUES[i2], i3 * PSI_STEP, xl0, yl0, psil)
                L = fly_ref(xl0, yl0, psil, m.speed_mean + m.speed_sd * sm.leader_speed[s],
                            0.0, 0.0, 0.0, T[q, c, sm.leader_bank[s]], m.g)
                e = sm.follower_eta[s]
                F = fly_ref(xf, yf, psif, m.speed_mean + m.speed_sd * sm.follower_speed[s],
                            m.eta_x_mean + m.eta_sd * e[0], m.eta_y_mean + m.eta_sd * e[1],
                            m.eta_psi_mean + m.eta_sd * e[2], T[p, a, sm.follower_bank[s]], m.g)
                costs.append(g_ref(*relative_ref(*F, *L)))
            assert vi.gbar[sl, i1, i2] == pytest.approx(np.mean(costs), rel=1e-5, abs=1e-4)


# --- determinism ------------------------------------------------------------------------


def _policies(model, cfg, bank):
    return [p for _, p in ValueIteration(model, cfg, bank=bank).run()]


def test_value_iteration_deterministic_and_seeded(banks):
    a = _policies(M1, SMALL, banks["M1"])
    b = _policies(M1, SMALL, banks["M1"])
    assert len(a) == len(b) == 2
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa, pb)
    c = _policies(M1, dataclasses.replace(SMALL, seed=1), banks["M1"])
    assert not np.array_equal(a[-1], c[-1])
    assert not np.array_equal(a[0], a[1])  # a backup changes the policy


def test_qdp_config_validation():
    for kw in ({"backups": 0}, {"samples": 0}, {"seed": -1}, {"gamma": 0.0}, {"gamma": 1.5},
               {"backups": 2.0}):
        with pytest.raises(ValueError):
            QDPConfig(**kw)
    assert QDPConfig().to_dict() == {"backups": 100, "samples": 30, "seed": 0, "gamma": 1.0}


def _evalset_equal(a, b) -> bool:
    return all(np.array_equal(getattr(a, f.name), getattr(b, f.name))
               for f in dataclasses.fields(a))


def test_make_evalset_deterministic_and_seeded():
    a, b = make_evalset(5), make_evalset(5)
    assert _evalset_equal(a, b)
    c = make_evalset(6)
    for f in dataclasses.fields(a):
        if isinstance(getattr(a, f.name), np.ndarray):
            assert not np.array_equal(getattr(a, f.name), getattr(c, f.name)), f.name
    d = make_evalset()
    assert d.n == 1000 and d.steps == 120
    assert d.follower_eta.shape == (1000, 120, 3)
    assert np.abs(d.follower_z0[:, :2]).max() <= 150.0
    assert d.leader_bank.max() < 1000 and d.follower_roll0.max() <= 4
    with pytest.raises(ValueError):
        make_evalset(n=0)


def test_evalset_start_distributions():
    base = make_evalset(5, n=2000)
    ann = make_evalset(5, n=2000, start="annulus")
    disc = make_evalset(5, n=2000, start="disc:30")
    rho = np.hypot(ann.follower_z0[:, 0], ann.follower_z0[:, 1])
    assert rho.min() >= 40.0 and rho.max() <= 65.0
    assert np.hypot(disc.follower_z0[:, 0], disc.follower_z0[:, 1]).max() <= 30.0
    for es in (base, ann, disc):
        assert np.abs(es.follower_z0[:, 2]).max() <= math.pi
    # the start distribution changes only the initial positions: the noise is common
    for f in dataclasses.fields(base):
        if f.name not in ("start", "follower_z0"):
            assert np.array_equal(getattr(base, f.name), getattr(ann, f.name)), f.name
    for bad in ("ring", "disc:0", "disc:200", "disc:x"):
        with pytest.raises(ValueError):
            make_evalset(5, n=10, start=bad)


def test_gamma_identical_across_separately_built_evaluators(evaluators):
    pol = random_policy(3)
    g1 = Evaluator.build(M1).gamma(pol)
    g2 = Evaluator.build(M1).gamma(pol)
    assert g1.shape == (1000,)
    np.testing.assert_array_equal(g1, g2)
    np.testing.assert_array_equal(g1, evaluators["M1"].gamma(pol))
    assert not np.array_equal(g1, evaluators["M1"].gamma(random_policy(4)))


def test_choose_command():
    # middle rolls: u in thirds picks −15, hold, +15
    assert [choose_command(2, u) for u in (0.0, 0.3, 0.34, 0.66, 0.67, 0.999)] == [0, 0, 1, 1, 2, 2]
    # at −30° only hold and +15; at +30° only −15 and hold
    assert [choose_command(0, u) for u in (0.0, 0.49, 0.51, 0.999)] == [1, 1, 2, 2]
    assert [choose_command(4, u) for u in (0.0, 0.49, 0.51, 0.999)] == [0, 0, 1, 1]


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_leader_track_matches_plain_flight(evaluators, name):
    ev = evaluators[name]
    es, lt, m, T = ev.evalset, ev.leader, ev.model, ev.bank.tan_integral
    for t in range(3):
        x, y, psi, q = 0.0, 0.0, es.leader_psi0[t], int(es.leader_roll0[t])
        for k in range(es.steps):
            assert lt.q[t, k] == q
            c = int(lt.c[t, k])
            assert 0 <= q + c - 1 <= 4
            assert c == choose_command(q, es.leader_u[t, k])
            s = m.speed_mean + m.speed_sd * es.leader_speed[t, k]
            x, y, psi = fly_ref(x, y, psi, s, 0.0, 0.0, 0.0, T[q, c, es.leader_bank[t, k]], m.g)
            q += c - 1
            assert lt.x[t, k + 1] == pytest.approx(x, abs=1e-8)
            assert lt.y[t, k + 1] == pytest.approx(y, abs=1e-8)
            assert abs((lt.psi[t, k + 1] - psi + math.pi) % (2 * math.pi) - math.pi) < 1e-9
    # the leader is never disturbed: M1 and M2 share one leader track
    if name == "M2":
        np.testing.assert_allclose(lt.x, evaluators["M1"].leader.x, atol=1e-12)


# --- Γ against its reference ----------------------------------------------------------


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_gamma_kernel_matches_reference(evaluators, name):
    ev = evaluators[name]
    hold = np.ones((N_X, N_X, N_PSI, N_ROLL, N_ROLL, N_ACT), dtype=np.uint8)
    for pol in (random_policy(0), hold):
        gam = ev.gamma(pol)
        for t in range(5):
            assert gam[t] == pytest.approx(fly_one_ref(pol, ev, t), rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_trace_matches_gamma(evaluators, name):
    ev = evaluators[name]
    pol = random_policy(2)
    gam = ev.gamma(pol)
    es, lt, c = ev.evalset, ev.leader, ev.cost
    for t in (0, 17, 999):
        tr, ups = ev.trace(pol, t)
        assert tr.shape == (es.steps + 1, 4)
        assert ups == pytest.approx(gam[t], rel=1e-12, abs=1e-12)
        # row 0 is the initial state; the roll index moves by at most one cell per step
        x0 = absolute(*es.follower_z0[t], lt.x[t, 0], lt.y[t, 0], lt.psi[t, 0])
        np.testing.assert_allclose(tr[0, :3], x0, atol=1e-12)
        assert tr[0, 3] == es.follower_roll0[t]
        assert np.all(np.abs(np.diff(tr[:, 3])) <= 1)
        assert tr[:, 3].min() >= 0 and tr[:, 3].max() <= 4
        # Υ_t is the mean cost of the states reached, k = 1..T
        costs = [g_ref(*relative_ref(*tr[k, :3], lt.x[t, k], lt.y[t, k], lt.psi[t, k]),
                       c.b1, c.b2, c.beta) for k in range(1, es.steps + 1)]
        assert ups == pytest.approx(np.mean(costs), rel=1e-9)
    with pytest.raises(ValueError):
        ev.trace(pol, 1000)


@pytest.mark.parametrize("name", ["M1", "M2"])
def test_gamma_of_a_q_table_is_gamma_of_its_greedy_policy(evaluators, name):
    """Flying a Q-table greedily (gamma_q, only the visited cells) gives exactly Γ of its
    greedy action table, ties included: tables of few distinct values tie often."""
    ev = evaluators[name]
    rng = np.random.default_rng(11)
    for q in (rng.random(Q_SHAPE, dtype=np.float32),
              rng.integers(0, 2, size=Q_SHAPE).astype(np.float32),  # ties in most cells
              np.zeros(Q_SHAPE, dtype=np.float32)):
        np.testing.assert_array_equal(ev.gamma_q(q), ev.gamma(greedy(q)))
    with pytest.raises(ValueError):
        ev.gamma_q(np.zeros(Q_SHAPE[:-1], dtype=np.float32))


def test_gamma_q_with_nans_and_on_a_strided_view(evaluators):
    """The same rule for NaN values (a NaN never wins a comparison, in both) and for a table
    that is a non-contiguous view (as of a larger array)."""
    ev = evaluators["M1"]
    rng = np.random.default_rng(12)
    q = rng.random(Q_SHAPE, dtype=np.float32)
    q[rng.random(Q_SHAPE) < 0.3] = np.nan
    np.testing.assert_array_equal(ev.gamma_q(q), ev.gamma(greedy(q)))
    wide = np.zeros((*Q_SHAPE[:-1], 2 * Q_SHAPE[-1]), dtype=np.float32)
    wide[..., ::2] = rng.integers(0, 3, size=Q_SHAPE)
    view = wide[..., ::2]
    assert not view.flags.c_contiguous
    np.testing.assert_array_equal(ev.gamma_q(view), ev.gamma(greedy(np.ascontiguousarray(view))))


def test_gamma_rejects_invalid_policy(evaluators):
    bad = np.ones((N_X, N_X, N_PSI, N_ROLL, N_ROLL, N_ACT), dtype=np.uint8)
    bad[..., 0, :, :] = 0
    with pytest.raises(ValueError):
        evaluators["M1"].gamma(bad)


# --- QDP sanity (statistical) -----------------------------------------------------------


def test_qdp_beats_random_and_one_backup(banks, evaluators):
    ev = evaluators["M1"]
    pols = dict(ValueIteration(M1, QDPConfig(backups=6, samples=30), bank=banks["M1"]).run())
    assert sorted(pols) == [1, 2, 3, 4, 5, 6]
    g6 = ev.gamma(pols[6])
    n = g6.size
    # measured at seed 0: vs F_DP(1) mean d ≈ −2.02 (SE 0.092, ≈ 22 SE);
    # vs random_policy(0) mean d ≈ −164 (SE 2.8, ≈ 58 SE)
    for other in (ev.gamma(pols[1]), ev.gamma(random_policy(0))):
        d = g6 - other
        assert d.mean() + 4 * d.std(ddof=1) / math.sqrt(n) < 0
    assert np.all(valid_mask()[np.arange(N_ROLL)[None, None, None, :, None, None], pols[6]])


def test_the_roll_sensitivity_study_flies_each_roll_loop_and_refuses_bad_values():
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "evaluation.roll_sensitivity", "--omega", "8,6", "--backups", "1",
                        "--samples", "2"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    g8, g6 = out["gamma_ave"]["8.0"]["1"], out["gamma_ave"]["6.0"]["1"]
    assert g8 > 0 and g6 > 0 and g8 != g6 and len(out["tests"]) == 1 and 0 <= out["tests"][0]["p"] <= 1
    r = subprocess.run([sys.executable, "-m", "evaluation.roll_sensitivity", "--omega", "3"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "must lie in (4, 100)" in r.stderr and "Traceback" not in r.stderr
