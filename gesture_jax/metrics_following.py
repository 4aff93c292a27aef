"""The follows-the-speech measures (docs/following-the-speech.md): the part of the motion that
carries the gesture, hand motion per frequency band and hand speed over time, where APE is
dominated by slow posture; and the swapped-speech control's pairing. Also the diversity of a
sampler's motions for one speech against the corpus's true re-draws.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.signal import butter, sosfiltfilt

from gesture_jax.errors import DatasetError
from gesture_jax.framerate import FPS
from gesture_jax.metrics_beats import beat_alignment
from gesture_jax.metrics_core import (
    align,
    ape,
    as_positions,
    file_labels,
    joint_index,
    joint_speed,
    mean_rows,
)

# Following the speech. Frequency bands (Hz) of joint motion: "slow" is posture and the arm lift
# per phrase (most of the variance), "beat" the strokes on stressed syllables (3-6 per second).
SPEECH_BANDS: dict[str, tuple[float | None, float | None]] = {
    "slow": (None, 0.7),
    "beat": (1.0, 4.0),
}
FOLLOW_KEYS = (
    "ape",
    "r2_upper_body",
    "corr_slow",
    "amplitude_slow",
    "corr_beat",
    "amplitude_beat",
    "hand_speed_corr",
    "beat_alignment",
)


def derangement(n: int) -> np.ndarray:
    """The fixed derangement of ``n`` files used for the swapped-speech control: file i gets file
    (i + 1) mod n's speech, never its own."""
    if n < 2:
        raise DatasetError(None, f"the swapped-speech control needs at least 2 files, got {n}")
    return (np.arange(n) + 1) % n


