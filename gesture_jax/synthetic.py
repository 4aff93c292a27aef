"""A synthetic speech + gesture corpus in the real file formats (the embedded default data set).

What it contains
----------------
``write_corpus(out_dir)`` writes ``uttNNN.wav`` (mono 16-bit PCM, 16 kHz) + ``uttNNN.bvh`` pairs
and ``split.json`` (``{"train": [...], "dev": [...], "test": [...]}``, names without extension);
by default 100 utterances of 6-14 s (about 16 min, 90 MB, 80/10/10 split), written in about
8 s of CPU time.
The BVH files alternate between 24 and 60 fps so that resampling to 20 fps is always exercised;
each pair has exactly the same duration (a whole number of audio samples and of motion frames).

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
checks it; experiments/FINDINGS.md, "Measured by hand", has the measured correlations).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import soundfile
from scipy import signal as sps

from gesture_jax import bvh, fileio
from gesture_jax.errors import ConfigError

HIP_HEIGHT = 95.0  # cm above the ground: the root OFFSET and (about) its Yposition channel
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")
MIN_SECONDS = 2.0  # shortest utterance: leading pause + one 1 s phrase + trailing pause
ORACLE_DIR = "oracle"  # corpus subfolder of the plan oracles (utterance_with_oracle)

# Finger segments (x along the left hand; mirrored for the right), the last one is the End Site.
_FINGERS = (
    ("Thumb", ((2.5, -1.0, 2.5), (3.0, -0.3, 1.2), (2.5, 0.0, 0.8), (2.2, 0.0, 0.5))),
    ("Index", ((9.5, 0.0, 2.2), (4.0, 0.0, 0.0), (2.5, 0.0, 0.0), (2.0, 0.0, 0.0))),
    ("Middle", ((9.5, 0.0, 0.3), (4.5, 0.0, 0.0), (3.0, 0.0, 0.0), (2.2, 0.0, 0.0))),
    ("Ring", ((9.0, 0.0, -1.7), (4.0, 0.0, 0.0), (2.8, 0.0, 0.0), (2.0, 0.0, 0.0))),
    ("Pinky", ((8.3, 0.0, -3.6), (3.2, 0.0, 0.0), (2.2, 0.0, 0.0), (1.8, 0.0, 0.0))),
)
_SIDES = (("Left", 1.0), ("Right", -1.0))  # mirror sign of X offsets and of Z/Y rotations

# Vowel formants F1-F3 (Hz, adult male averages) and their bandwidths.
_VOWELS = np.array(
    [
        [730, 1090, 2440],
        [530, 1840, 2480],
        [270, 2290, 3010],
        [570, 840, 2410],
        [300, 870, 2240],
        [500, 1500, 2500],
    ],
    dtype=np.float64,
)
_BANDWIDTHS = np.array([60.0, 90.0, 150.0])
_SCHWA = np.array([500.0, 1500.0, 2500.0])  # the filler's vowel ("uh", "um")
VOICES = ("narrow", "wide")  # write_corpus(voices=...): one voice at one level, or many
# Channels of the wide corpus: background-noise SNRs (dB; inf = clean), microphone bands (Hz).
WIDE_SNRS_DB = (math.inf, 30.0, 20.0, 10.0)
WIDE_BANDS = {"full": None, "telephone": (300.0, 3400.0), "laptop": (150.0, 7000.0)}
WIDE_PEAK_DB = (-30.0, 0.0)  # microphone level: peak drawn uniformly in dB


@dataclasses.dataclass(frozen=True)
class Voice:
    """One speaker, speaking style and recording chain of the ``wide`` corpus (``_voice``)."""

    f0_base: float  # Hz: speaker's base pitch (narrow: 100-160)
    formant_scale: float  # vocal-tract length: formants × this (narrow: 0.95-1.15)
    breathiness: float  # aspiration noise in the source, relative to the pulses' RMS
    jitter: float  # relative F0 perturbation per 5 ms
    shimmer: float  # relative amplitude perturbation per glottal pulse
    rate_scale: float  # syllable rate × this
    filler_rate: float  # probability of a filler ("uh") before each phrase
    pause_median: float  # s: pauses are log-normal around this
    snr_db: float  # background noise (inf: none)
    noise_colour: str  # "white", "pink" or "babble"
    rt60: float  # s: room reverberation time (0: dry)
    band: str  # a key of WIDE_BANDS
    peak_db: float  # peak level of the recording (dBFS)


def _voice(rng: np.random.Generator) -> Voice:
    """Draw a speaker, style and recording chain (the first draws of a ``wide`` utterance)."""
    f0_base = float(np.exp(rng.uniform(np.log(85.0), np.log(255.0))))  # low male … child
    return Voice(
        f0_base=f0_base,
        # shorter vocal tracts for higher voices, with spread of its own
        formant_scale=float((f0_base / 120.0) ** 0.25 * rng.uniform(0.9, 1.1)),
        breathiness=float(rng.uniform(0.0, 0.6)),
        jitter=float(rng.uniform(0.0, 0.02)),
        shimmer=float(rng.uniform(0.0, 0.25)),
        rate_scale=float(rng.uniform(0.7, 1.35)),
        filler_rate=float(rng.uniform(0.0, 0.4)),
        pause_median=float(rng.uniform(0.25, 0.7)),
        snr_db=float(WIDE_SNRS_DB[rng.integers(len(WIDE_SNRS_DB))]),
        noise_colour=("white", "pink", "babble")[rng.integers(3)],
        rt60=float(rng.uniform(0.2, 0.9)) if rng.random() < 0.5 else 0.0,
        band=tuple(WIDE_BANDS)[rng.integers(len(WIDE_BANDS))],
        peak_db=float(rng.uniform(*WIDE_PEAK_DB)),
    )


def _skeleton_spec() -> list[tuple[str, str | None, tuple[float, float, float]]]:
    """(name, parent, offset cm) in BVH file order; names ending in ``_End`` are End Sites."""
    spec = [
        ("Hips", None, (0.0, HIP_HEIGHT, 0.0)),
        ("Spine", "Hips", (0.0, 8.0, -1.0)),
        ("Spine1", "Spine", (0.0, 10.0, 0.0)),
        ("Spine2", "Spine1", (0.0, 10.0, 0.0)),
        ("Spine3", "Spine2", (0.0, 11.0, 0.0)),
        ("Neck", "Spine3", (0.0, 12.0, 1.0)),
        ("Head", "Neck", (0.0, 9.0, 1.0)),
        ("Head_End", "Head", (0.0, 15.0, 1.0)),
    ]
    for side, m in _SIDES:
        spec += [
            (f"{side}Shoulder", "Spine3", (3.5 * m, 9.0, 0.0)),
            (f"{side}Arm", f"{side}Shoulder", (14.0 * m, 0.0, 0.0)),
            (f"{side}ForeArm", f"{side}Arm", (28.0 * m, 0.0, 0.0)),
            (f"{side}Hand", f"{side}ForeArm", (25.0 * m, 0.0, 0.0)),
        ]
        for finger, segments in _FINGERS:
            parent = f"{side}Hand"
            for i, (x, y, z) in enumerate(segments, start=1):
                name = f"{parent}_End" if i == len(segments) else f"{side}Hand{finger}{i}"
                spec.append((name, parent, (x * m, y, z)))
                parent = name
    for side, m in _SIDES:
        spec += [
            (f"{side}UpLeg", "Hips", (9.0 * m, -5.0, 0.0)),
            (f"{side}Leg", f"{side}UpLeg", (0.0, -42.0, 0.0)),
            (f"{side}Foot", f"{side}Leg", (0.0, -40.0, 0.0)),
            (f"{side}Foot_End", f"{side}Foot", (0.0, -7.0, 14.0)),
        ]
    return spec


def _joints() -> tuple[bvh.Joint, ...]:
    spec = _skeleton_spec()
    index = {name: i for i, (name, _, _) in enumerate(spec)}
    joints = []
    for name, parent, offset in spec:
        end = name.endswith("_End")
        channels = () if end else ROOT_CHANNELS if parent is None else JOINT_CHANNELS
        joints.append(
            bvh.Joint(
                name=name,
                parent=-1 if parent is None else index[parent],
                offset=np.array(offset, dtype=np.float64),
                channels=channels,
                is_end_site=end,
            )
        )
    return tuple(joints)


def skeleton() -> bvh.Clip:
    """The corpus skeleton as a one-frame clip in its T-pose (zero rotations, hips at 95 cm), 20
    fps."""
    joints = _joints()
    values = np.zeros((1, sum(len(j.channels) for j in joints)))
    values[0, 1] = HIP_HEIGHT
    return bvh.Clip(joints=joints, frame_time=1.0 / 20.0, values=values)


@dataclasses.dataclass(frozen=True)
class _Plan:
    """The latent controls of one utterance, shared by its audio and its motion (times in s)."""

    duration: float
    phrases: np.ndarray  # (P, 2) start, end
    phrase_gain: np.ndarray  # (P,)
    syllables: np.ndarray  # (S, 2) onset, end
    voice_on: np.ndarray  # (S,) start of the voiced part (after a fricative)
    gain: np.ndarray  # (S,) peak amplitude (phrase gain × stress gain)
    stressed: np.ndarray  # (S,) bool
    accent: np.ndarray  # (S,) pitch-accent height in Hz (0 = none)
    fricative: np.ndarray  # (S,) fricative burst length (0 = none)
    formants: np.ndarray  # (S, 3) Hz
    f0_base: float
    arousal: float

    @property
    def nucleus(self) -> np.ndarray:
        """(S,) time of each syllable's loudness peak (middle of its voiced part)."""
        return 0.5 * (self.voice_on + self.syllables[:, 1])


