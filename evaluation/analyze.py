"""Analysis of a swarm recording (the MCAP file written by ``nodes/recorder.py``).

- :func:`read_recording` (``evaluation.recording``): every message of the file, per topic,
  decoded, from complete, cut and damaged files alike.
- :func:`analyze`: the Γ_Ave series as published by the evaluator, message rates per topic
  and per node, gaps in the tick streams, the counters of every link where each node
  receives (faults injected and observed, ``link_counts`` messages), and (with ``out_dir``)
  the learning-curve and trajectory plots.
- :func:`format_report` (``evaluation.report``): the result as text.

``python -m evaluation.analyze FILE.mcap [--out DIR] [--json]`` is ``swarm analyze``.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

from shared.faults import COUNTERS

from .recording import Progress, Recording, TopicData, read_recording, read_recordings
from .report import format_report

__all__ = ["Recording", "TopicData", "analyze", "clock_flights", "episode_coverage", "episode_paths", "format_report",
           "link_table", "read_recording", "read_recordings", "write_plots"]

MAX_JUMPS = 50
"""Tick jumps listed per topic (all are counted)."""


# --- analysis -----------------------------------------------------------------------------
def clock_flights(rec: Recording) -> tuple[dict[int, list[tuple[int, bool]]], int | None]:
    """The flights of every episode by the recorded clock: episode → [(log time of its 'start',
    whether an 'end' of that episode followed before the next 'start')], in time order (a leader
    restarted with --resume flies its interrupted episode again), and the run's steps (None
    without a clock)."""
    starts: dict[int, list[int]] = defaultdict(list)
    ends: dict[int, list[int]] = defaultdict(list)
    steps = None
    for td in rec.topics.values():
        if td.schema != "clock":
            continue
        for t, m in td.messages:
            e, phase = m.get("episode"), m.get("phase")
            if not isinstance(e, int):
                continue
            if isinstance(m.get("steps"), int):
                steps = m["steps"]
            if phase == "start":
                starts[e].append(t)
            elif phase == "end":
                ends[e].append(t)
    flights: dict[int, list[tuple[int, bool]]] = {}
    for e, ts in starts.items():
        ts = sorted(ts)
        flights[e] = [(t, any(t <= te < (ts[i + 1] if i + 1 < len(ts) else float("inf")) for te in ends.get(e, ())))
                      for i, t in enumerate(ts)]
    return flights, steps


def episode_coverage(rec: Recording, flights: dict[int, list[tuple[int, bool]]]) -> dict[str, Any] | None:
    """Which of the run's episodes the recording holds, by the recorded clock and the leader's
    broadcasts: ``first``, ``last`` (the episodes of the first and last message), ``started``
    (episodes whose clock 'start' was recorded), ``partial`` (episodes with leader broadcasts but
    no recorded start: the recording began, or resumed, inside them), ``missing`` (episodes
    between first and last of which nothing was recorded), ``run_episodes`` (the clock's
    ``episodes`` field), ``done`` (the clock's 'done' was recorded), ``begins_late`` (the first
    episode is not 0), ``ends_early`` (no 'done': the recording stops before the run's end),
    ``stopped_after`` (the episodes flown by the 'done': a stopped leader's 'done' names fewer than
    the run's) with ``stopped_early``, and ``cut`` (episodes whose last recorded flight started but
    has no recorded end). None without clock or leader messages."""
    run_episodes = None
    done = False
    stopped_after = None
    for td in rec.topics.values():
        if td.schema == "clock":
            for _, m in td.messages:
                if isinstance(m.get("episodes"), int):
                    run_episodes = m["episodes"]
                if m.get("phase") == "done":
                    done = True
                    if isinstance(m.get("episode"), int):
                        stopped_after = m["episode"]
    seen = {m["episode"] for td in rec.topics.values() if td.schema == "leader_state" for _, m in td.messages
            if isinstance(m.get("episode"), int)}
    started = set(flights)
    held = seen | started
    if not held:
        return None
    first, last = min(held), max(held)
    missing = [e for e in range(first, last + 1) if e not in held]
    return {"first": first, "last": last, "started": len(started), "partial": sorted(seen - started),
            "missing": missing, "run_episodes": run_episodes, "done": done, "begins_late": first > 0,
            "ends_early": not done, "stopped_after": stopped_after,
            "stopped_early": stopped_after is not None and run_episodes is not None and stopped_after < run_episodes,
            "cut": sorted(e for e, fl in flights.items() if not fl[-1][1])}


def _expected_range(schema: str | None, steps: int | None, ended: bool) -> tuple[int | None, int | None]:
    """The ticks a stream must hold in one flight of an episode, (first, last), None where it
    need not: every stream that flies from the episode's first tick starts at 0 (a follower
    that joins mid-episode sends nothing until the next one), and in a flight that reached its
    end every stream runs to it: the leader's state, every follower's states and
    acknowledgements to T, the transitions to T − 1 (a follower node's UAVs fly the whole
    episode, learning or not, ``LearnerConfig.fly_out``)."""
    if schema not in ("leader_state", "transition", "ack", "follower_state"):
        return None, None
    last = None
    if ended and steps is not None:
        last = steps - 1 if schema == "transition" else steps
    return 0, last


def _tick_gaps(messages: list[tuple[int, dict[str, Any]]], schema: str | None = None,
               flights: dict[int, list[tuple[int, bool]]] | None = None, steps: int | None = None,
               departures: list[int] | None = None) -> dict[str, Any]:
    """Missing ticks of a stream of messages carrying ``episode`` and ``tick``; streams of
    several UAVs (``follower``/``agent`` fields) are followed separately.

    With the recorded clock (``flights``, ``steps``: :func:`clock_flights`) each episode's
    messages are split into the flights of that episode by their log times, so a re-flown
    episode is counted as a second flight and not as duplicates, and a flight's first and last
    ticks are checked where the stream must hold them (:func:`_expected_range`): ticks lost at
    either end, and leader streams of a flight with no message at all, are missing ticks too.
    Without a clock only the ticks between the first and last seen are checked.

    ``departures`` (log times at which the sending node's liveliness token went, for a follower
    node's streams): a stream that stops because its node left (killed, or stopped) owes nothing
    after its last message of that flight; such ends are listed as ``left`` ({episode, after, back},
    and flight, follower), not counted missing; ``back`` is where the stream's next message is
    ({episode, tick}: the node came back, e.g. restarted), or None."""
    flights = flights or {}
    by_uav: dict[tuple, list[tuple[int, int, int]]] = {}  # (agent, follower) -> (t, episode, tick), once needed
    starts_all = sorted(t for fls in flights.values() for t, _ in fls)
    groups: dict[tuple, list[tuple[int, int]]] = defaultdict(list)
    for t, m in messages:
        e = m["episode"]
        starts = [ts for ts, _ in flights.get(e, ())]
        fl = max(0, bisect.bisect_right(starts, t) - 1)
        groups[(e, fl, m.get("agent"), m.get("follower"))].append((t, m["tick"]))
    # the leader's streams (its state, its transitions) owe every flight its ticks: a flight they
    # missed entirely is all missing; a follower's streams owe none (it may have left or joined late)
    owing = schema == "leader_state" or (schema == "transition" and {m.get("agent") for _, m in messages} == {"leader"})
    if owing and steps is not None:
        agent, follower = (None, None) if schema == "leader_state" else ("leader", 0)
        for e, fls in flights.items():
            for fl in range(len(fls)):
                if not any(k[:3] == (e, fl, agent) for k in groups):
                    groups[(e, fl, agent, follower)] = []
    missing = dup = back = 0
    jumps: list[dict[str, Any]] = []
    left: list[dict[str, Any]] = []

    def jump(episode: int, fl: int, follower: Any, a: int, b: int) -> None:
        nonlocal missing
        missing += b - a - 1
        if len(jumps) < MAX_JUMPS:
            j = {"episode": episode, "after": a, "before": b, "missing": b - a - 1}
            if follower is not None:
                j["follower"] = follower
            if fl:
                j["flight"] = fl
            jumps.append(j)

    for (episode, fl, agent, follower), seen in sorted(groups.items(), key=lambda kv: repr(kv[0])):
        ticks = [tick for _, tick in seen]
        prev = None
        for tk in ticks:
            if prev is not None and tk < prev:
                back += 1
            prev = tk
        uniq = sorted(set(ticks))
        dup += len(ticks) - len(uniq)
        fls = flights.get(episode)
        ended = bool(fls) and fls[min(fl, len(fls) - 1)][1]
        first, last = _expected_range(schema, steps, ended) if fls else (None, None)
        if not uniq:
            if last is not None:
                jump(episode, fl, follower, -1, last + 1)
            continue
        if first is not None and uniq[0] > first:
            jump(episode, fl, follower, first - 1, uniq[0])
        for a, b in zip(uniq, uniq[1:], strict=False):
            if b - a > 1:
                jump(episode, fl, follower, a, b)
        if last is not None and uniq[-1] < last:
            t_last = max(t for t, _ in seen)
            t_next = starts_all[bisect.bisect_right(starts_all, t_last)] if starts_all and \
                t_last < starts_all[-1] else float("inf")
            if any(t_last <= d < t_next for d in departures or ()):  # its node left: not a loss
                if len(left) < MAX_JUMPS:
                    if not by_uav:
                        for t, m in messages:
                            by_uav.setdefault((m.get("agent"), m.get("follower")), []).append(
                                (t, m["episode"], m["tick"]))
                        for v in by_uav.values():
                            v.sort()
                    later = by_uav[(agent, follower)]
                    i = bisect.bisect_right(later, (t_last, float("inf"), float("inf")))
                    again = {"episode": later[i][1], "tick": later[i][2]} if i < len(later) else None
                    item = {"episode": episode, "after": uniq[-1], "back": again}
                    if follower is not None:
                        item["follower"] = follower
                    if fl:
                        item["flight"] = fl
                    left.append(item)
            else:
                jump(episode, fl, follower, uniq[-1], last + 1)
    out = {"missing_ticks": missing, "jumps": jumps, "duplicates": dup, "out_of_order": back}
    if left:
        out["left"] = left
    return out


def _is_tick(m: dict[str, Any]) -> bool:
    """A message of a tick stream: integer ``episode`` and ``tick`` (as every schema of the project has them)."""
    return all(isinstance(m.get(k), int) and not isinstance(m.get(k), bool) for k in ("episode", "tick"))


def _rate(times: list[int]) -> float | None:
    """Messages per second over a stream's log times (ns, any order): (count − 1) / span, the
    intervals per second; None below two messages or over a zero span."""
    if len(times) < 2:
        return None
    span = (max(times) - min(times)) / 1e9
    return (len(times) - 1) / span if span > 0 else None


def _max_gap(times: list[int]) -> float | None:
    if len(times) < 2:
        return None
    return max(b - a for a, b in zip(times, times[1:], strict=False)) / 1e9


def _names_by_role(rec: Recording) -> dict[str, set[str]]:
    """Role → the names of the nodes of that role, from the recorded status messages."""
    out: dict[str, set[str]] = defaultdict(set)
    for td in rec.topics.values():
        if td.schema == "status":
            for _, m in td.messages:
                if isinstance(m.get("role"), str) and isinstance(m.get("node"), str):
                    out[m["role"]].add(m["node"])
    return out


def _resolve_node(node: str | None, by_role: dict[str, set[str]]) -> str | None:
    """The node of a topic: a key of the leader's or the evaluator's own (``leader``/...,
    ``clock``, ``eval/``) names a role, not a node; it is the one node of that role when the
    status messages name exactly one (a node started without --node is ``<role>-<pid>``)."""
    names = by_role.get(node or "", set())
    if node in ("leader", "evaluator") and len(names) == 1:
        return next(iter(names))
    return node


def analyze(path: str | Path | Recording | list[str | Path], out_dir: str | Path | None = None,
            episode: int | None = None, progress: Progress | None = None) -> dict[str, Any]:
    """Analyse a recording (a path, several paths of one run's files, read as one by
    :func:`read_recordings`, or a :class:`Recording` already read).

    Returns a dict: ``gamma`` (the Γ_Ave series as published: {episode, gamma_ave, sigma, n}),
    ``topics`` (topic → {count, rate_hz, node, schema}; ``rate_hz`` is (count − 1) / span of the
    log times, the intervals per second, None below two messages), ``node_rates`` (node → the
    same rate over all the node's messages), ``damaged`` (:attr:`Recording.skipped`: records
    skipped as unreadable), ``orphans`` (messages left out because their channel's definition was
    not read), ``nodes`` (node → messages,
    each message counted for the node it names in its ``node`` field, else for the topic's node:
    the node segment of its key, or for the leader's and the evaluator's own keys the one node of
    that role the status messages name), ``gaps`` (topic → {max_gap_s, and for tick streams
    missing_ticks, jumps, duplicates, out_of_order}: :func:`_tick_gaps`, by the flights of the
    recorded clock),
    ``episodes`` (:func:`episode_coverage`: which of the run's episodes the file holds; episodes missing
    between its first and last count as missing ticks of the leader's streams),
    ``truncated``, ``error``, ``runs``, ``duration_s``, ``messages``, ``liveliness``, ``links``
    (:func:`link_table`) and, with ``out_dir``, ``plots`` (name → PNG path). ``episode`` selects the episode of the
    trajectory plot (default: the last one recorded). ``progress`` is given the reading's
    progress (:func:`evaluation.recording.read_recording`).
    """
    if isinstance(path, Recording):
        rec = path
    else:
        rec = read_recordings(list(path) if isinstance(path, (list, tuple)) else [path], progress)
    topics: dict[str, Any] = {}
    nodes: Counter = Counter()
    node_times: dict[str, list[int]] = defaultdict(list)
    gaps: dict[str, Any] = {}
    runs: set[str] = set()
    gamma: list[dict[str, Any]] = []
    liveliness: list[dict[str, Any]] = []
    t_min: int | None = None
    t_max: int | None = None
    flights, steps = clock_flights(rec)
    coverage = episode_coverage(rec, flights)
    owed = dict(flights)  # the flights each stream owes ticks to
    if coverage:
        last = coverage["last"]
        for e in coverage["missing"]:  # nothing of it recorded: the leader's streams owe all its ticks
            owed[e] = [(0, True)]
        for e in coverage["partial"]:  # its start lost (a recorder's outage), not where the recording began
            if e != coverage["first"]:
                owed[e] = [(0, e < last)]
        for e, fls in flights.items():  # its end lost, but later episodes were flown: it ended
            if fls and not fls[-1][1] and e < last:
                owed[e] = [*fls[:-1], (fls[-1][0], True)]
    by_role = _names_by_role(rec)
    departures: dict[str, list[int]] = defaultdict(list)  # follower node -> log times its token went
    for td in rec.topics.values():
        if td.schema == "liveliness":
            for t, m in td.messages:
                parts = str(m.get("key", "")).split("/")
                if m.get("kind") == "delete" and len(parts) == 5 and parts[2:4] == ["alive", "follower"]:
                    departures[parts[4]].append(t)
    for name, td in sorted(rec.topics.items()):
        times = [t for t, _ in td.messages]
        n = len(times)
        node = _resolve_node(td.node, by_role)
        topics[name] = {"count": n, "rate_hz": _rate(times), "node": node, "schema": td.schema}
        if n:
            t_min = times[0] if t_min is None else min(t_min, times[0])
            t_max = times[-1] if t_max is None else max(t_max, times[-1])
        parts = name.split("/")
        if len(parts) >= 2 and parts[0] == "flock":
            runs.add(parts[1])
        runs.update(m["run"] for _, m in td.messages if isinstance(m.get("run"), str))
        if node is not None:  # each message by the node it names, if it names one
            for t, m in td.messages:
                sender = m.get("node")
                who = sender if isinstance(sender, str) and sender else node
                nodes[who] += 1
                node_times[who].append(t)
        g: dict[str, Any] = {"max_gap_s": _max_gap(times)}
        # tick streams (the clock's ticks mark episode phases, not a stream)
        if n and td.schema != "clock" and all(_is_tick(m) for _, m in td.messages):
            g.update(_tick_gaps(td.messages, td.schema, owed, steps,
                                departures.get(td.node) if td.topic.split("/")[2:3] == ["follower"] else None))
        gaps[name] = g
        if td.schema == "gamma":
            gamma.extend({k: m[k] for k in ("episode", "gamma_ave", "sigma", "n")} for _, m in td.messages)
        if td.schema == "liveliness":
            liveliness.extend(m for _, m in td.messages)
    result: dict[str, Any] = {
        "path": str(rec.path), "files": rec.parts, "truncated": rec.truncated, "error": rec.error,
        "runs": sorted(runs),
        "messages": rec.message_count, "duration_s": ((t_max - t_min) / 1e9 if t_min is not None else 0.0),
        "gamma": gamma, "topics": topics, "nodes": dict(sorted(nodes.items())),
        "node_rates": {who: _rate(node_times[who]) for who in sorted(nodes)}, "gaps": gaps,
        "staleness": staleness_table(rec), "tick_timeouts": tick_timeouts(rec),
        "liveliness": liveliness, "links": link_table(rec), "damaged": rec.skipped, "orphans": rec.orphans,
        "episodes": coverage,
        "invalid": {name: {"count": td.invalid, "first": td.first_invalid} for name, td in sorted(rec.topics.items())
                    if td.invalid},
    }
    if out_dir is not None:
        try:
            result["plots"] = write_plots(rec, Path(out_dir), gamma, episode, flights)
        except OSError as exc:  # the analysis stands without its pictures
            result["plots"] = {}
            result["plot_error"] = f"cannot write the plots into {out_dir}: {exc.strerror or exc}"
    return result


def staleness_table(rec: Recording) -> dict[str, dict[str, int]]:
    """What each follower node flew on: node → {staleness → number of its UAVs' states}, the
    staleness of a ``follower_state`` being how many ticks old the leader's newest broadcast was
    when the state was built (0: this tick's; more where the leader's broadcasts were lost or
    late: docs/emulator.md, "Faults on any link")."""
    table: dict[str, Counter] = defaultdict(Counter)
    for td in rec.topics.values():
        if td.schema == "follower_state":
            for _, m in td.messages:
                if isinstance(m.get("staleness"), int):
                    table[m.get("node") or td.node or "?"][m["staleness"]] += 1
    return {node: {str(s): n for s, n in sorted(c.items())} for node, c in sorted(table.items())}


def tick_timeouts(rec: Recording) -> dict[str, int]:
    """Leader node → the lockstep ticks that ended at their deadline with some acknowledgement
    missing, by the ``tick_timeouts`` counter of its status messages: the last of each of its
    processes, summed (a leader restarted with --resume counts afresh)."""
    last: dict[tuple[str, Any], int] = {}
    for td in rec.topics.values():
        if td.schema == "status":
            for _, m in td.messages:
                v = (m.get("counters") or {}).get("tick_timeouts")
                if m.get("role") == "leader" and isinstance(v, int | float):
                    last[(m["node"], m.get("pid"))] = int(v)
    out: dict[str, int] = defaultdict(int)
    for (node, _), v in last.items():
        out[node] += v
    return dict(sorted(out.items()))


def link_table(rec: Recording) -> list[dict[str, Any]]:
    """Every link of the run as its receivers last reported it: one row per (receiving node,
    key) with the counters of ``link_counts`` (offered, dropped, delivered, duplicated,
    reordered, delayed, pending, seen_duplicates, seen_out_of_order, exempt), and ``node``,
    ``role``, ``seed``, ``final`` (every process of the node made its report as it left),
    ``processes`` (the node's processes that reported the link: more than one if it was
    restarted, each counting afresh, so the row sums the last report of each), ``unfinished``
    (of them, those without a report made as they left: a killed process, whose counts since its
    last report, at most a second's, are missing), ``recorded`` (messages of that key in the
    recording: what was sent, as the never-faulted recorder received it), ``loss_rate`` (dropped
    / offered: exempt messages, which bypass the faults, are not offered) and ``balanced``
    (offered − dropped + duplicated = delivered + pending, which every consistent report
    satisfies). Reports without a pid (recordings made before 2026-12-14) count as one process."""
    latest: dict[tuple[str, str, Any], dict[str, Any]] = {}
    for td in rec.topics.values():
        if td.schema != "link_counts":
            continue
        for _, m in td.messages:
            for row in m.get("links", ()):
                k = (m["node"], row["key"], m.get("pid"))
                if k in latest and latest[k]["final"] and not m["final"]:
                    continue  # the report made as the process left is its last word
                latest[k] = {"exempt": 0, **row, "node": m["node"], "role": m["role"], "seed": m["seed"],
                             "final": m["final"]}
    by_link: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for (node, key, _), r in latest.items():
        by_link[(node, key)].append(r)
    out = []
    for (_, key), reps in sorted(by_link.items()):
        r = dict(reps[-1])
        for c in (*COUNTERS, "pending", "seen_duplicates", "seen_out_of_order", "exempt"):
            r[c] = sum(x[c] for x in reps)
        r["processes"] = len(reps)
        r["unfinished"] = sum(not x["final"] for x in reps)
        r["final"] = r["unfinished"] == 0
        td = rec.topics.get(key)
        r["recorded"] = len(td.messages) if td is not None else 0
        r["loss_rate"] = r["dropped"] / r["offered"] if r["offered"] else None
        r["balanced"] = r["offered"] - r["dropped"] + r["duplicated"] == r["delivered"] + r["pending"]
        out.append(r)
    return out


# --- plots --------------------------------------------------------------------------------
def episode_paths(rec: Recording, episode: int | None, flights: dict[int, list[tuple[int, bool]]] | None = None
                  ) -> tuple[int | None, dict[str, list[tuple[float, float]]]]:
    """The x–y paths of episode ``episode`` (default: the last recorded) by stream; of an episode
    flown more than once (a leader restarted with --resume), its last flight by the clock."""
    streams: dict[str, list[tuple[int, int, float, float]]] = defaultdict(list)
    n_leaders = len([t for t in rec.topics.values() if t.schema == "leader_state"])
    for name, td in sorted(rec.topics.items()):
        if td.schema == "leader_state":
            label = "leader" if n_leaders == 1 else name
            for t, m in td.messages:
                streams[label].append((m["episode"], t, m["x"], m["y"]))
        elif td.schema == "follower_state":
            for t, m in td.messages:
                streams[f"{td.node} #{m['follower']}"].append((m["episode"], t, m["x"], m["y"]))
    episodes = {e for pts in streams.values() for e, _, _, _ in pts}
    if not episodes:
        return None, {}
    ep = max(episodes) if episode is None else episode
    starts = [ts for ts, _ in (flights or {}).get(ep, ())]
    since = starts[-1] if starts else -1
    return ep, {k: [(x, y) for e, t, x, y in pts if e == ep and t >= since] for k, pts in streams.items()}


def curve_runs(episodes: list[int]) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """The learning curve's sorted episodes split where points are missing: the index ranges
    [i, j) of the runs to draw as lines, and the (first, last) episodes of each hole. The
    curve's step is its most common one (the evaluator's stride); a longer step is a hole
    (episodes the recording lacks, a recorder's outage say)."""
    steps = Counter(b - a for a, b in zip(episodes, episodes[1:], strict=False) if b > a)
    if not steps:
        return ([(0, len(episodes))] if episodes else []), []
    stride = max(steps.items(), key=lambda kv: (kv[1], -kv[0]))[0]
    runs, holes, start = [], [], 0
    for i in range(1, len(episodes)):
        if episodes[i] - episodes[i - 1] > stride:
            runs.append((start, i))
            holes.append((episodes[i - 1] + stride, episodes[i] - stride))
            start = i
    runs.append((start, len(episodes)))
    return runs, holes


def write_plots(rec: Recording, out_dir: Path, gamma: list[dict[str, Any]] | None = None,
                episode: int | None = None, flights: dict[int, list[tuple[int, bool]]] | None = None
                ) -> dict[str, str]:
    """The learning curve (Γ_Ave against episode, with a band of ±1 standard error σ/√n) and the
    x–y paths of the leader and of every follower in one episode (its last flight, by
    ``flights``: :func:`clock_flights`), as ``<stem>_learning_curve.png`` and
    ``<stem>_trajectories.png`` in ``out_dir``; returns name → path of what was drawn (a plot
    without data is not written)."""
    if flights is None:
        flights = clock_flights(rec)[0]
    from matplotlib.figure import Figure  # the object API: no pyplot state, any backend

    out_dir.mkdir(parents=True, exist_ok=True)
    plots: dict[str, str] = {}
    if gamma is None:
        gamma = [m for td in rec.topics.values() if td.schema == "gamma" for _, m in td.messages]
    stem = Path(rec.path).stem  # <stem>_*.png: not swarm up's own learning_curve.png, nor another file's
    if gamma:
        from matplotlib.ticker import MaxNLocator

        pts = sorted(gamma, key=lambda g: g["episode"])
        ep = [g["episode"] for g in pts]
        mu = [g["gamma_ave"] for g in pts]
        se = [g["sigma"] / math.sqrt(g["n"]) if g.get("n") else 0.0 for g in pts]
        fig = Figure(figsize=(6.4, 4.2))
        ax = fig.add_subplot()
        runs, holes = curve_runs(ep)
        for n, (i, j) in enumerate(runs):  # not drawn across episodes the recording lacks
            lo = [m - s for m, s in zip(mu[i:j], se[i:j], strict=True)]
            hi = [m + s for m, s in zip(mu[i:j], se[i:j], strict=True)]
            ax.fill_between(ep[i:j], lo, hi, alpha=0.25, lw=0, color="C0",
                            label="±1 standard error (σ/√n)" if n == 0 else None)
            ax.plot(ep[i:j], mu[i:j], marker="o", ms=3, color="C0", label="Γ_Ave" if n == 0 else None)
        for n, (a, b) in enumerate(holes):
            ax.axvspan(a - 0.5, b + 0.5, color="0.85", lw=0,
                       label="not in this recording" if n == 0 else None)
        ax.set_xlabel("episode")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("Γ_Ave [m]")
        ax.set_title(f"Learning curve of {stem} (as the evaluator published it)", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        p = out_dir / f"{stem}_learning_curve.png"
        fig.savefig(p, dpi=120)
        plots["learning_curve"] = str(p)
    ep, paths = episode_paths(rec, episode, flights)
    if any(paths.values()):
        from matplotlib import colormaps

        fig = Figure(figsize=(6.4, 6.0))
        ax = fig.add_subplot()
        drawn = [(label, xy, label == "leader" or "/leader/" in label) for label, xy in paths.items() if xy]
        many = len(drawn) > 12  # beyond the legend's room: the leader alone is named, every UAV its own colour
        uavs = sum(1 for _, _, lead in drawn if not lead)
        shades = colormaps["turbo"].resampled(max(len(drawn), 2))
        for n, (label, xy, lead) in enumerate(drawn):
            xs, ys = zip(*xy, strict=True)
            color = "k" if lead else (shades(n) if many else None)
            line, = ax.plot(xs, ys, lw=2.0 if lead else 1.0, color=color,
                            label="leader" if lead and many else (None if many else label))
            ax.plot(xs[0], ys[0], marker="o", color=line.get_color(), ms=4)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(f"Trajectories, episode {ep} (o: start)"
                     + (f"; {uavs} followers, one colour each" if many else ""))
        ax.grid(alpha=0.3)
        ax.legend(fontsize="small")
        fig.tight_layout()
        p = out_dir / f"{stem}_trajectories.png"
        fig.savefig(p, dpi=120)
        plots["trajectories"] = str(p)
    return plots


def main(argv: list[str] | None = None) -> None:
    """``python -m evaluation.analyze ...`` is ``swarm analyze ...``: one command, one set of
    arguments, errors and exit statuses (it was a second parser with laxer rules)."""
    from swarm_cli.swarm_commands import analyze as command

    command.main(args=argv, prog_name="python -m evaluation.analyze")


if __name__ == "__main__":
    main()
