"""Training stages as pure per-seed functions, and the runner that trains N seeds in one call.

A *stage* (the DAE, or the speech network) is a pair of pure functions of one seed: ``init(key,
data) -> StageState`` and ``epoch(state, data, shard_batch) -> state``. :func:`make_runner` turns
a stage into one jitted call that runs ``num_epochs`` epochs for all seeds at once::

    run = jax.jit(jax.vmap(run_epochs, in_axes=(0, data_axes, None)))

(on GPU/TPU; on CPU the same call runs the seeds one after another under ``lax.map``, see
:func:`resolve_seed_group`; with several devices the seeds are split over them, or each batch
when the seeds do not split evenly, see :mod:`gesture_jax.sharding`). ``num_epochs`` is a traced
loop bound, so the call compiles once whatever the chunk length, and the dataset is an argument
(never a closed-over constant). Every epoch's loss history lives in the state, so a checkpoint
holds everything needed to resume bitwise-identically and to rewrite the log.

Each stage's data is one dict, built by :func:`dae_data` / :func:`speech_data` (or their
``*_like`` shape-only twins, for restoring checkpoints).

Randomness: seed k's key is ``fold_in(PRNGKey(config.seed), k)``; each stage folds in its own id;
shuffles fold in the epoch, dropout/noise keys fold in the global step (:func:`step_key`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from gesture_jax import data as data_lib
from gesture_jax import models, motion, sharding, threefry

STAGE_IDS = {"dae": 1, "speech": 2, "flow": 3}  # flow: the sampled model (sampling.py)


@flax.struct.dataclass
class StageState:
    """Everything one seed's stage needs to continue: parameters, optimiser, best-so-far,
    history."""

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
    examples, ``batch_size`` of them: windows, or runs of windows) through ``shard_batch``: the
    identity on one device, a sharding constraint that splits the batch over the devices
    otherwise (see :func:`make_runner`).
    """

    name: str
    epochs: int
    init: Callable[[jax.Array, dict], StageState]
    epoch: Callable[[StageState, dict, Callable[[jax.Array], jax.Array]], StageState]
    data_axes: dict
    batch_size: int
    patience: int = 0  # stop once no seed's dev loss improved for this many epochs (0: never)


def stop_reason(stage: Stage, epoch, best_epoch) -> str | None:
    """Why ``stage`` is finished, from its stacked seeds' ``epoch`` and ``best_epoch`` (host
    arrays): "epochs" when it has run ``stage.epochs`` epochs (with a patience: the cap),
    "patience" when every seed's best dev loss is ``stage.patience`` or more epochs old, None
    while it goes on. The one test of a finished stage, for the trainer and for loading a run."""
    epoch, best_epoch = np.asarray(epoch), np.asarray(best_epoch)
    if int(epoch[0]) >= stage.epochs:
        return "epochs"
    if stage.patience > 0 and bool(np.all(epoch - best_epoch >= stage.patience)):
        return "patience"
    return None


def seed_keys(config: ml_collections.ConfigDict, indices: list[int] | None = None) -> jax.Array:
    """Stacked keys for the seeds ``indices`` (default ``range(config.seeds)``)."""
    indices = list(range(config.seeds)) if indices is None else list(indices)
    base = jax.random.PRNGKey(config.seed)
    return jnp.stack([jax.random.fold_in(base, k) for k in indices])


def step_key(key: jax.Array, step: jax.Array) -> jax.Array:
    """The noise/dropout key of optimiser step ``step`` from a seed's stage ``key``: a typed key
    of :data:`gesture_jax.threefry.IMPL` (threefry's bits, its hash fused on CPU)."""
    return threefry.fast(jax.random.fold_in(jax.random.fold_in(key, 1), step))


def adam(learning_rate: float, eps: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate, b1=0.9, b2=0.999, eps=eps)


def new_state(key, params, batch_stats, tx, epochs) -> StageState:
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


def shuffled_batches(key: jax.Array, epoch: jax.Array, n: int, batch: int) -> jax.Array:
    """This epoch's ``(steps, batch)`` example indices; the last partial batch is dropped."""
    perm = jax.random.permutation(jax.random.fold_in(jax.random.fold_in(key, 2), epoch), n)
    steps = n // batch
    return perm[: steps * batch].reshape(steps, batch)


