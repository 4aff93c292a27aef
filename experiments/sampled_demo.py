"""The sampled model on the demo corpus against the ``follow`` regressor and the corpus's true
re-draws: motion quality, distribution, diversity and following the speech vs Euler steps, and
sampling speed.

    python experiments/sampled_demo.py --workdir W --results experiments/results/sampled_demo \
        [--seeds 3] [--epochs N] [--samples 4] [--voices narrow] [--set sampling.KEY=VALUE ...]

W holds (or gets: trained here, resuming) the ``proposed:sampled`` run (W/run, ``--epochs`` flow
epochs, default the variant's, best by dev loss kept; ``--set`` changes its config's fields) and its
peer, the demo's ``proposed:follow`` regressor (W/follow), both with ``--seeds`` seeds on the demo
corpus (``gesture_jax.demo.DEMO_CORPUS`` with ``--voices``, written into W/corpus), and the FGD
feature extractor of the training motion (W/fgd). Every held-out file gets ``--samples`` samples per
seed at each step count (1, 2, 4, 8), and as many true re-draws of the same utterance
(``synthetic.redraws``: what a perfect sampler produces). Per sample, then mean over samples, then
mean ± std over seeds:

- APE, acceleration and jerk (cm per frame, frame², frame³), beside the truth's;
- Hellinger distances of the speed and acceleration histograms (all joints, hands; the paper's
  bins) and FGD (the evaluate command's extractor), each against the truth;
- the diversity ratio (``metrics.diversity_ratio``: upper body; hands in the 1-4 Hz band);
- following the speech: beat-band (1-4 Hz) r of the hands and hand-speed r with the truth, on
  the file's own speech and on another file's (the swapped-speech control of ``evaluate``);
- sampling speed × real time per sample (after compilation; all test files one after another;
  the samples of all seeds and K in one call).

Reference rows: the ``follow`` regressor, a true re-draw (swapped: another file's re-draw), the
static mean pose. Writes RESULTS/sampled_demo.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import numpy as np
from follows_ablation import real_take, speed_and_loudness  # experiments/ is sys.path[0]

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import demo, evaluate_sampled, generate, metrics, motion, synthetic, train
from gesture_jax import fgd as fgd_lib
from gesture_jax.fileio import write_json, write_text
from gesture_jax.framerate import FPS
from gesture_jax.metrics_following import derangement, fit_length
from gesture_jax.run import load_trained
from gesture_jax.workdir import Workdir

STEPS = (1, 2, 4, 8)
REAL_KEY = "real_speech_r"  # hand speed vs loudness on the ZEGGS take (../shared), per sample


def _real_speech_r(predictor, generator, take, samples: int | None) -> list[list[float]]:
    """(S, K) Pearson r of the hands' speed with the loudness of the real ZEGGS speech: each
    seed's samples (K = 1 for ``samples=None``, a deterministic run)."""
    signal, sr, _, _ = take
    hands = metrics.joint_groups(generator.run.skeleton.joint_names)["hands"]
    pos = predictor.positions(*generator.features(signal, sr), samples=samples)
    pos = pos if samples is not None else pos[:, None]
    r = lambda p: metrics.pearson(*speed_and_loudness(p, hands, signal, sr))
    return [[r(p) for p in seed] for seed in pos]


def _motion_summary(positions: list[np.ndarray]) -> dict[str, float]:
    return {
        "acceleration": float(np.mean([metrics.acceleration(p) for p in positions])),
        "jerk": float(np.mean([metrics.jerk(p) for p in positions])),
    }


def _mean_std(rows: list[dict]) -> dict:
    return {
        k: [float(np.mean([r[k] for r in rows])), float(np.std([r[k] for r in rows]))]
        for k in rows[0]
    }


def _train(config, root: Path, workdir: Path, seeds: int):
    config.data.root = str(root)
    config.seeds = seeds
    train.fit(config, workdir, progress=False)
    return load_trained(workdir)


