"""How much of the motion each speech feature set predicts linearly: a ridge probe on the windows
SpeechE reads (61 frames in the paper's setting), beside the trained networks' results.

    python experiments/feature_probe.py --index experiments/results/converged_cpu/table1_runs.json \
        --results experiments/results/converged_cpu

The runs are the proposed-model work directories that INDEX (an experiment's ``*_runs.json``)
lists, or those given as ``--runs``: their config, feature cache and ``eval/metrics.json``;
nothing is retrained. For each run's feature set, and for the prosodic run's intensity and pitch
columns alone, a ridge regression from the flattened window (every column standardised on the
training files) to the joint positions is fitted on the training files, its penalty chosen on the
dev files, and scored on the test files with ``gesture-jax evaluate``'s follows-the-speech
measures, on each file's own speech and on another test file's (``metrics.derangement``). Writes
RESULTS/feature_probe.{md,json}.

Why: the converged Table 1 ranks the prosodic features first, the reverse of the paper. If the
probe ranks the feature sets the same way, the ranking is a property of what the features carry
about this corpus's motion, not of how the networks train on them; the intensity and pitch rows
say which of the two prosodic signals carries it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402
import numpy as np  # noqa: E402
from numpy.lib.stride_tricks import sliding_window_view  # noqa: E402

from gesture_jax import audio, metrics, motion  # noqa: E402
from gesture_jax import config as config_lib  # noqa: E402
from gesture_jax import data as data_lib  # noqa: E402
from gesture_jax.errors import DatasetError, UsageError  # noqa: E402
from gesture_jax.fileio import write_json, write_text  # noqa: E402
from gesture_jax.workdir import Workdir  # noqa: E402

PROSODY_PARTS = {"Prosodic: intensity + Δ": (0, 1), "Prosodic: pitch + Δ": (2, 3)}  # columns
PENALTIES = 10.0 ** np.arange(-4, 3)  # ridge penalties, as multiples of the mean Gram eigenvalue


def file_windows(speech: np.ndarray, silence: np.ndarray, context: int, future: int) -> np.ndarray:
    """(T, (context + 1 + future) * D) every frame's window of one file, padded with its silence
    features as in training, flattened frame-major."""
    padded = data_lib.pad_sequence(speech, silence, context, future=future)
    width = data_lib.window_width(context, future)
    windows = sliding_window_view(padded, width, axis=0)  # (T, D, width)
    return windows.transpose(0, 2, 1).reshape(len(speech), -1)


class Ridge:
    """Ridge regression ``y ≈ (x − mean) / scale @ W + y_mean`` for a grid of penalties at the cost
    of one eigendecomposition of the standardised Gram matrix."""

    def __init__(self, x: np.ndarray, y: np.ndarray):
        self.mean, self.scale = x.mean(axis=0), np.maximum(x.std(axis=0), 1e-6)
        self.y_mean = y.mean(axis=0)
        z = self.standardise(x)
        self.eigenvalues, self.eigenvectors = np.linalg.eigh(z.T @ z)
        self.projected = self.eigenvectors.T @ (z.T @ (y - self.y_mean))

    def standardise(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean) / self.scale).astype(np.float64)

    def weights(self, penalty: float) -> np.ndarray:
        """(D, K) weights for the penalty ``penalty`` × the mean eigenvalue."""
        shrink = 1.0 / (np.maximum(self.eigenvalues, 0.0) + penalty * self.eigenvalues.mean())
        return self.eigenvectors @ (shrink[:, None] * self.projected)

    def predict(self, x: np.ndarray, weights: np.ndarray) -> np.ndarray:
        return self.standardise(x) @ weights + self.y_mean


def fit_probe(train, dev, columns=None) -> tuple[Ridge, np.ndarray, float]:
    """The ridge probe from ``train``'s windows (``columns`` of the features only, default all) to
    its joint positions, with the penalty of ``PENALTIES`` that gives the lowest position error on
    ``dev``: (probe, weights, penalty)."""
    x, y = (np.concatenate(parts) for parts in zip(*split_rows(train, columns)))
    probe = Ridge(x, y)
    dev_x, dev_y = (np.concatenate(parts) for parts in zip(*split_rows(dev, columns)))
    errors = [np.mean((probe.predict(dev_x, probe.weights(p)) - dev_y) ** 2) for p in PENALTIES]
    penalty = float(PENALTIES[int(np.argmin(errors))])
    return probe, probe.weights(penalty), penalty


def split_rows(windowed: data_lib.WindowedSet, columns=None) -> list[tuple[np.ndarray, np.ndarray]]:
    """(windows, flattened positions) of every file of a split."""
    out = []
    for (speech, silence), rows in zip(windowed.file_features(), windowed.file_slices()):
        speech, silence = _columns(speech, silence, columns)
        x = file_windows(speech, silence, windowed.context, windowed.future_frames)
        out.append((x, motion.positions_from_features(windowed.motion[rows]).reshape(len(x), -1)))
    return out


def _columns(speech, silence, columns):
    return (speech, silence) if columns is None else (speech[:, columns], silence[list(columns)])


def probe_report(dataset: data_lib.Dataset, groups, columns=None) -> dict:
    """The probe's follows-the-speech measures on the test files, own and another file's speech."""
    train, dev, test = (dataset.splits[name] for name in ("train", "dev", "test"))
    probe, weights, penalty = fit_probe(train, dev, columns)
    features = [_columns(s, silence, columns) for s, silence in test.file_features()]
    gts = [motion.positions_from_features(test.motion[rows]) for rows in test.file_slices()]

    def predict(speech, silence):
        x = file_windows(speech, silence, test.context, test.future_frames)
        return probe.predict(x, weights).reshape(len(x), -1, 3)

    order = metrics.derangement(len(gts))
    own = [predict(*pair) for pair in features]
    swapped = [
        predict(metrics.fit_length(features[j][0], len(gts[i])), features[i][1])
        for i, j in enumerate(order)
    ]
    score = lambda preds: metrics.speech_following(gts, preds, float(audio.FPS), groups)
    return {
        "window_frames": int(test.width),
        "window_dims": int(features[0][0].shape[1] * test.width),
        "penalty": penalty,
        "own": score(own),
        "swapped": score(swapped),
    }


def indexed_runs(index: Path) -> list[str]:
    """The proposed-model work directories an experiment's ``*_runs.json`` lists."""
    try:
        entries = json.loads(index.read_text())
        paths = [e["workdir"] for e in entries if e["model"] == "proposed"]
    except (OSError, ValueError, TypeError, KeyError) as err:
        raise UsageError(index, f"not an experiment's runs index ({err!r})") from None
    if not paths:
        raise UsageError(index, "not an experiment's runs index with a proposed run")
    return paths


