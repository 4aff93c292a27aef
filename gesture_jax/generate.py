"""Speech → gesture positions for trained runs: exactly one output frame per 50 ms input frame.

The chain: features → SpeechE (per-frame sharing: the per-frame layers run once per frame, only
the GRU recurrence runs per context window) → MotionD → de-normalize → positions (the proposed
model), or the speech network's raw pos+vel output (the baseline). Sequences are padded to a
length bucket so files of different lengths reuse a few compiled programs; in inference mode each
window's output depends only on its own frames, so the padding never changes the kept frames.
"""

from __future__ import annotations

import contextlib
import functools
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from gesture_jax import audio, bvh, kinematics, models, motion
from gesture_jax import data as data_lib
from gesture_jax.errors import AudioError, BvhError, ConfigError
from gesture_jax.fileio import atomic_path, write_npy
from gesture_jax.run import TrainedRun, load_trained

BUCKET = 256  # frames; sequence lengths are rounded up to a multiple of this before compiling
SMOOTH_WINDOW, SMOOTH_ORDER = 9, 3  # Savitzky–Golay: 9 frames (0.45 s at 20 fps), cubic


@functools.partial(jax.jit, static_argnames=("speech", "dae", "window", "batch_size"))
def _predict_padded(
    speech: models.SpeechEncoder,
    dae: models.MotionAutoencoder | None,
    speech_vars,
    dae_vars,
    padded: jax.Array,
    window: int,
    batch_size: int,
) -> jax.Array:
    """(S, …) stacked variables, (T + window − 1, D) padded features → (S, T, out) network
    outputs."""

    def one_seed(sv, dv):
        out = models.encode_sequence(speech, sv, padded, window=window, batch_size=batch_size)
        if dae is not None:
            out = dae.apply(dv, out, train=False, method=models.MotionAutoencoder.decode)
        return out

    return jax.vmap(one_seed)(speech_vars, dae_vars)


