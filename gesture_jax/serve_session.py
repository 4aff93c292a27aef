"""One connection of ``gesture-jax serve`` after its handshake: the hello checked against the
protocol (serve_protocol.py), its streams (positions, and the BVH fit; each push goes to the
server's batches, serve_batches.py), the audio and ``end`` messages turned into frame messages,
and the bounded outgoing queue that closes a slow reader with 1008.
"""

from __future__ import annotations

import asyncio
import json
from typing import TYPE_CHECKING

import numpy as np
from websockets.asyncio.server import ServerConnection

from gesture_jax import framerate, rigid_stream
from gesture_jax.errors import AudioError
from gesture_jax.serve_protocol import (
    HEADER,
    INVALID,
    KINDS,
    POLICY,
    PROTOCOL,
    UNSUPPORTED,
    Refused,
    frame_messages,
    parse_hello,
    parse_message,
    skeleton_json,
)
from gesture_jax.streaming import StreamingGenerator

if TYPE_CHECKING:
    from gesture_jax.serve import GestureServer


class Session:
    """One connection's streams and its bounded outgoing queue."""

    def __init__(self, server: GestureServer, connection: ServerConnection, message):
        self.server, self.connection = server, connection
        sampled = server.generator.predictor.sampled
        self.hello = hello = parse_hello(message, server.onto is not None, sampled)
        try:
            self.stream = StreamingGenerator(
                server.generator, hello.sample_rate, sample_seed=hello.sample_seed
            )
        except AudioError as exc:
            raise Refused(
                UNSUPPORTED, f"sample rate {hello.sample_rate} unsupported ({exc.problem})"
            ) from None
        self.dtype, self.outputs = hello.dtype, hello.outputs
        onto = server.onto if hello.skeleton == "target" else None
        self.fit = None
        if "bvh" in self.outputs:
            self.fit = rigid_stream.StreamingFit(server.skeleton, onto, group=hello.group)
        self.queue: asyncio.Queue = asyncio.Queue(server.limits.max_pending)
        self.utterance = self.message = 0
        fps = framerate.FPS
        latency = {"positions": self.stream.latency_s}
        if self.fit is not None:
            latency["bvh"] = self.stream.latency_s + (self.fit.lookahead + hello.group - 1) / fps
        self.ready = {
            "type": "ready",
            "protocol": PROTOCOL,
            "fps": fps,
            "sample_rate": hello.sample_rate,
            "format": hello.format,
            "outputs": self.outputs,
            "frame_header": {"struct": HEADER.format, "size": HEADER.size, "kinds": KINDS},
            "latency_s": {k: round(v, 4) for k, v in latency.items() if k in self.outputs},
            "positions": skeleton_json(server.skeleton),
        }
        if sampled:  # this connection's own sample (docs/protocol.md)
            self.ready["sample_seed"] = self.stream.sample_seed
        if self.fit is not None:
            self.ready["bvh"] = skeleton_json(self.fit.output_skeleton)

    def _frames(self, poses: np.ndarray, first: int, values: np.ndarray | None, vfirst: int):
        """Binary frame messages for new positions (from frame ``first``) and channel values."""
        out = []
        if "positions" in self.outputs:
            out += frame_messages("positions", self.utterance, first, self.message, poses)
        if values is not None:
            out += frame_messages("bvh", self.utterance, vfirst, self.message, values)
        return out

    def _sampled_poses(self, samples: np.ndarray | None) -> np.ndarray:
        """Compute (in the pool): a sampled stream's pose frames of audio samples, or with None
        the rest of the utterance (each connection its own sample: not batched)."""
        return self.stream.flush() if samples is None else self.stream.push(samples)

    async def _push(self, samples: np.ndarray | None) -> list:
        """The messages for audio samples, or with None the rest of the utterance and its
        ``end`` message; the network and the BVH fit run with the other connections'."""
        loop = asyncio.get_running_loop()
        first, end = self.stream.num_frames, samples is None
        if self.stream.sampled:
            poses = await loop.run_in_executor(self.server.pool, self._sampled_poses, samples)
        else:
            poses = await self.server.networks.submit((self.stream, samples))
        values, vfirst = None, 0
        if self.fit is not None:
            vfirst = self.fit.num_frames
            window = self.fit.prepare(poses, end=end)
            values = np.zeros((0, self.fit.output_skeleton.num_channels))
            if window is not None:
                solved = await self.server.fits.submit(window)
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
                raise Refused(
                    POLICY, f"slow reader: {self.queue.maxsize} frame messages unread"
                ) from None

    async def _send(self) -> None:
        while True:
            await self.connection.send(await self.queue.get())
            self.queue.task_done()

    async def exchange(self) -> None:
        """Audio and ``end`` messages in, frame messages out, until the connection closes."""
        self._sender = asyncio.create_task(self._send())
        try:
            async for message in self.connection:
                if self.server.stopping:  # shutting down: what is queued is not computed
                    break
                self.message += 1
                samples = parse_message(message, self.dtype)
                try:
                    out = await self._push(samples)
                except AudioError as exc:  # e.g. float samples beyond [-1, 1]
                    raise Refused(INVALID, exc.problem) from None
                self._enqueue(out)
        finally:
            self._sender.cancel()

    def stop(self) -> None:
        """Drop the queued output (the connection is gone)."""
        if hasattr(self, "_sender"):
            self._sender.cancel()
        while not self.queue.empty():
            self.queue.get_nowait()
