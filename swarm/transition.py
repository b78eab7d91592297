"""A tabulated form of the step (3.5) for the learners' hot loops.

Over one hold, s and η are constant, so the step decomposes exactly into

    ψ' = ψ − (α_g / s)·T_n + η_ψ,      (x', y') = (x, y) + R(ψ)·D(s, η_ψ) + (η_x, η_y),

where D is the displacement in the frame of the initial heading. D depends only on the
bank trajectory (p, a, i), s and η_ψ, so we tabulate it on a grid of airspeeds with the
first derivative in η_ψ at the model's mean η̄_ψ, using the same sub-step integrator as
:func:`swarm.kinematics.fly`. A step is then one table lookup and one rotation instead of
a loop over sub-steps. The error against :func:`fly` is below 2 mm (tested), far
below the 5-m grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from .grid import N_ACT, N_ROLL, wrap_angle
from .kinematics import fly
from .params import Model
from .roll import RollBank

N_SPEED = 25
"""Airspeed nodes of the table, spanning s̄ ± 8σ_s."""
ETA_STEP = 1e-4
"""Step of the central difference in η_ψ [rad/s]."""


@dataclass(frozen=True)
class TransitionTable:
    disp: np.ndarray      # (5, 3, n, N_SPEED, 4): D_x, D_y, ∂D_x/∂η_ψ, ∂D_y/∂η_ψ
    t_end: np.ndarray     # (5, 3, n): T_n = ∫_0^1 tan φ dτ
    s0: float             # first airspeed node
    inv_ds: float         # 1 / node spacing
    eta0: float           # η̄_ψ the derivative is taken at
    g: float


@nb.njit(cache=True, parallel=True)
def _build(tan_int, speeds, eta0, h, g, out):
    n_p, n_a, n_i = tan_int.shape[0], tan_int.shape[1], tan_int.shape[2]
    for p in nb.prange(n_p):
        for a in range(n_a):
            if p + a - 1 < 0 or p + a - 1 > N_ROLL - 1:
                continue
            for i in range(n_i):
                row = tan_int[p, a, i]
                for k in range(speeds.shape[0]):
                    s = speeds[k]
                    x0, y0, _ = fly(0.0, 0.0, 0.0, s, 0.0, 0.0, eta0, row, g)
                    xp, yp, _ = fly(0.0, 0.0, 0.0, s, 0.0, 0.0, eta0 + h, row, g)
                    xm, ym, _ = fly(0.0, 0.0, 0.0, s, 0.0, 0.0, eta0 - h, row, g)
                    out[p, a, i, k, 0] = x0
                    out[p, a, i, k, 1] = y0
                    out[p, a, i, k, 2] = (xp - xm) / (2 * h)
                    out[p, a, i, k, 3] = (yp - ym) / (2 * h)


def build_table(model: Model, bank: RollBank) -> TransitionTable:
    """Tabulate D for every bank trajectory of ``model`` (about a second)."""
    spread = max(8.0 * model.speed_sd, 0.5)
    speeds = np.linspace(model.speed_mean - spread, model.speed_mean + spread, N_SPEED)
    if speeds[0] <= 0:
        raise ValueError("airspeed table would include non-positive speeds")
    out = np.full((N_ROLL, N_ACT, bank.trajectories, N_SPEED, 4), np.nan)
    _build(np.nan_to_num(bank.tan_integral), speeds, model.eta_psi_mean, ETA_STEP, model.g, out)
    mask = np.isnan(bank.end_roll)
    out[mask] = np.nan
    return TransitionTable(disp=out.astype(np.float32), t_end=bank.tan_integral[..., -1].copy(),
                           s0=float(speeds[0]), inv_ds=float(1.0 / (speeds[1] - speeds[0])),
                           eta0=float(model.eta_psi_mean), g=float(model.g))


@nb.njit(cache=True, inline="always")
def step(x, y, psi, s, eta_x, eta_y, eta_psi, p, a, i, disp, t_end, s0, inv_ds, eta0, g):
    """One step of (3.5) from the table: returns (x', y', ψ')."""
    u = (s - s0) * inv_ds
    k = int(math.floor(u))
    if k < 0:
        k = 0
    elif k > disp.shape[3] - 2:
        k = disp.shape[3] - 2
    f = u - k
    de = eta_psi - eta0
    r0 = disp[p, a, i, k]
    r1 = disp[p, a, i, k + 1]
    dx = r0[0] + f * (r1[0] - r0[0]) + de * (r0[2] + f * (r1[2] - r0[2]))
    dy = r0[1] + f * (r1[1] - r0[1]) + de * (r0[3] + f * (r1[3] - r0[3]))
    c = math.cos(psi)
    sn = math.sin(psi)
    return (x + c * dx - sn * dy + eta_x, y + sn * dx + c * dy + eta_y,
            wrap_angle(psi - g / s * t_end[p, a, i] + eta_psi))


def step_ref(x: float, y: float, psi: float, s: float, eta: tuple[float, float, float], p: int, a: int, i: int,
             tab: TransitionTable) -> tuple[float, float, float]:
    """Plain reference of :func:`step` (same interpolation, written out with NumPy)."""
    speeds = tab.s0 + np.arange(tab.disp.shape[3]) / tab.inv_ds
    d = tab.disp[p, a, i].astype(np.float64)
    dx = np.interp(s, speeds, d[:, 0]) + (eta[2] - tab.eta0) * np.interp(s, speeds, d[:, 2])
    dy = np.interp(s, speeds, d[:, 1]) + (eta[2] - tab.eta0) * np.interp(s, speeds, d[:, 3])
    rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
    xy = np.array([x, y]) + rot @ np.array([dx, dy]) + np.array(eta[:2])
    new_psi = psi - tab.g / s * tab.t_end[p, a, i] + eta[2]
    return float(xy[0]), float(xy[1]), float((new_psi + math.pi) % (2 * math.pi) - math.pi)
