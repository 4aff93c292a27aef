"""Training throughput: gesture-jax's speech stage against PyTorch peers, and the machine limit.

``bench_train`` times samples/s of the paper-size SpeechE training epoch (shuffled batches of 2048
windows of 61 × 26 MFCC frames, 325 outputs, hidden 256, BatchNorm, dropout, Adam, then one
validation batch): gesture-jax's own stage (``stages.speech_stage`` + ``stages.make_runner``)
with i.i.d. windows and with runs batching (``speech.batching = "runs"``: runs of ``run_length``
consecutive windows sharing their per-frame work), against the same epoch in PyTorch for each
network of :mod:`benchmarks.torch_peers`, each side in a worker process of its own, one at a
time, alternated, medians. Between the epochs it times a large float32 matmul, so the epoch's
FLOP/s can be put over the machine's (``flops_fraction``); ``bench_matmul_bound`` times each
matmul of the step alone at its shape and layout, the ceiling of that fraction on this machine.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import Session, median, seconds, serve
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import stages, threefry

CONTEXT = 30
WINDOW = data_lib.window_width(CONTEXT)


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


def speech_config(size: dict, seeds: int = 1, batching: str = "windows"):
    """The proposed MFCC config at a benchmark size (batch, hidden, code size, run length) with
    ``seeds`` and ``batching``."""
    config = config_lib.get_config("proposed", "mfcc")
    config.seeds = seeds
    config.data.context = CONTEXT
    config.speech.batching = batching
    config.speech.run_length = size["run_length"]
    config.speech.batch_size = size["batch"]
    config.speech.hidden = size["hidden"]
    config.dae.code_size = size["out_dim"]
    return config


def random_speech_data(n: int, seeds: int, feature_dim: int, out_dim: int, seed: int = 0) -> dict:
    """The speech stage's data for ``n`` windows of random features (one file) and per-seed
    random targets; the first window stands in for the dev split."""
    rng = np.random.default_rng(seed)
    item = {
        "speech": rng.standard_normal((n, feature_dim)).astype(np.float32),
        "silence": rng.standard_normal(feature_dim).astype(np.float32),
        "motion": np.zeros((n, 1), np.float32),
    }
    train_set = data_lib.build_windowed_set(["random"], [item], CONTEXT)
    targets = (0.3 * rng.standard_normal((seeds, n, out_dim))).astype(np.float32)
    return stages.speech_data(train_set, targets)


def dev_windows(batch: int) -> int:
    """Windows in the speech stage's one dev batch (one dev window, padded to a batch)."""
    return min(batch, 1024)


class JaxSpeechTrainer:
    """One compiled gesture-jax speech-stage runner on random data; ``epoch()`` runs one epoch."""

    _runners: dict = {}  # one compile per shape within a process

    def __init__(
        self,
        size: dict,
        seeds: int = 1,
        seed_group="auto",
        keys=None,
        data=None,
        batching: str = "windows",
    ):
        self.n = size["batch"] * size["steps"]
        config = speech_config(size, seeds, batching)
        config_lib.validate(config)
        self.data = (
            data
            if data is not None
            else random_speech_data(self.n, seeds, size["feature_dim"], size["out_dim"])
        )
        key = (self.n, size["batch"], size["hidden"], size["out_dim"], size["feature_dim"])
        key += (size["run_length"], seeds, seed_group, batching)
        if key not in self._runners:
            stage = stages.speech_stage(config, size["out_dim"], self.n, 1, per_seed_targets=True)
            self._runners[key] = stages.make_runner(stage, seed_group=seed_group)
        self.init, self.train_epochs = self._runners[key]
        self.keys = stages.seed_keys(config) if keys is None else keys
        self.states = self.init(self.keys, self.data)
        t0 = time.perf_counter()
        self.states = jax.block_until_ready(
            self.train_epochs(self.states, self.data, jnp.asarray(0, jnp.int32))
        )
        self.compile_s = time.perf_counter() - t0  # zero epochs: compile (and a no-op run)

    def epoch(self, epochs: int = 1) -> float:
        """Run ``epochs`` epochs; returns their wall time in seconds."""
        t0 = time.perf_counter()
        self.states = jax.block_until_ready(
            self.train_epochs(self.states, self.data, jnp.asarray(epochs, jnp.int32))
        )
        return time.perf_counter() - t0


