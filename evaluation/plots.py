"""Figures of the thesis, drawn from data objects (never from files).

Every function writes one PNG (dpi 120, tight layout) titled with the thesis figure number
and returns the :class:`pathlib.Path` it wrote. Matplotlib's object API is used throughout and
each figure is closed after saving, so the module is safe to call in loops and tests.

- :func:`roll_bank_figures`: Figures 3.3 and 3.4 (the roll-trajectory bank of (3.6)).
- :func:`successor_figure`: Figure 3.5 (successor positions for each action, M1 and M2).
- :func:`cost_figure`: Figure 3.6 (the cost (3.7) over the (z1, z2) plane).
- :func:`trajectory_figure`: Figures 4.3, 4.8, 4.14, 4.21–4.24 (world-frame paths).
- :func:`qdp_curve_figure`: Figure 4.5 / 4.15 (Γ_Ave of F_DP(n) against n).
- :func:`learning_curve_figure`: Figures 4.7, 4.11, 4.13, 4.16, 4.18, 4.20 (learning curves).
- :func:`box_figure`, :func:`ecdf_figure`: Figures 4.9, 4.10, 4.12, 4.17, 4.19 (Γ sets).

The cost g of (3.7) is a distance in metres (d is metres, and the heading term is b1 [m]
scaled by |z3|/π), so Γ values are labelled in metres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from swarm.cost import g as cost_g  # noqa: E402
from swarm.grid import N_ACT, ROLL_STEP, ROLL_VALUES, X_HALF  # noqa: E402
from swarm.kinematics import fly  # noqa: E402
from swarm.params import Cost, Model  # noqa: E402
from swarm.roll import RollBank, build_bank  # noqa: E402

DPI = 120
"""Resolution of every figure."""

THESIS_TABLE_4_2: dict[int, float] = {1: 7.314, 2: 4.301, 3: 4.129, 4: 4.006, 5: 3.960, 6: 3.936,
                                      7: 3.938, 8: 4.024, 9: 4.025, 10: 4.062, 100: 4.756}
"""Γ_Ave of F_DP(n) in Exp. I, as printed in the thesis's Table 4.2 (overlay for Figure 4.5)."""

GAMMA_LABEL = r"$\Gamma_{Ave}$ [m]"
ACTION_LABELS = ("−15°", "hold (0°)", "+15°")
"""Labels of the relative actions / command kinds a = 0, 1, 2."""
ACTION_COLORS = ("tab:blue", "tab:green", "tab:red")
ROLL_INDEX_ZERO = int(np.argmin(np.abs(ROLL_VALUES)))
"""Index p of roll 0° on C (2)."""


# --- helpers -------------------------------------------------------------------------------


