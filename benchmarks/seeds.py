"""Seeds: N seeds in one compiled call (the runner's default strategy) vs N single-seed runs.

The two configurations alternate in one worker process (throughput ratio, medians); the one-call
configuration also runs alone in a fresh process for its peak RSS (``VmHWM``). Full mode adds the
diagnosis: plain ``vmap`` of all seeds, sequential and the default at a smaller batch, and XLA's
compiled buffer sizes of plain ``vmap`` and of the default at full size.
"""

from __future__ import annotations

import jax

from benchmarks.common import Worker, median, peak_rss_gb
from benchmarks.training import JaxSpeechTrainer, random_speech_data, speech_config
from gesture_jax import stages


def seed_worker(spec: dict) -> dict:
    """Seed configurations ``spec["modes"]``, alternated ``spec["reps"]`` times, in one process.

    Modes: "sequential" (one single-seed runner, the seeds one after another, one call each),
    "together:G" (all seeds in one call of ``make_runner(stage, seed_group=G)``), "memory:G"
    (compile only; XLA's buffer sizes for that runner). Every timed unit trains every seed
    ``spec["epochs"]`` epochs.
    """
    size = spec["size"]
    seeds, epochs = spec["seeds"], spec["epochs"]
    n = size["batch"] * size["steps"]
    config = speech_config(size, seeds)
    keys = stages.seed_keys(config)
    data = random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
    out = {"seeds": seeds, "batch": size["batch"], "modes": {}}
    timed = {}
    for mode in spec["modes"]:
        kind, _, group = mode.partition(":")
        group = int(group) if group.isdigit() else group
        if kind == "memory":  # compile only: the runner's buffers at this size
            stage = stages.speech_stage(config, size["out_dim"], n, 1, per_seed_targets=True)
            init, train_epochs = stages.make_runner(stage, seed_group=group)
            states = jax.eval_shape(init, keys, data)
            mem = (
                train_epochs.lower(states, data, jax.ShapeDtypeStruct((), "int32"))
                .compile()
                .memory_analysis()
            )
            out["modes"][mode] = {
                "temp_gb": getattr(mem, "temp_size_in_bytes", 0) / 1e9,
                "argument_gb": getattr(mem, "argument_size_in_bytes", 0) / 1e9,
            }
        elif kind == "sequential":
            one = {k: (v[:1] if k in ("targets", "dev_targets") else v) for k, v in data.items()}
            trainer = JaxSpeechTrainer(size, 1, keys=keys[:1], data=one)

            def run_sequential(trainer=trainer, one=one):
                total = 0.0
                for k in range(seeds):
                    trainer.data = {
                        **one,
                        "targets": data["targets"][k : k + 1],
                        "dev_targets": data["dev_targets"][k : k + 1],
                    }
                    trainer.states = jax.block_until_ready(
                        trainer.init(keys[k : k + 1], trainer.data)
                    )
                    total += trainer.epoch(epochs)
                return total

            timed[mode] = (run_sequential, trainer.compile_s)
        else:
            trainer = JaxSpeechTrainer(size, seeds, seed_group=group, keys=keys, data=data)
            timed[mode] = (lambda trainer=trainer: trainer.epoch(epochs), trainer.compile_s)
    times = {mode: [] for mode in timed}
    for _ in range(spec["reps"]):
        for mode, (fn, _) in timed.items():
            times[mode].append(fn())
    for mode, (_, compile_s) in timed.items():
        out["modes"][mode] = {
            "samples_per_s": seeds * epochs * n / median(times[mode]),
            "seconds": times[mode],
            "compile_s": compile_s,
        }
    out["peak_rss_gb"] = peak_rss_gb()
    return out


def seed_specs(size: dict) -> dict:
    """The worker specs of the seed section at ``size`` (full mode adds the diagnosis)."""

    def spec(modes, reps, batch=None, seeds=None):
        return {
            "kind": "seeds",
            "modes": modes,
            "reps": reps,
            "size": dict(size, batch=batch or size["batch"]),
            "seeds": seeds or size["seeds"],
            "epochs": size["seed_epochs"],
        }

    specs = {"compare": spec(["sequential", "together:auto"], size["seed_reps"])}
    if size.get("diag_batch"):
        specs.update(
            rss=spec(["together:auto"], 1),
            compare_small=spec(
                ["sequential", "together:all", "together:auto"],
                size["seed_reps"],
                size["diag_batch"],
                size["diag_seeds"],
            ),
            memory=spec(["memory:all", "memory:auto"], 0),
        )
    return specs


def bench_seeds(size: dict, in_process: bool = False) -> dict:
    """Seeds in one call vs one after another. ``in_process`` (the quick smoke run) runs the
    comparison here, saving a process start-up; its RSS is then this process's."""
    r = {
        name: (seed_worker(spec) if in_process else Worker(spec).result())
        for name, spec in seed_specs(size).items()
    }
    modes = r["compare"]["modes"]
    sequential, together = modes["sequential"], modes["together:auto"]
    rss = r["rss"]["peak_rss_gb"] if "rss" in r else r["compare"]["peak_rss_gb"]
    out = {
        "vmap_ratio": together["samples_per_s"] / sequential["samples_per_s"],
        "vmap_peak_rss_gb": rss,
        "seeds_samples_per_s": together["samples_per_s"],
        "seeds_sequential_samples_per_s": sequential["samples_per_s"],
        "seeds": size["seeds"],
        "seeds_batch": size["batch"],
        "seeds_strategy": f"seed_group={stages.resolve_seed_group('auto')}",
        "seeds_details": r,
    }
    if "compare_small" in r:
        small = r["compare_small"]["modes"]
        out.update(
            vmap_plain_ratio_small=small["together:all"]["samples_per_s"]
            / small["sequential"]["samples_per_s"],
            vmap_auto_ratio_small=small["together:auto"]["samples_per_s"]
            / small["sequential"]["samples_per_s"],
            vmap_plain_temp_gb=r["memory"]["modes"]["memory:all"]["temp_gb"],
            vmap_auto_temp_gb=r["memory"]["modes"]["memory:auto"]["temp_gb"],
        )
    return out
