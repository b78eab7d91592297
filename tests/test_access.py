"""Access control: a swarm runs with a Zenoh configuration that enables user/password
authentication (through `swarm up --zenoh-config`, with the documented example file) or TLS
(`swarm node` processes, each with its own file used unchanged, certificates made at test
time by docs/zenoh/make-certs.sh), all on 127.0.0.1. Sessions with wrong credentials, an
untrusted certificate authority or no TLS receive nothing and cannot join, and every payload
on the wire is a JSON message of its key's schema, never a pickle."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from shared.keys import Keys, schema_of
from shared.messages import BINARY_LAYOUTS, decode
from shared.session import SessionSpec, free_port, open_session

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / "docs" / "zenoh"
EPISODES, STEPS = 3, 30


class Tap:
    """A plain Zenoh session that subscribes to a whole run and keeps every raw sample."""

    def __init__(self, run: str, spec: SessionSpec):
        self.samples: list[tuple[str, str, bytes]] = []
        self.session = open_session(spec)
        self._sub = self.session.declare_subscriber(Keys(run).all, self._on)

    def _on(self, s) -> None:
        self.samples.append((str(s.key_expr), str(s.kind), s.payload.to_bytes()))

    def peers(self) -> int:
        return len(list(self.session.info.peers_zid()))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


def _file_spec(cfg: Path, endpoint: str) -> SessionSpec:
    proto = endpoint.split("/", 1)[0]
    return SessionSpec(config_file=cfg, listen=(f"{proto}/127.0.0.1:0",), connect=(endpoint,),
                       override=("mode", "listen", "connect"))


def _last_json(text: str) -> dict:
    return json.loads([line for line in text.strip().splitlines() if line.startswith("{")][-1])


def _node(role: str, *args: str, cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", role, *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=cwd)


def _stop(p: subprocess.Popen, timeout: float = 20) -> tuple[str, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


def test_a_config_file_is_used_unchanged_but_for_the_endpoints_given(tmp_path):
    from shared.session import build_config, config_protocol, spec_from

    cfg = tmp_path / "c.json5"
    cfg.write_text('// a comment: JSON5\n{ mode: "peer", listen: { endpoints: ["tls/127.0.0.1:7999"] },\n'
                   '  transport: { auth: { usrpwd: { user: "u", password: "p" } } } }\n')
    spec = spec_from(config_file=cfg, env={})
    assert spec.override == ()
    c = build_config(spec)
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/127.0.0.1:7999"]
    assert json.loads(c.get_json("transport/auth/usrpwd/user")) == "u"
    spec = spec_from(connect="tls/127.0.0.1:7000", config_file=cfg, env={"FLOCK_ZENOH_LISTEN": "tls/127.0.0.1:0"})
    assert set(spec.override) == {"listen", "connect"}
    c = build_config(spec)
    assert json.loads(c.get_json("listen/endpoints")) == ["tls/127.0.0.1:0"]
    assert json.loads(c.get_json("connect/endpoints")) == ["tls/127.0.0.1:7000"]
    assert json.loads(c.get_json("transport/auth/usrpwd/password")) == "p"  # the rest as it was
    assert config_protocol(cfg) == "tls" and config_protocol(DOCS / "usrpwd.json5") == "tcp"
    assert config_protocol(DOCS / "tls.json5") == "tls"


def test_a_router_with_a_config_file_listens_where_it_is_told(tmp_path):
    """`swarm node router --zenoh-config usrpwd.json5 --listen EP` is a router on EP with the
    file's authentication (the file's own mode and endpoints gave way to neither, before); with
    FLOCK_ZENOH_CONFIG and FLOCK_ZENOH_LISTEN instead of the flags, the same."""
    from shared.session import free_port

    for name in ("usrpwd.json5", "usrpwd-dictionary.txt"):
        shutil.copy(DOCS / name, tmp_path / name)
    for how in ("flags", "environment"):
        ep = f"tcp/127.0.0.1:{free_port()}"
        if how == "flags":
            args, env = ["--zenoh-config", "usrpwd.json5", "--listen", ep], dict(os.environ)
        else:
            args = []
            env = {**os.environ, "FLOCK_ZENOH_CONFIG": "usrpwd.json5", "FLOCK_ZENOH_LISTEN": ep,
                   "FLOCK_ZENOH_MODE": "client", "FLOCK_ZENOH_CONNECT": "tcp/127.0.0.1:9"}  # a client's settings
        router = subprocess.Popen([sys.executable, "-m", "swarm_cli.main", "node", "router", *args], cwd=tmp_path,
                                  env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        client = None
        try:
            line = json.loads(router.stdout.readline() or "{}")
            assert line.get("listen") == [ep], (how, line, router.stderr.read() if router.poll() is not None else "")
            cwd = os.getcwd()
            os.chdir(tmp_path)  # the dictionary's path in the file is relative
            try:
                client = open_session(SessionSpec(mode="client", config_file=tmp_path / "usrpwd.json5",
                                                  connect=(ep,), override=("mode", "connect")))
            finally:
                os.chdir(cwd)
            assert len(list(client.info.routers_zid())) == 1, how
        finally:
            if client is not None:
                client.close()
            t_stop = time.monotonic()
            out, err = _stop(router)
        # a router that SIGTERM did not end within _stop's 20 s is killed (-9): say in which case, and how long
        assert router.returncode == 0, (how, router.returncode, f"{time.monotonic() - t_stop:.1f} s", out[-500:],
                                        err[-2000:])


# --- user/password, through swarm up --------------------------------------------------------
@pytest.fixture(scope="module")
def usrpwd_run(tmp_path_factory):
    """`swarm up` with docs/zenoh/usrpwd.json5 (copied unchanged, with its dictionary, into the
    working directory), watched by a tap with the right credentials, taps with a wrong password
    and with none, and a follower node with the wrong password."""
    work = tmp_path_factory.mktemp("usrpwd")
    for name in ("usrpwd.json5", "usrpwd-dictionary.txt"):
        shutil.copy(DOCS / name, work / name)
    good = work / "usrpwd.json5"
    text = good.read_text()
    assert 'password: "change-me"' in text
    bad = work / "wrong.json5"
    bad.write_text(text.replace('password: "change-me"', 'password: "not-the-password"'))
    run = f"auth{os.getpid()}"
    # the real-time clock at 15 ticks/s makes the run last 6 s: the taps connect once the swarm is launched,
    # and Zenoh's gossip links them to the other nodes only some time after that (a lockstep run of three
    # episodes can be over in 0.4 s, before the right tap hears any follower). A right tap that heard the
    # leader but never the follower, in two CI runs, was not slowness: with Zenoh's default gossip
    # strategy (both peers open a link at once) their link sometimes never formed (the example file now
    # sets `greater-zid`; docs/emulator.md, "Access: TLS and authentication")
    cmd = [sys.executable, "-m", "swarm_cli.main", "up", "--zenoh-config", "usrpwd.json5", "--episodes",
           str(EPISODES), "--followers", "1", "--planner-agents", "2000", "--clock", "realtime", "--speed", "15",
           "--run", run, "--out", str(work / "runs"), "--json"]
    up = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=work)
    err_lines: list[str] = []
    found = threading.Event()

    def read_err() -> None:
        for line in up.stderr:
            err_lines.append(line)
            if "leader on" in line:
                found.set()

    reader = threading.Thread(target=read_err, daemon=True)
    reader.start()
    taps: dict[str, Tap] = {}
    intruder = None
    try:
        assert found.wait(120), "".join(err_lines)[-3000:]
        endpoint = re.search(r"leader on (\S+);", "".join(err_lines)).group(1)
        assert endpoint.startswith("tcp/127.0.0.1:")
        cwd = os.getcwd()
        os.chdir(work)  # the dictionary file's path is relative, as the nodes see it
        try:
            taps["right"] = Tap(run, _file_spec(good, endpoint))
            taps["wrong"] = Tap(run, _file_spec(bad, endpoint))
            taps["none"] = Tap(run, SessionSpec(connect=(endpoint,)))
        finally:
            os.chdir(cwd)
        intruder = _node("follower", "--run", run, "--node", "intruder", "--table", f"flocking-{run}",
                         "--zenoh-config", str(bad), "--zenoh-connect", endpoint, cwd=work)
        peers = dict.fromkeys(taps, 0)  # the most peers each tap had while the swarm ran

        def sample_peers() -> None:
            while up.poll() is None:
                for name, t in taps.items():
                    peers[name] = max(peers[name], t.peers())
                time.sleep(0.2)

        sampler = threading.Thread(target=sample_peers, daemon=True)
        sampler.start()
        out = up.stdout.read()  # stderr is the reader thread's
        up.wait(timeout=400)
        reader.join(10)
        sampler.join(10)
        assert up.returncode == 0, "".join(err_lines)[-3000:]
        summary = _last_json(out)
        i_out, i_err = _stop(intruder)
        return {"run": run, "summary": summary, "taps": {k: t.samples for k, t in taps.items()}, "peers": peers,
                "intruder": (intruder.returncode, i_out, i_err)}
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)
            up.wait(timeout=60)
        if intruder is not None and intruder.poll() is None:
            intruder.kill()
            intruder.communicate()
        for t in taps.values():
            t.close()


def test_a_swarm_with_user_password_authentication_completes(usrpwd_run):
    s = usrpwd_run["summary"]
    assert all(code == 0 for code in s["exit_codes"].values()), s["exit_codes"]
    assert s["leader"]["episodes"] == EPISODES and s["leader"]["tick_timeouts"] == 0
    assert [p["episode"] for p in s["curve"]] == list(range(EPISODES + 1))
    assert s["node_summaries"]["follower-0"]["ticks"] == EPISODES * (STEPS + 1)
    # the tap with the right credentials saw the run: the leader's ticks and the clock's 'done'
    right = usrpwd_run["taps"]["right"]
    run = usrpwd_run["run"]
    ticks = [k for k, _, _ in right if k == Keys(run).leader_state]
    # linked with each of the swarm's six sessions (leader, follower, planner, evaluator, recorder and
    # swarm up's own): with Zenoh's default gossip strategy some of these links never formed
    # (docs/emulator.md, "Access: TLS and authentication")
    assert len(ticks) > 0 and usrpwd_run["peers"]["right"] == 6, usrpwd_run["peers"]
    clocks = [json.loads(p) for k, _, p in right if k == Keys(run).clock]
    assert clocks and clocks[-1]["phase"] == "done"


def test_wrong_or_missing_credentials_neither_receive_nor_join(usrpwd_run):
    for name in ("wrong", "none"):
        assert usrpwd_run["taps"][name] == [] and usrpwd_run["peers"][name] == 0, name
    code, out, err = usrpwd_run["intruder"]
    assert code == 143, (code, err[-2000:])  # stopped by the test's SIGTERM, having never flown
    intruder = _last_json(out)
    assert intruder["ticks"] == 0 and intruder["updates"] == 0  # it never received a tick
    # and the leader never counted it: every episode started with the one authenticated follower.
    # (From the run's recording, which holds the whole run: the tap connects once the swarm is
    # launched, and a run of three lockstep episodes can be over in 0.4 s, before it is matched.)
    from mcap.reader import make_reader

    run = usrpwd_run["run"]
    with open(usrpwd_run["summary"]["recording"], "rb") as f:
        recorded = [(ch.topic, msg.data) for _, ch, msg in make_reader(f).iter_messages()]
    starts = [m for m in (json.loads(d) for k, d in recorded if k == Keys(run).clock) if m["phase"] == "start"]
    assert [m["episode"] for m in starts] == list(range(EPISODES)) and all(m["followers"] == 1 for m in starts)
    acks = {k for k, _ in recorded if k.endswith("/ack")}
    assert acks == {Keys(run).ack("follower-0")}
    assert {k for k, _, _ in usrpwd_run["taps"]["right"] if k.endswith("/ack")} <= acks


def test_every_payload_on_the_wire_is_json_or_the_documented_binary_of_its_schema_not_pickle(usrpwd_run):
    from test_messages import _doc_decode  # the decoder written from the documentation alone

    run = usrpwd_run["run"]
    samples = usrpwd_run["taps"]["right"]
    schemas, binary = set(), set()
    for key, kind, payload in samples:
        assert kind.endswith("PUT"), (key, kind)
        assert not payload.startswith(b"\x80"), key  # the opcode that opens every pickle of protocol >= 2
        schema = schema_of(key)
        msg = decode(payload, schema, run)  # valid against the schema of its key
        if schema in BINARY_LAYOUTS:  # the tick's messages: the binary layout (the default wire)
            assert payload[:1] == b"\xb1", (key, payload[:40])
            assert msg == _doc_decode(payload)  # as a client reading only the documentation decodes it
            binary.add(schema)
        else:
            assert payload[:1] == b"{", (key, payload[:40])  # a JSON object, nothing else
            assert msg == json.loads(payload)
        schemas.add(schema)
    assert binary == set(BINARY_LAYOUTS)
    # every kind of message of a run went by
    assert schemas == {"leader_state", "transition", "clock", "follower_state", "ack", "gamma", "status",
                       "link_counts"}


def test_no_module_that_talks_over_zenoh_uses_pickle():
    sources = [*sorted((REPO / "shared").glob("*.py")), *sorted((REPO / "nodes").glob("*.py")),
               REPO / "swarm_cli" / "swarm_up.py"]
    assert len(sources) > 8
    for path in sources:
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(c?pickle|dill|cloudpickle|marshal)\b", text, re.M), path
        assert "allow_pickle=True" not in text, path


# --- TLS, through swarm node processes with unchanged files ---------------------------------
def _tls_config(certs: Path, listen: list[str], connect: list[str]) -> dict:
    """A node's config: the TLS block of docs/zenoh/tls.json5 (as Zenoh reads it) with absolute
    paths to the certificates made for this test, and this node's endpoints."""
    doc = zenoh.Config.from_file(str(DOCS / "tls.json5"))
    tls = json.loads(doc.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == "ca.pem" and tls["verify_name_on_connect"] is True
    tls = {k: (str(certs / v) if isinstance(v, str) and v.endswith((".pem", ".key")) else v)
           for k, v in tls.items() if v is not None}
    return {"mode": "peer", "listen": {"endpoints": listen}, "connect": {"endpoints": connect},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"shared_memory": {"enabled": False}, "link": {"tls": tls}}}


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed: no certificates for TLS")
def test_a_swarm_over_tls_completes_and_untrusted_or_plain_sessions_see_nothing(tmp_path):
    certs, other = tmp_path / "certs", tmp_path / "other-ca"
    for d in (certs, other):
        res = subprocess.run(["sh", str(DOCS / "make-certs.sh"), str(d)], capture_output=True, text=True,
                             timeout=120)
        assert res.returncode == 0, res.stderr
        assert {p.name for p in d.iterdir()} >= {"ca.pem", "server.pem", "server.key"}
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    files = {}
    for name, listen, connect in (("leader", [ep], []), ("node", ["tls/127.0.0.1:0"], [ep])):
        files[name] = tmp_path / f"{name}.json5"
        files[name].write_text(json.dumps(_tls_config(certs, listen, connect), indent=1))
    untrusted = tmp_path / "untrusted.json5"
    untrusted.write_text(json.dumps(_tls_config(other, ["tls/127.0.0.1:0"], [ep])))
    run = f"tls{os.getpid()}"
    table = f"flocking-{run}"
    rec_path = tmp_path / f"{run}.mcap"
    common = ["--run", run]
    procs: dict[str, subprocess.Popen] = {}
    taps: dict[str, Tap] = {}
    try:
        procs["leader"] = _node("leader", *common, "--zenoh-config", str(files["leader"]), "--table", table,
                                "--create-table", "--episodes", str(EPISODES), "--steps", str(STEPS),
                                "--wait-followers", "1", "--wait-nodes", "evaluator,recorder", "--eval-barrier", "1",
                                cwd=tmp_path)
        t_end = time.time() + 60
        while not Path(f"/dev/shm/{table}").exists() and time.time() < t_end:
            time.sleep(0.1)
        time.sleep(0.5)  # the leader's session listens once its table is made
        taps["trusted"] = Tap(run, SessionSpec(config_file=files["node"]))
        taps["untrusted"] = Tap(run, SessionSpec(config_file=untrusted))
        taps["plain"] = Tap(run, SessionSpec(connect=(f"tcp/127.0.0.1:{port}",)))
        t_end = time.time() + 30
        while taps["trusted"].peers() == 0 and time.time() < t_end:
            time.sleep(0.1)
        assert taps["trusted"].peers() >= 1, "a session with the right CA could not connect over TLS"
        cfg = ["--zenoh-config", str(files["node"])]
        procs["recorder"] = _node("recorder", *common, *cfg, "--node", "recorder", "--out", str(rec_path),
                                  cwd=tmp_path)
        procs["evaluator"] = _node("evaluator", *common, *cfg, "--node", "evaluator", "--table", table,
                                   "--trajectories", "200", cwd=tmp_path)
        procs["follower"] = _node("follower", *common, *cfg, "--node", "f0", "--table", table, "--episodes",
                                  str(EPISODES), "--steps", str(STEPS), cwd=tmp_path)
        outs = {}
        for name in ("leader", "follower", "evaluator", "recorder"):
            out, err = procs[name].communicate(timeout=300)
            assert procs[name].returncode == 0, (name, err[-3000:])
            outs[name] = _last_json(out)
        lead, fol, ev, rec = outs["leader"], outs["follower"], outs["evaluator"], outs["recorder"]
        assert lead["episodes"] == EPISODES and lead["tick_timeouts"] == 0
        assert fol["ticks"] == EPISODES * (STEPS + 1) and fol["rejected"] == 0
        assert [p["episode"] for p in ev["curve"]] == list(range(EPISODES + 1))
        assert rec["rejected"] == 0 and rec["messages"] > 0
        trusted = taps["trusted"].samples
        k = Keys(run)
        # connected before the first tick: the tap saw every broadcast of the leader, in JSON
        assert len([1 for key, _, _ in trusted if key == k.leader_state]) == EPISODES * (STEPS + 1)
        assert all(decode(p, schema_of(key), run) for key, _, p in trusted)
        for name in ("untrusted", "plain"):
            assert taps[name].samples == [] and taps[name].peers() == 0, name
        assert not Path(f"/dev/shm/{table}").exists()
    finally:
        for p in procs.values():
            if p.poll() is None:
                _stop(p, 10)
        for t in taps.values():
            t.close()


