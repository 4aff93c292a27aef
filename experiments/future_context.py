"""Quality against latency: the demo-sized proposed model trained with fewer future frames.

    python experiments/future_context.py --out runs/future_context [--futures 15 8 4 0]

Each value of ``data.future_context`` trains the ``smoke`` proposed model on the demo corpus
(:data:`gesture_jax.demo.DEMO_CORPUS`, written once into OUT/corpus) in OUT/future_<F>/ and
evaluates it on the held-out split (no FGD, no rigid scoring: quick). The streaming latency of a
setting is its future frames × 50 ms plus the MFCC look-ahead (``StreamingGenerator.latency_s``);
the rigid (.bvh) output adds at least ``rigid.ITERATIONS`` frames (a hello's ``bvh_group`` 1;
the server's default groups add up to ``serve.RIGID_GROUP`` − 1 more). Writes
OUT/future_context.json and OUT/future_context.md (copy them into
experiments/results/future_context/).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from gesture_jax import audio, cli, demo, evaluate, rigid, synthetic, train
from gesture_jax import config as config_lib
from gesture_jax.fileio import write_json, write_text

METRICS = ("ape", "mae", "acceleration", "jerk")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="folder for the corpus, the runs and the tables")
    p.add_argument("--futures", type=int, nargs="+", default=[15, 8, 4, 0])
    p.add_argument("--seeds", type=int, default=demo.DEMO_SEEDS)
    return p


def _follows(report: dict) -> dict:
    """The 'follows the speech' measures (``evaluate``'s ``follows_speech`` section, seed mean):
    upper-body R², beat-band hand correlation and hand-speed correlation on the file's own
    speech, and how much APE rises when another file's speech drives the model."""
    section = report.get("follows_speech")
    if not isinstance(section, dict) or "own" not in section:
        return {}
    own, swapped = section["own"]["mean"], section["swapped"]["mean"]
    return {
        "r2_upper_body": own["r2_upper_body"],
        "corr_beat": own["corr_beat"],
        "hand_speed_corr": own["hand_speed_corr"],
        "ape_swapped_minus_own": swapped["ape"] - own["ape"],
    }


def run(out: Path, futures: list[int], seeds: int) -> dict:
    corpus = out / "corpus"
    if not (corpus / "split.json").is_file():
        synthetic.write_corpus(corpus, utterances=demo.DEMO_UTTERANCES, **demo.DEMO_CORPUS)
    rows = []
    for future in futures:
        work = out / f"future_{future}"
        config = config_lib.get_config("proposed", "smoke")
        config.data.root, config.seeds = str(corpus), seeds
        config.data.future_context = future
        started = time.time()
        train.fit(config, work, progress=False)
        report = evaluate.evaluate(work, fgd=False, rigid_output=False)
        latency_s = future / audio.FPS + 0.01  # MFCC frames look 10 ms ahead
        bvh_frames = rigid.ITERATIONS  # the streamed rigid fit's wait with bvh_group 1
        rows.append(
            {
                "future_context": future,
                "window": int(config.data.context) + 1 + future,
                "latency_ms_positions": round(1000 * latency_s, 1),
                "latency_ms_bvh": round(1000 * (latency_s + bvh_frames / audio.FPS), 1),
                "mean": {k: report["mean"][k] for k in METRICS},
                "std": {k: report["std"][k] for k in METRICS},
                "follows_speech": _follows(report),
                "ground_truth_jerk": report["ground_truth"]["jerk"],
                "seconds": round(time.time() - started, 1),
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    result = {"config": "proposed smoke on the demo corpus", "seeds": seeds, "rows": rows}
    write_json(out / "future_context.json", result)
    write_text(out / "future_context.md", markdown(result) + "\n")
    return result


def markdown(result: dict) -> str:
    follows = sorted({k for r in result["rows"] for k in r["follows_speech"]})
    head = ["future frames", "latency (positions / .bvh)", "APE (cm)", "jerk (cm/frame³)"]
    head += follows
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["rows"]:
        m, s = r["mean"], r["std"]
        cells = [
            str(r["future_context"]),
            f"{r['latency_ms_positions']:.0f} / {r['latency_ms_bvh']:.0f} ms",
            f"{m['ape']:.2f} ± {s['ape']:.2f}",
            f"{m['jerk']:.3f} ± {s['jerk']:.3f}",
        ]
        cells += [
            f"{r['follows_speech'][k]:.3f}" if k in r["follows_speech"] else "—" for k in follows
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return cli.run_reporting_errors(lambda: run(Path(args.out), args.futures, args.seeds))


if __name__ == "__main__":
    sys.exit(main())