class Predictor:
    """Batched inference for all (or some) seeds of a trained run."""

    def __init__(
        self,
        run: TrainedRun,
        seed_indices: list[int] | None = None,
        use_best: bool = True,
        batch_size: int = 4096,
    ):
        self.run = run
        take = (
            (lambda tree: tree)
            if seed_indices is None
            else (lambda tree: jax.tree_util.tree_map(lambda a: a[jnp.asarray(seed_indices)], tree))
        )
        proposed = run.config.model == "proposed"
        out_dim = run.config.dae.code_size if proposed else run.motion_dim
        self.speech = models.speech_model(run.config, out_dim)
        self.speech_vars = take(run.variables("speech", use_best))
        self.dae = models.dae_model(run.config) if proposed else None
        self.dae_vars = (
            take(run.variables("dae", use_best))
            if proposed
            else jnp.zeros((jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0],))
        )
        self.context = int(run.config.data.context)
        self.batch_size = batch_size

    @property
    def num_seeds(self) -> int:
        return int(jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0])

    def motion_features(self, speech: np.ndarray, silence: np.ndarray) -> np.ndarray:
        """(T, D) speech features → (S, T, J*6) de-normalized pos+vel, one frame per input frame."""
        n = len(speech)
        bucket = -(-n // BUCKET) * BUCKET
        padded = data_lib.pad_sequence(speech, silence, self.context, tail=bucket - n)
        out = _predict_padded(
            self.speech,
            self.dae,
            self.speech_vars,
            self.dae_vars,
            jnp.asarray(padded),
            data_lib.window_width(self.context),
            min(self.batch_size, bucket),
        )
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
            raise ValueError(
                f"seed index {seed_index} out of range (the run has {run.config.seeds} seeds)"
            )
        self.run = run
        self.predictor = Predictor(run, [seed_index], use_best)
        self.kind = run.config.data.features
        self.faithful_mfcc = bool(run.config.data.faithful_mfcc)

    @property
    def fps(self) -> float:
        return float(audio.FPS)

    def features(self, signal: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
        """Speech features and the silence vector of this run's kind at this sample rate."""
        return (
            audio.features(signal, sr, self.kind, faithful_mfcc=self.faithful_mfcc),
            audio.silence(self.kind, sr, faithful_mfcc=self.faithful_mfcc),
        )

    def __call__(self, signal: np.ndarray, sr: int) -> np.ndarray:
        """Mono speech (any rate) → (T, J, 3) float32 positions at 20 fps, T = one per 50 ms
        frame."""
        speech, silence = self.features(signal, sr)
        return self.predictor.positions(speech, silence)[0]


def load_generator(workdir: str | Path, seed_index: int = 0, use_best: bool = True) -> Generator:
    """The trained run in ``workdir`` as a :class:`Generator`."""
    return Generator(load_trained(workdir), seed_index, use_best)


def smooth_positions(
    positions: np.ndarray, window: int = SMOOTH_WINDOW, order: int = SMOOTH_ORDER
) -> np.ndarray:
    """Savitzky–Golay smoothing along time (axis 0) of (T, J, 3) positions, same dtype.

    A cubic fitted over 9 frames (0.45 s at 20 fps), ``mode="interp"`` at the ends: the authors'
    ``predict.py`` applies ``savgol_filter(column, 9, 3)`` to every output column of the network
    (the paper's results are unsmoothed); here it smooths the final positions. Clips shorter than
    the window get the longest odd window that fits (order ≤ window − 1); below 3 frames nothing
    is smoothed.
    """
    pos = np.asarray(positions)
    w = min(int(window), len(pos) if len(pos) % 2 else len(pos) - 1)
    if w < 3:
        return pos.copy()
    return scipy.signal.savgol_filter(pos, w, min(int(order), w - 1), axis=0).astype(pos.dtype)


def check_skeleton(run: TrainedRun, clip: bvh.Clip, name: str | os.PathLike | None = None) -> None:
    """Refuse (``BvhError`` naming ``name``) a skeleton that differs from the run's training one.

    Generated positions are only meaningful on the skeleton they were trained on (same nodes in the
    same order, channels and offsets), so a reference BVH must match it.
    """
    diffs = run.skeleton.same_skeleton(clip)
    if diffs:
        shown = "; ".join(diffs[:3]) + (f"; and {len(diffs) - 3} more" if len(diffs) > 3 else "")
        raise BvhError(name, f"skeleton differs from the training skeleton: {shown}")


def generate_files(
    workdir: str | Path,
    audio_path: str | os.PathLike,
    out_prefix: str | os.PathLike,
    *,
    seed_index: int = 0,
    smooth: bool = False,
    video: bool = True,
    skeleton: str | os.PathLike | None = None,
) -> list[Path]:
    """Speech file → ``PREFIX.npy``, ``PREFIX.bvh`` (and ``PREFIX.mp4``); returns the paths written.

    One frame per complete 50 ms of audio: ``T = floor(20 · samples / sr)`` (0.1 s → 2 frames, each
    predicted from a context padded with silence as in training); audio shorter than one frame is
    an ``AudioError``. Memory grows only linearly with the file (the network runs on chunks of
    windows).

    - ``.npy``: float32 (T, J, 3) global positions in cm at 20 fps (optionally smoothed with
      :func:`smooth_positions`).
    - ``.bvh``: the training skeleton (``W/skeleton.bvh``, or ``skeleton``, a reference BVH that
      must match it: :func:`check_skeleton`) at 20 fps with joint rotations solved by
      :func:`gesture_jax.kinematics.solve_rotations`. Its forward kinematics reproduces the
      ``.npy`` only as far as the generated bone lengths match the skeleton's (a BVH cannot
      change them) and as far as one rotation per joint can match all of its children (a hand's
      five finger bases). The root is placed exactly; below a single-child joint the error is at
      most its parent's error plus its own bone-length mismatch, so errors do not pile up.
    - ``.mp4``: stick figure with the speech as audio (:func:`gesture_jax.render.render_video`).

    All files are written under temporary names and renamed only after every one succeeded.
    """
    signal, sr = audio.read_audio(audio_path)
    frames = audio.n_frames(len(signal), sr)
    if frames == 0:
        raise AudioError(
            audio_path,
            f"is {1000 * len(signal) / sr:.1f} ms long: shorter than one "
            "50 ms frame, so there is no gesture frame to generate",
        )
    run = load_trained(workdir)
    if not 0 <= seed_index < run.config.seeds:
        raise ConfigError(
            "--seed-index",
            f"{seed_index} is out of range: the run in {workdir} has "
            f"{run.config.seeds} seeds (valid: 0 to {run.config.seeds - 1})",
        )
    template = run.skeleton
    if skeleton is not None:
        template = bvh.read(skeleton)
        check_skeleton(run, template, skeleton)
    generator = Generator(run, seed_index)
    positions = generator(signal, sr)
    if smooth:
        positions = smooth_positions(positions)
    clip = kinematics.solve_rotations(template, positions, frame_time=1.0 / generator.fps)
    prefix = os.fspath(out_prefix)
    paths = [Path(prefix + ".npy"), Path(prefix + ".bvh")] + (
        [Path(prefix + ".mp4")] if video else []
    )
    with contextlib.ExitStack() as stack:
        tmp = [stack.enter_context(atomic_path(p)) for p in paths]
        write_npy(tmp[0], positions.astype(np.float32))
        bvh.write(clip, tmp[1])
        if video:
            from gesture_jax import render

            render.render_video(
                positions,
                template.parents,
                generator.fps,
                (signal, sr),
                tmp[2],
                title=f"{Path(audio_path).name} (seed index {seed_index})",
            )
    return paths