def measure(
    workdir: Path, seeds: int, epochs: int | None, samples: int, voices: str, changes: dict
) -> dict:
    corpus = workdir / "corpus"
    corpus_kw = {**demo.DEMO_CORPUS, "voices": voices}
    if not (corpus / "split.json").is_file():
        synthetic.write_corpus(corpus, utterances=demo.DEMO_UTTERANCES, **corpus_kw)
    started = time.time()
    sampled_config = config_lib.get_config("proposed", "sampled")
    if epochs is not None:
        sampled_config.sampling.epochs = epochs
    for key, value in changes.items():
        group, leaf = key.split(".")
        sampled_config[group][leaf] = value
    epochs = int(sampled_config.sampling.epochs)
    run = _train(sampled_config, corpus, workdir / "run", seeds)
    train_wall = time.time() - started
    peer = _train(config_lib.get_config("proposed", "follow"), corpus, workdir / "follow", seeds)
    config = run.config
    dataset = data_lib.load_dataset(config.data, Workdir(workdir / "run").cache)
    test, train_split = dataset.splits["test"], dataset.splits["train"]
    groups = metrics.joint_groups(run.skeleton.joint_names)
    files = test.file_features()
    truths = [motion.positions_from_features(test.motion[s]) for s in test.file_slices()]
    order = derangement(len(truths))
    swap = lambda i: (fit_length(files[order[i]][0], len(truths[i])), files[i][1])
    train_pos = [
        motion.positions_from_features(train_split.motion[s]) for s in train_split.file_slices()
    ]
    try:
        extractor = fgd_lib.FGDExtractor.load(workdir / "fgd")
    except Exception:  # absent: trained once for this corpus
        key = jax.random.PRNGKey(int(config.seed))
        extractor = fgd_lib.train_extractor(train_pos, key, int(config.eval.fgd_steps))
        extractor.save(workdir / "fgd")
    ref = evaluate_sampled.Reference(truths, groups, float(config.eval.histogram_width), extractor)
    redrawn = evaluate_sampled.split_redraws(corpus, config, test.names, truths, samples)
    if redrawn is None:
        raise SystemExit(f"error: {corpus} has no {synthetic.RECIPE} (written before it existed)")
    frames = sum(len(t) for t in truths)
    mean_pose = motion.positions_from_features(train_split.motion).mean(axis=0)
    static = [np.broadcast_to(mean_pose, t.shape) for t in truths]
    follow = generate.Predictor(peer)
    own = [follow.positions(*f) for f in files]
    swapped = [follow.positions(*swap(i)) for i in range(len(files))]
    out = {
        "corpus": corpus_kw,
        "changes": changes,
        "seeds": seeds,
        "flow_epochs": epochs,
        "samples": samples,
        "test_files": len(files),
        "test_frames": frames,
        "train_wall_s": train_wall,
        "truth": _motion_summary(truths),
        "static_mean_pose": ref.score(static, static),
        "redraw": _mean_std(
            [
                ref.score(
                    [r[k] for r in redrawn],
                    [fit_length(redrawn[j][k], len(truths[i])) for i, j in enumerate(order)],
                )
                for k in range(samples)
            ]
        ),
        "follow": _mean_std(
            [ref.score([p[s] for p in own], [p[s] for p in swapped]) for s in range(seeds)]
        ),
        "rows": [],
    }
    take = real_take()
    if take is not None:
        signal, sr, mocap, real_hands = take
        out["real_speech_mocap_r"] = metrics.pearson(
            *speed_and_loudness(mocap, real_hands, signal, sr)
        )
        r = _real_speech_r(follow, generate.Generator(peer), take, None)
        out["follow"][REAL_KEY] = _mean_std([{REAL_KEY: v[0]} for v in r])[REAL_KEY]
    upper, hands = groups["upper_body"], groups["hands"]
    for steps in STEPS:
        predictor = generate.Predictor(run, steps=steps)
        predictor.positions(*files[0], samples=samples)  # compiled outside the timing
        started = time.perf_counter()
        drawn = [predictor.positions(*f, samples=samples) for f in files]  # (S, K, T, J, 3)
        wall = time.perf_counter() - started
        drawn_swapped = [predictor.positions(*swap(i), samples=samples) for i in range(len(files))]
        per_seed = []
        for s in range(seeds):
            scores = [
                ref.score([d[s, k] for d in drawn], [d[s, k] for d in drawn_swapped])
                for k in range(samples)
            ]
            row = {k: float(np.mean([r[k] for r in scores])) for k in scores[0]}  # over samples
            row["diversity_upper"] = float(
                np.mean([metrics.diversity_ratio(d[s], r, upper) for d, r in zip(drawn, redrawn)])
            )
            row["diversity_hands_1_4hz"] = float(
                np.mean(
                    [
                        metrics.diversity_ratio(d[s], r, hands, float(FPS), (1.0, 4.0))
                        for d, r in zip(drawn, redrawn)
                    ]
                )
            )
            per_seed.append(row)
        if take is not None:
            r = _real_speech_r(predictor, generate.Generator(run), take, samples)
            for row, seed_r in zip(per_seed, r):
                row[REAL_KEY] = float(np.mean(seed_r))
                row[REAL_KEY + "_min"] = float(np.min(seed_r))
        summary = {"steps": steps, "x_real_time": (frames / FPS) / (wall / (seeds * samples))}
        summary |= _mean_std(per_seed)
        summary["per_seed"] = per_seed
        out["rows"].append(summary)
        print(json.dumps({k: v for k, v in summary.items() if k != "per_seed"}), flush=True)
    return out


def _changes(out: dict) -> str:
    return "".join(f", {k} = {json.dumps(v)}" for k, v in out.get("changes", {}).items())


