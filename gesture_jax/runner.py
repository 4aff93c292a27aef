"""The stage protocol and its runner: a training stage in pure functions of one seed, and
:func:`make_runner`, which trains N seeds of it in one compiled call.

A *stage* (the DAE, the speech network, the flow) is a pair of pure functions of one seed:
``init(key, data) -> StageState`` and ``epoch(state, data, shard_batch) -> state``.
:func:`make_runner` turns a stage into one jitted call that runs ``num_epochs`` epochs for all
seeds at once::

    train_epochs = jax.jit(jax.vmap(train_seed, in_axes=(0, data_axes, None)))

(on GPU/TPU; on CPU the same call runs the seeds one after another under ``lax.map``, see
:func:`resolve_seed_group`; with several devices the seeds are split over them, or each batch
when the seeds do not split evenly, see :mod:`gesture_jax.sharding`). ``num_epochs`` is a traced
loop bound, so the call compiles once whatever the chunk length, and the dataset is an argument
(never a closed-over constant). Every epoch's loss history lives in the state, so a checkpoint
holds everything needed to resume bitwise-identically and to rewrite the log.

Randomness: seed k's key is ``fold_in(PRNGKey(config.seed), k)``; each stage folds in its own id;
shuffles fold in the epoch, dropout/noise keys fold in the global step (:func:`step_key`).
The stages themselves are in :mod:`gesture_jax.stages` and :mod:`gesture_jax.sampling`.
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

from gesture_jax import sharding, threefry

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
    otherwise (see :func:`make_runner`). ``init`` depends on the data only through the shapes of
    the entries in ``example``, except for data it copies into the state (the flow's code
    statistics).
    """

    name: str
    epochs: int
    init: Callable[[jax.Array, dict], StageState]
    epoch: Callable[[StageState, dict, Callable[[jax.Array], jax.Array]], StageState]
    data_axes: dict
    batch_size: int
    patience: int = 0  # stop once no seed's dev loss improved for this many epochs (0: never)
    # (seeds, feature_dim, motion_dim) -> the shapes (jax.ShapeDtypeStruct) of the data entries
    # ``init`` reads, per-seed entries seed-leading: enough for an abstract state (restore_target)
    example: Callable[[int, int, int], dict] | None = None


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
    """``(init, train_epochs)`` jitted over stacked seeds: ``init(keys, data)`` and
    ``train_epochs(states, data, num_epochs)``.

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

    def train_seed(state, d, num_epochs):
        return jax.lax.fori_loop(0, num_epochs, lambda _, s: stage.epoch(s, d, shard_batch), state)

    group = resolve_seed_group(seed_group)
    per_seed = [k for k, axis in stage.data_axes.items() if axis == 0]
    vmapped = jax.vmap(train_seed, in_axes=(0, stage.data_axes, None))

    def train_seeds(states, d, num_epochs):
        seeds = jax.tree_util.tree_leaves(states)[0].shape[0]
        if group is None or group >= seeds * (1 if mesh is None else mesh.devices.size):
            return vmapped(states, d, num_epochs)
        shared = {k: v for k, v in d.items() if k not in per_seed}
        xs = (states, {k: d[k] for k in per_seed})
        if group == 1:
            return jax.lax.map(lambda x: train_seed(x[0], {**shared, **x[1]}, num_epochs), xs)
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
        train_seeds = jax.shard_map(
            train_seeds,
            mesh=mesh,
            in_specs=(P(axis), data_specs, P()),
            out_specs=P(axis),
            check_vma=False,
        )

    def init_seeds(keys, d):  # ``d``: the stage's data, or any part of it holding what init reads
        init_one = lambda key, x: stage.init(jax.random.fold_in(key, STAGE_IDS[stage.name]), x)
        return jax.vmap(init_one, in_axes=(0, {k: stage.data_axes[k] for k in d}))(keys, d)

    init = jax.jit(init_seeds)
    train_epochs = jax.jit(train_seeds, donate_argnums=(0,))
    return init, train_epochs


def shape(*dims: int, dtype=jnp.float32) -> jax.ShapeDtypeStruct:
    """One entry of a :attr:`Stage.example`."""
    return jax.ShapeDtypeStruct(dims, dtype)


def restore_target(stage: Stage, keys: jax.Array, feature_dim: int, motion_dim: int) -> StageState:
    """The abstract stacked state of ``stage`` for the seeds ``keys``: what a checkpoint of it
    restores into, from the stage's own ``init`` on its :attr:`Stage.example` (no data)."""
    init, _ = make_runner(stage)
    example = stage.example(int(keys.shape[0]), feature_dim, motion_dim)
    return jax.eval_shape(init, keys, example)