def fit_length(rows, length: int) -> np.ndarray:
    """``rows`` (T, ...) tiled or cut along axis 0 to exactly ``length`` rows."""
    rows = np.asarray(rows)
    if not len(rows):
        raise ValueError("cannot tile an empty sequence")
    reps = -(-length // len(rows))
    return np.concatenate([rows] * reps, axis=0)[:length]


def band_filter(x, fps: float, band: tuple[float | None, float | None], order: int = 2):
    """Zero-phase Butterworth filter of ``x`` (T, ...) along time, its mean removed first: a
    low-pass for ``(None, high)``, a band-pass for ``(low, high)`` (Hz)."""
    x = np.asarray(x, dtype=np.float64)
    x = x - x.mean(axis=0)
    low, high = band
    if low is None:
        sos = butter(order, high, btype="lowpass", fs=fps, output="sos")
    elif high is None:
        sos = butter(order, low, btype="highpass", fs=fps, output="sos")
    else:
        sos = butter(order, [low, high], btype="bandpass", fs=fps, output="sos")
    padlen = min(3 * (2 * len(sos) + 1), len(x) - 1)
    return sosfiltfilt(sos, x, axis=0, padlen=max(padlen, 0))


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    """Σab / √(Σa² Σb²), 0 when either is all zero (a constant output has no correlation)."""
    den = math.sqrt(float(np.sum(a * a)) * float(np.sum(b * b)))
    return float(np.sum(a * b)) / den if den > 0 else 0.0


def pearson(a, b) -> float:
    """Pearson correlation of two series; 0 when either is constant."""
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    return _cosine(a - a.mean(), b - b.mean())


def band_correlation(gt, pred, fps: float, band, mask=None) -> tuple[float, float]:
    """(correlation, amplitude ratio) of predicted with true positions of the joints in ``mask``
    within a frequency ``band``: both band-filtered, the correlation pooled over the joints'
    coordinates, the ratio the predicted band RMS over the true one (0 for a silent truth)."""
    gt, pred = align(gt, pred)
    joints = joint_index(mask, gt.shape[1])
    g = band_filter(gt[:, joints], fps, band)
    p = band_filter(pred[:, joints], fps, band)
    truth_rms = math.sqrt(float(np.mean(g * g)))
    ratio = math.sqrt(float(np.mean(p * p))) / truth_rms if truth_rms > 0 else 0.0
    if ratio < 1e-9:  # a still output (its rounding residue has no direction)
        return 0.0, ratio
    return _cosine(g, p), ratio


def within_file_r2(gt, pred, mask=None) -> float:
    """R² of the motion within the file: both sequences minus their own mean pose over the file,
    1 − Σ‖g − p‖² / Σ‖g‖² over the joints in ``mask``. How much of the file's movement (not its
    average posture) is explained; any constant output scores 0."""
    gt, pred = align(gt, pred)
    joints = joint_index(mask, gt.shape[1])
    g, p = gt[:, joints], pred[:, joints]
    g, p = g - g.mean(axis=0), p - p.mean(axis=0)
    total = float(np.sum(g**2))
    return 1.0 - float(np.sum((g - p) ** 2)) / total if total > 0 else 0.0


def joint_speed_series(pos, fps: float, mask=None) -> np.ndarray:
    """(T,) mean speed (cm/s, central differences) of the joints in ``mask`` at each frame."""
    pos = as_positions(pos)
    return joint_speed(pos, fps)[:, joint_index(mask, pos.shape[1])].mean(axis=1)


def loudness_envelope(signal, sr: float, frames: int, fps: float = float(FPS)) -> np.ndarray:
    """(frames,) RMS of the mono ``signal`` in consecutive 1/fps windows (zero past its end): the
    parameter-free reference for how hand speed follows speech."""
    y = np.asarray(signal, dtype=np.float64).reshape(-1)
    hop = sr / fps
    out = np.zeros(frames)
    for t in range(frames):
        seg = y[int(round(t * hop)) : int(round((t + 1) * hop))]
        out[t] = math.sqrt(float(np.mean(seg * seg))) if len(seg) else 0.0
    return out


def speech_following(
    gt_list: Sequence[np.ndarray],
    pred_list: Sequence[np.ndarray],
    fps: float,
    groups: Mapping[str, np.ndarray],
    onsets: Sequence[np.ndarray] | None = None,
) -> dict[str, float]:
    """The follows-the-speech measures of predictions against ground truth, files weighted
    equally (each pair cut to its shorter length): APE; within-file R² of the upper body;
    correlation and amplitude ratio of the hands' positions per :data:`SPEECH_BANDS` band;
    correlation of predicted with true hand speed; and, with the files' audio ``onsets``
    (seconds), the AIST++-convention beat alignment of the upper body's motion beats with them,
    nothing trimmed (short files). ``groups`` needs "hands" and "upper_body"
    (:func:`joint_groups`).
    """
    file_labels(len(gt_list), None)
    if len(gt_list) != len(pred_list):
        raise DatasetError(
            None, f"{len(gt_list)} ground-truth files but {len(pred_list)} predictions"
        )
    hands, upper = groups["hands"], groups["upper_body"]
    rows = []
    for i, (gt, pred) in enumerate(zip(gt_list, pred_list)):
        gt, pred = align(gt, pred)
        row = {"ape": ape(gt, pred), "r2_upper_body": within_file_r2(gt, pred, upper)}
        for band, limits in SPEECH_BANDS.items():
            row[f"corr_{band}"], row[f"amplitude_{band}"] = band_correlation(
                gt, pred, fps, limits, hands
            )
        row["hand_speed_corr"] = pearson(
            joint_speed_series(pred, fps, hands), joint_speed_series(gt, fps, hands)
        )
        if onsets is not None:
            row["beat_alignment"] = beat_alignment(pred, onsets[i], fps, preset="aist", mask=upper)
        rows.append(row)
    return mean_rows(rows)


def mean_pairwise_distance(samples, mask=None, fps: float | None = None, band=None) -> float:
    """Mean over the pairs of K motions (K, T, J, 3) of the mean per-joint Euclidean distance
    (cm) over frames and the joints in ``mask`` (a boolean (J,) array or index list; None: all):
    how far apart K samples for one speech are. With ``band`` ((low, high) Hz, see
    :func:`band_filter`; ``fps`` needed) each motion is band-filtered first."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ValueError(f"need (K >= 2, T, J, 3) motions, got shape {x.shape}")
    if mask is not None:
        x = x[:, :, joint_index(mask, x.shape[2])]
    if band is not None:
        if fps is None:
            raise ValueError("a band needs the frame rate (fps)")
        x = np.stack([band_filter(m, fps, band) for m in x])
    k = x.shape[0]
    pairs = [np.linalg.norm(x[i] - x[j], axis=-1).mean() for i in range(k) for j in range(i + 1, k)]
    return float(np.mean(pairs))


def diversity_ratio(samples, redraws, mask=None, fps: float | None = None, band=None) -> float:
    """A sampler's diversity for one speech against the truth's: the mean pairwise distance of
    its K samples over that of K true re-draws of the same utterance (``synthetic``'s re-draws:
    same plan and speech, new draws of what the speech does not determine). 0 for a deterministic
    model, about 1 for a sampler of the true conditional distribution; NaN when the re-draws do
    not differ."""
    truth = mean_pairwise_distance(redraws, mask, fps, band)
    return mean_pairwise_distance(samples, mask, fps, band) / truth if truth > 0 else math.nan
