"""Features: seconds of audio per second for every feature kind, and a whole corpus prepared.

The corpus (171 minutes, the paper's size; quick: a few seconds) comes from the synthetic
generator and is prepared with ``data.extract_all`` in worker processes, in a process of its own
so that its time and peak memory (the whole process tree) are that preparation's alone.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import TreeMemory, Worker, median, peak_rss_gb
from benchmarks.inference import speech_audio
from gesture_jax import audio, synthetic
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib


def bench_features(size: dict) -> dict:
    """Seconds of audio per second of compute, per feature kind."""
    signal, sr = speech_audio(size["feature_s"], seed=1)
    audio_s = len(signal) / sr
    out = {}
    warm, _ = speech_audio(2.0, seed=2)
    for kind in audio.FEATURE_DIMS:
        audio.features(warm, sr, kind)  # first-call costs (filter banks, FFT plans, imports)
        times = []
        for _ in range(max(1, size["inference_reps"])):
            t0 = time.perf_counter()
            audio.features(signal, sr, kind)
            times.append(time.perf_counter() - t0)
        out[f"feature_speed_{kind}"] = audio_s / median(times)
    return out


def corpus_worker(spec: dict) -> dict:
    """Write a synthetic corpus of about ``minutes``; time its feature extraction with workers."""
    minutes, (lo, hi), workers = spec["minutes"], spec["seconds"], spec["workers"]
    utterances = max(1, int(math.ceil(minutes * 60 / ((lo + hi) / 2))))
    with tempfile.TemporaryDirectory(prefix="gesture-jax-bench-") as tmp:
        t0 = time.perf_counter()
        root = synthetic.write_corpus(
            Path(tmp) / "corpus", utterances=utterances, seed=0, min_seconds=lo, max_seconds=hi
        )
        synth_s = time.perf_counter() - t0
        cfg = config_lib.get_config("proposed", "mfcc").data
        cfg.root, cfg.workers = str(root), workers
        pairs = data_lib.discover(root, "generic")
        with TreeMemory() as memory:
            t0 = time.perf_counter()
            items = data_lib.extract_all([(p, None) for p in pairs], cfg, None, desc="bench corpus")
            prepare_s = time.perf_counter() - t0
        frames = int(sum(len(i["speech"]) for i in items))
        held_gb = (
            sum(a.nbytes for i in items for a in i.values() if isinstance(a, np.ndarray)) / 1e9
        )
    audio_s = frames / audio.FPS
    return {
        "corpus_minutes": audio_s / 60,
        "corpus_frames": frames,
        "corpus_files": len(pairs),
        "corpus_workers": workers,
        "corpus_prepare_s": prepare_s,
        "corpus_synth_s": synth_s,
        "corpus_audio_s_per_s": audio_s / prepare_s,
        "corpus_peak_rss_gb": memory.peak_gb,
        "corpus_workers_peak_rss_gb": memory.workers_peak_gb,
        "corpus_main_peak_rss_gb": peak_rss_gb(),
        "corpus_features_gb": held_gb,
    }


def bench_corpus(size: dict) -> dict:
    """The corpus preparation in its own process (its memory figures are that process tree's)."""
    spec = {
        "kind": "corpus",
        "minutes": size["corpus_minutes"],
        "seconds": list(size["corpus_seconds"]),
        "workers": max(1, min(os.cpu_count() or 1, 8)),
    }
    return Worker(spec).result()
