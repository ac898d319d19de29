"""Real HTTP servers on 127.0.0.1 for the backend tests, shut down when a test ends."""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator


@contextlib.contextmanager
def loopback_servers(make: Callable) -> Iterator[Callable]:
    """Yield ``start(*args, **options)``: a server from ``make``, serving in the
    background; every server started is shut down and closed on exit."""
    servers = []

    def start(*args, **options):
        server = make(*args, **options)
        server.start_background()
        servers.append(server)
        return server

    try:
        yield start
    finally:
        for server in servers:
            server.shutdown()
            server.server_close()
