"""The report of a recording's analysis as text (``swarm analyze``): :func:`format_report` of
what :func:`evaluation.analyze.analyze` returns, with the links' table and what the followers
flew on."""

from __future__ import annotations

from collections import defaultdict
from typing import Any


def _spans(eps: list[int]) -> str:
    """Episode numbers as runs: [1, 2, 3, 7] -> '1–3, 7'."""
    out: list[str] = []
    for e in eps:
        if out and e == int(out[-1].split("–")[-1]) + 1:
            out[-1] = f"{out[-1].split('–')[0]}–{e}"
        else:
            out.append(str(e))
    return ", ".join(out)


def _fmt(v: float | None, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def format_report(result: dict[str, Any]) -> str:
    """The result of :func:`analyze` as text."""
    files = result.get("files") or []
    name = result["path"] if len(files) < 2 else f"{result['path']} and {len(files) - 1} more file(s) of the run"
    lines = [f"recording {name}: {result['messages']} messages, {len(result['topics'])} topics, "
             f"{result['duration_s']:.2f} s, runs {', '.join(result['runs']) or '-'}"]
    for part in result.get("files") or []:
        state = ("cut short (TRUNCATED)" if part["truncated"] else "complete") + (
            f", {part['damaged']} damaged part(s) left out (DAMAGED below)" if part["damaged"] else "")
        gap = part.get("gap_before_s")
        after = f"; nothing recorded for {gap:.2f} s before it" if gap is not None and gap > 0 else ""
        lines.append(f"  file {part['path']}: {part['messages']} messages, {state}{after}")
    if result["truncated"]:
        lines.append(f"TRUNCATED (no footer; read up to the last complete chunk): {result.get('error') or ''}".rstrip())
    order = {part["path"]: i for i, part in enumerate(files)}  # by file, as written, then by offset
    for d in sorted(result.get("damaged") or [], key=lambda d: (order.get(d.get("file"), 0), d["offset"])):
        span = f"bytes {d['offset']}..{d['offset'] + d['bytes'] - 1}"
        if d.get("summary"):  # the index failed its check: nothing is skipped, the records are read one by one
            lines.append(f"DAMAGED: {span} (the footer) and the summary section it points to fail their check (CRC) "
                         "and are not used; the records were read one by one from the start instead, which by itself "
                         "loses nothing (a file written over, or joined to another, shows this too)")
        elif d.get("trailing"):
            lines.append(f"DAMAGED: {span} follow the recording's end (its footer and closing magic) and are not read "
                         "(appended to the file)")
        else:
            lines.append(f"DAMAGED: {span} are unreadable ({d['error']}); skipped, with whatever messages they held; "
                         "reading went on after them")
    cov = result.get("episodes")
    if cov:
        of = f" of the run's {cov['run_episodes']}" if cov["run_episodes"] is not None else ""
        lines.append(f"episodes {cov['first']}..{cov['last']} in this recording{of} ({cov['started']} with their "
                     f"start recorded)")
        if cov["missing"]:
            lines.append(f"MISSING EPISODES: {_spans(cov['missing'])} ({len(cov['missing'])}): nothing of them is in "
                         "this recording (a recorder restarted with --new-file writes on in a new file)")
        if cov["begins_late"]:
            lines.append(f"BEGINS LATE: the recording begins at episode {cov['first']}"
                         + (", inside it (its start is not recorded)" if cov["first"] in cov["partial"] else "")
                         + f"; episodes before {cov['first']} are not in it")
        if cov["ends_early"]:
            lines.append(f"ENDS EARLY: no 'done' of the clock; the recording stops in or after episode {cov['last']}, "
                         "before the run's end")
        if cov.get("stopped_early"):
            n = cov["stopped_after"]
            lines.append(f"STOPPED EARLY: the leader stopped the run after {n} of its {cov['run_episodes']} episodes"
                         + (f"; episode {n} was started and not flown to its end" if n in cov["cut"] else ""))
    for topic, bad in (result.get("invalid") or {}).items():
        lines.append(f"INVALID: {bad['count']} messages of {topic} are not JSON objects or do not fit their schema, "
                     f"and are left out (the first: {bad['first']})")
    if result.get("orphans"):
        lines.append(f"ORPHANS: {result['orphans']} messages of channels whose definition was not read (in a "
                     "skipped or cut part of the file) are left out")
    lines.append("")
    w = max([len(t) for t in result["topics"]] + [5])
    lines.append(f"{'topic':<{w}}  {'schema':<14} {'node':<14} {'count':>7} {'rate Hz':>9} {'max gap s':>9} "
                 f"{'missing':>7}")
    for t, d in result["topics"].items():
        g = result["gaps"].get(t, {})
        miss = g.get("missing_ticks")
        lines.append(f"{t:<{w}}  {d['schema'] or '-':<14} {d['node'] or '-':<14} {d['count']:>7} "
                     f"{_fmt(d['rate_hz'], '.2f'):>9} {_fmt(g.get('max_gap_s'), '.3f'):>9} "
                     f"{'-' if miss is None else miss:>7}")
    for t, g in result["gaps"].items():
        for j in g.get("jumps", ()):
            who = f" follower {j['follower']}" if "follower" in j else ""
            lines.append(f"  gap: {t}{who} episode {j['episode']}: tick {j['after']} -> {j['before']} "
                         f"({j['missing']} missing)")
        for j in g.get("left", ()):
            who = f" follower {j['follower']}" if "follower" in j else ""
            b = j.get("back")
            back = f"; back in episode {b['episode']} at tick {b['tick']}" if b else "; not back in this recording"
            lines.append(f"  left: {t}{who} episode {j['episode']}: ends after tick {j['after']}, when its node left "
                         f"(not counted missing){back}")
        if g.get("duplicates") or g.get("out_of_order"):
            lines.append(f"  {t}: {g['duplicates']} duplicate and {g['out_of_order']} out-of-order ticks")
    lines.append("")
    rates = result.get("node_rates") or {}
    lines.append("messages per node: " + (", ".join(f"{k} {v} ({_fmt(rates.get(k), '.1f')} Hz)"
                                                   for k, v in result["nodes"].items()) or "-"))
    lines += _format_links(result.get("links") or [], result["runs"])
    lines += _format_staleness(result.get("staleness") or {}, result.get("tick_timeouts") or {})
    if result["gamma"]:
        lines.append("")
        lines.append(f"{'episode':>7} {'Γ_Ave':>12} {'σ':>12} {'n':>6}")
        for g in result["gamma"]:
            lines.append(f"{g['episode']:>7} {g['gamma_ave']:>12.4f} {g['sigma']:>12.4f} {g['n']:>6}")
    else:
        lines.append("no Γ_Ave messages")
    for name, p in result.get("plots", {}).items():
        lines.append(f"plot {name}: {p}")
    if result.get("plot_error"):
        lines.append(f"PLOTS NOT WRITTEN: {result['plot_error']}")
    return "\n".join(lines)


def _format_staleness(stale: dict[str, dict[str, int]], timeouts: dict[str, int]) -> list[str]:
    lines = []
    if stale:
        lines += ["", "what the followers flew on (staleness of the leader's newest broadcast, in ticks; 0: this "
                      "tick's):"]
        for node, counts in stale.items():
            n = sum(counts.values())
            mean = sum(int(s) * c for s, c in counts.items()) / n
            lines.append(f"  {node}: " + ", ".join(f"{s}: {c}" for s, c in counts.items())
                         + f" (mean {mean:.2f} over {n} states)")
    for node, v in timeouts.items():
        lines.append(f"{node}: {v} lockstep ticks ended at their deadline with some acknowledgement missing "
                     "(tick_timeouts)")
    return lines


def _processes_flag(processes: int, unfinished: int) -> str:
    """What a link row's counts are made of, when not one process's final report: summed over a
    restarted node's processes, or short of a killed process's last second (link_table)."""
    if processes > 1:
        return f"  (restarted: {processes} processes summed" + (f", {unfinished} without a final report)"
                                                                 if unfinished else ")")
    return "  (no final report)" if unfinished else ""


def _format_links(links: list[dict[str, Any]], runs: list[str]) -> list[str]:
    if not links:
        return []
    lines = ["", "links, where each node receives (faulted links one by one; counts as last reported):"]
    prefix = f"flock/{runs[0]}/" if len(runs) == 1 else ""

    def rel(key: str) -> str:
        return key[len(prefix):] if prefix and key.startswith(prefix) else key

    faulted = [r for r in links if r["rule"]]
    if faulted:
        w = max(len(rel(r["key"])) for r in faulted)
        wr = max(len(r["rule"]) for r in faulted)
        wn = max(len(r["node"]) for r in faulted)
        lines.append(f"{'receiver':<{wn}}  {'link':<{w}}  {'rule':<{wr}} {'unit':<5} {'offered':>7} {'recorded':>8} "
                     f"{'dropped':>7} {'loss':>6} {'dup':>5} {'reord':>5} {'delayed':>7} {'delivered':>9} "
                     f"{'pending':>7} {'seen dup':>8} {'seen ooo':>8}")
        for r in faulted:
            loss = "-" if r["loss_rate"] is None else f"{100 * r['loss_rate']:.1f}%"
            flag = "" if r["balanced"] else "  UNBALANCED"
            flag += _processes_flag(r["processes"], r["unfinished"])
            flag += f"  (+{r['exempt']} exempt)" if r["exempt"] else ""
            lines.append(f"{r['node']:<{wn}}  {rel(r['key']):<{w}}  {r['rule']:<{wr}} {r['unit']:<5} "
                         f"{r['offered']:>7} {r['recorded']:>8} {r['dropped']:>7} {loss:>6} {r['duplicated']:>5} "
                         f"{r['reordered']:>5} {r['delayed']:>7} {r['delivered']:>9} {r['pending']:>7} "
                         f"{r['seen_duplicates']:>8} {r['seen_out_of_order']:>8}{flag}")
    clean: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in links:
        if not r["rule"]:
            clean[r["node"]].append(r)
    for node, rows in sorted(clean.items()):
        off = sum(r["offered"] for r in rows)
        dlv = sum(r["delivered"] for r in rows)
        flag = _processes_flag(max(r["processes"] for r in rows), max(r["unfinished"] for r in rows))
        lines.append(f"{node}: {len(rows)} clean links, {off} messages offered, {dlv} delivered{flag}")
    bad = [r for r in links if not r["balanced"]]
    if bad:
        lines.append(f"{len(bad)} link reports do not balance (offered - dropped + duplicated != delivered + pending)")
    return lines
