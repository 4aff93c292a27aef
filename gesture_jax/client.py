"""A Python client of ``gesture-jax serve``: stream speech, collect the pose frames.

:func:`stream` sends a signal in chunks, at real-time pace or as fast as the server takes them,
and returns what came back (positions, BVH channel values, per-frame latencies);
:func:`write_outputs` writes them as ``generate`` would (``PREFIX.raw.npy``, and with BVH output
``PREFIX.bvh`` and ``PREFIX.npy``), atomically. The wire format is in docs/protocol.md and
:mod:`gesture_jax.serve`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import struct
import time
from pathlib import Path

import numpy as np
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from gesture_jax import bvh, kinematics
from gesture_jax.bvh import Clip, Joint
from gesture_jax.fileio import atomic_path, write_npy


class ServerRefused(Exception):
    """The server refused the handshake (HTTP status) or closed the connection (close code)."""


@dataclasses.dataclass
class Received:
    """One utterance's output: ``positions`` (T, J, 3) and ``values`` (T, C) float32 (or None
    when not asked for), the server's ``ready`` message, and per frame the seconds from sending
    the audio message that completed it to its arrival (``latency_s[kind]``) and whether that
    message was the ``end`` (``by_end[kind]``: the frames a flush gives)."""

    ready: dict
    positions: np.ndarray | None
    values: np.ndarray | None
    latency_s: dict[str, np.ndarray]
    end: dict
    by_end: dict[str, np.ndarray]


def skeleton_clip(desc: dict, frame_time: float) -> Clip:
    """The skeleton a ``ready`` message describes, as a clip without frames."""
    joints = tuple(
        Joint(name, int(parent), np.asarray(offset, np.float64), tuple(channels), bool(end))
        for name, parent, offset, channels, end in zip(
            desc["names"], desc["parents"], desc["offsets"], desc["channels"], desc["end_sites"]
        )
    )
    return Clip(joints, frame_time, np.zeros((0, desc["num_channels"])))


async def stream(
    url: str,
    signal: np.ndarray,
    sr: int,
    *,
    outputs: tuple[str, ...] = ("positions",),
    skeleton: str = "training",
    chunk_s: float = 0.1,
    realtime: bool = False,
    token: str | None = None,
    sample_format: str = "float32",
    bvh_group: int | None = None,
    sample_seed: int | None = None,
) -> Received:
    """Stream mono ``signal`` (float in [-1, 1]) as one utterance; returns what came back.

    ``float32`` sends the samples exactly (the output then equals offline generation of the
    same signal); ``pcm16`` rounds them to 16 bits as a WAV file would. ``bvh_group`` asks for
    BVH frames in smaller groups (lower latency, more server CPU); ``sample_seed``, a sampled
    run's sample seed (the server's default: 0). ``ServerRefused`` if the server refuses or
    closes the connection.
    """
    options = {"bvh_group": bvh_group, "sample_seed": sample_seed}
    try:
        return await _stream(
            url, signal, sr, outputs, skeleton, chunk_s, realtime, token, sample_format, options
        )
    except InvalidStatus as exc:
        body = exc.response.body.decode(errors="replace").strip()
        raise ServerRefused(f"refused: HTTP {exc.response.status_code} {body}") from None
    except ConnectionClosed as exc:
        c = exc.rcvd or exc.sent
        what = f"close code {c.code} {c.reason}" if c is not None else "connection lost"
        raise ServerRefused(f"the server closed the connection: {what}") from None


async def _stream(
    url, signal, sr, outputs, skeleton, chunk_s, realtime, token, sample_format, options
):
    headers = {"Authorization": f"Bearer {token}"} if token else None
    chunk = max(1, int(round(chunk_s * sr)))
    dtype = {"float32": "<f4", "pcm16": "<i2"}[sample_format]
    if sample_format == "pcm16":
        data = np.clip(np.round(np.asarray(signal) * 32768.0), -32768, 32767).astype(dtype)
    else:
        data = np.asarray(signal, dtype)
    async with connect(url, additional_headers=headers, max_size=None) as ws:
        hello = {
            "type": "hello",
            "sample_rate": int(sr),
            "format": sample_format,
            "outputs": list(outputs),
            "skeleton": skeleton,
        }
        hello |= {k: int(v) for k, v in options.items() if v is not None}
        await ws.send(json.dumps(hello))
        ready = json.loads(await ws.recv())
        if ready.get("type") != "ready":
            raise RuntimeError(f"server answered {ready!r}")
        header = struct.Struct(ready["frame_header"]["struct"])
        kinds = {v: k for k, v in ready["frame_header"]["kinds"].items()}
        sent: dict[int, float] = {}
        chunks = -(-len(data) // chunk)  # messages 1 … chunks carry audio, chunks + 1 is the end

        async def send_all():
            start = time.perf_counter()
            for k, a in enumerate(range(0, len(data), chunk)):
                if realtime:
                    await asyncio.sleep(max(0.0, start + a / sr - time.perf_counter()))
                sent[k + 1] = time.perf_counter()
                await ws.send(data[a : a + chunk].tobytes())
            sent[len(sent) + 1] = time.perf_counter()
            await ws.send(json.dumps({"type": "end"}))

        sender = asyncio.create_task(send_all())
        frames: dict[str, list] = {k: [] for k in outputs}
        arrival: dict[str, list] = {k: [] for k in outputs}
        by_end: dict[str, list] = {k: [] for k in outputs}
        try:
            async for message in ws:
                if isinstance(message, str):
                    end = json.loads(message)
                    break
                kind, _, index, msg = header.unpack_from(message)
                name = kinds[kind]
                if index != len(frames[name]):
                    raise RuntimeError(f"{name} frame {index} arrived out of order")
                frames[name].append(np.frombuffer(message, "<f4", offset=header.size))
                arrival[name].append(time.perf_counter() - sent[msg])
                by_end[name].append(msg > chunks)
            else:
                raise RuntimeError("the server closed the connection before the end")
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
    joints = len(ready["positions"]["names"])
    positions = values = None
    if "positions" in outputs:
        positions = np.stack(frames["positions"]).reshape(-1, joints, 3)
    if "bvh" in outputs:
        values = np.stack(frames["bvh"])
    arrays = lambda d, dtype: {k: np.asarray(v, dtype) for k, v in d.items()}
    return Received(ready, positions, values, arrays(arrival, float), end, arrays(by_end, bool))


def write_outputs(received: Received, out_prefix: str | os.PathLike) -> list[Path]:
    """``PREFIX.raw.npy`` (positions) and, with BVH output, ``PREFIX.bvh`` and ``PREFIX.npy``
    (its forward kinematics), as ``generate`` names them; written atomically."""
    prefix = os.fspath(out_prefix)
    paths, writers = [], []
    if received.positions is not None:
        paths.append(Path(prefix + ".raw.npy"))
        writers.append(lambda p: write_npy(p, received.positions.astype(np.float32)))
    if received.values is not None:
        fps = float(received.ready["fps"])
        clip = skeleton_clip(received.ready["bvh"], 1.0 / fps).with_values(
            received.values.astype(np.float64)
        )
        paths += [Path(prefix + ".bvh"), Path(prefix + ".npy")]
        writers.append(lambda p: bvh.write(clip, p))
        writers.append(lambda p: write_npy(p, kinematics.positions(clip).astype(np.float32)))
    with contextlib.ExitStack() as stack:
        tmp = [stack.enter_context(atomic_path(p)) for p in paths]
        for write, t in zip(writers, tmp):
            write(t)
    return paths
