"""Audio loading and the IVA'19 speech features (MFCC, log-mel spectrogram, prosody) at 20 fps.

Every feature function is a pure function of ``(signal, sr)``: ``signal`` is mono float in
[-1, 1] (what :func:`load` returns), ``sr`` an integer rate in Hz.

Frame contract (the training code pairs one feature frame with one 50 ms motion frame): for a
signal of ``n`` samples every kind returns exactly ``T = n_frames(n, sr) = floor(20 n / sr)``
frames; frame ``k`` describes the block ``[k / 20, (k + 1) / 20)`` s and a trailing partial block
is dropped. Each 20 fps frame is the mean of the analysis frames on an exact time grid:

* MFCC: 5 frames of 10 ms; grid point ``i`` is the python_speech_features frame nearest to
  ``i * sr / 100`` samples (frame ``j`` spans ``[j * step, j * step + length)``). Where
  ``sr / 100`` is an integer (8, 16, 32, 44.1, 48, 96 kHz) that is psf's frame ``i`` exactly;
  at 22.05 kHz psf rounds the step to 221 samples and would drift 0.23 %. The signal end is
  zero-padded as far as the last grid frame needs (psf stops one frame short of that when ``n``
  is a multiple of 50 ms; that extra frame is computed the same way psf computes its own last one).
* Spectrogram: 10 centred STFT frames of 5 ms hop ``sr // 200``; grid point ``i`` is the frame
  whose centre is nearest ``i * sr / 200`` samples (at 44.1 kHz the integer hop of 220 samples
  would otherwise drift 0.23 %, ~3 frames per minute).
* Prosody: Praat's pitch and intensity read at ``t_i = i * 5 ms`` (the spectrogram's centres).

On average the analysis windows of block ``k`` are centred at ``50 k + 22.5`` ms (spectrogram,
prosody) and ``50 k + 30`` ms (MFCC, whose 20 ms frames start on the grid); that 7.5 ms offset
is in the authors' features too.
"""

from __future__ import annotations

import dataclasses
import decimal
import math
import os
import warnings
from pathlib import Path

import numpy as np
import parselmouth
import scipy.fft
import scipy.signal
import soundfile

from gesture_jax.config import MFCC_COEFFICIENTS  # data.mfcc_coefficients keeps c0 … c(K-1)
from gesture_jax.errors import AudioError
from gesture_jax.framerate import FPS
from gesture_jax.numba_cache import librosa

FEATURE_DIMS = {
    "mfcc": 26,
    "pros": 4,
    "spectro": 64,
    "mfcc_pros": 30,
    "spectro_pros": 68,
    "mfcc_spectro": 90,
    "mfcc_spectro_pros": 94,
}
MIN_SAMPLE_RATE = 4000  # below this Praat's 600 Hz pitch ceiling and the mel bands make no sense

# python_speech_features 0.6 as the authors called it: mfcc(winlen=0.02, winstep=0.01, numcep=26).
_MFCC_WINLEN, _MFCC_WINSTEP, _NUM_CEP, _NUM_FILT = 0.02, 0.01, MFCC_COEFFICIENTS, 26
_PSF_NFFT, _PREEMPH, _CEPLIFTER = 512, 0.97, 22
_INT16_SCALE = 32768.0  # the authors' scipy.io.wavfile gave raw int16 values
# IVA'19 spectrogram: librosa 0.7.1 melspectrogram (centred with its then-default reflect padding).
_N_FFT, _N_MELS, _FMIN, _FMAX, _LOG_EPS = 2048, 64, 20.0, 8000.0, 1e-10
# Praat's defaults: To Pitch (ac) floor 75 Hz; To Intensity minimum pitch 100 Hz. Shorter sounds
# than one analysis window (3 periods of the floor; 6.4 / minimum pitch) have no Praat frame.
_PROSODY_STEP = 0.005
_PITCH_MIN_DURATION, _INTENSITY_MIN_DURATION = 3 / 75.0, 6.4 / 100.0
_CHUNK = 2048  # analysis frames per vectorised batch: bounds memory on long recordings


