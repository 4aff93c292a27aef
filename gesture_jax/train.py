"""Training: pure per-seed stages, N seeds vmapped in one compiled call, chunked epochs, resume.

A *stage* (the DAE, or the speech network) is a pair of pure functions of one seed: ``init(key,
data) -> StageState`` and ``epoch(state, data, shard_batch) -> state``. :func:`make_runner` turns a stage into
one jitted call that runs ``num_epochs`` epochs for all seeds at once::

    run = jax.jit(jax.vmap(run_epochs, in_axes=(0, data_axes, None)))

(on GPU/TPU; on CPU the same call runs the seeds one after another under ``lax.map``, see
:func:`resolve_seed_group`; with several devices the seeds are split over them, or each
batch when the seeds do not split evenly, see :mod:`gesture_jax.sharding`). ``num_epochs`` is a traced loop bound, so the call compiles once
whatever the chunk length, and the dataset is an argument (never a closed-over constant). Every
epoch's loss history lives in the state, so a checkpoint holds everything needed to resume
bitwise-identically and to rewrite the log.

Randomness: seed k's key is ``fold_in(PRNGKey(config.seed), k)``; each stage folds in its own id;
shuffles fold in the epoch, dropout/noise keys fold in the global step.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from tqdm.auto import tqdm

from gesture_jax import audio, bvh, models, motion, sharding
from gesture_jax import data as data_lib
from gesture_jax.checkpoint import StageCheckpoints
from gesture_jax.config import validate
from gesture_jax.errors import TrainingDivergedError
from gesture_jax.fileio import remove_stale_temporaries, write_json, write_npy, write_text
from gesture_jax.workdir import Workdir

STAGE_IDS = {"dae": 1, "speech": 2}


@flax.struct.dataclass
class StageState:
    """Everything one seed's stage needs to continue: parameters, optimiser, best-so-far, history."""

    params: Any
    batch_stats: Any
    opt_state: Any
    best_params: Any
    best_batch_stats: Any
    best_dev: jax.Array  # () lowest validation loss so far
    best_epoch: jax.Array  # () epoch (1-based) that reached it
    epoch: jax.Array  # () epochs completed
    step: jax.Array  # () optimiser steps taken
    key: jax.Array  # this seed's stage key
    train_loss: jax.Array  # (epochs,) mean training loss per epoch (NaN until run)
    dev_loss: jax.Array  # (epochs,) validation loss per epoch


@dataclasses.dataclass(frozen=True)
class Stage:
    """A training stage for one seed, in pure functions; ``data_axes`` says which data is per-seed.

    ``epoch(state, data, shard_batch)`` passes every training batch it gathers (leading axis:
    examples) through ``shard_batch``: the identity on one device, a sharding constraint that
    splits the batch over the devices otherwise (see :func:`make_runner`).
    """

    name: str
    epochs: int
    init: Callable[[jax.Array, dict], StageState]
    epoch: Callable[[StageState, dict, Callable[[jax.Array], jax.Array]], StageState]
    data_axes: dict
    batch_size: int


def seed_keys(config: ml_collections.ConfigDict, indices: list[int] | None = None) -> jax.Array:
    """Stacked keys for the seeds ``indices`` (default ``range(config.seeds)``)."""
    indices = list(range(config.seeds)) if indices is None else list(indices)
    base = jax.random.PRNGKey(config.seed)
    return jnp.stack([jax.random.fold_in(base, k) for k in indices])


def _adam(learning_rate: float, eps: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate, b1=0.9, b2=0.999, eps=eps)


def _new_state(key, params, batch_stats, tx, epochs) -> StageState:
    nan = jnp.full((epochs,), jnp.nan, jnp.float32)
    return StageState(
        params=params,
        batch_stats=batch_stats,
        opt_state=tx.init(params),
        best_params=params,
        best_batch_stats=batch_stats,
        best_dev=jnp.array(jnp.inf, jnp.float32),
        best_epoch=jnp.array(0, jnp.int32),
        epoch=jnp.array(0, jnp.int32),
        step=jnp.array(0, jnp.int32),
        key=key,
        train_loss=nan,
        dev_loss=nan,
    )


