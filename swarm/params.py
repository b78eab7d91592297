"""Parameter sets of the flocking model, as frozen, validated dataclasses.

Defaults are the thesis's Table 4.1 values. Every choice the thesis leaves open
(SPEC.md, "Points the thesis leaves open") is a named field here, documented in
``docs/model.md``. Angles are stored in radians; the degree values of the thesis
appear in the docstrings.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

SEED_MAX = 2 ** 32 - 1
"""The largest seed of a run: the kernels key their random streams by seed × 8 + role in 64-bit
integers (``swarm.rng``), and every command and node refuses a larger one up front."""


def seed_arg(text: str) -> int:
    """An argparse type: a seed, an integer in 0..SEED_MAX."""
    import argparse

    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= v <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"must be in 0..{SEED_MAX}, got {v}")
    return v


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _finite(name: str, value: float) -> None:
    _check(isinstance(value, (int, float)) and math.isfinite(value), f"{name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class RollLoop:
    """Second-order roll loop that generates the error trajectories of (3.6).

    e(τ) obeys ë + 2ζω_n ė + ω_n² e = 0 on τ ∈ [0, 1] s, starting from
    e(0) = r_prev − r (the previous command minus the new one) and a random ė(0).
    Per trajectory, ω_n ~ N(omega_n, omega_n_sd²), ζ ~ N(zeta, zeta_sd²) clipped to
    [zeta_min, zeta_max], and ė(0) ~ N(0, rate0_sd²). See docs/model.md, open point 1.
    """

    omega_n: float = 8.0
    """Nominal undamped natural frequency [rad/s]."""
    omega_n_sd: float = 0.8
    """Per-trajectory spread of ω_n [rad/s]."""
    zeta: float = 0.707
    """Nominal damping ratio (the usual 1/√2 design choice)."""
    zeta_sd: float = 0.07
    """Per-trajectory spread of ζ."""
    zeta_min: float = 0.4
    zeta_max: float = 1.2
    rate0_sd: float = math.radians(5.0)
    """Spread of the initial error rate ė(0) [rad/s]."""
    trajectories: int = 1000
    """Trajectories per command kind (the thesis uses 1000)."""
    quadrature: int = 400
    """Simpson intervals per second used to integrate tan φ(τ) for the heading."""
    seed: int = 2015
    """Seed of the trajectory bank: the bank is part of the environment."""

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite(f.name, getattr(self, f.name))
        _check(self.omega_n > 0 and self.omega_n_sd >= 0, "omega_n must be > 0 and omega_n_sd >= 0")
        _check(0 < self.zeta_min <= self.zeta <= self.zeta_max, "need 0 < zeta_min <= zeta <= zeta_max")
        _check(self.zeta_sd >= 0 and self.rate0_sd >= 0, "spreads must be >= 0")
        _check(isinstance(self.trajectories, int) and self.trajectories >= 1, "trajectories must be an int >= 1")
        _check(isinstance(self.quadrature, int) and self.quadrature >= 20 and self.quadrature % 2 == 0,
               "quadrature must be an even int >= 20")
        _check(isinstance(self.seed, int) and self.seed >= 0, "seed must be an int >= 0")


@dataclass(frozen=True)
class Model:
    """The 4-DoF stochastic kinematics (3.5) and its noise (Table 4.1)."""

    name: str = "M1"
    g: float = 9.8
    """α_g, acceleration of gravity [m/s²]."""
    speed_mean: float = 10.0
    """s̄, nominal airspeed [m/s]."""
    speed_sd: float = 0.8
    """σ_s: s ~ N(s̄, σ_s²), drawn once per 1-s step and held."""
    eta_x_mean: float = 0.0
    """η̄_x [m/s], applied to followers only (M2: 5)."""
    eta_y_mean: float = 0.0
    """η̄_y [m/s] (M2: 5)."""
    eta_psi_mean: float = 0.0
    """η̄_ψ [rad/s] (M2: 0.1π). Table 4.1 calls it η̄_φ; the text says η_ψ."""
    eta_sd: float = 0.0
    """σ_x = σ_y = σ_ψ (M2: 0.01). Drawn once per step and held, like s."""
    substeps: int = 10
    """Fixed sub-steps integrating (3.5) over each 1-s hold (open point 8)."""
    dt: float = 1.0
    """Length of one step, the zero-order hold of the roll command [s]."""
    roll_loop: RollLoop = field(default_factory=RollLoop)

    def __post_init__(self) -> None:
        _check(isinstance(self.name, str) and self.name != "", "model name must be a non-empty string")
        for f in fields(self):
            if f.name not in ("name", "roll_loop"):
                _finite(f.name, getattr(self, f.name))
        _check(self.g > 0, "g must be > 0")
        _check(self.speed_mean > 0 and self.speed_sd >= 0, "speed_mean must be > 0 and speed_sd >= 0")
        _check(self.speed_mean - 6 * self.speed_sd > 0, "speed_mean - 6*speed_sd must stay > 0 (positive airspeed)")
        _check(self.eta_sd >= 0, "eta_sd must be >= 0")
        _check(isinstance(self.substeps, int) and 1 <= self.substeps <= 1000, "substeps must be an int in [1, 1000]")
        _check(self.dt == 1.0, "dt is fixed at 1 s by the thesis (the roll bank spans τ ∈ [0, 1])")
        _check(isinstance(self.roll_loop, RollLoop), "roll_loop must be a RollLoop")

    @property
    def disturbed(self) -> bool:
        return self.eta_sd > 0 or any(v != 0 for v in (self.eta_x_mean, self.eta_y_mean, self.eta_psi_mean))

    def with_(self, **changes: Any) -> Model:
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Model:
        d = dict(d)
        unknown = set(d) - {f.name for f in fields(cls)}
        _check(not unknown, f"unknown model keys: {sorted(unknown)}")
        rl = d.pop("roll_loop", {})
        unknown = set(rl) - {f.name for f in fields(RollLoop)}
        _check(not unknown, f"unknown roll_loop keys: {sorted(unknown)}")
        return cls(roll_loop=RollLoop(**rl), **d)


@dataclass(frozen=True)
class Cost:
    """Cost (3.7)–(3.10): annulus radii b1, b2 [m] and β."""

    b1: float = 40.0
    b2: float = 65.0
    beta: float = 0.05

    def __post_init__(self) -> None:
        for f in fields(self):
            _finite(f.name, getattr(self, f.name))
        _check(0 <= self.b1 < self.b2, "need 0 <= b1 < b2")
        _check(self.beta >= 0, "beta must be >= 0")


M1 = Model(name="M1")
"""Experiment I: stochastic roll and airspeed only (η = 0)."""

M2 = Model(name="M2", eta_x_mean=5.0, eta_y_mean=5.0, eta_psi_mean=0.1 * math.pi, eta_sd=0.01)
"""Experiment II: also disturbances η on the followers only (Table 4.1)."""

MODELS: dict[str, Model] = {"M1": M1, "M2": M2}


def model_by_name(name: str, **changes: Any) -> Model:
    """Look up a preset (case-insensitive) and apply overrides, with a clear error."""
    key = name.upper()
    if key not in MODELS:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}")
    return replace(MODELS[key], **changes) if changes else MODELS[key]
