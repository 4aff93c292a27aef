"""When the generated hands move relative to real speech's loudness, beside the real motion capture.

    python experiments/real_speech_lag.py --demo runs/demo \
        --results experiments/results/follows_ablation

The demo's models (``gesture-jax demo --workdir DEMO``: DEMO/proposed, DEMO/baseline) run on the
ZEGGS recording in ../shared/data/real, which nothing here trained on; for every seed, and for the
take's own motion capture at 20 fps, the Pearson r of the hands' mean speed with the loudness
envelope (RMS per 50 ms) with the speed shifted by each lag. A positive lag pairs the speed at
frame t + lag with the loudness at t (motion after the sound). Lag 0 is issue 17's measure
(``follows_ablation.real_speech_score``). Writes RESULTS/real_speech_lag.{md,json}.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from follows_ablation import REAL, real_take, speed_and_loudness

from gesture_jax import metrics
from gesture_jax.fileio import write_json, write_text
from gesture_jax.generate import Generator
from gesture_jax.run import load_trained

LAGS = tuple(range(-6, 7, 2))  # frames at 20 fps: ±0.3 s
MODELS = ("proposed", "baseline")


def lagged_r(speed: np.ndarray, loudness: np.ndarray, lag: int) -> float:
    """Pearson r of ``speed[t + lag]`` with ``loudness[t]`` over the frames both exist."""
    if lag >= 0:
        return metrics.pearson(speed[lag:], loudness[: len(loudness) - lag])
    return metrics.pearson(speed[:lag], loudness[-lag:])


def lag_profile(positions: np.ndarray, hands, signal, sr) -> dict[int, float]:
    speed, loudness = speed_and_loudness(positions, hands, signal, sr)
    return {lag: lagged_r(speed, loudness, lag) for lag in LAGS}


def markdown(rows: list[dict]) -> str:
    lines = [
        "| source | " + " | ".join(f"lag {lag:+d}" for lag in LAGS) + " | best lag |",
        "|---|" + "---|" * (len(LAGS) + 1),
    ]
    for row in rows:
        values = [row["r"][str(lag)] for lag in LAGS]
        best = LAGS[int(np.argmax(values))]
        lines.append(
            f"| {row['source']} | " + " | ".join(f"{v:.2f}" for v in values) + f" | {best:+d} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--demo", required=True, help="a finished demo's work directory")
    p.add_argument("--results", required=True, help="where real_speech_lag.md/json go")
    args = p.parse_args(argv)
    if (take := real_take()) is None:
        sys.exit(f"error: {REAL.with_suffix('.wav')}: the real recording is not present")
    signal, sr, mocap, real_hands = take
    rows = [
        {"source": "real motion capture (ZEGGS)", "r": lag_profile(mocap, real_hands, signal, sr)}
    ]
    for model in MODELS:
        run = load_trained(Path(args.demo) / model)
        hands = metrics.joint_groups(run.skeleton.joint_names)["hands"]
        per_seed = [
            lag_profile(Generator(run, s)(signal, sr), hands, signal, sr)
            for s in range(run.config.seeds)
        ]
        for s, profile in enumerate(per_seed):
            rows.append({"source": f"{model} seed {s}", "r": profile})
        rows.append(
            {
                "source": f"{model} (mean of {len(per_seed)} seeds)",
                "r": {lag: float(np.mean([q[lag] for q in per_seed])) for lag in LAGS},
            }
        )
    rows = [{**row, "r": {str(k): float(v) for k, v in row["r"].items()}} for row in rows]
    results = Path(args.results)
    write_json(results / "real_speech_lag.json", {"lags_frames": list(LAGS), "rows": rows})
    write_text(results / "real_speech_lag.md", markdown(rows) + "\n")
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
