"""The sampled model's training stage (:func:`flow_stage`) and its data (:func:`flow_data`).

Training is a stage like the others (:func:`flow_stage`, seeds in one compiled call through
:func:`gesture_jax.stages.make_runner`): the loss is the flow-matching MSE between the network's
velocity at ``x_τ = (1 − τ) x₀ + τ x₁`` and ``x₁ − x₀`` (x₀ ~ N(0, I), τ ~ U(0, 1)); the dev loss
is the same on the dev split with one fixed draw of x₀ and τ per seed, so epochs compare.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from gesture_jax import data as data_lib
from gesture_jax import sampling, stages
from gesture_jax.errors import ConfigError

Array = jax.Array
DEV_KEY = 7  # folded into a seed's stage key: the one noise draw of every epoch's dev loss
# Training chunks per whitened dimension that "pca" needs: with N chunks in p dimensions the
# smallest eigenvalues of a white bulk come out low by up to (1 − √(p/N))² (Marchenko–Pastur),
# so at N = 10 p the whitened noise along them is at most 1 / (1 − √0.1) ≈ 1.46 × its size
WHITENING_CHUNKS_PER_DIM = 10
OFFSET_STATISTICS = {"std": ("offset_std",), "pca": ("offset_basis", "offset_inverse")}


def flow_loss(x1: Array, v: Array, x0: Array) -> Array:
    """Per-chunk flow-matching loss: mean squared error of the velocity against x₁ − x₀."""
    return jnp.mean(jnp.square(v - (x1 - x0)), axis=(-2, -1))


def interpolate(x0: Array, x1: Array, tau: Array) -> Array:
    """The straight path's point x_τ = (1 − τ) x₀ + τ x₁ of each example (τ (B,))."""
    return (1.0 - tau[:, None, None]) * x0 + tau[:, None, None] * x1


def chunk_starts(split: data_lib.WindowedSet, chunk: int) -> np.ndarray:
    """(M,) int32 frames whose chunk of ``chunk`` frames lies inside their own file."""
    _, last = split.file_bounds()
    frames = np.arange(split.num_frames)
    return frames[frames + chunk - 1 <= last].astype(np.int32)


def flow_data(
    train: data_lib.WindowedSet,
    codes: Array,
    dev: data_lib.WindowedSet | None,
    dev_codes: Array | None,
    chunk: int,
    offsets: str,
) -> dict:
    """Arrays the flow stage consumes: padded speech features, window starts, chunk starts and
    each frame's file start per split, and each seed's MotionE codes (S, N, C) with their
    training mean and std (S, C) and the statistics of a chunk's offsets from the frame before it
    (chunks with one; :func:`offset_statistics`). Without a dev split the training split stands
    in."""
    codes = jnp.asarray(codes)
    if dev is None:
        dev, dev_codes = train, codes
    starts = chunk_starts(train, chunk)
    starts = starts[starts > train.file_bounds()[0][starts]]  # those with a frame before them
    if starts.size == 0:
        raise ValueError(f"no training file has {chunk + 1} frames")
    deltas = codes[:, starts[:, None] + np.arange(chunk)] - codes[:, starts - 1][:, :, None]
    out = {
        "code_mean": jnp.mean(codes, axis=1),
        "code_std": jnp.std(codes, axis=1) + 1e-6,
        **offset_statistics(deltas, offsets),
    }
    for prefix, split, c in (("", train, codes), ("dev_", dev, jnp.asarray(dev_codes))):
        starts = chunk_starts(split, chunk)
        if starts.size == 0:
            raise ValueError(f"no file of the {prefix or 'train_'}split has {chunk} frames")
        out |= {
            prefix + "padded": jnp.asarray(split.padded),
            prefix + "starts": jnp.asarray(split.starts),
            prefix + "chunk_starts": jnp.asarray(starts),
            prefix + "file_first": jnp.asarray(split.file_bounds()[0]),
            prefix + "codes": c,
        }
    return out


