"""An optional Zenoh router for multi-host runs and containers (zenohd is not needed: a
Python session in router mode does the job). Nodes then run in client or peer mode with
``--zenoh-connect tcp/<router>:<port>``.

Its listen endpoints: ``--listen``, else ``FLOCK_ZENOH_LISTEN``, else those of the config file,
else ``tcp/127.0.0.1:7447`` (never Zenoh's default of every interface). ``--zenoh-config``, else
``FLOCK_ZENOH_CONFIG``, is a Zenoh config file used as it is (TLS, authentication) but for the
mode, always ``router``, and the listen endpoints given by flag or variable.
``FLOCK_ZENOH_MODE`` and ``FLOCK_ZENOH_CONNECT`` (a client's settings) are not used. Its one
line of JSON names the endpoints it was configured to listen on."""

from __future__ import annotations

import argparse
import json
import os
import threading

from shared.session import build_config, spec_from

from .common import on_stop_signals

SIGNAL_IS_ITS_END = True
"""A router runs until it is stopped: ``swarm node router`` exits 0 on a stop signal, where every
other node exits 128 + the signal's number."""

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--listen", default=None,
                   help="Comma-separated endpoints to listen on (default: FLOCK_ZENOH_LISTEN, else what a "
                        f"--zenoh-config file sets, else {DEFAULT_LISTEN}).")
    p.add_argument("--zenoh-config", default=None,
                   help="A Zenoh config file (default: FLOCK_ZENOH_CONFIG), used as it is but for the mode (router) "
                        "and --listen when given.")


def router_config(args: argparse.Namespace, env: dict[str, str] | None = None):
    """The router's zenoh.Config and the endpoints it listens on (see the module's docstring)."""
    env = dict(os.environ if env is None else env)
    listen = args.listen or env.get("FLOCK_ZENOH_LISTEN")
    config_file = args.zenoh_config or env.get("FLOCK_ZENOH_CONFIG")
    if not listen and not config_file:
        listen = DEFAULT_LISTEN
    env.pop("FLOCK_ZENOH_CONNECT", None)  # a router listens; what clients connect to is theirs
    spec = spec_from("router", listen, None, config_file, env=env)
    config = build_config(spec)
    endpoints = json.loads(config.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # endpoints per mode: the file's own, or Zenoh's default (every interface)
        import zenoh

        default = json.loads(zenoh.Config().get_json("listen/endpoints"))
        endpoints = endpoints.get("router") if endpoints != default and endpoints.get("router") else [DEFAULT_LISTEN]
        config.insert_json5("listen/endpoints", json.dumps(endpoints))
    return config, endpoints


def run_from_args(args: argparse.Namespace, env: dict[str, str] | None = None) -> int:
    import zenoh

    config, endpoints = router_config(args, env)
    config_file = args.zenoh_config or (os.environ if env is None else env).get("FLOCK_ZENOH_CONFIG")
    stop = threading.Event()
    on_stop_signals(stop)
    with zenoh.open(config) as session:
        print(json.dumps({"role": "router", "listen": endpoints, "config_file": config_file,
                          "zid": str(session.info.zid())}), flush=True)
        while not stop.wait(0.5):  # back in the interpreter twice a second, where signal handlers run
            pass
    return 0
