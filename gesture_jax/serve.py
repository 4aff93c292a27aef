"""``gesture-jax serve``: real-time gestures over WebSocket, one :class:`StreamingGenerator` per
connection (the protocol: docs/protocol.md; running it: docs/serving.md).

A client sends a JSON hello (sample rate, sample format, outputs), gets a JSON ``ready`` (fps,
skeletons, latency), then streams binary audio chunks of any size; every pose frame goes back as
one binary message as soon as its future context has arrived, stamped with its utterance, its
frame index and the index of the client message that completed it. A JSON ``end`` flushes the
utterance (``end`` comes back with its frame count) and the next chunk starts a new one.

Outputs: ``positions`` are the network's (J, 3) global positions in cm (``generate``'s
``.raw.npy`` frames); ``bvh`` are the channel values of ``generate``'s ``.bvh`` (the rigid fit,
optionally retargeted onto the server's ``--skeleton``), computed incrementally by
:class:`gesture_jax.rigid_stream.StreamingFit`, ``rigid.ITERATIONS`` frames later; the windows
of all connections waiting for a fit are solved in one call (``_FitBatcher``).

Built on ``websockets``: no dependencies of its own, the protocol's limits (message size, receive
queue, write buffer) as arguments, and ``process_request`` to serve the live page and
``GET /healthz`` and to refuse a handshake (token, Host, Origin) before any audio is read. The
network compute runs in a thread pool (JAX releases the GIL), so one connection's push never
stalls another's I/O. Every refused handshake and every closed connection (with its close code)
gives one log line; SIGTERM or Ctrl-C closes every connection with 1001 and exits 0.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import dataclasses
import hmac
import http
import ipaddress
import itertools
import json
import logging
import os
import signal
import socket
import struct
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from gesture_jax import audio, bvh, retarget, rigid_stream, viewer
from gesture_jax.errors import AudioError, ConfigError
from gesture_jax.generate import Generator
from gesture_jax.run import load_trained
from gesture_jax.streaming import StreamingGenerator

PROTOCOL = 1
HEADER = struct.Struct("<BxxxIII")  # kind, utterance, frame, message index (little-endian)
KINDS = {"positions": 1, "bvh": 2}
FORMATS = {"pcm16": np.dtype("<i2"), "float32": np.dtype("<f4")}
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
MAX_SAMPLE_RATE = 96000  # a hello asking for more is refused (as `generate` reads up to 96 kHz)
# BVH frames a stream's fit holds back by default (rigid_stream.StreamingFit ``group``; a hello's
# "bvh_group", 1 … MAX_RIGID_GROUP, asks for fewer): 20 + 2 · 6 frames per window, one window per
# second of speech; the windows of all connections are solved together (_FitBatcher)
RIGID_GROUP = MAX_RIGID_GROUP = 20
PAGE = Path(__file__).with_name("live.html")  # served with viewer.with_drawing
HEALTH_PATH = "/healthz"

# Close codes (RFC 6455 §7.4.1); 1009 (message too big) comes from websockets itself.
UNSUPPORTED, INVALID, POLICY, TRY_AGAIN_LATER = 1003, 1007, 1008, 1013

log = logging.getLogger("gesture_jax.serve")


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one server accepts: bounds that keep its memory and CPU finite."""

    max_connections: int = 32  # more get close code 1013 (try again later)
    max_message_bytes: int = 1 << 20  # larger client messages get 1009 (≈ 33 s of PCM16 16 kHz)
    max_pending: int = 400  # frame messages queued for one client (20 s of output) before 1008
    send_buffer_bytes: int = 1 << 16  # the kernel's send buffer per connection (no autotuning
    # to megabytes: a client that stops reading fills it, then the queue, within seconds)
    hello_timeout_s: float = 10.0  # seconds to send the hello


