"""Speed and acceleration histograms per joint and the Hellinger distance between two of them
(the IVA'19 per-frame bins and GENEA's per-second ones).
"""

from __future__ import annotations

import numpy as np

from gesture_jax.metrics_core import diff_norms, fps_scale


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
    values = diff_norms(pos, n) * fps_scale(fps, n)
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


def group_histograms(
    pos_list, groups: dict[str, np.ndarray], kind: str, width: float
) -> dict[str, np.ndarray]:
    """Speed (``kind="speed"``) or acceleration histograms of a list of (T, J, 3) sequences:
    counts per bin summed over the files and over each group's joints (empty groups left out)."""
    fn = speed_histogram if kind == "speed" else acceleration_histogram
    per_joint = sum(fn(p, width=width) for p in pos_list)
    return {g: per_joint[:, idx].sum(axis=1) for g, idx in groups.items() if len(idx)}
