"""Fixtures of the learner tests (test_model_learning, test_kernels, test_learners)."""

from __future__ import annotations

import numpy as np
import pytest
from learner_world import World, single_thread

from swarm.grid import N_Q
from swarm.params import M1, M2
from swarm.roll import build_bank
from swarm.transition import build_table


@pytest.fixture(scope="session")
def worlds() -> dict[str, World]:
    out = {}
    for m in (M1, M2):
        bank = build_bank(m)
        leader_table = build_table(m.with_(eta_psi_mean=0.0), bank) if m.eta_psi_mean else None
        out[m.name] = World(m, bank, build_table(m, bank), leader_table)
    return out


@pytest.fixture(scope="module")
def q_random() -> np.ndarray:
    """A seeded random flat Q-table of values 0, 10, 20, 30: greedy choices and δ are not trivial,
    and ties between actions are common, so the tie order (hold, −15°, +15°) matters."""
    return (np.random.default_rng(11).integers(0, 4, N_Q, dtype=np.int8) * 10).astype(np.float32)


@pytest.fixture(scope="module")
def one_thread():
    """Single-threaded kernels for a whole module (``pytestmark = pytest.mark.usefixtures("one_thread")``):
    followers then run in order and results are reproducible."""
    yield from single_thread()