def offset_statistics(deltas: Array, offsets: str) -> dict:
    """(S, N, chunk, C) training chunks' offsets from their anchor → per seed what maps them to
    the flow's space: ``"std"``, their std (S, chunk, C) per frame and dimension; ``"pca"``, a
    whitening of the whole chunk, ``offset_basis`` = U √Λ and ``offset_inverse`` = √Λ⁻¹ Uᵀ
    (S, chunk·C, chunk·C) from the eigendecomposition U Λ Uᵀ of their second moment.

    Why whiten: a chunk's frames move together (its offsets are nearly a ramp), so per frame
    they are strongly correlated and the per-frame std leaves the flow to learn that from
    independent noise; where it falls short, the samples keep frame-to-frame noise (measured:
    within a chunk the samples' jerk was 2 × the truth's, across chunk boundaries less). Whitened,
    the starting noise already has the chunks' correlations, and a direction the data hardly
    uses (a frame-to-frame wiggle) gets noise at its own small scale. Eigenvalues are floored at
    1e-6 of the largest, so the inverse stays bounded. Too few chunks are refused
    (:data:`WHITENING_CHUNKS_PER_DIM`): from the test corpus's two training files the smallest
    eigenvalues came out so low that the dev chunks had 2.2 × the training second moment.
    Shrinking the estimate instead (Ledoit–Wolf, towards its mean eigenvalue) was measured and
    dropped: on the demo corpus it raised the 2-step samples' jerk from 1.82 to 1.96 and their
    FGD from 116 to 426, noise along the directions it had lifted."""
    if offsets == "std":
        return {"offset_std": jnp.std(deltas, axis=1) + 1e-6}
    flat = deltas.reshape(*deltas.shape[:2], -1)
    if flat.shape[1] < WHITENING_CHUNKS_PER_DIM * flat.shape[2]:
        raise ConfigError(
            "config.sampling.offsets",
            f"pca needs at least {WHITENING_CHUNKS_PER_DIM} training chunks per whitened dimension "
            f"({WHITENING_CHUNKS_PER_DIM * flat.shape[2]} for chunk × code size {flat.shape[2]}), "
            f"the training split has {flat.shape[1]}: use sampling.offsets=std or more speech",
        )
    moment = jnp.einsum("sni,snj->sij", flat, flat) / flat.shape[1]
    lam, u = jnp.linalg.eigh(moment)
    root = jnp.sqrt(jnp.maximum(lam, 1e-6 * lam[:, -1:]))
    return {
        "offset_basis": u * root[:, None, :],
        "offset_inverse": jnp.swapaxes(u, 1, 2) / root[:, :, None],
    }


def data_axes(offsets: str) -> dict:
    """Which of :func:`flow_data`'s arrays are per seed (0) and which shared (None)."""
    return {
        "code_mean": 0,
        "code_std": 0,
        **{name: 0 for name in OFFSET_STATISTICS[offsets]},
        "codes": 0,
        "dev_codes": 0,
        **{
            p + k: None
            for p in ("", "dev_")
            for k in ("padded", "starts", "chunk_starts", "file_first")
        },
    }


def _gather(d: dict, prefix: str, t: Array, chunk: int, previous: int, width: int):
    """A batch of chunks starting at frames ``t`` (B,): their speech frames (B, chunk + width − 1,
    D), codes (B, chunk, C), previous codes (B, P, C) and their validity (B, P)."""
    rows = d[prefix + "starts"][t][:, None] + jnp.arange(chunk + width - 1)
    frames = d[prefix + "padded"][rows]
    codes = d[prefix + "codes"]
    x1 = codes[t[:, None] + jnp.arange(chunk)]
    p = t[:, None] - previous + jnp.arange(previous)
    valid = (p >= d[prefix + "file_first"][t][:, None]).astype(codes.dtype)
    prev = codes[jnp.maximum(p, 0)]
    return frames, x1, prev, valid


def _targets(model, variables, x1, prev, valid, noise, previous_noise):
    """Noisy previous codes (``noise`` × ``previous_noise`` code stds) and the chunk's offsets
    from their anchor."""
    prev = prev + (previous_noise * variables["batch_stats"]["code_std"]) * noise
    anchor = model.apply(variables, prev, valid, method="anchor")
    return model.apply(variables, x1, anchor, method="to_offsets"), prev


def _draws(key, b: int, chunk: int, previous: int, code_dim: int):
    """One batch's flow noise x₀ (b, chunk, C), times τ (b,) and previous-code noise (b, P, C)."""
    k0, kt, kp = jax.random.split(key, 3)
    x0 = jax.random.normal(k0, (b, chunk, code_dim))
    return x0, jax.random.uniform(kt, (b,)), jax.random.normal(kp, (b, previous, code_dim))


