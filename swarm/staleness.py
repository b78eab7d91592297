"""What a follower believes about the leader when its broadcasts are lost or late (issue 5).

``hold`` keeps the newest broadcast as it is; ``dead-reckon`` flies it forward with the
nominal model: mean airspeed, the bank's mean roll response for the announced command on the
first step, then holding the roll, and no noise.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .kinematics import fly

HOLD, DEAD_RECKON = 0, 1
STRATEGIES = {"hold": HOLD, "dead-reckon": DEAD_RECKON}


def nominal_rows(tan_integral: np.ndarray) -> np.ndarray:
    """The bank's mean heading integral per (roll index, command): the nominal roll response."""
    return np.nan_to_num(tan_integral).mean(axis=2)


@nb.njit(cache=True)
def dead_reckon(x, y, psi, q, c, steps, rows, g, s_mean):
    """The leader's pose, roll index and command ``steps`` ticks after a broadcast (x, y, ψ, q, c)."""
    for _ in range(steps):
        x, y, psi = fly(x, y, psi, s_mean, 0.0, 0.0, 0.0, rows[q, c], g)
        q = q + c - 1
        c = 1
    return x, y, psi, q, c


def dead_reckon_ref(x: float, y: float, psi: float, q: int, c: int, steps: int, rows: np.ndarray, g: float,
                    s_mean: float) -> tuple[float, float, float, int, int]:
    """Plain reference of :func:`dead_reckon`."""
    from .kinematics import fly_ref

    for _ in range(steps):
        x, y, psi = fly_ref(x, y, psi, s_mean, 0.0, 0.0, 0.0, rows[q, c], g)
        q, c = q + c - 1, 1
    return x, y, psi, q, c


def believe(newest: dict, tick: int, strategy: str, rows: np.ndarray, g: float,
            s_mean: float) -> tuple[tuple[float, float, float, int, int], int]:
    """The leader state a follower acts on at ``tick``, from the newest broadcast it holds
    (a dict with tick, x, y, psi, roll, command), and how many ticks old that broadcast is.

    Shared by the follower node and the in-process lossy learner
    (:mod:`evaluation.lossy_learning`), so that both believe exactly the same thing."""
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {strategy!r}")
    stale = tick - int(newest["tick"])
    est = (float(newest["x"]), float(newest["y"]), float(newest["psi"]), int(newest["roll"]), int(newest["command"]))
    if stale > 0 and strategy == "dead-reckon":
        est = dead_reckon(*est, stale, rows, g, s_mean)
    return (float(est[0]), float(est[1]), float(est[2]), int(est[3]), int(est[4])), stale