def check_signal(signal, sr, name: str | os.PathLike = "signal") -> tuple[np.ndarray, int]:
    """Validate a mono signal for feature extraction; return it as float32 with ``int(sr)``.

    Refuses (``AudioError`` naming ``name``) what would give silently wrong features: not 1-D,
    integer samples (int16-scale data), empty, NaN/Inf, peaks above 1, or a rate under 4 kHz.
    """
    x = np.asarray(signal)
    if x.ndim != 1:
        raise AudioError(
            name,
            f"expected a 1-D mono signal, got shape {x.shape} "
            "(mix channels first, e.g. signal.mean(axis=1))",
        )
    if not np.issubdtype(x.dtype, np.floating):
        raise AudioError(
            name, f"samples are {x.dtype}, expected floats in [-1, 1] (divide int16 data by 32768)"
        )
    if x.size == 0:
        raise AudioError(name, "contains no audio samples")
    if not np.isfinite(x).all():
        raise AudioError(
            name, f"contains {np.count_nonzero(~np.isfinite(x))} non-finite samples (NaN or Inf)"
        )
    peak = float(np.abs(x).max())
    if peak > 1.0:
        raise AudioError(name, f"peak amplitude {peak:g} is above 1: expected floats in [-1, 1]")
    try:
        rate = int(sr)
        integral = rate == sr
    except (TypeError, ValueError):
        integral = False
    if not integral or rate < MIN_SAMPLE_RATE:
        raise AudioError(
            name, f"sample rate {sr!r} must be an integer of at least {MIN_SAMPLE_RATE} Hz"
        )
    return np.ascontiguousarray(x, dtype=np.float32), rate


def read_audio(path: str | os.PathLike) -> tuple[np.ndarray, int]:
    """Read an audio file as ``(mono float32 signal in [-1, 1], sample rate)``.

    Anything libsndfile reads (WAV PCM 16/24/32-bit and float, FLAC, MP3, OGG, ...) at any rate;
    other formats go through audioread when it has a backend (ffmpeg/GStreamer). Channels are
    averaged. A truncated file is read as far as its data goes, with a warning when a WAV's data
    chunk declares more audio than the file holds; one with no readable sample is refused. Float
    files peaking above 1 are clipped to [-1, 1] (as any integer conversion would).
    """
    path = Path(path)
    if not path.exists():
        raise AudioError(path, "no such file")
    if path.is_dir():
        raise AudioError(path, "is a directory, not an audio file")
    try:
        data, sr = soundfile.read(path, dtype="float32", always_2d=True)
    except (soundfile.SoundFileError, OSError) as err:
        data, sr = _read_with_audioread(path, err)
    if data.shape[0] == 0:
        raise AudioError(path, "contains no audio samples (empty or truncated data chunk)")
    _warn_if_wav_truncated(path, data.shape[0], sr)
    bad = ~np.isfinite(data)
    if bad.any():
        raise AudioError(path, f"contains {np.count_nonzero(bad)} non-finite samples (NaN or Inf)")
    signal = data[:, 0] if data.shape[1] == 1 else data.mean(axis=1, dtype=np.float64)
    return check_signal(np.clip(signal, -1.0, 1.0), sr, name=path)


def _wav_declared_frames(path: Path) -> int | None:
    """Sample frames a RIFF/WAVE file's ``data`` chunk header declares (None: not a WAV, or no
    ``fmt ``/``data`` chunk header found in the file)."""
    with open(path, "rb") as f:
        head = f.read(12)
        if len(head) < 12 or head[:4] != b"RIFF" or head[8:12] != b"WAVE":
            return None
        block_align = None
        while len(chunk := f.read(8)) == 8:
            size = int.from_bytes(chunk[4:], "little")
            if chunk[:4] == b"fmt ":
                fmt = f.read(size)
                block_align = int.from_bytes(fmt[12:14], "little") if len(fmt) >= 14 else None
                size -= len(fmt)
            elif (
                chunk[:4] == b"data"
            ):  # 0 / 0xFFFFFFFF: written by a streaming writer, size unknown
                return size // block_align if block_align and 0 < size < 0xFFFFFFFF else None
            f.seek(size + (size & 1), os.SEEK_CUR)  # chunks are word-aligned
    return None


def _warn_if_wav_truncated(path: Path, frames: int, sr: int) -> None:
    declared = _wav_declared_frames(path)
    if declared is not None and frames < declared:
        warnings.warn(
            f"{path}: truncated WAV: its header declares {declared / sr:.2f} s of audio but the "
            f"file holds {frames / sr:.2f} s; using the {frames / sr:.2f} s that are there",
            stacklevel=3,
        )


