"""The speech half of the synthetic corpus (:mod:`gesture_jax.synthetic`): each utterance's
latent plan (phrases, syllables, stress, pitch accents, formants), which its motion follows too,
and the source-filter voice that renders the plan as sound; for the ``wide`` corpus also the drawn
speaker, speaking style and recording chain (docs/synthetic-corpus.md).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from scipy import signal as sps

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


# Channels of the wide corpus: background-noise SNRs (dB; inf = clean), microphone bands (Hz).
WIDE_SNRS_DB = (math.inf, 30.0, 20.0, 10.0)
WIDE_BANDS = {"full": None, "telephone": (300.0, 3400.0), "laptop": (150.0, 7000.0)}
WIDE_PEAK_DB = (-30.0, 0.0)  # microphone level: peak drawn uniformly in dB


@dataclasses.dataclass(frozen=True)
class Voice:
    """One speaker, speaking style and recording chain of the ``wide`` corpus (``draw_voice``)."""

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


def draw_voice(rng: np.random.Generator) -> Voice:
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


@dataclasses.dataclass(frozen=True)
class Plan:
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


def draw_plan(rng: np.random.Generator, duration: float, voice: Voice | None = None) -> Plan:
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
    return Plan(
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


def sines(
    rng: np.random.Generator, t: np.ndarray, channels: int, fmin: float, fmax: float, k: int = 4
) -> np.ndarray:
    """(T, channels) smooth noise: k random sinusoids per channel, about unit RMS."""
    freq = rng.uniform(fmin, fmax, (k, channels))
    phase = rng.uniform(0.0, 2.0 * np.pi, (k, channels))
    return np.sin(2.0 * np.pi * freq * t[:, None, None] + phase).sum(axis=1) * math.sqrt(2.0 / k)


def _f0_contour(
    rng: np.random.Generator,
    plan: Plan,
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
    f0 *= 1.0 + 0.015 * sines(rng, t, 1, 3.0, 8.0)[:, 0]
    return np.clip(f0, *limits)


def _resonators(formants: np.ndarray, sr: int) -> tuple[np.ndarray, np.ndarray]:
    """Cascade of three two-pole resonators with unit gain at DC: (b, a) for lfilter."""
    r = np.exp(-np.pi * _BANDWIDTHS / sr)
    a = np.array([1.0])
    for ri, fi in zip(r, formants):
        a = np.convolve(a, [1.0, -2.0 * ri * np.cos(2.0 * np.pi * fi / sr), ri * ri])
    return np.array([a.sum()]), a


def render_audio(
    rng: np.random.Generator, plan: Plan, n: int, sr: int, voice: Voice | None = None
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
        y *= 1.0 + 0.6 * sines(rng, t, 1, 2.0, 6.0)[:, 0] / math.sqrt(2.0)
    return y / (np.std(y) + 1e-12)


def _channel(
    rng: np.random.Generator, speech: np.ndarray, plan: Plan, sr: int, voice: Voice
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