class TorchSpeechTrainer:
    """The same epoch in PyTorch: shuffled batches through the peer network ``peer`` (a key of
    :data:`benchmarks.torch_peers.PEERS`) + Adam, then one validation batch in eval mode."""

    def __init__(self, size: dict, data: dict, peer: str):
        import torch

        from benchmarks import torch_peers

        torch.set_num_threads(os.cpu_count() or 1)
        torch.manual_seed(0)
        self.torch = torch
        self.batch, self.n = size["batch"], size["batch"] * size["steps"]
        self.model = torch_peers.PEERS[peer](
            size["feature_dim"], size["out_dim"], size["hidden"], 0.1
        )
        c = speech_config(size).speech
        self.opt = torch.optim.Adam(self.model.parameters(), lr=c.learning_rate, eps=c.adam_eps)
        self.padded = torch.from_numpy(np.array(data["padded"]))
        self.starts = torch.from_numpy(np.array(data["starts"])).long()
        self.targets = torch.from_numpy(np.array(data["targets"][0]))
        self.offsets = torch.arange(WINDOW)
        self.dev = torch.zeros(dev_windows(self.batch), dtype=torch.long)

    def step(self, idx) -> float:
        """One optimiser step on the windows ``idx``; returns the loss."""
        torch = self.torch
        windows = self.padded[self.starts[idx][:, None] + self.offsets]
        self.opt.zero_grad(set_to_none=True)
        loss = torch.nn.functional.mse_loss(self.model(windows), self.targets[idx])
        loss.backward()
        self.opt.step()
        return float(loss.detach())

    def epoch(self) -> float:
        """One epoch; returns its wall time in seconds."""
        torch = self.torch
        t0 = time.perf_counter()
        self.model.train()
        perm = torch.randperm(self.n)
        for s in range(self.n // self.batch):
            self.step(perm[s * self.batch : (s + 1) * self.batch])
        self.model.eval()
        with torch.no_grad():
            self.model(self.padded[self.starts[self.dev][:, None] + self.offsets])
        return time.perf_counter() - t0


def torch_peer_names() -> list[str]:
    """The PyTorch peer networks, or none without PyTorch (the [bench] extra)."""
    try:
        from benchmarks import torch_peers as peers
    except ImportError:
        return []
    return list(peers.PEERS)


JAX_THREEFRY = "windows_jax_threefry"  # the windows side with JAX's own threefry lowering


def epoch_worker(spec: dict) -> dict:
    """One side of the training comparison, served to a :class:`benchmarks.common.Session`:
    ``spec["side"]`` is a batching (gesture-jax), :data:`JAX_THREEFRY` or a PyTorch peer, with
    ``_1thread`` for PyTorch on one thread; each "epoch" request answers the epoch's seconds."""
    size, side = spec["size"], spec["side"]
    data = random_speech_data(
        size["batch"] * size["steps"], 1, size["feature_dim"], size["out_dim"]
    )
    if side == JAX_THREEFRY:
        # this worker process only: dropout keys stay raw threefry keys, so JAX draws the same
        # bits with its own lowering (a rolled loop on CPU) instead of gesture_jax.threefry's
        threefry.fast = lambda raw_key: raw_key
        trainer = JaxSpeechTrainer(size, data=data)
        ready = {"compile_s": trainer.compile_s}
    elif side in config_lib.BATCHINGS:
        trainer = JaxSpeechTrainer(size, data=data, batching=side)
        ready = {"compile_s": trainer.compile_s}
    else:
        trainer = TorchSpeechTrainer(size, data, side.removesuffix("_1thread"))
        if side.endswith("_1thread"):
            trainer.torch.set_num_threads(1)
        ready = {"threads": trainer.torch.get_num_threads()}
    serve({"epoch": lambda: {"s": trainer.epoch()}}, ready)
    return {}


def alternate(size: dict, sides: dict, reps: int, between=None, log=None):
    """Epochs of every side (name → side of :func:`epoch_worker`), each in a worker process of
    its own, one at a time, alternated for ``reps`` rounds; ``between(name)`` runs in this
    process after each timed epoch. Returns name → timed epoch seconds, name → the untimed
    epochs' seconds, and name → the side's ready answer.

    In each round a side runs two epochs back to back and only the second is timed, as in a
    training run, one epoch after another: the first epoch after a switch between sides can be
    slower (docs/performance.md).
    """
    with contextlib.ExitStack() as stack:
        sessions = {}
        for name, side in sides.items():  # one at a time: set-up and compilation alone too
            spec = {"kind": "epochs", "size": size, "side": side}
            sessions[name] = stack.enter_context(Session(spec))
        times = {name: [] for name in sides}
        switch = {name: [] for name in sides}
        for rep in range(reps):
            for name, session in sessions.items():
                switch[name].append(session.ask("epoch")["s"])
                times[name].append(session.ask("epoch")["s"])
                if between:
                    between(name)
            if log:
                pairs = (f"{k} {switch[k][-1]:.1f} / {times[k][-1]:.1f} s" for k in sides)
                log(f"rep {rep + 1} (after the switch / timed): " + ", ".join(pairs))
        return times, switch, {name: session.ready for name, session in sessions.items()}


def bench_train(size: dict) -> dict:
    """gesture-jax (windows, runs) vs the PyTorch peers' training epochs, each in a process of
    its own, alternated; medians."""
    log = lambda msg: print(f"bench: train: {msg}", file=sys.stderr, flush=True)
    peers = torch_peer_names()
    if "stock_torch" in peers:
        # one OpenMP thread can beat two on a loaded machine (each parallel region waits for the
        # descheduled thread): the headline peer at one thread too
        peers.append("stock_torch_1thread")
    sides = {
        "jax": "windows",
        "runs": "runs",
        "jax_threefry": JAX_THREEFRY,
        **{name: name for name in peers},
    }
    peak, matmul = [], matmul_timer(size["matmul"])

    def machine_limit(name):  # the machine's matmul FLOP/s, side by side with the epochs
        if name == "jax":
            peak.extend(matmul() for _ in range(size["matmul_reps"]))

    times, after_switch, ready = alternate(size, sides, size["reps"], machine_limit, log)
    n = size["batch"] * size["steps"]
    fwd, trn = speech_flops(size["hidden"], size["feature_dim"], size["out_dim"])
    epoch_flops = n * trn + dev_windows(size["batch"]) * fwd
    jax_sps = n / median(times["jax"])
    bound = bench_matmul_bound(size)
    out = {
        "train_samples_per_s": jax_sps,
        "train_epoch_s": times["jax"],
        "train_compile_s": ready["jax"]["compile_s"],
        "train_flop_per_s": epoch_flops / median(times["jax"]),
        "train_flops_per_sample": trn,
        "matmul_peak_flop_per_s": median(peak),
        "matmul_best_flop_per_s": max(peak),
        "matmul_size": size["matmul"],
        "flops_fraction": epoch_flops / median(times["jax"]) / median(peak),
        "flops_fraction_matmul_bound": bound["matmul_bound_flop_per_s"] / median(peak),
        **bound,
        "runs_train_samples_per_s": n / median(times["runs"]),
        "runs_train_epoch_s": times["runs"],
        "runs_train_compile_s": ready["runs"]["compile_s"],
        "runs_speedup": median(times["jax"]) / median(times["runs"]),
        "runs_length": size["run_length"],
        "runs_per_batch": size["batch"] // size["run_length"],
        # issue 20: gesture_jax.threefry's fused hash against JAX's own threefry lowering, the
        # same dropout bits (before issue 20 the fused hash replaced JAX's lowering globally)
        "jax_threefry_train_samples_per_s": n / median(times["jax_threefry"]),
        "jax_threefry_train_epoch_s": times["jax_threefry"],
        "train_ratio_vs_jax_threefry": median(times["jax_threefry"]) / median(times["jax"]),
        "train_sides": "each in a process of its own, one at a time, alternated; in each round "
        "a side's second of two back-to-back epochs is timed",
        "train_epoch_after_switch_s": after_switch,
    }
    for name in peers:
        out[f"{name}_train_samples_per_s"] = n / median(times[name])
        out[f"{name}_train_epoch_s"] = times[name]
        out[f"train_ratio_vs_{name}"] = jax_sps / out[f"{name}_train_samples_per_s"]
        out[f"train_ratio_runs_vs_{name}"] = (
            out["runs_train_samples_per_s"] / (out[f"{name}_train_samples_per_s"])
        )
    if "stock_torch" in peers:
        out["torch_threads"] = ready["stock_torch"]["threads"]
        best = max(
            out["stock_torch_train_samples_per_s"], out["stock_torch_1thread_train_samples_per_s"]
        )
        out["train_ratio_vs_best_stock_torch"] = jax_sps / best
        out["train_ratio_runs_vs_best_stock_torch"] = out["runs_train_samples_per_s"] / best
    return out


def matmul_timer(n: int):
    """A function returning the float32 FLOP/s of one jitted ``n × n`` matmul in JAX here."""
    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((n, n)).astype(np.float32))
    b = jnp.asarray(rng.standard_normal((n, n)).astype(np.float32))
    f = jax.jit(jnp.matmul)
    f(a, b).block_until_ready()
    return lambda: 2.0 * n**3 / seconds(f, a, b)


def bench_matmul_bound(size: dict, reps: int = 3) -> dict:
    """The training step's matmuls, each timed alone at its shape and layout (median of ``reps``).

    Their total time bounds the step from below if nothing but matmuls cost anything: the
    achievable ``flops_fraction`` on this machine is at most their FLOP/s over the big-matmul peak.
    """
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
        times = [seconds(f, a, w) for _ in range(reps)]
        flops = 2.0 * m * k * n
        per[name] = flops / median(times)
        total_s += count * median(times)
        total_flops += count * flops
    return {
        "matmul_bound_step_s": total_s,
        "matmul_bound_flop_per_s": total_flops / total_s,
        "matmul_bound_by_shape_flop_per_s": per,
    }
