"""evaluation.breakdown: Γ by start distance, and region-by-region hybrids of two policies."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evaluation.breakdown import by_band, cell_radius, hybrid, main
from swarm.grid import STATE_SHAPE as POLICY_SHAPE


def test_bands_split_the_trajectories_and_average_each():
    g = np.array([1.0, 2.0, 3.0, 10.0])
    rho = np.array([10.0, 50.0, 55.0, 200.0])
    rows = by_band(g, rho)
    assert [r["n"] for r in rows] == [1, 2, 0, 0, 1]
    assert rows[1]["gamma_ave"] == 2.5 and rows[2]["gamma_ave"] is None and rows[-1]["hi"] is None


def test_a_hybrid_takes_each_policy_on_its_side_of_the_radius():
    a = np.zeros(POLICY_SHAPE, dtype=np.uint8)
    b = np.full(POLICY_SHAPE, 2, dtype=np.uint8)
    h = hybrid(a, b, 40.0)
    inside = cell_radius() <= 40.0
    assert (h[inside] == 0).all() and (h[~inside] == 2).all()
    assert inside[30, 30] and not inside[0, 0] and 0 < inside.sum() < inside.size
    with pytest.raises(ValueError):
        hybrid(a, b[:1], 40.0)


def test_the_command_reports_bands_and_hybrids(tmp_path, capsys):
    from swarm_cli.storage import save_policies

    hold = np.ones(POLICY_SHAPE, dtype=np.uint8)
    path = tmp_path / "p.npz"
    save_policies(path, [hold, hold], [1, 2], {"kind": "test"})
    assert main([f"{path}:1", f"{path}:2", "--hybrid", "40,65"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    pols = out["policies"]
    assert pols[f"{path}:1"]["gamma_ave"] == pols[f"{path}:2"]["gamma_ave"] > 0
    assert [h["gamma_ave"] for h in out["hybrid"]] == [pols[f"{path}:1"]["gamma_ave"]] * 2  # same policy both sides
    assert sum(b["n"] for b in pols[f"{path}:1"]["bands"]) == 1000
    assert main([f"{path}:1", "--hybrid", "40"]) == 2