class _Refused(Exception):
    """A client message the protocol refuses: close with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code, self.reason = code, reason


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


def skeleton_json(clip: bvh.Clip) -> dict:
    """A skeleton as the ``ready`` message describes it: node names, parents, which nodes are on
    the left (by name, as the viewer draws them), offsets (cm), each node's BVH channels (empty
    for End Sites) and which nodes are End Sites."""
    return {
        "names": list(clip.joint_names),
        "parents": [int(p) for p in clip.parents],
        "left": viewer.left_side(clip.joint_names),
        "offsets": np.asarray(clip.offsets, float).round(6).tolist(),
        "channels": [list(j.channels) for j in clip.joints],
        "end_sites": [bool(j.is_end_site) for j in clip.joints],
        "num_channels": int(clip.num_channels),
    }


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
        limits: Limits = Limits(),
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
        self.pool = concurrent.futures.ThreadPoolExecutor(workers or os.cpu_count() or 2)
        self.active: dict[int, _Session] = {}
        self.fits = _FitBatcher(self.pool)
        self._ids = itertools.count(1)
        self.host, self.port = "127.0.0.1", 0
        self.stopping = False  # set on SIGTERM: sessions read no further audio

    def warmup(self) -> None:
        """Compile the programs the first connections would otherwise wait for: the network's,
        and the batched rigid solves of up to ``max_connections`` one-second windows."""
        StreamingGenerator(self.generator, 16000).warmup()
        fit = rigid_stream.StreamingFit(self.skeleton)
        window = RIGID_GROUP + 2 * fit.lookahead
        most = rigid_stream.stream_bucket(self.limits.max_connections * window)
        frames = rigid_stream.STREAM_BUCKET
        while frames <= min(most, rigid_stream.MAX_BATCH_FRAMES):
            fit.push(np.zeros((frames, len(self.skeleton.joints), 3)))
            fit.reset()
            frames *= 2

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
                raise _Refused(TRY_AGAIN_LATER, f"try again later: {len(self.active)} connections")
            self.active[cid] = None
            try:
                hello = await asyncio.wait_for(connection.recv(), self.limits.hello_timeout_s)
            except TimeoutError:
                raise _Refused(POLICY, "no hello within the timeout") from None
            session = await asyncio.get_running_loop().run_in_executor(
                self.pool, _Session, self, connection, hello
            )
            self.active[cid] = session
            await connection.send(json.dumps(session.ready))
            await session.run()
        except _Refused as exc:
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
            close_timeout=2,  # a client that reads nothing gets no longer to take its close frame
            logger=logging.getLogger("gesture_jax.serve.websockets"),
        )
        self.port = server.sockets[0].getsockname()[1]
        return server


def _ending(connection: ServerConnection) -> tuple[int, str]:
    """The close frame that ended a connection: the one sent first (by either side), or 1006
    (no close frame: the connection was lost)."""
    p = connection.protocol
    first = p.close_sent if p.close_sent is not None and not p.close_rcvd_then_sent else None
    first = first or p.close_rcvd or p.close_sent
    return (first.code, first.reason) if first is not None else (1006, "connection lost")


class _Session:
    """One connection's streams and its bounded outgoing queue."""

    def __init__(self, server: GestureServer, connection: ServerConnection, hello):
        self.server, self.connection = server, connection
        if isinstance(hello, bytes):
            raise _Refused(POLICY, "binary message before the hello")
        try:
            spec = json.loads(hello)
        except json.JSONDecodeError as exc:
            raise _Refused(INVALID, f"hello is not JSON ({exc.msg})") from None
        if not isinstance(spec, dict) or spec.get("type") != "hello":
            raise _Refused(POLICY, 'the first message must be {"type": "hello", ...}')
        sr, fmt = spec.get("sample_rate"), spec.get("format", "pcm16")
        outputs = spec.get("outputs", ["positions"])
        if fmt not in FORMATS:
            raise _Refused(UNSUPPORTED, f"format {fmt!r} unsupported (pcm16 or float32)")
        if not isinstance(outputs, list) or not outputs or not set(outputs) <= set(KINDS):
            raise _Refused(UNSUPPORTED, f"outputs must be a non-empty subset of {list(KINDS)}")
        if not isinstance(sr, int) or isinstance(sr, bool) or not 0 < sr <= MAX_SAMPLE_RATE:
            raise _Refused(
                UNSUPPORTED, f"sample_rate must be an integer up to {MAX_SAMPLE_RATE}, got {sr!r}"
            )
        skeleton = spec.get("skeleton", "training")
        if skeleton not in ("training", "target") or (skeleton == "target" and server.onto is None):
            raise _Refused(UNSUPPORTED, f"skeleton {skeleton!r} unavailable on this server")
        try:
            self.stream = StreamingGenerator(server.generator, sr)
        except AudioError as exc:
            raise _Refused(UNSUPPORTED, f"sample rate {sr} unsupported ({exc.problem})") from None
        self.dtype, self.outputs = FORMATS[fmt], [o for o in KINDS if o in outputs]
        onto = server.onto if skeleton == "target" else None
        group = spec.get("bvh_group", RIGID_GROUP)
        if (
            not isinstance(group, int)
            or isinstance(group, bool)
            or not 1 <= group <= MAX_RIGID_GROUP
        ):
            raise _Refused(UNSUPPORTED, f"bvh_group must be 1 to {MAX_RIGID_GROUP}, got {group!r}")
        self.fit = None
        if "bvh" in outputs:
            self.fit = rigid_stream.StreamingFit(server.skeleton, onto, group=group)
        self.queue: asyncio.Queue = asyncio.Queue(server.limits.max_pending)
        self.utterance = self.message = 0
        fps = audio.FPS
        latency = {"positions": self.stream.latency_s}
        if self.fit is not None:
            latency["bvh"] = self.stream.latency_s + (self.fit.lookahead + group - 1) / fps
        self.ready = {
            "type": "ready",
            "protocol": PROTOCOL,
            "fps": fps,
            "sample_rate": sr,
            "format": fmt,
            "outputs": self.outputs,
            "frame_header": {"struct": HEADER.format, "size": HEADER.size, "kinds": KINDS},
            "latency_s": {k: round(v, 4) for k, v in latency.items() if k in self.outputs},
            "positions": skeleton_json(server.skeleton),
        }
        if self.fit is not None:
            self.ready["bvh"] = skeleton_json(self.fit.output_skeleton)

    def _frames(self, poses: np.ndarray, first: int, values: np.ndarray | None, vfirst: int):
        """Binary frame messages for new positions (from frame ``first``) and channel values."""
        out = []
        if "positions" in self.outputs:
            for k, pose in enumerate(poses.astype("<f4")):
                head = HEADER.pack(KINDS["positions"], self.utterance, first + k, self.message)
                out.append(head + pose.tobytes())
        if values is not None:
            for k, row in enumerate(values.astype("<f4")):
                head = HEADER.pack(KINDS["bvh"], self.utterance, vfirst + k, self.message)
                out.append(head + row.tobytes())
        return out

    def _poses(self, samples: np.ndarray | None) -> np.ndarray:
        """Compute (in the pool): the pose frames of audio samples, or with None the rest of
        the utterance."""
        return self.stream.flush() if samples is None else self.stream.push(samples)

    async def _push(self, samples: np.ndarray | None) -> list:
        """The messages for audio samples, or with None the rest of the utterance and its
        ``end`` message; the BVH windows solved with those of the other connections."""
        loop = asyncio.get_running_loop()
        first, end = self.stream.num_frames, samples is None
        poses = await loop.run_in_executor(self.server.pool, self._poses, samples)
        values, vfirst = None, 0
        if self.fit is not None:
            vfirst = self.fit.num_frames
            window = self.fit.prepare(poses, end=end)
            values = np.zeros((0, self.fit.output_skeleton.num_channels))
            if window is not None:
                solved = await self.server.fits.solve(window)
                values = await loop.run_in_executor(
                    self.server.pool, self.fit.finish, window, solved
                )
        messages = self._frames(poses, first, values, vfirst)
        if end:
            done = {"type": "end", "utterance": self.utterance, "frames": first + len(poses)}
            messages.append(json.dumps(done))
            self.utterance += 1
        return messages

    def _enqueue(self, messages: list) -> None:
        for m in messages:
            try:
                self.queue.put_nowait(m)
            except asyncio.QueueFull:
                raise _Refused(
                    POLICY, f"slow reader: {self.queue.maxsize} frame messages unread"
                ) from None

    async def _send(self) -> None:
        while True:
            await self.connection.send(await self.queue.get())
            self.queue.task_done()

    async def run(self) -> None:
        self._sender = asyncio.create_task(self._send())
        try:
            async for message in self.connection:
                if self.server.stopping:  # shutting down: what is queued is not computed
                    break
                self.message += 1
                if isinstance(message, bytes):
                    if len(message) % self.dtype.itemsize:
                        raise _Refused(INVALID, "audio chunk is not a whole number of samples")
                    samples = np.frombuffer(message, self.dtype)
                    if self.dtype.kind == "i":
                        samples = samples.astype(np.float32) / 32768.0
                    elif not np.isfinite(samples).all():
                        raise _Refused(INVALID, "audio chunk holds NaN or infinite samples")
                else:
                    try:
                        control = json.loads(message)
                    except json.JSONDecodeError as exc:
                        raise _Refused(INVALID, f"message is not JSON ({exc.msg})") from None
                    if not isinstance(control, dict) or control.get("type") != "end":
                        raise _Refused(
                            POLICY, 'text messages after the hello must be {"type": "end"}'
                        )
                    samples = None
                try:
                    out = await self._push(samples)
                except AudioError as exc:  # e.g. float samples beyond [-1, 1]
                    raise _Refused(INVALID, exc.problem) from None
                self._enqueue(out)
        finally:
            self._sender.cancel()

    def stop(self) -> None:
        """Drop the queued output (the connection is gone)."""
        if hasattr(self, "_sender"):
            self._sender.cancel()
        while not self.queue.empty():
            self.queue.get_nowait()


