"""The rigid fit of a growing clip (:class:`StreamingFit`) and the batched solve of many streams'
pushes (:func:`solve_windows`), equal to :func:`gesture_jax.rigid.fit` of the whole clip.

A wavefront (staircase) of the fit's Levenberg–Marquardt iterations. Iteration k of frame s
reads iterate k − 1 of frames s − 1, s, s + 1 alone (block Jacobi: the damping depends on k
only, the neighbour weights on whether s ± 1 exist), so once frame L has arrived, frame L − k
can take its k-th iteration. A stream keeps the frames not yet final, each with its current
and previous iterate and its level (iterations taken); a push raises, for k = 1 … iterations
in turn, every frame whose three inputs are at level k − 1 (the left neighbour, already at k,
gives its previous iterate). Frames at the last level are final. A new frame costs one
analytic start and ``iterations`` frame-iterations, as in the whole-clip fit, where solving a
window from the analytic start again on each push cost 2 · iterations + group of each.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import kinematics, rigid_start
from gesture_jax.bvh import Clip
from gesture_jax.rigid import (
    ITERATIONS,
    SMOOTHNESS,
    _iterate,
    _structure,
    _write_fit,
)

# frames of a level iterated together: a level runs as many of these chunks as it has frames
# for (a loop of its own length), so a push pays for its own frames, not a padded width
STEP_CHUNK = 8
LEAST_WORK = STEP_CHUNK * ITERATIONS  # frame-iterations worth a core: a full chunk per level
# frames of state per frame of a level, for warming up: a stream's buffer holds iterations + 1 +
# k frames for k new, so pushes of 1 to 3 frames stay within 8 · the level's frames
SLOTS_PER_STEP = 8
# frames the analytic start of a tick's new frames is padded to, at least: its float64 program
# takes about 9 s to compile and little to run, so one size serves the pushes of 32 connections
START_FRAMES = 64


def bucket(n: int, least: int) -> int:
    """A batched staircase's padded size for n: a power of two, at least ``least`` (few
    compiled programs)."""
    return max(least, 1 << (max(1, int(n)) - 1).bit_length())


@dataclasses.dataclass
class Window:
    """One push of a :class:`StreamingFit` to solve: its new ``positions`` (k, N, 3), whether
    the clip ends after them, and the staircase's ``steps``: per level, the frames of the
    stream's buffer (old frames, then the new) raised to it, their neighbours and weights.
    Made by :meth:`StreamingFit.prepare`, solved (with other streams' pushes) by
    :func:`solve_windows`, given back with :meth:`StreamingFit.finish`."""

    fit: StreamingFit
    positions: np.ndarray
    end: bool
    levels: np.ndarray  # every buffer frame's level after the push
    steps: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
    final: slice  # the buffer frames that the push makes final

    @property
    def work(self) -> int:
        """Frame-iterations of its staircase: its part of a batch's cost."""
        return sum(len(step[0]) for step in self.steps)


@dataclasses.dataclass
class Solved:
    """A solved :class:`Window`: the stream's buffer after it (float32 state centred on
    ``origin``; the analytic start's channel values ``values``) and the channel values of the
    frames it made final (``final``, the fit skeleton's)."""

    local: np.ndarray  # (F, N, 3, 3) current iterate
    prev: np.ndarray  # (F, N, 3, 3) previous level's iterate
    root: np.ndarray  # (F, 3)
    target: np.ndarray  # (F, N, 3)
    values: np.ndarray  # (F, C)
    origin: np.ndarray | None
    final: np.ndarray | None = None

    def then(self, other: Solved) -> Solved:
        """These frames followed by ``other``'s (its origin)."""
        join = lambda name: np.concatenate([getattr(self, name), getattr(other, name)])
        return Solved(*(join(f) for f in _STATE), other.origin)

    def frames(self, part: slice) -> Solved:
        """The buffer's frames ``part``."""
        return Solved(*(getattr(self, f)[part] for f in _STATE), self.origin)


_STATE = ("local", "prev", "root", "target", "values")


def _plan(levels: np.ndarray, first: int, new: int, end: bool, iterations: int):
    """The staircase of one push: the buffer's levels after it and, per level k = 1 …
    ``iterations``, (frames, left neighbours, whether a left neighbour gives its previous
    iterate, right neighbours, weights (·, 2)) in buffer indices. ``levels``: the old frames'
    (non-increasing, adjacent ones at most one apart); ``first``: the clip index of the buffer's
    first frame; ``new``: frames appended; ``end``: the clip ends after them."""
    levels = np.concatenate([levels, np.zeros(new, int)])
    n = len(levels)
    index = np.arange(n)
    steps = []
    for k in range(1, iterations + 1):
        right_ready = np.append(levels[1:] == k - 1, end)[:n]  # the last frame: at the end
        raised = index[(levels == k - 1) & right_ready]
        left = np.maximum(raised - 1, 0)
        weights = np.stack([first + raised > 0, raised < n - 1], axis=1).astype(np.float32)
        right = np.minimum(raised + 1, n - 1)
        steps.append((raised, left, levels[left] == k, right, weights))
        levels[raised] = k
    return levels, steps


class StreamingFit:
    """:func:`gesture_jax.rigid.fit` of a growing clip: ``push(positions)`` → channel values of
    the frames now final.

    Frame t is final once frame t + ``iterations`` exists (see the module's description).
    Concatenated ``push`` and ``flush`` outputs equal ``onto(rigid.fit(skeleton,
    positions)).values`` for the whole clip, up to float32 rounding of the differently batched
    per-frame operations (the fit is continuous in its input: within
    :func:`gesture_jax.rigid_bound.difference_bound`). ``onto`` maps a fitted clip onto the
    output skeleton (:func:`gesture_jax.retarget.retarget` bound to a target, or nothing); Euler
    angles are made continuous with the frames already given, as the whole-clip ``np.unwrap``
    does.

    ``group`` holds final frames back until that many are ready (up to ``group − 1`` frames more
    latency; every push is solved as it comes, so it saves no computation). ``prepare`` /
    ``finish`` split a push in two so that a server solves the pushes of all its streams in one
    call (:func:`solve_windows`); a stream's push is finished before its next is prepared.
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
        n, c = len(self.skeleton.joints), self.skeleton.num_channels
        rotations = np.zeros((0, n, 3, 3), np.float32)
        empty = (np.zeros((0, 3), np.float32), np.zeros((0, n, 3), np.float32), np.zeros((0, c)))
        self._buffer = Solved(rotations, rotations, *empty, None)
        self._levels = np.zeros(0, int)
        self._base = 0  # clip index of the buffer's first frame
        self._final = 0  # frames final so far (the buffer keeps the last as a left neighbour)
        self._held = np.zeros((0, c))  # final frames' values not yet given (``group``)
        self._last = None  # the last values row given (continuity of the Euler angles)
        self.num_frames = 0  # frames given so far

    def prepare(self, positions: np.ndarray, end: bool = False) -> Window | None:
        """The push of (k, N, 3) positions to solve (None: nothing to do). ``end``: the clip
        ends after them."""
        positions = np.asarray(positions, dtype=np.float64)
        if not len(positions) and not end:
            return None
        iterations = self.iterations if self.structure.free else 0
        levels, steps = _plan(self._levels, self._base, len(positions), end, iterations)
        final = slice(self._final - self._base, int((levels == iterations).sum()))
        return Window(self, positions, end, levels, steps, final)

    def finish(self, window: Window, solved: Solved) -> np.ndarray:
        """The (m, C) output channel values of the frames now final and released (``group``),
        from the solved push; after an ``end`` push, every remaining frame, then reset."""
        done = window.final.stop
        self._held = np.concatenate([self._held, solved.final])
        self._final = self._base + done
        drop = max(0, done - 1)  # the last final frame stays: its next neighbour's left one
        self._buffer, self._levels = solved.frames(slice(drop, None)), window.levels[drop:]
        self._base += drop
        values = np.zeros((0, self.output_skeleton.num_channels))
        if len(self._held) and (len(self._held) >= self.group or window.end):
            values = self.onto(self.skeleton.with_values(self._held)).values
            rot = self._rotation
            start = [] if self._last is None else [self._last[None, rot]]
            turns = np.unwrap(np.concatenate([*start, values[:, rot]]), period=360.0, axis=0)
            values[:, rot] = turns[len(start) :]
            self._last, self._held = values[-1].copy(), self._held[:0]
            self.num_frames += len(values)
        if window.end:
            self.reset()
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


def solve_windows(windows: list[Window]) -> list[Solved]:
    """Every push solved, pushes of streams on one skeleton together: one analytic start of
    their new frames and one compiled staircase (all levels) per skeleton."""
    out: list[Solved | None] = [None] * len(windows)
    groups: dict[tuple, list[int]] = {}
    for i, w in enumerate(windows):
        f = w.fit
        key = (id(f.skeleton), f.structure, f.iterations, f.smoothness)
        groups.setdefault(key, []).append(i)
    for members in groups.values():
        for i, solved in zip(members, _solve_batch([windows[i] for i in members])):
            out[i] = solved
    return out


def _solve_batch(windows: list[Window]) -> list[Solved]:
    fit = windows[0].fit
    skeleton, structure = fit.skeleton, fit.structure
    bounds = np.cumsum([0, *(len(w.positions) for w in windows)])
    n, c = len(skeleton.joints), skeleton.num_channels
    t = bounds[-1]
    start, local, root = np.zeros((t, c)), np.zeros((t, n, 3, 3)), np.zeros((t, 3))
    if t:
        positions = np.concatenate([w.positions for w in windows])
        if structure.free:
            local, root = _analytic_start(skeleton, positions)
            held = [j for j in range(n) if j not in structure.free]  # the fit writes the rest
            start = rigid_start.channel_values(skeleton, local, root, held)
        else:  # without fitted joints the fit is the analytic solve itself
            start = kinematics.solve_rotations(skeleton, positions).values
        _own_turns(skeleton, start, bounds)
    buffers = []
    for w, a, b in zip(windows, bounds[:-1], bounds[1:]):
        old = w.fit._buffer
        origin = old.origin
        if origin is None and b > a and structure.free:  # a stream's first frame's root
            origin = root[a]
        centre = np.zeros(3) if origin is None else origin
        turns = local[a:b].astype(np.float32)
        new = Solved(
            turns,
            turns,
            (root[a:b] - centre).astype(np.float32),
            (w.positions - centre).astype(np.float32),
            start[a:b],
            origin,
        )
        buffers.append(old.then(new))
    if any(w.work for w in windows):
        buffers = _climb(fit, windows, buffers)
    return _finals(fit, windows, buffers)


_STARTS: dict[int, tuple[Clip, Callable]] = {}  # id(skeleton) → (skeleton, its jitted start)


def _analytic_start(skeleton: Clip, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gesture_jax.kinematics.solve_rotations` of (T, N, 3) positions as the fit starts
    from it, in JAX (:func:`gesture_jax.rigid_start.analytic_start`, float64: tested equal to it
    within 1e-9): local rotations (T, N, 3, 3) and the root's translation (T, 3). One compiled
    call for up to ``START_FRAMES`` frames (then one per power of two), where the numpy solve's
    per-joint steps cost ~40 ms per call whatever the frames."""
    if id(skeleton) not in _STARTS:
        _STARTS[id(skeleton)] = (
            skeleton,
            jax.jit(functools.partial(rigid_start.analytic_start, skeleton)),
        )
    start = _STARTS[id(skeleton)][1]
    t = len(positions)
    padded = np.concatenate([positions, np.repeat(positions[-1:], bucket(t, START_FRAMES) - t, 0)])
    with rigid_start.float64():
        local, root = start(jnp.asarray(padded, jnp.float64))
        return np.asarray(local)[:t], np.asarray(root)[:t]


def _finals(fit: StreamingFit, windows: list[Window], buffers: list[Solved]) -> list[Solved]:
    """The buffers with the channel values of the frames each push made final, written for all
    pushes at once (one conversion to Euler angles per joint)."""
    parts = [s.frames(w.final) for w, s in zip(windows, buffers)]
    values = np.concatenate([s.values for s in parts])
    if fit.structure.free and len(values):
        root = np.concatenate([s.root.astype(np.float64) + s.origin for s in parts])
        local = np.concatenate([s.local for s in parts]).astype(np.float64)
        _write_fit(fit.skeleton, fit.structure, values, local, root)
    bounds = np.cumsum([0, *(len(s.values) for s in parts)])
    _own_turns(fit.skeleton, values, bounds)
    return [
        dataclasses.replace(s, final=values[a:b])
        for s, a, b in zip(buffers, bounds[:-1], bounds[1:])
    ]


def _own_turns(skeleton: Clip, values: np.ndarray, bounds: np.ndarray) -> None:
    """Undo whole turns of the rotation channels (T, C), in place, so that each part
    ``bounds[i] … bounds[i + 1] − 1`` starts in (−180°, 180°] as a clip of its own does (angles
    were unwrapped across the parts; ``finish`` makes a stream's parts continuous again)."""
    rotation = np.array([c.endswith("rotation") for j in skeleton.joints for c in j.channels])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            values[a:b, rotation] -= 360.0 * np.round(values[a, rotation] / 360.0)


def _climb(fit: StreamingFit, windows: list[Window], buffers: list[Solved]):
    """The buffers after the pushes' staircases, solved in one compiled call: the state padded
    to a power of two of frames (which alone picks the program), each level's frames in chunks
    of ``STEP_CHUNK``."""
    offsets = np.cumsum([0, *(len(s.root) for s in buffers)])
    slots = bucket(offsets[-1], STEP_CHUNK)
    levels = len(windows[0].steps)
    plan = np.full((levels, 4, slots), slots)  # padded entries: beyond the state (ignored)
    weights = np.zeros((levels, slots, 2), np.float32)
    chunks = np.zeros(levels, np.int32)
    for k in range(levels):
        steps = [w.steps[k] for w in windows]
        entries = np.concatenate(
            [
                np.stack([r + o, left + o, lp, right + o])
                for (r, left, lp, right, _), o in zip(steps, offsets)
            ],
            axis=1,
        )
        plan[k, :, : entries.shape[1]] = entries
        weights[k, : entries.shape[1]] = np.concatenate([s[4] for s in steps])
        chunks[k] = -(-entries.shape[1] // STEP_CHUNK)
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], slots - len(x), axis=0)])
    fields = ("local", "prev", "root", "target")
    state = [pad(np.concatenate([getattr(s, f) for s in buffers])) for f in fields]
    local, prev, root = _run(fit, state, plan, weights, chunks)
    return [
        Solved(local[a:b], prev[a:b], root[a:b], s.target, s.values, s.origin)
        for s, a, b in zip(buffers, offsets[:-1], offsets[1:])
    ]