def markdown(out: dict) -> str:
    pm = lambda v: f"{v[0]:.2f} ± {v[1]:.2f}"
    one = lambda v: f"{v:.2f}"
    cell = lambda row, key: pm(row[key]) if isinstance(row[key], list) else one(row[key])
    quality = ("ape", "acceleration", "jerk") + tuple(
        f"hellinger_{kind}_{g}"
        for kind in ("speed", "acceleration")
        for g in evaluate_sampled.HISTOGRAM_GROUPS
    )
    following = ("beat_r", "beat_r_swapped", "hand_speed_r", "hand_speed_r_swapped")
    t = out["truth"]
    refs = [
        ("the `follow` regressor", out["follow"]),
        ("a true re-draw", out["redraw"]),
        ("static mean pose", out["static_mean_pose"]),
    ]
    lines = [
        f"Sampled model (`proposed:sampled`{_changes(out)}, {out['seeds']} seeds, "
        f"{out['flow_epochs']} flow epochs, best by dev loss) against the demo's `follow` "
        f"regressor ({out['seeds']} seeds) "
        f"on the demo corpus's {out['test_files']} held-out files, {out['samples']} samples per "
        "file and seed; per sample, then mean over samples, then mean ± std over seeds. "
        "Hellinger: speed / acceleration histograms against the truth's (all joints, hands). "
        "Diversity: the samples' mean pairwise distance over that of as many true re-draws "
        "(1 = the truth's variety, 0 = deterministic).",
        "",
        "| steps | APE (cm) | acceleration | jerk | H speed all | H speed hands | H accel all "
        "| H accel hands | FGD | diversity, upper body | diversity, hands 1-4 Hz "
        "| × real time per sample |",
        "|---|" + "---|" * 11,
    ]
    for r in out["rows"]:
        cells = [cell(r, k) for k in quality + ("fgd", "diversity_upper", "diversity_hands_1_4hz")]
        lines.append(f"| {r['steps']} | " + " | ".join(cells) + f" | {r['x_real_time']:.0f} |")
    for name, row in refs:
        cells = [cell(row, k) for k in quality + ("fgd",)]
        ones = "1 | 1" if "re-draw" in name else "0 | 0"  # diversity: by definition
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {ones} | - |")
    lines.append(
        f"| truth | - | {t['acceleration']:.2f} | {t['jerk']:.2f} | 0 | 0 | 0 | 0 | 0 | - | - | - |"
    )
    lines += [
        "",
        "Following the speech (per sample; swapped: the same model on another held-out file's "
        "speech, scored against this file's truth):",
        "",
        "| steps | beat-band r | swapped | hand-speed r | swapped |",
        "|---|---|---|---|---|",
    ]
    for r in out["rows"]:
        lines.append(f"| {r['steps']} | " + " | ".join(cell(r, k) for k in following) + " |")
    for name, row in refs:
        lines.append(f"| {name} | " + " | ".join(cell(row, k) for k in following) + " |")
    if "real_speech_mocap_r" in out:
        lines += [
            "",
            "On real speech (the ZEGGS take in ../shared/data/real): hand speed vs loudness r, "
            "20 fps, lag 0; per sample, mean over samples (and the lowest sample), mean ± std "
            "over seeds:",
            "",
            "| steps | r | lowest sample's r |",
            "|---|---|---|",
        ]
        for r in out["rows"]:
            lines.append(f"| {r['steps']} | {pm(r[REAL_KEY])} | {pm(r[REAL_KEY + '_min'])} |")
        lines += [
            f"| the `follow` regressor | {pm(out['follow'][REAL_KEY])} | - |",
            f"| the take's motion capture | {out['real_speech_mocap_r']:.2f} | - |",
        ]
    lines += [
        "",
        f"train.fit of the sampled run in this call: {out['train_wall_s']:.0f} s wall (DAE + "
        f"flow, {out['seeds']} seeds; only loading when W/run was trained before). Speed: all "
        "test files one after another, after compilation, on the machine that ran it.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--results", required=True, type=Path)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--epochs", type=int, default=None, help="flow epochs (default the variant's)"
    )
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument(
        "--voices",
        default=demo.DEMO_CORPUS.get("voices", "narrow"),
        help="the corpus's synthetic.write_corpus voices (default: the demo's)",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help="change a field of the sampled config (VALUE as JSON), e.g. sampling.chunk=8",
    )
    args = parser.parse_args(argv)
    changes = {k: json.loads(v) for k, _, v in (c.partition("=") for c in args.set)}
    out = measure(
        args.workdir.absolute(), args.seeds, args.epochs, args.samples, args.voices, changes
    )
    write_json(args.results / "sampled_demo.json", out)
    write_text(args.results / "sampled_demo.md", markdown(out))
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