class _FitBatcher:
    """The rigid fits of all connections together: windows submitted while a solve runs are
    solved together in the next (:func:`gesture_jax.rigid_stream.solve_windows`, in ``parts``
    calls side by side, one per core), so under load a solve covers every waiting stream rather
    than one stream per call."""

    def __init__(self, pool: concurrent.futures.Executor, parts: int | None = None):
        self.pool = pool
        # one compiled solve runs on one core: the waiting windows are split across the cores
        self.parts = parts or os.cpu_count() or 1
        self._waiting: list[tuple[rigid_stream.Window, asyncio.Future]] = []
        self._running = False
        self.batch_sizes: list[int] = []  # windows per solve (the load benchmark reads it)

    async def solve(self, window: rigid_stream.Window) -> np.ndarray:
        """The window's solved channel values (as ``solve_windows`` gives them)."""
        future = asyncio.get_running_loop().create_future()
        self._waiting.append((window, future))
        if not self._running:
            self._running = True
            self._task = asyncio.create_task(self._drain())  # held: the loop keeps weak refs
        return await future

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            while self._waiting:
                batch, self._waiting = self._waiting, []
                self.batch_sizes.append(len(batch))
                windows = [w for w, _ in batch]
                step = -(-len(windows) // self.parts)
                try:
                    parts = await asyncio.gather(
                        *(
                            loop.run_in_executor(
                                self.pool, rigid_stream.solve_windows, windows[a : a + step]
                            )
                            for a in range(0, len(windows), step)
                        )
                    )
                    solved = [values for part in parts for values in part]
                except Exception as exc:  # every waiting stream gets the failure
                    solved = [exc] * len(batch)
                for (_, future), values in zip(batch, solved):
                    if future.done():
                        continue
                    if isinstance(values, Exception):
                        future.set_exception(values)
                    else:
                        future.set_result(values)
        finally:
            self._running = False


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