def _save(fig: plt.Figure, out_path: str | Path) -> Path:
    path = Path(out_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def _vector(name: str, values, allow_empty: bool = False) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be one-dimensional, got shape {arr.shape}")
    if arr.size == 0 and not allow_empty:
        raise ValueError(f"{name} must not be empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must hold finite numbers only")
    return arr


def _path_xy(name: str, xy) -> np.ndarray:
    arr = np.asarray(xy, dtype=float)
    if arr.ndim != 2 or arr.shape[1] < 2 or arr.shape[0] < 1:
        raise ValueError(f"{name} must have shape (T+1, 2), got {arr.shape}")
    return arr[:, :2]


def _gamma_sets(gammas: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not gammas:
        raise ValueError("gammas must hold at least one Γ set")
    return {str(k): _vector(f"Γ set {k!r}", v) for k, v in gammas.items()}


# --- Figures 3.3 and 3.4: the roll bank ------------------------------------------------------


def roll_bank_figures(bank: RollBank, out_dir: str | Path, points: int = 201) -> list[Path]:
    """Figure 3.3 (every e_i(τ) of the +15° kind) and Figure 3.4 (φ_0(τ), 15° → 30°).

    Writes ``fig3_3_roll_errors.png`` and ``fig3_4_roll_trajectory.png`` into ``out_dir``.
    """
    if points < 2:
        raise ValueError("points must be >= 2")
    out_dir = Path(out_dir)
    tau = np.linspace(0.0, 1.0, points)
    kind = 2  # +15° command change
    err = np.degrees(bank.error(kind, tau))  # (n, points)

    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    segs = np.stack([np.broadcast_to(tau, err.shape), err], axis=-1)
    alpha = float(np.clip(20.0 / len(err), 0.03, 0.6))
    ax.add_collection(LineCollection(segs, colors="tab:blue", linewidths=0.5, alpha=alpha))
    ax.axhline(0.0, color="k", lw=0.8, ls="--", label="zero error (setpoint reached)")
    ax.set_xlim(0.0, 1.0)
    pad = 0.05 * (err.max() - err.min() or 1.0)
    ax.set_ylim(err.min() - pad, err.max() + pad)
    ax.set_xlabel(r"$\tau$ [s]")
    ax.set_ylabel(r"$e_i(\tau)$ [deg]")
    ax.set_title("Figure 3.3: roll error trajectories $e_i(\\tau)$ of a +15° setpoint change\n"
                 f"({len(err)} trajectories of the bank)")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    p1 = _save(fig, out_dir / "fig3_3_roll_errors.png")

    setpoint = 30.0
    start = setpoint - math.degrees(ROLL_STEP)
    phi = err[0] + setpoint
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    ax.plot(tau, phi, color="tab:blue", lw=1.6, label=r"$\phi_0(\tau) = e_0(\tau) + 30°$")
    ax.axhline(setpoint, color="k", lw=1.0, ls="--", label="setpoint r = 30°")
    ax.axhline(start, color="0.5", lw=1.0, ls=":", label="previous setpoint 15°")
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel(r"$\tau$ [s]")
    ax.set_ylabel(r"roll $\phi$ [deg]")
    ax.set_title("Figure 3.4: sample roll trajectory, setpoint 15° → 30°")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    p2 = _save(fig, out_dir / "fig3_4_roll_trajectory.png")
    return [p1, p2]


# --- Figure 3.5: successor states ------------------------------------------------------------


def successor_positions(model: Model, bank: RollBank, n: int = 1000,
                        rng: np.random.Generator | None = None) -> np.ndarray:
    """End positions after one step from (0, 0), ψ = 0, roll 0°, for each action.

    Returns shape (3, n, 3): (action a, sample, (x, y, ψ)). Airspeed, bank trajectory and the
    disturbances η (the follower's, so M2's η applies) are drawn independently per sample.
    """
    if n < 1:
        raise ValueError("n must be >= 1")
    rng = rng if rng is not None else np.random.default_rng(0)
    p = ROLL_INDEX_ZERO
    eta_mean = (model.eta_x_mean, model.eta_y_mean, model.eta_psi_mean)
    out = np.empty((N_ACT, n, 3))
    for a in range(N_ACT):
        speed = model.speed_mean + model.speed_sd * rng.standard_normal(n)
        idx = rng.integers(0, bank.trajectories, n)
        eta = np.asarray(eta_mean) + model.eta_sd * rng.standard_normal((n, 3))
        for j in range(n):
            row = np.ascontiguousarray(bank.tan_integral[p, a, idx[j]])
            out[a, j] = fly(0.0, 0.0, 0.0, float(speed[j]), float(eta[j, 0]), float(eta[j, 1]),
                            float(eta[j, 2]), row, model.g)
    return out


def successor_figure(models: Mapping[str, Model], out_path: str | Path, n: int = 1000,
                     seed: int = 0) -> Path:
    """Figure 3.5: one subplot per model, successor positions of the 3 actions from the origin."""
    if not models:
        raise ValueError("models must hold at least one model")
    fig, axes = plt.subplots(1, len(models), figsize=(5.2 * len(models), 5.0), squeeze=False)
    for ax, (label, model) in zip(axes[0], models.items(), strict=True):
        bank = build_bank(model)
        pts = successor_positions(model, bank, n, np.random.default_rng(seed))
        for a in range(N_ACT):
            ax.scatter(pts[a, :, 0], pts[a, :, 1], s=4, alpha=0.5, color=ACTION_COLORS[a],
                       edgecolors="none", label=f"command {ACTION_LABELS[a]}")
        ax.plot([0.0], [0.0], marker="o", color="k", ms=6, ls="none", label="start (ψ = 0, φ = 0°)")
        ax.annotate("", xy=(2.0, 0.0), xytext=(0.0, 0.0),
                    arrowprops=dict(arrowstyle="->", color="k", lw=1.2))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"{label}: successor positions, n = {n} per action")
        ax.grid(alpha=0.3)
        leg = ax.legend(loc="best", fontsize=8)
        for h in leg.legend_handles[:N_ACT]:
            h.set_sizes([25.0])
            h.set_alpha(1.0)
    fig.suptitle("Figure 3.5: possible successor states z' from the origin, heading +x")
    return _save(fig, out_path)


# --- Figure 3.6: the cost --------------------------------------------------------------------


def cost_grid(cost: Cost, z3: float, points: int = 301,
              half: float = X_HALF) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z1, z2, g) on a points × points grid over [−half, half]², using swarm.cost.g."""
    z = np.linspace(-half, half, points)
    z1, z2 = np.meshgrid(z, z)
    vg = np.vectorize(lambda a, b: cost_g(a, b, z3, cost.b1, cost.b2, cost.beta), otypes=[float])
    return z1, z2, vg(z1, z2)


def cost_figure(cost: Cost, out_path: str | Path, points: int = 301) -> Path:
    """Figure 3.6: g(z1, z2, z3) for z3 = 0° and z3 = 90°, with the annulus b1 ≤ ρ ≤ b2."""
    if points < 2:
        raise ValueError("points must be >= 2")
    grids = [(deg, *cost_grid(cost, math.radians(deg), points)) for deg in (0.0, 90.0)]
    vmax = max(float(gv.max()) for *_, gv in grids)
    fig, axes = plt.subplots(1, 2, figsize=(11.0, 4.8))
    for ax, (deg, z1, z2, gv) in zip(axes, grids, strict=True):
        im = ax.imshow(gv, origin="lower", extent=(z1.min(), z1.max(), z2.min(), z2.max()),
                       cmap="viridis", vmin=0.0, vmax=vmax, interpolation="nearest")
        ax.contour(z1, z2, gv, levels=[10, 25, 50, 100], colors="w", linewidths=0.5, alpha=0.6)
        for r, ls in ((cost.b1, "--"), (cost.b2, "-")):
            ax.add_patch(Circle((0.0, 0.0), r, fill=False, color="w", ls=ls, lw=1.2))
        ax.plot([0.0], [0.0], marker="^", color="r", ms=7, ls="none")
        ax.set_aspect("equal")
        ax.set_xlabel(r"$z_1$ [m]")
        ax.set_ylabel(r"$z_2$ [m]")
        ax.set_title(f"$z_3$ = {deg:.0f}°  (circles: $b_1$ = {cost.b1:g} m, $b_2$ = {cost.b2:g} m)",
                     fontsize=10)
        fig.colorbar(im, ax=ax, label="g [m]", shrink=0.9)
    fig.suptitle(f"Figure 3.6: cost g (3.7) around the leader at the origin, β = {cost.beta:g}")
    return _save(fig, out_path)


# --- Figures 4.3, 4.8, 4.14, 4.21–4.24: trajectories ------------------------------------------


def trajectory_data(evaluator, policies: Mapping[str, np.ndarray],
                    t: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Leader path (T+1, 2) and follower paths for trajectory t of an Evaluator's set.

    ``evaluator`` is an :class:`evaluation.gamma.Evaluator`; every policy flies the same
    controlled trajectory, so the followers start in the same state.
    """
    lt = evaluator.leader
    leader_xy = np.column_stack([lt.x[t], lt.y[t]])
    followers = {name: evaluator.trace(pol, t)[0][:, :2] for name, pol in policies.items()}
    return leader_xy, followers