def _run(fit, state, plan, weights, chunks):
    out = _staircase(
        fit.structure,
        jnp.asarray(fit.skeleton.offsets, jnp.float32),
        *(jnp.asarray(x, jnp.float32) for x in state),
        jnp.asarray(plan, jnp.int32),
        jnp.asarray(weights, jnp.float32),
        jnp.asarray(chunks, jnp.int32),
        jnp.full((len(fit.structure.free),), fit.smoothness, jnp.float32),
    )
    return [np.asarray(x) for x in out]


def warmup(skeleton: Clip, frames: int, iterations: int = ITERATIONS) -> None:
    """Compile the programs that batched pushes of up to ``frames`` frames per level use (a
    server's first connections would otherwise wait for them), one per power of two: the
    staircases of states of ``STEP_CHUNK`` … ``SLOTS_PER_STEP`` · ``frames`` frames and the
    analytic starts of ``START_FRAMES`` … ``frames`` frames."""
    fit = StreamingFit(skeleton, iterations=iterations)
    n, slots = len(skeleton.joints), STEP_CHUNK
    while fit.structure.free:
        rotations = np.broadcast_to(np.eye(3), (slots, n, 3, 3))
        state = [rotations, rotations, np.zeros((slots, 3)), np.zeros((slots, n, 3))]
        plan = np.full((iterations, 4, slots), slots)
        weights = np.zeros((iterations, slots, 2))
        _run(fit, state, plan, weights, np.ones(iterations, np.int32))
        if slots >= SLOTS_PER_STEP * frames:
            break
        slots *= 2
    width = START_FRAMES
    while fit.structure.free:
        _analytic_start(skeleton, np.zeros((width, n, 3)))
        if width >= frames:
            break
        width *= 2


