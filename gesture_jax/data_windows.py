"""Lazy 61-frame context windows over a split's recordings, and the padding they share.

A training example is one motion frame and the speech features of the 61 frames centred on it
(±``context``). Windows are never materialised: each file's features are stored once, padded with
``context`` copies of the feature vector of silence on both sides, all files concatenated into one
array, and :func:`gather_windows` slices windows by start index inside jit. Memory therefore stays
O(frames × dims) however large the corpus.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


@dataclasses.dataclass(frozen=True)
class WindowedSet:
    """Recordings of one split, ready for windowed training and per-file evaluation.

    ``padded`` holds every file's features with ``context`` silence frames before and ``future``
    after, concatenated; the window of motion frame i is
    ``padded[starts[i] : starts[i] + context + 1 + future]``.
    """

    names: tuple[str, ...]
    padded: np.ndarray  # (sum(T_f + 2*context), D) float32
    starts: np.ndarray  # (N,) int32
    motion: np.ndarray  # (N, J*6) float32, interleaved [x, y, z, vx, vy, vz] per joint
    lengths: np.ndarray  # (F,) frames per file
    context: int
    future: int | None = None  # future frames per window; None: ``context`` (symmetric)

    @property
    def future_frames(self) -> int:
        return self.context if self.future is None else self.future

    @property
    def num_frames(self) -> int:
        return int(self.starts.shape[0])

    @property
    def width(self) -> int:
        return window_width(self.context, self.future)

    def file_slices(self) -> list[slice]:
        """Row ranges of each file in ``motion`` / ``starts``."""
        ends = np.cumsum(self.lengths)
        return [slice(int(e - n), int(e)) for e, n in zip(ends, self.lengths)]

    def file_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,) int32 indices of the first and of the last frame of each frame's file."""
        ends = np.cumsum(self.lengths)
        first = np.repeat(ends - self.lengths, self.lengths)
        return first.astype(np.int32), np.repeat(ends - 1, self.lengths).astype(np.int32)

    def file_features(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(speech features, silence vector) of every file, read back out of ``padded``."""
        out, offset = [], 0
        for n in self.lengths:
            n = int(n)
            first = offset + self.context
            out.append((self.padded[first : first + n], self.padded[offset]))
            offset += n + self.context + self.future_frames
        return out


def build_windowed_set(
    names: list[str], items: list[dict[str, np.ndarray]], context: int, future: int | None = None
) -> WindowedSet:
    """Pad each file with its silence vector, concatenate, and record one window start per frame
    (``context`` past and ``future`` future frames per window; ``future=None``: ``context``)."""
    padded_parts, starts, offset = [], [], 0
    after = context if future is None else future
    for item in items:
        speech = item["speech"]
        padded_parts.append(pad_sequence(speech, item["silence"], context, future=future))
        starts.append(offset + np.arange(len(speech), dtype=np.int64))
        offset += len(speech) + context + after
    dim = items[0]["speech"].shape[1]
    motion_dim = items[0]["motion"].shape[1]
    return WindowedSet(
        names=tuple(names),
        padded=np.concatenate(padded_parts) if padded_parts else np.zeros((0, dim), np.float32),
        starts=np.concatenate(starts).astype(np.int32) if starts else np.zeros((0,), np.int32),
        motion=np.concatenate([i["motion"] for i in items])
        if items
        else np.zeros((0, motion_dim), np.float32),
        lengths=np.array([len(i["speech"]) for i in items], dtype=np.int64),
        context=context,
        future=future,
    )


def future_frames(data_config) -> int:
    """Future frames per window of a data config: ``data.future_context``, or ``data.context``
    where that is −1 (the paper's symmetric window, and every run recorded before the field)."""
    future = int(data_config.get("future_context", -1))
    return int(data_config.context) if future < 0 else future


def window_width(context: int, future: int | None = None) -> int:
    """Frames in one context window: ``context`` past + the current frame + ``future`` future
    frames (``None``: ``context``, the paper's 30 + 1 + 30)."""
    return context + 1 + (context if future is None else future)


def pad_rows(rows: np.ndarray, fill: np.ndarray, before: int, after: int) -> np.ndarray:
    """``rows`` (T, ...) with ``before`` / ``after`` copies of the row ``fill`` around them.

    The one padding primitive: files are padded with their silence features (training,
    evaluation, generation) and streams with the silence projections (streaming).
    """
    rows = np.asarray(rows)
    fill = np.asarray(fill, rows.dtype)[None, ...]
    return np.concatenate([np.repeat(fill, before, axis=0), rows, np.repeat(fill, after, axis=0)])


def pad_sequence(
    speech: np.ndarray,
    silence: np.ndarray,
    context: int,
    tail: int = 0,
    future: int | None = None,
) -> np.ndarray:
    """One file's features padded with ``context`` silence frames before and ``future + tail``
    after (``future=None``: ``context``; ``tail`` extra frames round a sequence up to a fixed
    compiled length)."""
    after = context if future is None else future
    return pad_rows(np.asarray(speech, np.float32), silence, context, after + tail)


def gather_windows(padded: jax.Array, starts: jax.Array, width: int) -> jax.Array:
    """``(B,)`` window starts → ``(B, width, D)`` windows, sliced inside jit (no materialised
    copy)."""
    offsets = jnp.arange(width, dtype=starts.dtype)
    return padded[starts[:, None] + offsets[None, :]]


def gather_runs(
    padded: jax.Array,
    starts: jax.Array,
    file_first: jax.Array,
    file_last: jax.Array,
    centres: jax.Array,
    run_length: int,
    width: int,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Runs of ``run_length`` consecutive windows, one around each of the ``(R,)`` training frames
    ``centres``, moved inside its file (``WindowedSet.file_bounds``), sliced inside jit.

    Returns ``frames`` (R, L, D), each run's L = run_length + width − 1 distinct padded frames;
    ``windows`` (R, run_length), the training frame of each window; and the masks of real frames
    (R, L) and real windows (R, run_length). Only a file shorter than ``run_length`` has unreal
    ones: its run's extra windows repeat its last frame and its extra frames its last padding
    row. No row outside the run's file is read.
    """
    lo, hi = file_first[centres], file_last[centres]
    first = jnp.clip(centres - (run_length - 1) // 2, lo, jnp.maximum(hi - run_length + 1, lo))
    real = jnp.minimum(hi - first + 1, run_length)[:, None]  # windows of the run in its file
    j = jnp.arange(run_length, dtype=centres.dtype)[None, :]
    rows = jnp.arange(run_length + width - 1, dtype=centres.dtype)[None, :]
    frame_rows = jnp.minimum(starts[first][:, None] + rows, (starts[hi] + width - 1)[:, None])
    windows = jnp.minimum(first[:, None] + j, hi[:, None])
    return padded[frame_rows], windows, rows < real + width - 1, j < real
