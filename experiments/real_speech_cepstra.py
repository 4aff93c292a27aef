"""Which MFCCs carry over from the synthetic voice to real speech: the diagnosis behind the
``follow`` variant's ``data.mfcc_coefficients = 4``.

    python experiments/real_speech_cepstra.py \
        --runs runs/follows_ablation/row8-proposed runs/follows_ablation/row8-baseline \
        --results experiments/results/follows_ablation

RUNS are models trained on all 26 MFCCs of the synthetic corpus (the follows ablation's
"follow − MFCC c0–c3 only (all 26)" row). Two measurements, written to
RESULTS/real_speech_cepstra.{md,json}:

1. For every coefficient, its Pearson r with the loudness envelope (RMS per 50 ms) on the ZEGGS
   recording in ../shared/data/real (which nothing here trained on) and, averaged per file, on
   the first run's training files: a coefficient whose r differs in sign or size between the two
   describes the synthetic voice, not the speech's loudness.
2. Each run on the ZEGGS speech with the coefficients from K on replaced by their training-set
   mean (no information), for several K: the generated hands' speed against the loudness. The
   models are not retrained; that is the ablation's "follow with MFCC c0–c(K-1)" rows.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from follows_ablation import REAL, real_take, speed_and_loudness

from gesture_jax import audio, metrics
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax.fileio import write_json, write_text
from gesture_jax.generate import Generator
from gesture_jax.run import load_trained

KEPT = (26, 13, 8, 5, 3, 1)  # coefficients kept at test time


def loudness_r(features: np.ndarray, signal: np.ndarray, sr: int) -> np.ndarray:
    """(D,) Pearson r of every feature column with the loudness envelope."""
    loudness = metrics.loudness_envelope(signal, sr, len(features))
    return np.array([metrics.pearson(column, loudness) for column in features.T])


class MaskedGenerator(Generator):
    """A generator whose MFCCs from ``kept`` on are replaced by ``fill`` (the training mean)."""

    def __init__(self, run, seed_index: int, kept: int, fill: np.ndarray):
        super().__init__(run, seed_index)
        self.kept, self.fill = kept, fill

    def features(self, signal, sr):
        speech, silence = super().features(signal, sr)
        speech = speech.copy()
        speech[:, self.kept : config_lib.MFCC_COEFFICIENTS] = self.fill[self.kept :]
        return speech, silence


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", required=True, help="runs trained on all 26 MFCCs")
    p.add_argument("--results", required=True, help="where real_speech_cepstra.md/json go")
    args = p.parse_args(argv)
    if (take := real_take()) is None:
        sys.exit(f"error: {REAL.with_suffix('.wav')}: the real recording is not present")
    signal, sr, _, _ = take
    runs = [load_trained(work) for work in args.runs]
    for work, run in zip(args.runs, runs):
        if (run.config.data.features, run.config.data.mfcc_coefficients) != ("mfcc", 26):
            sys.exit(f"error: {work}: not a run on all 26 MFCCs")
    data_config = runs[0].config.data
    pairs = data_lib.split(
        data_lib.discover(data_config.root, data_config.layout), data_config, data_config.root
    )["train"]
    features = Generator(runs[0]).features
    train_signals = [audio.read_audio(pair.audio) for pair in pairs]
    train_features = [features(*signal_and_rate)[0] for signal_and_rate in train_signals]
    fill = np.concatenate(train_features).mean(axis=0)
    real = loudness_r(features(signal, sr)[0], signal, sr)
    synthetic = np.mean(
        [
            loudness_r(f, *signal_and_rate)
            for f, signal_and_rate in zip(train_features, train_signals)
        ],
        axis=0,
    )
    masked = {}
    for run in runs:
        hands = metrics.joint_groups(run.skeleton.joint_names)["hands"]
        masked[run.config.model] = {
            kept: [
                metrics.pearson(
                    *speed_and_loudness(
                        MaskedGenerator(run, s, kept, fill)(signal, sr), hands, signal, sr
                    )
                )
                for s in range(run.config.seeds)
            ]
            for kept in KEPT
        }
    results = {
        "training_files": len(pairs),
        "coefficient_loudness_r": {"real": real.tolist(), "synthetic": synthetic.tolist()},
        "masked_hand_speed_loudness_r": {
            model: {str(k): v for k, v in per_k.items()} for model, per_k in masked.items()
        },
    }
    write_json(Path(args.results) / "real_speech_cepstra.json", results)
    write_text(Path(args.results) / "real_speech_cepstra.md", markdown(results) + "\n")
    print(markdown(results))
    return 0


def markdown(results: dict) -> str:
    r = results["coefficient_loudness_r"]
    lines = [
        "| MFCC | " + " | ".join(f"c{k}" for k in range(len(r["real"]))) + " |",
        "|---|" + "---|" * len(r["real"]),
        f"| r with loudness, synthetic ({results['training_files']} training files, mean) | "
        + " | ".join(f"{v:.2f}" for v in r["synthetic"])
        + " |",
        "| r with loudness, real (ZEGGS) | " + " | ".join(f"{v:.2f}" for v in r["real"]) + " |",
        "",
        "| model on the ZEGGS speech | "
        + " | ".join(f"c0–c{k - 1} kept" if k > 1 else "c0 kept" for k in KEPT)
        + " |",
        "|---|" + "---|" * len(KEPT),
    ]
    for model, per_k in results["masked_hand_speed_loudness_r"].items():
        cells = [f"{np.mean(per_k[str(k)]):.2f}" for k in KEPT]
        lines.append(
            f"| {model}: hand speed vs loudness r (mean of seeds) | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