def feature_label(data_config) -> str:
    """The Table 1 name of a run's features, with the MFCCs kept where not all 26."""
    kind, label = data_config.features, common.FEATURE_LABELS[data_config.features]
    kept = int(data_config.mfcc_coefficients)
    if "mfcc" not in kind or kept == config_lib.MFCC_COEFFICIENTS:
        return label
    return f"MFCC c0–c{kept - 1}" if kind == "mfcc" else f"{label} (MFCC c0–c{kept - 1})"


def network_row(work: Workdir) -> dict | None:
    """The trained network's mean test measures from its ``eval/metrics.json`` (None if absent)."""
    path = work.eval / "metrics.json"
    if not path.is_file():
        return None
    follows = work.read_json(path).get("follows_speech")
    return None if follows is None else {w: follows[w]["mean"] for w in ("own", "swapped")}


def markdown(rows: list[dict], command: str) -> str:
    def cells(measures: dict | None) -> list[str]:
        if measures is None:
            return ["–"] * 4
        own, swapped = measures["own"], measures["swapped"]
        return [
            f"{own['ape']:.2f}",
            f"{own['r2_upper_body']:.2f} / {swapped['r2_upper_body']:.2f}",
            f"{own['corr_beat']:.2f}",
            f"{own['hand_speed_corr']:.2f}",
        ]

    heads = ["APE (cm)", "R² upper body, own / swapped", "beat-band r", "hand-speed r"]
    lines = [
        "# Linear probe of each speech feature set",
        "",
        f"Made by `{command}`.",
        "",
        "A ridge regression from the flattened window (the frames SpeechE reads) to the joint "
        "positions, fitted on the training files (penalty chosen on the dev files), scored on "
        "the test files with `gesture-jax evaluate`'s follows-the-speech measures (swapped: "
        "another test file's speech), beside the run's trained network (mean over its seeds) "
        "on the same files. Measures are within-file and files weighted equally, as in Table 1.",
        "",
        "| features | window frames × dims | penalty | "
        + " | ".join(f"probe {h}" for h in heads)
        + " | network | "
        + " | ".join(f"network {h}" for h in heads)
        + " |",
        "|---|---|---|" + "---|" * (2 * len(heads) + 1),
    ]
    for row in rows:
        lines.append(
            f"| {row['label']} | {row['probe']['window_frames']} × "
            f"{row['probe']['window_dims'] // row['probe']['window_frames']} | "
            f"{row['probe']['penalty']:g} | "
            + " | ".join(cells(row["probe"]) + [row["model"] or "–"] + cells(row["network"]))
            + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    runs = p.add_mutually_exclusive_group(required=True)
    runs.add_argument("--runs", nargs="+", help="trained work directories")
    runs.add_argument("--index", help="an experiment's *_runs.json: its proposed runs")
    p.add_argument("--results", required=True, help="where feature_probe.md/json go")
    args = p.parse_args(argv)
    paths = args.runs or indexed_runs(Path(args.index))
    rows = []
    for path in paths:
        work = Workdir(path)
        config = work.load_config()
        dataset = data_lib.load_dataset(config.data, work.cache)
        test = dataset.splits["test"]
        if dataset.splits["dev"] is None or test is None or len(test.lengths) < 2:
            raise DatasetError(path, "the probe needs dev files and at least two test files")
        groups = metrics.joint_groups(dataset.skeleton.joint_names)
        kind = config.data.features
        parts = {feature_label(config.data): None} | (PROSODY_PARTS if kind == "pros" else {})
        for label, columns in parts.items():
            print(f"[probe] {label}", file=sys.stderr, flush=True)
            rows.append(
                {
                    "label": label,
                    "run": str(path),
                    "model": config.model if columns is None else None,
                    "probe": probe_report(dataset, groups, columns),
                    "network": network_row(work) if columns is None else None,
                }
            )
    results = Path(args.results)
    runs_flag = f"--index {args.index}" if args.index else "--runs " + " ".join(args.runs)
    command = f"python experiments/feature_probe.py {runs_flag} --results {args.results}"
    text = markdown(rows, command)
    write_json(results / "feature_probe.json", {"command": command, "rows": rows})
    write_text(results / "feature_probe.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(common.main_wrapper(main))
