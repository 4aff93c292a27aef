"""A synthetic speech + gesture corpus in the real file formats (the embedded default data set).

What it contains
----------------
``write_corpus(out_dir)`` writes ``uttNNN.wav`` (mono 16-bit PCM, 16 kHz) + ``uttNNN.bvh`` pairs
and ``split.json`` (``{"train": [...], "dev": [...], "test": [...]}``, names without extension);
by default 100 utterances of 6-14 s (about 16 min, 90 MB, 80/10/10 split).
The BVH files alternate between 24 and 60 fps so that resampling to 20 fps is always exercised;
each pair has exactly the same duration (a whole number of audio samples and of motion frames).
This module draws whole utterances, writes the corpus and draws its re-draws; the plan and the
voice are in :mod:`gesture_jax.synthetic_speech`, the skeleton and the motion in
:mod:`gesture_jax.synthetic_motion`.

*Skeleton* (``skeleton()``): 64 nodes like the paper's (51 joints + 13 End Sites), Y up, facing
+Z, the character's left on +X, centimetres, about 170 cm tall with the hips 95 cm above the
ground. The root ``Hips`` has ``Xposition Yposition Zposition Zrotation Xrotation Yrotation``; every
other joint ``Zrotation Xrotation Yrotation`` (local R = Rz·Rx·Ry). Spine, Spine1-3, Neck, Head;
per side Shoulder, Arm, ForeArm, Hand, five fingers of three segments each; UpLeg, Leg, Foot.
Zero rotations give a **T-pose** (arms along ±X, the usual mocap bind pose); the relaxed arms-down
pose of the motion comes from the rotation channels (arm Zrotation about ∓75°).

*Audio* (``utterance``): a source-filter voice. A glottal pulse train follows an F0 contour
(speaker base 100-160 Hz, phrase declination, pitch accents, kept within 92-245 Hz); each syllable
(3-6 per second) gets its own vowel formants (three resonances) and a rise-fall amplitude envelope;
some syllables start with a band-passed noise burst (a fricative). Phrases last 1-4 s and are
separated by 0.3-1.0 s pauses (only a faint noise floor). Peak-normalized to 0.5.

*Motion*: generated from the **same latent plan** that made the sound, never from audio features:

- arm lift (shoulder/arm raise, elbow flexion, hands opening) follows each phrase's energy, with the
  motion leading the sound by 0.2-0.4 s (per utterance);
- beat strokes (a quick forearm and wrist flick) land on the stressed (louder) syllables;
- head nods on pitch accents;
- gesticulation (smooth random arm paths) scaled by the phrase envelope, idle sway of spine and arms
  in the pauses, small smooth noise on every joint, a nearly still root, static legs;
- per-utterance style: gesture amplitude, handedness (left-dominant for high voices, F0 base above
  148 Hz, so it is audible), small rest-pose offsets,
  lead time, and an *arousal* level that both enlarges pitch accents / speeds up syllables and
  enlarges gestures.

*Plan oracle* (``utterance_with_oracle``, written as ``oracle/uttNNN.bvh``): the same motion with
only the part the speech determines (lift, beats, flicks, nods and the utterance's style
constants; no gesticulation paths, idle sway, drift or noise), the ceiling row of the
follows-the-speech report in ``gesture-jax evaluate``.

Why it is learnable (but not trivial)
-------------------------------------
Everything that moves the arms and head is audible: phrase onsets and offsets are loudness
changes, stressed syllables are louder, accents are pitch peaks, and the lead (≤ 0.4 s) lies inside
the model's 1.5 s future context. What is not audible - gesticulation paths, handedness, rest-pose
offsets, noise - is irreducible error, as in real data, so a model can beat the static mean pose
without reaching zero error. Hand speed correlates with the loudness envelope once the motion
is shifted by the lead, far more than for shuffled audio/motion pairs (tests/test_synthetic.py
checks it; docs/synthetic-corpus.md).
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
import soundfile

from gesture_jax import bvh, fileio
from gesture_jax.errors import ConfigError, DatasetError
from gesture_jax.synthetic_motion import HIP_HEIGHT as HIP_HEIGHT
from gesture_jax.synthetic_motion import JOINT_CHANNELS as JOINT_CHANNELS
from gesture_jax.synthetic_motion import ROOT_CHANNELS as ROOT_CHANNELS
from gesture_jax.synthetic_motion import corpus_joints, draw_motion
from gesture_jax.synthetic_motion import skeleton as skeleton
from gesture_jax.synthetic_speech import WIDE_BANDS as WIDE_BANDS
from gesture_jax.synthetic_speech import WIDE_PEAK_DB as WIDE_PEAK_DB
from gesture_jax.synthetic_speech import WIDE_SNRS_DB as WIDE_SNRS_DB
from gesture_jax.synthetic_speech import Voice as Voice
from gesture_jax.synthetic_speech import draw_plan, draw_voice, render_audio

MIN_SECONDS = 2.0  # shortest utterance: leading pause + one 1 s phrase + trailing pause
ORACLE_DIR = "oracle"  # corpus subfolder of the plan oracles (utterance_with_oracle)


RECIPE = "corpus.json"  # write_corpus's arguments, so that evaluate can re-draw the test files
VOICES = ("narrow", "wide")  # write_corpus(voices=...): one voice at one level, or many


def utterance(
    rng: np.random.Generator, duration_s: float, sr: int = 16000, fps: float = 24
) -> tuple[np.ndarray, bvh.Clip]:
    """One synthetic utterance: (float32 mono signal at ``sr``, motion Clip at ``fps``).

    The clip has ``round(duration_s * fps)`` frames and the signal ``round(frames * sr / fps)``
    samples, so both last the same time to within half a sample (exactly, when ``duration_s`` is a
    multiple of ``1 / gcd(sr, fps)``, as in ``write_corpus``).
    """
    audio, clip, _ = utterance_with_oracle(rng, duration_s, sr, fps)
    return audio, clip


def utterance_with_oracle(
    rng: np.random.Generator,
    duration_s: float,
    sr: int = 16000,
    fps: float = 24,
    voices: str = "narrow",
) -> tuple[np.ndarray, bvh.Clip, bvh.Clip]:
    """:func:`utterance` and its **plan oracle**: the same utterance's motion from the same plan
    and draws with only the part its speech determines (``draw_motion(audible_only=True)``: arm lift
    per phrase, beat strokes and wrist flicks on syllables, nods on accents, with the utterance's
    style constants — amplitude, handedness, rest offsets, lead — kept), the ceiling that a model
    of the speech can reach. ``voices="wide"`` first draws a :class:`Voice` (speaker, style,
    recording chain; docs/synthetic-corpus.md); ``"narrow"`` is the one voice at peak 0.5."""
    if voices not in VOICES:
        raise ConfigError("voices", f"must be one of {', '.join(VOICES)}, got {voices!r}")
    if not duration_s >= MIN_SECONDS:
        raise ConfigError("duration_s", f"must be at least {MIN_SECONDS} s, got {duration_s}")
    if not (sr >= 8000 and fps > 0):
        raise ConfigError("sr/fps", f"need sr >= 8000 Hz and fps > 0, got {sr} and {fps}")
    frames = int(round(duration_s * fps))
    samples = int(round(frames * sr / fps))
    voice = draw_voice(rng) if voices == "wide" else None
    plan = draw_plan(rng, frames / fps, voice)
    audio = render_audio(rng, plan, samples, sr, voice)
    joints = corpus_joints()
    twin = copy.deepcopy(rng)  # the oracle makes the very same draws
    clip, oracle = (
        bvh.Clip(
            joints=joints,
            frame_time=1.0 / fps,
            values=draw_motion(generator, plan, joints, frames, fps, audible_only=audible_only),
        )
        for generator, audible_only in ((rng, False), (twin, True))
    )
    return audio, clip, oracle


def oracle_path(motion_path: str | os.PathLike) -> Path:
    """Where ``write_corpus`` puts the plan oracle of the utterance whose BVH is ``motion_path``
    (a subfolder, so dataset discovery never sees it)."""
    motion_path = Path(motion_path)
    return motion_path.parent / ORACLE_DIR / motion_path.name


def _draw_length(
    seed: int, index: int, min_seconds: float, max_seconds: float, sr: int
) -> tuple[np.random.Generator, int, float]:
    """Utterance ``index`` of the corpus of ``seed``: its generator (after drawing the duration),
    its frame rate (even-numbered 24 fps, odd 60 fps) and its duration in seconds."""
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, index)))
    fps = 24 if index % 2 == 0 else 60
    step = math.gcd(int(sr), fps)  # durations on a 1/step grid are whole samples and frames
    return rng, fps, round(rng.uniform(min_seconds, max_seconds) * step) / step


def write_corpus(
    out_dir: str | os.PathLike,
    utterances: int = 100,
    seed: int = 0,
    min_seconds: float = 6.0,
    max_seconds: float = 14.0,
    sr: int = 16000,
    dev_fraction: float = 0.1,
    test_fraction: float = 0.1,
    voices: str = "narrow",
) -> Path:
    """Write ``uttNNN.wav`` + ``uttNNN.bvh`` pairs and ``split.json`` into ``out_dir``, and each
    utterance's plan oracle as ``oracle/uttNNN.bvh`` (:func:`oracle_path`); return ``out_dir``.

    Even-numbered utterances are 24 fps, odd ones 60 fps. Utterance ``i`` depends only on
    ``(seed, i)``, so a corpus is byte-identical for a seed and its first N pairs do not depend on
    how many are written. Every file is written atomically. ``voices``: "narrow" (one voice at
    peak 0.5) or "wide" (every utterance its own speaker, style and recording chain).
    """
    if voices not in VOICES:
        raise ConfigError("voices", f"must be one of {', '.join(VOICES)}, got {voices!r}")
    if utterances < 1:
        raise ConfigError("utterances", f"must be at least 1, got {utterances}")
    if not MIN_SECONDS <= min_seconds <= max_seconds:
        raise ConfigError(
            "min_seconds/max_seconds",
            f"need {MIN_SECONDS} <= min <= max, got {min_seconds} and {max_seconds}",
        )
    if not (0.0 <= dev_fraction and 0.0 <= test_fraction and dev_fraction + test_fraction < 1.0):
        raise ConfigError(
            "dev_fraction/test_fraction",
            f"need two fractions >= 0 summing to < 1, got {dev_fraction} and {test_fraction}",
        )
    order = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(1,))).permutation(
        utterances
    )
    n_dev, n_test = (
        max(1, round(f * utterances)) if utterances >= 3 and f > 0 else 0
        for f in (dev_fraction, test_fraction)
    )
    if n_dev + n_test >= utterances and utterances >= 3:
        raise ConfigError(
            "utterances",
            f"{utterances} leave no training utterance with "
            f"dev_fraction={dev_fraction} and test_fraction={test_fraction}",
        )
    out = Path(out_dir)
    names = [f"utt{i:03d}" for i in range(utterances)]
    split = {
        "train": sorted(names[i] for i in order[n_dev + n_test :]),
        "dev": sorted(names[i] for i in order[:n_dev]),
        "test": sorted(names[i] for i in order[n_dev : n_dev + n_test]),
    }
    for i, name in enumerate(names):
        rng, fps, duration = _draw_length(seed, i, min_seconds, max_seconds, sr)
        audio, clip, oracle = utterance_with_oracle(rng, duration, sr=sr, fps=fps, voices=voices)
        with fileio.atomic_path(out / f"{name}.wav") as tmp:
            soundfile.write(tmp, audio, sr, subtype="PCM_16", format="WAV")
        bvh.write(clip, out / f"{name}.bvh")  # atomic
        bvh.write(oracle, oracle_path(out / f"{name}.bvh"))
    fileio.write_json(out / "split.json", split)
    recipe = dict(seed=seed, min_seconds=min_seconds, max_seconds=max_seconds, sr=sr, voices=voices)
    fileio.write_json(out / RECIPE, {"utterances": utterances, **recipe})
    return out


def read_recipe(root: str | os.PathLike) -> dict | None:
    """The :func:`redraws` keywords of the corpus ``write_corpus`` wrote into ``root`` (its
    ``corpus.json``: seed, lengths, rate, voices), or None for a folder without one (a corpus
    written before the recipe existed, or recorded data)."""
    path = Path(root) / RECIPE
    if not path.is_file():
        return None
    try:
        recipe = json.loads(path.read_text())
        return {k: recipe[k] for k in ("seed", "min_seconds", "max_seconds", "sr", "voices")}
    except (ValueError, KeyError, TypeError) as err:
        raise DatasetError(path, f"not a corpus recipe: {err}") from None


def redraws(
    corpus_seed: int,
    index: int,
    count: int,
    redraw_seed: int = 0,
    min_seconds: float = 6.0,
    max_seconds: float = 14.0,
    sr: int = 16000,
    voices: str = "narrow",
    style: bool = False,
) -> tuple[np.ndarray, bvh.Clip, bvh.Clip, list[bvh.Clip]]:
    """Utterance ``index`` of ``write_corpus(seed=corpus_seed, ...)`` (same keyword values) and
    ``count`` **re-draws** of its motion: the same plan, speech and style constants, new draws of
    what the speech does not determine (gesticulation paths, idle sway, head and root drift,
    joint noise). Returns (audio, the corpus clip, its plan oracle, the re-draws); re-draw k
    draws from ``SeedSequence(redraw_seed, spawn_key=(corpus_seed, index, k))``.

    The re-draws sample the conditional distribution of the motion given the speech and the
    speaker's style: what a perfect sampler would produce, the reference of
    :func:`gesture_jax.metrics.diversity_ratio`. With ``style`` they also redraw the per-utterance
    style constants (``draw_motion``'s ``style_rng``, from ``spawn_key=(corpus_seed, index, k,
    1)``), which the speech does not reveal either: the motion given the speech alone, the
    ceiling of a model that hears only the speech.
    """
    if count < 1:
        raise ConfigError("count", f"must be at least 1, got {count}")
    rng, fps, duration = _draw_length(corpus_seed, index, min_seconds, max_seconds, sr)
    replay = copy.deepcopy(rng)
    audio, clip, oracle = utterance_with_oracle(rng, duration, sr=sr, fps=fps, voices=voices)
    frames = int(round(duration * fps))  # the draws utterance_with_oracle makes before the motion
    voice = draw_voice(replay) if voices == "wide" else None
    plan = draw_plan(replay, frames / fps, voice)
    render_audio(replay, plan, int(round(frames * sr / fps)), sr, voice)
    joints = corpus_joints()
    out = []
    for k in range(count):
        unheard = np.random.default_rng(
            np.random.SeedSequence(redraw_seed, spawn_key=(corpus_seed, index, k))
        )
        style_rng = None
        if style:
            key = np.random.SeedSequence(redraw_seed, spawn_key=(corpus_seed, index, k, 1))
            style_rng = np.random.default_rng(key)
        values = draw_motion(
            copy.deepcopy(replay),
            plan,
            joints,
            frames,
            fps,
            unheard_rng=unheard,
            style_rng=style_rng,
        )
        out.append(bvh.Clip(joints=joints, frame_time=1.0 / fps, values=values))
    return audio, clip, oracle, out
