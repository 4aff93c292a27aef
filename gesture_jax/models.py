"""Flax linen modules: the speech network (SpeechE / baseline) and the motion denoising autoencoder.

Keras conventions of the authors' code are kept: glorot-uniform kernels, zero biases, BatchNorm
momentum 0.99 / epsilon 1e-3 with statistics over batch × time for the per-frame layers, and a Keras
GRU with ``reset_after=False`` and an orthogonal recurrent kernel. (Keras rescales the batch
variance by n / (n − 1) before updating its moving variance; flax does not. With n = batch × 61 or
n = batch ≥ 128 the difference is below 1 %.)

The GRU's input projection is split from its recurrence, so at inference the per-frame stack and
the projection run once per frame of a sequence and only the recurrence runs per 61-frame window
(``SpeechEncoder.frame_projections``, ``SpeechEncoder.from_projections``, ``encode_sequence``);
training batches of runs of consecutive windows share them the same way (``SpeechEncoder.runs``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import linen as nn

Array = jax.Array
Dtype = Any

GATES = ("sigmoid", "hard_sigmoid")
DAE_INITS = ("glorot", "iva19_code")

glorot_uniform = nn.initializers.glorot_uniform()
zeros = nn.initializers.zeros


def hard_sigmoid(x: Array) -> Array:
    """Keras 2.2 ``hard_sigmoid``: clip(0.2·x + 0.5, 0, 1)."""
    return jnp.clip(0.2 * x + 0.5, 0.0, 1.0)


def recurrent_activation(gate: str) -> Callable[[Array], Array]:
    """The GRU gate nonlinearity by name: "sigmoid" (Keras 2.3) or "hard_sigmoid" (Keras 2.2)."""
    if gate == "sigmoid":
        return jax.nn.sigmoid
    if gate == "hard_sigmoid":
        return hard_sigmoid
    raise ValueError(f"unknown GRU gate {gate!r} (valid: {', '.join(GATES)})")


def keras_gru_step(
    recurrent_kernel: Array, h: Array, x_proj: Array, gate: str = "sigmoid"
) -> Array:
    """One Keras GRU step (``reset_after=False``) from a precomputed input projection.

    ``x_proj`` = x W + b, laid out [z | r | h̃] like the Keras kernel (…, 3H); ``recurrent_kernel``
    is U (H, 3H) in the same layout; ``h`` is the previous state (…, H). Returns the new state.
    """
    return _gru_step(*_kernel_blocks(recurrent_kernel), h, _gate_parts(x_proj), gate)


def _kernel_blocks(u: Array) -> tuple[Array, Array]:
    """U (H, 3H) → its [z | r] (H, 2H) and h̃ (H, H) blocks."""
    n = u.shape[0]
    return u[:, : 2 * n], u[:, 2 * n :]


def _gate_parts(x_proj: Array) -> tuple[Array, Array, Array]:
    """Input projections (…, 3H) → their z, r and h̃ parts, (…, H) each."""
    n = x_proj.shape[-1] // 3
    return x_proj[..., :n], x_proj[..., n : 2 * n], x_proj[..., 2 * n :]


def _gru_step(
    u_zr: Array, u_h: Array, h: Array, x_parts: tuple[Array, Array, Array], gate: str
) -> Array:
    """:func:`keras_gru_step` with U as its [z | r] (H, 2H) and h̃ (H, H) blocks and the input
    projection as its three (…, H) parts."""
    act = recurrent_activation(gate)
    n = h.shape[-1]
    xz, xr, xh = x_parts
    rec = h @ u_zr
    z = act(xz + rec[..., :n])
    r = act(xr + rec[..., n:])
    candidate = jnp.tanh(xh + (r * h) @ u_h)
    return z * h + (1.0 - z) * candidate


def _scan_step(gate: str, carry, x_parts):
    """``lax.scan`` body: carry (U_zr, U_h, h) → (U_zr, U_h, h')."""
    u_zr, u_h, h = carry
    return (u_zr, u_h, _gru_step(u_zr, u_h, h, x_parts, gate)), None


# Stable scan bodies (not per-call closures), so JAX reuses the traced scan across eager calls.
_SCAN_STEPS = {gate: functools.partial(_scan_step, gate) for gate in GATES}


class KerasGRU(nn.Module):
    """Keras GRU layer (``reset_after=False``) returning the last state.

    Parameters: ``input/kernel`` (D, 3H) glorot-uniform, ``input/bias`` (3H,) zero,
    ``recurrent_kernel`` (H, 3H) orthogonal; gate order [z, r, h̃] as in Keras.
    """

    features: int
    gate: str = "sigmoid"
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    def setup(self):
        recurrent_activation(self.gate)  # validate the name early
        self.input = nn.Dense(
            3 * self.features,
            kernel_init=glorot_uniform,
            bias_init=zeros,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
        )
        self.recurrent_kernel = self.param(
            "recurrent_kernel",
            nn.initializers.orthogonal(),
            (self.features, 3 * self.features),
            self.param_dtype,
        )

    def project(self, x: Array) -> Array:
        """Input projection x W + b for every frame at once: (…, D) → (…, 3H)."""
        return self.input(x)

    def recur(self, x_proj: Array, time_major: bool = False) -> Array:
        """Scan the recurrence over projected frames from a zero state: (B, T, 3H) → (B, H).

        ``time_major=True`` takes (T, B, 3H), the layout ``lax.scan`` iterates over, and saves
        the transposes of the (B, T, 3H) projections and of their gradient.
        """
        dtype = self.dtype or x_proj.dtype
        u = self.recurrent_kernel.astype(dtype)
        xs = x_proj.astype(dtype) if time_major else jnp.moveaxis(x_proj.astype(dtype), -2, 0)
        h0 = jnp.zeros(xs.shape[1:-1] + (self.features,), dtype)
        # Both are split into their gate blocks once, outside the loop: U, so that the backward
        # pass accumulates the blocks' gradients directly instead of padding each step's slice
        # gradient to (H, 3H); the projections, so that each step reads contiguous (B, H) blocks.
        (_, _, h_last), _ = jax.lax.scan(
            _SCAN_STEPS[self.gate], (*_kernel_blocks(u), h0), _gate_parts(xs)
        )
        return h_last

    def recur_windows(self, frame_proj: Array, starts: Array, window: int) -> Array:
        """The recurrence over the windows ``frame_proj[s : s + window]`` for every s in ``starts``:
        (T, 3H) projected frames, (B,) starts → (B, H) last states.

        Equal to ``recur`` on the gathered (B, window, 3H) windows, but each step gathers its
        (B, H) rows from the small per-frame arrays itself, so the windows are never copied out.
        """
        return self._recur_reading(
            frame_proj,
            starts.shape,
            lambda parts, t: tuple(p[starts + t] for p in parts),
            jnp.arange(window, dtype=starts.dtype),
        )

    def recur_runs(self, frame_proj: Array, run_length: int, window: int) -> Array:
        """The recurrence over runs of consecutive windows: (L, R, 3H) time-major projected
        frames, L = run_length + window − 1 → (run_length, R, H) last states; window j of run r
        covers frames j … j + window − 1.

        Step t reads the contiguous slice ``frame_proj[t : t + run_length]``, so no window is
        copied out and the backward pass adds each step's gradient into that slice.
        """
        return self._recur_reading(
            frame_proj,
            (run_length,) + frame_proj.shape[1:-1],
            lambda parts, t: tuple(
                jax.lax.dynamic_slice_in_dim(p, t, run_length, axis=0) for p in parts
            ),
            jnp.arange(window),
        )

    def _recur_reading(self, frame_proj: Array, batch_shape, read, steps: Array) -> Array:
        """The recurrence from zero states of ``batch_shape``: step t's gate inputs are
        ``read(parts, t)``, ``parts`` the z / r / h̃ blocks of ``frame_proj``; → the last states."""
        dtype = self.dtype or frame_proj.dtype
        u = self.recurrent_kernel.astype(dtype)
        parts = _gate_parts(frame_proj.astype(dtype))
        gate = self.gate

        def step(carry, t):
            u_zr, u_h, h = carry
            return (u_zr, u_h, _gru_step(u_zr, u_h, h, read(parts, t), gate)), None

        h0 = jnp.zeros(tuple(batch_shape) + (self.features,), dtype)
        (_, _, h_last), _ = jax.lax.scan(step, (*_kernel_blocks(u), h0), steps)
        return h_last

    def __call__(self, x: Array) -> Array:
        """Sequence (B, T, D) → last state (B, H)."""
        return self.recur(self.project(x))


class SpeechEncoder(nn.Module):
    """Speech network (SpeechE, and the baseline with ``out_dim`` = 384): (B, 61, D) → (B, out_dim).

    3 × [per-frame Dense(hidden) → BatchNorm → ReLU → Dropout] → GRU(hidden), last state →
    BatchNorm → ReLU → Dropout → Dense(out_dim). Dropout draws from the "dropout" rng collection;
    BatchNorm statistics live in "batch_stats".

    Two options beyond the paper (both off by default): ``input_norm`` standardises each input
    feature with BatchNorm statistics (no scale or shift: raw MFCCs differ in scale by orders of
    magnitude), and ``centre_taps`` = k feeds the head, beside the GRU's last state, the per-frame
    GRU input projections of the window's centre frame (index ``centre``) and the k − 1 frames
    after it, so the timing of a syllable at the current frame reaches the output directly
    instead of through the rest of the recurrence.
    """

    out_dim: int
    hidden: int = 256
    dropout: float = 0.1
    gate: str = "sigmoid"
    input_norm: bool = False
    centre_taps: int = 0
    centre: int = 0
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    def setup(self):
        def dense(features, use_bias=True):
            return nn.Dense(
                features,
                use_bias=use_bias,
                kernel_init=glorot_uniform,
                bias_init=zeros,
                dtype=self.dtype,
                param_dtype=self.param_dtype,
            )

        def batch_norm():
            return nn.BatchNorm(
                momentum=0.99, epsilon=1e-3, dtype=self.dtype, param_dtype=self.param_dtype
            )

        # No bias before BatchNorm (Keras has one): BN cancels it, so its gradient is zero up to
        # rounding and Adam would turn that rounding noise into ±learning-rate steps.
        if self.input_norm:
            self.input_bn = nn.BatchNorm(
                momentum=0.99,
                epsilon=1e-3,
                use_scale=False,
                use_bias=False,
                dtype=self.dtype,
                param_dtype=self.param_dtype,
            )
        self.frame_dense = [dense(self.hidden, use_bias=False) for _ in range(3)]
        self.frame_bn = [batch_norm() for _ in range(3)]
        self.gru = KerasGRU(self.hidden, self.gate, dtype=self.dtype, param_dtype=self.param_dtype)
        self.head_bn = batch_norm()
        self.out = dense(self.out_dim)
        self.drop = nn.Dropout(self.dropout)

    def _dropout(self, x: Array, train: bool, time_major: bool = False) -> Array:
        """``self.drop``; with ``time_major`` x is (T, B, H) and gets the mask that the same
        key gives the (B, T, H) layout, so both layouts train identically."""
        if not time_major or not train or self.dropout == 0.0 or self.dropout == 1.0:
            return self.drop(x, deterministic=not train)
        keep = 1.0 - self.dropout
        mask = jax.random.bernoulli(
            self.drop.make_rng("dropout"), p=keep, shape=(x.shape[1], x.shape[0]) + x.shape[2:]
        )
        return jax.lax.select(jnp.swapaxes(mask, 0, 1), x / keep, jnp.zeros_like(x))

    def _project(
        self, x: Array, train: bool, time_major: bool = False, mask: Array | None = None
    ) -> Array:
        """Per-frame stack and GRU input projection: (…, D) → (…, 3H); training BatchNorm
        statistics over the frames where ``mask`` (broadcastable to x; None: all)."""
        if self.input_norm:
            x = self.input_bn(x, use_running_average=not train, mask=mask)
        for dense, bn in zip(self.frame_dense, self.frame_bn):
            x = bn(dense(x), use_running_average=not train, mask=mask)
            x = self._dropout(nn.relu(x), train, time_major)
        return self.gru.project(x)

    def _head(
        self, h: Array, train: bool, mask: Array | None = None, taps: Array | None = None
    ) -> Array:
        """Output head on the GRU's last states (…, H), with the centre taps (…, k, 3H) when
        ``centre_taps`` > 0."""
        if self.centre_taps:
            h = jnp.concatenate([h, taps.reshape(taps.shape[:-2] + (-1,))], axis=-1)
        h = self.head_bn(h, use_running_average=not train, mask=mask)
        h = self.drop(nn.relu(h), deterministic=not train)
        return self.out(h)

    def frame_projections(self, frames: Array) -> Array:
        """Inference-mode projections of single frames: (T, D) → (T, 3H), one per frame."""
        return self._project(frames, train=False)

    def from_projections(
        self, proj_windows: Array, train: bool = False, time_major: bool = False
    ) -> Array:
        """GRU recurrence and output head on projected windows: (B, 61, 3H) → (B, out_dim)
        (``time_major``: (61, B, 3H))."""
        taps = None
        if self.centre_taps:
            taps = jax.lax.slice_in_dim(
                proj_windows,
                self.centre,
                self.centre + self.centre_taps,
                axis=0 if time_major else -2,
            )
            taps = jnp.moveaxis(taps, 0, -2) if time_major else taps
        return self._head(self.gru.recur(proj_windows, time_major=time_major), train, taps=taps)

    def from_frame_projections(self, frame_proj: Array, starts: Array, window: int) -> Array:
        """Inference outputs of the windows ``frame_proj[s : s + window]``, s in ``starts``:
        (T, 3H) frame projections, (B,) starts → (B, out_dim) (see ``KerasGRU.recur_windows``)."""
        taps = None
        if self.centre_taps:
            taps = frame_proj[starts[:, None] + self.centre + jnp.arange(self.centre_taps)]
        h = self.gru.recur_windows(frame_proj, starts, window)
        return self._head(h, train=False, taps=taps)

    def runs(
        self,
        frames: Array,
        run_length: int,
        train: bool,
        frame_mask: Array | None = None,
        window_mask: Array | None = None,
    ) -> Array:
        """Outputs of runs of consecutive windows from their distinct frames: (R, L, D) frames,
        L = run_length + window − 1 → (R, run_length, out_dim); window j of run r covers
        ``frames[r, j : j + window]`` (training with ``speech.batching = "runs"``).

        The per-frame stack and the GRU input projection run once per frame: in training its
        BatchNorm statistics are over the frames where ``frame_mask`` (R, L), and each frame gets
        one dropout mask, shared by every window that reads it. The recurrence and the head run
        per window, the head's statistics over the windows where ``window_mask`` (R, run_length).
        Time-major inside, like ``__call__``.
        """
        time_major_mask = lambda m: None if m is None else jnp.swapaxes(m, 0, 1)[..., None]
        proj = self._project(jnp.swapaxes(frames, 0, 1), train, mask=time_major_mask(frame_mask))
        h = self.gru.recur_runs(proj, run_length, frames.shape[1] - run_length + 1)
        taps = None
        if self.centre_taps:  # window j's centre frame is j + centre: (run_length, R, k, 3H)
            taps = jnp.stack(
                [
                    proj[self.centre + k : self.centre + k + run_length]
                    for k in range(self.centre_taps)
                ],
                axis=-2,
            )
        out = self._head(h, train, mask=time_major_mask(window_mask), taps=taps)
        return jnp.swapaxes(out, 0, 1)

    def __call__(self, x: Array, train: bool) -> Array:
        """Context windows (B, 61, D) → outputs (B, out_dim).

        Runs time-major inside: the (B, 61, D) input is transposed (D is small) so that the
        per-frame stack produces the GRU's (61, B, 3H) scan layout directly.
        """
        if x.ndim != 3:
            return self.from_projections(self._project(x, train), train=train)
        proj = self._project(jnp.swapaxes(x, 0, 1), train, time_major=True)
        return self.from_projections(proj, train=train, time_major=True)


def encode_sequence(
    model: SpeechEncoder,
    variables,
    padded_frames: Array,
    *,
    window: int,
    batch_size: int | None = None,
) -> Array:
    """Inference outputs for every window of a padded sequence: (T + window − 1, D) → (T, out_dim).

    Window t covers padded frames t … t + window − 1. Frame projections are computed once per
    frame; only the recurrence and head run per window, each recurrence step gathering its rows
    from the per-frame projections (``SpeechEncoder.from_frame_projections``). ``batch_size``
    bounds memory by running the windows in chunks under ``lax.map`` (None: all at once).
    Equal to ``model.apply(variables, windows, train=False)``; jit-friendly (static shapes).
    """
    proj = model.apply(variables, padded_frames, method="frame_projections")
    n = proj.shape[0] - window + 1
    if n < 1:
        raise ValueError(f"need at least {window} padded frames, got {proj.shape[0]}")
    size = n if batch_size is None else min(batch_size, n)
    chunks = -(-n // size)
    starts = jnp.minimum(jnp.arange(chunks * size), n - 1).reshape(chunks, size)

    def run(chunk_starts):
        return model.apply(variables, proj, chunk_starts, window, method="from_frame_projections")

    out = jax.lax.map(run, starts)
    return out.reshape(chunks * size, -1)[:n]


class _DropoutTanhDense(nn.Module):
    """Dropout on the input, then tanh(x W + b); width from the call or from an existing kernel."""

    rate: float
    kernel_init: Callable
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: Array, train: bool, features: int | None = None) -> Array:
        if features is None:
            if not self.has_variable("params", "kernel"):
                raise ValueError("MotionAutoencoder.decode needs out_dim (or initialised params)")
            features = self.get_variable("params", "kernel").shape[-1]
        x = nn.Dropout(self.rate, deterministic=not train)(x)
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], features), self.param_dtype)
        bias = self.param("bias", zeros, (features,), self.param_dtype)
        x, kernel, bias = nn.dtypes.promote_dtype(x, kernel, bias, dtype=self.dtype)
        return jnp.tanh(x @ kernel + bias)


