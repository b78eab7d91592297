"""numba's kernel cache lives in a directory keyed by every kernel-defining source, so that a
changed helper inlined from another module can never leave a stale compiled kernel behind."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from swarm import kernel_cache


def _fake_root(tmp_path: Path) -> Path:
    for pkg in kernel_cache.PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "a.py").write_text(f"# {pkg}\n")
    return tmp_path


def test_the_cache_directory_changes_with_any_kernel_source(tmp_path, monkeypatch):
    monkeypatch.setattr(kernel_cache, "ROOT", _fake_root(tmp_path))
    h0 = kernel_cache.source_hash()
    assert h0 == kernel_cache.source_hash()  # deterministic
    (tmp_path / "evaluation" / "a.py").write_text("# evaluation, changed\n")
    h1 = kernel_cache.source_hash()
    (tmp_path / "shared" / "b.py").write_text("# a new module\n")
    h2 = kernel_cache.source_hash()
    assert len({h0, h1, h2}) == 3
    monkeypatch.setenv("FLOCK_NUMBA_CACHE", str(tmp_path / "cache"))
    assert kernel_cache.cache_dir() == tmp_path / "cache" / h2


def test_kernels_are_cached_in_that_directory_and_numba_cache_dir_wins(tmp_path):
    code = ("import numba, swarm\nfrom swarm.cost import g\nfrom swarm import kernel_cache\n"
            "g(1.0, 2.0, 0.1, 1.0, 1.0, 1.0)\nprint(numba.config.CACHE_DIR)\n")
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["FLOCK_NUMBA_CACHE"] = str(tmp_path / "flock")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    d = Path(r.stdout.strip().splitlines()[-1])
    assert d == tmp_path / "flock" / kernel_cache.source_hash()
    assert list(d.rglob("*.nbi")), "no kernel was cached there"
    env["NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert Path(r.stdout.strip().splitlines()[-1]) == tmp_path / "mine"
    assert list((tmp_path / "mine").rglob("*.nbi"))
