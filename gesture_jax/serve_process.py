"""``gesture-jax serve`` as an operator runs it: which binds need a token, reading the token
file, serving until SIGTERM or Ctrl-C (every connection closed with 1001, exit 0), and the log
lines on stderr (docs/serving.md).
"""

from __future__ import annotations

import asyncio
import ipaddress
import logging
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from gesture_jax.errors import ConfigError

if TYPE_CHECKING:
    from gesture_jax.serve import GestureServer

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")

log = logging.getLogger("gesture_jax.serve")  # one logger for the server's lines, whichever module


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` exposes the server to this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def read_token(path: str | os.PathLike) -> str:
    """The shared secret in a token file (surrounding whitespace ignored)."""
    try:
        token = Path(path).read_text(encoding="utf-8").strip()
    except UnicodeDecodeError:
        raise ConfigError(path, "is not a UTF-8 text file holding a token") from None
    if len(token) < 16:
        raise ConfigError(path, "holds a token shorter than 16 characters")
    return token


def check_host(host: str, token_file) -> None:
    """A non-loopback bind needs a token: anyone on the network could otherwise connect."""
    if not is_loopback(host) and token_file is None:
        raise ConfigError(
            "--host",
            f"{host} is reachable from other machines: give --token-file FILE "
            "(a shared secret clients must present)",
        )


async def run_server(server: GestureServer, host: str, port: int, ready=None) -> None:
    """Serve until cancelled or until SIGTERM / SIGINT: then every connection is closed with
    1001 (going away) and this returns. ``ready(server)`` is called once it listens."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    signals = (signal.SIGTERM, signal.SIGINT)
    for sig in signals:
        loop.add_signal_handler(sig, stop.set)
    try:
        async with await server.serve(host, port) as ws_server:
            if ready is not None:
                ready(server)
            await stop.wait()
            server.stopping = True
            ws_server.close()  # close_connections: 1001 to every client, then wait for them
            await ws_server.wait_closed()
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)


def serve_until_interrupted(server: GestureServer, host: str, port: int) -> None:
    """``gesture-jax serve``: log to stderr, serve until SIGTERM or Ctrl-C (then exit 0).

    The log lines (one per refused handshake, one per closed connection with its code) go to a
    handler of the ``gesture_jax.serve`` logger itself: the root logger's configuration (which
    a dependency may have set to WARNING before this runs) does not decide whether they appear.
    """
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(message)s"))
    logging.getLogger("gesture_jax.serve.websockets").setLevel(logging.WARNING)
    previous = log.level, log.propagate
    log.addHandler(handler)
    log.setLevel(logging.INFO)
    log.propagate = False

    def ready(s: GestureServer) -> None:
        shown = f"[{host}]" if ":" in host else host
        print(f"serving on http://{shown}:{s.port}/ (WebSocket ws://{shown}:{s.port}/)", flush=True)

    try:
        asyncio.run(run_server(server, host, port, ready))
        print("stopped", flush=True)
    except OSError as exc:
        if exc.errno is None:
            raise
        raise ConfigError("--port", f"cannot listen on {host}:{port} ({exc.strerror})") from None
    finally:
        log.removeHandler(handler)
        log.setLevel(previous[0])
        log.propagate = previous[1]
