"""The position measures every other metric builds on: APE, MAE, acceleration and jerk of global
joint positions (T, J, 3) in cm, and the shape checks and per-joint helpers the histogram, beat
and follows-the-speech modules share (:mod:`gesture_jax.metrics` names them all).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from gesture_jax.errors import DatasetError


def as_positions(pos, what: str = "positions") -> np.ndarray:
    """``pos`` as a float64 (T, J, 3) array, or a ValueError naming ``what``."""
    arr = np.asarray(pos, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"{what}: expected (T, J, 3) positions, got shape {arr.shape}")
    return arr


def align(gt, pred) -> tuple[np.ndarray, np.ndarray]:
    """Cut the longer of two (T, J, 3) sequences to the length of the shorter."""
    gt, pred = as_positions(gt, "ground truth"), as_positions(pred, "prediction")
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


def diff_norms(pos, n: int) -> np.ndarray:
    """(T − n, J) ‖np.diff(pos, n)‖₂ per frame and joint, in cm/frame^n."""
    pos = as_positions(pos)
    if len(pos) <= n:
        raise ValueError(f"needs at least {n + 1} frames, got {len(pos)}")
    return np.linalg.norm(np.diff(pos, n=n, axis=0), axis=-1)


def fps_scale(fps: float | None, n: int) -> float:
    return 1.0 if fps is None else float(fps) ** n


def acceleration(pos, fps: float | None = None) -> float:
    """Mean over joints of the per-joint mean ‖Δ²x‖₂: cm/frame² (fps=None, the authors') or
    cm/s² (fps given: × fps², GENEA)."""
    return float(diff_norms(pos, 2).mean(axis=0).mean() * fps_scale(fps, 2))


def jerk(pos, fps: float | None = None) -> float:
    """Mean over joints of the per-joint mean ‖Δ³x‖₂: cm/frame³ (fps=None) or cm/s³ (× fps³)."""
    return float(diff_norms(pos, 3).mean(axis=0).mean() * fps_scale(fps, 3))


def joint_index(mask, num_joints: int) -> np.ndarray:
    if mask is None:
        return np.arange(num_joints)
    mask = np.asarray(mask)
    return np.arange(num_joints)[mask] if mask.dtype == bool else mask.astype(np.int64)


def joint_speed(pos: np.ndarray, fps: float) -> np.ndarray:
    """(T, J) speed in cm/s from central differences (one-sided at the ends), as BEAT/EMAGE."""
    if len(pos) < 2:
        raise ValueError(f"needs at least 2 frames, got {len(pos)}")
    return np.linalg.norm(np.gradient(pos, 1.0 / fps, axis=0), axis=-1)


def file_labels(count: int, names: Sequence[str] | None) -> list[str | None]:
    """File labels for errors; refuses an empty file list."""
    if not count:
        raise DatasetError(None, "no files to evaluate")
    if names is not None and len(names) != count:
        raise ValueError(f"{len(names)} names for {count} files")
    return list(names) if names is not None else [None] * count


def mean_rows(rows: list[dict[str, float]]) -> dict[str, float]:
    return {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
