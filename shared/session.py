"""One builder for every node's Zenoh session configuration.

Defaults (the embedded swarm): peer mode, multicast scouting off, listening on a free
loopback port, connecting to the endpoints given (``swarm up`` passes the leader's), and
Zenoh's own shared-memory transport off (it leaves files in /dev/shm). Mode, listen and
connect endpoints come from flags or the environment (``FLOCK_ZENOH_MODE``,
``FLOCK_ZENOH_LISTEN``, ``FLOCK_ZENOH_CONNECT``, comma-separated); a Zenoh configuration
file (``--zenoh-config`` or ``FLOCK_ZENOH_CONFIG``) is passed through unchanged, e.g. to
enable TLS or user/password authentication; only a mode or endpoints given explicitly as
well (flags or variables: ``swarm up`` gives each node its own) are set over it.

Nodes are started as fresh processes (``subprocess``/spawn), never forked: a Zenoh
session does not survive fork.

Zenoh's own threads: unless ``ZENOH_RUNTIME`` is set in the environment, importing this
module sets it to :data:`ZENOH_RUNTIME` before any session opens, which hands Zenoh's
receive, transmit, accept and network runtimes over to the application runtime, with two
worker threads. A swarm's nodes share two cores, and two threads per process instead of five
spare thread wake-ups on every message (about 10 % more lockstep ticks per second and less
CPU per tick in the leader, docs/benchmarks.md). Not one thread: a one-worker runtime is what
Zenoh's peer-churn deadlock needs (eclipse-zenoh/zenoh#2581, fixed upstream in PR #2779,
which this project's eclipse-zenoh may predate), and one measured no faster than two here.
``ZENOH_RUNTIME='()'`` restores Zenoh's own defaults.
"""

from __future__ import annotations

import json
import os
import re
import socket
from dataclasses import dataclass, field
from pathlib import Path

ZENOH_RUNTIME = "(rx: (handover: app), acc: (handover: app), tx: (handover: app), net: (handover: app), " \
                "app: (worker_threads: 2))"
"""The default of the ``ZENOH_RUNTIME`` environment variable (Zenoh's runtime configuration, RON)."""
os.environ.setdefault("ZENOH_RUNTIME", ZENOH_RUNTIME)  # read by Zenoh when its first session opens

import zenoh  # noqa: E402

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class SessionSpec:
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    multicast: bool = False
    zenoh_shm: bool = False
    extra: dict = field(default_factory=dict)
    override: tuple[str, ...] = ()
    """With ``config_file``: which of ``mode``, ``listen``, ``connect`` to set over the file
    (those given explicitly); everything else in the file is used as it is."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode must be one of {MODES}, got {self.mode!r}")
        for ep in (*self.listen, *self.connect):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint must look like tcp/HOST:PORT, got {ep!r}")
        if self.config_file is not None and not Path(self.config_file).is_file():
            raise ValueError(f"zenoh config file not found: {self.config_file}")


def _split(v: str | None) -> tuple[str, ...]:
    return tuple(x.strip() for x in v.split(",") if x.strip()) if v else ()


def spec_from(mode: str | None = None, listen: str | None = None, connect: str | None = None,
              config_file: str | Path | None = None, env: dict[str, str] | None = None) -> SessionSpec:
    """Flags first, then the environment, then the defaults."""
    env = os.environ if env is None else env
    cfg = config_file or env.get("FLOCK_ZENOH_CONFIG")
    mode = mode or env.get("FLOCK_ZENOH_MODE")
    listen = _split(listen or env.get("FLOCK_ZENOH_LISTEN"))
    connect = _split(connect or env.get("FLOCK_ZENOH_CONNECT"))
    given = tuple(n for n, v in (("mode", mode), ("listen", listen), ("connect", connect)) if v)
    return SessionSpec(mode=mode or "peer", listen=listen or ("tcp/127.0.0.1:0",), connect=connect,
                       config_file=Path(cfg) if cfg else None, override=given if cfg else ())


def build_config(spec: SessionSpec) -> zenoh.Config:
    """The zenoh.Config of a spec. A config file is used as it is, untouched, but for the mode
    and endpoints named in ``spec.override``."""
    if spec.config_file is not None:
        c = zenoh.Config.from_file(str(spec.config_file))
        if "mode" in spec.override:
            c.insert_json5("mode", json.dumps(spec.mode))
        if "listen" in spec.override:
            c.insert_json5("listen/endpoints", json.dumps(list(spec.listen)))
        if "connect" in spec.override:
            c.insert_json5("connect/endpoints", json.dumps(list(spec.connect)))
        return c
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(spec.mode))
    c.insert_json5("listen/endpoints", json.dumps(list(spec.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(spec.connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(spec.multicast))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(spec.zenoh_shm))
    for k, v in spec.extra.items():
        c.insert_json5(k, json.dumps(v))
    return c


def zenoh_error_text(exc: BaseException, limit: int = 300) -> str:
    """Zenoh's error in a line a user can read, at most ``limit`` characters: the ``message: "..."``
    (or ``msg: "..."``) of a deserialisation error, which otherwise quotes the whole file; the
    ``= reason`` of a JSON5 syntax error, with the line and column it gives (``--> L:C``); else its
    first line. Zenoh's Rust source location is left out."""
    text = str(exc)
    m = re.search(r'\b(?:message|msg): "((?:[^"\\]|\\.)*)"', text)
    if m:
        line = m.group(1).replace('\\"', '"')
    else:
        reason = re.search(r"^\s*= (.+)$", text, re.M)
        where = re.search(r"-->\s*(\d+):(\d+)", text)
        if reason:
            line = reason.group(1) + (f" (line {where.group(1)}, column {where.group(2)})" if where else "")
        else:
            line = next((ln.strip() for ln in text.splitlines() if ln.strip()), type(exc).__name__)
    line = re.sub(r"\s+at \S+\.rs:\d+(:\d+)?\.?", "", line).strip()
    return line if len(line) <= limit else line[: limit - 1] + "…"


def config_protocol(path: str | Path) -> str:
    """The protocol (``tcp``, ``tls``, ``quic``, ...) of the first listen endpoint of a Zenoh
    config file, or of its first connect endpoint; ``tcp`` if it names none. Raises ValueError
    for a file Zenoh cannot read."""
    try:
        c = zenoh.Config.from_file(str(path))
    except Exception as exc:  # zenoh raises its own ZError
        raise ValueError(f"zenoh cannot read the config file {path}: {zenoh_error_text(exc)}") from None
    for section in ("listen/endpoints", "connect/endpoints"):
        v = json.loads(c.get_json(section) or "null")
        if isinstance(v, dict):  # per-mode endpoints: {"peer": [...], "router": [...]}
            v = v.get("peer") or next((x for x in v.values() if x), [])
        if v:
            return str(v[0]).split("/", 1)[0]
    return "tcp"


def open_session(spec: SessionSpec) -> zenoh.Session:
    return zenoh.open(build_config(spec))


def free_port(host: str = "127.0.0.1") -> int:
    """A free TCP port on loopback (for the embedded swarm's rendezvous endpoint)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]
