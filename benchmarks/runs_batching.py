"""Runs batching (``speech.batching = "runs"``) against i.i.d. windows: training speed at paper
size, and the test quality of both models over seeds.

    python -m benchmarks.runs_batching --out experiments/results/runs-batching-cpu.json [--quick]

Speed: the speech stage's epochs at paper size (batch 2048 = 32 runs × 64 windows, 61 × 26 MFCC →
325, hidden 256, BN, dropout, Adam) on random features with both batchings, and the same epoch in
stock PyTorch (``torch.nn.GRU``, :mod:`benchmarks.torch_peers`), each in a process of its own,
alternated, medians. Quality: ``train.fit`` + ``evaluate.evaluate`` of the proposed model
and the baseline (``smoke`` config, batch 128) with i.i.d. windows and with runs of each
``--quality-run-lengths`` on one synthetic corpus; a difference of the means is "within the seed
spread" when it is at most the larger of the two seed stds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import jax

from benchmarks.common import load_avg
from benchmarks.training import alternate, torch_peer_names
from gesture_jax import config as config_lib
from gesture_jax import demo, evaluate, synthetic, train
from gesture_jax.fileio import write_json

PAPER = dict(batch=2048, run_length=64, hidden=256, feature_dim=26, out_dim=325)
QUICK = dict(batch=64, run_length=8, hidden=16, feature_dim=26, out_dim=8)
METRICS = ("ape", "jerk")


def speed(size: dict, reps: int) -> dict:
    """Samples/s of the speech stage's epochs (``size["steps"]`` batches and one validation batch)
    with both batchings and of stock PyTorch's (the ``[bench]`` extra; left out without it),
    each in a process of its own, alternated, medians of ``reps``; and the median of each rep's
    ratio (its epochs ran back to back, under about the same load of the shared machine)."""
    sides = {b: b for b in config_lib.BATCHINGS}
    if "stock_torch" in torch_peer_names():
        sides["stock_torch"] = "stock_torch"
    times, _, ready = alternate(size, sides, reps)
    n = size["batch"] * size["steps"]
    sps = {name: n / statistics.median(t) for name, t in times.items()}
    paired = lambda a, b: statistics.median(x / y for x, y in zip(times[b], times[a]))
    out = {
        "size": {**size, "runs_per_batch": size["batch"] // size["run_length"]},
        "epoch_s": times,
        "compile_s": {b: ready[b]["compile_s"] for b in config_lib.BATCHINGS},
        "samples_per_s": sps,
        "runs_speedup": sps["runs"] / sps["windows"],
        "runs_speedup_paired": paired("runs", "windows"),
    }
    if "stock_torch" in sps:
        out["runs_vs_stock_torch"] = sps["runs"] / sps["stock_torch"]
        out["runs_vs_stock_torch_paired"] = paired("runs", "stock_torch")
        out["windows_vs_stock_torch"] = sps["windows"] / sps["stock_torch"]
    return out


def _train_and_evaluate(config, work: Path) -> dict:
    t0 = time.perf_counter()
    train.fit(config, work, progress=False)
    metrics = evaluate.evaluate(work, fgd=False, beats=False)
    return {
        "per_seed": {m: [s[m] for s in metrics["per_seed"]] for m in METRICS},
        "mean": {m: metrics["mean"][m] for m in METRICS},
        "std": {m: metrics["std"][m] for m in METRICS},
        "train_eval_s": time.perf_counter() - t0,
    }


def quality(out: Path, seeds: int, run_lengths: list[int], quick: bool) -> dict:
    """Test APE and jerk (mean ± std over seeds) of both models with i.i.d. windows and with runs
    of each of ``run_lengths``; work directories under ``out`` (finished ones are reused)."""
    corpus, utterances = out / "corpus", 12 if quick else 30
    if not (corpus / "split.json").is_file():
        synthetic.write_corpus(corpus, utterances=utterances, **demo.DEMO_CORPUS)
    report = {}
    for model in config_lib.MODELS:
        config = config_lib.get_config(model, "smoke")
        config.data.root = str(corpus)
        config.seeds = seeds
        if quick:
            config.dae.epochs, config.speech.epochs = 2, 3
        windows = _train_and_evaluate(config, out / f"{model}-windows")
        report[model] = {"windows": windows}
        for k in run_lengths:
            runs_config = config.copy_and_resolve_references()
            runs_config.speech.batching, runs_config.speech.run_length = "runs", k
            runs = _train_and_evaluate(runs_config, out / f"{model}-runs-k{k}")
            diff = {m: runs["mean"][m] - windows["mean"][m] for m in METRICS}
            spread = {m: max(runs["std"][m], windows["std"][m]) for m in METRICS}
            report[model][f"runs_k{k}"] = {
                **runs,
                "runs_per_batch": config.speech.batch_size // k,
                "runs_minus_windows": diff,
                "within_seed_spread": {m: abs(diff[m]) <= spread[m] for m in METRICS},
            }
    return {
        "config": "smoke" + (" (quick: 2 DAE + 3 speech epochs)" if quick else ""),
        "seeds": seeds,
        "corpus": f"synthetic, {utterances} utterances of 3-5 s, 80/10/20 split by file, seed 0",
        "within_seed_spread_means": "|runs mean - windows mean| <= the larger seed std",
        "models": report,
    }


def bench_quality(size: dict) -> dict:
    """:func:`quality` at the benchmark run's sizes, in a temporary directory (the suite's
    "batching" section)."""
    with tempfile.TemporaryDirectory(prefix="gesture-jax-batching-") as work:
        report = quality(
            Path(work),
            size["quality_seeds"],
            list(size["quality_run_lengths"]),
            size["quality_quick"],
        )
    return {"batching_quality": report}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="JSON file to write")
    parser.add_argument(
        "--workdir",
        default=str(Path(tempfile.gettempdir()) / "gesture-jax-runs-batching"),
        help="work directories of the quality runs (reused when finished)",
    )
    parser.add_argument("--quick", action="store_true", help="CI-sized run of the same code")
    parser.add_argument("--steps", type=int, default=2, help="batches per timed epoch")
    parser.add_argument("--reps", type=int, default=4, help="timed epochs per batching")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--quality-run-lengths", type=int, nargs="+", default=[16, 4])
    parser.add_argument(
        "--skip", choices=("speed", "quality"), default=None, help="keep this section of --out"
    )
    args = parser.parse_args(argv)
    out = Path(args.out).absolute()
    # into an existing --out: a skipped section keeps its figures, speed measurements accumulate
    # (the shared machine's load moves them; each records its own)
    result = json.loads(out.read_text()) if out.is_file() else {}
    result["machine"] = {
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
    }
    sections = {
        "speed": lambda: speed(
            {**(QUICK if args.quick else PAPER), "steps": args.steps}, args.reps
        ),
        "quality": lambda: quality(
            Path(args.workdir).absolute(), args.seeds, args.quality_run_lengths, args.quick
        ),
    }
    for name, section in sections.items():
        if name != args.skip:
            load, t0 = load_avg(), time.perf_counter()
            figures = section()
            figures["load_avg_start_end"] = [load, load_avg()]
            figures["wall_s"] = time.perf_counter() - t0
            if name == "speed":
                result["speed"] = result.get("speed", []) + [figures]
            else:
                result[name] = figures
    write_json(out, result)
    print(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()
