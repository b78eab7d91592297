"""Where numba keeps the compiled kernels: a directory named by the sources.

numba's ``cache=True`` checks only the source file of the cached function itself. A kernel
that inlines a helper from another module (``evaluation.gamma.fly_one`` inlines
``swarm.policy.greedy_action``, the episode kernels inline ``swarm.peng`` and ``swarm.cost``)
would go on running the old helper after that module changed, silently. So every kernel
cache lives in a directory keyed by a hash of all the sources that define kernels
(``swarm/``, ``evaluation/``, ``shared/``): any change to any of them starts a fresh cache.

The directory is ``$FLOCK_NUMBA_CACHE/<hash>`` (default ``~/.cache/flocking-swarm/numba``).
``NUMBA_CACHE_DIR``, when set, is used unchanged instead. Caches of older sources stay
behind until removed by hand.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("swarm", "evaluation", "shared")


def source_hash() -> str:
    """A short hash of every .py file of the packages that define kernels."""
    h = hashlib.sha256()
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).glob("*.py")):
            h.update(f"{pkg}/{f.name}\0".encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    base = os.environ.get("FLOCK_NUMBA_CACHE") or Path.home() / ".cache" / "flocking-swarm" / "numba"
    return Path(base) / source_hash()


def configure() -> str | None:
    """Point numba's kernel cache at :func:`cache_dir` (before any kernel is defined); returns
    the directory, or None when ``NUMBA_CACHE_DIR`` decides."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return None
    d = str(cache_dir())
    os.environ["NUMBA_CACHE_DIR"] = d  # for processes started from this one, before numba loads
    import numba

    numba.config.CACHE_DIR = d  # numba may already be loaded: its locators read this at decoration
    return d
