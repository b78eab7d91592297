"""Numerical core of the flocking emulator: model, state, cost, value iteration, learners.

Pure: no I/O and no processes. See docs/model.md for the equation-to-code map.
"""

from .kernel_cache import configure as _configure_kernel_cache

_configure_kernel_cache()  # before any kernel is defined (see swarm/kernel_cache.py)

from .params import M1, M2, MODELS, Cost, Model, RollLoop, model_by_name  # noqa: E402

__all__ = ["M1", "M2", "MODELS", "Cost", "Model", "RollLoop", "model_by_name"]
__version__ = "0.1.0"
