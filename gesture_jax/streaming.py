"""Streaming speech → gestures for agents and robots: audio chunks in, final pose frames out.

Features are computed incrementally yet equal to offline ones
(:class:`gesture_jax.incremental_features.IncrementalFeatures`; exact for MFCC and spectrogram,
close for prosody).

The network side reuses per-frame sharing: each new feature frame goes through the per-frame
layers (``SpeechEncoder.frame_projections``) once; only the GRU recurrence and the heads run per
window. :func:`push_streams` pushes many streams of one generator at once (a server's
connections): one projection call for all their new feature frames and one call for all their
new windows, where each stream alone costs two calls per push.

A pose frame is final once its ``future`` feature frames exist (``data.future_context``, by
default ``data.context``), so the output lags the input by future / 20 s (1.5 s with the paper's
30 frames) plus the features' own look-ahead: 10 ms for MFCCs, 59 ms for the spectrogram at
16 kHz, ``prosody_margin_s`` for prosody (``latency_s``).

A sampled run (:mod:`gesture_jax.sampling`) streams sample 0 of its sample seed: as soon as the
feature frames of a chunk's ``sampling.chunk`` windows exist, the chunk's speech encodings
(:func:`gesture_jax.sampling.chunk_conditions`) and its codes
(:func:`gesture_jax.sampling.sample_chunk`), then MotionD: the calls offline sampling makes for
that chunk, at the same shapes, so the stream is offline sampling bit for bit (docs/protocol.md
says where that rests on XLA). Its frames lag by ``chunk − 1`` frames more: a chunk's first
frame waits for its last one.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import audio, models, motion, roundoff, sampling
from gesture_jax import data as data_lib
from gesture_jax.generate import Generator, sample_keys
from gesture_jax.incremental_features import IncrementalFeatures
from gesture_jax.run import TrainedRun

FPS = audio.FPS
MIN_BATCH, MAX_BATCH = 8, 512  # frames or windows per network call (memory bound for big chunks)
BOUND_BUCKET = 128  # windows: offline_difference_bound pads to a multiple (one compiled program)


@functools.partial(jax.jit, static_argnames=("speech",))
def project_frames(speech: models.SpeechEncoder, variables, frames: jax.Array) -> jax.Array:
    """(N, D) feature frames → (N, 3H) per-frame projections."""
    return speech.apply(variables, frames, method="frame_projections")


@functools.partial(jax.jit, static_argnames=("speech", "dae", "window"))
def outputs_from_projections(
    speech: models.SpeechEncoder,
    dae: models.MotionAutoencoder | None,
    speech_vars,
    dae_vars,
    proj: jax.Array,
    starts: jax.Array,
    window: int,
) -> jax.Array:
    """Windows ``proj[s : s + window]`` for each start → (B, out) network outputs."""
    out = speech.apply(speech_vars, proj, starts, window, method="from_frame_projections")
    if dae is not None:
        out = dae.apply(dae_vars, out, train=False, method=models.MotionAutoencoder.decode)
    return out


chunk_encodings = jax.jit(sampling.chunk_conditions, static_argnames=("model", "window"))
sample_chunk = jax.jit(sampling.sample_chunk, static_argnames=("model", "steps"))


@functools.partial(jax.jit, static_argnames=("dae",))
def decode_codes(dae: models.MotionAutoencoder, variables, codes: jax.Array) -> jax.Array:
    """(N, C) MotionE codes → (N, out) MotionD outputs."""
    return dae.apply(variables, codes, train=False, method=models.MotionAutoencoder.decode)


def _bucket(n: int) -> int:
    """Power of two ≥ n, clipped to MIN_BATCH … MAX_BATCH: the array sizes given to jit, so that
    few programs get compiled while a 10 ms push still runs one small batch."""
    return min(MAX_BATCH, max(MIN_BATCH, 1 << (int(n) - 1).bit_length()))


def _fill_to(x: np.ndarray, rows: int) -> np.ndarray:
    """``x`` padded to ``rows`` rows with copies of its last row (a compiled bucket size)."""
    return data_lib.pad_rows(x, x[-1], 0, max(0, rows - len(x)))


def _in_buckets(fn: Callable[[jax.Array], jax.Array], rows: np.ndarray) -> np.ndarray:
    """``fn`` row by row over (N, …) ``rows``: batches of at most MAX_BATCH, each filled to its
    :func:`_bucket` size (few compiled shapes), the filler rows dropped from the result."""
    out = []
    for a in range(0, len(rows), MAX_BATCH):
        batch = rows[a : a + MAX_BATCH]
        out.append(np.asarray(fn(jnp.asarray(_fill_to(batch, _bucket(len(batch))))))[: len(batch)])
    return np.concatenate(out)


def _first_seed(tree):
    """A seed-stacked variable tree's first seed (a Generator's predictor holds one seed)."""
    return jax.tree_util.tree_map(lambda a: a[0], tree)


@dataclasses.dataclass(frozen=True)
class _SpeechWindow:
    """One context window (W, D) → its network output: the function whose rounding is bounded."""

    speech: models.SpeechEncoder

    def __call__(self, variables, window):
        return self.speech.apply(variables, window[None], train=False)[0]


@dataclasses.dataclass(frozen=True)
class _Decode:
    """MotionD on one code."""

    dae: models.MotionAutoencoder

    def __call__(self, variables, code):
        return self.dae.apply(variables, code, train=False, method=models.MotionAutoencoder.decode)


def offline_difference_bound(
    gen: Generator, signal: np.ndarray, sr: int, input_bound: np.ndarray | None = None
) -> np.ndarray:
    """Bound (T, J, 3) cm on ``|streamed − offline|`` positions of ``gen`` for ``signal``, on
    any CPU: twice the first-order float32 rounding bound of the network on each
    context window (:func:`gesture_jax.roundoff.rounding_bound`), since both are float32
    evaluations of the same operations on the same features (the features are bit for bit the
    same, ``IncrementalFeatures.exact``; padding rows and batching do not change the arithmetic
    of a window, only its order). ``input_bound`` (T, D): features known only that closely (two
    different feature computations), its first-order effect added.

    SpeechE's windows, then MotionD, then the de-normalization are bounded in turn, each stage's
    bound the next one's input bound (first-order bounds compose).
    """
    pred = gen.predictor
    if pred.sampled:
        raise ValueError("offline_difference_bound: a sampled run (only deterministic ones)")
    features, silence = gen.features(signal, sr)
    count = len(features)
    width = data_lib.window_width(pred.context, pred.future)
    rows = -(-count // BOUND_BUCKET) * BOUND_BUCKET  # few compiled programs
    starts = jnp.minimum(jnp.arange(rows), count - 1)  # the last window repeated as padding

    def windows(frames, fill):
        padded = data_lib.pad_sequence(frames, fill, pred.context, future=pred.future)
        return data_lib.gather_windows(jnp.asarray(padded), starts, width)

    window_bound = None if input_bound is None else windows(input_bound, np.zeros_like(silence))
    out, bound = roundoff.rounding_bound(
        _SpeechWindow(pred.speech),
        _first_seed(pred.speech_vars),
        windows(features, silence),
        input_bounds=[None, window_bound],
        in_axes=[None, 0],
    )
    if pred.dae is not None:
        out, bound = roundoff.rounding_bound(
            _Decode(pred.dae),
            _first_seed(pred.dae_vars),
            out,
            input_bounds=[None, bound],
            in_axes=[None, 0],
        )
    out, bound = np.asarray(out, np.float64)[:count], np.asarray(bound, np.float64)[:count]
    if gen.run.norm is not None:  # y·s + m in float64, rounded once to float32
        scale = gen.run.norm.max_abs + motion.NORM_EPS
        value = np.abs(out * scale + gen.run.norm.mean)
        bound = (
            scale * bound
            + roundoff.UNIT_ROUNDOFF * value
            + 2.0**-52 * (np.abs(out * scale) + value)
        )
    return roundoff.compare_bound(motion.positions_from_features(bound))


class StreamingGenerator:
    """Incremental :class:`gesture_jax.generate.Generator`: ``push(chunk)`` → final pose frames.

    ``source`` is a trained run (``seed_index`` picks the seed) or a ``Generator`` (its own seed).
    Concatenating every ``push`` output and ``flush`` gives the offline ``Generator(signal, sr)``
    result for any chunking (within float rounding, and up to the prosody difference for kinds
    with prosody). ``flush`` ends the utterance, padding with silence as offline generation does,
    and resets the stream. ``push_log`` records ``(samples, frames, seconds)`` per push.

    A sampled run streams sample 0 of ``sample_seed`` with ``steps`` Euler steps (None: the
    generator's, see :class:`gesture_jax.generate.Predictor`); every utterance is the offline
    ``Generator(run, sample_seed=…, steps=…)(signal, sr)`` bit for bit (see the module notes). A
    deterministic run refuses both.
    """

    def __init__(
        self,
        source: TrainedRun | Generator,
        sr: int,
        seed_index: int = 0,
        *,
        prosody_margin_s: float = 0.25,
        sample_seed: int | None = None,
        steps: int | None = None,
    ):
        if not isinstance(source, Generator):
            gen = Generator(source, seed_index, sample_seed=sample_seed, steps=steps)
        elif not source.predictor.sampled and (sample_seed is not None or steps is not None):
            raise ValueError("sample_seed / steps: this run is deterministic (not a sampled model)")
        else:
            gen = source
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")
        pred = gen.predictor
        self.generator, self.sampled = gen, pred.sampled
        self.features = IncrementalFeatures(
            gen.kind,
            sr,
            gen.faithful_mfcc,
            prosody_margin_s,
            gen.mfcc_coefficients,
            gen.level_relative,
        )
        self.context, self.future = pred.context, pred.future  # past / future frames per window
        self.window = data_lib.window_width(self.context, self.future)
        self._speech, self._dae, self._norm = pred.speech, pred.dae, gen.run.norm
        self._speech_vars = _first_seed(pred.speech_vars)
        self._dae_vars = _first_seed(pred.dae_vars) if pred.dae is not None else None
        silence = gen.silence(self.features.sr)
        self.chunk = 1  # pose frames computed together
        if self.sampled:  # the flow's chunks from feature rows padded with silence
            self._flow, self._flow_vars, self._silence = pred.flow, self._speech_vars, silence
            self.sample_seed = pred.sample_seed if sample_seed is None else int(sample_seed)
            self.steps = pred.steps if steps is None else int(steps)
            self._key = sample_keys(self.sample_seed, 1)[0]
            self.chunk = self._flow.chunk
        else:
            self._silence_proj = self._projections(silence[None])
        self.num_joints = gen.run.motion_dim // 6
        self.push_log: list[tuple[int, int, float]] = []
        self.reset()

    def reset(self) -> None:
        """Start a new utterance (the per-push log is kept)."""
        self.features.reset()
        # the padded sequence from padded frame num_frames on (padded frame p is feature frame
        # p − context; window t covers padded frames t … t + context + future): its projections,
        # or a sampled run's feature rows and the sampler's state (num_frames: a chunk's start)
        if self.sampled:
            self._rows = data_lib.pad_rows(self._silence[None][:0], self._silence, self.context, 0)
            self._carry = sampling.first_carry(self._flow, jnp.float32)
        else:
            self._proj = data_lib.pad_rows(
                self._silence_proj[:0], self._silence_proj[0], self.context, 0
            )
        self.num_frames = 0  # pose frames returned so far

    @property
    def latency_s(self) -> float:
        """Seconds from the end of a 50 ms block's audio until its pose frame is returned (worst
        case: a sampled run's chunk's first frame, which waits for its last one; compute time
        excluded)."""
        return (self.future + self.chunk - 1) / FPS + self.features.lookahead_s

    def _projections(self, frames: np.ndarray) -> np.ndarray:
        """(N, D) feature frames → (N, 3H) projections, in batches of at most MAX_BATCH frames."""
        return _in_buckets(lambda x: project_frames(self._speech, self._speech_vars, x), frames)

    def _segment_outputs(self, segments: list[tuple[np.ndarray, int]]) -> list[np.ndarray]:
        """Network outputs (n, out) of each segment ``(proj, n)``: the windows starting at rows
        0 … n − 1 of its ``proj``. Segments are cut into pieces of at most MAX_BATCH windows and
        packed into calls of at most MAX_BATCH windows, each call's starts filled to a bucket
        size b and its rows to b + w − 1 (one piece) or b · w (any pieces): two compiled
        programs per bucket, whatever the number of streams."""
        w, pieces = self.window, []
        for i, (proj, n) in enumerate(segments):
            pieces += [
                (i, proj[a : a + w - 1 + min(MAX_BATCH, n - a)]) for a in range(0, n, MAX_BATCH)
            ]
        calls, count = [[]], 0
        for piece in pieces:
            n = len(piece[1]) - w + 1
            if count + n > MAX_BATCH:
                calls.append([])
                count = 0
            calls[-1].append(piece)
            count += n
        out: list[list[np.ndarray]] = [[] for _ in segments]
        for call in filter(None, calls):
            counts = [len(rows) - w + 1 for _, rows in call]
            offsets = np.cumsum([0, *(len(rows) for _, rows in call)])[:-1]
            starts = np.concatenate([o + np.arange(n) for o, n in zip(offsets, counts)])
            b = _bucket(len(starts))
            rows = b + (1 if len(call) == 1 else b) * (w - 1)  # b windows in ≤ b pieces
            y = outputs_from_projections(
                self._speech,
                self._dae,
                self._speech_vars,
                self._dae_vars,
                jnp.asarray(_fill_to(np.concatenate([r for _, r in call]), rows)),
                jnp.asarray(_fill_to(starts, b)),
                w,
            )
            y = np.asarray(y)
            for (i, _), a, n in zip(call, np.cumsum([0, *counts]), counts):
                out[i].append(y[a : a + n])
        return [np.concatenate(o) for o in out]

    def warmup(self, max_frames: int = 32, streams: int = 1) -> None:
        """Compile the programs for pushes yielding up to ``max_frames`` frames (20 per second of
        audio), alone or in a :func:`push_streams` call with up to ``streams`` − 1 other streams'
        100 ms pushes (two frames each), so that the first pushes do not pay for compilation."""
        sizes = lambda most: [
            1 << b for b in range(MIN_BATCH.bit_length() - 1, _bucket(most).bit_length())
        ]
        if self.sampled:  # two chunks: the first carry and a sampled one (compiled apart)
            saved = self._rows, self._carry, self.num_frames
            self._rows = np.zeros((2 * self.chunk + self.window - 1, self.features.dim), np.float32)
            self._sampled_poses()
            self._rows, self._carry, self.num_frames = saved
            for size in sizes(max_frames):
                self._decode(np.zeros((size, self._flow.code_dim), np.float32))
            return
        together = max_frames + 2 * (streams - 1)
        silence = data_lib.pad_rows(
            self._silence_proj[:0], self._silence_proj[0], _bucket(together) + self.window - 1, 0
        )
        for size in sizes(together):
            self._projections(np.zeros((size, self.features.dim), np.float32))
            if size <= _bucket(max_frames):
                self._segment_outputs([(silence, size)])
            if streams > 1:  # two pieces: the program of every call with several
                self._segment_outputs([(silence, size // 2)] * 2)

    def _positions(self, out: np.ndarray) -> np.ndarray:
        """(k, out) MotionD (or baseline) outputs → (k, J, 3) float32 positions."""
        if self._norm is not None:
            out = self._norm.denormalize(out)
        return motion.positions_from_features(out.astype(np.float32))

    def _decode(self, codes: np.ndarray) -> np.ndarray:
        """(N, C) sampled codes → (N, out) MotionD outputs, in batches of at most MAX_BATCH."""
        return _in_buckets(lambda x: decode_codes(self._dae, self._dae_vars, x), codes)

    def _sampled_poses(self, last: int | None = None) -> np.ndarray:
        """A sampled run: the pose frames of every chunk whose windows the rows held complete
        (``last``: none from frame ``last`` on)."""
        span, codes = self.chunk + self.window - 1, []
        while len(self._rows) >= span:
            c = np.int32(self.num_frames // self.chunk + len(codes))
            cond = chunk_encodings(self._flow, self._flow_vars, self._rows[:span], self.window)
            x, *self._carry = sample_chunk(
                self._flow, self._flow_vars, cond, *self._carry, self._key, c, self.steps
            )
            codes.append(np.asarray(x))
            self._rows = self._rows[self.chunk :]
        if not codes:
            return np.zeros((0, self.num_joints, 3), np.float32)
        codes = np.concatenate(codes)[: None if last is None else last - self.num_frames]
        self.num_frames += len(codes)
        return self._positions(self._decode(codes))

    def push(self, chunk) -> np.ndarray:
        """Feed audio samples (any count, at ``sr``) → (k, J, 3) float32 pose frames now final."""
        if not self.sampled:
            return push_streams([self], [chunk])[0]
        start = time.perf_counter()
        self._rows = np.concatenate([self._rows, self.features.push(chunk)])
        out = self._sampled_poses()
        self.push_log.append((int(np.asarray(chunk).size), len(out), time.perf_counter() - start))
        return out

    def flush(self) -> np.ndarray:
        """End of the utterance: the remaining (k, J, 3) frames (silence after the end); then
        reset."""
        if not self.sampled:
            return push_streams([self], [None])[0]
        # the last chunk's frames after the utterance are sampled on silence
        self._rows = np.concatenate([self._rows, self.features.flush()])
        total = self.num_frames + len(self._rows) - self.context  # the utterance's frames
        more = -(-total // self.chunk) * self.chunk - total + self.future
        self._rows = data_lib.pad_rows(self._rows, self._silence, 0, more)
        out = self._sampled_poses(last=total)
        self.reset()
        return out

    def stats(self) -> dict:
        """Per-push compute time (ms: mean, median, p95, max) and the real-time factor so far."""
        if not self.push_log:
            return {"pushes": 0}
        samples, _, seconds = (np.asarray(c, dtype=np.float64) for c in zip(*self.push_log))
        ms = 1000 * seconds
        return {
            "pushes": len(ms),
            "mean_ms": float(ms.mean()),
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)),
            "max_ms": float(ms.max()),
            "real_time_factor": float(seconds.sum() / max(samples.sum() / self.features.sr, 1e-12)),
            "latency_s": self.latency_s,
        }


def push_streams(streams: list[StreamingGenerator], chunks: list) -> list[np.ndarray]:
    """Each stream's ``push(chunk)``, or ``flush()`` where its chunk is None, for deterministic
    streams of one generator (a server's connections), their networks run together: one
    projection call for all the new feature frames, one call (per MAX_BATCH windows) for all
    the new windows. Each result is what the stream's own push or flush gives: a window's
    arithmetic does not depend on the windows beside it, only its order may (the rounding that
    :func:`offline_difference_bound` bounds). A refused chunk (``AudioError``) leaves every
    stream as it was. ``push_log`` gets the batch's time per push."""
    if not streams:
        return []
    first = streams[0]
    if any(s.sampled or s.generator is not first.generator for s in streams):
        raise ValueError("push_streams: deterministic streams of one generator only")
    if len({id(s) for s in streams}) < len(streams):
        raise ValueError("push_streams: a stream given twice")
    start = time.perf_counter()
    for s, c in zip(streams, chunks):  # every chunk checked before any stream moves on
        if c is not None:
            s.features.check(c)
    feats = [
        s.features.push(c) if c is not None else s.features.flush() for s, c in zip(streams, chunks)
    ]
    counts = [len(f) for f in feats]
    if sum(counts):
        proj = first._projections(np.concatenate(feats))
        for s, a, n in zip(streams, np.cumsum([0, *counts]), counts):
            s._proj = np.concatenate([s._proj, proj[a : a + n]])
    due = []  # (stream index, frames now final)
    for k, (s, c) in enumerate(zip(streams, chunks)):
        if c is None:  # the utterance's frames, after padding with future silence
            until = s.num_frames + len(s._proj) - s.context
            s._proj = data_lib.pad_rows(s._proj, s._silence_proj[0], 0, s.future)
        else:
            until = s.features.num_frames - s.future
        if until > s.num_frames:
            due.append((k, until - s.num_frames))
    results = [np.zeros((0, s.num_joints, 3), np.float32) for s in streams]
    if due:
        outputs = first._segment_outputs([(streams[k]._proj, n) for k, n in due])
        poses = first._positions(np.concatenate(outputs))
        for (k, n), a in zip(due, np.cumsum([0, *(n for _, n in due)])):
            s = streams[k]
            s._proj, s.num_frames, results[k] = s._proj[n:], s.num_frames + n, poses[a : a + n]
    seconds = time.perf_counter() - start
    for s, c, out in zip(streams, chunks, results):
        if c is None:
            s.reset()
        else:
            s.push_log.append((int(np.asarray(c).size), len(out), seconds))
    return results
