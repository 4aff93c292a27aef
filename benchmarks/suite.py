"""The whole benchmark run: sizes, sections, targets, and the one JSON object it writes."""

from __future__ import annotations

import json
import sys
import time

from benchmarks import features, inference, runs_batching, seeds, training
from benchmarks.common import RESULT_PREFIX, load_avg, machine
from gesture_jax.fileio import write_json

FULL = dict(
    batch=2048,
    run_length=64,
    steps=2,
    hidden=256,
    out_dim=325,
    feature_dim=26,
    reps=3,
    seeds=5,
    seed_epochs=1,
    seed_reps=2,
    diag_batch=512,
    diag_seeds=3,
    speech_s=60.0,
    feature_s=60.0,
    corpus_minutes=171.0,
    corpus_seconds=(6.0, 14.0),
    matmul=3072,
    matmul_reps=5,
    inference_reps=3,
    code_size=325,
    stream_chunks_ms=(10, 100, 500),
    quality_seeds=3,
    quality_run_lengths=(16, 4),
    quality_quick=False,
)
QUICK = dict(
    batch=16,
    run_length=8,
    steps=2,
    hidden=16,
    out_dim=12,
    feature_dim=26,
    reps=1,
    seeds=2,
    seed_epochs=1,
    seed_reps=1,
    diag_batch=None,
    diag_seeds=None,
    speech_s=3.0,
    feature_s=3.0,
    corpus_minutes=0.1,
    corpus_seconds=(2.0, 3.0),
    matmul=256,
    matmul_reps=3,
    inference_reps=1,
    code_size=8,
    stream_chunks_ms=(100,),
    quality_seeds=2,
    quality_run_lengths=(4,),
    quality_quick=True,
)

SECTIONS = {
    "train": training.bench_train,
    "batching": runs_batching.bench_quality,
    "seeds": seeds.bench_seeds,
    "inference": inference.bench_inference,
    "sharing": inference.bench_sharing,
    "streaming": inference.bench_streaming,
    "features": features.bench_features,
    "corpus": features.bench_corpus,
}

REQUIRED = (
    "train_samples_per_s",
    "stock_torch_train_samples_per_s",
    "keras_maths_torch_train_samples_per_s",
    "train_ratio_vs_stock_torch",
    "train_ratio_vs_keras_maths_torch",
    "runs_train_samples_per_s",
    "runs_speedup",
    "train_ratio_runs_vs_stock_torch",
    "vmap_ratio",
    "vmap_peak_rss_gb",
    "inference_speed_x_realtime_mfcc",
    "inference_speed_x_realtime_pros",
    "sharing_speedup",
    "sharing_max_abs_diff",
    "flops_fraction",
)
TARGETS = {
    "train_ratio_vs_stock_torch": (">=", 1.3),
    "runs_speedup": (">=", 2.0),
    "train_ratio_runs_vs_stock_torch": (">=", 2.0),
    "vmap_ratio": (">=", 1.0),
    "vmap_peak_rss_gb": ("<=", 8.0),
    "inference_speed_x_realtime_mfcc": (">=", 100.0),
    "inference_speed_x_realtime_pros": (">=", 50.0),
    "sharing_speedup": (">=", 2.4),
    "sharing_max_abs_diff": ("<=", 1e-5),
    "flops_fraction": (">=", 0.7),
}


def run_all(
    quick: bool = False, only: list[str] | None = None, sizes: dict | None = None, log=print
) -> dict:
    """The sections ``only`` (default: all) at QUICK or FULL sizes updated with ``sizes``;
    returns the JSON-ready dict (``targets_met``)."""
    size = {**(QUICK if quick else FULL), **(sizes or {})}
    t_start = time.perf_counter()
    result = {"mode": "quick" if quick else "full", "machine": machine(), "sizes": size}
    for name in only or SECTIONS:
        t0 = time.perf_counter()
        log(f"bench: {name} ...")
        if name == "seeds":  # the quick run compares the seeds in this process
            result.update(seeds.bench_seeds(size, in_process=quick))
        else:
            result.update(SECTIONS[name](size))
        log(f"bench: {name} done in {time.perf_counter() - t0:.1f} s")
    result["machine"]["load_avg_end"] = load_avg()
    result["bench_wall_s"] = time.perf_counter() - t_start
    met = {}
    for key, (op, target) in TARGETS.items():
        value = result.get(key)
        met[key] = (
            None if value is None else bool(value >= target if op == ">=" else value <= target)
        )
    result["targets"] = {k: f"{op} {t:g}" for k, (op, t) in TARGETS.items()}
    result["targets_met"] = met
    return result


def main(
    quick: bool = False,
    out: str | None = None,
    only: list[str] | None = None,
    sizes: dict | None = None,
) -> dict:
    """Run the benchmarks, print one JSON object on stdout and write it to ``out`` (atomically)."""
    log = lambda msg: print(msg, file=sys.stderr, flush=True)
    result = run_all(quick, only, sizes, log=log)
    text = json.dumps(result, indent=2, default=float)
    print(text, flush=True)
    if out:
        write_json(out, json.loads(text))
    return result


def worker_main(spec_json: str) -> None:
    """One worker process's configuration (see :class:`benchmarks.common.Worker`)."""
    spec = json.loads(spec_json)
    fn = {
        "seeds": seeds.seed_worker,
        "corpus": features.corpus_worker,
        "epochs": training.epoch_worker,
    }[spec["kind"]]
    print(RESULT_PREFIX + json.dumps(fn(spec), default=float), flush=True)