def dev_loss(config, variables: dict, d: dict, key: Array, batch: int = 1024) -> Array:
    """The flow-matching loss over every dev chunk of :func:`flow_data` ``d`` (one seed's codes),
    example i's draws from ``fold_in(key, i)``: the same number whatever the batch."""
    s = config.sampling
    model = sampling.flow_model(config)
    width = data_lib.window_width(config.data.context, data_lib.future_frames(config.data))
    chunk, previous = int(s.chunk), int(s.previous)
    dev_starts = d["dev_chunk_starts"]

    def dev_sum(idx, m):
        frames, x1, prev, valid = _gather(d, "dev_", dev_starts[idx], chunk, previous, width)
        one = lambda i: _draws(jax.random.fold_in(key, i), 1, chunk, previous, model.code_dim)
        x0, tau, noise = (a[:, 0] for a in jax.vmap(one)(idx))
        x1, prev = _targets(model, variables, x1, prev, valid, noise, s.previous_noise)
        v = model.apply(variables, frames, interpolate(x0, x1, tau), tau, prev, valid, False)
        return jnp.sum(m * flow_loss(x1, v, x0))

    return stages.batched_mean(dev_sum, dev_starts.shape[0], min(batch, dev_starts.shape[0]))


def flow_stage(config: ml_collections.ConfigDict, num_train: int, num_dev: int) -> stages.Stage:
    """The sampled model's training stage for one seed (``num_train`` / ``num_dev`` chunk starts,
    :func:`chunk_starts`); data from :func:`flow_data`. Its dev loss: :func:`dev_loss` with the
    seed's ``fold_in(key, DEV_KEY)``, the same draws every epoch."""
    s = config.sampling
    model = sampling.flow_model(config)
    width = data_lib.window_width(config.data.context, data_lib.future_frames(config.data))
    chunk, previous = int(s.chunk), int(s.previous)
    tx = optax.adam(s.learning_rate, b1=0.9, b2=0.999, eps=1e-7)
    batch = min(int(s.batch_size), num_train)
    offset_shape = {"std": (chunk, model.code_dim), "pca": (chunk * model.code_dim,) * 2}

    def loss_fn(params, batch_stats, d, t, key):
        noise_key, drop_key = jax.random.split(key)
        frames, x1, prev, valid = _gather(d, "", t, chunk, previous, width)
        variables = {"params": params, "batch_stats": batch_stats}
        x0, tau, noise = _draws(noise_key, t.shape[0], chunk, previous, model.code_dim)
        x1, prev = _targets(model, variables, x1, prev, valid, noise, s.previous_noise)
        v, updates = model.apply(
            variables,
            frames,
            interpolate(x0, x1, tau),
            tau,
            prev,
            valid,
            train=True,
            rngs={"dropout": drop_key},
            mutable=["batch_stats"],
        )
        return jnp.mean(flow_loss(x1, v, x0)), updates["batch_stats"]

    def init(key, d):
        frames, x1, prev, valid = _gather(d, "", d["chunk_starts"][:1], chunk, previous, width)
        x1 = x1 - prev[:, -1:]  # the right shape (the values are not read)
        variables = model.init(
            {"params": jax.random.fold_in(key, 0)},
            frames,
            x1,
            jnp.zeros((1,)),
            prev,
            valid,
            train=False,
        )
        stats = dict(variables["batch_stats"])
        for name in ("code_mean", "code_std", *OFFSET_STATISTICS[model.offsets]):
            stats[name] = d[name]
        return stages.new_state(key, variables["params"], stats, tx, s.epochs)

    def epoch(state, d, shard_batch):
        def step(carry, idx):
            params, batch_stats, opt_state, n = carry
            k = stages.step_key(state.key, n)
            t = shard_batch(d["chunk_starts"][idx])
            (loss, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
                params, batch_stats, d, t, k
            )
            updates, opt_state = tx.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), batch_stats, opt_state, n + 1), loss

        batches = stages.shuffled_batches(state.key, state.epoch, num_train, batch)
        carry = (state.params, state.batch_stats, state.opt_state, state.step)
        (params, batch_stats, opt_state, n), losses = jax.lax.scan(step, carry, batches)
        variables = {"params": params, "batch_stats": batch_stats}
        dev = dev_loss(config, variables, d, jax.random.fold_in(state.key, DEV_KEY))
        return stages.finish_epoch(state, jnp.mean(losses), dev, params, batch_stats, opt_state, n)

    return stages.Stage(
        "flow",
        int(s.epochs),
        init,
        epoch,
        data_axes=data_axes(model.offsets),
        batch_size=batch,
        patience=int(s.patience),
        example=lambda seeds, feature_dim, motion_dim: {
            "padded": stages.shape(chunk + width, feature_dim),
            **{
                k: stages.shape(1, dtype=jnp.int32)
                for k in ("starts", "chunk_starts", "file_first")
            },
            "codes": stages.shape(seeds, chunk + 1, model.code_dim),
            "code_mean": stages.shape(seeds, model.code_dim),
            "code_std": stages.shape(seeds, model.code_dim),
            **{
                name: stages.shape(seeds, *offset_shape[model.offsets])
                for name in OFFSET_STATISTICS[model.offsets]
            },
        },
    )