def _read_with_audioread(path: Path, sf_error: Exception) -> tuple[np.ndarray, int]:
    """Decode a file libsndfile refused through audioread; ``AudioError`` if that fails too."""
    try:
        import audioread

        with audioread.audio_open(os.fspath(path)) as f:
            sr, channels = f.samplerate, f.channels
            raw = b"".join(f)
    except Exception as err:  # audioread raises a zoo of backend errors: all mean "unreadable"
        reason = getattr(sf_error, "error_string", None) or str(sf_error)
        raise AudioError(path, f"not a readable audio file ({reason})") from err
    pcm = np.frombuffer(raw, dtype="<i2").astype(np.float32) / _INT16_SCALE
    return pcm.reshape(-1, channels), sr


def n_frames(num_samples: int, sr: int) -> int:
    """Number of complete 50 ms frames (20 fps) in ``num_samples`` samples: ``floor(20 n / sr)``."""
    return (FPS * int(num_samples)) // int(sr)


def to_frame_rate(frames: np.ndarray, block: int) -> np.ndarray:
    """Non-overlapping block means of ``block`` rows: (N, D) -> (N // block, D); tail dropped."""
    frames = np.asarray(frames)
    if frames.ndim != 2:
        raise ValueError(f"expected (N, D) frames, got shape {frames.shape}")
    n = frames.shape[0] // block
    return frames[: n * block].reshape(n, block, frames.shape[1]).mean(axis=1)


def nearest_frames(i, sr: int, rate: int, step: int) -> np.ndarray:
    """Indices of the analysis frames (``step`` samples apart) nearest to ``i * sr / rate``.

    The frame grid every feature shares: analysis frame ``nearest_frames(i, ...)`` is the one
    averaged into the ``i``-th block (``i`` an int array). Streaming uses it to know which samples
    a 20 fps frame depends on.
    """
    i = np.asarray(i, dtype=np.int64)
    return (2 * i * sr + rate * step) // (2 * rate * step)


def mfcc_frame_samples(sr: int) -> tuple[int, int]:
    """(frame length, frame step) of the MFCC analysis frames in samples at ``sr`` (20 / 10 ms)."""
    return _round_half_up(_MFCC_WINLEN * sr), _round_half_up(_MFCC_WINSTEP * sr)


def spectrogram_frame_samples(sr: int) -> tuple[int, int]:
    """(hop, FFT length) of the spectrogram analysis frames in samples at ``sr`` (5 ms hop)."""
    return sr // 200, _N_FFT


def _round_half_up(x: float) -> int:
    """psf's ``round_half_up`` (decimal rounding of the exact float), for identical frame sizes."""
    return int(decimal.Decimal(x).quantize(decimal.Decimal(1), rounding=decimal.ROUND_HALF_UP))


