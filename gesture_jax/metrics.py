"""Objective gesture metrics on global joint positions: arrays of shape (T, J, 3) in cm.

The authors' IVA'19 figures (APE, MAE, acceleration, jerk, speed histograms) use per-frame units;
GENEA's later scripts scale by the frame rate. Both are offered, with the units named in ``UNITS``.
Beat alignment follows the two community conventions (AIST++ and BEAT/EMAGE). The "follows the
speech" measures (:func:`speech_following`) look at the part of the signal that carries the
gesture — hand motion per frequency band, hand speed over time — where APE is dominated by slow
posture; ``evaluate`` runs them on each file's own speech and on another file's (the control).
FGD lives in ``gesture_jax.fgd``.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence

import numpy as np
from scipy.signal import argrelextrema, butter, sosfiltfilt

from gesture_jax import numba_cache
from gesture_jax.errors import DatasetError

UNITS = {
    "ape": "cm",
    "mae": "cm",
    "acceleration": "cm/frame^2",
    "jerk": "cm/frame^3",
    "acceleration_fps": "cm/s^2",
    "jerk_fps": "cm/s^3",
}


def _positions(pos, what: str = "positions") -> np.ndarray:
    """``pos`` as a float64 (T, J, 3) array, or a ValueError naming ``what``."""
    arr = np.asarray(pos, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{what}: expected (T, J, 3) positions, got shape {arr.shape}")
    return arr


def align(gt, pred) -> tuple[np.ndarray, np.ndarray]:
    """Cut the longer of two (T, J, 3) sequences to the length of the shorter."""
    gt, pred = _positions(gt, "ground truth"), _positions(pred, "prediction")
    if gt.shape[1] != pred.shape[1]:
        raise ValueError(f"ground truth has {gt.shape[1]} joints, prediction has {pred.shape[1]}")
    t = min(len(gt), len(pred))
    if t == 0:
        raise ValueError("empty sequence")
    return gt[:t], pred[:t]


def ape_per_joint(gt, pred) -> np.ndarray:
    """(J,) average position error: per joint, mean over frames of ‖ŷ − y‖₂ (cm)."""
    gt, pred = align(gt, pred)
    return np.linalg.norm(pred - gt, axis=-1).mean(axis=0)


def ape(gt, pred) -> float:
    """Average position error (cm): ``ape_per_joint`` averaged over joints."""
    return float(ape_per_joint(gt, pred).mean())


def mae_per_joint(gt, pred) -> np.ndarray:
    """(J,) per joint, mean over x, y, z of the per-coordinate mean absolute error (cm)."""
    gt, pred = align(gt, pred)
    return np.abs(pred - gt).mean(axis=0).mean(axis=-1)


def mae(gt, pred) -> float:
    """Mean absolute error (cm): ``mae_per_joint`` averaged over joints."""
    return float(mae_per_joint(gt, pred).mean())


def _diff_norms(pos, n: int) -> np.ndarray:
    """(T − n, J) ‖np.diff(pos, n)‖₂ per frame and joint, in cm/frame^n."""
    pos = _positions(pos)
    if len(pos) <= n:
        raise ValueError(f"needs at least {n + 1} frames, got {len(pos)}")
    return np.linalg.norm(np.diff(pos, n=n, axis=0), axis=-1)


def _scale(fps: float | None, n: int) -> float:
    return 1.0 if fps is None else float(fps) ** n


def acceleration(pos, fps: float | None = None) -> float:
    """Mean over joints of the per-joint mean ‖Δ²x‖₂: cm/frame² (fps=None, the authors') or
    cm/s² (fps given: × fps², GENEA)."""
    return float(_diff_norms(pos, 2).mean(axis=0).mean() * _scale(fps, 2))


def jerk(pos, fps: float | None = None) -> float:
    """Mean over joints of the per-joint mean ‖Δ³x‖₂: cm/frame³ (fps=None) or cm/s³ (× fps³)."""
    return float(_diff_norms(pos, 3).mean(axis=0).mean() * _scale(fps, 3))


def _histogram_range(width, fps, max_value) -> tuple[float, float]:
    if width is None:
        width = 0.05 if fps is None else 1.0
    if max_value is None:
        max_value = 1.0 if fps is None else 59.0
    if width <= 0 or max_value < width:
        raise ValueError(f"histogram needs 0 < width <= max_value, got {width}, {max_value}")
    return float(width), float(max_value)


def histogram_edges(
    width: float | None = None, fps: float | None = None, max_value: float | None = None
) -> np.ndarray:
    """Bin edges 0, w, 2w, … up to ``max_value`` (``np.arange(0, max_value + w, w)`` without
    floating-point surprises).

    Defaults: w = 0.05, max 1 cm/frame (the authors') when ``fps`` is None; w = 1, max 59 in
    cm/s (GENEA 2020) when ``fps`` is given. The histogram functions take the same arguments.
    """
    width, max_value = _histogram_range(width, fps, max_value)
    return width * np.arange(int(np.floor(max_value / width + 1e-9)) + 1)


def _histogram(pos, n, width, fps, max_value) -> np.ndarray:
    values = _diff_norms(pos, n) * _scale(fps, n)
    edges = histogram_edges(width, fps, max_value)
    return np.stack(
        [np.histogram(values[:, j], bins=edges)[0] for j in range(values.shape[1])], axis=1
    )


def speed_histogram(
    pos, width: float | None = None, fps: float | None = None, max_value: float | None = None
) -> np.ndarray:
    """(bins, J) per-joint counts of the speed ‖Δx‖ (cm/frame) or fps·‖Δx‖ (cm/s).

    Bins are ``histogram_edges(width, fps, max_value)`` (len(edges) − 1 bins, the last one closed);
    values above the last edge are dropped. Sum over files / joint columns as needed.
    """
    return _histogram(pos, 1, width, fps, max_value)


def acceleration_histogram(
    pos, width: float | None = None, fps: float | None = None, max_value: float | None = None
) -> np.ndarray:
    """(bins, J) per-joint counts of ‖Δ²x‖ (cm/frame²) or fps²·‖Δ²x‖ (cm/s²), binned as
    ``speed_histogram``."""
    return _histogram(pos, 2, width, fps, max_value)


def hellinger(p, q) -> float:
    """Hellinger distance sqrt(1 − Σ sqrt(p̄ q̄)) between two histograms of the same shape.

    Both are normalized to sum to 1 over all their entries (sum (bins, J) histograms over the
    joints first for GENEA's figure).
    """
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    if p.shape != q.shape:
        raise ValueError(f"histograms differ in shape: {p.shape} vs {q.shape}")
    if (p < 0).any() or (q < 0).any():
        raise ValueError("histograms must not have negative counts")
    if p.sum() <= 0 or q.sum() <= 0:
        raise ValueError("histogram is empty")
    overlap = np.sum(np.sqrt(p / p.sum() * q / q.sum()))
    return float(np.sqrt(max(1.0 - overlap, 0.0)))


# Each group: regexes tried in order; the first that matches any joint name defines the group.
DEFAULT_JOINT_PATTERNS: dict[str, tuple[str, ...]] = {
    "hands": (r"^(Left|Right)Hand$", r"(?i)(hand|wrist)$"),
    "shoulders": (r"^(Left|Right)Shoulder$", r"(?i)(shoulder|clavicle|collar)$"),
    "upper_body": (
        r"^(Spine\d*|Neck|Head|(Left|Right)(Shoulder|Arm|ForeArm|Hand))$",
        r"(?i)^(spine\w*|chest|neck|head|(l|r|left|right)[_.\- ]?(shoulder|clavicle|collar"
        r"|upperarm|arm|forearm|lowerarm|elbow|hand|wrist))$",
    ),
    "arms": (
        r"^(Left|Right)(Shoulder|Arm|ForeArm|Hand)$",
        r"(?i)^(l|r|left|right)[_.\- ]?(shoulder|clavicle|collar|upperarm|arm|forearm|lowerarm"
        r"|elbow|hand|wrist)$",
    ),
}


def joint_groups(
    joint_names: Sequence[str], patterns: Mapping[str, str | Sequence[str]] | None = None
) -> dict[str, np.ndarray]:
    """Joint indices by group name for any skeleton: "all", "hands", "shoulders", "upper_body",
    "arms".

    A group is defined by regexes (``re.search``) tried in order, the first one matching any name
    winning: "hands" are LeftHand/RightHand, else names ending in hand/wrist; "arms" are the
    shoulder, arm, forearm and hand joints of both sides (no fingers, no End Sites);
    "upper_body" is the arms with the spine, neck and head. ``patterns``
    overrides or adds groups (a regex or a sequence of fallbacks). A group that matches nothing
    is an empty array.
    """
    names = list(joint_names)
    table = dict(DEFAULT_JOINT_PATTERNS)
    for group, pats in (patterns or {}).items():
        table[group] = (pats,) if isinstance(pats, str) else tuple(pats)
    groups = {"all": np.arange(len(names))}
    for group, pats in table.items():
        idx = np.zeros(0, dtype=np.int64)
        for pat in pats:
            idx = np.array([i for i, nm in enumerate(names) if re.search(pat, nm)], dtype=np.int64)
            if idx.size:
                break
        groups[group] = idx
    return groups


def _labels(count: int, names: Sequence[str] | None) -> list[str | None]:
    """File labels for errors; refuses an empty file list."""
    if not count:
        raise DatasetError(None, "no files to evaluate")
    if names is not None and len(names) != count:
        raise ValueError(f"{len(names)} names for {count} files")
    return list(names) if names is not None else [None] * count


def _mean_of(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}


def _motion_row(pos, fps) -> dict[str, float]:
    return {
        "acceleration": acceleration(pos),
        "jerk": jerk(pos),
        "acceleration_fps": acceleration(pos, fps),
        "jerk_fps": jerk(pos, fps),
    }


def evaluate_motion(
    pos_list: Sequence[np.ndarray], fps: float = 20, names: Sequence[str] | None = None
) -> dict[str, float]:
    """Acceleration and jerk of sequences (e.g. the ground-truth row), files weighted equally:
    keys acceleration, jerk (per frame) and acceleration_fps, jerk_fps (per second)."""
    labels = _labels(len(pos_list), names)
    rows = []
    for i, (pos, label) in enumerate(zip(pos_list, labels)):
        try:
            rows.append(_motion_row(pos, fps))
        except ValueError as err:
            raise DatasetError(label, f"file {i}: {err}") from None
    return _mean_of(rows)


def evaluate_files(
    gt_list: Sequence[np.ndarray],
    pred_list: Sequence[np.ndarray],
    fps: float = 20,
    names: Sequence[str] | None = None,
) -> dict[str, float]:
    """Metrics of predictions against ground truth, each pair cut to its shorter length and files
    weighted equally: ape, mae (cm), acceleration, jerk (per frame, of the predictions) and
    acceleration_fps, jerk_fps (per second). ``names`` label files in errors."""
    if len(gt_list) != len(pred_list):
        raise DatasetError(
            None, f"{len(gt_list)} ground-truth files but {len(pred_list)} predictions"
        )
    labels = _labels(len(gt_list), names)
    rows = []
    for i, (gt, pred, label) in enumerate(zip(gt_list, pred_list, labels)):
        try:
            gt, pred = align(gt, pred)
            rows.append({"ape": ape(gt, pred), "mae": mae(gt, pred), **_motion_row(pred, fps)})
        except ValueError as err:
            raise DatasetError(label, f"file {i}: {err}") from None
    return _mean_of(rows)


def static_mean_pose(train_positions_list: Sequence[np.ndarray]) -> np.ndarray:
    """(J, 3) mean pose over all frames of all training sequences (the paper's static baseline)."""
    if not train_positions_list:
        raise DatasetError(None, "no training sequences for the mean pose")
    arrays = [_positions(p, f"training file {i}") for i, p in enumerate(train_positions_list)]
    if len({a.shape[1] for a in arrays}) != 1:
        raise DatasetError(None, "training sequences have different joint counts")
    frames = np.concatenate(arrays, axis=0)
    if not len(frames):
        raise DatasetError(None, "training sequences have no frames")
    return frames.mean(axis=0)


def evaluate_static(gt_list: Sequence[np.ndarray], mean_pose: np.ndarray) -> dict[str, float]:
    """APE and MAE of predicting ``mean_pose`` (J, 3) at every frame, files weighted equally."""
    _labels(len(gt_list), None)
    pose = np.asarray(mean_pose, dtype=np.float64)[None]
    rows = []
    for i, gt in enumerate(gt_list):
        try:
            gt = _positions(gt, "ground truth")
            pred = np.broadcast_to(pose, gt.shape)
            rows.append({"ape": ape(gt, pred), "mae": mae(gt, pred)})
        except ValueError as err:
            raise DatasetError(None, f"file {i}: {err}") from None
    return _mean_of(rows)


# Beat alignment. Defaults are defined at each convention's own frame rate (AIST++ 60 fps,
# BEAT 30 fps) in seconds, so they reproduce the published numbers there and keep their
# physical meaning at other rates.
BEAT_PRESETS: dict[str, dict] = {
    "aist": {
        "direction": "motion",
        "per_joint": False,
        "order_s": 10 / 60,
        "sigma": 3 / 60,
        "threshold": None,
        "trim": 0.0,
    },
    "beat": {
        "direction": "audio",
        "per_joint": True,
        "order_s": 7 / 30,
        "sigma": 0.3,
        "threshold": 0.3,
        "trim": 2.0,
    },
}


def _joint_index(mask, num_joints: int) -> np.ndarray:
    if mask is None:
        return np.arange(num_joints)
    mask = np.asarray(mask)
    return np.arange(num_joints)[mask] if mask.dtype == bool else mask.astype(np.int64)


def _joint_speed(pos: np.ndarray, fps: float) -> np.ndarray:
    """(T, J) speed in cm/s from central differences (one-sided at the ends), as BEAT/EMAGE."""
    if len(pos) < 2:
        raise ValueError(f"needs at least 2 frames, got {len(pos)}")
    return np.linalg.norm(np.gradient(pos, 1.0 / fps, axis=0), axis=-1)


def mean_joint_speed(pos_list: Sequence[np.ndarray], fps: float) -> np.ndarray:
    """(J,) dataset mean speed per joint (cm/s), the BEAT normalizer for ``kinematic_beats``."""
    speeds = [_joint_speed(_positions(p), fps) for p in pos_list]
    return np.concatenate(speeds, axis=0).mean(axis=0)


def kinematic_beats(
    pos,
    fps: float,
    order: int,
    *,
    per_joint: bool = False,
    threshold: float | None = None,
    mean_speed=None,
    mask=None,
    trim: float = 0.0,
) -> np.ndarray | list[np.ndarray]:
    """Motion beats: frames (int, counted from the sequence start) of strict local minima
    (``argrelextrema(np.less, order)``) of a kinematic signal, first and last ``trim`` seconds cut.

    per_joint=False (AIST++): one signal, the envelope Σ_k ‖x[t,k] − x[t−1,k]‖ (cm/frame, zero at
    t = 0) over the joints in ``mask``; returns one array. per_joint=True (BEAT): per joint in
    ``mask`` the central-difference speed divided by ``mean_speed`` (scalar or (J,) in cm/s; None
    uses this sequence's own per-joint mean); returns a list of arrays. With ``threshold`` only
    minima whose signal value is above it are kept.
    """
    pos = _positions(pos)
    joints = _joint_index(mask, pos.shape[1])
    if per_joint:
        speed = _joint_speed(pos, fps)
        norm = np.broadcast_to(
            speed.mean(axis=0) if mean_speed is None else np.asarray(mean_speed, dtype=np.float64),
            speed.shape[1:],
        )
        safe = np.where(norm > 0, norm, 1.0)
        signals = (speed / safe)[:, joints].T
    else:
        vel = np.zeros_like(pos)
        vel[1:] = pos[1:] - pos[:-1]
        signals = np.linalg.norm(vel[:, joints], axis=-1).sum(axis=1)[None]
    t0 = int(round(trim * fps))
    beats = []
    for sig in signals:
        cut = sig[t0 : len(sig) - t0]
        idx = argrelextrema(cut, np.less, order=order)[0] if len(cut) else np.zeros(0, np.int64)
        if threshold is not None:
            idx = idx[cut[idx] > threshold]
        beats.append(idx.astype(np.int64) + t0)
    return beats if per_joint else beats[0]


def _alignment(sources: np.ndarray, targets: np.ndarray, sigma: float) -> float:
    """Mean over ``sources`` of exp(−min_t |s − t|² / 2σ²); 0 when either set is empty."""
    if not len(sources) or not len(targets):
        return 0.0
    dist = np.abs(sources[:, None] - targets[None, :]).min(axis=1)
    return float(np.mean(np.exp(-(dist**2) / (2 * sigma**2))))


def beat_alignment(
    motion_pos,
    audio_beats,
    fps: float,
    *,
    preset: str = "aist",
    beats_in: str = "seconds",
    direction: str | None = None,
    sigma: float | None = None,
    order: int | None = None,
    threshold: float | None = None,
    per_joint: bool | None = None,
    mean_speed=None,
    mask=None,
    trim: float | None = None,
) -> float:
    """Beat alignment score in [0, 1] between a motion and audio beats.

    preset "aist" (AIST++): motion beats = envelope minima, score = mean over motion beats of
    exp(−min_a |b − a|² / 2σ²), σ = 3 frames at 60 fps (0.05 s), order 10 frames at 60 fps.
    preset "beat" (BEAT/EMAGE BC): per-joint normalized-speed minima above 0.3 (order 7 at 30 fps),
    score = mean over audio onsets of exp(−min_m |a − m|² / 2σ²), σ = 0.3 s, averaged over the
    joints in ``mask`` (pass the upper body), first and last 2 s of motion and audio excluded.
    Any field can be overridden: ``direction`` "motion"/"audio" (which beats are averaged over),
    ``sigma`` (seconds), ``order`` (frames; default scaled to ``fps``), ``threshold`` (None = the
    preset's; -inf disables), ``per_joint``, ``trim`` (seconds). ``audio_beats`` are in seconds,
    or in motion frames with beats_in="frames". A score whose average is over no beats is 0.
    """
    if preset not in BEAT_PRESETS:
        raise ValueError(f"unknown beat preset {preset!r}; expected one of {sorted(BEAT_PRESETS)}")
    if beats_in not in ("seconds", "frames"):
        raise ValueError(f"beats_in must be 'seconds' or 'frames', got {beats_in!r}")
    cfg = BEAT_PRESETS[preset]
    direction = cfg["direction"] if direction is None else direction
    if direction not in ("motion", "audio"):
        raise ValueError(f"direction must be 'motion' or 'audio', got {direction!r}")
    sigma = cfg["sigma"] if sigma is None else sigma
    order = max(1, int(round(cfg["order_s"] * fps))) if order is None else order
    threshold = cfg["threshold"] if threshold is None else threshold
    per_joint = cfg["per_joint"] if per_joint is None else per_joint
    trim = cfg["trim"] if trim is None else trim

    pos = _positions(motion_pos)
    beats = kinematic_beats(
        pos,
        fps,
        order,
        per_joint=per_joint,
        threshold=threshold,
        mean_speed=mean_speed,
        mask=mask,
        trim=trim,
    )
    motion = [b / fps for b in (beats if per_joint else [beats])]
    audio = np.asarray(audio_beats, dtype=np.float64).reshape(-1)
    if beats_in == "frames":
        audio = audio / fps
    t0 = int(round(trim * fps))
    audio = audio[(audio >= t0 / fps) & (audio < (len(pos) - t0) / fps)]
    if direction == "motion":
        scores = [_alignment(m, audio, sigma) for m in motion]
    else:
        scores = [_alignment(audio, m, sigma) for m in motion]
    return float(np.mean(scores)) if scores else 0.0


def audio_beats(signal, sr: float, preset: str = "beat") -> np.ndarray:
    """Audio beat times in seconds from a mono signal, with librosa (its kernels compiled under
    :func:`gesture_jax.numba_cache.librosa`'s lock).

    "beat": ``onset_detect`` at 16 kHz, hop 512 (BEAT/EMAGE). "aist": ``beat_track`` (tightness
    100, start tempo from ``feature.tempo``) on the onset envelope at 60 frames/s (30720 Hz,
    hop 512), as AIST++.
    """
    librosa = numba_cache.librosa()
    y = np.asarray(signal, dtype=np.float32)
    if y.ndim != 1:
        raise ValueError(f"expected a mono signal, got shape {y.shape}")
    if preset == "beat":
        target = 16000
    elif preset == "aist":
        target = 60 * 512
    else:
        raise ValueError(f"unknown beat preset {preset!r}; expected 'aist' or 'beat'")
    if sr != target:
        y = librosa.resample(y, orig_sr=sr, target_sr=target)
    env = librosa.onset.onset_strength(y=y, sr=target, hop_length=512)
    if preset == "beat":
        return librosa.onset.onset_detect(
            onset_envelope=env, sr=target, hop_length=512, units="time"
        )
    start_bpm = float(librosa.feature.tempo(onset_envelope=env, sr=target, hop_length=512)[0])
    _, beats = librosa.beat.beat_track(
        onset_envelope=env,
        sr=target,
        hop_length=512,
        start_bpm=start_bpm,
        tightness=100,
        units="time",
    )
    return np.asarray(beats, dtype=np.float64)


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
    joints = _joint_index(mask, gt.shape[1])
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
    joints = _joint_index(mask, gt.shape[1])
    g, p = gt[:, joints], pred[:, joints]
    g, p = g - g.mean(axis=0), p - p.mean(axis=0)
    total = float(np.sum(g**2))
    return 1.0 - float(np.sum((g - p) ** 2)) / total if total > 0 else 0.0


def joint_speed_series(pos, fps: float, mask=None) -> np.ndarray:
    """(T,) mean speed (cm/s, central differences) of the joints in ``mask`` at each frame."""
    pos = _positions(pos)
    return _joint_speed(pos, fps)[:, _joint_index(mask, pos.shape[1])].mean(axis=1)


def loudness_envelope(signal, sr: float, frames: int, fps: float = 20.0) -> np.ndarray:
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
    _labels(len(gt_list), None)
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
    return _mean_of(rows)


# ----------------------------------------------------------------------------- sampled models


def mean_pairwise_distance(samples, mask=None, fps: float | None = None, band=None) -> float:
    """Mean over the pairs of K motions (K, T, J, 3) of the mean per-joint Euclidean distance
    (cm) over frames and the joints in ``mask`` (a boolean (J,) array or index list; None: all):
    how far apart K samples for one speech are. With ``band`` ((low, high) Hz, see
    :func:`band_filter`; ``fps`` needed) each motion is band-filtered first."""
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[0] < 2:
        raise ValueError(f"need (K >= 2, T, J, 3) motions, got shape {x.shape}")
    if mask is not None:
        x = x[:, :, _joint_index(mask, x.shape[2])]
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
