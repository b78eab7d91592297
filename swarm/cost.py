"""The cost (3.7)–(3.10), always taken from the continuous state (open point 3)."""

from __future__ import annotations

import math

import numba as nb


@nb.njit(cache=True, inline="always")
def g(z1, z2, z3, b1, b2, beta):
    """(3.7): g(z) = max{d, b1|z3| / (π(1 + βd))}, d = max{b1 − ρ, 0, ρ − b2} (3.8), ρ (3.10)."""
    rho = math.sqrt(z1 * z1 + z2 * z2)
    d = max(b1 - rho, 0.0, rho - b2)
    return max(d, b1 * abs(z3) / (math.pi * (1.0 + beta * d)))


def g_ref(z1: float, z2: float, z3: float, b1: float = 40.0, b2: float = 65.0, beta: float = 0.05) -> float:
    """Plain reference of (3.7)–(3.10)."""
    rho = math.hypot(z1, z2)
    d = max(b1 - rho, 0.0, rho - b2)
    heading = b1 * abs(z3) / (math.pi * (1 + beta * d))
    return d if d >= heading else heading
