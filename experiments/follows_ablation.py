"""Which change makes a model follow the speech: the ``follow`` variant's changes one at a time.

    python experiments/follows_ablation.py --out runs/follows_ablation \
        --results experiments/results/follows_ablation

Each row trains the proposed model and the baseline (3 seeds, one compiled call per stage) with
one change to the ``smoke`` config that the demo used before, on its corpus (30 files; or the
100-file demo corpus of the ``follow`` config), or the ``follow`` config itself, and reports the
follows-the-speech measures of ``gesture-jax evaluate`` on the held-out files, own and another
file's speech, beside the plan oracle; the same measures on 6 training files (own speech), to
tell under-fitting from over-fitting; and, on real speech nobody here trained on (the ZEGGS
recording in ../shared/data/real, when present), how closely the generated hands' speed follows
the loudness, beside the real motion capture. Writes OUT/row<i>-<model>/ work directories
(resumable), RESULTS/ablation.md and RESULTS/ablation.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from gesture_jax import audio, bvh, demo, evaluate, kinematics, metrics, motion, synthetic, train
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax.fileio import write_json, write_text
from gesture_jax.generate import Generator, Predictor
from gesture_jax.run import load_trained
from gesture_jax.workdir import Workdir

BEFORE_UTTERANCES = 30  # the demo corpus before the follow variant (1.6 min of training speech)
MFCC = "data.mfcc_coefficients"
# (row, variant, corpus utterances, overrides): the smoke config, one change each, the variant
ROWS = (
    ("smoke (before)", "smoke", BEFORE_UTTERANCES, {}),
    ("+ 11-frame window (context 5)", "smoke", BEFORE_UTTERANCES, {"data.context": "5"}),
    ("+ centre taps 4", "smoke", BEFORE_UTTERANCES, {"speech.centre_taps": "4"}),
    ("+ 80 epochs", "smoke", BEFORE_UTTERANCES, {"speech.epochs": "80"}),
    ("+ larger corpus (100 files)", "smoke", demo.DEMO_UTTERANCES, {}),
    ("+ motion-space loss", "smoke", BEFORE_UTTERANCES, {"speech.loss_space": "motion"}),
    ("+ MFCC c0–c3 only", "smoke", BEFORE_UTTERANCES, {MFCC: "4"}),
    ("follow − motion-space loss", "follow", demo.DEMO_UTTERANCES, {"speech.loss_space": "code"}),
    ("follow − MFCC c0–c3 only (all 26)", "follow", demo.DEMO_UTTERANCES, {MFCC: "26"}),
    ("follow with MFCC c0–c12", "follow", demo.DEMO_UTTERANCES, {MFCC: "13"}),
    ("follow with MFCC c0–c7", "follow", demo.DEMO_UTTERANCES, {MFCC: "8"}),
    ("follow with MFCC c0–c1", "follow", demo.DEMO_UTTERANCES, {MFCC: "2"}),
    ("follow (all six)", "follow", demo.DEMO_UTTERANCES, {}),
)
KEYS = ("ape", "corr_beat", "hand_speed_corr", "r2_upper_body")
TRAIN_FILES = 6
REAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "067_Speech_2_x_1_0"


def speed_and_loudness(positions: np.ndarray, hands, signal, sr) -> tuple[np.ndarray, np.ndarray]:
    """The hands' mean speed and the loudness envelope of ``signal``, both at 20 fps."""
    speed = metrics.joint_speed_series(positions, 20.0, hands)
    return speed, metrics.loudness_envelope(signal, sr, len(speed))


def _speed_loudness_r(positions: np.ndarray, hands, signal, sr) -> float:
    """Pearson r of the hands' mean speed with the loudness envelope, at 20 fps."""
    return metrics.pearson(*speed_and_loudness(positions, hands, signal, sr))


def real_take() -> tuple[np.ndarray, int, np.ndarray, np.ndarray] | None:
    """The ZEGGS recording (signal, rate), its motion capture resampled to 20 fps and that
    skeleton's hand joints (None without ../shared)."""
    if not REAL.with_suffix(".wav").is_file():
        return None
    signal, sr = audio.read_audio(REAL.with_suffix(".wav"))
    clip = bvh.read(REAL.with_suffix(".bvh"))
    mocap = motion.resample(kinematics.positions(clip), clip.fps, 20.0)
    return signal, sr, mocap, metrics.joint_groups(clip.joint_names)["hands"]


def real_speech_score(work: Path) -> dict | None:
    """Hand speed vs loudness on the real ZEGGS speech: every seed's output, and the take's own
    motion capture resampled to 20 fps (None without ../shared)."""
    if (take := real_take()) is None:
        return None
    signal, sr, mocap, real_hands = take
    run = load_trained(work)
    hands = metrics.joint_groups(run.skeleton.joint_names)["hands"]
    generated = [
        _speed_loudness_r(Generator(run, s)(signal, sr), hands, signal, sr)
        for s in range(run.config.seeds)
    ]
    return {
        "generated_per_seed": generated,
        "generated_mean": float(np.mean(generated)),
        "mocap": _speed_loudness_r(mocap, real_hands, signal, sr),
    }


