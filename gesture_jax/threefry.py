"""JAX's threefry PRNG with its hash written out in ``jax.numpy``: the same bits, faster on CPU.

On CPU JAX lowers the threefry2x32 hash as a rolled loop over its 5 × 4 rounds (to save compile
time); XLA then runs each iteration as a separate pass over the full counter arrays, which makes
dropout masks of (B, 61, 256) activations memory-bound (docs/performance.md). Written out, the
hash is one fused elementwise kernel. :data:`IMPL` is a PRNG implementation of its own, made with
the public ``jax.extend.random.define_prng_impl`` (nothing global changes: JAX's own threefry
is untouched); :func:`fast` views a raw threefry key as one of it.

Its bits are those of ``jax.random`` with JAX's default threefry under
``jax_threefry_partitionable=True`` (the default since JAX 0.5): the same ``split``,
``fold_in`` and ``random_bits`` (tested), so a run's dropout masks and noise are unchanged.
"""

from __future__ import annotations

import jax
import numpy as np
from jax import lax, random
from jax import numpy as jnp
from jax.extend.random import define_prng_impl

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, d: int):
    return lax.shift_left(x, np.uint32(d)) | lax.shift_right_logical(x, np.uint32(32 - d))


def _hash2x32(k1, k2, x1, x2):
    """The Threefry-2x32 hash (20 rounds) of the counter pairs ``(x1, x2)`` under the key
    ``(k1, k2)`` (uint32; broadcast together); returns the two uint32 output words."""
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for i in range(5):
        for r in _ROTATIONS[i % 2]:
            x1 = x1 + x2
            x2 = _rotl(x2, r) ^ x1
        x1 = x1 + ks[(i + 1) % 3]
        x2 = x2 + ks[(i + 2) % 3] + np.uint32(i + 1)
    return x1, x2


# one function of its own, called (not inlined) where keys draw bits, as the lowering earlier
# versions re-registered was; in two (noisy) batch-1024 SpeechE gradient timings it was 15-25 %
# faster than the inlined hash, and its gradients are bitwise those of that lowering
hash2x32 = jax.jit(_hash2x32)


def _counters(shape: tuple[int, ...]):
    """The row-major element index of every position of ``shape`` as (high, low) uint32 words,
    from broadcast iotas (which XLA's SPMD partitioner can split)."""
    size = int(np.prod(shape, dtype=np.int64))
    if size >= 2**32:
        raise NotImplementedError(f"random bits array of {size} elements (at most 2**32 - 1)")
    if not shape:
        return jnp.zeros((), jnp.uint32), jnp.zeros((), jnp.uint32)
    strides = np.cumprod((shape[1:] + (1,))[::-1])[::-1]
    low = sum(
        lax.broadcasted_iota(jnp.uint32, shape, d) * np.uint32(s) for d, s in enumerate(strides)
    )
    return jnp.zeros(shape, jnp.uint32), low


def _split(key, shape):
    bits1, bits2 = hash2x32(key[0], key[1], *_counters(tuple(shape)))
    return jnp.stack([bits1, bits2], axis=bits1.ndim)


def _fold_in(key, data):
    bits1, bits2 = hash2x32(key[0], key[1], np.uint32(0), jnp.asarray(data, jnp.uint32))
    return jnp.stack([bits1, bits2])


def _random_bits(key, bit_width, shape):
    bits1, bits2 = hash2x32(key[0], key[1], *_counters(tuple(shape)))
    if bit_width == 64:
        hi, lo = (lax.convert_element_type(b, jnp.uint64) for b in (bits1, bits2))
        return lax.shift_left(hi, jnp.uint64(32)) | lo
    out = bits1 ^ bits2
    return out if bit_width == 32 else lax.convert_element_type(out, f"uint{bit_width}")


def _seed(seed):
    seed = jnp.asarray(seed)
    if seed.dtype.itemsize == 8:
        high = lax.convert_element_type(
            lax.shift_right_logical(seed, seed.dtype.type(32)), "uint32"
        )
    else:
        high = jnp.zeros((), jnp.uint32)
    return jnp.stack([high, lax.convert_element_type(seed, jnp.uint32)])


IMPL = define_prng_impl(
    key_shape=(2,),
    seed=_seed,
    split=_split,
    random_bits=_random_bits,
    fold_in=_fold_in,
    name="threefry2x32_jnp",
    tag="fryj",
)


def fast(raw_key):
    """A raw threefry key (uint32, shape (…, 2), as ``jax.random.PRNGKey`` makes) as a typed key
    of :data:`IMPL`: ``jax.random`` draws the same bits from it, with the hash written out."""
    return random.wrap_key_data(raw_key, impl=IMPL)