def trajectory_figure(leader_xy, followers: Mapping[str, np.ndarray], out_path: str | Path,
                      title: str, marker_every: int = 10, dt: float = 1.0) -> Path:
    """World-frame x–y paths of the leader and followers, markers every ``marker_every`` steps.

    With dt = 1 s per step, ``marker_every = 10`` puts a marker every 10 s, as in the thesis.
    Each marker k of one path is simultaneous with marker k of every other path.
    """
    if marker_every < 1:
        raise ValueError("marker_every must be >= 1")
    lead = _path_xy("leader_xy", leader_xy)
    paths = {"leader": (lead, "k")}
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, xy) in enumerate(followers.items()):
        arr = _path_xy(f"follower {name!r}", xy)
        if arr.shape[0] != lead.shape[0]:
            raise ValueError(f"follower {name!r} has {arr.shape[0]} points, "
                             f"the leader {lead.shape[0]}")
        paths[str(name)] = (arr, colors[i % len(colors)])
    markers = ("o", "s", "D", "v", "P", "X", "^")
    fig, ax = plt.subplots(figsize=(7.0, 6.5))
    for i, (name, (xy, col)) in enumerate(paths.items()):
        # each path's own mark, every marker_every steps, drawn on the line so that its legend entry shows it
        ax.plot(xy[:, 0], xy[:, 1], color=col, lw=1.3 if i == 0 else 1.1,
                ls="-" if i == 0 else "--" if i == 1 else "-.", label=name, zorder=3 - (i > 0),
                marker=markers[i % 7], markevery=marker_every, ms=5, mfc="none", mec=col)
        ax.plot(xy[0, 0], xy[0, 1], ls="none", marker="*", ms=13, color=col, mec="k", mew=0.6,
                zorder=5)
    ax.plot([], [], ls="none", marker="*", ms=11, color="0.6", mec="k", mew=0.6, label="start")
    ax.plot([], [], ls="none", label=f"marks every {marker_every * dt:g} s")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return _save(fig, out_path)


