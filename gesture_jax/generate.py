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

from gesture_jax import audio, bvh, kinematics, models, motion, poses, retarget, rigid, sampling
from gesture_jax import data as data_lib
from gesture_jax.errors import AudioError, ConfigError
from gesture_jax.fileio import atomic_path, read_npy, write_json, write_npy
from gesture_jax.retarget_names import read_name_map
from gesture_jax.run import TrainedRun, load_trained
from gesture_jax.workdir import Workdir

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


@functools.partial(jax.jit, static_argnames=("flow", "dae", "window", "steps"))
def _sample_padded(
    flow: sampling.FlowModel,
    dae: models.MotionAutoencoder | None,
    flow_vars,
    dae_vars,
    padded: jax.Array,
    keys: jax.Array,
    window: int,
    steps: int,
) -> jax.Array:
    """(S, …) stacked variables, padded features, (K,) sample keys → (S, K, T, out) sampled
    normalized motion (or codes without ``dae``). Samples run one after another (``lax.map``),
    so sample k is the same program's output whatever K."""

    def one_seed(fv, dv):
        cond = sampling.sequence_conditions(flow, fv, padded, window)

        def one_sample(key):
            codes = sampling.sample_codes(flow, fv, cond, key, steps)
            if dae is None:
                return codes
            return dae.apply(dv, codes, train=False, method=models.MotionAutoencoder.decode)

        return jax.lax.map(one_sample, keys)

    return jax.vmap(one_seed)(flow_vars, dae_vars)


def sample_keys(sample_seed: int, samples: int) -> jax.Array:
    """(K, 2) keys of samples 0 … K − 1 of ``sample_seed``: ``fold_in(PRNGKey(seed), k)``."""
    base = jax.random.PRNGKey(sample_seed)
    return jnp.stack([jax.random.fold_in(base, k) for k in range(samples)])


