"""The rigid fit's damped Gauss–Newton systems in the skeleton's tree layout: formed, factored and
solved for a batch of frames at once, without fill.

Joint a's rotation and joint b's move a node together only when one lies below the other, so the
Gauss–Newton matrix H of :mod:`gesture_jax.rigid` (3 × 3 blocks per fitted joint, one more for the
root's translation, which moves every node) is zero between joints on different branches.
Eliminating joints deepest first fills nothing: joint b's elimination changes only the blocks
between the joints of its chain (its ancestors and the translation), which are non-zero already.
So H is kept as, for every joint b, its blocks with its chain ``H[anc_k(b), b]``, and each
elimination hands its parent an update of the chain's blocks (multifrontal: gathers, no scatter).
For the 64-node skeleton (chains up to 13 long, through the fingers) that is about 9× fewer
flops than a dense Cholesky of the 159 unknowns. The joints whose chains are equally long are
eliminated together, for every frame of the batch at once (frames on the minor axis, which XLA
vectorises), with 3 × 3 Cholesky factors and inverses in closed form: no LAPACK call, so any
number of threads may fit at once (jaxlib's batched LAPACK kernel waits for parts it gives to
XLA's intra-op pool; two of them at once deadlocked).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Tree(NamedTuple):
    """Index tables (numpy) of the tree layout. Rows: the fitted joints in ``structure.free``
    order, then the translation (row A), then one spare row (A + 1) that padded slots point to.
    A joint's chain is itself, its fitted ancestors nearest first, then the translation; joints
    with chains of equal length d (a level) are eliminated together, the longest first, and the
    translation last (a level of its own, d = 1)."""

    ancestors: np.ndarray  # (A + 2, K): row b's k-th chain row (k = 0: b), the spare row past it
    valid: np.ndarray  # (A + 2, K) bool: the slot holds a real chain row
    levels: tuple[np.ndarray, ...]  # each level's rows, longest chains first, the translation last
    children: tuple[np.ndarray, ...]  # per level (L, C): each row's children's places in the
    # level before it (padded with that level's length: a zero entry); the first level's empty


@functools.cache
def tree(parents: tuple[int, ...], free: tuple[int, ...]) -> Tree:
    """The tree layout of the fitted joints ``free`` (node indices) of a skeleton ``parents``."""
    a = len(free)
    row = {node: k for k, node in enumerate(free)}
    chains = []
    for node in free:  # fitted ancestors, nearest first, then the translation
        chain, p = [row[node]], parents[node]
        while p >= 0:
            if p in row:
                chain.append(row[p])
            p = parents[p]
        chains.append(chain + [a])
    chains.append([a])  # the translation
    k = max(len(c) for c in chains)
    # int32 indices (JAX's own), with or without x64: mixed index types failed inside lax.map
    ancestors = np.full((a + 2, k), a + 1, np.int32)
    valid = np.zeros((a + 2, k), bool)
    for b, chain in enumerate(chains):
        ancestors[b, : len(chain)] = chain
        valid[b, : len(chain)] = True
    length = np.array([len(c) for c in chains])
    levels = tuple(np.flatnonzero(length == d).astype(np.int32) for d in range(k, 0, -1))
    children = [np.zeros((len(levels[0]), 0), np.int32)]
    for before, level in zip(levels, levels[1:]):
        place = {int(r): m for m, r in enumerate(before)}
        kids = [[place[int(c)] for c in before if chains[c][1] == b] for b in level]
        width = max(len(c) for c in kids)
        children.append(np.array([c + [len(before)] * (width - len(c)) for c in kids], np.int32))
    return Tree(ancestors, valid, levels, tuple(children))


def _cholesky3(h: jax.Array) -> jax.Array:
    """The inverse (L, 3, 3, F) of the lower Cholesky factor of symmetric positive definite 3 × 3
    matrices h (L, 3, 3, F): ``M`` with ``M h Mᵀ = I`` (closed form)."""
    l00 = jnp.sqrt(h[:, 0, 0])
    l10, l20 = h[:, 1, 0] / l00, h[:, 2, 0] / l00
    l11 = jnp.sqrt(h[:, 1, 1] - l10 * l10)
    l21 = (h[:, 2, 1] - l20 * l10) / l11
    l22 = jnp.sqrt(h[:, 2, 2] - l20 * l20 - l21 * l21)
    m00, m11, m22 = 1.0 / l00, 1.0 / l11, 1.0 / l22
    m10, m21 = -l10 * m00 * m11, -l21 * m11 * m22
    m20 = (l10 * l21 - l11 * l20) * m00 * m11 * m22
    z = jnp.zeros_like(l00)
    return jnp.stack(
        [jnp.stack([m00, z, z], 1), jnp.stack([m10, m11, z], 1), jnp.stack([m20, m21, m22], 1)],
        1,
    )


class Factor(NamedTuple):
    """The Cholesky factor of a batch of systems, per level, frames last (XLA vectorises the
    minor axis: the frames, not a 3 × 3 block): the inverses of its rows' diagonal factors (L,
    3, 3, F) and their blocks with the rest of their chains ``H[anc_k(b), b] M_bᵀ`` (L, d − 1,
    3, 3, F), k = 1 … d − 1 (after the eliminations below b)."""

    inverse: tuple[jax.Array, ...]
    below: tuple[jax.Array, ...]


def _children_sum(update: jax.Array, children: np.ndarray) -> jax.Array:
    """The sum over each row's children of their contributions ``update`` (L', ..., F) from the
    level before (the first level has no children: zero rows of it give zeros)."""
    return jnp.concatenate([update, jnp.zeros_like(update[:1])])[children].sum(1)


def factor(layout: Tree, blocks: jax.Array) -> Factor:
    """Factor systems (F, A + 2, K, 3, 3) in the tree layout (``blocks[:, b, k] = H[anc_k(b),
    b]``), level by level, the longest chains first (multifrontal: each joint's elimination
    leaves an update to its chain's blocks, which its parent gathers; no scatter)."""
    blocks = jnp.moveaxis(blocks, 0, -1)
    k = blocks.shape[1]  # the first level's chain length: nothing lies below it
    inverse, below = [], []
    update = jnp.zeros((0, k, k) + blocks.shape[2:], blocks.dtype)
    for level, kids in zip(layout.levels, layout.children):
        d = int(layout.valid[level[0]].sum())  # the level's chain length
        front = _children_sum(update, kids)  # (L, d, d, 3, 3, F)
        column = blocks[level, :d] + front[:, :, 0]
        m = _cholesky3(column[:, 0])
        w = jnp.einsum("lkijf,lmjf->lkimf", column[:, 1:], m)
        inverse.append(m)
        below.append(w)
        update = front[:, 1:, 1:] - jnp.einsum("laijf,lbkjf->labikf", w, w)
    return Factor(tuple(inverse), tuple(below))


def solve(layout: Tree, fac: Factor, g: jax.Array) -> jax.Array:
    """``H⁻¹ g`` for right-hand sides g (F, A + 2, 3) of factored systems (the spare row's is
    ignored and its result zero): forward substitution by levels, the longest chains first,
    back substitution from the translation out."""
    g = jnp.moveaxis(g, 0, -1)
    zs = []
    update = jnp.zeros((0, fac.below[0].shape[1] + 1) + g.shape[1:], g.dtype)
    for level, kids, m, w in zip(layout.levels, layout.children, fac.inverse, fac.below):
        incoming = _children_sum(update, kids)  # (L, d, 3, F)
        z = jnp.einsum("lijf,ljf->lif", m, g[level] - incoming[:, 0])
        zs.append(z)
        update = incoming[:, 1:] + jnp.einsum("lkijf,ljf->lkif", w, z)
    x = jnp.zeros_like(g)
    for level, z, m, w in reversed(list(zip(layout.levels, zs, fac.inverse, fac.below))):
        chain = layout.ancestors[level, 1 : w.shape[1] + 1]
        pull = jnp.einsum("lkjif,lkjf->lif", w, x[chain])
        x = x.at[level].set(jnp.einsum("ljif,ljf->lif", m, z - pull))
    return jnp.moveaxis(x, -1, 0)
