"""The system's training stages, the DAE and the speech network, and the data they consume.

Each stage is a :class:`gesture_jax.runner.Stage` (pure functions of one seed; all seeds train in
one compiled call, :func:`gesture_jax.runner.make_runner`); its data is one dict, built by
:func:`dae_data` / :func:`speech_data`. Which stages a config trains, built how, is
:mod:`gesture_jax.system`. The runner's names are re-exported here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from gesture_jax import data as data_lib
from gesture_jax import models, motion
from gesture_jax.runner import (  # noqa: F401 (the stage API, re-exported)
    STAGE_IDS,
    Stage,
    StageState,
    adam,
    batched_mean,
    finish_epoch,
    make_runner,
    new_state,
    resolve_seed_group,
    restore_target,
    seed_keys,
    shape,
    shuffled_batches,
    step_key,
    stop_reason,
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
        example=lambda seeds, feature_dim, motion_dim: {"train": shape(1, motion_dim)},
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
        example=lambda seeds, feature_dim, motion_dim: {
            "padded": shape(width, feature_dim),
            "starts": shape(1, dtype=jnp.int32),
        },
    )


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
