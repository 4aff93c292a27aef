"""The sampled speech-to-motion model: conditional flow matching in the DAE's motion-code space.

Why this family: a rectified flow (conditional flow matching with straight noise → data paths)
trains with one regression loss (no adversary, no codebook, no ELBO weighting), samples in a few
Euler steps (1 step is the conditional mean, i.e. a regressor; more steps add the variation the
speech leaves open), and needs only an explicit noise key to be reproducible bit for bit. It sits
on the paper's representation learning: it generates MotionE codes that the frozen MotionD
decodes, so the DAE is the latent space.

What it generates is a chunk's codes *relative to the last frame before it* (the anchor; at a
file's start, where there is none, the training codes' mean), scaled by the training set's
statistics of those offsets (``sampling.offsets``: whitened as a whole chunk, or per chunk
position and code dimension; :func:`offset_statistics`): the noise then lives at the scale of the
motion's change over a chunk, not of the whole pose, so a sample is smooth where the motion is
and an untrained direction cannot throw the pose across the code space (measured: the absolute
codes at the same training budget sampled nearly independent frames, 60 × the truth's jerk).
The statistics (codes' mean and std, the offsets') travel with the checkpoint.

The model (:class:`FlowModel`) generates ``sampling.chunk`` frames at a time, conditioned on

- the speech: a SpeechE-like encoder (:class:`gesture_jax.models.SpeechEncoder`, ``config.speech``
  sizes) gives one vector per frame from that frame's context window (for a chunk, its windows as
  one run of consecutive windows, ``SpeechEncoder.runs``);
- the motion so far: the codes of the ``sampling.previous`` (≥ 1) frames before the chunk (a
  validity flag per frame: none exist at a file's start), the last of them also the anchor. In
  training they are the true codes with a little noise (``sampling.previous_noise`` code stds),
  so the sampler's own slightly-off frames are inside the training distribution.

The sampler (:func:`sample_codes`) runs chunk after chunk; chunk c's starting noise is drawn from
``fold_in(key, c)``, so a frame's sample depends only on the key, the speech up to its chunk's
look-ahead and the earlier chunks: padding a sequence (length buckets) or streaming it chunk by
chunk gives the same frames.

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
from flax import linen as nn

from gesture_jax import data as data_lib
from gesture_jax import models, stages
from gesture_jax.errors import ConfigError

Array = jax.Array
TIME_FREQUENCIES = 16  # sinusoidal features of the flow time τ
DEV_KEY = 7  # folded into a seed's stage key: the one noise draw of every epoch's dev loss
# Training chunks per whitened dimension that "pca" needs: with N chunks in p dimensions the
# smallest eigenvalues of a white bulk come out low by up to (1 − √(p/N))² (Marchenko–Pastur),
# so at N = 10 p the whitened noise along them is at most 1 / (1 − √0.1) ≈ 1.46 × its size
WHITENING_CHUNKS_PER_DIM = 10
OFFSET_STATISTICS = {"std": ("offset_std",), "pca": ("offset_basis", "offset_inverse")}


def is_sampled(config) -> bool:
    """Whether a config describes the sampled model (it has a ``sampling`` group)."""
    return "sampling" in config


class FlowModel(nn.Module):
    """Velocity field v(x_τ, τ | speech, previous codes) over a chunk of standardised codes.

    Variables: ``params`` (the speech encoder as ``encoder``, the velocity MLP) and
    ``batch_stats`` (the encoder's BatchNorm statistics, and ``code_mean`` / ``code_std`` (C,):
    the training codes' per-dimension statistics, and those of their offsets from the anchor:
    ``offset_std`` (chunk, C), or with ``offsets="pca"`` ``offset_basis`` and ``offset_inverse``
    (chunk·C, chunk·C); set once by :func:`flow_stage`'s init).
    """

    code_dim: int
    chunk: int
    previous: int
    hidden: int
    blocks: int
    encoder: models.SpeechEncoder
    offsets: str = "std"  # the flow's space: offsets per (frame, dim) std, or "pca"-whitened

    def setup(self):
        c, n = self.code_dim, self.chunk * self.code_dim
        self.code_mean = self.variable("batch_stats", "code_mean", jnp.zeros, (c,))
        self.code_std = self.variable("batch_stats", "code_std", jnp.ones, (c,))
        if self.offsets == "pca":
            eye = lambda shape: jnp.eye(shape[0])
            self.offset_basis = self.variable("batch_stats", "offset_basis", eye, (n, n))
            self.offset_inverse = self.variable("batch_stats", "offset_inverse", eye, (n, n))
        else:
            self.offset_std = self.variable("batch_stats", "offset_std", jnp.ones, (self.chunk, c))
        self.time_in = nn.Dense(self.hidden)
        self.input = nn.Dense(self.hidden)
        self.norms = [nn.LayerNorm() for _ in range(self.blocks)]
        self.films = [nn.Dense(2 * self.hidden) for _ in range(self.blocks)]
        self.inner = [nn.Dense(self.hidden) for _ in range(self.blocks)]
        self.outer = [nn.Dense(self.hidden) for _ in range(self.blocks)]
        self.out_norm = nn.LayerNorm()
        self.out = nn.Dense(self.chunk * c, kernel_init=nn.initializers.zeros)
        # v = MLP + g(τ) ⊙ x: the part of the velocity linear in x (for Gaussian data all of it,
        # −x₀'s share) needs no pass through the MLP's width, which is below chunk × C at the
        # paper's sizes (measured: without it samples kept most of their noise)
        self.skip = nn.Dense(self.chunk * c, kernel_init=nn.initializers.zeros)

    def standardize(self, codes: Array) -> Array:
        """Codes (…, C) in code stds about the mean: how the previous frames are read."""
        return (codes - self.code_mean.value) / self.code_std.value

    def anchor(self, prev: Array, valid: Array) -> Array:
        """(…, P, C) previous codes, (…, P) flags → (…, C): the last one, or the codes' mean."""
        return jnp.where(valid[..., -1:] > 0, prev[..., -1, :], self.code_mean.value)

    def to_offsets(self, chunk: Array, anchor: Array) -> Array:
        """A chunk's codes (…, chunk, C) → the flow's space: offsets from the anchor (…, C)."""
        offsets = chunk - anchor[..., None, :]
        if self.offsets == "pca":
            flat = offsets.reshape(*offsets.shape[:-2], -1) @ self.offset_inverse.value.T
            return flat.reshape(offsets.shape)
        return offsets / self.offset_std.value

    def from_offsets(self, x: Array, anchor: Array) -> Array:
        if self.offsets == "pca":
            x = (x.reshape(*x.shape[:-2], -1) @ self.offset_basis.value.T).reshape(x.shape)
            return anchor[..., None, :] + x
        return anchor[..., None, :] + x * self.offset_std.value

    def speech_runs(self, frames: Array, train: bool) -> Array:
        """(B, chunk + window − 1, D) distinct frames of a chunk's windows → (B, chunk, cond)."""
        return self.encoder.runs(frames, self.chunk, train)

    def velocity(self, x, tau, cond, prev, valid) -> Array:
        """x (B, chunk, C) at flow times tau (B,), speech cond (B, chunk, E), previous codes
        (B, P, C) with flags valid (B, P) → velocity (B, chunk, C)."""
        b = x.shape[0]
        freqs = jnp.exp(jnp.linspace(0.0, jnp.log(1000.0), TIME_FREQUENCIES))
        angle = tau[:, None] * freqs[None, :]
        t_emb = nn.silu(self.time_in(jnp.concatenate([jnp.sin(angle), jnp.cos(angle)], -1)))
        flat = lambda a: a.reshape(b, -1)
        prev = self.standardize(prev) * valid[..., None]
        h = self.input(jnp.concatenate([flat(x), flat(cond), flat(prev), valid], axis=-1))
        for norm, film, inner, outer in zip(self.norms, self.films, self.inner, self.outer):
            scale, shift = jnp.split(film(t_emb), 2, axis=-1)
            r = inner(norm(h)) * (1.0 + scale) + shift
            h = h + outer(nn.silu(r))
        out = self.out(nn.silu(self.out_norm(h))) + self.skip(t_emb) * flat(x)
        return out.reshape(x.shape)

    def __call__(self, frames, x, tau, prev, valid, train: bool) -> Array:
        """The velocity of a batch of training chunks from their speech frames."""
        return self.velocity(x, tau, self.speech_runs(frames, train), prev, valid)


def flow_model(config: ml_collections.ConfigDict) -> FlowModel:
    """The flow model a sampled config describes (``config.sampling``, ``config.speech``)."""
    s = config.sampling
    return FlowModel(
        code_dim=int(config.dae.code_size),
        chunk=int(s.chunk),
        previous=int(s.previous),
        hidden=int(s.hidden),
        blocks=int(s.blocks),
        encoder=models.speech_model(config, int(s.cond)),
        offsets=str(s.offsets),
    )


def encoder_variables(variables: dict) -> dict:
    """The speech encoder's own variables out of a flow model's (for per-frame inference)."""
    return {
        "params": variables["params"]["encoder"],
        "batch_stats": variables["batch_stats"]["encoder"],
    }


def flow_loss(x1: Array, v: Array, x0: Array) -> Array:
    """Per-chunk flow-matching loss: mean squared error of the velocity against x₁ − x₀."""
    return jnp.mean(jnp.square(v - (x1 - x0)), axis=(-2, -1))


def _interpolate(x0, x1, tau):
    return (1.0 - tau[:, None, None]) * x0 + tau[:, None, None] * x1


# ----------------------------------------------------------------------------- the sampler


def euler(velocity, x0: Array, steps: int) -> Array:
    """Integrate dx/dτ = velocity(x, τ) from τ = 0 to 1 in ``steps`` equal Euler steps."""
    dt = 1.0 / steps

    def step(i, x):
        tau = jnp.full((x.shape[0],), i * dt, x.dtype)
        return x + dt * velocity(x, tau)

    return jax.lax.fori_loop(0, steps, step, x0)


def sample_codes(model: FlowModel, variables: dict, cond: Array, key: Array, steps: int) -> Array:
    """Sample codes for a sequence: per-frame speech encodings (T, E), T a multiple of the chunk,
    one PRNG key → (T, C) MotionE codes, chunk after chunk (:func:`sample_chunk`).

    Chunk c starts from ``normal(fold_in(key, c))``; it is conditioned on the last
    ``previous`` frames sampled before it (none, flagged invalid, at the start)."""
    L = model.chunk
    n = cond.shape[0] // L

    def chunk(carry, c):
        cond_c = jax.lax.dynamic_slice_in_dim(cond, c * L, L)
        x, *carry = sample_chunk(model, variables, cond_c, *carry, key, c, steps)
        return tuple(carry), x

    _, x = jax.lax.scan(chunk, first_carry(model, cond.dtype), jnp.arange(n))
    return x.reshape(n * L, model.code_dim)


def first_carry(model: FlowModel, dtype) -> tuple[Array, Array]:
    """The sampler's state before a sequence's first chunk: previous codes (P, C), all flagged
    invalid (P,)."""
    return jnp.zeros((model.previous, model.code_dim), dtype), jnp.zeros((model.previous,), dtype)


def sample_chunk(
    model: FlowModel,
    variables: dict,
    cond_c: Array,
    prev: Array,
    valid: Array,
    key: Array,
    c: Array,
    steps: int,
) -> tuple[Array, Array, Array]:
    """Chunk ``c`` of a sequence (the sampler's one step, offline and streamed): its frames'
    speech encodings (chunk, E), the previous codes (P, C) and their flags (P,) → its codes
    (chunk, C) and the next chunk's previous codes and flags. Starts from
    ``normal(fold_in(key, c))``."""
    L, P, C = model.chunk, model.previous, model.code_dim
    x0 = jax.random.normal(jax.random.fold_in(key, c), (1, L, C), cond_c.dtype)
    v = lambda x, tau: model.apply(
        variables, x, tau, cond_c[None], prev[None], valid[None], method="velocity"
    )
    anchor = model.apply(variables, prev, valid, method="anchor")
    x = model.apply(variables, euler(v, x0, steps)[0], anchor, method="from_offsets")
    prev = jnp.concatenate([prev, x])[-P:]
    valid = jnp.concatenate([valid, jnp.ones((L,), valid.dtype)])[-P:]
    return x, prev, valid


def sequence_conditions(model: FlowModel, variables: dict, padded: Array, window: int) -> Array:
    """Per-frame speech encodings of a padded sequence (T + window − 1, D), T a multiple of the
    chunk → (T, E), one chunk after another (:func:`chunk_conditions`)."""
    L = model.chunk
    n = (padded.shape[0] - window + 1) // L
    rows = lambda c: jax.lax.dynamic_slice_in_dim(padded, c * L, L + window - 1)
    out = jax.lax.map(lambda c: chunk_conditions(model, variables, rows(c), window), jnp.arange(n))
    return out.reshape(n * L, -1)


def chunk_conditions(model: FlowModel, variables: dict, frames: Array, window: int) -> Array:
    """One chunk's speech encodings (chunk, E) from its windows' distinct padded frames
    (chunk + window − 1, D). Offline and streamed encodings both come from this one call at this
    one shape: a matrix product's row can round differently with the number of rows beside it
    (measured on XLA's CPU backend), and a sampler conditioned on its own output would carry such
    a difference on."""
    return models.encode_sequence(
        model.encoder, encoder_variables(variables), frames, window=window
    )


# ----------------------------------------------------------------------------- the stage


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
    model = flow_model(config)
    width = data_lib.window_width(config.data.context, data_lib.future_frames(config.data))
    chunk, previous = int(s.chunk), int(s.previous)
    dev_starts = d["dev_chunk_starts"]

    def dev_sum(idx, m):
        frames, x1, prev, valid = _gather(d, "dev_", dev_starts[idx], chunk, previous, width)
        one = lambda i: _draws(jax.random.fold_in(key, i), 1, chunk, previous, model.code_dim)
        x0, tau, noise = (a[:, 0] for a in jax.vmap(one)(idx))
        x1, prev = _targets(model, variables, x1, prev, valid, noise, s.previous_noise)
        v = model.apply(variables, frames, _interpolate(x0, x1, tau), tau, prev, valid, False)
        return jnp.sum(m * flow_loss(x1, v, x0))

    return stages.batched_mean(dev_sum, dev_starts.shape[0], min(batch, dev_starts.shape[0]))


def flow_stage(config: ml_collections.ConfigDict, num_train: int, num_dev: int) -> stages.Stage:
    """The sampled model's training stage for one seed (``num_train`` / ``num_dev`` chunk starts,
    :func:`chunk_starts`); data from :func:`flow_data`. Its dev loss: :func:`dev_loss` with the
    seed's ``fold_in(key, DEV_KEY)``, the same draws every epoch."""
    s = config.sampling
    model = flow_model(config)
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
            _interpolate(x0, x1, tau),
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