# --- Figure 4.5 / 4.15: QDP curve ------------------------------------------------------------


def qdp_curve_figure(n, gamma_ave, out_path: str | Path, sigma=None,
                     thesis: Mapping[int, float] | None = None,
                     title: str = "Figure 4.5: $\\Gamma_{Ave}$ of QDP policies $F_{DP}(n)$, Exp. I",
                     n_trajectories: int = 1000, logx: bool = False) -> Path:
    """Γ_Ave of F_DP(n) against the number of backups n, the minimum marked.

    ``sigma`` (scalar or one per n) adds a ±σ/√n_trajectories band, the standard error of
    Γ_Ave. ``thesis`` ({n: Γ_Ave}, e.g. :data:`THESIS_TABLE_4_2`) is overlaid as markers.
    Raises ValueError on empty or mismatched input.
    """
    x = _vector("n", n)
    y = _vector("gamma_ave", gamma_ave)
    if x.size != y.size:
        raise ValueError(f"n and gamma_ave differ in length ({x.size} vs {y.size})")
    if np.any(x <= 0):
        raise ValueError("numbers of backups must be > 0")
    if n_trajectories < 1:
        raise ValueError("n_trajectories must be >= 1")
    order = np.argsort(x, kind="stable")
    x, y = x[order], y[order]

    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    if sigma is not None:
        s = np.asarray(sigma, dtype=float)
        if s.ndim == 0:
            s = np.full(x.size, float(s))
        s = _vector("sigma", s)
        if s.size != x.size:
            raise ValueError(f"sigma and n differ in length ({s.size} vs {x.size})")
        if np.any(s < 0):
            raise ValueError("sigma must be >= 0")
        se = s[order] / math.sqrt(n_trajectories)
        ax.fill_between(x, y - se, y + se, color="tab:blue", alpha=0.25, lw=0,
                        label=f"±1 standard error (σ/√{n_trajectories})")
    ax.plot(x, y, color="tab:blue", marker="o", ms=3.5, lw=1.2, label="this reproduction")
    if thesis:
        tx = np.array(sorted(thesis), dtype=float)
        ty = np.array([thesis[k] for k in sorted(thesis)], dtype=float)
        ax.plot(tx, ty, ls="none", marker="x", ms=8, mew=1.8, color="tab:orange",
                label="thesis, Table 4.2")
    k = int(np.argmin(y))
    ax.plot(x[k], y[k], ls="none", marker="o", ms=12, mfc="none", mec="tab:red", mew=1.8,
            label=f"minimum: $F_{{DP}}({x[k]:g})$ = {y[k]:.3f}")
    if logx:
        ax.set_xscale("log")
    ax.set_xlabel("number of DP backups n [–]")
    ax.set_ylabel(GAMMA_LABEL)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return _save(fig, out_path)