def _plan(rng: np.random.Generator, duration: float, voice: Voice | None = None) -> _Plan:
    """Draw phrases, syllables, stress, accents, formants and speaker constants; a ``voice``
    (wide corpus) sets the speaker and speaking rate, draws log-normal pauses and puts a filler
    syllable ("uh": schwa, weak, unstressed, held 0.25-0.6 s) before some phrases."""
    arousal = rng.uniform(0.0, 1.0)
    phrases = []
    start = rng.uniform(0.6, min(1.2, duration - 1.3))  # leading silence
    while True:
        end = min(start + rng.uniform(1.0, 4.0), duration - 0.3)
        phrases.append((start, end))
        if voice is None:
            start = end + rng.uniform(0.3, 1.0)
        else:  # many short pauses, a few long ones
            start = end + float(np.clip(voice.pause_median * rng.lognormal(0.0, 0.6), 0.15, 2.5))
        if start + 1.0 > duration - 0.3:
            break
    rate = rng.uniform(3.5, 5.0) + 1.0 * arousal  # syllables per second
    if voice is not None:
        rate *= voice.rate_scale
    syllables, phrase_of, filler = [], [], []
    for p, (s, e) in enumerate(phrases):
        if voice is not None and rng.random() < voice.filler_rate and e - s > 1.0:
            hold = rng.uniform(0.25, 0.6)  # the hesitation, then a short gap
            syllables.append((s, s + hold))
            phrase_of.append(p)
            filler.append(True)
            s += hold + rng.uniform(0.1, 0.3)
        lengths = rng.uniform(0.7, 1.3, int((e - s) * rate * 1.5) + 4) / rate
        onsets = s + np.concatenate([[0.0], np.cumsum(lengths)[:-1]])
        ends = np.minimum(onsets + lengths, e)
        keep = ends - onsets > 0.1
        syllables += list(zip(onsets[keep], ends[keep]))
        phrase_of += [p] * int(keep.sum())
        filler += [False] * int(keep.sum())
    syllables = np.array(syllables)
    phrase_of = np.array(phrase_of)
    filler = np.array(filler, dtype=bool)
    n = len(syllables)
    stressed = rng.random(n) < 0.3
    for p in range(len(phrases)):  # at least one stressed syllable per phrase
        members = np.flatnonzero((phrase_of == p) & ~filler)
        stressed[members[rng.integers(len(members))]] = True
    stressed &= ~filler
    phrase_gain = rng.uniform(0.6, 1.0, len(phrases))
    gain = phrase_gain[phrase_of] * np.where(stressed, 1.0, rng.uniform(0.4, 0.7, n))
    gain = np.where(filler, 0.6 * gain, gain)
    f0_base = rng.uniform(100.0, 160.0) if voice is None else voice.f0_base
    has_accent = stressed & (rng.random(n) < 0.85)
    accent = np.where(has_accent, f0_base * rng.uniform(0.15, 0.35, n) * (0.7 + 0.6 * arousal), 0.0)
    lengths = syllables[:, 1] - syllables[:, 0]
    fricative = np.where(
        rng.random(n) < 0.3, np.minimum(rng.uniform(0.05, 0.12, n), 0.4 * lengths), 0.0
    )
    formants = _VOWELS[rng.integers(len(_VOWELS), size=n)] * rng.uniform(0.92, 1.08, (n, 3))
    formants[filler] = _SCHWA
    fricative[filler] = 0.0
    voice_on = syllables[:, 0] + 0.7 * fricative
    # speaker's vocal-tract length
    formants *= rng.uniform(0.95, 1.15) if voice is None else voice.formant_scale
    return _Plan(
        duration=duration,
        phrases=np.array(phrases),
        phrase_gain=phrase_gain,
        syllables=syllables,
        voice_on=voice_on,
        gain=gain,
        stressed=stressed,
        accent=accent,
        fricative=fricative,
        formants=formants,
        f0_base=f0_base,
        arousal=arousal,
    )


