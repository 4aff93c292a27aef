"""Motion features: resampling to 20 fps, velocities, the authors' feature layout, normalization.

Features follow the authors' code: per joint ``[x, y, z, vx, vy, vz]`` interleaved, velocities
per frame (``vel[t] = pos[t] - pos[t-1]``, ``vel[0] = 0``), so 64 nodes give 384 dimensions.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.framerate import FPS

NORM_EPS = 1e-8  # added to max|Y| so constant-zero dimensions do not divide by zero
_DELETION_RATES = (20.0, 24.0, 100.0)


def _check_fps(name: str, fps: float) -> float:
    fps = float(fps)
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"{name} must be positive and finite, got {fps}")
    return fps


def _is_rate(fps: float, rate: float) -> bool:
    return abs(fps - rate) <= 1e-3 * rate


def resample(
    x: np.ndarray, fps_in: float, fps_out: float = float(FPS), method: str = "uniform"
) -> np.ndarray:
    """Resample frames (axis 0 of ``x``, e.g. (T, J, 3) or (T, D)) from ``fps_in`` to ``fps_out``.

    ``"uniform"``: linear interpolation at t = k / fps_out for every k with t ≤ the last frame's
    time. ``"delete"``: the authors' legacy frame deletion to 20 fps (24 fps: drop every 6th frame,
    i.e. frames 5, 11, 17, …; 100 fps: keep every 5th; 20 fps: unchanged), which spaces frames
    unevenly and exists only to reproduce their data.
    """
    x = np.asarray(x)
    fps_in, fps_out = _check_fps("fps_in", fps_in), _check_fps("fps_out", fps_out)
    if method == "delete":
        if not _is_rate(fps_out, 20.0) or not any(_is_rate(fps_in, r) for r in _DELETION_RATES):
            raise ValueError(
                f"frame deletion supports only 20, 24 or 100 fps to 20 fps, "
                f"got {fps_in:g} -> {fps_out:g} fps (use method='uniform')"
            )
        if _is_rate(fps_in, 24.0):
            return x[np.arange(x.shape[0]) % 6 != 5]
        if _is_rate(fps_in, 100.0):
            return x[::5].copy()
        return x.copy()
    if method != "uniform":
        raise ValueError(f"unknown resampling method {method!r} (use 'uniform' or 'delete')")
    n_in = x.shape[0]
    if n_in <= 1 or fps_in == fps_out:
        return x.copy()
    ratio = fps_in / fps_out  # source frames per output frame
    n_out = int(np.floor((n_in - 1) / ratio + 1e-9)) + 1
    src = np.arange(n_out) * ratio
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 2)
    frac = np.clip(src - i0, 0.0, 1.0).reshape((-1,) + (1,) * (x.ndim - 1))
    dtype = x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64
    out = x[i0] * (1.0 - frac) + x[i0 + 1] * frac
    return out.astype(dtype, copy=False)


def velocities(pos: np.ndarray) -> np.ndarray:
    """Per-frame differences along axis 0: ``vel[t] = pos[t] - pos[t-1]``, ``vel[0] = 0``."""
    pos = np.asarray(pos)
    vel = np.zeros_like(pos)
    vel[1:] = pos[1:] - pos[:-1]
    return vel


def to_features(pos: np.ndarray) -> np.ndarray:
    """Positions (T, J, 3) → features (T, J*6), per joint ``[x, y, z, vx, vy, vz]``."""
    pos = np.asarray(pos)
    if pos.ndim != 3 or pos.shape[-1] != 3:
        raise ValueError(f"positions must have shape (T, J, 3), got {pos.shape}")
    feat = np.concatenate([pos, velocities(pos)], axis=-1)
    return feat.reshape(pos.shape[0], pos.shape[1] * 6)


def positions_from_features(feat: np.ndarray) -> np.ndarray:
    """Features (..., J*6) → positions (..., J, 3), dropping the velocities."""
    feat = np.asarray(feat)
    if feat.ndim < 1 or feat.shape[-1] % 6:
        raise ValueError(
            f"feature size must be a multiple of 6 (x, y, z, vx, vy, vz), got {feat.shape}"
        )
    return feat.reshape(feat.shape[:-1] + (feat.shape[-1] // 6, 6))[..., :3].copy()


@dataclasses.dataclass(frozen=True, eq=False)
class NormStats:
    """Per-dimension statistics of the DAE path: ``(Y - mean) / (max_abs + 1e-8)``.

    As in the authors' code ``max_abs = max|Y|`` is taken before centring, so normalized
    values lie in [-2, 2] rather than [-1, 1]. ``denormalize`` is the exact inverse.
    """

    mean: np.ndarray  # (D,) float64
    max_abs: np.ndarray  # (D,) float64

    def __post_init__(self):
        mean = np.asarray(self.mean, dtype=np.float64)
        max_abs = np.asarray(self.max_abs, dtype=np.float64)
        if mean.ndim != 1 or mean.shape != max_abs.shape:
            raise ValueError(
                f"mean and max_abs must be matching vectors, got {mean.shape} and {max_abs.shape}"
            )
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "max_abs", max_abs)

    @classmethod
    def fit(cls, y: np.ndarray) -> NormStats:
        """Statistics of training features ``y`` (N, D)."""
        y = np.asarray(y, dtype=np.float64)
        if y.ndim != 2 or y.shape[0] == 0:
            raise ValueError(f"need a non-empty (N, D) array, got {y.shape}")
        return cls(mean=y.mean(axis=0), max_abs=np.abs(y).max(axis=0))

    def _cast(self, y, out):
        dtype = y.dtype if np.issubdtype(y.dtype, np.floating) else np.float64
        return out.astype(dtype)

    def normalize(self, y):
        """``(y - mean) / (max_abs + 1e-8)``, in ``y``'s float dtype (numpy or jax arrays)."""
        y = y if hasattr(y, "dtype") else np.asarray(y)
        return self._cast(y, (y - self.mean) / (self.max_abs + NORM_EPS))

    def denormalize(self, y):
        """Inverse of ``normalize``: ``y * (max_abs + 1e-8) + mean``."""
        y = y if hasattr(y, "dtype") else np.asarray(y)
        return self._cast(y, y * (self.max_abs + NORM_EPS) + self.mean)

    def to_dict(self) -> dict:
        """JSON-able form for saving next to a trained model."""
        return {"mean": self.mean.tolist(), "max_abs": self.max_abs.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> NormStats:
        """Inverse of ``to_dict``."""
        return cls(
            mean=np.asarray(d["mean"], dtype=np.float64),
            max_abs=np.asarray(d["max_abs"], dtype=np.float64),
        )


def clip_features(
    clip: Clip, fps: float = float(FPS), root_translation: bool = False, method: str = "uniform"
) -> np.ndarray:
    """BVH clip → (T, J*6) float32 features at ``fps``: FK → resample → positions + velocities."""
    pos = kinematics.positions(clip, root_translation=root_translation)
    return to_features(resample(pos, clip.fps, fps, method=method)).astype(np.float32)


def clip_positions(clip: Clip, data_config) -> np.ndarray:
    """(T, J, 3) positions of a BVH clip processed as a run's ground truth is (``config.data``'s
    root translation and resampling, at FPS): what generated motion is scored against."""
    features = clip_features(
        clip,
        fps=float(FPS),
        root_translation=bool(data_config.root_translation),
        method=data_config.resample,
    )
    return positions_from_features(features)
