"""Learning with a lossy leader → follower link, in process (issue 5, Experiment III's learning part).

Q-flocking as the follower nodes of the emulator run it, without Zenoh: the followers are
split into ``groups`` batches, as `swarm up --followers G --count N/G` splits them into G
processes, and each batch receives the leader's broadcast through its own seeded
:class:`shared.faults.FaultyLink`. Every tick the batch acts on what it believes about the
leader (:func:`swarm.staleness.believe`: hold the newest broadcast, or dead-reckon it) and
learns from its own, true, state. This is the code path of ``nodes/follower.py``
(:class:`swarm.lockstep.FollowerBatch`, the same link and belief), so with a clean link it is
the in-process trainer's Q-flocking, and with a lossy one it is the same kind of learning as the
emulator's followers', without the cost of one message per UAV and tick. The loss draws are
not the emulator's, draw for draw: a link here is named ``leader->follower-g`` where a node's
is ``leader/state@<node>``, and the draws are seeded by the link's name.

As in the node, the first broadcast of an episode is always known (it is where the episode
starts), and the cost and the TD update always use the follower's true state relative to the
leader's true state: only the state the policy acts on is stale.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from shared.faults import FaultyLink, LinkFaults
from swarm.lockstep import FollowerBatch
from swarm.params import Model
from swarm.staleness import STRATEGIES, believe, nominal_rows
from swarm.trainer import LEADER, LearnerConfig, Trainer

_FIELDS = ("x", "y", "psi", "roll", "command")


@dataclass
class LossyResult:
    q: np.ndarray
    curve: list[dict]
    link: dict[str, int]
    """Summed counters of every group's link (offered, dropped, delivered, ...)."""
    mean_staleness: float
    seconds: float
    episodes: int
    interrupted: bool = False
    online_updates: list[int] = field(default_factory=list)


def burst_faults(mean_loss: float, burst: float = 5.0) -> LinkFaults:
    """Gilbert–Elliott loss with long-run rate ``mean_loss`` and mean burst length ``burst`` messages
    (every message lost in the bad state, none in the good one)."""
    if not 0 < mean_loss < 1 or not burst >= 1:
        raise ValueError("need 0 < mean_loss < 1 and a mean burst length >= 1")
    p_bg = 1.0 / burst
    return LinkFaults(p_gb=mean_loss * p_bg / (1.0 - mean_loss), p_bg=p_bg, loss_good=0.0, loss_bad=1.0)


def train_lossy(model: Model, cfg: LearnerConfig, evaluator, faults: LinkFaults | None, strategy: str = "hold",
                groups: int = 5, fault_seed: int = 0, stride: int = 10,
                progress: Callable[[str], None] | None = None, should_stop: Callable[[], bool] | None = None,
                label: str = "") -> LossyResult:
    """Q-flocking (cfg.algorithm must be 'q') for cfg.episodes episodes with the leader's
    broadcast through ``faults`` (None: a clean link); Γ_Ave every ``stride`` episodes."""
    if cfg.algorithm != "q":
        raise ValueError("lossy learning runs Q-flocking (algorithm 'q')")
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {sorted(STRATEGIES)}, got {strategy!r}")
    if not (isinstance(groups, int) and 1 <= groups <= cfg.online_followers):
        raise ValueError("groups must be an int between 1 and the number of followers")
    if stride < 1:
        raise ValueError("stride must be >= 1")
    say = progress or (lambda s: None)
    tr = Trainer(model, cfg, bank=evaluator.bank if evaluator.model == model else None)
    rows = nominal_rows(tr.bank.tan_integral)
    chunks = np.array_split(np.arange(cfg.online_followers), groups)
    batches = [FollowerBatch(tr, ids, tr.flat) for ids in chunks]
    links = [FaultyLink(f"leader->follower-{g}", faults or LinkFaults(), seed=fault_seed) for g in range(groups)]
    curve: list[dict] = []
    updates: list[int] = []
    stale_sum = stale_n = 0
    t0 = time.perf_counter()

    def evaluate(e: int) -> None:
        g = evaluator.gamma_q(tr.q)
        curve.append({"episode": e, "gamma_ave": float(g.mean()), "sigma": float(g.std(ddof=1))})

    e = 0
    interrupted = False
    for e in range(cfg.episodes):
        if should_stop is not None and should_stop():
            interrupted = True
            break
        if e % stride == 0:
            evaluate(e)
        tr.episode = e
        lead = tr._fly_leader(LEADER, use_model=False)  # the leader node's flight
        msgs = [{"episode": e, "tick": k, **dict(zip(_FIELDS, (float(r[0]), float(r[1]), float(r[2]), int(r[3]),
                                                               int(r[4])), strict=True))}
                for k, r in enumerate(lead)]
        newest = [msgs[0]] * groups
        n_up = 0
        for b in batches:
            b.begin(e, lead[0, 0], lead[0, 1], lead[0, 2])
        for k in range(cfg.steps + 1):
            for g, (b, link) in enumerate(zip(batches, links, strict=True)):
                if k > 0:  # the link's time runs on across episodes, as a follower node's does
                    t_run = float(e * (cfg.steps + 1) + k)
                    now = t_run if link.faults.unit == "ticks" else t_run * 1000.0  # one tick = 1 s
                    link.send(msgs[k], now)
                    for m in link.due(now):
                        if m["episode"] == e and m["tick"] > newest[g]["tick"]:
                            newest[g] = m
                est, stale = believe(newest[g], k, strategy, rows, model.g, model.speed_mean)
                stale_sum += stale
                stale_n += 1
                n_up += b.step(k, *est)
        updates.append(n_up)
        done = e + 1
        if done == 1 or done % max(1, cfg.episodes // 20) == 0 or done == cfg.episodes:
            # the curve's latest point, measured at the start of its episode (every stride-th)
            last = f"{curve[-1]['gamma_ave']:8.3f} at the start of episode {curve[-1]['episode']}" if curve else "-"
            el = time.perf_counter() - t0
            say(f"  {label:>24s} episode {done:5d}/{cfg.episodes} flown  Γ_Ave {last}  updates {n_up:,}  "
                f"[{el:.0f} s, ~{el / done * (cfg.episodes - done):.0f} s left]")
    else:
        e = cfg.episodes
    if not interrupted:
        evaluate(cfg.episodes)
    total: Counter = Counter()
    for link in links:
        total.update(link.counters)
    return LossyResult(q=tr.q, curve=curve, link=dict(total), mean_staleness=stale_sum / max(1, stale_n),
                       seconds=time.perf_counter() - t0, episodes=e, interrupted=interrupted,
                       online_updates=updates)