def _shuffled_batches(key: jax.Array, epoch: jax.Array, n: int, batch: int) -> jax.Array:
    """This epoch's ``(steps, batch)`` example indices; the last partial batch is dropped."""
    perm = jax.random.permutation(jax.random.fold_in(jax.random.fold_in(key, 2), epoch), n)
    steps = n // batch
    return perm[: steps * batch].reshape(steps, batch)


def _batched_mean(
    loss_sum: Callable[[jax.Array, jax.Array], jax.Array], n: int, batch: int
) -> jax.Array:
    """Mean of a per-example loss over ``n`` examples in fixed-size batches (padding masked out)."""
    steps = -(-n // batch)
    idx = jnp.arange(steps * batch).reshape(steps, batch)
    mask = (idx < n).astype(jnp.float32)
    idx = jnp.minimum(idx, n - 1)
    totals = jax.lax.map(lambda args: loss_sum(*args), (idx, mask))
    return jnp.sum(totals) / n


def _finish_epoch(
    state: StageState, train_loss, dev_loss, params, batch_stats, opt_state, step
) -> StageState:
    """Record the epoch's losses and keep the best-by-validation parameters (a per-seed select)."""
    better = dev_loss < state.best_dev
    pick = lambda new, old: jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, old)
    epoch = state.epoch
    return state.replace(
        params=params,
        batch_stats=batch_stats,
        opt_state=opt_state,
        step=step,
        best_params=pick(params, state.best_params),
        best_batch_stats=pick(batch_stats, state.best_batch_stats),
        best_dev=jnp.where(better, dev_loss, state.best_dev),
        best_epoch=jnp.where(better, epoch + 1, state.best_epoch),
        epoch=epoch + 1,
        train_loss=state.train_loss.at[epoch].set(train_loss),
        dev_loss=state.dev_loss.at[epoch].set(dev_loss),
    )


# ----------------------------------------------------------------------------- the DAE stage


def dae_model(config: ml_collections.ConfigDict) -> models.MotionAutoencoder:
    return models.MotionAutoencoder(
        code_size=config.dae.code_size,
        input_dropout=config.dae.input_dropout,
        init_scheme=config.dae.init,
    )


def dae_stage(config: ml_collections.ConfigDict, num_train: int, num_dev: int) -> Stage:
    """Denoising autoencoder on normalised pos+vel. Data: ``train`` (N, D), ``dev`` (Nd, D),
    ``noise_std`` (D,) input-noise std, ``scale`` (D,) max-abs for de-normalised losses."""
    c = config.dae
    model = dae_model(config)
    tx = _adam(c.learning_rate, c.adam_eps)
    batch = min(c.batch_size, num_train)

    def reconstruction_error(params, x_in, x_clean, scale, train, key):
        rngs = {"dropout": key} if train else {}
        recon = model.apply({"params": params}, x_in, train=train, rngs=rngs)
        err = recon - x_clean
        if c.loss_units == "denormalized":
            err = err * scale
        return jnp.mean(jnp.square(err), axis=-1)

    def loss_fn(params, x, noise_std, scale, key):
        noise_key, drop_key = jax.random.split(key)
        x_in = x + noise_std * jax.random.normal(noise_key, x.shape, x.dtype)
        loss = jnp.mean(reconstruction_error(params, x_in, x, scale, True, drop_key))
        if c.weight_decay:
            loss = loss + c.weight_decay * models.kernel_l2(params)
        return loss

    def init(key, d):
        params = model.init({"params": jax.random.fold_in(key, 0)}, d["train"][:1], train=False)[
            "params"
        ]
        return _new_state(key, params, {}, tx, c.epochs)

    def epoch(state, d, shard_batch):
        def step(carry, idx):
            params, opt_state, n = carry
            k = jax.random.fold_in(jax.random.fold_in(state.key, 1), n)
            loss, grads = jax.value_and_grad(loss_fn)(
                params, shard_batch(d["train"][idx]), d["noise_std"], d["scale"], k
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, n + 1), loss

        batches = _shuffled_batches(state.key, state.epoch, num_train, batch)
        (params, opt_state, n), losses = jax.lax.scan(
            step, (state.params, state.opt_state, state.step), batches
        )
        dev = d["dev"] if num_dev else d["train"]
        dev_loss = _batched_mean(
            lambda idx, m: jnp.sum(
                m * reconstruction_error(params, dev[idx], dev[idx], d["scale"], False, None)
            ),
            dev.shape[0],
            4096,
        )
        return _finish_epoch(state, jnp.mean(losses), dev_loss, params, {}, opt_state, n)

    return Stage(
        "dae",
        c.epochs,
        init,
        epoch,
        data_axes={"train": None, "dev": None, "noise_std": None, "scale": None},
        batch_size=batch,
    )


