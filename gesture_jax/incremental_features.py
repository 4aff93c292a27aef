"""Speech features of a growing signal (:class:`IncrementalFeatures`), for streaming
(:mod:`gesture_jax.streaming`).

Features are computed incrementally yet equal to :func:`gesture_jax.audio.features` on the whole
signal: every feature frame depends only on a known span of samples on the absolute time grid,
so each component is recomputed over a short buffer of recent audio that starts on a grid-aligned
sample (one where the buffer's own frame grid coincides with the absolute one) with enough left
margin, and only frames whose span lies inside the buffer are kept.

* MFCC and spectrogram frames are exact (bit-identical to offline features). Aligned starts
  repeat every ``denominator(sr / (20 · step))`` frames: every 50 ms at 8/16/32/48 kHz; at
  44.1 kHz every 2.2 s for the spectrogram (its 220-sample hop); at 22.05 kHz every 22.1 s for
  MFCCs (psf rounds the step to 221 samples). The buffer is never longer than that period plus
  the margins, so tiny chunks at those two rates recompute seconds of audio per frame (10 ms
  chunks of 44.1 kHz speech: slower than real time for the spectrogram; 1 s chunks are fine).
* Prosody (Praat pitch and intensity) cannot be exact: Praat centres its analysis frames in the
  sound it is given, takes the voicing threshold from the sound's global peak and picks the pitch
  path over the whole sound. It is computed over ``prosody_margin_s`` (0.25 s) of audio on each
  side of the frame: intensity stays close to offline, pitch less so, because the shorter
  sounds' lower peaks let more frames pass as voiced (experiments/FINDINGS.md has the measured
  differences).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from fractions import Fraction

import numpy as np

from gesture_jax import audio

FPS = audio.FPS


@dataclasses.dataclass(frozen=True)
class _Component:
    """One feature component on the absolute grid: what frame ``k`` needs, and how to compute it."""

    compute: Callable[[np.ndarray, int], np.ndarray]  # (signal, sr) -> (n_frames, d)
    period: int  # buffer starts are multiples of this many 20 fps frames
    left: Callable[[np.ndarray], np.ndarray]  # first sample frame k depends on (vectorised in k)
    right: Callable[[np.ndarray], np.ndarray]  # one past the last sample frame k depends on
    exact: bool  # buffered frames equal offline ones


def _grid(i: np.ndarray, sr: int, rate: int, step: int) -> np.ndarray:
    """Sample start of the analysis frame nearest ``i * sr / rate``."""
    return audio.nearest_frames(i, sr, rate, step) * step


def _components(
    kind: str, sr: int, faithful_mfcc: bool, mfcc_coefficients: int, prosody_margin_s: float
) -> list[_Component]:
    """The components of a feature kind in :func:`gesture_jax.audio.features` order."""
    out = []
    for name in kind.split("_"):
        if name == "mfcc":
            length, step = audio.mfcc_frame_samples(sr)
            out.append(
                _Component(
                    compute=functools.partial(
                        audio.mfcc, faithful=faithful_mfcc, coefficients=mfcc_coefficients
                    ),
                    period=Fraction(sr, FPS * step).denominator,
                    left=lambda k, step=step: (
                        _grid(5 * k, sr, 100, step) - 1
                    ),  # pre-emphasis looks back
                    right=lambda k, step=step, length=length: (
                        _grid(5 * k + 4, sr, 100, step) + length
                    ),
                    exact=True,
                )
            )
        elif name == "spectro":
            hop, n_fft = audio.spectrogram_frame_samples(sr)
            half = n_fft // 2
            out.append(
                _Component(
                    compute=audio.spectrogram,
                    period=Fraction(sr, FPS * hop).denominator,
                    left=lambda k, hop=hop, half=half: _grid(10 * k, sr, 200, hop) - half,
                    right=lambda k, hop=hop, half=half: _grid(10 * k + 9, sr, 200, hop) + half,
                    exact=True,
                )
            )
        elif name == "pros":
            m = int(round(prosody_margin_s * sr))
            out.append(
                _Component(
                    compute=audio.prosody,
                    period=Fraction(sr, FPS).denominator,
                    left=lambda k, m=m: k * sr // FPS - m,
                    right=lambda k, m=m: -(-(k + 1) * sr // FPS) + m,
                    exact=False,
                )
            )
        else:
            raise ValueError(
                f"unknown feature kind {kind!r}; valid kinds: {', '.join(audio.FEATURE_DIMS)}"
            )
    return out


class IncrementalFeatures:
    """Speech features of a growing signal: ``push`` returns the frames that became final.

    Concatenated ``push`` outputs and ``flush`` equal ``audio.features(whole_signal, sr, kind)``
    (exactly for MFCC and spectrogram components, see the module notes for prosody; with
    ``level_relative`` the running level is carried from push to push, so also exactly).
    ``flush`` ends the stream and resets the object for the next one.
    """

    def __init__(
        self,
        kind: str,
        sr: int,
        faithful_mfcc: bool = True,
        prosody_margin_s: float = 0.25,
        mfcc_coefficients: int = audio.MFCC_COEFFICIENTS,
        level_relative: bool = False,
    ):
        _, self.sr = audio.check_signal(np.zeros(1, np.float32), sr, name="sample rate")
        if kind not in audio.FEATURE_DIMS:
            raise ValueError(
                f"unknown feature kind {kind!r}; valid kinds: {', '.join(audio.FEATURE_DIMS)}"
            )
        audio.check_level_relative(kind, level_relative)
        self.level_relative = level_relative
        if not prosody_margin_s >= 0:
            raise ValueError(f"prosody_margin_s must be >= 0, got {prosody_margin_s}")
        self.kind, self.dim = kind, audio.feature_dim(kind, mfcc_coefficients)
        self.components = _components(
            kind, self.sr, faithful_mfcc, mfcc_coefficients, prosody_margin_s
        )
        self.exact = all(c.exact for c in self.components)
        self.reset()

    def reset(self) -> None:
        """Forget the stream (start a new one)."""
        self._buffer = np.zeros(0, np.float32)
        self._base = 0  # absolute index of self._buffer[0]
        self.num_samples = 0  # samples pushed so far
        self.num_frames = 0  # feature frames returned so far
        self._level = audio.LevelState()  # the running level after the frames returned

    @property
    def lookahead_s(self) -> float:
        """Worst-case seconds of audio past the end of a 50 ms block before its frame is final."""
        k = np.arange(max(1000, 2 * max(c.period for c in self.components)), dtype=np.int64)
        ends = -(-(k + 1) * self.sr // FPS)
        return float(max(np.max(c.right(k) - ends) for c in self.components)) / self.sr

    def _aligned_start(self, component: _Component, k: int) -> int:
        """Latest grid-aligned 20 fps frame starting at or before the first sample frame k needs."""
        left = int(component.left(np.int64(k)))
        if left <= 0:
            return 0
        return (left * FPS // self.sr) // component.period * component.period

    def _final_count(self) -> int:
        """Frames whose every component's span ends within the samples pushed so far."""
        total = audio.n_frames(self.num_samples, self.sr)
        k = np.arange(self.num_frames, total, dtype=np.int64)
        ok = np.ones(len(k), bool)
        for c in self.components:
            ok &= c.right(k) <= self.num_samples
        return self.num_frames + int(np.argmin(ok)) if not ok.all() else total

    def _emit(self, until: int) -> np.ndarray:
        """Frames ``num_frames … until − 1``, each component on a buffer from its aligned start."""
        if until <= self.num_frames:
            return np.zeros((0, self.dim), np.float32)
        parts = []
        for c in self.components:
            k0 = self._aligned_start(c, self.num_frames)
            segment = self._buffer[k0 * self.sr // FPS - self._base :]
            frames = c.compute(segment, self.sr)
            parts.append(frames[self.num_frames - k0 : until - k0])
        self.num_frames = until
        keep = min(self._aligned_start(c, until) for c in self.components) * self.sr // FPS
        self._buffer = self._buffer[keep - self._base :]
        self._base = keep
        frames = np.concatenate(parts, axis=1).astype(np.float32)
        if self.level_relative:  # the same recursion as offline, continued: bit for bit
            frames, self._level = audio.relative_c0(frames, self._level)
        return frames

    def check(self, chunk) -> np.ndarray:
        """``chunk`` as float32 samples, or ``AudioError`` if ``push`` would refuse it (an empty
        chunk is accepted: it adds nothing)."""
        chunk = np.asarray(chunk)
        return audio.check_signal(chunk, self.sr, name="audio chunk")[0] if chunk.size else chunk

    def push(self, chunk) -> np.ndarray:
        """Append ``chunk`` (1-D float samples in [-1, 1] at ``sr``) → newly final (k, D) frames."""
        chunk = self.check(chunk)
        if chunk.size:
            self._buffer = np.concatenate([self._buffer, chunk])
            self.num_samples += len(chunk)
        return self._emit(self._final_count())

    def flush(self) -> np.ndarray:
        """The remaining frames (the stream ends here, as the file would); then reset."""
        out = self._emit(audio.n_frames(self.num_samples, self.sr))
        self.reset()
        return out
