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
position and code dimension; :func:`gesture_jax.flow_training.offset_statistics`): the noise
then lives at the scale of the motion's change over a chunk, not of the whole pose, so a sample
is smooth where the motion is and an untrained direction cannot throw the pose across the code
space (measured: the absolute codes at the same training budget sampled nearly independent
frames, 60 × the truth's jerk).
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

Training: :mod:`gesture_jax.flow_training`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
from flax import linen as nn

from gesture_jax import models

Array = jax.Array
TIME_FREQUENCIES = 16  # sinusoidal features of the flow time τ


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
    temperature: float = 1.0  # the sampler's starting noise std (training's is 1)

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
        temperature=float(s.temperature),
    )


def encoder_variables(variables: dict) -> dict:
    """The speech encoder's own variables out of a flow model's (for per-frame inference)."""
    return {
        "params": variables["params"]["encoder"],
        "batch_stats": variables["batch_stats"]["encoder"],
    }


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
    ``temperature × normal(fold_in(key, c))``: below 1 the samples keep nearer the flow's
    likelier paths (measured on the demo corpus: closer to the data's distribution and to the
    speech, a little less varied; experiments/results/sampled_demo/temperature.md)."""
    L, P, C = model.chunk, model.previous, model.code_dim
    x0 = model.temperature * jax.random.normal(jax.random.fold_in(key, c), (1, L, C), cond_c.dtype)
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
