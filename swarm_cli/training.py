"""Running a learner with evaluation, progress, a clean Ctrl-C stop and a saved result.

Shared by ``swarm train`` and ``swarm reproduce``.
"""

from __future__ import annotations

import os
import signal
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from swarm.params import Model
from swarm.trainer import EpisodeReport, LearnerConfig, Trainer, episodes_to_benchmark

from .storage import PolicyFileError, save_q


class StopFlag:
    """Turns the first Ctrl-C into a request to stop after the current episode."""

    def __init__(self) -> None:
        self.stop = False
        self._old = None

    def __enter__(self) -> StopFlag:
        def handler(signum, frame):  # noqa: ARG001
            if self.stop:  # a second Ctrl-C aborts at once
                raise KeyboardInterrupt
            self.stop = True

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not in the main thread
            self._old = None
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


@dataclass
class TrainResult:
    q: np.ndarray
    curve: list[dict]
    reports: list[dict]
    interrupted: bool
    seconds: float
    episodes: int


def train(model: Model, cfg: LearnerConfig, evaluator, q0: np.ndarray | None = None, stride: int = 1,
          progress: Callable[[str], None] | None = None, stop: StopFlag | None = None,
          label: str | None = None) -> TrainResult:
    """Train with Γ evaluation every ``stride`` episodes; stops early when ``stop.stop`` is set."""
    say = progress or (lambda s: None)
    label = label or cfg.label
    tr = Trainer(model, cfg, q=None if q0 is None else q0.copy(), bank=evaluator.bank
                 if evaluator.model == model else None)
    reports: list[dict] = []
    t0 = time.perf_counter()
    last = {"gamma_ave": float("nan")}

    def evaluate(q: np.ndarray) -> tuple[float, float]:
        g = evaluator.gamma_q(q)
        return float(g.mean()), float(g.std(ddof=1))

    def on_episode(rep: EpisodeReport, point: dict | None) -> None:
        if point is not None:
            last.update(point)
        reports.append({k: getattr(rep, k) for k in rep.__dataclass_fields__})
        e = rep.episode + 1
        if e == 1 or e % max(1, cfg.episodes // 50) == 0 or e == cfg.episodes:
            planner = ""
            if cfg.algorithm == "dyna":
                planner = (f"  planner {rep.planner_followers:,} in {rep.planner_seconds:.2f} s"
                           + ("" if rep.planner_complete else " (budget hit)"))
            elapsed = time.perf_counter() - t0
            eta = elapsed / e * (cfg.episodes - e)
            say(f"  {label:>14s} episode {e:5d}/{cfg.episodes}  Γ_Ave {last['gamma_ave']:9.3f}  "
                f"on-line updates {rep.online_updates:,}{planner}  [{elapsed:.0f} s, ~{eta:.0f} s left]")

    curve = tr.run(evaluate, stride=stride, on_episode=on_episode,
                   should_stop=(lambda: stop.stop) if stop is not None else None)
    interrupted = tr.episode < cfg.episodes
    cut = sum(not r["planner_complete"] for r in reports) if cfg.algorithm == "dyna" else 0
    if cut:
        say(f"  {label:>14s} warning: the planner's budget ({cfg.planner_budget:g} s) cut {cut} of "
            f"{len(reports)} passes short; how far each got depends on the machine's speed and load, so this "
            "run will not repeat exactly, even with --threads 1")
    return TrainResult(q=tr.q, curve=curve, reports=reports, interrupted=interrupted,
                       seconds=time.perf_counter() - t0, episodes=tr.episode)


def result_meta(model: Model, cfg: LearnerConfig, res: TrainResult, evaluator, extra: dict[str, Any] | None = None,
                benchmark: float | None = None) -> dict[str, Any]:
    es = evaluator.evalset
    rep = res.reports
    meta = {"kind": "learned", "name": cfg.label, "model": model.to_dict(), "learner": cfg.to_dict(),
            "episodes_done": res.episodes, "interrupted": res.interrupted, "seconds": res.seconds,
            "curve": res.curve, "evalset": {"seed": es.seed, "trajectories": es.n, "steps": es.steps,
                                            "start": es.start},
            "planner_followers": [r["planner_followers"] for r in rep] if cfg.algorithm == "dyna" else None,
            "online_updates": [r["online_updates"] for r in rep]}
    if benchmark is not None:
        meta["benchmark"] = benchmark
        meta["episodes_to_benchmark"] = episodes_to_benchmark(res.curve, benchmark)
    if extra:
        meta.update(extra)
    return meta


def save_result(path: Path, model: Model, cfg: LearnerConfig, res: TrainResult, evaluator, force: bool = False,
                extra: dict[str, Any] | None = None, benchmark: float | None = None) -> Path:
    """Save what was learned, atomically; Ctrl-C is ignored while the file is written, so that a
    second one (after the one that stopped the training) cannot throw the table away."""
    meta = result_meta(model, cfg, res, evaluator, extra, benchmark)
    try:
        old = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not in the main thread
        old = None
    try:
        return save_q(path, res.q, meta, force=force)
    finally:
        if old is not None:
            signal.signal(signal.SIGINT, old)


def check_writable(path: Path, force: bool) -> None:
    """Before training: the output can be written (its folder made, a file created in it) and is
    not there already unless ``force``; else PolicyFileError. Nothing is left behind."""
    path = Path(path)
    if path.exists() and not force:
        raise PolicyFileError(f"{path} exists; pass --force to replace it")
    if path.is_dir():
        raise PolicyFileError(f"{path} is a folder")
    check_folder(path.parent, f"cannot write {path}")


def check_folder(folder: Path, what: str | None = None) -> None:
    """``folder`` can be made (no ancestor is a file) and takes files (one is created and removed
    in it); else PolicyFileError, which starts with ``what``. Nothing is left behind: the folders
    made for the probe are removed again, the write that follows makes them."""
    folder = Path(folder)
    what = what or f"cannot write into {folder}"
    for parent in (folder, *folder.parents):
        if parent.exists() and not parent.is_dir():
            raise PolicyFileError(f"{what}: {parent} is not a folder")
    made = [p for p in (folder, *folder.parents) if not p.exists()]  # deepest first
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".", suffix=".probe", dir=folder)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise PolicyFileError(f"{what}: {exc.strerror or exc}") from None
    finally:
        for made_folder in made:
            try:
                made_folder.rmdir()
            except OSError:
                break


def rescue_path(path: Path) -> Path:
    """Where what was learned goes when ``path`` cannot be written after all: beside it if that
    folder takes files, else in the current folder, under a name that is not taken."""
    path = Path(path)
    name = f"{path.stem}.unsaved-{os.getpid()}.npz"
    for folder in (path.parent, Path.cwd(), Path(tempfile.gettempdir())):
        if folder.is_dir() and os.access(folder, os.W_OK):
            return folder / name
    return Path(tempfile.gettempdir()) / name