def _sines(
    rng: np.random.Generator, t: np.ndarray, channels: int, fmin: float, fmax: float, k: int = 4
) -> np.ndarray:
    """(T, channels) smooth noise: k random sinusoids per channel, about unit RMS."""
    freq = rng.uniform(fmin, fmax, (k, channels))
    phase = rng.uniform(0.0, 2.0 * np.pi, (k, channels))
    return np.sin(2.0 * np.pi * freq * t[:, None, None] + phase).sum(axis=1) * math.sqrt(2.0 / k)


def _f0_contour(
    rng: np.random.Generator,
    plan: _Plan,
    t: np.ndarray,
    limits: tuple[float, float] = (92.0, 245.0),
) -> np.ndarray:
    """F0 (Hz) at times ``t``: declination per phrase + pitch accents + slow wobble, within
    ``limits``."""
    f0 = np.full_like(t, 0.95 * plan.f0_base)
    for s, e in plan.phrases:
        inside = (t >= s) & (t < e)
        f0[inside] = plan.f0_base * (1.08 - 0.16 * (t[inside] - s) / (e - s))
    width = rng.uniform(0.06, 0.1, len(plan.accent))
    f0 += (plan.accent * np.exp(-0.5 * ((t[:, None] - plan.nucleus) / width) ** 2)).sum(axis=1)
    f0 *= 1.0 + 0.015 * _sines(rng, t, 1, 3.0, 8.0)[:, 0]
    return np.clip(f0, *limits)