def test_a_router_given_a_config_file_without_endpoints_listens_on_loopback_only(tmp_path):
    """Zenoh's own default for a router is every interface (tcp/[::]:7447); the router node keeps
    to loopback unless told otherwise, whatever the file leaves unset."""
    import argparse

    from nodes.router import DEFAULT_LISTEN, router_config

    cfg = tmp_path / "bare.json5"
    cfg.write_text("{ scouting: { multicast: { enabled: false } } }\n")
    args = argparse.Namespace(listen=None, zenoh_config=str(cfg))
    config, endpoints = router_config(args, env={})
    assert endpoints == [DEFAULT_LISTEN] and json.loads(config.get_json("listen/endpoints")) == [DEFAULT_LISTEN]
    assert json.loads(config.get_json("mode")) == "router"
    args = argparse.Namespace(listen="tcp/127.0.0.1:17999", zenoh_config=str(cfg))
    assert router_config(args, env={})[1] == ["tcp/127.0.0.1:17999"]
    args = argparse.Namespace(listen=None, zenoh_config=None)  # no file: the default, or the variable
    assert router_config(args, env={})[1] == [DEFAULT_LISTEN]
    assert router_config(args, env={"FLOCK_ZENOH_LISTEN": "tcp/127.0.0.1:17998"})[1] == ["tcp/127.0.0.1:17998"]


def test_a_router_takes_the_router_endpoints_a_config_file_sets_per_mode(tmp_path):
    import argparse

    from nodes.router import router_config

    cfg = tmp_path / "modes.json5"
    cfg.write_text('{ listen: { endpoints: { router: ["tcp/127.0.0.1:17997"], peer: ["tcp/127.0.0.1:0"] } } }\n')
    config, endpoints = router_config(argparse.Namespace(listen=None, zenoh_config=str(cfg)), env={})
    assert endpoints == ["tcp/127.0.0.1:17997"] == json.loads(config.get_json("listen/endpoints"))