# ----------------------------------------------------------------------------- the speech stage


def speech_model(config: ml_collections.ConfigDict, out_dim: int) -> models.SpeechEncoder:
    return models.SpeechEncoder(
        out_dim=out_dim,
        hidden=config.speech.hidden,
        dropout=config.speech.dropout,
        gate=config.speech.gate,
    )


def speech_stage(
    config: ml_collections.ConfigDict,
    out_dim: int,
    num_train: int,
    num_dev: int,
    width: int,
    per_seed_targets: bool,
) -> Stage:
    """Speech network on context windows. Data: ``padded``/``starts``/``targets`` for train and
    ``dev_padded``/``dev_starts``/``dev_targets``; targets are per seed (DAE codes) or shared."""
    c = config.speech
    model = speech_model(config, out_dim)
    tx = _adam(c.learning_rate, c.adam_eps)
    batch = min(c.batch_size, num_train)

    def loss_fn(params, batch_stats, windows, targets, key):
        out, updates = model.apply(
            {"params": params, "batch_stats": batch_stats},
            windows,
            train=True,
            rngs={"dropout": key},
            mutable=["batch_stats"],
        )
        return jnp.mean(jnp.square(out - targets)), updates["batch_stats"]

    def init(key, d):
        windows = data_lib.gather_windows(d["padded"], d["starts"][:1], width)
        variables = model.init({"params": jax.random.fold_in(key, 0)}, windows, train=False)
        return _new_state(key, variables["params"], variables["batch_stats"], tx, c.epochs)

    def epoch(state, d, shard_batch):
        def step(carry, idx):
            params, batch_stats, opt_state, n = carry
            k = jax.random.fold_in(jax.random.fold_in(state.key, 1), n)
            windows = shard_batch(data_lib.gather_windows(d["padded"], d["starts"][idx], width))
            (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, batch_stats, windows, shard_batch(d["targets"][idx]), k
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state, n + 1), loss

        batches = _shuffled_batches(state.key, state.epoch, num_train, batch)
        carry = (state.params, state.batch_stats, state.opt_state, state.step)
        (params, batch_stats, opt_state, n), losses = jax.lax.scan(step, carry, batches)
        prefix = "dev_" if num_dev else ""
        variables = {"params": params, "batch_stats": batch_stats}

        def dev_sum(idx, m):
            windows = data_lib.gather_windows(
                d[prefix + "padded"], d[prefix + "starts"][idx], width
            )
            out = model.apply(variables, windows, train=False)
            return jnp.sum(m * jnp.mean(jnp.square(out - d[prefix + "targets"][idx]), axis=-1))

        dev_loss = _batched_mean(dev_sum, d[prefix + "starts"].shape[0], min(batch, 1024))
        return _finish_epoch(state, jnp.mean(losses), dev_loss, params, batch_stats, opt_state, n)

    target_axis = 0 if per_seed_targets else None
    return Stage(
        "speech",
        c.epochs,
        init,
        epoch,
        data_axes={
            "padded": None,
            "starts": None,
            "targets": target_axis,
            "dev_padded": None,
            "dev_starts": None,
            "dev_targets": target_axis,
        },
        batch_size=batch,
    )


# ----------------------------------------------------------------------------- running stages


def resolve_seed_group(
    seed_group: int | str | None = "auto", backend: str | None = None
) -> int | None:
    """How many seeds one compiled call trains side by side: an int, or None for all at once.

    "auto" is 1 on CPU (seeds one after another in one compiled ``lax.map``: batched matmuls of
    stacked seeds ran ~1.3–1.6 × slower per seed than the same unbatched ones on XLA:CPU, and
    memory stays at one seed's activations) and None elsewhere (GPU/TPU: one vmapped program).
    "all" or None: plain ``vmap`` over all seeds.
    """
    if seed_group == "auto":
        return 1 if (backend or jax.default_backend()) == "cpu" else None
    if seed_group is None or seed_group == "all":
        return None
    if isinstance(seed_group, bool) or not isinstance(seed_group, int) or seed_group < 1:
        raise ValueError(
            f"seed_group must be a positive int, 'auto', 'all' or None, got {seed_group!r}"
        )
    return seed_group


