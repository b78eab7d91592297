"""One module per process role of the swarm emulator; each is a thin shell around the core."""

import signal

STOP_STATUSES = frozenset(128 + s for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP))
"""Exit statuses of a node that a stop signal ended (``nodes.common.stop_status``): 130 (Ctrl-C),
143 (SIGTERM) and 129 (SIGHUP). ``swarm up`` does not restart such a node: it was stopped."""