def batched_mean(
    loss_sum: Callable[[jax.Array, jax.Array], jax.Array], n: int, batch: int
) -> jax.Array:
    """Mean of a per-example loss over ``n`` examples in fixed-size batches (padding masked out)."""
    steps = -(-n // batch)
    idx = jnp.arange(steps * batch).reshape(steps, batch)
    mask = (idx < n).astype(jnp.float32)
    idx = jnp.minimum(idx, n - 1)
    totals = jax.lax.map(lambda args: loss_sum(*args), (idx, mask))
    return jnp.sum(totals) / n


def finish_epoch(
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


def dae_stage(config: ml_collections.ConfigDict, num_train: int, num_dev: int) -> Stage:
    """Denoising autoencoder on normalized pos+vel. Data: ``train`` (N, D), ``dev`` (Nd, D),
    ``noise_std`` (D,) input-noise std, ``scale`` (D,) max-abs for de-normalized losses."""
    c = config.dae
    model = models.dae_model(config)
    tx = adam(c.learning_rate, c.adam_eps)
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
        return new_state(key, params, {}, tx, c.epochs)

    def epoch(state, d, shard_batch):
        def step(carry, idx):
            params, opt_state, n = carry
            k = step_key(state.key, n)
            loss, grads = jax.value_and_grad(loss_fn)(
                params, shard_batch(d["train"][idx]), d["noise_std"], d["scale"], k
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state, n + 1), loss

        batches = shuffled_batches(state.key, state.epoch, num_train, batch)
        (params, opt_state, n), losses = jax.lax.scan(
            step, (state.params, state.opt_state, state.step), batches
        )
        dev = d["dev"] if num_dev else d["train"]
        dev_loss = batched_mean(
            lambda idx, m: jnp.sum(
                m * reconstruction_error(params, dev[idx], dev[idx], d["scale"], False, None)
            ),
            dev.shape[0],
            4096,
        )
        return finish_epoch(state, jnp.mean(losses), dev_loss, params, {}, opt_state, n)

    return Stage(
        "dae",
        c.epochs,
        init,
        epoch,
        data_axes={"train": None, "dev": None, "noise_std": None, "scale": None},
        batch_size=batch,
    )


# ----------------------------------------------------------------------------- the speech stage


def speech_stage(
    config: ml_collections.ConfigDict,
    out_dim: int,
    num_train: int,
    num_dev: int,
    per_seed_targets: bool,
) -> Stage:
    """Speech network on ``config.data.context`` windows. Data (:func:`speech_data`):
    ``padded``/``starts``/``targets``/``file_first``/``file_last`` for train and
    ``dev_padded``/``dev_starts``/``dev_targets``; targets are per seed (DAE codes) or shared.

    With ``config.speech.loss_space = "motion"`` (the proposed model; :func:`decodes_outputs`)
    the data also holds each seed's frozen DAE parameters (``decoder``) and the targets are the
    normalized motion: SpeechE's codes are decoded by MotionD before the loss, so SpeechE is
    trained on the motion itself (the paper: on the codes).

    ``config.speech.batching = "runs"`` trains on runs of ``run_length`` consecutive windows
    (:func:`gesture_jax.data.gather_runs`, ``SpeechEncoder.runs``) instead of i.i.d. windows;
    the dev loss is over i.i.d. windows either way."""
    c = config.speech
    width = data_lib.window_width(config.data.context, data_lib.future_frames(config.data))
    model = models.speech_model(config, out_dim)
    dae = models.dae_model(config) if decodes_outputs(config) else None

    def readout(out, decoder):
        """The network's outputs in the space of the targets."""
        if dae is None:
            return out
        return dae.apply(
            {"params": decoder}, out, train=False, method=models.MotionAutoencoder.decode
        )

    tx = adam(c.learning_rate, c.adam_eps)
    batch = min(c.batch_size, num_train)
    runs = c.batching == "runs"
    if runs:  # R runs of K windows; as many steps per epoch as i.i.d. windows of the same batch
        run_length = c.run_length
        runs_per_batch = max(1, batch // run_length)
        steps = max(1, num_train // (runs_per_batch * run_length))

    def loss_fn(params, batch_stats, windows, targets, decoder, key):
        out, updates = model.apply(
            {"params": params, "batch_stats": batch_stats},
            windows,
            train=True,
            rngs={"dropout": key},
            mutable=["batch_stats"],
        )
        return jnp.mean(jnp.square(readout(out, decoder) - targets)), updates["batch_stats"]

    def runs_loss_fn(params, batch_stats, frames, targets, frame_mask, window_mask, decoder, key):
        out, updates = model.apply(
            {"params": params, "batch_stats": batch_stats},
            frames,
            run_length,
            train=True,
            frame_mask=frame_mask,
            window_mask=window_mask,
            rngs={"dropout": key},
            mutable=["batch_stats"],
            method="runs",
        )
        err = jnp.mean(jnp.square(readout(out, decoder) - targets), axis=-1)  # (R, K); unreal
        # windows masked out
        return jnp.sum(window_mask * err) / jnp.sum(window_mask), updates["batch_stats"]

    def init(key, d):
        windows = data_lib.gather_windows(d["padded"], d["starts"][:1], width)
        variables = model.init({"params": jax.random.fold_in(key, 0)}, windows, train=False)
        return new_state(key, variables["params"], variables["batch_stats"], tx, c.epochs)

    def epoch(state, d, shard_batch):
        def step(carry, idx):
            params, batch_stats, opt_state, n = carry
            k = step_key(state.key, n)
            windows = shard_batch(data_lib.gather_windows(d["padded"], d["starts"][idx], width))
            (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, batch_stats, windows, shard_batch(d["targets"][idx]), d.get("decoder"), k
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state, n + 1), loss

        def runs_step(carry, centres):
            params, batch_stats, opt_state, n = carry
            k = step_key(state.key, n)
            frames, windows, frame_mask, window_mask = data_lib.gather_runs(
                d["padded"],
                d["starts"],
                d["file_first"],
                d["file_last"],
                centres,
                run_length,
                width,
            )
            (loss, batch_stats), grads = jax.value_and_grad(runs_loss_fn, has_aux=True)(
                params,
                batch_stats,
                shard_batch(frames),
                shard_batch(d["targets"][windows]),
                frame_mask,
                window_mask,
                d.get("decoder"),
                k,
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state, n + 1), loss

        carry = (state.params, state.batch_stats, state.opt_state, state.step)
        if runs:  # each epoch's run centres: a prefix of a permutation of the training frames
            batches = shuffled_batches(state.key, state.epoch, num_train, num_train)[0]
            batches = batches[: steps * runs_per_batch].reshape(steps, runs_per_batch)
            (params, batch_stats, opt_state, n), losses = jax.lax.scan(runs_step, carry, batches)
        else:
            batches = shuffled_batches(state.key, state.epoch, num_train, batch)
            (params, batch_stats, opt_state, n), losses = jax.lax.scan(step, carry, batches)
        prefix = "dev_" if num_dev else ""
        variables = {"params": params, "batch_stats": batch_stats}

        def dev_sum(idx, m):
            windows = data_lib.gather_windows(
                d[prefix + "padded"], d[prefix + "starts"][idx], width
            )
            out = readout(model.apply(variables, windows, train=False), d.get("decoder"))
            return jnp.sum(m * jnp.mean(jnp.square(out - d[prefix + "targets"][idx]), axis=-1))

        dev_loss = batched_mean(dev_sum, d[prefix + "starts"].shape[0], min(batch, 1024))
        return finish_epoch(state, jnp.mean(losses), dev_loss, params, batch_stats, opt_state, n)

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
            "file_first": None,
            "file_last": None,
            "dev_padded": None,
            "dev_starts": None,
            "dev_targets": target_axis,
            **({"decoder": 0} if dae is not None else {}),
        },
        batch_size=runs_per_batch if runs else batch,
        patience=c.patience,
    )


# ----------------------------------------------------------------------------- running stages


def resolve_seed_group(
    seed_group: int | str | None = "auto", backend: str | None = None
) -> int | None:
    """How many seeds one compiled call trains side by side: an int, or None for all at once.

    "auto" is 1 on CPU (seeds one after another in one compiled ``lax.map``: XLA:CPU runs the
    unbatched matmuls faster than stacked ones, and memory stays at one seed's activations; see
    docs/performance.md) and None elsewhere (GPU/TPU: one vmapped program).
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
    """``(init, run)`` jitted over stacked seeds: ``init(keys, data)``, ``run(states, data,
    num_epochs)``.

    ``seed_group`` (see :func:`resolve_seed_group`) picks how the stacked seeds run inside the one
    compiled call: all vmapped together (None / "all"), or ``lax.map`` over groups of that many
    vmapped seeds (1: one seed at a time). Every choice computes the same per-seed maths.
    ``mesh`` (a 1-D ``jax.sharding.Mesh``, see :func:`gesture_jax.sharding.seed_mesh`) splits the
    seed axis over its devices with ``shard_map``; each device runs its own seeds as one device
    would run all of them (``lax.map`` over groups when the seed count exceeds the group, even for
    one seed per device), so the split gives one device's results bit for bit.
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
        if group is None or group >= seeds * (1 if mesh is None else mesh.devices.size):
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


# ----------------------------------------------------------------------------- stage data


def dae_data(
    train_norm: np.ndarray, dev_norm: np.ndarray | None, norm: motion.NormStats, dae_config
) -> dict:
    """Arrays the DAE stage consumes: normalized motion, the input-noise std and the de-norm
    scale."""
    std = train_norm.std(axis=0)
    if dae_config.noise_scope == "global":
        std = np.full_like(std, train_norm.std())
    return {
        "train": jnp.asarray(train_norm),
        "dev": jnp.asarray(dev_norm if dev_norm is not None else train_norm[:1]),
        "noise_std": jnp.asarray(dae_config.noise_std * std, jnp.float32),
        "scale": jnp.asarray(np.asarray(norm.max_abs) + 1e-8, jnp.float32),
    }


def dae_data_like(motion_dim: int) -> dict:
    """A DAE data dict of the right structure and dtypes (one frame), for abstract restores."""
    zeros = np.zeros((1, motion_dim), np.float32)
    ones = np.ones((motion_dim,), np.float32)
    return {"train": zeros, "dev": zeros, "noise_std": ones * 0, "scale": ones}


def decodes_outputs(config) -> bool:
    """Whether the speech stage decodes SpeechE's codes with the frozen MotionD before its loss
    (``speech.loss_space = "motion"``, the proposed model only)."""
    return config.model == "proposed" and config.speech.get("loss_space", "code") == "motion"


def speech_data(
    train: data_lib.WindowedSet,
    targets: jax.Array,
    dev: data_lib.WindowedSet | None = None,
    dev_targets: jax.Array | None = None,
    decoder=None,
) -> dict:
    """Arrays the speech stage consumes: padded features, window starts and targets per split,
    and each training frame's file bounds (``WindowedSet.file_bounds``, for runs batching).

    Targets are (N, out) shared or (S, N, out) per seed (DAE codes). Without a dev split the
    first training window stands in (the stage then reports the training loss as dev loss).
    ``decoder``: each seed's DAE parameters (stacked), for a stage that decodes its outputs.
    """
    if dev is None:
        dev, dev_targets = train, targets[..., :1, :]
        dev_starts = train.starts[:1]
    else:
        dev_starts = dev.starts
    file_first, file_last = train.file_bounds()
    return {
        "padded": jnp.asarray(train.padded),
        "starts": jnp.asarray(train.starts),
        "targets": jnp.asarray(targets),
        "file_first": jnp.asarray(file_first),
        "file_last": jnp.asarray(file_last),
        "dev_padded": jnp.asarray(dev.padded),
        "dev_starts": jnp.asarray(dev_starts),
        "dev_targets": jnp.asarray(dev_targets),
        **({"decoder": decoder} if decoder is not None else {}),
    }


def speech_data_like(
    context: int,
    feature_dim: int,
    out_dim: int,
    seeds: int | None = None,
    future: int | None = None,
    decoder_seeds: int | None = None,
) -> dict:
    """A speech data dict of the right structure (one window of ``context`` past and ``future``
    future frames); per-seed targets if ``seeds``; with ``decoder_seeds`` a stand-in per-seed
    ``decoder`` entry (for a stage that decodes its outputs; its init never reads it)."""
    item = {
        "speech": np.zeros((1, feature_dim), np.float32),
        "silence": np.zeros((feature_dim,), np.float32),
        "motion": np.zeros((1, 1), np.float32),
    }
    split = data_lib.build_windowed_set(["shape"], [item], context, future)
    shape = (1, out_dim) if seeds is None else (seeds, 1, out_dim)
    targets = np.zeros(shape, np.float32)
    decoder = None if decoder_seeds is None else np.zeros((decoder_seeds,), np.float32)
    return speech_data(split, targets, split, targets, decoder)


def dae_codes(config, dae_variables: dict, motion_norm: np.ndarray) -> jax.Array:
    """(S, N, code) DAE codes of normalized motion for every seed's own DAE.

    One seed after another (``lax.map``), so a seed's codes are the same program's output
    whatever the seed count: a process holding one seed of a several-process run computes the
    codes that a single process holding all seeds does, bit for bit (a ``vmap`` batches the
    matmul and rounds differently with the count)."""
    model = models.dae_model(config)
    encode = lambda v: model.apply(
        v, jnp.asarray(motion_norm), train=False, method=models.MotionAutoencoder.encode
    )
    return jax.jit(lambda variables: jax.lax.map(encode, variables))(dae_variables)
