"""The wire protocol of ``gesture-jax serve`` (docs/protocol.md): the frame header, output kinds
and sample formats, close codes, the server's limits, and the client messages checked and the
server's built (the hello, audio chunks and ``end``; frame messages, a skeleton in ``ready``).
No I/O: the server (serve.py) and its sessions (serve_session.py) share these.
"""

from __future__ import annotations

import dataclasses
import json
import struct

import numpy as np

from gesture_jax import bvh, viewer

PROTOCOL = 1
HEADER = struct.Struct("<BxxxIII")  # kind, utterance, frame, message index (little-endian)
KINDS = {"positions": 1, "bvh": 2}
FORMATS = {"pcm16": np.dtype("<i2"), "float32": np.dtype("<f4")}
MAX_SAMPLE_RATE = 96000  # a hello asking for more is refused (as `generate` reads up to 96 kHz)
# BVH frames a stream's fit holds back by default (rigid_stream.StreamingFit ``group``; a hello's
# "bvh_group", 1 … MAX_RIGID_GROUP, asks for fewer): every push is fitted as it comes, so the
# group adds latency only; the pushes of all connections are solved together (serve_batches)
RIGID_GROUP = MAX_RIGID_GROUP = 20
# A hello's "sample_seed" (sampled runs): PRNGKey keeps 32 bits of a seed (2**32 is seed 0 again)
MAX_SAMPLE_SEED = 2**32 - 1

# Close codes (RFC 6455 §7.4.1); 1009 (message too big) comes from websockets itself.
UNSUPPORTED, INVALID, POLICY, TRY_AGAIN_LATER = 1003, 1007, 1008, 1013


@dataclasses.dataclass(frozen=True)
class Limits:
    """What one server accepts: bounds that keep its memory and CPU finite."""

    max_connections: int = 32  # more get close code 1013 (try again later)
    max_message_bytes: int = 1 << 20  # larger client messages get 1009 (≈ 33 s of PCM16 16 kHz)
    max_pending: int = 400  # frame messages queued for one client (20 s of output) before 1008
    send_buffer_bytes: int = 1 << 16  # the kernel's send buffer per connection (no autotuning
    # to megabytes: a client that stops reading fills it, then the queue, within seconds)
    hello_timeout_s: float = 10.0  # seconds to send the hello


class Refused(Exception):
    """A client message the protocol refuses: close with ``code`` and ``reason``."""

    def __init__(self, code: int, reason: str):
        super().__init__(reason)
        self.code, self.reason = code, reason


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


@dataclasses.dataclass(frozen=True)
class Hello:
    """What a client's hello asks for, checked (``outputs`` in the order of ``KINDS``)."""

    sample_rate: int
    format: str
    outputs: list[str]
    skeleton: str  # "training" or "target"
    group: int  # BVH frames per fit window (rigid_stream.StreamingFit ``group``)
    sample_seed: int | None = None  # a sampled run's sample seed (None: 0)

    @property
    def dtype(self) -> np.dtype:
        return FORMATS[self.format]


def parse_hello(message: str | bytes, can_target: bool, sampled: bool = False) -> Hello:
    """The client's first message checked; ``can_target``: the server has a target skeleton;
    ``sampled``: its run is a sampled model (a hello's ``sample_seed`` applies)."""
    if isinstance(message, bytes):
        raise Refused(POLICY, "binary message before the hello")
    spec = _json_of_type(
        message, "hello", "hello", 'the first message must be {"type": "hello", ...}'
    )
    sr, fmt = spec.get("sample_rate"), spec.get("format", "pcm16")
    outputs = spec.get("outputs", ["positions"])
    if fmt not in FORMATS:
        raise Refused(UNSUPPORTED, f"format {fmt!r} unsupported (pcm16 or float32)")
    if not isinstance(outputs, list) or not outputs or not set(outputs) <= set(KINDS):
        raise Refused(UNSUPPORTED, f"outputs must be a non-empty subset of {list(KINDS)}")
    if not isinstance(sr, int) or isinstance(sr, bool) or not 0 < sr <= MAX_SAMPLE_RATE:
        raise Refused(
            UNSUPPORTED, f"sample_rate must be an integer up to {MAX_SAMPLE_RATE}, got {sr!r}"
        )
    skeleton = spec.get("skeleton", "training")
    if skeleton not in ("training", "target") or (skeleton == "target" and not can_target):
        raise Refused(UNSUPPORTED, f"skeleton {skeleton!r} unavailable on this server")
    group = spec.get("bvh_group", RIGID_GROUP)
    if not isinstance(group, int) or isinstance(group, bool) or not 1 <= group <= MAX_RIGID_GROUP:
        raise Refused(UNSUPPORTED, f"bvh_group must be 1 to {MAX_RIGID_GROUP}, got {group!r}")
    seed = spec.get("sample_seed")
    if seed is not None and not sampled:
        raise Refused(UNSUPPORTED, "sample_seed: this run is deterministic (not a sampled model)")
    if seed is not None and (
        not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed <= MAX_SAMPLE_SEED
    ):
        raise Refused(UNSUPPORTED, f"sample_seed must be 0 to {MAX_SAMPLE_SEED}, got {seed!r}")
    return Hello(sr, fmt, [o for o in KINDS if o in outputs], skeleton, group, seed)


def parse_message(message: str | bytes, dtype: np.dtype) -> np.ndarray | None:
    """A client message after the hello: an audio chunk's samples (float32 in [-1, 1] for
    PCM16), or None for ``end``."""
    if isinstance(message, bytes):
        if len(message) % dtype.itemsize:
            raise Refused(INVALID, "audio chunk is not a whole number of samples")
        samples = np.frombuffer(message, dtype)
        if dtype.kind == "i":
            return samples.astype(np.float32) / 32768.0
        if not np.isfinite(samples).all():
            raise Refused(INVALID, "audio chunk holds NaN or infinite samples")
        return samples
    after = 'text messages after the hello must be {"type": "end"}'
    _json_of_type(message, "end", "message", after)
    return None


def _json_of_type(message: str, kind: str, what: str, otherwise: str) -> dict:
    """A text message as JSON: 1007 if it is not JSON, 1008 (``otherwise``) if it is not an
    object of type ``kind``."""
    try:
        spec = json.loads(message)
    except json.JSONDecodeError as exc:
        raise Refused(INVALID, f"{what} is not JSON ({exc.msg})") from None
    if not isinstance(spec, dict) or spec.get("type") != kind:
        raise Refused(POLICY, otherwise)
    return spec


def frame_messages(
    kind: str, utterance: int, first: int, message: int, rows: np.ndarray
) -> list[bytes]:
    """One binary message per row (frame ``first`` onwards): the header, then the row as
    little-endian float32."""
    return [
        HEADER.pack(KINDS[kind], utterance, first + k, message) + row.tobytes()
        for k, row in enumerate(rows.astype("<f4"))
    ]
