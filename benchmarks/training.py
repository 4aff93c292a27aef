"""Performance benchmarks: ``gesture-jax bench [--quick] --out FILE.json`` → one JSON object.

Every figure that has a target is a ratio of two things run side by side on the same machine,
alternated, medians of the repeats: the development machine is a shared 2-core VM whose absolute
speed moves with its load (``machine.load_avg_start`` / ``load_avg_end`` record it).

1. **Training throughput** (``train_*``): samples/s of the paper-size SpeechE training epoch —
   gesture-jax's own speech stage (``train.speech_stage`` + ``train.make_runner``: shuffled
   batches of 2048 windows of 61 × 26 MFCC frames, 325 outputs, hidden 256, BatchNorm, dropout,
   Adam, then one validation batch) against the same network and epoch in PyTorch
   (:mod:`gesture_jax.torch_peer`, same init scheme, ``torch.set_num_threads(cores)``).
2. **Seeds** (``vmap_*``, ``seeds_*``): 5 seeds in one compiled call (the runner's default seed
   strategy) against 5 single-seed runs one after another, alternated in one subprocess; the
   one-call configuration also runs alone in a fresh subprocess for its peak RSS (``VmHWM``).
   Full mode adds the diagnosis: plain ``vmap`` of all seeds, sequential and the default at a
   smaller batch, and the compiled buffer sizes of plain ``vmap`` and of the default at full size.
3. **Inference** (``inference_*``, ``sharing_*``): 60 s of speech → positions through
   ``generate.Generator`` (features included) on a freshly initialised paper-size run, as a
   real-time factor, for MFCC and Praat prosody; and the speech network alone, naive (every
   61-frame window through the whole network) against per-frame sharing
   (``models.encode_sequence``), with the largest output difference. Streaming
   (``streaming_*``): the same 60 s pushed through ``streaming.StreamingGenerator`` in 10, 100 and
   500 ms chunks (prosody: 100 ms): per-push compute, worst-case latency, and the largest
   difference from offline generation.
4. **Features** (``feature_speed_*``): seconds of audio per second for every feature kind; a
   corpus of 171 minutes (the paper's size; quick: a few seconds) from the synthetic generator,
   prepared with ``data.extract_all`` in worker processes: time and peak memory.
5. **Machine limit** (``flops_fraction``): the training epoch's FLOPs (counted analytically:
   every matmul of the forward pass, twice that for the backward pass less the unneeded input
   gradient of the first layer) per second, over the float32 FLOP/s of a large matmul in JAX
   (3072², median), measured between the training epochs of section 1. The ceiling
   (``flops_fraction_matmul_bound``): the same FLOPs over the summed time of the step's matmuls,
   each timed alone at its own shape and layout (``speech_matmuls``) — what the fraction would be
   if BatchNorm, gates, dropout, Adam and the scan cost nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

WINDOW = 61
CONTEXT = 30

FULL = dict(
    batch=2048,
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
)
QUICK = dict(
    batch=16,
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
)


# ----------------------------------------------------------------------------- helpers


def _median(xs) -> float:
    return float(statistics.median(xs))


def _seconds(fn, *args) -> float:
    """Wall time of one ``fn(*args)`` call, waiting for its JAX result."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t0