# --- learning curves --------------------------------------------------------------------------


def learning_curve_figure(curves: Mapping[str, tuple[np.ndarray, np.ndarray]], out_path: str | Path,
                          benchmark: float | None = None,
                          title: str = "Figure 4.7: learning curves, Exp. I",
                          benchmark_label: str = "$F_{DP}(6)$") -> Path:
    """Γ_Ave (measured at the start of every episode) against episode, one line per learner.

    ``benchmark`` draws a horizontal line labelled ``benchmark_label``.
    """
    if not curves:
        raise ValueError("curves must hold at least one learning curve")
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for name, (ep, ga) in curves.items():
        e = _vector(f"episodes of {name!r}", ep)
        v = _vector(f"gamma_ave of {name!r}", ga)
        if e.size != v.size:
            raise ValueError(f"curve {name!r}: episodes and gamma_ave differ in length")
        ax.plot(e, v, lw=1.2, label=str(name))
    if benchmark is not None:
        if not math.isfinite(benchmark):
            raise ValueError("benchmark must be finite")
        ax.axhline(benchmark, color="k", ls="--", lw=1.0,
                   label=f"{benchmark_label} = {benchmark:.3f}")
    ax.set_xlabel("episode [–]")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # episodes are whole numbers
    ax.set_ylabel(GAMMA_LABEL)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=9)
    return _save(fig, out_path)


# --- Γ distributions --------------------------------------------------------------------------


def box_figure(gammas: Mapping[str, np.ndarray], out_path: str | Path, title: str) -> Path:
    """Box plots of Γ sets (Figures 4.9, 4.12 style); the mean Γ_Ave is shown as a triangle."""
    sets = _gamma_sets(gammas)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(sets) + 2.5), 5.0))
    ax.boxplot(list(sets.values()), showmeans=True, widths=0.6,
               flierprops=dict(marker="+", markersize=4, markeredgecolor="0.4"))
    ax.set_xticks(range(1, len(sets) + 1), list(sets), rotation=20 if len(sets) > 4 else 0)
    ax.set_xlabel("policy")
    ax.set_ylabel(r"$\Upsilon_n$, elements of $\Gamma$ [m]")
    ax.set_title(title)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, out_path)


def ecdf_figure(gammas: Mapping[str, np.ndarray], out_path: str | Path, title: str) -> Path:
    """Empirical CDFs of Γ sets (Figure 4.10 style)."""
    sets = _gamma_sets(gammas)
    fig, ax = plt.subplots(figsize=(7.0, 4.8))
    for name, v in sets.items():
        xs = np.sort(v)
        ps = np.arange(1, xs.size + 1) / xs.size
        ax.step(np.concatenate([[xs[0]], xs]), np.concatenate([[0.0], ps]), where="post", lw=1.3,
                label=f"{name} (mean {v.mean():.3f})")
    ax.set_ylim(0.0, 1.02)
    ax.set_xlabel(r"$\Upsilon_n$ [m]")
    ax.set_ylabel(r"$F(\Upsilon_n)$, empirical CDF [–]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=9)
    return _save(fig, out_path)