def _resonators(formants: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
    """Cascade of three two-pole resonators with unit gain at DC: (b, a) for lfilter."""
    r = np.exp(-np.pi * _BANDWIDTHS / sr)
    a = np.array([1.0])
    for ri, fi in zip(r, formants):
        a = np.convolve(a, [1.0, -2.0 * ri * np.cos(2.0 * np.pi * fi / sr), ri * ri])
    return np.array([a.sum()]), a


def _audio(
    rng: np.random.Generator, plan: _Plan, n: int, sr: int, voice: Voice | None = None
) -> np.ndarray:
    """Render the plan as a float32 signal of ``n`` samples at ``sr``, peak 0.5; with a
    ``voice``, its jitter, shimmer and breathiness, then its room, noise, band and level
    (:func:`_channel`)."""
    t = np.arange(n) / sr
    control = np.arange(0.0, plan.duration + 0.01, 0.005)
    if voice is None:
        f0 = np.interp(t, control, _f0_contour(rng, plan, control))
    else:
        limits = (0.7 * voice.f0_base, 2.2 * voice.f0_base)
        contour = _f0_contour(rng, plan, control, limits)
        contour *= 1.0 + voice.jitter * rng.standard_normal(len(control))
        f0 = np.interp(t, control, contour)
    pulses = np.diff(np.floor(np.cumsum(f0) / sr), prepend=0.0)
    if voice is not None:
        pulses *= np.maximum(1.0 + voice.shimmer * rng.standard_normal(n), 0.0)
    source = sps.lfilter([1.0], [1.0, -0.7], pulses)  # glottal spectral tilt
    if voice is not None and voice.breathiness > 0:  # aspiration: noise through the same tract
        source += voice.breathiness * np.std(source) * rng.standard_normal(n)
    sos = sps.butter(2, [2500.0, min(7000.0, 0.45 * sr)], btype="bandpass", fs=sr, output="sos")
    hiss = sps.sosfilt(sos, rng.standard_normal(n))
    out = np.zeros(n)
    bounds = np.round(np.column_stack([plan.syllables, plan.voice_on]) * sr).astype(np.int64)
    for k, (on, end, voiced) in enumerate(bounds):
        if end - voiced > 8:
            b, a = _resonators(plan.formants[k], sr)
            y = sps.lfilter(b, a, source[voiced:end])
            u = (np.arange(end - voiced) + 0.5) / (end - voiced)
            out[voiced:end] += plan.gain[k] * np.sin(np.pi * u) ** 0.7 * y / (np.std(y) + 1e-12)
        burst = int(round(plan.fricative[k] * sr))
        if burst > 8:
            seg = hiss[on : on + burst]
            out[on : on + burst] += (
                0.25 * plan.gain[k] * np.hanning(len(seg)) * seg / (np.std(seg) + 1e-12)
            )
    out /= np.max(np.abs(out))
    out += 3e-4 * rng.standard_normal(n)  # noise floor in the pauses
    if voice is not None:
        return _channel(rng, out, plan, sr, voice)
    return (0.5 * out / np.max(np.abs(out))).astype(np.float32)


def _noise(rng: np.random.Generator, n: int, sr: int, colour: str) -> np.ndarray:
    """(n,) unit-RMS background noise: white, pink (1/f power) or babble (speech-shaped noise
    whose loudness wanders at syllable rates, like a crowd)."""
    white = rng.standard_normal(n)
    if colour == "white":
        return white
    spectrum = np.fft.rfft(white)
    f = np.fft.rfftfreq(n, 1.0 / sr)
    if colour == "pink":
        spectrum /= np.sqrt(np.maximum(f, 20.0))
    else:
        spectrum *= np.exp(-0.5 * (np.log(np.maximum(f, 1.0) / 500.0) / 0.8) ** 2)
    y = np.fft.irfft(spectrum, n)
    if colour == "babble":
        t = np.arange(n) / sr
        y *= 1.0 + 0.6 * _sines(rng, t, 1, 2.0, 6.0)[:, 0] / math.sqrt(2.0)
    return y / (np.std(y) + 1e-12)


def _channel(
    rng: np.random.Generator, speech: np.ndarray, plan: _Plan, sr: int, voice: Voice
) -> np.ndarray:
    """The recording chain of the wide corpus: room reverberation (exponentially decaying noise
    after the direct path, ``rt60``), background noise at ``snr_db`` against the speech's RMS in
    its phrases, the microphone's band, then the peak level ``peak_db``; float32 in [-1, 1]."""
    n = len(speech)
    y = speech
    if voice.rt60 > 0:
        taps = int(voice.rt60 * sr)
        decay = np.exp(-6.9 * np.arange(taps) / taps)  # -60 dB after rt60
        response = 0.3 * rng.standard_normal(taps) * decay / math.sqrt(np.sum(decay**2) / sr * 50)
        response[0] = 1.0
        y = sps.fftconvolve(y, response)[:n]
    if math.isfinite(voice.snr_db):
        inside = np.zeros(n, bool)
        for s, e in np.round(plan.phrases * sr).astype(np.int64):
            inside[s:e] = True
        rms = math.sqrt(float(np.mean(y[inside] ** 2)))
        y = y + rms * 10 ** (-voice.snr_db / 20.0) * _noise(rng, n, sr, voice.noise_colour)
    band = WIDE_BANDS[voice.band]
    if band is not None:
        low, high = band[0], min(band[1], 0.45 * sr)
        y = sps.sosfilt(sps.butter(4, [low, high], btype="bandpass", fs=sr, output="sos"), y)
    return (10 ** (voice.peak_db / 20.0) * y / np.max(np.abs(y))).astype(np.float32)


def _bumps(t: np.ndarray, centres: np.ndarray, heights: np.ndarray, width: float) -> np.ndarray:
    """(T,) sum of Gaussian bumps."""
    return (heights * np.exp(-0.5 * ((t[:, None] - centres) / width) ** 2)).sum(axis=1)


def _motion(
    rng: np.random.Generator,
    plan: _Plan,
    joints: tuple[bvh.Joint, ...],
    frames: int,
    fps: float,
    audible_only: bool = False,
    unheard_rng: np.random.Generator | None = None,
) -> np.ndarray:
    """(frames, C) BVH channel values (cm, degrees) driven by the plan's latent controls.

    ``audible_only`` (the plan oracle) makes the same draws but leaves out the parts that the
    speech does not determine: gesticulation paths, idle sway of spine and arms, head and root
    drift, and the small noise on every joint. ``unheard_rng`` (a re-draw, :func:`redraws`)
    takes those parts from its own draws; ``rng`` still makes every draw, so the rest is the same.
    """
    unheard = 0.0 if audible_only else 1.0
    t = np.arange(frames) / fps

    def unheard_sines(channels: int, fmin: float, fmax: float) -> np.ndarray:
        own = _sines(rng, t, channels, fmin, fmax)
        return own if unheard_rng is None else _sines(unheard_rng, t, channels, fmin, fmax)

    columns = {}
    for joint in joints:
        for channel in joint.channels:
            columns[joint.name, channel] = len(columns)
    values = np.zeros((frames, len(columns)))

    def add(name: str, channel: str, series: np.ndarray | float) -> None:
        values[:, columns[name, channel]] += series

    # per-utterance style
    amp = rng.uniform(0.7, 1.2) * (0.75 + 0.5 * plan.arousal)
    dominant = (
        "Left" if plan.f0_base > 148.0 else "Right"
    )  # audible: high voices gesture left-handed
    weight = {side: 1.0 if side == dominant else rng.uniform(0.6, 0.9) for side, _ in _SIDES}
    lead = rng.uniform(0.2, 0.4)
    beat_lead = rng.uniform(0.05, 0.12)

    # latent control signals at the motion frame times
    tau = 0.45
    lift = np.zeros(frames)
    for (s, e), g in zip(plan.phrases, plan.phrase_gain):
        lift += g * 0.5 * (np.tanh((t - s + lead) / tau) - np.tanh((t - e + lead) / tau))
    lift = np.clip(lift, 0.0, 1.0)
    strength = np.where(plan.stressed, 1.0, 0.35) * plan.gain / plan.gain.max()
    beats = _bumps(t, plan.nucleus - beat_lead, strength, 0.07)
    flicks = _bumps(t, plan.nucleus - beat_lead + 0.04, strength, 0.08)
    nods = _bumps(t, plan.nucleus - 0.1, plan.accent / plan.f0_base, 0.12)
    energy = _bumps(t, plan.nucleus - lead, plan.gain, 0.12)
    energy = (
        np.clip(energy / max(energy.max(), 1e-9), 0.0, 1.0) * lift
    )  # loudness, led like the lift
    idle = 1.0 - 0.7 * lift

    values += unheard * 0.3 * unheard_sines(values.shape[1], 0.2, 1.5)  # small noise everywhere
    for side, m in _SIDES:
        w = weight[side] * amp
        gest = unheard * 0.4 * unheard_sines(4, 0.5, 1.5) * energy[:, None] * w
        sway = unheard * unheard_sines(2, 0.08, 0.3) * idle[:, None]
        rest_down = rng.uniform(73.0, 77.0)
        add(f"{side}Shoulder", "Zrotation", m * (rng.uniform(-1.0, 1.0) + 4.0 * w * lift))
        add(
            f"{side}Arm",
            "Zrotation",
            m
            * (
                -rest_down
                + rng.uniform(22.0, 30.0) * w * lift
                + 15.0 * gest[:, 0]
                + 2.0 * sway[:, 0]
            ),
        )
        add(
            f"{side}Arm",
            "Yrotation",
            -m
            * (
                rng.uniform(8.0, 12.0)
                + rng.uniform(22.0, 30.0) * w * lift
                + 15.0 * gest[:, 1]
                + 2.0 * sway[:, 1]
            ),
        )
        add(f"{side}Arm", "Xrotation", 6.0 * gest[:, 2])
        add(
            f"{side}ForeArm",
            "Yrotation",
            -m
            * (
                rng.uniform(15.0, 20.0)
                + rng.uniform(40.0, 50.0) * w * lift
                + rng.uniform(40.0, 50.0) * w * beats
                + 15.0 * gest[:, 3]
            ),
        )
        add(f"{side}ForeArm", "Xrotation", rng.uniform(-4.0, 4.0) + 5.0 * gest[:, 2])
        add(
            f"{side}Hand",
            "Zrotation",
            m * (rng.uniform(-3.0, 3.0) + rng.uniform(20.0, 30.0) * w * flicks),
        )
        curl = rng.uniform(10.0, 25.0) - 10.0 * lift * w
        for finger, segments in _FINGERS:
            for i in range(1, len(segments)):
                add(
                    f"{side}Hand{finger}{i}",
                    "Zrotation",
                    -m * curl * (0.5 if finger == "Thumb" else 1.0),
                )
    spine = unheard * unheard_sines(3, 0.08, 0.3)
    twist = 1.0 if dominant == "Right" else -1.0
    for name, share in (("Spine", 0.4), ("Spine1", 0.3), ("Spine2", 0.3)):
        add(name, "Zrotation", share * 3.0 * spine[:, 0] * idle)
        add(name, "Yrotation", share * (3.0 * spine[:, 1] * idle - 6.0 * twist * amp * lift))
        add(name, "Xrotation", share * (2.0 * spine[:, 2] + 4.0 * amp * lift))
    head = unheard * unheard_sines(3, 0.1, 0.5)
    add("Neck", "Xrotation", rng.uniform(-3.0, 3.0) + 0.3 * rng.uniform(4.0, 8.0) * amp * nods)
    add(
        "Head",
        "Xrotation",
        rng.uniform(-3.0, 5.0) + rng.uniform(8.0, 16.0) * amp * nods + 2.0 * head[:, 0],
    )
    add("Head", "Yrotation", 4.0 * head[:, 1])
    add("Head", "Zrotation", 2.0 * head[:, 2])
    for side, _ in _SIDES:  # legs stay (almost) put: undo most of the noise
        for name in (f"{side}UpLeg", f"{side}Leg", f"{side}Foot"):
            for channel in JOINT_CHANNELS:
                values[:, columns[name, channel]] *= 0.3
    root = unheard * unheard_sines(6, 0.05, 0.25)
    values[:, 0:6] = root * np.array([0.4, 0.2, 0.4, 0.2, 0.2, 0.3])  # sway, feet (nearly) planted
    values[:, 1] += HIP_HEIGHT
    return values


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
    and draws with only the part its speech determines (``_motion(audible_only=True)``: arm lift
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
    voice = _voice(rng) if voices == "wide" else None
    plan = _plan(rng, frames / fps, voice)
    audio = _audio(rng, plan, samples, sr, voice)
    joints = _joints()
    twin = copy.deepcopy(rng)  # the oracle makes the very same draws
    clip, oracle = (
        bvh.Clip(
            joints=joints,
            frame_time=1.0 / fps,
            values=_motion(generator, plan, joints, frames, fps, audible_only=audible_only),
        )
        for generator, audible_only in ((rng, False), (twin, True))
    )
    return audio, clip, oracle


def oracle_path(motion_path: str | os.PathLike) -> Path:
    """Where ``write_corpus`` puts the plan oracle of the utterance whose BVH is ``motion_path``
    (a subfolder, so dataset discovery never sees it)."""
    motion_path = Path(motion_path)
    return motion_path.parent / ORACLE_DIR / motion_path.name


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
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0, i)))
        fps = 24 if i % 2 == 0 else 60
        step = math.gcd(int(sr), fps)  # durations on a 1/step grid are whole samples and frames
        duration = round(rng.uniform(min_seconds, max_seconds) * step) / step
        audio, clip, oracle = utterance_with_oracle(rng, duration, sr=sr, fps=fps, voices=voices)
        with fileio.atomic_path(out / f"{name}.wav") as tmp:
            soundfile.write(tmp, audio, sr, subtype="PCM_16", format="WAV")
        bvh.write(clip, out / f"{name}.bvh")  # atomic
        bvh.write(oracle, oracle_path(out / f"{name}.bvh"))
    fileio.write_json(out / "split.json", split)
    return out


