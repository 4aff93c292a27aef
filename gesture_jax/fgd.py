"""Fréchet Gesture Distance (FGD) on windows of (T, J, 3) joint positions.

``raw_fgd`` compares flattened windows directly; ``train_extractor`` fits a small GENEA-style
Conv1d autoencoder on training motion and ``FGDExtractor.fgd`` compares its 32-D window
features. Feature-space FGD values are comparable only under the same extractor weights,
skeleton, frame rate and normalization.

Differences from GENEA's PyTorch extractor: no BatchNorm (features do not depend on batch
composition or a train/eval mode, and there are no running statistics to keep) and
LeakyReLU(0.2) everywhere (the original's ``LeakyReLU(True)`` is a slope of 1, i.e. linear).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.linalg
from flax import traverse_util

from gesture_jax.errors import BvhError, DatasetError, TrainingDivergedError, WorkdirError
from gesture_jax.fileio import atomic_path, write_json

NPZ_NAME = "fgd_extractor.npz"
JSON_NAME = "fgd_extractor.json"
_FORMAT = "gesture-jax-fgd-extractor"
_VERSION = 1
_STD_FLOOR = 1e-3  # cm: dimensions that vary less than this (e.g. a fixed root) are not scaled
_CHUNK = 512  # windows per encoder call (one compiled shape)


def frechet_distance(mu1, sigma1, mu2, sigma2, eps: float = 1e-6) -> float:
    """‖μ₁ − μ₂‖² + Tr(Σ₁ + Σ₂ − 2(Σ₁Σ₂)^{1/2}) between two Gaussians.

    The square root is ``scipy.linalg.sqrtm``; if it is not finite or has a sizeable imaginary
    part (singular covariances), ``eps`` is added to both diagonals and it is retried. Remaining
    imaginary rounding is discarded.
    """
    mu1, mu2 = (np.atleast_1d(np.asarray(m, np.float64)) for m in (mu1, mu2))
    s1, s2 = (np.atleast_2d(np.asarray(s, np.float64)) for s in (sigma1, sigma2))
    d = mu1.shape[0]
    if mu2.shape != (d,) or s1.shape != (d, d) or s2.shape != (d, d):
        raise ValueError(f"shapes do not match: {mu1.shape} {s1.shape} {mu2.shape} {s2.shape}")
    covmean = scipy.linalg.sqrtm(s1 @ s2)
    scale = max(1.0, float(np.abs(covmean).max())) if np.isfinite(covmean).all() else np.inf
    if not np.isfinite(scale) or np.abs(np.imag(covmean)).max() > 1e-3 * scale:
        offset = np.eye(d) * eps
        covmean = scipy.linalg.sqrtm((s1 + offset) @ (s2 + offset))
    diff = mu1 - mu2
    return float(diff @ diff + np.trace(s1) + np.trace(s2) - 2.0 * np.trace(np.real(covmean)))


def _positions(pos) -> np.ndarray:
    arr = np.asarray(pos, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[-1] != 3:
        raise ValueError(f"expected (T, J, 3) positions, got shape {arr.shape}")
    return arr


def windows(pos, n: int = 30, stride: int | None = None) -> np.ndarray:
    """(N, n, J·3) windows of n frames every ``stride`` (default n // 2) frames, each frame
    flattened; N = 0 when the sequence is shorter than n."""
    pos = _positions(pos)
    stride = max(1, n // 2) if stride is None else stride
    if n < 1 or stride < 1:
        raise ValueError(f"window n and stride must be >= 1, got {n}, {stride}")
    flat = pos.reshape(len(pos), -1)
    starts = np.arange(0, len(pos) - n + 1, stride)
    return flat[starts[:, None] + np.arange(n)].reshape(len(starts), n, flat.shape[1])


def _gaussian(features: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    if len(features) < 2:
        raise DatasetError(None, f"FGD needs at least 2 windows of {what}, got {len(features)}")
    x = np.asarray(features, np.float64)
    return x.mean(axis=0), np.atleast_2d(np.cov(x, rowvar=False))


def frechet_distance_of_samples(a: np.ndarray, b: np.ndarray) -> float:
    """Fréchet distance between the Gaussians fitted to samples ``a`` (n₁, d) and ``b`` (n₂, d).

    With fewer samples than dimensions (raw windows: d = n·J·3 in the thousands) the d × d
    square root is both slow and ill-conditioned; the same value comes exactly from the samples:
    with centred data A₁, A₂, Tr (Σ₁Σ₂)^{1/2} = Σ singular values of A₁A₂ᵀ / sqrt((n₁−1)(n₂−1)).
    """
    mu1, s1 = _gaussian(a, "ground truth")
    mu2, s2 = _gaussian(b, "predictions")
    d = mu1.shape[0]
    if min(len(a), len(b)) >= d:
        return frechet_distance(mu1, s1, mu2, s2)
    c1, c2 = np.asarray(a, np.float64) - mu1, np.asarray(b, np.float64) - mu2
    n1, n2 = len(c1) - 1, len(c2) - 1
    cross = np.linalg.svd(c1 @ c2.T, compute_uv=False).sum() / np.sqrt(n1 * n2)
    diff = mu1 - mu2
    return float(diff @ diff + np.sum(c1 * c1) / n1 + np.sum(c2 * c2) / n2 - 2.0 * cross)


def _all_windows(pos_list, n, stride) -> np.ndarray:
    if not len(pos_list):
        raise DatasetError(None, "no sequences for FGD")
    wins = [windows(p, n, stride) for p in pos_list]
    if len({w.shape[2] for w in wins}) > 1:
        raise BvhError(None, "sequences have different joint counts")
    return np.concatenate(wins, axis=0)


def raw_fgd(
    gt_list: Sequence[np.ndarray],
    pred_list: Sequence[np.ndarray],
    n: int = 30,
    stride: int | None = None,
) -> float:
    """FGD on raw flattened windows (N, n·J·3) of positions (cm), no learned features."""
    a, b = _all_windows(gt_list, n, stride), _all_windows(pred_list, n, stride)
    if a.shape[2:] != b.shape[2:]:
        raise BvhError(
            None, f"ground truth has {a.shape[2] // 3} joints, predictions {b.shape[2] // 3}"
        )
    return frechet_distance_of_samples(a.reshape(len(a), -1), b.reshape(len(b), -1))


def _act(x):
    return nn.leaky_relu(x, 0.2)


class _Encoder(nn.Module):
    """(B, n, D) window → (B, features)."""

    features: int = 32

    @nn.compact
    def __call__(self, x):
        x = _act(nn.Conv(32, (3,), padding="VALID")(x))
        x = _act(nn.Conv(64, (3,), padding="VALID")(x))
        x = _act(nn.Conv(64, (4,), strides=(2,), padding="VALID")(x))
        x = nn.Conv(32, (3,), padding="VALID")(x)
        x = x.reshape(x.shape[0], -1)
        x = _act(nn.Dense(256)(x))
        x = _act(nn.Dense(128)(x))
        return nn.Dense(self.features)(x)


class _Decoder(nn.Module):
    """(B, features) → (B, length, dim) window."""

    length: int
    dim: int

    @nn.compact
    def __call__(self, z):
        x = _act(nn.Dense(64)(z))
        x = nn.Dense(self.length * 4)(x).reshape(z.shape[0], self.length, 4)
        # Stride-1 transposed convolutions, written as fully padded convolutions (the same
        # function family; XLA's CPU transposed-convolution gradient is much slower).
        x = _act(nn.Conv(32, (3,), padding=[(2, 2)])(x))  # length + 2
        x = _act(nn.Conv(32, (3,), padding=[(2, 2)])(x))  # length + 4
        x = nn.Conv(32, (3,), padding="VALID")(x)  # length + 2
        return nn.Conv(self.dim, (3,), padding="VALID")(x)  # length


class WindowAutoencoder(nn.Module):
    """GENEA-style Conv1d motion autoencoder over windows of ``length`` frames × ``dim`` values.

    Encoder: conv k3, k3, k4/2, k3 (32-64-64-32 channels) → Dense 256 → 128 → ``features``;
    decoder: Dense 64 → length·4 → two full-padded k3 convs → two valid k3 convs → ``dim``.
    ``train_extractor`` initialises it like PyTorch (see ``_init_params``).
    """

    length: int
    dim: int
    features: int = 32

    def setup(self):
        self.encoder = _Encoder(self.features)
        self.decoder = _Decoder(self.length, self.dim)

    def __call__(self, x):
        return self.decoder(self.encoder(x))

    def encode(self, x):
        return self.encoder(x)


def _check_window(n: int) -> None:
    if n < 12:
        raise ValueError(f"the FGD encoder needs windows of at least 12 frames, got {n}")


def _loss(model, params, batch):
    recon = model.apply({"params": params}, batch)
    pose = jnp.mean(jnp.abs(recon - batch))
    vel = jnp.mean(jnp.abs(jnp.diff(recon, axis=1) - jnp.diff(batch, axis=1)))
    return pose + vel


def _adam(learning_rate: float) -> optax.GradientTransformation:
    return optax.adam(learning_rate, b1=0.5, b2=0.999)


@functools.partial(jax.jit, static_argnames=("model", "learning_rate"), donate_argnums=(0, 1))
def _train_step(params, opt_state, batch, *, model, learning_rate):
    """One Adam step on a batch of normalized windows (B, n, D).

    Called from a Python loop: on CPU, XLA ran this step about 4x slower inside ``lax.scan``.
    The optimiser is built inside so that repeated trainings reuse the compiled step.
    """
    loss, grads = jax.value_and_grad(functools.partial(_loss, model))(params, batch)
    updates, opt_state = _adam(learning_rate).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, loss


def _host_rng(key: jax.Array) -> np.random.Generator:
    """A numpy generator determined by a JAX key (typed or raw uint32)."""
    data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    return np.random.default_rng(np.asarray(data, dtype=np.uint32).ravel())


def _init_params(model: WindowAutoencoder, rng: np.random.Generator) -> dict:
    """PyTorch's default init (kernels U(±1/sqrt(fan_in)), zero biases), drawn on the host.

    Drawing with numpy avoids compiling threefry for every parameter shape, which took longer
    than the whole training run of the tests on the 2-core CPU machine.
    """
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, model.length, model.dim)))
    flat = traverse_util.flatten_dict(shapes["params"])
    params = {}
    for path in sorted(flat):
        shape = flat[path].shape
        if path[-1] == "kernel":
            bound = 1.0 / np.sqrt(np.prod(shape[:-1]))
            params[path] = rng.uniform(-bound, bound, shape).astype(np.float32)
        else:
            params[path] = np.zeros(shape, np.float32)
    return traverse_util.unflatten_dict(params)


@functools.partial(jax.jit, static_argnames=("model",))
def _encode(params, x, *, model):
    return model.apply({"params": params}, x, method=WindowAutoencoder.encode)


@dataclasses.dataclass(frozen=True, eq=False)
class FGDExtractor:
    """A trained window encoder with its normalization (ground-truth training statistics)."""

    params: Any  # flax params of WindowAutoencoder (numpy leaves)
    mean: np.ndarray  # (J·3,) per-dimension mean of the training frames (cm)
    std: np.ndarray  # (J·3,) per-dimension std (cm), values below 1e-3 replaced by 1
    n: int  # window length in frames
    stride: int  # window hop used by ``features``
    features_dim: int = 32
    losses: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.float32))

    @property
    def model(self) -> WindowAutoencoder:
        return WindowAutoencoder(self.n, self.mean.shape[0], self.features_dim)

    def features(self, pos_list: Sequence[np.ndarray]) -> np.ndarray:
        """(N, features_dim) float64 features of all windows of all sequences."""
        wins = _all_windows(pos_list, self.n, self.stride)
        if wins.shape[2] != self.mean.shape[0]:
            raise BvhError(
                None,
                f"positions have {wins.shape[2] // 3} joints, the FGD extractor "
                f"was trained on {self.mean.shape[0] // 3}",
            )
        x = ((wins - self.mean) / self.std).astype(np.float32)
        pad = (-len(x)) % _CHUNK
        x = np.concatenate([x, np.zeros((pad, self.n, self.mean.shape[0]), np.float32)])
        out = [
            np.asarray(_encode(self.params, x[i : i + _CHUNK], model=self.model))
            for i in range(0, len(x), _CHUNK)
        ]
        feats = np.concatenate(out) if out else np.zeros((0, self.features_dim), np.float32)
        return feats[: len(x) - pad].astype(np.float64)

    def fgd(self, gt_list: Sequence[np.ndarray], pred_list: Sequence[np.ndarray]) -> float:
        """FGD between the feature distributions of ground-truth and predicted windows."""
        return frechet_distance_of_samples(self.features(gt_list), self.features(pred_list))

    def save(self, directory: str | os.PathLike) -> None:
        """Write ``fgd_extractor.npz`` (arrays, no pickle) and ``fgd_extractor.json`` (metadata with
        the npz checksum, written last) atomically into ``directory``."""
        directory = Path(directory)
        flat = traverse_util.flatten_dict(self.params, sep="/")
        arrays = {f"params/{k}": np.asarray(v) for k, v in flat.items()}
        arrays.update(mean=self.mean, std=self.std, losses=np.asarray(self.losses))
        with atomic_path(directory / NPZ_NAME) as tmp:
            with open(tmp, "wb") as f:
                np.savez(f, **arrays)
            digest = hashlib.sha256(tmp.read_bytes()).hexdigest()
        write_json(
            directory / JSON_NAME,
            {
                "format": _FORMAT,
                "version": _VERSION,
                "window": self.n,
                "stride": self.stride,
                "joints": self.mean.shape[0] // 3,
                "features": self.features_dim,
                "steps": int(len(self.losses)),
                "npz_sha256": digest,
            },
        )

    @classmethod
    def load(cls, directory: str | os.PathLike) -> FGDExtractor:
        """Read an extractor written by ``save``; a WorkdirError if missing or inconsistent."""
        directory = Path(directory)
        meta_path, npz_path = directory / JSON_NAME, directory / NPZ_NAME
        if not meta_path.exists() or not npz_path.exists():
            raise WorkdirError(directory, "no FGD extractor here (fgd_extractor.json/.npz missing)")
        try:
            meta = json.loads(meta_path.read_text())
            if meta.get("format") != _FORMAT or meta.get("version") != _VERSION:
                raise ValueError("unknown format")
            n, stride, feats = int(meta["window"]), int(meta["stride"]), int(meta["features"])
        except (ValueError, KeyError, TypeError) as err:
            raise WorkdirError(meta_path, f"not an FGD extractor description ({err})") from None
        blob = npz_path.read_bytes()
        if hashlib.sha256(blob).hexdigest() != meta.get("npz_sha256"):
            raise WorkdirError(npz_path, "does not match fgd_extractor.json (checksum differs)")
        try:
            with np.load(npz_path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
            params = traverse_util.unflatten_dict(
                {k[len("params/") :]: v for k, v in arrays.items() if k.startswith("params/")},
                sep="/",
            )
            ext = cls(params, arrays["mean"], arrays["std"], n, stride, feats, arrays["losses"])
        except (OSError, ValueError, KeyError) as err:
            raise WorkdirError(npz_path, f"unreadable FGD extractor ({err})") from None
        expected = jax.eval_shape(
            ext.model.init, jax.random.key(0), jnp.zeros((1, n, ext.mean.shape[0]))
        )["params"]
        shapes = jax.tree.map(lambda a: (a.shape, str(a.dtype)), params)
        if shapes != jax.tree.map(lambda a: (a.shape, str(a.dtype)), expected):
            raise WorkdirError(npz_path, "parameters do not fit the described extractor")
        return ext


def train_extractor(
    train_positions_list: Sequence[np.ndarray],
    key: jax.Array,
    steps: int,
    *,
    n: int = 30,
    stride: int | None = None,
    batch_size: int = 64,
    learning_rate: float = 5e-4,
    features: int = 32,
) -> FGDExtractor:
    """Train the FGD window autoencoder on training motion and return the extractor.

    Frames are z-normalized by the training statistics; each step draws ``batch_size`` windows
    of n frames at random start frames (never crossing files); loss = L1 on poses + L1 on frame
    differences; Adam(lr, β 0.5/0.999). ``stride`` (default n // 2) is the hop ``features`` uses.
    Per-step losses are kept in ``extractor.losses``.
    """
    _check_window(n)
    arrays = [_positions(p) for p in train_positions_list]
    if len({a.shape[1] for a in arrays}) > 1:
        raise BvhError(None, "training sequences have different joint counts")
    starts, offset = [], 0
    for a in arrays:
        starts.append(np.arange(offset, offset + len(a) - n + 1))
        offset += len(a)
    starts = np.concatenate(starts) if starts else np.zeros(0, np.int64)
    if not len(starts):
        raise DatasetError(None, f"no training sequence has {n} frames for the FGD extractor")
    frames = np.concatenate([a.reshape(len(a), -1) for a in arrays])
    mean, std = frames.mean(axis=0), frames.std(axis=0)
    std = np.where(std > _STD_FLOOR, std, 1.0)
    model = WindowAutoencoder(n, frames.shape[1], features)
    rng = _host_rng(key)
    params = _init_params(model, rng)
    opt_state = jax.jit(_adam(learning_rate).init)(params)
    data = ((frames - mean) / std).astype(np.float32)
    losses = []
    for _ in range(int(steps)):
        picks = starts[rng.integers(0, len(starts), batch_size)]
        batch = data[picks[:, None] + np.arange(n)]
        params, opt_state, loss = _train_step(
            params, opt_state, batch, model=model, learning_rate=float(learning_rate)
        )
        losses.append(loss)
    losses = np.asarray(jax.device_get(losses), dtype=np.float32).reshape(-1)
    if not np.isfinite(losses).all():
        raise TrainingDivergedError(None, "FGD extractor training loss became non-finite")
    stride = max(1, n // 2) if stride is None else stride
    return FGDExtractor(jax.device_get(params), mean, std, n, stride, features, losses)