def _peak_rss_gb() -> float:
    """This process's peak resident set (``VmHWM``) in GB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024 / 1e9
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


class TreeMemory:
    """Samples the resident memory of this process plus all its descendants (``/proc``) in a
    background thread; ``peak_gb`` is the largest sum seen. (``getrusage(RUSAGE_CHILDREN)`` is
    no use for spawned workers: a child's high-water mark starts at its parent's RSS at fork.)"""

    def __init__(self, interval: float = 0.1):
        import threading

        self.interval, self.peak_gb, self.workers_peak_gb = interval, 0.0, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    @staticmethod
    def _tree() -> tuple[float, float]:
        me = os.getpid()
        parents, rss = {}, {}
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            try:
                with open(f"/proc/{entry}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                parents[int(entry)] = int(fields[1])
                rss[int(entry)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
            except (OSError, IndexError, ValueError):
                continue
        tree, frontier = {me}, [me]
        while frontier:
            frontier = [p for p, pp in parents.items() if pp in frontier and p not in tree]
            tree.update(frontier)
        total = sum(rss.get(p, 0) for p in tree)
        return total / 1e9, (total - rss.get(me, 0)) / 1e9

    def _loop(self) -> None:
        while not self._stop.is_set():
            total, workers = self._tree()
            self.peak_gb, self.workers_peak_gb = (
                max(self.peak_gb, total),
                max(self.workers_peak_gb, workers),
            )
            self._stop.wait(self.interval)

    def __enter__(self) -> TreeMemory:
        if Path("/proc/self/stat").exists():
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()


def machine() -> dict:
    """CPU model, cores, memory, library versions and the JAX device."""
    import flax
    import jax
    import jaxlib

    from gesture_jax import models

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                memory_gb = round(int(line.split()[1]) * 1024 / 1e9, 1)
    except OSError:
        pass
    try:
        import torch

        torch_version = torch.__version__
    except ImportError:
        torch_version = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "memory_gb": memory_gb,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "flax": flax.__version__,
        "torch": torch_version,
        "backend": jax.default_backend(),
        "device": str(jax.devices()[0]),
        "device_kind": jax.devices()[0].device_kind,
        "device_count": jax.device_count(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "unrolled_threefry": bool(models.UNROLLED_THREEFRY),
        "load_avg_start": [round(x, 2) for x in os.getloadavg()],
    }


def speech_flops(
    hidden: int, feature_dim: int, out_dim: int, window: int = WINDOW
) -> tuple[float, float]:
    """(forward FLOPs per window, training FLOPs per window) of the SpeechE network's matmuls.

    Forward: per frame three Dense layers and the GRU input projection, per step the recurrence
    h·U_zr and (r ⊙ h)·U_h, then the output Dense (2 FLOPs per multiply-add). Training: the
    forward pass plus a backward pass of twice its matmul FLOPs (input and weight gradients)
    less the input gradient of the first layer, which nothing needs. Elementwise work
    (BatchNorm, gates, dropout, Adam) is not counted.
    """
    h, d = hidden, feature_dim
    per_frame = 2 * window * (d * h + 2 * h * h + h * 3 * h)
    recurrence = 2 * window * (h * 2 * h + h * h)
    head = 2 * h * out_dim
    forward = per_frame + recurrence + head
    return float(forward), float(3 * forward - 2 * window * d * h)


def _random_speech_data(n: int, seeds: int, feature_dim: int, out_dim: int, seed: int = 0) -> dict:
    """Arrays in the speech stage's layout: ``n`` training windows, per-seed targets, 1 dev window."""
    import jax.numpy as jnp

    rng = np.random.default_rng(seed)
    padded = rng.standard_normal((n + 2 * CONTEXT, feature_dim)).astype(np.float32)
    targets = (0.3 * rng.standard_normal((seeds, n, out_dim))).astype(np.float32)
    return {
        "padded": jnp.asarray(padded),
        "starts": jnp.arange(n, dtype=jnp.int32),
        "targets": jnp.asarray(targets),
        "dev_padded": jnp.asarray(padded[:WINDOW]),
        "dev_starts": jnp.zeros((1,), jnp.int32),
        "dev_targets": jnp.asarray(targets[:, :1]),
    }


def _speech_config(size: dict, seeds: int = 1):
    from gesture_jax import config as config_lib

    cfg = config_lib.get_config("proposed", "mfcc")
    cfg.seeds = seeds
    cfg.speech.batch_size = size["batch"]
    cfg.speech.hidden = size["hidden"]
    cfg.dae.code_size = size["out_dim"]
    return cfg


def _val_windows(batch: int) -> int:
    """Windows in the speech stage's one validation batch (one dev window, padded to a batch)."""
    return min(batch, 1024)


# ----------------------------------------------------------------------------- 1. training

_RUNNERS: dict = {}


