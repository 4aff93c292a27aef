"""Streaming speech → gestures for agents and robots: audio chunks in, final pose frames out.

Features are computed incrementally yet equal to offline ones
(:class:`gesture_jax.incremental_features.IncrementalFeatures`; exact for MFCC and spectrogram,
close for prosody).

The network side reuses per-frame sharing: each new feature frame goes through the per-frame
layers (``SpeechEncoder.frame_projections``) once; only the GRU recurrence and the heads run per
window. A pose frame is final once its ``future`` feature frames exist (``data.future_context``,
by default ``data.context``), so the output lags the input by future / 20 s (1.5 s with the
paper's 30 frames) plus the features' own
look-ahead: 10 ms for MFCCs, 59 ms for the spectrogram at 16 kHz, ``prosody_margin_s`` for
prosody (``latency_s``).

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

    def _run_windows(self, proj: np.ndarray, count: int) -> np.ndarray:
        """Network outputs (count, out) of the windows starting at rows 0 … count − 1 of ``proj``,
        in batches of at most MAX_BATCH windows (padded to a bucket)."""
        out = []
        for a in range(0, count, MAX_BATCH):
            n = min(MAX_BATCH, count - a)
            rows = _bucket(n) + self.window - 1  # one compiled program per bucket of window counts
            y = outputs_from_projections(
                self._speech,
                self._dae,
                self._speech_vars,
                self._dae_vars,
                jnp.asarray(_fill_to(proj[a : a + n + self.window - 1], rows)),
                jnp.asarray(_fill_to(np.arange(n), _bucket(n))),
                self.window,
            )
            out.append(np.asarray(y)[:n])
        return np.concatenate(out)

    def warmup(self, max_frames: int = 32) -> None:
        """Compile the programs for pushes yielding up to ``max_frames`` frames (20 per second of
        audio), so that the first pushes do not pay for compilation."""
        if self.sampled:  # two chunks: the first carry and a sampled one (compiled apart)
            saved = self._rows, self._carry, self.num_frames
            self._rows = np.zeros((2 * self.chunk + self.window - 1, self.features.dim), np.float32)
            self._sampled_poses()
            self._rows, self._carry, self.num_frames = saved
        for b in range(_bucket(1).bit_length() - 1, _bucket(max_frames).bit_length()):
            size = 1 << b
            if self.sampled:
                self._decode(np.zeros((size, self._flow.code_dim), np.float32))
                continue
            self._projections(np.zeros((size, self.features.dim), np.float32))
            rows = size + self.window - 1
            silence = data_lib.pad_rows(self._silence_proj[:0], self._silence_proj[0], rows, 0)
            self._run_windows(silence, size)

    def _poses(self, until: int) -> np.ndarray:
        """Pose frames ``num_frames … until − 1`` from the projections held."""
        n = until - self.num_frames
        if n <= 0:
            return np.zeros((0, self.num_joints, 3), np.float32)
        out = self._run_windows(self._proj, n)
        self._proj = self._proj[n:]
        self.num_frames = until
        return self._positions(out)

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

    def _append(self, feats: np.ndarray) -> None:
        if len(feats):
            self._proj = np.concatenate([self._proj, self._projections(feats)])

    def push(self, chunk) -> np.ndarray:
        """Feed audio samples (any count, at ``sr``) → (k, J, 3) float32 pose frames now final."""
        start = time.perf_counter()
        size = int(np.asarray(chunk).size)
        feats = self.features.push(chunk)
        if self.sampled:
            self._rows = np.concatenate([self._rows, feats])
            out = self._sampled_poses()
        else:
            self._append(feats)
            out = self._poses(max(self.num_frames, self.features.num_frames - self.future))
        self.push_log.append((size, len(out), time.perf_counter() - start))
        return out

    def flush(self) -> np.ndarray:
        """End of the utterance: the remaining (k, J, 3) frames (silence after the end); then
        reset."""
        if self.sampled:  # the last chunk's frames after the utterance are sampled on silence
            self._rows = np.concatenate([self._rows, self.features.flush()])
            total = self.num_frames + len(self._rows) - self.context  # the utterance's frames
            more = -(-total // self.chunk) * self.chunk - total + self.future
            self._rows = data_lib.pad_rows(self._rows, self._silence, 0, more)
            out = self._sampled_poses(last=total)
        else:
            self._append(self.features.flush())
            total = self.num_frames + len(self._proj) - self.context  # the utterance's frames
            self._proj = data_lib.pad_rows(self._proj, self._silence_proj[0], 0, self.future)
            out = self._poses(total)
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
