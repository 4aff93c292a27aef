"""``gesture-jax serve``: real-time gestures over WebSocket, one :class:`StreamingGenerator` per
connection (the protocol: docs/protocol.md; running it: docs/serving.md).

A client sends a JSON hello (sample rate, sample format, outputs; a sampled run's sample seed),
gets a JSON ``ready`` (fps, skeletons, latency), then streams binary audio chunks of any size;
every pose frame goes back as one binary message as soon as its future context has arrived (a
sampled run: its chunk's), stamped with its utterance, its frame index and the index of the
client message that completed it. A JSON ``end`` flushes the utterance (``end`` comes back with
its frame count) and the next chunk starts a new one. Each connection of a sampled run streams
its own sample: offline sampling with its seed (streaming.py).

Outputs: ``positions`` are the network's (J, 3) global positions in cm (``generate``'s
``.raw.npy`` frames); ``bvh`` are the channel values of ``generate``'s ``.bvh`` (the rigid fit,
optionally retargeted onto the server's ``--skeleton``), computed incrementally by
:class:`gesture_jax.rigid_stream.StreamingFit`, ``rigid.ITERATIONS`` frames later. The work of
all connections waiting is done together (:class:`gesture_jax.serve_batches.Batcher`): their
audio pushes in one network call (:func:`gesture_jax.streaming.push_streams`; a sampled run's
connections each alone), their BVH windows in up to one rigid fit per core at a time.

Built on ``websockets``: no dependencies of its own, the protocol's limits (message size,
receive queue, write buffer) as arguments, and ``process_request`` to serve the live page and
``GET /healthz`` and to refuse a handshake (token, Host, Origin) before any audio is read. The
compute runs in a thread pool (JAX releases the GIL), so it never stalls a connection's I/O.
Every refused handshake and every closed connection (with its close code) gives one log line;
SIGTERM or Ctrl-C closes every connection with 1001 and exits 0.

This module holds the server (handshake and connections); the wire format, limits and close codes
are in serve_protocol.py, one connection's streams in serve_session.py, the batches in
serve_batches.py, the operator's process (token, signals, log lines) in serve_process.py. Their
public names are importable from here.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import http
import itertools
import json
import logging
import os
import socket
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from gesture_jax import bvh, retarget, rigid_stream, streaming, viewer
from gesture_jax.errors import AudioError, ConfigError
from gesture_jax.generate import Generator
from gesture_jax.run import load_trained
from gesture_jax.serve_batches import Batcher
from gesture_jax.serve_process import (
    LOOPBACK_NAMES,
    check_host,
    is_loopback,
    log,
    read_token,
    run_server,
    serve_until_interrupted,
)
from gesture_jax.serve_protocol import (
    FORMATS,
    HEADER,
    INVALID,
    KINDS,
    MAX_RIGID_GROUP,
    MAX_SAMPLE_RATE,
    MAX_SAMPLE_SEED,
    POLICY,
    PROTOCOL,
    RIGID_GROUP,
    TRY_AGAIN_LATER,
    UNSUPPORTED,
    Limits,
    Refused,
    skeleton_json,
)
from gesture_jax.serve_session import Session
from gesture_jax.streaming import StreamingGenerator

__all__ = [  # the public names, wherever they live
    "FORMATS",
    "HEADER",
    "HEALTH_PATH",
    "INVALID",
    "KINDS",
    "LOOPBACK_NAMES",
    "MAX_RIGID_GROUP",
    "MAX_SAMPLE_RATE",
    "MAX_SAMPLE_SEED",
    "PAGE",
    "POLICY",
    "PROTOCOL",
    "RIGID_GROUP",
    "TRY_AGAIN_LATER",
    "UNSUPPORTED",
    "ConfigError",
    "GestureServer",
    "Limits",
    "check_host",
    "is_loopback",
    "log",
    "read_token",
    "run_server",
    "serve_until_interrupted",
    "skeleton_json",
]

PAGE = Path(__file__).with_name("live.html")  # served with viewer.with_drawing
HEALTH_PATH = "/healthz"
DEFAULT_LIMITS = Limits()


class GestureServer:
    """The trained run in a work directory served over WebSocket (see the module notes).

    ``target`` retargets the ``bvh`` output onto another skeleton (what ``generate --skeleton``
    does, with its ``name_map`` and ``up``; ``matching`` holds how); ``token`` requires every
    connection to present it (``Authorization: Bearer`` header or ``?token=`` in the URL).
    ``active`` holds the open connections' sessions.
    """

    def __init__(
        self,
        workdir: str | os.PathLike,
        *,
        seed_index: int = 0,
        target: bvh.Clip | None = None,
        name_map: dict | None = None,
        up: str | None = None,
        target_path: str | os.PathLike | None = None,
        token: str | None = None,
        limits: Limits = DEFAULT_LIMITS,
        workers: int | None = None,
    ):
        run = load_trained(workdir)
        if not 0 <= seed_index < run.config.seeds:
            raise ConfigError(
                "--seed-index",
                f"{seed_index} is out of range: the run in {workdir} has {run.config.seeds} seeds",
            )
        self.generator = Generator(run, seed_index)
        self.skeleton = run.skeleton
        self.onto = self.matching = None
        if target is not None:  # refuses a skeleton or name map it cannot use, now
            self.matching = retarget.match(
                self.skeleton, target, name_map, up=up, target_path=target_path
            )
            self.onto = self.matching.apply
        self.token, self.limits = token, limits
        cores = os.cpu_count() or 1  # a thread per core for the fits, one for the network
        self.pool = concurrent.futures.ThreadPoolExecutor(workers or cores + 1)
        self.active: dict[int, Session] = {}
        self.networks = Batcher(self.pool, _push_streams)
        self.fits = Batcher(
            self.pool,
            rigid_stream.solve_windows,
            parts=cores,
            least=rigid_stream.LEAST_WORK,
            size=lambda window: window.work,
        )
        self._ids = itertools.count(1)
        self.host, self.port = "127.0.0.1", 0
        self.stopping = False  # set on SIGTERM: sessions read no further audio

    def warmup(self) -> None:
        """Compile the programs the first connections would otherwise wait for: the network's
        and the rigid fits', for 100 ms pushes (2 frames) of up to ``max_connections``."""
        StreamingGenerator(self.generator, 16000).warmup(streams=self.limits.max_connections)
        rigid_stream.warmup(self.skeleton, 2 * self.limits.max_connections)

    # ------------------------------------------------------------------ handshake

    def _allowed_host(self, host: str) -> bool:
        if not is_loopback(self.host):
            return True  # a token guards it (serve refuses a non-loopback bind without one)
        return host.rsplit(":", 1)[0].lower() in LOOPBACK_NAMES

    def process_request(self, connection: ServerConnection, request):
        """``GET /healthz`` (for load balancers and orchestrators: "ok", no token needed, nothing
        about the run), the page at ``/``; refuse a WebSocket handshake with a wrong token, Host or
        Origin."""
        url = urlsplit(request.path)
        headers = request.headers
        if url.path == HEALTH_PATH and headers.get("Upgrade", "").lower() != "websocket":
            response = connection.respond(http.HTTPStatus.OK, "ok\n")  # says nothing about the run
            response.headers["Cache-Control"] = "no-store"
            return response
        host = headers.get("Host", "")
        if not self._allowed_host(host):  # DNS rebinding: a foreign name resolving to us
            return connection.respond(http.HTTPStatus.FORBIDDEN, f"host {host!r} not allowed\n")
        if headers.get("Upgrade", "").lower() != "websocket":
            if url.path not in ("/", "/index.html"):
                return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")
            page = viewer.with_drawing(PAGE.read_text(encoding="utf-8"))
            response = connection.respond(http.HTTPStatus.OK, page)
            del response.headers["Content-Type"]
            response.headers["Content-Type"] = "text/html; charset=utf-8"
            response.headers["Cache-Control"] = "no-store"
            return response
        origin = headers.get("Origin")
        if origin is not None and origin not in (f"http://{host}", f"https://{host}"):
            log.info("refused a handshake from origin %s (host %s)", origin, host)
            return connection.respond(http.HTTPStatus.FORBIDDEN, "cross-origin use refused\n")
        if self.token is not None:
            given = headers.get("Authorization", "").removeprefix("Bearer ").strip()
            given = given or parse_qs(url.query).get("token", [""])[0]
            if not hmac.compare_digest(given.encode(), self.token.encode()):
                log.info("refused a handshake without the token")
                return connection.respond(http.HTTPStatus.UNAUTHORIZED, "token required\n")
        return None

    # ------------------------------------------------------------------ connections

    async def handle(self, connection: ServerConnection) -> None:
        """One connection: hello, ready, then audio and ``end`` messages until it closes."""
        cid = next(self._ids)
        peer = connection.remote_address
        sock = connection.transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self.limits.send_buffer_bytes)
        code, reason = 1000, ""
        session = None
        try:
            if len(self.active) >= self.limits.max_connections:
                raise Refused(TRY_AGAIN_LATER, f"try again later: {len(self.active)} connections")
            self.active[cid] = None
            try:
                hello = await asyncio.wait_for(connection.recv(), self.limits.hello_timeout_s)
            except TimeoutError:
                raise Refused(POLICY, "no hello within the timeout") from None
            session = await asyncio.get_running_loop().run_in_executor(
                self.pool, Session, self, connection, hello
            )
            self.active[cid] = session
            await connection.send(json.dumps(session.ready))
            await session.exchange()
        except Refused as exc:
            code, reason = exc.code, exc.reason
            await connection.close(code, reason)
        except ConnectionClosed:
            pass
        finally:
            self.active.pop(cid, None)
            if session is not None:
                session.stop()
            if code == 1000:  # not refused by us: websockets' own close (e.g. 1009) or the peer's
                code, reason = _ending(connection)
            log.info("connection %d from %s closed: %d %s", cid, peer, code, reason)

    async def serve(self, host: str = "127.0.0.1", port: int = 8765):
        """A running ``websockets`` server (use ``async with``, or ``await s.serve_forever()``)."""
        self.host = host
        server = await serve(
            self.handle,
            host,
            port,
            process_request=self.process_request,
            max_size=self.limits.max_message_bytes,
            max_queue=16,  # received messages buffered while a push computes; then TCP pushes back
            compression=None,  # float32 frames barely deflate; compressing cost 6 % of the CPU
            close_timeout=2,  # a client that reads nothing gets no longer to take its close frame
            logger=logging.getLogger("gesture_jax.serve.websockets"),
        )
        self.port = server.sockets[0].getsockname()[1]
        return server


def _push_streams(items: list) -> list:
    """The network's batch: ``(stream, samples or None)`` items → each stream's new poses, or
    the ``AudioError`` of a chunk it refuses (that connection's alone: checked first)."""
    results: list = [None] * len(items)
    for i, (stream, chunk) in enumerate(items):
        try:
            if chunk is not None:
                stream.features.check(chunk)
        except AudioError as exc:
            results[i] = exc
    good = [i for i, r in enumerate(results) if r is None]
    poses = streaming.push_streams([items[i][0] for i in good], [items[i][1] for i in good])
    for i, p in zip(good, poses):
        results[i] = p
    return results


def _ending(connection: ServerConnection) -> tuple[int, str]:
    """The close frame that ended a connection: the one sent first (by either side), or 1006
    (no close frame: the connection was lost)."""
    p = connection.protocol
    first = p.close_sent if p.close_sent is not None and not p.close_rcvd_then_sent else None
    first = first or p.close_rcvd or p.close_sent
    return (first.code, first.reason) if first is not None else (1006, "connection lost")
