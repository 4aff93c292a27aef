"""Motion and speech statistics of any dataset root, to compare a corpus with the synthetic one.

    python experiments/corpus_stats.py DATA_ROOT [--layout generic|takeuchi|trinity] [--json F]

For every audio/motion pair of the root (all splits): positions at 20 fps relative to the root
joint (so root translation and walking do not count), then

* the hand-speed histogram (LeftHand/RightHand or the skeleton's hand/wrist joints, cm/s);
* mean hand speed (cm/s), and acceleration and jerk over all joints in the paper's units
  (cm/frame², cm/frame³ at 20 fps, as the Table 1 ground-truth row);
* the number of PCA dimensions that explain 90 / 95 / 99 % of the variance of the upper body
  (arm joints, hands and head, pooled over all frames);
* the Pearson correlation between loudness (RMS dB per 50 ms frame) and mean hand speed, at lag 0
  and at the lag within ±0.5 s with the largest |r| (positive lag: motion after the sound).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from gesture_jax import audio, bvh, config, kinematics, metrics, motion
from gesture_jax import data as data_lib
from gesture_jax.errors import ConfigError, GestureError
from gesture_jax.fileio import write_json

FPS = audio.FPS
SPEED_BIN = 5.0  # cm/s
SPEED_MAX = 150.0  # cm/s; faster frames go into the last bin
MAX_LAG = 10  # frames (±0.5 s)
HEAD = (r"^Head$", r"(?i)head$")


def relative_positions(clip: bvh.Clip) -> np.ndarray:
    """(T, J, 3) positions at 20 fps relative to the root joint."""
    pos = motion.resample(kinematics.positions(clip, root_translation=True), clip.fps, FPS)
    return pos - pos[:, :1]


def loudness(signal: np.ndarray, sr: int, frames: int) -> np.ndarray:
    """RMS level in dB of each 50 ms block, ``frames`` blocks (short audio padded with silence)."""
    block = int(round(sr / FPS))
    x = np.zeros(frames * block)
    n = min(len(signal), len(x))
    x[:n] = signal[:n]
    rms = np.sqrt(np.mean(x.reshape(frames, block) ** 2, axis=1))
    return 20 * np.log10(rms + 1e-5)


def hand_speed(pos: np.ndarray, hands: np.ndarray) -> np.ndarray:
    """(T - 1,) mean speed of the hand joints in cm/s."""
    return np.linalg.norm(np.diff(pos[:, hands], axis=0), axis=-1).mean(axis=1) * FPS


def pca_dims(samples: np.ndarray, levels: Sequence[float] = (0.9, 0.95, 0.99)) -> list[int]:
    """Fewest principal components whose variance reaches each level, for (N, D) samples."""
    eig = np.linalg.eigvalsh(np.cov(samples, rowvar=False))[::-1].clip(min=0)
    share = np.cumsum(eig) / eig.sum()
    return [int(np.searchsorted(share, level - 1e-12) + 1) for level in levels]


def lagged_correlation(
    x_list: Sequence[np.ndarray], y_list: Sequence[np.ndarray], max_lag: int
) -> dict[int, float]:
    """Pearson r of ``x[t]`` and ``y[t + lag]`` pooled over files, for every |lag| ≤ max_lag."""
    out = {}
    for lag in range(-max_lag, max_lag + 1):
        xs, ys = [], []
        for x, y in zip(x_list, y_list, strict=True):
            n = min(len(x), len(y))
            a, b = (x[: n - lag], y[lag:n]) if lag >= 0 else (x[-lag:n], y[: n + lag])
            xs.append(a)
            ys.append(b)
        x, y = np.concatenate(xs), np.concatenate(ys)
        out[lag] = float(np.corrcoef(x, y)[0, 1]) if len(x) > 2 else float("nan")
    return out


def stats(pairs: Sequence[data_lib.Pair]) -> dict:
    """The statistics above for a list of recordings."""
    speeds, louds, uppers, positions = [], [], [], []
    names = None
    for pair in pairs:
        clip = bvh.read(pair.motion)
        pos = relative_positions(clip)
        if names is None:
            names = clip.joint_names
            groups = metrics.joint_groups(names, {"head": HEAD})
            hands = groups["hands"]
            upper = np.unique(np.concatenate([groups["arms"], hands, groups["head"]]))
            if not hands.size:
                raise GestureError(f"{pair.motion}: no hand or wrist joint to measure")
        signal, sr = audio.read_audio(pair.audio)
        speeds.append(hand_speed(pos, hands))
        louds.append(loudness(signal, sr, len(pos))[1:])
        uppers.append(pos[:, upper].reshape(len(pos), -1))
        positions.append(pos)
    speed = np.concatenate(speeds)
    edges = np.arange(0.0, SPEED_MAX + SPEED_BIN, SPEED_BIN)
    counts, _ = np.histogram(np.minimum(speed, SPEED_MAX - 1e-9), bins=edges)
    corr = lagged_correlation(louds, speeds, MAX_LAG)
    best = max(corr, key=lambda k: abs(corr[k]))
    return {
        "files": len(pairs),
        "minutes": float(sum(len(p) for p in positions) / FPS / 60),
        "hand_joints": [names[i] for i in hands],
        "upper_body_joints": len(upper),
        "hand_speed_histogram": {
            "edges_cm_per_s": edges.tolist(),
            "percent": (100 * counts / counts.sum()).tolist(),
        },
        "mean_hand_speed_cm_per_s": float(speed.mean()),
        "acceleration_cm_per_frame2": float(np.mean([metrics.acceleration(p) for p in positions])),
        "jerk_cm_per_frame3": float(np.mean([metrics.jerk(p) for p in positions])),
        "pca_dims_90_95_99": pca_dims(np.concatenate(uppers)),
        "loudness_hand_speed_r_lag0": corr[0],
        "loudness_hand_speed_r_best": {"lag_s": best / FPS, "r": corr[best]},
    }


def report(s: dict) -> str:
    """The statistics as a few readable lines, the histogram as a bar per bin."""
    lines = [
        f"{s['files']} files, {s['minutes']:.1f} min; hands: {', '.join(s['hand_joints'])}",
        f"mean hand speed {s['mean_hand_speed_cm_per_s']:.1f} cm/s; acceleration "
        f"{s['acceleration_cm_per_frame2']:.3f} cm/frame²; jerk {s['jerk_cm_per_frame3']:.3f} "
        "cm/frame³ (all joints, relative to the root)",
        "upper-body PCA dims for 90/95/99 % of variance: "
        + "/".join(map(str, s["pca_dims_90_95_99"]))
        + f" (of {3 * s['upper_body_joints']})",
        f"loudness–hand-speed r: {s['loudness_hand_speed_r_lag0']:.3f} at lag 0, "
        f"{s['loudness_hand_speed_r_best']['r']:.3f} at lag "
        f"{s['loudness_hand_speed_r_best']['lag_s']:+.2f} s",
        "hand speed histogram (cm/s, %):",
    ]
    h = s["hand_speed_histogram"]
    for lo, pct in zip(h["edges_cm_per_s"], h["percent"], strict=False):
        lines.append(f"  {lo:5.0f}–{lo + SPEED_BIN:<5.0f} {pct:5.1f} {'#' * int(round(pct))}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("root", help="dataset root")
    p.add_argument("--layout", default="generic", choices=config.LAYOUTS)
    p.add_argument("--json", default=None, help="also write the statistics to this JSON file")
    args = p.parse_args(argv)
    try:
        s = stats(data_lib.discover(Path(args.root), args.layout))
    except (GestureError, ConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report(s))
    if args.json:
        write_json(Path(args.json), s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