def training_files_score(work: Path) -> dict[str, float]:
    """Follows-the-speech measures (own speech, mean over seeds) on the first training files."""
    w = Workdir(work)
    run = load_trained(w.root)
    train_set = data_lib.load_dataset(run.config.data, w.cache).splits["train"]
    slices = train_set.file_slices()[:TRAIN_FILES]
    feats = train_set.file_features()[:TRAIN_FILES]
    gts = [motion.positions_from_features(train_set.motion[s]) for s in slices]
    predictor = Predictor(run)
    preds = [predictor.positions(speech, silence) for speech, silence in feats]
    groups = metrics.joint_groups(run.skeleton.joint_names)
    rows = [
        metrics.speech_following(gts, [p[s] for p in preds], 20.0, groups)
        for s in range(predictor.num_seeds)
    ]
    return {k: float(np.mean([r[k] for r in rows])) for k in KEYS}


def run_row(out: Path, index: int, row, model: str, seeds: int) -> dict:
    label, variant, utterances, overrides = row
    corpus = out / f"corpus{utterances}"
    if not (corpus / "split.json").is_file():
        synthetic.write_corpus(corpus, utterances=utterances, **demo.DEMO_CORPUS)
    config = config_lib.get_config(model, variant)
    config.data.root = str(corpus)
    config.seeds = seeds
    config_lib.apply_overrides(config, overrides)
    work = out / f"row{index}-{model}"
    train.fit(config, work, progress=False)
    stages = json.loads((work / "training.json").read_text())  # kept across resumptions
    report = evaluate.evaluate(work, fgd=False, beats=False, rigid_output=False)
    follows = report["follows_speech"]
    return {
        "row": label,
        "model": model,
        "variant": variant,
        "utterances": utterances,
        "overrides": overrides,
        "seeds": seeds,
        "train_wall_s": sum(stage["wall_s"] for stage in stages.values()),
        "own": follows["own"],
        "swapped": follows["swapped"],
        "plan_oracle": follows.get("plan_oracle"),
        "training_files": training_files_score(work),
        "real_speech": real_speech_score(work),
    }


def markdown(results: list[dict]) -> str:
    head = (
        "| change | model | APE own / swapped | hands r 1–4 Hz own / swapped | "
        "hand-speed r own / swapped | R² upper body | on 6 training files: 1–4 Hz r, speed r "
        "| real speech: hand speed vs loudness r |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    pm = lambda part, k: f"{part['mean'][k]:.2f} ± {part['std'][k]:.2f}"
    for r in results:
        o, s, t = r["own"], r["swapped"], r["training_files"]
        lines.append(
            f"| {r['row']} | {r['model']} | {pm(o, 'ape')} / {s['mean']['ape']:.2f} "
            f"| {pm(o, 'corr_beat')} / {s['mean']['corr_beat']:.2f} "
            f"| {pm(o, 'hand_speed_corr')} / {s['mean']['hand_speed_corr']:.2f} "
            f"| {pm(o, 'r2_upper_body')} | {t['corr_beat']:.2f}, {t['hand_speed_corr']:.2f} "
            f"| {r['real_speech']['generated_mean']:.2f} |"
            if r["real_speech"]
            else "| – |"
        )
    oracles = {r["utterances"]: r["plan_oracle"] for r in results if r["plan_oracle"]}
    for n, oracle in sorted(oracles.items()):
        lines.append(
            f"| plan oracle ({n} utterances' test files) | – | {oracle['own']['ape']:.2f} | "
            f"{oracle['own']['corr_beat']:.2f} | {oracle['own']['hand_speed_corr']:.2f} | "
            f"{oracle['own']['r2_upper_body']:.2f} | – | – |"
        )
    real = next((r["real_speech"] for r in results if r["real_speech"]), None)
    if real:
        lines.append(
            f"| real motion capture (ZEGGS) | – | – | – | – | – | – | {real['mocap']:.2f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="work directories (resumable)")
    p.add_argument("--results", help="where ablation.md/json go (default: OUT)")
    p.add_argument("--seeds", type=int, default=demo.DEMO_SEEDS)
    p.add_argument("--rows", help="comma-separated row indices (default: all)")
    args = p.parse_args(argv)
    out = Path(args.out).absolute()
    results_dir = Path(args.results or out)
    picked = [int(i) for i in args.rows.split(",")] if args.rows else range(len(ROWS))
    results = []
    for i in picked:
        for model in ("proposed", "baseline"):
            if model == "baseline" and "speech.loss_space" in ROWS[i][3]:
                continue  # the loss space is the proposed model's only
            results.append(run_row(out, i, ROWS[i], model, args.seeds))
            print(json.dumps({k: results[-1][k] for k in ("row", "model", "train_wall_s")}))
    order = [row[0] for row in ROWS]
    results.sort(key=lambda r: (order.index(r["row"]), r["model"] != "proposed"))
    write_json(results_dir / "ablation.json", results)
    write_text(results_dir / "ablation.md", markdown(results) + "\n")
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