def redraws(
    corpus_seed: int,
    index: int,
    count: int,
    redraw_seed: int = 0,
    min_seconds: float = 6.0,
    max_seconds: float = 14.0,
    sr: int = 16000,
    voices: str = "narrow",
) -> tuple[np.ndarray, bvh.Clip, bvh.Clip, list[bvh.Clip]]:
    """Utterance ``index`` of ``write_corpus(seed=corpus_seed, ...)`` (same keyword values) and
    ``count`` **re-draws** of its motion: the same plan, speech and style constants, new draws of
    what the speech does not determine (gesticulation paths, idle sway, head and root drift,
    joint noise). Returns (audio, the corpus clip, its plan oracle, the re-draws); re-draw k
    draws from ``SeedSequence(redraw_seed, spawn_key=(corpus_seed, index, k))``.

    The re-draws sample the true conditional distribution of the motion given the speech: what a
    perfect sampler would produce, the reference of :func:`gesture_jax.metrics.diversity_ratio`.
    """
    if count < 1:
        raise ConfigError("count", f"must be at least 1, got {count}")
    rng = np.random.default_rng(np.random.SeedSequence(corpus_seed, spawn_key=(0, index)))
    fps = 24 if index % 2 == 0 else 60  # as write_corpus draws utterance ``index``
    step = math.gcd(int(sr), fps)
    duration = round(rng.uniform(min_seconds, max_seconds) * step) / step
    replay = copy.deepcopy(rng)
    audio, clip, oracle = utterance_with_oracle(rng, duration, sr=sr, fps=fps, voices=voices)
    frames = int(round(duration * fps))  # the draws utterance_with_oracle makes before the motion
    voice = _voice(replay) if voices == "wide" else None
    plan = _plan(replay, frames / fps, voice)
    _audio(replay, plan, int(round(frames * sr / fps)), sr, voice)
    joints = _joints()
    out = []
    for k in range(count):
        unheard = np.random.default_rng(
            np.random.SeedSequence(redraw_seed, spawn_key=(corpus_seed, index, k))
        )
        values = _motion(copy.deepcopy(replay), plan, joints, frames, fps, unheard_rng=unheard)
        out.append(bvh.Clip(joints=joints, frame_time=1.0 / fps, values=values))
    return audio, clip, oracle, out
