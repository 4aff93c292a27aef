"""Speech → gesture positions for trained runs: exactly one output frame per 50 ms input frame.

The chain: features → SpeechE (per-frame sharing: the per-frame layers run once per frame, only
the GRU recurrence runs per 61-frame window) → MotionD → de-normalise → positions (the proposed
model), or the speech network's raw pos+vel output (the baseline). Sequences are padded to a
length bucket so files of different lengths reuse a few compiled programs; in inference mode each
window's output depends only on its own frames, so the padding never changes the kept frames.
"""
from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import audio, data as data_lib, models, motion
from gesture_jax.train import TrainedRun, dae_model, load_trained, speech_model

BUCKET = 256  # frames; sequence lengths are rounded up to a multiple of this before compiling


@functools.partial(jax.jit, static_argnames=("speech", "dae", "batch_size"))
def _predict_padded(speech: models.SpeechEncoder, dae: models.MotionAutoencoder | None, speech_vars,
                    dae_vars, padded: jax.Array, batch_size: int) -> jax.Array:
    """(S, …) stacked variables, (T + 60, D) padded features → (S, T, out) network outputs."""
    def one_seed(sv, dv):
        out = models.encode_sequence(speech, sv, padded, batch_size=batch_size)
        if dae is not None:
            out = dae.apply(dv, out, train=False, method=models.MotionAutoencoder.decode)
        return out
    return jax.vmap(one_seed)(speech_vars, dae_vars)


class Predictor:
    """Batched inference for all (or some) seeds of a trained run."""

    def __init__(self, run: TrainedRun, seed_indices: list[int] | None = None, use_best: bool = True,
                 batch_size: int = 4096):
        self.run = run
        take = (lambda tree: tree) if seed_indices is None else (
            lambda tree: jax.tree_util.tree_map(lambda a: a[jnp.asarray(seed_indices)], tree))
        proposed = run.config.model == "proposed"
        out_dim = run.config.dae.code_size if proposed else run.motion_dim
        self.speech = speech_model(run.config, out_dim)
        self.speech_vars = take(run.variables("speech", use_best))
        self.dae = dae_model(run.config) if proposed else None
        self.dae_vars = take(run.variables("dae", use_best)) if proposed else jnp.zeros(
            (jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0],))
        self.context = int(run.config.data.context)
        self.batch_size = batch_size

    @property
    def num_seeds(self) -> int:
        return int(jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0])

    def motion_features(self, speech: np.ndarray, silence: np.ndarray) -> np.ndarray:
        """(T, D) speech features → (S, T, J*6) de-normalised pos+vel, one frame per input frame."""
        n = len(speech)
        bucket = -(-n // BUCKET) * BUCKET
        tail = np.repeat(np.asarray(silence, np.float32)[None], bucket - n, axis=0)
        padded = data_lib.pad_sequence(np.concatenate([speech, tail]), silence, self.context)
        out = _predict_padded(self.speech, self.dae, self.speech_vars, self.dae_vars, jnp.asarray(padded),
                              min(self.batch_size, bucket))
        out = np.asarray(out)[:, :n]
        if self.run.norm is not None:
            out = self.run.norm.denormalize(out)
        return out.astype(np.float32)

    def positions(self, speech: np.ndarray, silence: np.ndarray) -> np.ndarray:
        """(T, D) speech features → (S, T, J, 3) global positions in cm."""
        feats = self.motion_features(speech, silence)
        return np.stack([motion.positions_from_features(f) for f in feats])


class Generator:
    """``positions = gen(signal, sr)``: a trained run as a function of speech audio (one seed)."""

    def __init__(self, run: TrainedRun, seed_index: int = 0, use_best: bool = True):
        if not 0 <= seed_index < run.config.seeds:
            raise ValueError(f"seed index {seed_index} out of range (the run has {run.config.seeds} seeds)")
        self.run = run
        self.predictor = Predictor(run, [seed_index], use_best)
        self.kind = run.config.data.features
        self.faithful_mfcc = bool(run.config.data.faithful_mfcc)

    @property
    def fps(self) -> float:
        return float(self.run.config.data.fps)

    def features(self, signal: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
        """Speech features and the silence vector of this run's kind at this sample rate."""
        return (audio.features(signal, sr, self.kind, faithful_mfcc=self.faithful_mfcc),
                audio.silence(self.kind, sr, faithful_mfcc=self.faithful_mfcc))

    def __call__(self, signal: np.ndarray, sr: int) -> np.ndarray:
        """Mono speech (any rate) → (T, J, 3) float32 positions at 20 fps, T = one per 50 ms frame."""
        speech, silence = self.features(signal, sr)
        return self.predictor.positions(speech, silence)[0]


def load(workdir: str | Path, seed_index: int = 0, use_best: bool = True) -> Generator:
    """The trained run in ``workdir`` as a :class:`Generator`."""
    return Generator(load_trained(workdir), seed_index, use_best)