class JaxSpeechTrainer:
    """One compiled gesture-jax speech-stage runner on random data; ``epoch()`` runs one epoch."""

    def __init__(self, size: dict, seeds: int = 1, seed_group="auto", keys=None, data=None):
        import jax
        import jax.numpy as jnp

        from gesture_jax import train

        self.n = size["batch"] * size["steps"]
        cfg = _speech_config(size, seeds)
        self.data = (
            data
            if data is not None
            else _random_speech_data(self.n, seeds, size["feature_dim"], size["out_dim"])
        )
        key = (
            self.n,
            size["batch"],
            size["hidden"],
            size["out_dim"],
            size["feature_dim"],
            seeds,
            seed_group,
        )
        if key not in _RUNNERS:  # one compile per shape within a process
            stage = train.speech_stage(
                cfg, size["out_dim"], self.n, 1, WINDOW, per_seed_targets=True
            )
            _RUNNERS[key] = train.make_runner(stage, seed_group=seed_group)
        self.init, self.run = _RUNNERS[key]
        self.keys = train.seed_keys(cfg) if keys is None else keys
        self.states = self.init(self.keys, self.data)
        t0 = time.perf_counter()
        self.states = jax.block_until_ready(
            self.run(self.states, self.data, jnp.asarray(0, jnp.int32))
        )
        self.compile_s = time.perf_counter() - t0  # zero epochs: compile (and a no-op run)

    def epoch(self, epochs: int = 1) -> float:
        """Run ``epochs`` epochs; returns their wall time in seconds."""
        import jax
        import jax.numpy as jnp

        t0 = time.perf_counter()
        self.states = jax.block_until_ready(
            self.run(self.states, self.data, jnp.asarray(epochs, jnp.int32))
        )
        return time.perf_counter() - t0