class Predictor:
    """Batched inference for all (or some) seeds of a trained run.

    A sampled run (:mod:`gesture_jax.sampling`) draws its motion: sample k of ``sample_seed``
    (default 0) uses the key ``fold_in(PRNGKey(sample_seed), k)`` and ``steps`` Euler steps
    (default ``config.sampling.steps``); with the same seed it returns bitwise the same motion.
    """

    def __init__(
        self,
        run: TrainedRun,
        seed_indices: list[int] | None = None,
        use_best: bool = True,
        batch_size: int = 4096,
        sample_seed: int | None = None,
        steps: int | None = None,
    ):
        self.run = run
        self.sampled = sampling.is_sampled(run.config)
        if not self.sampled and (sample_seed is not None or steps is not None):
            raise ValueError("sample_seed / steps: this run is deterministic (not a sampled model)")
        if steps is not None and steps < 1:
            raise ValueError(f"steps must be at least 1, got {steps}")
        self.sample_seed = 0 if sample_seed is None else int(sample_seed)
        self.steps = int(steps or (run.config.sampling.steps if self.sampled else 1))
        take = (
            (lambda tree: tree)
            if seed_indices is None
            else (lambda tree: jax.tree_util.tree_map(lambda a: a[jnp.asarray(seed_indices)], tree))
        )
        proposed = run.config.model == "proposed"
        out_dim = run.config.dae.code_size if proposed else run.motion_dim
        if self.sampled:  # the flow model and its encoder in place of SpeechE
            self.flow = sampling.flow_model(run.config)
            self.speech = self.flow.encoder
            self.speech_vars = take(run.variables("flow", use_best))
        else:
            self.speech = models.speech_model(run.config, out_dim)
            self.speech_vars = take(run.variables("speech", use_best))
        self.dae = models.dae_model(run.config) if proposed else None
        self.dae_vars = (
            take(run.variables("dae", use_best))
            if proposed
            else jnp.zeros((jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0],))
        )
        self.context = int(run.config.data.context)  # past frames per window
        self.future = data_lib.future_frames(run.config.data)  # future frames per window
        self.batch_size = batch_size

    @property
    def num_seeds(self) -> int:
        return int(jax.tree_util.tree_leaves(self.speech_vars)[0].shape[0])

    def network_outputs(
        self,
        speech: np.ndarray,
        silence: np.ndarray,
        decode: bool = True,
        samples: int | None = None,
    ) -> np.ndarray:
        """(T, D) speech features → (S, T, out) network outputs, one frame per input frame:
        normalized pos+vel (the proposed model's MotionD output, or the baseline's), or with
        ``decode=False`` SpeechE's codes (the proposed model; a sampled run: the sampled codes).

        ``samples`` = K (sampled runs only): (S, K, T, out), samples 0 … K − 1; None: sample 0,
        (S, T, out)."""
        if samples is not None and not self.sampled:
            raise ValueError("samples: this run is deterministic (not a sampled model)")
        if samples is not None and samples < 1:
            raise ValueError(f"samples must be at least 1, got {samples}")
        n = len(speech)
        bucket = -(-n // BUCKET) * BUCKET
        if self.sampled:  # whole chunks; frames past n never change the first n (causal)
            bucket = -(-bucket // self.flow.chunk) * self.flow.chunk
        padded = data_lib.pad_sequence(
            speech, silence, self.context, tail=bucket - n, future=self.future
        )
        variables = (self.dae if decode else None, self.speech_vars, self.dae_vars)
        width = data_lib.window_width(self.context, self.future)
        batch = min(self.batch_size, bucket)
        if self.sampled:
            keys = sample_keys(self.sample_seed, samples or 1)
            out = _sample_padded(
                self.flow, *variables, jnp.asarray(padded), keys, width, self.steps
            )
            out = np.asarray(out)[:, :, :n]
            return out if samples is not None else out[:, 0]
        out = _predict_padded(self.speech, *variables, jnp.asarray(padded), width, batch)
        return np.asarray(out)[:, :n]

    def motion_features(
        self, speech: np.ndarray, silence: np.ndarray, samples: int | None = None
    ) -> np.ndarray:
        """(T, D) speech features → (S, T, J*6) de-normalized pos+vel, one frame per input frame
        (``samples`` = K: (S, K, T, J*6), see :meth:`network_outputs`)."""
        out = self.network_outputs(speech, silence, samples=samples)
        if self.run.norm is not None:
            out = self.run.norm.denormalize(out)
        return out.astype(np.float32)

    def positions(
        self, speech: np.ndarray, silence: np.ndarray, samples: int | None = None
    ) -> np.ndarray:
        """(T, D) speech features → (S, T, J, 3) global positions in cm (``samples`` = K:
        (S, K, T, J, 3))."""
        return motion.positions_from_features(self.motion_features(speech, silence, samples))


class Generator:
    """``positions = gen(signal, sr)``: a trained run as a function of speech audio (one seed).

    A sampled run's call returns sample 0 of ``sample_seed`` and :meth:`samples` K of them (see
    :class:`Predictor`); the same seed gives bitwise the same motion."""

    def __init__(
        self,
        run: TrainedRun,
        seed_index: int = 0,
        use_best: bool = True,
        sample_seed: int | None = None,
        steps: int | None = None,
    ):
        if not 0 <= seed_index < run.config.seeds:
            raise ValueError(
                f"seed index {seed_index} out of range (the run has {run.config.seeds} seeds)"
            )
        self.run = run
        self.predictor = Predictor(
            run, [seed_index], use_best, sample_seed=sample_seed, steps=steps
        )
        self.kind = run.config.data.features
        self.faithful_mfcc = bool(run.config.data.faithful_mfcc)
        self.mfcc_coefficients = int(run.config.data.mfcc_coefficients)
        self.level_relative = bool(run.config.data.level_relative)

    @property
    def fps(self) -> float:
        return float(audio.FPS)

    def features(self, signal: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
        """Speech features and the silence vector of this run's kind at this sample rate."""
        args = (self.faithful_mfcc, self.mfcc_coefficients, self.level_relative)
        return audio.features(signal, sr, self.kind, *args), self.silence(sr)

    def silence(self, sr: int) -> np.ndarray:
        """The feature vector of digital silence at ``sr`` (pads context windows)."""
        args = (self.faithful_mfcc, self.mfcc_coefficients, self.level_relative)
        return audio.silence(self.kind, sr, *args)

    def __call__(self, signal: np.ndarray, sr: int) -> np.ndarray:
        """Mono speech (any rate) → (T, J, 3) float32 positions at 20 fps, T = one per 50 ms
        frame."""
        speech, silence = self.features(signal, sr)
        return self.predictor.positions(speech, silence)[0]

    def samples(self, signal: np.ndarray, sr: int, count: int) -> np.ndarray:
        """Mono speech → (count, T, J, 3) float32 positions: samples 0 … count − 1 of the
        sample seed (a sampled run only)."""
        speech, silence = self.features(signal, sr)
        return self.predictor.positions(speech, silence, samples=count)[0]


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


BLEND_FRAMES = 10  # frames (0.5 s at 20 fps) blended into --start-pose / --end-pose


def _pose_values(
    pose: str, workdir: str | Path, run: TrainedRun, out: bvh.Clip, retarget_onto
) -> np.ndarray:
    """Channel values (C,) on the output skeleton of the ``"rest"`` or ``"mean"`` pose."""
    if pose == "rest":
        return poses.rest_values(out)
    mean = read_npy(Workdir(workdir).mean_pose)[None].astype(np.float64)
    return retarget_onto(rigid.fit(run.skeleton, mean)).values[0]


def generate_files(
    workdir: str | Path,
    audio_path: str | os.PathLike,
    out_prefix: str | os.PathLike,
    *,
    seed_index: int = 0,
    smooth: bool = False,
    video: bool = True,
    skeleton: str | os.PathLike | None = None,
    name_map: str | os.PathLike | None = None,
    up: str | None = None,
    start_pose: str | None = None,
    end_pose: str | None = None,
    blend_frames: int | None = None,
    samples: int | None = None,
    sample_seed: int | None = None,
    steps: int | None = None,
) -> list[Path]:
    """Speech file → ``PREFIX.npy``, ``PREFIX.bvh`` (, ``PREFIX.mp4``) and ``PREFIX.raw.npy``;
    returns the paths written, in that order.

    A sampled run (:mod:`gesture_jax.sampling`) writes ``samples`` motions of ``sample_seed``
    (defaults 1 and 0; ``steps``: Euler steps, default the run's): one under ``PREFIX``, or K > 1
    under ``PREFIX.sample0`` … ``PREFIX.sample{K-1}``, in that order; the same seed writes the
    same motion. A deterministic run refuses the three.

    One frame per complete 50 ms of audio: ``T = floor(20 · samples / sr)`` (0.1 s → 2 frames, each
    predicted from a context padded with silence as in training); audio shorter than one frame is
    an ``AudioError``. Memory grows only linearly with the file (the network runs on chunks of
    windows).

    - ``.raw.npy``: the network's float32 (T, J, 3) global positions in cm at 20 fps (optionally
      smoothed with :func:`smooth_positions`), on which the paper's metrics are defined. They do
      not keep the skeleton's bone lengths, so no BVH can reproduce them.
    - ``.bvh``: at 20 fps, the rigid motion closest to them on the training skeleton
      (:func:`gesture_jax.rigid.fit`), or retargeted onto ``skeleton`` (any BVH: its hierarchy,
      names, offsets and channel order; chains matched by structure, names and the JSON
      ``name_map``, the target's ``up`` axis found or given, see :mod:`gesture_jax.retarget`),
      optionally blended into the ``"rest"`` or ``"mean"`` (training
      mean) pose over its first / last ``blend_frames`` frames (default ``BLEND_FRAMES``,
      :func:`gesture_jax.poses.blend_ends`).
    - ``.npy``: float32 (T, N, 3) positions of every node of the ``.bvh`` (its forward kinematics),
      so the ``.npy``, ``.bvh`` and ``.mp4`` show the same motion.
    - ``.retarget.json`` (with ``skeleton``): the matching report,
      :meth:`gesture_jax.retarget.Matching.report`.
    - ``.mp4``: that motion as a stick figure with the speech as audio
      (:func:`gesture_jax.render.render_video`).

    Flags and files are checked before anything runs; all files are written under temporary names
    and renamed only after every one succeeded.
    """
    for flag, pose in (("--start-pose", start_pose), ("--end-pose", end_pose)):
        if pose is not None and pose not in poses.POSES:
            raise ConfigError(flag, f"must be one of {', '.join(poses.POSES)}, got {pose!r}")
    blend_frames = BLEND_FRAMES if blend_frames is None else blend_frames
    if blend_frames < 1:
        raise ConfigError("--blend-frames", f"must be at least 1, got {blend_frames}")
    for flag, value in (("--name-map", name_map), ("--up", up)):
        if value is not None and skeleton is None:
            raise ConfigError(flag, "only applies with --skeleton (the skeleton it maps)")
    signal, sr = audio.read_audio(audio_path)
    frames = audio.n_frames(len(signal), sr)
    if frames == 0:
        raise AudioError(
            audio_path,
            f"is {1000 * len(signal) / sr:.1f} ms long: shorter than one "
            "50 ms frame, so there is no gesture frame to generate",
        )
    if samples is not None and samples < 1:
        raise ConfigError("--samples", f"must be at least 1, got {samples}")
    if steps is not None and steps < 1:
        raise ConfigError("--steps", f"must be at least 1, got {steps}")
    run = load_trained(workdir)
    if not sampling.is_sampled(run.config):
        for flag, value in (
            ("--samples", samples),
            ("--sample-seed", sample_seed),
            ("--steps", steps),
        ):
            if value is not None:
                raise ConfigError(
                    flag, f"the run in {workdir} is deterministic (not a sampled model)"
                )
    if not 0 <= seed_index < run.config.seeds:
        raise ConfigError(
            "--seed-index",
            f"{seed_index} is out of range: the run in {workdir} has "
            f"{run.config.seeds} seeds (valid: 0 to {run.config.seeds - 1})",
        )
    out = run.skeleton
    retarget_onto, matching = (lambda clip: clip), None
    if skeleton is not None:
        out = bvh.read(skeleton)
        names = None if name_map is None else read_name_map(name_map)
        matching = retarget.match(  # refuses a skeleton or name map it cannot use, now
            run.skeleton, out, names, up=up, target_path=skeleton, map_path=name_map
        )
        retarget_onto = matching.apply
    ends = [
        None if pose is None else _pose_values(pose, workdir, run, out, retarget_onto)
        for pose in (start_pose, end_pose)
    ]
    generator = Generator(run, seed_index, sample_seed=sample_seed, steps=steps)
    if generator.predictor.sampled:
        raws = list(generator.samples(signal, sr, samples or 1))
    else:
        raws = [generator(signal, sr)]
    prefixes = [os.fspath(out_prefix)]
    if len(raws) > 1:
        prefixes = [f"{prefixes[0]}.sample{k}" for k in range(len(raws))]
    all_paths = []
    with contextlib.ExitStack() as stack:
        for k, (raw, prefix) in enumerate(zip(raws, prefixes)):
            if smooth:
                raw = smooth_positions(raw)
            fitted = rigid.fit(run.skeleton, raw, 1.0 / generator.fps)
            clip = retarget_onto(fitted)
            report = None if matching is None else matching.report(fitted, clip)
            if start_pose or end_pose:
                clip = poses.blend_ends(clip, *ends, frames=blend_frames)
            positions = kinematics.positions(clip).astype(np.float32)
            paths = [Path(prefix + ".npy"), Path(prefix + ".bvh")]
            paths += [Path(prefix + ".mp4")] if video else []
            paths += [Path(prefix + ".raw.npy")]
            paths += [] if report is None else [Path(prefix + ".retarget.json")]
            tmp = [stack.enter_context(atomic_path(p)) for p in paths]
            if report is not None:
                write_json(tmp.pop(), report)
            write_npy(tmp[0], positions)
            bvh.write(clip, tmp[1])
            write_npy(tmp[-1], raw.astype(np.float32))
            if video:
                from gesture_jax import render

                title = f"{Path(audio_path).name} (seed index {seed_index})"
                if generator.predictor.sampled:
                    title = title[:-1] + f", sample {k} of seed {generator.predictor.sample_seed})"
                render.render_video(
                    positions, clip.parents, generator.fps, (signal, sr), tmp[2], title=title
                )
            all_paths += paths
    return all_paths
