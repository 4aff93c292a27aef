"""The rigid fit of a growing clip (:class:`StreamingFit`) and the batched solve of many streams'
windows (:func:`solve_windows`), equal to :func:`gesture_jax.rigid.fit` of the whole clip.

Each Levenberg–Marquardt iteration of :mod:`gesture_jax.rigid` couples a frame only to its two
neighbours, so frame t of the fit depends on frames t ± ``iterations`` alone: a window that
starts that many frames before the first frame still to give reproduces the whole-clip fit there.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.rigid import ITERATIONS, SMOOTHNESS, _refine, _root_values, _structure

STREAM_BUCKET = 16  # frames: the fewest a batched streaming solve is padded to
MAX_BATCH_FRAMES = 1024  # frames per batched streaming solve (more: several solves)


def stream_bucket(frames: int) -> int:
    """Padded length of a batched streaming solve: a power of two from ``STREAM_BUCKET`` to
    ``MAX_BATCH_FRAMES``, beyond that a multiple of it (few compiled programs)."""
    if frames > MAX_BATCH_FRAMES:
        return -(-frames // MAX_BATCH_FRAMES) * MAX_BATCH_FRAMES
    return max(STREAM_BUCKET, 1 << (max(1, frames) - 1).bit_length())


@dataclasses.dataclass
class Window:
    """Frames one :class:`StreamingFit` has ready to solve: clip frames ``start … until − 1``
    (``positions``) of which ``first … until − 1`` are final once solved; ``end``: the clip ends
    here. Made by :meth:`StreamingFit.prepare`, solved (with other streams' windows) by
    :func:`solve_windows`, given back with :meth:`StreamingFit.finish`."""

    fit: StreamingFit
    start: int
    first: int
    until: int
    positions: np.ndarray
    end: bool


class StreamingFit:
    """:func:`gesture_jax.rigid.fit` of a growing clip: ``push(positions)`` → channel values of
    the frames now final.

    Each iteration of the solve couples a frame only to its two neighbours (their current
    iterate), so after ``iterations`` iterations frame t depends on the positions of frames
    t − iterations … t + iterations alone: frame t is final once frame t + iterations exists,
    and solving a window that starts ``iterations`` frames before the first frame still to give
    reproduces the whole-clip fit there. Concatenated ``push`` and ``flush`` outputs equal
    ``onto(rigid.fit(skeleton, positions)).values`` for the whole clip, up to float32 rounding of
    the differently padded solves (the fit is continuous in its input: within
    :func:`gesture_jax.rigid_bound.difference_bound`).
    ``onto`` maps a fitted clip onto the output skeleton
    (:func:`gesture_jax.retarget.retarget` bound to a target, or nothing); Euler angles are made
    continuous with the frames already given, as the whole-clip ``np.unwrap`` does.

    ``group`` holds final frames back until that many are ready (fewer, larger solves, up to
    ``group − 1`` frames more latency). ``prepare`` / ``finish`` split a push in two so that a
    server solves the windows of all its streams in one call (:func:`solve_windows`).
    """

    def __init__(
        self,
        skeleton: Clip,
        onto: Callable[[Clip], Clip] | None = None,
        *,
        iterations: int = ITERATIONS,
        smoothness: float = SMOOTHNESS,
        group: int = 1,
    ):
        self.group = int(group)
        self.skeleton, self.onto = skeleton, onto or (lambda clip: clip)
        self.structure = _structure(skeleton)
        self.iterations, self.smoothness = int(iterations), float(smoothness)
        out = self.onto(skeleton.with_values(np.zeros((1, skeleton.num_channels))))
        self.output_skeleton = out.with_values(out.values[:0])
        self._rotation = np.array(
            [c.endswith("rotation") for j in out.joints for c in j.channels], dtype=bool
        )
        self.reset()

    @property
    def lookahead(self) -> int:
        """Frames after a frame that must exist before it is final."""
        return self.iterations if self.structure.free else 0

    def reset(self) -> None:
        """Start a new clip."""
        self._positions = np.zeros((0, len(self.skeleton.joints), 3))
        self._base = 0  # clip frame index of self._positions[0]
        self._origin = None
        self._last = None  # the last values row given (continuity of the Euler angles)
        self.num_frames = 0  # frames given so far

    def prepare(self, positions: np.ndarray, end: bool = False) -> Window | None:
        """Append (k, N, 3) positions; the window to solve now (None: no group is ready yet).
        ``end``: the clip ends after them (the window holds every remaining frame)."""
        positions = np.asarray(positions, dtype=np.float64)
        self._positions = np.concatenate([self._positions, positions])
        total = self._base + len(self._positions)
        until = total if end else total - self.lookahead
        if not end and until - self.num_frames < self.group:
            return None
        start = max(0, self.num_frames - self.lookahead)
        window = self._positions[start - self._base :]
        return Window(self, start, self.num_frames, max(until, self.num_frames), window, end)

    def finish(self, window: Window, values: np.ndarray) -> np.ndarray:
        """The (m, C) output channel values of the window's final frames, from its solved
        values (the window's frames × the fit skeleton's channels); after an ``end`` window,
        reset."""
        keep = slice(window.first - window.start, window.until - window.start)
        if window.until > window.first:
            values = self.onto(self.skeleton.with_values(values[keep])).values
            if self._last is not None:
                rot = self._rotation
                values[:, rot] = np.unwrap(
                    np.concatenate([self._last[None, rot], values[:, rot]]), period=360.0, axis=0
                )[1:]
            self._last = values[-1].copy()
        else:
            values = np.zeros((0, self.output_skeleton.num_channels))
        self.num_frames = window.until
        if window.end:
            self.reset()
        else:
            drop = max(0, window.until - self.lookahead) - self._base
            self._positions, self._base = self._positions[drop:], self._base + drop
        return values

    def push(self, positions: np.ndarray) -> np.ndarray:
        """Append (k, N, 3) positions → (m, C) channel values of the frames now final."""
        window = self.prepare(positions)
        if window is None:
            return np.zeros((0, self.output_skeleton.num_channels))
        return self.finish(window, solve_windows([window])[0])

    def flush(self) -> np.ndarray:
        """The clip ends here: the remaining frames' values; then reset."""
        window = self.prepare(np.zeros((0, len(self.skeleton.joints), 3)), end=True)
        return self.finish(window, solve_windows([window])[0])


def solve_windows(windows: list[Window]) -> list[np.ndarray]:
    """Solved channel values (frames × the fit skeleton's channels) of every window, windows of
    streams on one skeleton solved together: one analytic start and one compiled
    Levenberg–Marquardt call per ``MAX_BATCH_FRAMES`` frames (a window never shares a frame with
    another: each is fitted as its own clip)."""
    out: list[np.ndarray | None] = [None] * len(windows)
    groups: dict[tuple, list[int]] = {}
    for i, w in enumerate(windows):
        f = w.fit
        key = (id(f.skeleton), f.structure, f.iterations, f.smoothness)
        groups.setdefault(key, []).append(i)
    for members in groups.values():
        batch: list[int] = []
        for i in [*members, None]:
            frames = sum(len(windows[b].positions) for b in batch)
            if batch and (i is None or frames + len(windows[i].positions) > MAX_BATCH_FRAMES):
                for b, values in zip(batch, _solve_batch([windows[b] for b in batch])):
                    out[b] = values
                batch = []
            if i is not None:
                batch.append(i)
    return out


def _solve_batch(windows: list[Window]) -> list[np.ndarray]:
    fit = windows[0].fit
    if not all(len(w.positions) for w in windows):  # nothing to solve in an empty one
        full = [w for w in windows if len(w.positions)]
        solved = iter(_solve_batch(full) if full else [])
        empty = np.zeros((0, fit.skeleton.num_channels))
        return [next(solved) if len(w.positions) else empty for w in windows]
    lengths = [len(w.positions) for w in windows]
    bounds = np.cumsum([0, *lengths])
    positions = np.concatenate([w.positions for w in windows])
    values = kinematics.solve_rotations(fit.skeleton, positions).values
    if fit.structure.free and len(positions):
        for w, a in zip(windows, bounds):  # a stream keeps its first frame's root as the origin
            if w.fit._origin is None and len(w.positions):
                w.fit._origin = _root_values(fit.skeleton, values[a : a + 1])[0]
        origins = [w.fit._origin for w in windows]
        values = _refine(
            fit.skeleton,
            fit.structure,
            values,
            positions,
            lengths,
            origins,
            fit.iterations,
            fit.smoothness,
            stream_bucket,
        )
    # angles were unwrapped across the windows: undo whole turns, so that each window starts in
    # (−180°, 180°] as a clip of its own does (finish makes later windows continuous again)
    rotation = np.array([c.endswith("rotation") for j in fit.skeleton.joints for c in j.channels])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            values[a:b, rotation] -= 360.0 * np.round(values[a, rotation] / 360.0)
    return np.split(values, bounds[1:-1])