class TorchSpeechTrainer:
    """The same epoch in PyTorch: shuffled batches through ``TorchSpeechEncoder`` + Adam, then one
    validation batch in eval mode."""

    def __init__(self, size: dict, data: dict):
        import torch

        from gesture_jax import torch_peer

        torch.set_num_threads(os.cpu_count() or 1)
        torch.manual_seed(0)
        self.torch = torch
        self.batch, self.n = size["batch"], size["batch"] * size["steps"]
        self.model = torch_peer.TorchSpeechEncoder(
            size["feature_dim"], size["out_dim"], size["hidden"], 0.1
        )
        self.opt = torch.optim.Adam(self.model.parameters(), lr=1e-3, betas=(0.9, 0.999), eps=1e-7)
        self.padded = torch.from_numpy(np.array(data["padded"]))
        self.targets = torch.from_numpy(np.array(data["targets"][0]))
        self.offsets = torch.arange(WINDOW)
        self.val = torch.zeros(_val_windows(self.batch), dtype=torch.long)

    def epoch(self) -> float:
        torch = self.torch
        t0 = time.perf_counter()
        self.model.train()
        perm = torch.randperm(self.n)
        for s in range(self.n // self.batch):
            idx = perm[s * self.batch : (s + 1) * self.batch]
            windows = self.padded[idx[:, None] + self.offsets]
            self.opt.zero_grad(set_to_none=True)
            loss = torch.nn.functional.mse_loss(self.model(windows), self.targets[idx])
            loss.backward()
            self.opt.step()
        self.model.eval()
        with torch.no_grad():
            self.model(self.padded[self.val[:, None] + self.offsets])
        return time.perf_counter() - t0


def bench_train(size: dict) -> dict:
    """gesture-jax vs PyTorch training epochs, alternated; medians."""
    jax_trainer = JaxSpeechTrainer(size)
    try:
        torch_trainer = TorchSpeechTrainer(size, jax_trainer.data)
    except ImportError:
        torch_trainer = None
    jax_t, torch_t = [], []
    if torch_trainer is not None and size["reps"] > 1:
        torch_trainer.epoch()  # warm-up (allocator, thread pool); the quick run skips it
    peak, matmul = [], _matmul_timer(size["matmul"])
    for _ in range(size["reps"]):
        jax_t.append(jax_trainer.epoch())
        peak += [matmul() for _ in range(size["matmul_reps"])]  # the machine limit, side by side
        if torch_trainer is not None:
            torch_t.append(torch_trainer.epoch())
    n = jax_trainer.n
    fwd, trn = speech_flops(size["hidden"], size["feature_dim"], size["out_dim"])
    epoch_flops = n * trn + _val_windows(size["batch"]) * fwd
    jax_sps = n / _median(jax_t)
    if (
        torch_trainer is not None
    ):  # context: one thread is immune to the other thread being descheduled
        import torch

        torch.set_num_threads(1)
        torch_1 = torch_trainer.epoch()
        torch.set_num_threads(os.cpu_count() or 1)
    bound = bench_matmul_bound(size)
    out = {
        "train_samples_per_s": jax_sps,
        "train_epoch_s": jax_t,
        "train_compile_s": jax_trainer.compile_s,
        "train_flop_per_s": epoch_flops / _median(jax_t),
        "train_flops_per_sample": trn,
        "matmul_peak_flop_per_s": _median(peak),
        "matmul_best_flop_per_s": max(peak),
        "matmul_size": size["matmul"],
        "flops_fraction": epoch_flops / _median(jax_t) / _median(peak),
        "flops_fraction_matmul_bound": bound["matmul_bound_flop_per_s"] / _median(peak),
        **bound,
        "torch_train_samples_per_s": None,
        "torch_train_epoch_s": torch_t,
        "train_ratio": None,
    }
    if torch_t:
        out["torch_train_samples_per_s"] = n / _median(torch_t)
        out["train_ratio"] = jax_sps / out["torch_train_samples_per_s"]
        out["torch_train_flop_per_s"] = epoch_flops / _median(torch_t)
        out["torch_train_samples_per_s_1thread"] = n / torch_1
        out["torch_threads"] = os.cpu_count() or 1
        # against PyTorch's better thread setting here: on a loaded machine one OpenMP thread can
        # beat two (each parallel region waits for the descheduled thread)
        out["train_ratio_vs_best_torch"] = jax_sps / max(
            out["torch_train_samples_per_s"], n / torch_1
        )
    return out


def _matmul_timer(n: int):
    """A function returning the float32 FLOP/s of one jitted ``n × n`` matmul in JAX here."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((n, n)).astype(np.float32))
    b = jnp.asarray(rng.standard_normal((n, n)).astype(np.float32))
    f = jax.jit(jnp.matmul)
    f(a, b).block_until_ready()
    return lambda: 2.0 * n**3 / _seconds(f, a, b)


def speech_matmuls(
    batch: int, hidden: int, feature_dim: int, out_dim: int, window: int = WINDOW
) -> list[tuple[str, int, tuple[int, int, int], str]]:
    """Every matmul of one SpeechE training step as ``(name, count, (m, k, n), layout)``.

    ``layout`` says which operand is read transposed, as the backward pass does: "nn" (x·W),
    "nt" (dy·Wᵀ, input gradients), "tn" (xᵀ·dy, weight gradients). Their FLOPs sum to
    ``batch ×`` :func:`speech_flops`'s training count.
    """
    b, h, d, o, n = batch, hidden, feature_dim, out_dim, batch * window
    frame = [
        ("frame_dense1", (n, d, h)),
        ("frame_dense2", (n, h, h)),
        ("frame_dense3", (n, h, h)),
        ("gru_input", (n, h, 3 * h)),
    ]
    out = []
    for name, (m, k, c) in frame:
        out += [(name, 1, (m, k, c), "nn"), (name + "_dw", 1, (k, m, c), "tn")]
        if name != "frame_dense1":  # nothing needs the input gradient of the first layer
            out.append((name + "_dx", 1, (m, c, k), "nt"))
    for name, c in (("gru_zr", 2 * h), ("gru_h", h)):
        out += [
            (name, window, (b, h, c), "nn"),
            (name + "_dw", window, (h, b, c), "tn"),
            (name + "_dx", window, (b, c, h), "nt"),
        ]
    return out + [
        ("head", 1, (b, h, o), "nn"),
        ("head_dw", 1, (h, b, o), "tn"),
        ("head_dx", 1, (b, o, h), "nt"),
    ]


def bench_matmul_bound(size: dict, reps: int = 3) -> dict:
    """The training step's matmuls, each timed alone at its shape and layout (median of ``reps``).

    Their total time bounds the step from below if nothing but matmuls cost anything: the
    achievable ``flops_fraction`` on this machine is at most their FLOP/s over the big-matmul peak.
    """
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    dims = {
        "nn": (((1,), (0,)), ((), ())),
        "nt": (((1,), (1,)), ((), ())),
        "tn": (((0,), (0,)), ((), ())),
    }
    total_s, total_flops, per = 0.0, 0.0, {}
    for name, count, (m, k, n), layout in speech_matmuls(
        size["batch"], size["hidden"], size["feature_dim"], size["out_dim"]
    ):
        lhs = (k, m) if layout == "tn" else (m, k)
        rhs = (n, k) if layout == "nt" else (k, n)
        a = jnp.asarray(rng.standard_normal(lhs).astype(np.float32))
        w = jnp.asarray(rng.standard_normal(rhs).astype(np.float32))
        f = jax.jit(lambda a, w, nums=dims[layout]: jax.lax.dot_general(a, w, nums))
        f(a, w).block_until_ready()
        times = [_seconds(f, a, w) for _ in range(reps)]
        flops = 2.0 * m * k * n
        per[name] = flops / _median(times)
        total_s += count * _median(times)
        total_flops += count * flops
    return {
        "matmul_bound_step_s": total_s,
        "matmul_bound_flop_per_s": total_flops / total_s,
        "matmul_bound_by_shape_flop_per_s": per,
    }


# ----------------------------------------------------------------------------- 2. seeds


def _seed_worker(spec: dict) -> dict:
    """Seed configurations ``spec["modes"]``, alternated ``spec["reps"]`` times, in one process.

    Modes: "sequential" (one single-seed runner, the seeds one after another, one call each),
    "together:G" (all seeds in one call of ``make_runner(stage, seed_group=G)``), "memory:G"
    (compile only; XLA's buffer sizes for that runner). Every timed unit trains every seed
    ``spec["epochs"]`` epochs.
    """
    import jax

    from gesture_jax import train

    size = spec["size"]
    seeds, epochs = spec["seeds"], spec["epochs"]
    n = size["batch"] * size["steps"]
    keys = train.seed_keys(_speech_config(size, seeds))
    data = _random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
    out = {"seeds": seeds, "batch": size["batch"], "modes": {}}
    timed = {}
    for mode in spec["modes"]:
        kind, _, group = mode.partition(":")
        group = int(group) if group.isdigit() else group
        if kind == "memory":  # compile only: the runner's buffers at this size
            stage = train.speech_stage(
                _speech_config(size, seeds), size["out_dim"], n, 1, WINDOW, True
            )
            init, run = train.make_runner(stage, seed_group=group)
            states = jax.eval_shape(init, keys, data)
            mem = (
                run.lower(states, data, jax.ShapeDtypeStruct((), "int32"))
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
            "samples_per_s": seeds * epochs * n / _median(times[mode]),
            "seconds": times[mode],
            "compile_s": compile_s,
        }
    out["peak_rss_gb"] = _peak_rss_gb()
    return out


class Worker:
    """A benchmark configuration in a fresh Python process; ``result()`` waits for its JSON."""

    def __init__(self, spec: dict, timeout: float = 3600):
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.spec, self.timeout = spec, timeout
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gesture_jax.bench", "--worker", json.dumps(spec)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )

    def result(self) -> dict:
        try:
            stdout, stderr = self.proc.communicate(timeout=self.timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            stdout, stderr = self.proc.communicate()
        lines = [l for l in stdout.splitlines() if l.startswith("BENCH_RESULT ")]
        if self.proc.returncode != 0 or not lines:
            raise RuntimeError(
                f"benchmark worker {self.spec.get('kind')} {self.spec.get('modes', '')} failed "
                f"(exit {self.proc.returncode}):\n{stderr[-3000:]}"
            )
        return json.loads(lines[-1][len("BENCH_RESULT ") :])


def _seed_specs(size: dict) -> dict:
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
    """Seeds in one call (the runner's default strategy) vs one after another.

    The two alternate in one process (throughput ratio, medians); the one-call configuration
    also runs alone in its own process for its peak RSS. Full mode adds the diagnosis at a
    smaller batch (plain ``vmap`` of all seeds vs sequential vs the default) and XLA's buffer
    sizes of plain ``vmap`` and of the default at full size (compiled, not run).
    ``in_process`` (the quick smoke run) runs the comparison here, saving a process start-up;
    its RSS is then this process's.
    """
    from gesture_jax import train

    specs = _seed_specs(size)
    r = {
        name: (_seed_worker(spec) if in_process else Worker(spec).result())
        for name, spec in specs.items()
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
        "seeds_strategy": f"seed_group={train.resolve_seed_group('auto')}",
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


# ----------------------------------------------------------------------------- 3. inference


def fresh_run(kind: str, hidden: int, code_size: int, dae_states=None):
    """A freshly initialised one-seed proposed run (DAE + SpeechE) on the synthetic skeleton.

    ``dae_states`` reuses another fresh run's DAE (it does not depend on the feature kind).
    """
    import jax.numpy as jnp

    from gesture_jax import audio, kinematics, motion, synthetic, train
    from gesture_jax import config as config_lib

    cfg = config_lib.get_config("proposed", kind)
    cfg.seeds = 1
    cfg.speech.hidden = hidden
    cfg.dae.code_size = code_size
    skeleton = synthetic.skeleton()
    motion_dim = 6 * kinematics.positions(skeleton).shape[1]
    feature_dim = audio.FEATURE_DIMS[kind]
    keys = train.seed_keys(cfg)
    if dae_states is None:
        dae_init = train.make_runner(train.dae_stage(cfg, 1, 1))[0]
        dae_states = dae_init(
            keys,
            {
                "train": jnp.zeros((1, motion_dim)),
                "dev": jnp.zeros((1, motion_dim)),
                "noise_std": jnp.zeros((motion_dim,)),
                "scale": jnp.ones((motion_dim,)),
            },
        )
    pad = jnp.zeros((WINDOW, feature_dim), jnp.float32)
    one = jnp.zeros((1,), jnp.int32)
    targets = jnp.zeros((1, 1, code_size), jnp.float32)
    speech_init = train.make_runner(train.speech_stage(cfg, code_size, 1, 1, WINDOW, True))[0]
    states = {
        "dae": dae_states,
        "speech": speech_init(
            keys,
            {
                "padded": pad,
                "starts": one,
                "targets": targets,
                "dev_padded": pad,
                "dev_starts": one,
                "dev_targets": targets,
            },
        ),
    }
    norm = motion.NormStats(mean=np.zeros(motion_dim), max_abs=np.ones(motion_dim))
    return train.TrainedRun(cfg, states, norm, skeleton, feature_dim, motion_dim)


def _speech_audio(seconds: float, seed: int = 0) -> tuple[np.ndarray, int]:
    from gesture_jax import synthetic

    sr = 16000
    signal, _ = synthetic.utterance(np.random.default_rng(seed), seconds, sr=sr)
    return signal, sr


def bench_inference(size: dict) -> dict:
    """Real-time factors of audio → positions (features included), MFCC and prosody."""
    from gesture_jax import generate

    signal, sr = _speech_audio(size["speech_s"])
    seconds = len(signal) / sr
    out = {"inference_audio_s": seconds}
    dae_states = None
    for kind in ("mfcc", "pros"):
        run = fresh_run(kind, size["hidden"], size["code_size"], dae_states)
        dae_states = run.states["dae"]
        gen = generate.Generator(run)
        positions = gen(signal, sr)  # compile
        total, feats, net = [], [], []
        for _ in range(size["inference_reps"]):
            t0 = time.perf_counter()
            speech, silence = gen.features(signal, sr)
            t1 = time.perf_counter()
            positions = gen.predictor.positions(speech, silence)[0]
            t2 = time.perf_counter()
            feats.append(t1 - t0)
            net.append(t2 - t1)
            total.append(t2 - t0)
        assert positions.shape[0] == len(speech) and np.isfinite(positions).all()
        out[f"inference_rtf_{kind}"] = seconds / _median(total)
        out[f"inference_{kind}_features_s"] = _median(feats)
        out[f"inference_{kind}_network_s"] = _median(net)
    return out


def bench_sharing(size: dict, reps: int = 5) -> dict:
    """Speech network alone on every window of ``speech_s`` seconds: naive vs per-frame sharing."""
    import jax
    import jax.numpy as jnp

    from gesture_jax import data as data_lib
    from gesture_jax import models

    frames = int(round(size["speech_s"] * 20))
    d = size["feature_dim"]
    model = models.SpeechEncoder(size["code_size"], hidden=size["hidden"])
    rng = np.random.default_rng(1)
    padded = jnp.asarray(rng.standard_normal((frames + WINDOW - 1, d)).astype(np.float32))
    variables = model.init(jax.random.key(0), padded[None, :WINDOW], train=False)
    # non-trivial BatchNorm statistics, so eval-mode normalisation is exercised
    variables = {
        "params": variables["params"],
        "batch_stats": jax.tree_util.tree_map(
            lambda a: jnp.asarray(rng.uniform(0.5, 1.5, a.shape).astype(np.float32)),
            variables["batch_stats"],
        ),
    }
    starts = jnp.arange(frames, dtype=jnp.int32)
    naive = jax.jit(
        lambda v, p: model.apply(v, data_lib.gather_windows(p, starts, WINDOW), train=False)
    )
    shared = jax.jit(lambda v, p: models.encode_sequence(model, v, p, window=WINDOW))
    a = naive(variables, padded).block_until_ready()
    b = shared(variables, padded).block_until_ready()
    tn, ts = [], []
    for _ in range(reps):  # alternated
        tn.append(_seconds(naive, variables, padded))
        ts.append(_seconds(shared, variables, padded))
    fwd, _ = speech_flops(size["hidden"], d, size["code_size"])
    per_frame = (
        2 * WINDOW * (d * size["hidden"] + 2 * size["hidden"] ** 2 + 3 * size["hidden"] ** 2)
    )
    shared_flops = frames * (fwd - per_frame) + (frames + WINDOW - 1) * per_frame / WINDOW
    return {
        "sharing_speedup": _median(tn) / _median(ts),
        "sharing_max_abs_diff": float(jnp.max(jnp.abs(a - b))),
        "sharing_naive_s": _median(tn),
        "sharing_shared_s": _median(ts),
        "sharing_flop_ratio": frames * fwd / shared_flops,
        "sharing_frames": frames,
    }


def bench_streaming(size: dict) -> dict:
    """Streaming generation of ``speech_s`` seconds in chunks of several sizes (MFCC model, and
    prosody at 100 ms): per-push compute (ms), real-time factor, worst-case latency, and the
    largest difference from offline generation of the same audio."""
    from gesture_jax import generate, streaming

    signal, sr = _speech_audio(size["speech_s"], seed=3)
    out = {"streaming_audio_s": len(signal) / sr, "streaming": {}}
    dae_states = None
    for kind, chunks_ms in (("mfcc", size["stream_chunks_ms"]), ("pros", (100,))):
        run = fresh_run(kind, size["hidden"], size["code_size"], dae_states)
        dae_states = run.states["dae"]
        gen = generate.Generator(run)
        offline = gen(signal, sr)
        for ms in chunks_ms:
            stream = streaming.StreamingGenerator(gen, sr)
            chunk = int(sr * ms / 1000)
            stream.warmup(max(1, 20 * ms // 1000 + 2))
            stream.push_log.clear()
            poses = [stream.push(signal[i : i + chunk]) for i in range(0, len(signal), chunk)] + [
                stream.flush()
            ]
            poses = np.concatenate(poses)
            stats = stream.stats()
            stats["max_abs_diff_cm"] = (
                float(np.max(np.abs(poses - offline))) if poses.shape == offline.shape else None
            )
            out["streaming"][f"{kind}_{ms}ms"] = stats
    first = out["streaming"][f"mfcc_{size['stream_chunks_ms'][0]}ms"]
    out.update(
        streaming_latency_s=first["latency_s"],
        streaming_median_push_ms=first["median_ms"],
        streaming_p95_push_ms=first["p95_ms"],
        streaming_max_abs_diff_cm=max(
            v["max_abs_diff_cm"] for k, v in out["streaming"].items() if k.startswith("mfcc")
        ),
    )
    return out


# ----------------------------------------------------------------------------- 4. features


def bench_features(size: dict) -> dict:
    """Seconds of audio per second of compute, per feature kind."""
    from gesture_jax import audio

    signal, sr = _speech_audio(size["feature_s"], seed=1)
    seconds = len(signal) / sr
    out = {}
    warm, _ = _speech_audio(2.0, seed=2)
    for kind in audio.FEATURE_DIMS:
        audio.features(warm, sr, kind)  # first-call costs (filter banks, FFT plans, imports)
        times = []
        for _ in range(max(1, size["inference_reps"])):
            t0 = time.perf_counter()
            audio.features(signal, sr, kind)
            times.append(time.perf_counter() - t0)
        out[f"feature_speed_{kind}"] = seconds / _median(times)
    return out


def _corpus_worker(spec: dict) -> dict:
    """Write a synthetic corpus of about ``minutes`` and time its feature extraction with workers."""
    from gesture_jax import config as config_lib
    from gesture_jax import data as data_lib
    from gesture_jax import synthetic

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
    return {
        "corpus_minutes": frames / 20 / 60,
        "corpus_frames": frames,
        "corpus_files": len(pairs),
        "corpus_workers": workers,
        "corpus_prepare_s": prepare_s,
        "corpus_synth_s": synth_s,
        "corpus_audio_s_per_s": frames / 20 / prepare_s,
        "corpus_peak_rss_gb": memory.peak_gb,
        "corpus_workers_peak_rss_gb": memory.workers_peak_gb,
        "corpus_main_peak_rss_gb": _peak_rss_gb(),
        "corpus_features_gb": held_gb,
    }


def _corpus_spec(size: dict) -> dict:
    return {
        "kind": "corpus",
        "minutes": size["corpus_minutes"],
        "seconds": list(size["corpus_seconds"]),
        "workers": max(1, min(os.cpu_count() or 1, 8)),
    }


def bench_corpus(size: dict) -> dict:
    """The corpus preparation in its own process (its memory figures are that process tree's)."""
    return Worker(_corpus_spec(size)).result()


# ----------------------------------------------------------------------------- main

REQUIRED = (
    "train_samples_per_s",
    "torch_train_samples_per_s",
    "train_ratio",
    "vmap_ratio",
    "vmap_peak_rss_gb",
    "inference_rtf_mfcc",
    "inference_rtf_pros",
    "sharing_speedup",
    "sharing_max_abs_diff",
    "flops_fraction",
)
TARGETS = {
    "train_ratio": (">=", 1.3),
    "vmap_ratio": (">=", 1.0),
    "vmap_peak_rss_gb": ("<=", 8.0),
    "inference_rtf_mfcc": (">=", 100.0),
    "inference_rtf_pros": (">=", 50.0),
    "sharing_speedup": (">=", 2.4),
    "sharing_max_abs_diff": ("<=", 1e-5),
    "flops_fraction": (">=", 0.7),
}


def run_all(quick: bool = False, log=print) -> dict:
    """Every benchmark; returns the JSON-ready dict (targets checked in ``targets_met``)."""
    size = QUICK if quick else FULL
    t_start = time.perf_counter()
    result = {"mode": "quick" if quick else "full", "machine": machine(), "sizes": size}
    sections = [
        ("train", bench_train),
        ("seeds", lambda sz: bench_seeds(sz, in_process=quick)),
        ("inference", bench_inference),
        ("sharing", bench_sharing),
        ("streaming", bench_streaming),
        ("features", bench_features),
        ("corpus", bench_corpus),
    ]
    for name, fn in sections:
        t0 = time.perf_counter()
        log(f"bench: {name} ...")
        result.update(fn(size))
        log(f"bench: {name} done in {time.perf_counter() - t0:.1f} s")
    result["machine"]["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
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


def main(quick: bool = False, out: str | None = None) -> dict:
    """Run the benchmarks, print one JSON object on stdout and write it to ``out`` (atomically)."""
    from gesture_jax.fileio import write_json

    result = run_all(quick, log=lambda msg: print(msg, file=sys.stderr, flush=True))
    text = json.dumps(result, indent=2, default=float)
    print(text, flush=True)
    if out:
        write_json(out, json.loads(text))
    return result


def _worker_main(spec_json: str) -> None:
    spec = json.loads(spec_json)
    fn = {"seeds": _seed_worker, "corpus": _corpus_worker}[spec["kind"]]
    print("BENCH_RESULT " + json.dumps(fn(spec), default=float), flush=True)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(
        description="gesture-jax benchmarks (see the module docstring)"
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=None)
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker_main(args.worker)
    else:
        main(quick=args.quick, out=args.out)