@functools.partial(jax.jit, static_argnames="structure")
def _staircase(structure, offsets, local, prev, root, target, plan, weights, chunks, lam):
    """The levels of one batched push: for each k, the frames ``plan[k, 0]`` take iteration k
    (:func:`gesture_jax.rigid._iterate`) with left neighbours ``plan[k, 1]`` (their previous
    iterate where ``plan[k, 2]``) and right neighbours ``plan[k, 3]``, ``STEP_CHUNK`` at a time
    for ``chunks[k]`` chunks, each reading the level's start; → (local, prev, root)."""

    def level(k, state):
        local, prev, root = state

        def chunk(c, out):
            part = lambda x: jax.lax.dynamic_slice_in_dim(x, c * STEP_CHUNK, STEP_CHUNK, axis=-1)
            raised, left, left_prev, right = (part(plan[k, r]) for r in range(4))
            w = jax.lax.dynamic_slice_in_dim(weights[k], c * STEP_CHUNK, STEP_CHUNK)
            get = lambda x, i: x.at[i].get(mode="clip")  # padded entries: read anything
            gave = left_prev[:, None, None, None] > 0  # the left neighbour: already raised
            before = jnp.where(gave, get(prev, left), get(local, left))
            turns = get(local, raised)
            new_local, new_root = _iterate(
                structure,
                offsets,
                turns,
                get(root, raised),
                before,
                get(local, right),
                get(target, raised),
                w,
                lam,
                k,
            )
            put = lambda x, v: x.at[raised].set(v, mode="drop")  # padded entries: dropped
            return tuple(put(x, v) for x, v in zip(out, (new_local, turns, new_root)))

        return jax.lax.fori_loop(0, chunks[k], chunk, state)

    return jax.lax.fori_loop(0, plan.shape[0], level, (local, prev, root))