class MotionAutoencoder(nn.Module):
    """Denoising autoencoder: MotionE = tanh(Dense(code_size)), MotionD = tanh(Dense(out_dim)).

    Untied weights. ``input_dropout`` is applied to the input of both layers in training (the
    authors' code: keep 0.9 → 0.1). ``init_scheme`` (``init`` would shadow ``Module.init``):
    "glorot" (glorot-uniform) or "iva19_code" (U(±2·√(6/(fan_in+fan_out))), the authors' code).
    Biases start at zero. Input noise is added
    by the training step, not here.
    """

    code_size: int
    out_dim: int | None = None
    input_dropout: float = 0.0
    init_scheme: str = "glorot"
    dtype: Dtype | None = None
    param_dtype: Dtype = jnp.float32

    def setup(self):
        if self.init_scheme not in DAE_INITS:
            raise ValueError(
                f"unknown DAE init_scheme {self.init_scheme!r} (valid: {', '.join(DAE_INITS)})"
            )
        scale = 1.0 if self.init_scheme == "glorot" else 4.0  # limit √(3·scale / fan_avg)
        kernel_init = nn.initializers.variance_scaling(scale, "fan_avg", "uniform")
        layer = dict(
            rate=self.input_dropout,
            kernel_init=kernel_init,
            dtype=self.dtype,
            param_dtype=self.param_dtype,
        )
        self.motion_e = _DropoutTanhDense(**layer)
        self.motion_d = _DropoutTanhDense(**layer)

    def encode(self, x: Array, train: bool) -> Array:
        """MotionE: motion (…, dim) → code (…, code_size) in (−1, 1)."""
        return self.motion_e(x, train, self.code_size)

    def decode(self, z: Array, train: bool) -> Array:
        """MotionD: code (…, code_size) → motion (…, out_dim) in (−1, 1)."""
        return self.motion_d(z, train, self.out_dim)

    def __call__(self, x: Array, train: bool) -> Array:
        """Reconstruction decode(encode(x)); out_dim defaults to x's last dimension."""
        return self.motion_d(self.encode(x, train), train, self.out_dim or x.shape[-1])


def kernel_l2(params) -> Array:
    """Σ ‖W‖² / 2 over every leaf named "kernel" (the authors' DAE weight regulariser)."""
    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    terms = [
        jnp.sum(jnp.square(leaf)) / 2
        for path, leaf in leaves
        if getattr(path[-1], "key", None) == "kernel"
    ]
    return sum(terms, jnp.zeros(()))


def dae_model(config) -> MotionAutoencoder:
    """The MotionE / MotionD autoencoder a config describes (``config.dae``)."""
    return MotionAutoencoder(
        code_size=config.dae.code_size,
        input_dropout=config.dae.input_dropout,
        init_scheme=config.dae.init,
    )


def speech_model(config, out_dim: int) -> SpeechEncoder:
    """The speech network a config describes (``config.speech``), with ``out_dim`` outputs:
    the DAE code size (SpeechE) or the motion dimension (baseline)."""
    return SpeechEncoder(
        out_dim=out_dim,
        hidden=config.speech.hidden,
        dropout=config.speech.dropout,
        gate=config.speech.gate,
        input_norm=bool(config.speech.get("input_norm", False)),
        centre_taps=int(config.speech.get("centre_taps", 0)),
        centre=int(config.data.context),
    )
