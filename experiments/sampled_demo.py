"""The sampled model on the demo corpus: quality vs Euler steps vs sampling speed, and diversity
against the corpus's true re-draws.

    python experiments/sampled_demo.py --workdir W --results experiments/results/sampled_demo \
        [--seeds 2] [--epochs 40] [--samples 4] [--voices wide]

W holds (or gets: trained here, resuming) the ``proposed:sampled`` run (W/run) on the demo
corpus (``gesture_jax.demo.DEMO_CORPUS`` with ``--voices``, written into W/corpus), with
``--seeds`` seeds and ``--epochs`` flow epochs. For each step count (1, 2, 4, 8) every held-out
file gets ``--samples`` samples per seed; reported per seed then mean ± std over seeds: APE,
acceleration and jerk (cm per frame², per frame³; the truth's beside), the diversity ratio
(``metrics.diversity_ratio``: upper body; hands in the 1-4 Hz band) against as many true
re-draws of the same utterance (``synthetic.redraws``), and sampling speed × real time per
sample (after compilation; all test files one after another; the samples of all seeds and K in
one call). Reference rows: the truth, a true re-draw (the APE floor of a perfect sampler), the
static mean pose. Writes RESULTS/sampled_demo.{md,json}.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import demo, generate, metrics, motion, synthetic, train
from gesture_jax.fileio import write_json, write_text
from gesture_jax.run import load_trained
from gesture_jax.workdir import Workdir

STEPS = (1, 2, 4, 8)


def _motion_summary(positions: list[np.ndarray]) -> dict[str, float]:
    return {
        "acceleration": float(np.mean([metrics.acceleration(p) for p in positions])),
        "jerk": float(np.mean([metrics.jerk(p) for p in positions])),
    }


def measure(workdir: Path, seeds: int, epochs: int, samples: int, voices: str) -> dict:
    corpus = workdir / "corpus"
    corpus_kw = {**demo.DEMO_CORPUS, "voices": voices}
    if not (corpus / "split.json").is_file():
        synthetic.write_corpus(corpus, utterances=demo.DEMO_UTTERANCES, **corpus_kw)
    config = config_lib.get_config("proposed", "sampled")
    config.data.root = str(corpus)
    config.seeds, config.sampling.epochs = seeds, epochs
    started = time.time()
    train.fit(config, workdir / "run", progress=False)
    train_wall = time.time() - started
    run = load_trained(workdir / "run")
    dataset = data_lib.load_dataset(config.data, Workdir(workdir / "run").cache)
    test, train_split = dataset.splits["test"], dataset.splits["train"]
    groups = metrics.joint_groups(run.skeleton.joint_names)
    upper, hands = groups["upper_body"], groups["hands"]
    files = list(zip(test.names, test.file_features()))
    truths = [motion.positions_from_features(test.motion[s]) for s in test.file_slices()]
    redrawn = []
    redraw_kw = {k: corpus_kw[k] for k in ("min_seconds", "max_seconds", "voices")}
    for (name, _), truth in zip(files, truths):
        _, clip, _, clips = synthetic.redraws(
            corpus_kw["seed"], int(name[3:]), samples, **redraw_kw
        )
        pos = [
            motion.positions_from_features(
                motion.clip_features(
                    c,
                    fps=20.0,
                    root_translation=config.data.root_translation,
                    method=config.data.resample,
                )
            )[: len(truth)]
            for c in [clip, *clips]
        ]
        if not np.allclose(pos[0], truth, atol=1e-3):  # %.6f BVH text; else not the same file
            raise SystemExit(
                f"error: {name}: the re-made utterance differs from the corpus file by "
                f"{np.abs(pos[0] - truth).max():.3g} cm"
            )
        redrawn.append(np.stack(pos[1:]))
    frames = sum(len(t) for t in truths)
    mean_pose = motion.positions_from_features(train_split.motion).mean(axis=0)
    out = {
        "corpus": corpus_kw,
        "seeds": seeds,
        "flow_epochs": epochs,
        "samples": samples,
        "test_files": len(files),
        "test_frames": frames,
        "train_wall_s": train_wall,
        "truth": _motion_summary(truths),
        "redraw": {
            "ape": float(
                np.mean([metrics.ape(t, r) for t, rd in zip(truths, redrawn) for r in rd])
            ),
            **_motion_summary([rd[0] for rd in redrawn]),
        },
        "static_mean_pose_ape": float(
            np.mean([metrics.ape(t, np.broadcast_to(mean_pose, t.shape)) for t in truths])
        ),
        "rows": [],
    }
    for steps in STEPS:
        predictor = generate.Predictor(run, steps=steps)
        predictor.positions(*files[0][1], samples=samples)  # compiled outside the timing
        started = time.perf_counter()
        drawn = [predictor.positions(*f, samples=samples) for _, f in files]  # (S, K, T, J, 3)
        wall = time.perf_counter() - started
        per_seed = []
        for s in range(seeds):
            flat = [d[s, k] for d in drawn for k in range(samples)]
            gts = [t for t in truths for _ in range(samples)]
            row = _motion_summary(flat)
            row["ape"] = float(np.mean([metrics.ape(t, q) for t, q in zip(gts, flat)]))
            row["diversity_upper"] = float(
                np.mean([metrics.diversity_ratio(d[s], r, upper) for d, r in zip(drawn, redrawn)])
            )
            row["diversity_hands_1_4hz"] = float(
                np.mean(
                    [
                        metrics.diversity_ratio(d[s], r, hands, 20.0, (1.0, 4.0))
                        for d, r in zip(drawn, redrawn)
                    ]
                )
            )
            per_seed.append(row)
        summary = {"steps": steps, "x_real_time": (frames / 20.0) / (wall / (seeds * samples))}
        for key in per_seed[0]:
            values = [r[key] for r in per_seed]
            summary[key] = [float(np.mean(values)), float(np.std(values))]
        summary["per_seed"] = per_seed
        out["rows"].append(summary)
        print(json.dumps({k: v for k, v in summary.items() if k != "per_seed"}), flush=True)
    return out


def markdown(out: dict) -> str:
    pm = lambda v: f"{v[0]:.2f} ± {v[1]:.2f}"
    lines = [
        f"Sampled model (`proposed:sampled`, {out['seeds']} seeds, {out['flow_epochs']} flow "
        f"epochs) on the demo corpus's {out['test_files']} held-out files, {out['samples']} "
        "samples per file and seed; mean ± std over seeds. Diversity: the samples' mean pairwise "
        "distance over that of as many true re-draws (1 = the truth's variety, 0 = deterministic).",
        "",
        "| steps | APE (cm) | acceleration | jerk | diversity, upper body | diversity, hands "
        "1-4 Hz | × real time per sample |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in out["rows"]:
        lines.append(
            f"| {r['steps']} | {pm(r['ape'])} | {pm(r['acceleration'])} | {pm(r['jerk'])} | "
            f"{pm(r['diversity_upper'])} | {pm(r['diversity_hands_1_4hz'])} | "
            f"{r['x_real_time']:.0f} |"
        )
    t, rd = out["truth"], out["redraw"]
    lines += [
        f"| truth | - | {t['acceleration']:.2f} | {t['jerk']:.2f} | - | - | - |",
        f"| a true re-draw | {rd['ape']:.2f} | {rd['acceleration']:.2f} | {rd['jerk']:.2f} "
        "| 1 | 1 | - |",
        f"| static mean pose | {out['static_mean_pose_ape']:.2f} | 0 | 0 | 0 | 0 | - |",
        "",
        f"train.fit in this call: {out['train_wall_s']:.0f} s wall (DAE + flow, "
        f"{out['seeds']} seeds; only loading when W/run was trained before). Speed: all test "
        "files one after another, after compilation, on the machine that ran it.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=Path)
    parser.add_argument("--results", required=True, type=Path)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--samples", type=int, default=4)
    parser.add_argument(
        "--voices",
        default=demo.DEMO_CORPUS.get("voices", "narrow"),
        help="the corpus's synthetic.write_corpus voices (default: the demo's)",
    )
    args = parser.parse_args(argv)
    out = measure(args.workdir.absolute(), args.seeds, args.epochs, args.samples, args.voices)
    write_json(args.results / "sampled_demo.json", out)
    write_text(args.results / "sampled_demo.md", markdown(out))
    print(markdown(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
