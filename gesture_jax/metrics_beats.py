"""Beat alignment of motion with speech in the two community conventions (AIST++ and
BEAT/EMAGE): motion beats from kinematic minima, audio beats with librosa, and the score.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.signal import argrelextrema

from gesture_jax import numba_cache
from gesture_jax.metrics_core import as_positions, joint_index, joint_speed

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


def mean_joint_speed(pos_list: Sequence[np.ndarray], fps: float) -> np.ndarray:
    """(J,) dataset mean speed per joint (cm/s), the BEAT normalizer for ``kinematic_beats``."""
    speeds = [joint_speed(as_positions(p), fps) for p in pos_list]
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
    pos = as_positions(pos)
    joints = joint_index(mask, pos.shape[1])
    if per_joint:
        speed = joint_speed(pos, fps)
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

    pos = as_positions(motion_pos)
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