def make_runner(stage: Stage, seed_group: int | str | None = "auto", mesh=None, batch_mesh=None):
    """``(init, run)`` jitted over stacked seeds: ``init(keys, data)``, ``run(states, data, num_epochs)``.

    ``seed_group`` (see :func:`resolve_seed_group`) picks how the stacked seeds run inside the one
    compiled call: all vmapped together (None / "all"), or ``lax.map`` over groups of that many
    vmapped seeds (1: one seed at a time). Every choice computes the same per-seed maths.
    ``mesh`` (a 1-D ``jax.sharding.Mesh``, see :func:`gesture_jax.sharding.seed_mesh`) splits the
    seed axis over its devices with ``shard_map``; each device runs its own seeds as above.
    ``batch_mesh`` (see :func:`gesture_jax.sharding.batch_mesh`; for when the seeds do not split
    evenly, e.g. one seed) instead splits every training batch over its devices: states and data
    are replicated and XLA partitions each step, reducing BatchNorm statistics and gradients
    across devices (the same maths; sums in a different order).
    """
    shard_batch = sharding.batch_constraint(batch_mesh)

    def run_epochs(state, d, num_epochs):
        return jax.lax.fori_loop(0, num_epochs, lambda _, s: stage.epoch(s, d, shard_batch), state)

    group = resolve_seed_group(seed_group)
    per_seed = [k for k, axis in stage.data_axes.items() if axis == 0]
    vmapped = jax.vmap(run_epochs, in_axes=(0, stage.data_axes, None))

    def run_seeds(states, d, num_epochs):
        seeds = jax.tree_util.tree_leaves(states)[0].shape[0]
        if group is None or group >= seeds:
            return vmapped(states, d, num_epochs)
        shared = {k: v for k, v in d.items() if k not in per_seed}
        xs = (states, {k: d[k] for k in per_seed})
        if group == 1:
            return jax.lax.map(lambda x: run_epochs(x[0], {**shared, **x[1]}, num_epochs), xs)
        chunks = -(-seeds // group)
        # pad with copies of the last seed to whole groups; the copies are dropped afterwards
        stacked = jax.tree_util.tree_map(
            lambda a: jnp.concatenate(
                [a, jnp.repeat(a[-1:], chunks * group - seeds, axis=0)]
            ).reshape((chunks, group) + a.shape[1:]),
            xs,
        )
        out = jax.lax.map(lambda x: vmapped(x[0], {**shared, **x[1]}, num_epochs), stacked)
        return jax.tree_util.tree_map(
            lambda a: a.reshape((chunks * group,) + a.shape[2:])[:seeds], out
        )

    if mesh is not None:
        from jax.sharding import PartitionSpec as P

        axis = mesh.axis_names[0]
        data_specs = {k: P(axis) if a == 0 else P() for k, a in stage.data_axes.items()}
        run_seeds = jax.shard_map(
            run_seeds,
            mesh=mesh,
            in_specs=(P(axis), data_specs, P()),
            out_specs=P(axis),
            check_vma=False,
        )
    init = jax.jit(
        jax.vmap(
            lambda key, d: stage.init(jax.random.fold_in(key, STAGE_IDS[stage.name]), d),
            in_axes=(0, stage.data_axes),
        )
    )
    run = jax.jit(run_seeds, donate_argnums=(0,))
    return init, run


def train_stage(
    stage: Stage,
    data: dict,
    keys: jax.Array,
    checkpoint_every: int,
    checkpoints: StageCheckpoints | None = None,
    on_chunk: Callable[[StageState], None] | None = None,
    stop_after_epochs: int | None = None,
    progress: bool = True,
) -> StageState:
    """Train all seeds of ``stage`` (resuming from ``checkpoints``), a chunk of epochs per call.

    Raises :class:`TrainingDivergedError` on a non-finite loss (all seeds stop; the last good
    checkpoint is kept). ``stop_after_epochs`` ends early (used to test resumption).
    """
    # one device: both None and nothing changes; several: split the seeds, else each batch
    mesh = sharding.seed_mesh(int(keys.shape[0]))
    batch_mesh = None if mesh is not None else sharding.batch_mesh(stage.batch_size)
    init, run = make_runner(stage, mesh=mesh, batch_mesh=batch_mesh)
    states = init(keys, data)
    if checkpoints is not None and (restored := checkpoints.restore_latest(states)) is not None:
        states = restored[1]
    if batch_mesh is not None:
        states, data = sharding.replicate((states, data), batch_mesh)
    else:
        states, data = sharding.shard_seeds(states, data, stage.data_axes, mesh)
    done = int(np.asarray(states.epoch)[0])
    goal = stage.epochs if stop_after_epochs is None else min(stage.epochs, stop_after_epochs)
    bar = tqdm(
        total=stage.epochs,
        initial=done,
        desc=stage.name,
        unit="epoch",
        disable=not progress or None,
        leave=False,
    )
    while done < goal:
        n = min(checkpoint_every, goal - done)
        states = run(states, data, jnp.asarray(n, jnp.int32))
        _check_finite(stage.name, states, done, done + n, checkpoints)
        done += n
        if checkpoints is not None:
            checkpoints.save(done, states)
        if on_chunk is not None:
            on_chunk(states)
        losses = np.asarray(states.train_loss)[:, done - 1]
        bar.update(n)
        bar.set_postfix(loss=f"{np.mean(losses):.4g}")
    bar.close()
    return states


def _check_finite(
    stage_name: str, states: StageState, first: int, last: int, checkpoints: StageCheckpoints | None
) -> None:
    """``TrainingDivergedError`` naming the stage's checkpoint folder (or the stage) on a NaN/Inf loss."""
    train = np.asarray(states.train_loss)[:, first:last]
    dev = np.asarray(states.dev_loss)[:, first:last]
    bad = ~(np.isfinite(train) & np.isfinite(dev))
    if bad.any():
        seed, epoch = np.argwhere(bad)[0]
        where = str(checkpoints.directory) if checkpoints is not None else f"stage {stage_name}"
        raise TrainingDivergedError(
            where,
            f"non-finite loss in stage {stage_name} at epoch {first + epoch + 1} "
            f"for seed index {seed}; training stopped, the last good checkpoint is kept",
        )


# ----------------------------------------------------------------------------- the whole run


@dataclasses.dataclass
class TrainedRun:
    """A trained system: config, stacked per-seed states per stage, normalisation, skeleton."""

    config: ml_collections.ConfigDict
    states: dict[str, StageState]
    norm: (
        motion.NormStats | None
    )  # motion normalisation (proposed; baseline with normalize_targets)
    skeleton: bvh.Clip
    feature_dim: int
    motion_dim: int

    def variables(self, stage: str, use_best: bool = True) -> dict:
        """Stacked (seed-leading) flax variables of a stage, best-by-validation or final."""
        s = self.states[stage]
        params = s.best_params if use_best else s.params
        stats = s.best_batch_stats if use_best else s.batch_stats
        return {"params": params, "batch_stats": stats} if stats else {"params": params}


def dae_data(
    train_norm: np.ndarray, dev_norm: np.ndarray | None, norm: motion.NormStats, dae_config
) -> dict:
    """Arrays the DAE stage consumes: normalised motion, the input-noise std and the de-norm scale."""
    std = train_norm.std(axis=0)
    if dae_config.noise_scope == "global":
        std = np.full_like(std, train_norm.std())
    return {
        "train": jnp.asarray(train_norm),
        "dev": jnp.asarray(dev_norm if dev_norm is not None else train_norm[:1]),
        "noise_std": jnp.asarray(dae_config.noise_std * std, jnp.float32),
        "scale": jnp.asarray(np.asarray(norm.max_abs) + 1e-8, jnp.float32),
    }


def encode_codes(config, dae_variables: dict, motion_norm: np.ndarray) -> jax.Array:
    """(S, N, code) DAE codes of normalised motion for every seed's own DAE."""
    model = dae_model(config)
    encode = lambda v: model.apply(
        v, jnp.asarray(motion_norm), train=False, method=models.MotionAutoencoder.encode
    )
    return jax.jit(jax.vmap(encode))(dae_variables)


def _write_log(work: Workdir, states: dict[str, StageState], plot: bool) -> None:
    """Rewrite ``metrics.jsonl`` (one line per stage and epoch), and ``loss.png`` if ``plot``."""
    lines = []
    for name, s in states.items():
        train, dev = np.asarray(s.train_loss), np.asarray(s.dev_loss)
        for e in range(int(np.asarray(s.epoch)[0])):
            lines.append(
                json.dumps(
                    {
                        "stage": name,
                        "epoch": e + 1,
                        "train_loss": train[:, e].tolist(),
                        "dev_loss": dev[:, e].tolist(),
                    }
                )
            )
    write_text(work.metrics_log, "\n".join(lines) + ("\n" if lines else ""))
    if plot:
        _plot_losses(work.loss_plot, states)


def _plot_losses(path: Path, states: dict[str, StageState]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gesture_jax.fileio import atomic_path

    fig, axes = plt.subplots(1, len(states), figsize=(5 * len(states), 3.5), squeeze=False)
    for ax, (name, s) in zip(axes[0], states.items()):
        done = int(np.asarray(s.epoch)[0])
        epochs = np.arange(1, done + 1)
        for k, (tr, va) in enumerate(
            zip(np.asarray(s.train_loss)[:, :done], np.asarray(s.dev_loss)[:, :done])
        ):
            ax.plot(epochs, tr, color=f"C{k}", label=f"seed {k} train")
            ax.plot(epochs, va, color=f"C{k}", linestyle="--", label=f"seed {k} dev")
        ax.set(title=name, xlabel="epoch", ylabel="MSE", yscale="log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def fit(
    config: ml_collections.ConfigDict,
    workdir: str | Path,
    *,
    progress: bool = True,
    stop_after_epochs: dict[str, int] | None = None,
) -> TrainedRun:
    """Train (or resume) the system described by ``config`` in ``workdir``; returns the trained run.

    Proposed: DAE on normalised pos+vel, then SpeechE on each seed's own DAE codes. Baseline: the
    speech network on raw pos+vel (cm). All ``config.seeds`` seeds train together per stage.
    """
    validate(config)
    work = Workdir(workdir)
    work.root.mkdir(parents=True, exist_ok=True)
    work.check_config(config)  # refuse a different run's workdir before any work ...
    remove_stale_temporaries(work.root, skip=("checkpoints",))  # a killed run's half-written files
    dataset = data_lib.load_dataset(config.data, work.cache)
    work.save_config(config)  # ... but record the config only once its data has loaded
    train, dev = dataset.splits["train"], dataset.splits["dev"]
    _save_artifacts(work, config, dataset)
    keys = seed_keys(config)
    stop_after_epochs = stop_after_epochs or {}
    states: dict[str, StageState] = {}

    def log(name: str):  # the loss plot is drawn once per stage, when its last epoch is done
        return lambda s: _write_log(
            work, {**states, name: s}, plot=int(np.asarray(s.epoch)[0]) >= config[name].epochs
        )

    norm = None
    if config.model == "proposed":
        norm = motion.NormStats.fit(train.motion)
        write_json(work.normalization, norm.to_dict())
        train_norm = norm.normalize(train.motion).astype(np.float32)
        dev_norm = norm.normalize(dev.motion).astype(np.float32) if dev is not None else None
        stage = dae_stage(config, train.num_frames, 0 if dev is None else dev.num_frames)
        states["dae"] = train_stage(
            stage,
            dae_data(train_norm, dev_norm, norm, config.dae),
            keys,
            config.checkpoint_every,
            StageCheckpoints(work.checkpoints("dae")),
            on_chunk=log("dae"),
            stop_after_epochs=stop_after_epochs.get("dae"),
            progress=progress,
        )
        if int(np.asarray(states["dae"].epoch)[0]) < config.dae.epochs:
            return TrainedRun(
                config, states, norm, dataset.skeleton, dataset.feature_dim, dataset.motion_dim
            )
        dae_vars = {
            "params": states["dae"].best_params
            if config.speech.use_best_dae
            else states["dae"].params
        }
        targets = encode_codes(config, dae_vars, train_norm)
        dev_targets = (
            encode_codes(config, dae_vars, dev_norm) if dev is not None else targets[:, :1]
        )
        out_dim, per_seed = config.dae.code_size, True
    else:
        if config.speech.normalize_targets:
            norm = motion.NormStats.fit(train.motion)
            write_json(work.normalization, norm.to_dict())
        scale = (
            (lambda y: norm.normalize(y).astype(np.float32)) if norm is not None else (lambda y: y)
        )
        targets = jnp.asarray(scale(train.motion))
        dev_targets = jnp.asarray(scale(dev.motion)) if dev is not None else targets[:1]
        out_dim, per_seed = dataset.motion_dim, False
    speech_data = {
        "padded": jnp.asarray(train.padded),
        "starts": jnp.asarray(train.starts),
        "targets": targets,
        "dev_padded": jnp.asarray((dev or train).padded),
        "dev_starts": jnp.asarray(dev.starts if dev is not None else train.starts[:1]),
        "dev_targets": dev_targets,
    }
    stage = speech_stage(
        config,
        out_dim,
        train.num_frames,
        0 if dev is None else dev.num_frames,
        train.width,
        per_seed,
    )
    states["speech"] = train_stage(
        stage,
        speech_data,
        keys,
        config.checkpoint_every,
        StageCheckpoints(work.checkpoints("speech")),
        on_chunk=log("speech"),
        stop_after_epochs=stop_after_epochs.get("speech"),
        progress=progress,
    )
    return TrainedRun(
        config, states, norm, dataset.skeleton, dataset.feature_dim, dataset.motion_dim
    )


def _save_artifacts(work: Workdir, config, dataset: data_lib.Dataset) -> None:
    """Everything evaluation and generation need besides the checkpoints."""
    train = dataset.splits["train"]
    positions = motion.positions_from_features(train.motion)
    write_npy(work.mean_pose, positions.mean(axis=0).astype(np.float32))
    bvh.write(dataset.skeleton, work.skeleton)
    write_json(
        work.dataset,
        {
            "features": config.data.features,
            "feature_dim": dataset.feature_dim,
            "motion_dim": dataset.motion_dim,
            "joint_names": dataset.skeleton.joint_names,
            "fps": audio.FPS,
            "context": config.data.context,
            "splits": {
                name: (list(s.names) if s is not None else []) for name, s in dataset.splits.items()
            },
            "frames": {
                name: (s.num_frames if s is not None else 0) for name, s in dataset.splits.items()
            },
        },
    )


def load_trained(workdir: str | Path) -> TrainedRun:
    """Rebuild a trained run from its work directory (config, artifacts, latest checkpoints)."""
    from gesture_jax.errors import WorkdirError

    work = Workdir(workdir)
    config = work.load_config()
    meta = work.read_json(work.dataset)
    skeleton = bvh.read(work.skeleton)
    uses_norm = config.model == "proposed" or config.speech.normalize_targets
    norm = motion.NormStats.from_dict(work.read_json(work.normalization)) if uses_norm else None
    keys = seed_keys(config)
    feature_dim, motion_dim = meta["feature_dim"], meta["motion_dim"]
    width = 2 * meta["context"] + 1
    dummy_padded = jnp.zeros((width, feature_dim), jnp.float32)
    stages = {}
    if config.model == "proposed":
        stages["dae"] = dae_stage(config, 1, 1)
        dummy = {
            "train": jnp.zeros((1, motion_dim)),
            "dev": jnp.zeros((1, motion_dim)),
            "noise_std": jnp.zeros((motion_dim,)),
            "scale": jnp.ones((motion_dim,)),
        }
        stages["dae"] = (stages["dae"], dummy)
    out_dim = config.dae.code_size if config.model == "proposed" else motion_dim
    speech = speech_stage(config, out_dim, 1, 1, width, config.model == "proposed")
    targets = (
        jnp.zeros((len(keys), 1, out_dim))
        if config.model == "proposed"
        else jnp.zeros((1, out_dim))
    )
    stages["speech"] = (
        speech,
        {
            "padded": dummy_padded,
            "starts": jnp.zeros((1,), jnp.int32),
            "targets": targets,
            "dev_padded": dummy_padded,
            "dev_starts": jnp.zeros((1,), jnp.int32),
            "dev_targets": targets,
        },
    )
    states = {}
    for name, (stage, dummy) in stages.items():
        init, _ = make_runner(stage)
        like = jax.eval_shape(init, keys, dummy)
        restored = StageCheckpoints(work.checkpoints(name)).restore_latest(like)
        if restored is None or restored[0] < stage.epochs:
            raise WorkdirError(
                work.root, f"has no finished {name} stage; run gesture-jax train to finish it"
            )
        states[name] = restored[1]
    return TrainedRun(config, states, norm, skeleton, feature_dim, motion_dim)