def _psf_filterbank(nfft: int, sr: int) -> np.ndarray:
    """psf ``get_filterbanks(26, nfft, sr, 0, sr / 2)``: triangles on its floored FFT bin points."""
    mel_points = np.linspace(0.0, 2595 * np.log10(1 + (sr / 2) / 700.0), _NUM_FILT + 2)
    bins = np.floor((nfft + 1) * (700 * (10 ** (mel_points / 2595.0) - 1)) / sr)
    k = np.arange(nfft // 2 + 1)[None, :]
    left, centre, right = bins[:-2, None], bins[1:-1, None], bins[2:, None]
    with np.errstate(divide="ignore", invalid="ignore"):  # empty triangles are masked out
        rise = np.where((k >= left) & (k < centre), (k - left) / (centre - left), 0.0)
        fall = np.where((k >= centre) & (k < right), (right - k) / (right - centre), 0.0)
    return rise + fall


def mfcc(
    signal, sr: int, faithful: bool = True, coefficients: int = MFCC_COEFFICIENTS
) -> np.ndarray:
    """(T, coefficients) float32 MFCCs c0 … at 20 fps: python_speech_features 0.6 as the authors
    ran it (26 coefficients; fewer keep the first ones, the spectral envelope's coarse shape).

    ``faithful=True`` reproduces ``psf.mfcc(x * 32768, sr, winlen=0.02, winstep=0.01, numcep=26)``
    (int16-scale samples, so c0 = log frame energy matches theirs; rectangular window; nfft 512,
    which truncates frames longer than 512 samples, e.g. the 882-sample frames at 44.1 kHz),
    then means of 5. ``faithful=False`` fixes the truncation and the leakage: nfft is the next
    power of two >= the frame length and frames get a Hann window; all else is the same.
    """
    if not 1 <= coefficients <= _NUM_CEP:
        raise ValueError(f"MFCC coefficients must be 1 … {_NUM_CEP}, got {coefficients}")
    x, sr = check_signal(signal, sr)
    length, step = mfcc_frame_samples(sr)
    if faithful:
        nfft, window = _PSF_NFFT, None
    else:
        nfft, window = 1 << (length - 1).bit_length(), scipy.signal.get_window("hann", length)
    count = 5 * n_frames(len(x), sr)
    starts = nearest_frames(np.arange(count), sr, 100, step) * step
    y = x.astype(np.float64) * _INT16_SCALE
    y = np.append(y[0], y[1:] - _PREEMPH * y[:-1])
    need = int(starts[-1]) + length if count else 0
    y = np.concatenate([y, np.zeros(max(0, need - len(y)))])
    windows = np.lib.stride_tricks.sliding_window_view(y, length) if count else None
    bank = _psf_filterbank(nfft, sr)
    lift = 1 + (_CEPLIFTER / 2.0) * np.sin(np.pi * np.arange(_NUM_CEP) / _CEPLIFTER)
    eps = np.finfo(float).eps
    out = np.empty((count, _NUM_CEP))
    for a in range(0, count, _CHUNK):
        frames = windows[starts[a : a + _CHUNK]]
        if window is not None:
            frames = frames * window
        power = 1.0 / nfft * np.square(np.abs(np.fft.rfft(frames, nfft)))  # n < length truncates
        energy = power.sum(axis=1)
        energy[energy == 0] = eps
        bands = power @ bank.T
        bands[bands == 0] = eps
        cep = scipy.fft.dct(np.log(bands), type=2, axis=1, norm="ortho")[:, :_NUM_CEP] * lift
        cep[:, 0] = np.log(energy)
        out[a : a + _CHUNK] = cep
    return to_frame_rate(out[:, :coefficients], 5).astype(np.float32)


def spectrogram(signal, sr: int) -> np.ndarray:
    """(T, 64) float32 IVA'19 log-mel spectrogram at 20 fps.

    librosa melspectrogram at the native rate: 5 ms hop (``sr // 200``), n_fft 2048, Hann, centred
    (reflect-padded, librosa 0.7.1's default the authors ran), power 2, 64 Slaney mel bands from
    20 Hz to min(8000 Hz, sr / 2); means of 10 frames, then ``log(S + 1e-10)``. It runs on chunks
    of the reflect-padded signal with ``center=False``: the same arithmetic in bounded memory.
    """
    x, sr = check_signal(signal, sr)
    count = 10 * n_frames(len(x), sr)
    if count == 0:
        return np.zeros((0, _N_MELS), np.float32)
    hop, _ = spectrogram_frame_samples(sr)
    idx = nearest_frames(np.arange(count), sr, 200, hop)
    y = np.pad(x.astype(np.float64), _N_FFT // 2, mode="reflect")
    total = int(idx[-1]) + 1
    mel = np.empty((total, _N_MELS))
    melspectrogram = librosa().feature.melspectrogram
    for a in range(0, total, _CHUNK):
        b = min(a + _CHUNK, total)
        mel[a:b] = melspectrogram(
            y=y[a * hop : (b - 1) * hop + _N_FFT],
            sr=sr,
            n_fft=_N_FFT,
            hop_length=hop,
            window="hann",
            center=False,
            power=2.0,
            n_mels=_N_MELS,
            fmin=_FMIN,
            fmax=min(_FMAX, sr / 2),
        ).T
    return np.log(to_frame_rate(mel[idx], 10) + _LOG_EPS).astype(np.float32)


def prosody_contour(signal, sr: int) -> np.ndarray:
    """(floor(200 n / sr), 2) normalized [intensity, pitch] on the 5 ms grid ``t_i = i * 5 ms``.

    Praat (parselmouth) on the [-1, 1] signal with its defaults, 5 ms time step, read at each grid
    time with Praat's own interpolation (pitch: linear, intensity: cubic) as the authors did.
    pitch = max(ln(p + 1) - 4, 0) with unvoiced p = 0; intensity = max(ln(I) - 3, 0) with I <= 0
    (silence is -300 dB) giving 0. Times outside Praat's frames (the first and last 20-35 ms, or
    all of a sound shorter than one analysis window) are undefined and give 0, like silence.
    """
    x, sr = check_signal(signal, sr)
    times = np.arange((200 * len(x)) // sr) * _PROSODY_STEP
    sound = parselmouth.Sound(x.astype(np.float64), sampling_frequency=sr)
    duration = len(x) / sr
    pitch = np.zeros(len(times))
    intensity = np.zeros(len(times))
    if len(times) and duration >= _PITCH_MIN_DURATION:
        contour = sound.to_pitch(time_step=_PROSODY_STEP)
        pitch = np.array([contour.get_value_at_time(t) for t in times])
    if len(times) and duration >= _INTENSITY_MIN_DURATION:
        contour = sound.to_intensity(time_step=_PROSODY_STEP)
        intensity = np.array([contour.get_value(t) for t in times])
    pitch = np.maximum(np.log(np.nan_to_num(pitch, nan=0.0) + 1) - 4, 0.0)
    intensity = np.maximum(np.log(np.maximum(np.nan_to_num(intensity, nan=0.0), 1.0)) - 3, 0.0)
    return np.stack([intensity, pitch], axis=1)


def prosody(signal, sr: int) -> np.ndarray:
    """(T, 4) float32 [intensity, d_intensity, pitch, d_pitch] at 20 fps.

    From :func:`prosody_contour`: ``d[i] = (f[i] - f[i - 1]) / 5`` (per ms), ``d[0] = 0``, then
    means of 10 five-millisecond frames.
    """
    contour = prosody_contour(signal, sr)
    delta = np.zeros_like(contour)
    delta[1:] = np.diff(contour, axis=0) / 5.0
    stacked = np.stack([contour[:, 0], delta[:, 0], contour[:, 1], delta[:, 1]], axis=1)
    return to_frame_rate(stacked, 10).astype(np.float32)


# Level-relative MFCC c0 (``data.level_relative``; docs/following-the-speech.md): c0 is the frame's
# absolute log energy, so a quieter recording of the same speech shifts it by 2 ln(gain) and
# nothing else (c1 … are differences of log band energies: gain-free). Relative to a causal
# running level, c0 is the same at every gain, offline and streamed.
LEVEL_DECAY = 0.1  # nats per second: how fast the running peak level forgets a louder past
LEVEL_FLOOR = 12.0  # nats (52 dB) below the level: quieter frames read as silence (-LEVEL_FLOOR)
_SILENCE_LOG_ENERGY = math.log(np.finfo(float).eps)  # c0 of digital silence (psf's eps floor)
# the level never goes below this, so digital silence always reads -LEVEL_FLOOR (1 nat of margin
# for the float32 rounding of the silent c0); only a signal whose speech has less energy than
# e^(ln eps + 13) ≈ 1e-10 int16-scale units per frame reaches it
_LEVEL_MIN = _SILENCE_LOG_ENERGY + LEVEL_FLOOR + 1.0


@dataclasses.dataclass(frozen=True)
class LevelState:
    """The running level after some frames (nats); the start of a signal has none (-inf)."""

    level: float = -math.inf


def running_level(log_energy, state: LevelState = LevelState()) -> tuple[np.ndarray, LevelState]:
    """(T,) causal level (nats) of per-frame log energies, and the state after them.

    ``level[t] = max(log_energy[t], level[t - 1] − LEVEL_DECAY / 20 fps)``: the loudest frame so
    far, forgotten at LEVEL_DECAY nats per second (a recording's peak level once its first loud
    syllable has passed, as the paper's peak-normalised corpora have it, and able to follow a
    quieter speaker after tens of seconds). Adding ``c`` to every log energy adds ``c`` to the
    level (a gain is a shift of the log energies). One plain float64 recursion frame by frame:
    continuing from ``state`` gives bit for bit the levels of the whole sequence, whatever the
    chunking (streaming relies on it).
    """
    step = LEVEL_DECAY / FPS
    level = state.level
    out = np.empty(len(log_energy))
    for t, e in enumerate(np.asarray(log_energy, dtype=np.float64).tolist()):
        level = max(e, level - step)
        out[t] = level
    return out, LevelState(level)


def relative_c0(
    frames: np.ndarray, state: LevelState = LevelState()
) -> tuple[np.ndarray, LevelState]:
    """MFCC frames (T, K) float32 with c0 replaced by ``max(c0 − level, −LEVEL_FLOOR)`` against
    :func:`running_level` (floored at a level digital silence never reaches); the state after."""
    level, state = running_level(frames[:, 0], state)
    out = np.array(frames, dtype=np.float32, copy=True)
    relative = frames[:, 0].astype(np.float64) - np.maximum(level, _LEVEL_MIN)
    out[:, 0] = np.maximum(relative, -LEVEL_FLOOR)
    return out, state


def _components(kind: str) -> list[str]:
    if kind not in FEATURE_DIMS:
        raise ValueError(f"unknown feature kind {kind!r}; valid kinds: {', '.join(FEATURE_DIMS)}")
    return kind.split("_")  # the names already read mfcc, spectro, pros in concatenation order


def feature_dim(kind: str, mfcc_coefficients: int = MFCC_COEFFICIENTS) -> int:
    """Columns of :func:`features` for ``kind`` with ``mfcc_coefficients`` MFCCs."""
    parts = _components(kind)
    return FEATURE_DIMS[kind] - ("mfcc" in parts) * (MFCC_COEFFICIENTS - mfcc_coefficients)


def check_level_relative(kind: str, level_relative: bool) -> None:
    """Refuse level-relative features for a kind with other components than MFCCs (the
    spectrogram and Praat's intensity would still carry the absolute level)."""
    if level_relative and kind != "mfcc":
        raise ValueError(f"level-relative features are MFCCs only, not feature kind {kind!r}")


def features(
    signal,
    sr: int,
    kind: str,
    faithful_mfcc: bool = True,
    mfcc_coefficients: int = MFCC_COEFFICIENTS,
    level_relative: bool = False,
) -> np.ndarray:
    """(T, feature_dim(kind, mfcc_coefficients)) float32: the kind's components concatenated in
    the order mfcc, spectro, pros after cutting to their common length (all give
    ``n_frames(n, sr)``). ``level_relative`` (kind "mfcc" only): c0 relative to the causal
    running level (:func:`relative_c0`), the same at any gain."""
    parts = _components(kind)
    check_level_relative(kind, level_relative)
    x, sr = check_signal(signal, sr)
    if level_relative:
        return relative_c0(mfcc(x, sr, faithful=faithful_mfcc, coefficients=mfcc_coefficients))[0]
    compute = {
        "mfcc": lambda: mfcc(x, sr, faithful=faithful_mfcc, coefficients=mfcc_coefficients),
        "spectro": lambda: spectrogram(x, sr),
        "pros": lambda: prosody(x, sr),
    }
    blocks = [compute[p]() for p in parts]
    t = min(len(b) for b in blocks)
    return np.concatenate([b[:t] for b in blocks], axis=1)


def silence(kind: str, sr: int, *options, **named_options) -> np.ndarray:
    """(feature_dim(kind, mfcc_coefficients),) float32 feature vector of digital silence (pads
    context windows); ``options``: those of :func:`features` after ``kind`` (``faithful_mfcc``,
    ``mfcc_coefficients``, ``level_relative``).

    Computed from one second of zeros: MFCC [ln(eps), 0, ...] (level-relative: [-LEVEL_FLOOR,
    0, ...]), spectrogram ln(1e-10), prosody 0.
    """
    return features(np.zeros(int(sr), np.float32), sr, kind, *options, **named_options)[0]


def add_white_noise(
    signal, rng: np.random.Generator, volume: float = 0.01, mix_gain: float = 0.5
) -> np.ndarray:
    """The authors' augmentation ``sox in.wav -p synth whitenoise vol V | sox -m in.wav - out.wav``.

    Adds uniform white noise in [-volume, volume]; ``sox -m`` scales each of its two inputs by
    1/2 by default, hence ``mix_gain=0.5`` (pass 1.0 for plain addition). Clipped to [-1, 1].
    """
    x = np.asarray(signal, dtype=np.float32)
    noise = rng.uniform(-volume, volume, size=x.shape)
    return np.clip(mix_gain * (x + noise), -1.0, 1.0).astype(np.float32)
