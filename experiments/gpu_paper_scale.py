"""The paper-scale experiment on a GPU: ≈ 206,000 frames, DAE + SpeechE, 5 seeds, paper epochs.

    python experiments/gpu_paper_scale.py [--out OUT.json] [--frames 206000] [--seeds 5]
                                          [--synthetic] [--dae-epochs 20] [--speech-epochs 120]

Trains both stages exactly as ``gesture-jax train`` does (``stages.dae_stage`` /
``stages.speech_stage`` through ``train.train_stage``: all seeds in one compiled program per chunk
of epochs, split over the devices when there are several) and reports the wall time of each stage,
compilation included, as JSON on stdout (and in ``--out``). The data are random arrays of the
paper's size (26 MFCC per frame, the synthetic skeleton's positions + velocities, 10 % as much
development data), or with ``--synthetic`` a synthetic corpus of the same length written and
prepared first (CPU minutes; its preparation time is reported too).

It needs a GPU that JAX sees; without one it says so and exits 0 (the CPU numbers are in
``python -m benchmarks``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def _gpu_devices():
    import jax

    try:
        return [d for d in jax.devices() if d.platform in ("gpu", "cuda", "rocm")]
    except RuntimeError:
        return []


def _random_data(frames: int, dev_frames: int, feature_dim: int, motion_dim: int, seed: int = 0):
    """Train and dev splits of the paper's size (smooth random motion, noisy features), one file
    each."""
    from gesture_jax import data as data_lib

    rng = np.random.default_rng(seed)

    def split(n):
        t = np.arange(n)[:, None] / 20.0
        phases = rng.uniform(0, 2 * np.pi, (1, motion_dim))
        freqs = rng.uniform(0.2, 2.0, (1, motion_dim))
        moves = np.sin(2 * np.pi * freqs * t + phases) + 0.1 * rng.standard_normal((n, motion_dim))
        item = {
            "speech": rng.standard_normal((n, feature_dim)).astype(np.float32),
            "silence": np.zeros((feature_dim,), np.float32),
            "motion": moves.astype(np.float32),
        }
        return data_lib.build_windowed_set(["random"], [item], context=30)

    return split(frames), split(dev_frames)


def _synthetic_data(frames: int, config, workdir: Path):
    """Write and prepare a synthetic corpus of about ``frames`` 20 fps frames (train + dev)."""
    from gesture_jax import data as data_lib
    from gesture_jax import synthetic

    utterances = int(math.ceil(frames / 20 / 10.0 / 0.8))  # 10 s mean, 80 % train
    t0 = time.perf_counter()
    root = synthetic.write_corpus(workdir / "corpus", utterances=utterances, seed=0)
    config.data.root, config.data.workers = str(root), 8
    dataset = data_lib.load_dataset(config.data, None)
    prep = time.perf_counter() - t0
    return (dataset.splits["train"], dataset.splits["dev"]), prep


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=None, help="also write the JSON report here")
    parser.add_argument("--frames", type=int, default=206_000, help="training frames (20 fps)")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--dae-epochs", type=int, default=None, help="default: the paper's 20")
    parser.add_argument("--speech-epochs", type=int, default=None, help="default: the paper's 120")
    parser.add_argument(
        "--synthetic", action="store_true", help="train on a synthetic corpus of that size"
    )
    parser.add_argument(
        "--cpu-smoke", action="store_true", help=argparse.SUPPRESS
    )  # tests: run on CPU
    args = parser.parse_args(argv)

    gpus = _gpu_devices()
    if not gpus and args.cpu_smoke:
        import jax

        gpus = jax.devices()
    if not gpus:
        import jax

        print(
            f"gpu_paper_scale: no GPU visible to JAX (backend: {jax.default_backend()}, devices: "
            f"{[str(d) for d in jax.devices()]}); run this on a GPU machine with a CUDA jaxlib. "
            "CPU measurements: python -m benchmarks."
        )
        return 0

    import jax

    from gesture_jax import config as config_lib
    from gesture_jax import kinematics, motion, sharding, stages, synthetic, train

    config = config_lib.get_config("proposed", "mfcc")
    config.seeds = args.seeds
    if args.dae_epochs:
        config.dae.epochs = args.dae_epochs
    if args.speech_epochs:
        config.speech.epochs = args.speech_epochs
    feature_dim = 26
    motion_dim = 6 * kinematics.positions(synthetic.skeleton()).shape[1]
    mesh = sharding.seed_mesh(args.seeds)
    report = {
        "device": str(gpus[0]),
        "device_kind": gpus[0].device_kind,
        "devices": len(gpus),
        "seed_mesh_devices": 1 if mesh is None else int(mesh.devices.size),
        "jax": jax.__version__,
        "seeds": args.seeds,
        "dae_epochs": config.dae.epochs,
        "speech_epochs": config.speech.epochs,
        "speech_batch": config.speech.batch_size,
        "dae_batch": config.dae.batch_size,
        "seed_group": str(stages.resolve_seed_group("auto")),
        "data": "synthetic corpus" if args.synthetic else "random arrays",
    }
    with tempfile.TemporaryDirectory(prefix="gesture-jax-gpu-") as tmp:
        if args.synthetic:
            (tr, dv), prep = _synthetic_data(args.frames, config, Path(tmp))
            report["corpus_prepare_s"] = prep
        else:
            tr, dv = _random_data(args.frames, max(1, args.frames // 10), feature_dim, motion_dim)
        n, nd = tr.num_frames, dv.num_frames
        report.update(train_frames=n, dev_frames=nd)
        keys = stages.seed_keys(config)

        norm = motion.NormStats.fit(tr.motion)
        train_norm = norm.normalize(tr.motion).astype(np.float32)
        dev_norm = norm.normalize(dv.motion).astype(np.float32)
        t0 = time.perf_counter()
        dae = train.train_stage(
            stages.dae_stage(config, n, nd),
            stages.dae_data(train_norm, dev_norm, norm, config.dae),
            keys,
            config.checkpoint_every,
            None,
            progress=True,
        )
        jax.block_until_ready(dae)
        report["dae_wall_s"] = time.perf_counter() - t0
        report["dae_steps"] = config.dae.epochs * (n // min(config.dae.batch_size, n))

        t0 = time.perf_counter()
        dae_vars = {"params": dae.best_params}
        targets = stages.dae_codes(config, dae_vars, train_norm)
        dev_targets = stages.dae_codes(config, dae_vars, dev_norm)
        speech_data = stages.speech_data(tr, targets, dv, dev_targets)
        jax.block_until_ready(speech_data)
        report["encode_codes_s"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        stage = stages.speech_stage(config, config.dae.code_size, n, nd, True)
        speech = train.train_stage(
            stage, speech_data, keys, config.checkpoint_every, None, progress=True
        )
        jax.block_until_ready(speech)
        report["speech_wall_s"] = time.perf_counter() - t0
        batch = min(config.speech.batch_size, n)
        report["speech_steps"] = config.speech.epochs * (n // batch)
        report["speech_samples_per_s"] = (
            args.seeds * report["speech_steps"] * batch / report["speech_wall_s"]
        )
        report["total_wall_s"] = (
            report["dae_wall_s"] + report["encode_codes_s"] + report["speech_wall_s"]
        )
        report["final_loss"] = {
            "dae_dev": np.asarray(dae.best_dev).tolist(),
            "speech_dev": np.asarray(speech.best_dev).tolist(),
        }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        from gesture_jax.fileio import write_json

        write_json(args.out, report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
