"""The rigid fit's analytic start in JAX (:func:`analytic_start`: what
:func:`gesture_jax.kinematics.solve_rotations` computes, as the fit starts from it), and JAX's
float64 switch: differentiable for the fit's gain (:mod:`gesture_jax.rigid_bound`), compiled
once per frame count for the streaming fit's new frames (:mod:`gesture_jax.rigid_stream`).
"""

from __future__ import annotations

from contextlib import AbstractContextManager

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.rigid import _axis_matrix, _skew, _vee_skew, write_rotations

try:  # JAX's float64 switch as a context manager
    _ENABLE_X64 = jax.enable_x64
except AttributeError:  # only under jax.experimental in the JAX 0.5 that pyproject.toml allows
    from jax.experimental import enable_x64 as _ENABLE_X64


def float64() -> AbstractContextManager:
    """A context in which JAX computes in float64 (arrays made inside it default to it), on every
    JAX version pyproject.toml allows: the fit's exact-arithmetic stand-in runs there."""
    return _ENABLE_X64(True)


def _swap(m: jax.Array) -> jax.Array:
    return jnp.swapaxes(m, -1, -2)


@jax.custom_jvp
def _polar(h: jax.Array) -> jax.Array:
    """The rotations R (..., 3, 3) of :func:`gesture_jax.kinematics.kabsch` from the cross-
    covariances h = Σ_c rest_c target_cᵀ (..., 3, 3): hᵀ = R Σ, Σ symmetric."""
    u, _, vt = jnp.linalg.svd(h)
    d = jnp.sign(jnp.linalg.det(_swap(vt) @ _swap(u)))
    fix = jnp.ones(h.shape[:-1], h.dtype).at[..., 2].set(jnp.where(d == 0, 1.0, d))
    return (_swap(vt) * fix[..., None, :]) @ _swap(u)


@_polar.defjvp
def _polar_jvp(primals, tangents):
    # hᵀ = R Σ gives Rᵀ dhᵀ − dh R = [ω]× Σ + Σ [ω]× = [(tr Σ · I − Σ) ω]× with dR = R [ω]×:
    # a 3 × 3 solve, regular wherever the rotation is unique (unlike the SVD's own derivative,
    # which divides by differences of singular values)
    (h,), (dh,) = primals, tangents
    r = _polar(h)
    sigma = _swap(r) @ _swap(h)
    sigma = 0.5 * (sigma + _swap(sigma))
    lhs = jnp.trace(sigma, axis1=-2, axis2=-1)[..., None, None] * jnp.eye(3) - sigma
    omega = jnp.linalg.solve(lhs, 2.0 * _vee_skew(_swap(r) @ _swap(dh))[..., None])[..., 0]
    return r, r @ _skew(omega)


def _swing(a: jax.Array, b: jax.Array) -> jax.Array:
    """:func:`gesture_jax.kinematics.swing` in JAX."""
    a = a / jnp.linalg.norm(a, axis=-1, keepdims=True)
    nb = jnp.linalg.norm(b, axis=-1, keepdims=True)
    b = jnp.where(nb > 1e-12, b / jnp.where(nb > 1e-12, nb, 1.0), a)
    k = _skew(jnp.cross(a, b))
    c = jnp.sum(a * b, axis=-1)
    opposite = c < -1.0 + 1e-9
    out = jnp.eye(3) + k + (k @ k) / jnp.where(opposite, 1.0, 1.0 + c)[..., None, None]
    axis = jnp.cross(a, jnp.eye(3)[jnp.argmin(jnp.abs(a), axis=-1)])
    axis = axis / jnp.linalg.norm(axis, axis=-1, keepdims=True)
    half = 2.0 * axis[..., :, None] * axis[..., None, :] - jnp.eye(3)
    return jnp.where(opposite[..., None, None], half, out)


def _expressible(local: jax.Array, axes: str) -> jax.Array:
    """What a joint with rotation channels ``axes`` (one or two) keeps of ``local``: the leading
    intrinsic Euler angles of the order completed with the missing axes (as
    :func:`gesture_jax.kinematics.matrices_to_channels`), multiplied back."""
    order = axes + "".join(a for a in "XYZ" if a not in axes)
    i, j, k = ("XYZ".index(a) for a in order)
    e = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    angles = [
        jnp.arctan2(-e * local[..., j, k], local[..., k, k]),
        jnp.arcsin(jnp.clip(e * local[..., i, k], -1.0, 1.0)),
    ]
    out = _axis_matrix(axes[0], angles[0])
    for axis, angle in zip(axes[1:], angles[1:]):
        out = out @ _axis_matrix(axis, angle)
    return out


def analytic_start(skeleton: Clip, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`gesture_jax.kinematics.solve_rotations` in JAX, as the fit starts from it: every
    node's local rotation (T, N, 3, 3) (what its channels express: the identity without
    rotation channels) and the root's translation (T, 3)."""
    t, n = p.shape[0], len(skeleton.joints)
    offsets = skeleton.offsets
    plan = kinematics.alignment_children(skeleton)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=p.dtype), (t, 3, 3))
    glob, pos, local = [None] * n, [None] * n, [eye] * n
    for j, joint in enumerate(skeleton.joints):
        par = joint.parent
        pg = eye if par < 0 else glob[par]
        trans = jnp.broadcast_to(jnp.asarray(offsets[j], p.dtype), (t, 3))
        replaced = np.array([f"{a}position" in joint.channels for a in "XYZ"])
        if replaced.any():
            wanted = p[:, j] if par < 0 else jnp.einsum("tji,tj->ti", pg, p[:, j] - pos[par])
            trans = jnp.where(replaced, wanted, trans)
        pos[j] = trans if par < 0 else pos[par] + jnp.einsum("tij,tj->ti", pg, trans)
        axes = "".join(c[0] for c in joint.channels if c.endswith("rotation"))
        if not axes:
            glob[j] = pg
            continue
        kids, c = plan[j]
        target_glob = pg
        if kids:
            rest = offsets[kids]
            target = p[:, kids] - pos[j][:, None, :]
            if c is None:
                target_glob = _polar(jnp.einsum("ci,tcj->tij", rest, target))
            else:
                rest_dir = jnp.einsum("tij,j->ti", pg, rest[c])
                target_glob = _swing(rest_dir, target[:, c]) @ pg
        local[j] = _swap(pg) @ target_glob
        if len(axes) < 3:
            local[j] = _expressible(local[j], axes)
        glob[j] = pg @ local[j]
    return jnp.stack(local, axis=1), pos[0]


def channel_values(skeleton: Clip, local: np.ndarray, root: np.ndarray, joints=None) -> np.ndarray:
    """Channel values (T, C) of a fit's local rotations and root translation, as
    :func:`gesture_jax.rigid.fit` writes them (position channels below the root at the OFFSET).
    ``joints``: only these joints' rotations (the others' stay 0, for a caller that writes them
    itself); default all."""
    values = np.zeros((len(local), skeleton.num_channels))
    joints = range(len(skeleton.joints)) if joints is None else joints
    write_rotations(skeleton, values, local, joints)
    for j, (joint, start) in enumerate(zip(skeleton.joints, skeleton.channel_starts)):
        for k, c in enumerate(joint.channels):
            if c.endswith("position"):
                a = "XYZ".index(c[0])
                values[:, start + k] = root[:, a] if j == 0 else joint.offset[a]
    return values
