"""Rigid motion from global positions: joint rotations fitted by Levenberg–Marquardt in JAX.

Generated positions do not keep the skeleton's bone lengths, so no BVH reproduces them.
:func:`gesture_jax.kinematics.solve_rotations` places each bone's direction parent first: exact
for rigid input, but a parent's compromise (one hand rotation for five fingers, a stretched upper
arm) is passed down the chain. :func:`fit` starts from that solve and minimises, for all frames at
once, the squared distance of every node (End Sites included) to its target under the skeleton's
fixed bone lengths, plus a small temporal smoothness term on the joint rotations.

Method. A frame's unknowns are the root translation and, per joint with three rotation channels,
a rotation increment ω about the joint in the global frame, which moves every node ``n`` below
joint ``a`` by ``ω × (p_n − p_a)``. The Gauss–Newton matrix ``JᵀJ`` of that parameterisation has
closed-form 3 × 3 blocks built from the zeroth, first and second moments of the nodes of each
joint's subtree, so it costs O(joints²) per frame rather than O(nodes · joints²) for a dense
Jacobian; every frame's damped step is one Cholesky solve, batched over frames. The smoothness
term ``λ Σ ‖L_t − L_{t±1}‖²_F`` on each joint's local rotation matrix is linearised with the
neighbouring frames held at the current iterate (block Jacobi), which keeps the frames independent
within an iteration. Each joint turns by at most ``_MAX_TURN`` per step (a trust region: short
finger bones far from their targets ask for turns the linear model mispredicts), and every step
is taken, with a damping that follows a fixed schedule (``_damping``): without a per-frame
accept/reject test the fit is a continuous function of its input, so positions that differ by
float32 rounding (streamed and offline network outputs) give fits within
:func:`difference_bound` of each other, in any padding or batch of windows. Joints
with one or two rotation channels, and joints below which every node coincides with the joint,
keep the analytic solve's angles; position channels below the root are held at the joint's
OFFSET, so bone lengths never change.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip

ITERATIONS = 6  # Levenberg–Marquardt iterations
SMOOTHNESS = 2.0  # λ, cm² per unit of squared Frobenius distance between neighbouring rotations
_BUCKET = 256  # frames: clip lengths are padded to a multiple of this to reuse compiled programs
_FRAMES_PER_SOLVE = 8  # frames whose normal equations are formed and solved together
_MU_START, _MU_DECAY, _MU_MIN = 0.1, 3.0, 1e-2  # damping schedule (relative to JᵀJ's diagonal)
_MAX_TURN = 0.3  # radians: the most one joint turns in one step


class _Structure(NamedTuple):
    """The static (hashable) part of a skeleton that the compiled programs depend on."""

    parents: tuple[int, ...]
    levels: tuple[tuple[int, ...], ...]  # node indices grouped by depth, root first
    free: tuple[int, ...]  # nodes with three rotation channels: the fitted joints
    root_axes: tuple[bool, bool, bool]  # which root position channels exist


def _structure(skeleton: Clip) -> _Structure:
    kinematics.positions(skeleton.with_values(skeleton.values[:0]))  # validates the node order
    parents = tuple(int(p) for p in skeleton.parents)
    depth = []
    for p in parents:
        depth.append(0 if p < 0 else depth[p] + 1)
    levels = tuple(
        tuple(i for i, d in enumerate(depth) if d == k) for k in range(max(depth, default=-1) + 1)
    )
    rest = np.zeros((len(parents), 3))
    moves = np.zeros(len(parents), dtype=bool)  # a node below it lies away from the joint
    for i, p in enumerate(parents):
        rest[i] = skeleton.offsets[i] + (rest[p] if p >= 0 else 0.0)
        while p >= 0:
            moves[p] |= np.linalg.norm(rest[i] - rest[p]) > 1e-6
            p = parents[p]
    free = tuple(
        i
        for i, j in enumerate(skeleton.joints)
        if sorted(c[0] for c in j.channels if c.endswith("rotation")) == ["X", "Y", "Z"]
        and moves[i]
    )
    root = skeleton.joints[0]
    root_axes = tuple(f"{a}position" in root.channels for a in "XYZ")
    return _Structure(parents, levels, free, root_axes)


def _axis_matrix(axis: str, radians: jax.Array) -> jax.Array:
    """Rotation matrices (..., 3, 3) about a coordinate axis, as ``kinematics.axis_rotations``."""
    c, s = jnp.cos(radians), jnp.sin(radians)
    o, z = jnp.ones_like(c), jnp.zeros_like(c)
    rows = {
        "X": ((o, z, z), (z, c, -s), (z, s, c)),
        "Y": ((c, z, s), (z, o, z), (-s, z, c)),
        "Z": ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _chain(
    structure: _Structure, local: jax.Array, trans: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Global positions (T, N, 3) and rotations (T, N, 3, 3) from local rotations and translations.

    Positions are accumulated relative to the root and the root's translation is added last, so
    float32 keeps its precision for skeletons far from the origin.
    """
    parents = np.asarray(structure.parents)
    glob = jnp.zeros_like(local).at[:, 0].set(local[:, 0])
    rel = jnp.zeros_like(trans)
    for level in structure.levels[1:]:
        idx = np.asarray(level)
        par = parents[idx]
        pg = glob[:, par]
        glob = glob.at[:, idx].set(pg @ local[:, idx])
        rel = rel.at[:, idx].set(rel[:, par] + jnp.einsum("tkij,tkj->tki", pg, trans[:, idx]))
    return rel + trans[:, :1], glob


def forward(skeleton: Clip, values: jax.Array) -> jax.Array:
    """Global positions (T, N, 3) of every node for channel values (T, C): a differentiable JAX
    forward kinematics with the conventions of :func:`gesture_jax.kinematics.positions`
    (root position channels applied)."""
    values = jnp.asarray(values)
    n = len(skeleton.joints)
    rot_col = np.zeros((n, 3), np.int64)  # value column of each joint's k-th rotation channel
    rot_axis = np.zeros((n, 3, 3))  # its unit axis; zero where the joint has fewer channels
    pos_col = np.full((n, 3), -1)  # value column replacing each OFFSET component, or -1
    for j, joint in enumerate(skeleton.joints):
        k = 0
        for c, name in enumerate(joint.channels, start=int(skeleton.channel_starts[j])):
            if name.endswith("rotation"):
                rot_col[j, k], rot_axis[j, k, "XYZ".index(name[0])] = c, 1.0
                k += 1
            else:
                pos_col[j, "XYZ".index(name[0])] = c
    offsets = jnp.asarray(skeleton.offsets, values.dtype)
    return _forward(_structure(skeleton), offsets, rot_col, rot_axis, pos_col, values)


@functools.partial(jax.jit, static_argnames="structure")
def _forward(structure, offsets, rot_col, rot_axis, pos_col, values):
    angles = jnp.deg2rad(values[:, rot_col])  # (T, N, 3)
    k = _skew(rot_axis.astype(values.dtype))  # (N, 3, 3, 3)
    s, c = jnp.sin(angles)[..., None, None], jnp.cos(angles)[..., None, None]
    axis_rot = jnp.eye(3, dtype=values.dtype) + s * k + (1.0 - c) * (k @ k)  # Rodrigues
    local = axis_rot[:, :, 0] @ axis_rot[:, :, 1] @ axis_rot[:, :, 2]
    trans = jnp.where(pos_col >= 0, values[:, jnp.maximum(pos_col, 0)], offsets)
    return _chain(structure, local, trans)[0]


def _exp(v: jax.Array) -> jax.Array:
    """Rotation matrices exp([v]×) (..., 3, 3) of rotation vectors v (..., 3) (Rodrigues)."""
    theta = jnp.linalg.norm(v, axis=-1)[..., None, None]
    small = theta < 1e-4
    safe = jnp.where(small, 1.0, theta)
    a = jnp.where(small, 1.0 - theta**2 / 6.0, jnp.sin(safe) / safe)
    b = jnp.where(small, 0.5 - theta**2 / 24.0, (1.0 - jnp.cos(safe)) / safe**2)
    k = _skew(v)
    return jnp.eye(3, dtype=v.dtype) + a * k + b * (k @ k)


def _skew(v: jax.Array) -> jax.Array:
    """Cross-product matrices [v]× (..., 3, 3)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], -1),
            jnp.stack([z, zero, -x], -1),
            jnp.stack([-y, x, zero], -1),
        ],
        -2,
    )


def _vee_skew(m: jax.Array) -> jax.Array:
    """The rotation vector part ``vee((M − Mᵀ) / 2)`` (..., 3) of matrices M (..., 3, 3)."""
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        -1,
    )


def _tables(structure: _Structure) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Subtree membership (A, N) of the fitted joints; ``below[a, b]`` (A, A): joint b is a or
    lies below it; and the (3A, 3A) mask of the blocks strictly below the diagonal blocks'
    ancestor side, which mirrors the upper triangle of JᵀJ into the lower."""
    n = len(structure.parents)
    below = np.eye(n, dtype=bool)  # below[a, m]: m is a or a descendant of a
    for m in range(n):
        p = structure.parents[m]
        while p >= 0:
            below[p, m] = True
            p = structure.parents[p]
    free = np.asarray(structure.free)
    sub = below[np.ix_(free, free)]
    strict = np.kron(sub & ~np.eye(len(free), dtype=bool), np.ones((3, 3)))
    return below[free].astype(np.float32), sub.astype(np.float32), strict.astype(np.float32)


def _normal_equations(tables, structure, pos, residual, smooth_h, smooth_g):
    """Gauss–Newton system (P, P), (P,) of one frame without damping, P = 3 · fitted joints + 3.

    With q_n = p_n − p_b for the nodes n below joint b, the block of b's ancestor (or b itself) a
    is Σ_n ((q_n + α)·q_n) I − q_n (q_n + α)ᵀ, α = p_b − p_a: b's subtree moments Σ q_n and
    Σ q_n q_nᵀ, from the nodes' moments by one product with the membership matrix (positions
    centred on the root keep float32's cancellation error at ~1e-4 of a finger's block).
    Unrelated joints move no node together (zero block); the translation blocks are the node
    count and [Σ_{n below a} (p_n − p_a)]×. Every block is computed in place in the (3A, 3A)
    layout by broadcasting, without gathers.
    """
    member, below, strict = tables
    free = np.asarray(structure.free)
    a = len(free)
    axes = jnp.asarray(structure.root_axes, pos.dtype)
    pos = pos - pos[0]
    pa = pos[free]
    s0 = jnp.asarray(member.sum(1), pos.dtype)
    m1 = member @ pos
    m2 = (member @ (pos[:, :, None] * pos[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    s1 = m1 - s0[:, None] * pa  # Σ_{n below b} (p_n − p_b)
    outer = lambda x, y: x[:, :, None] * y[:, None, :]
    s2 = m2 - outer(pa, m1) - outer(m1, pa) + s0[:, None, None] * outer(pa, pa)
    alpha = pa[None, :, :] - pa[:, None, :]  # (a, b, 3): p_b − p_a
    scal = jnp.trace(s2, axis1=1, axis2=2)[None, :] + jnp.einsum("bi,abi->ab", s1, alpha)
    scal = scal + jnp.diag(smooth_h)
    eye = jnp.eye(3, dtype=pos.dtype)
    upper = (  # (a, i, b, j)
        scal[:, None, :, None] * eye[None, :, None, :]
        - jnp.transpose(s2, (1, 0, 2))[None]
        - s1.T[None, :, :, None] * alpha[:, None, :, :]
    ) * below[:, None, :, None]
    upper = upper.reshape(3 * a, 3 * a)
    h_rot = upper + (upper * strict).T
    h_rt = (_skew(s1) * axes).reshape(3 * a, 3)
    h = jnp.block([[h_rot, h_rt], [h_rt.T, jnp.diag(axes * pos.shape[0])]])
    g_rot = member @ jnp.cross(pos, residual) - jnp.cross(pa, member @ residual) + smooth_g
    return h, jnp.concatenate([g_rot.reshape(-1), axes * residual.sum(0)])


def _neighbours(local: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Each frame's previous and next local rotations (the frame itself at the ends)."""
    return jnp.concatenate([local[:1], local[:-1]]), jnp.concatenate([local[1:], local[-1:]])


@functools.partial(jax.jit, static_argnames=("structure", "iterations"))
def _solve(structure, offsets, local, root, target, weights, lam, iterations):
    """Levenberg–Marquardt from (local (T, N, 3, 3), root (T, 3)) towards target (T, N, 3).

    ``weights`` (T, 2): whether the previous / next frame is a neighbour (0 at a clip's ends,
    across padding and between the independent windows of a batch). Every step is taken, with
    the damping of a fixed schedule (``_damping``): no accept/reject test, so the result is a
    continuous function of ``target`` (an input changed by rounding changes it by a bounded
    amount, see :func:`sensitivity`).
    """
    tables = _tables(structure)
    free = np.asarray(structure.free)
    axes = jnp.asarray(structure.root_axes, root.dtype)
    count = weights.sum(1)

    def step(pos, glob, tgt, s_vee, n, mu):
        # halved gradient and Hessian of λ Σ_s ‖L exp([v]×) − L_s‖² at v = 0, with ω = G v
        sm_g = -2.0 * lam[:, None] * jnp.einsum("aij,aj->ai", glob[free], s_vee)
        sm_h = 2.0 * lam * n
        h, g = _normal_equations(tables, structure, pos, pos - tgt, sm_h, sm_g)
        damped = h + jnp.diag(mu * jnp.diagonal(h) + 1e-3)
        return -jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(damped), g)

    def body(k, state):
        local, root = state
        mu = jnp.full(count.shape, _damping(k), root.dtype)
        prev, nxt = _neighbours(local)
        trans = jnp.broadcast_to(offsets, target.shape).at[:, 0].set(root)
        pos, glob = _chain(structure, local, trans)
        lt = jnp.swapaxes(local[:, free], -1, -2)
        s_vee = weights[:, 0, None, None] * _vee_skew(lt @ prev[:, free]) + weights[
            :, 1, None, None
        ] * _vee_skew(lt @ nxt[:, free])
        delta = jax.lax.map(
            lambda a: step(*a), (pos, glob, target, s_vee, count, mu), batch_size=_FRAMES_PER_SOLVE
        )
        omega = delta[:, :-3].reshape(-1, len(free), 3)
        size = jnp.linalg.norm(omega, axis=-1, keepdims=True)
        omega = omega * jnp.minimum(1.0, _MAX_TURN / jnp.maximum(size, 1e-12))
        v = jnp.einsum("taji,taj->tai", glob[:, free], omega)  # Gᵀω: the increment in local axes
        return local.at[:, free].set(local[:, free] @ _exp(v)), root + delta[:, -3:] * axes

    return jax.lax.fori_loop(0, iterations, body, (local, root))


def _damping(k):
    """Levenberg–Marquardt damping of iteration k (relative to JᵀJ's diagonal): a fixed schedule
    from ``_MU_START`` down to ``_MU_MIN``, the same for every frame and input."""
    return jnp.maximum(_MU_START / _MU_DECAY**k, _MU_MIN)


def fit(
    skeleton: Clip,
    positions: np.ndarray,
    frame_time: float | None = None,
    *,
    iterations: int = ITERATIONS,
    smoothness: float = SMOOTHNESS,
) -> Clip:
    """A clip on ``skeleton`` whose forward kinematics is the rigid motion closest to
    ``positions`` (T, N, 3): least squares over all nodes, initialised from
    :func:`gesture_jax.kinematics.solve_rotations`, with temporal smoothness weight
    ``smoothness`` (0 turns it off)."""
    init = kinematics.solve_rotations(skeleton, positions, frame_time)
    structure = _structure(skeleton)
    if init.num_frames == 0 or not structure.free:
        return init
    p = np.asarray(positions, dtype=np.float64)
    values = _refine(
        skeleton, structure, init.values, p, [len(p)], [None], iterations, smoothness, _BUCKET
    )
    return init.with_values(values)


def _root_values(skeleton: Clip, values: np.ndarray) -> np.ndarray:
    """The root's translation (T, 3) for channel values (T, C): its position channels, else its
    OFFSET."""
    root_joint = skeleton.joints[0]
    root = np.broadcast_to(root_joint.offset, (len(values), 3)).copy()
    for k, c in enumerate(root_joint.channels):
        if c.endswith("position"):
            root[:, "XYZ".index(c[0])] = values[:, k]
    return root


def _refine(
    skeleton: Clip,
    structure: _Structure,
    init: np.ndarray,
    positions: np.ndarray,
    lengths: list[int],
    origins: list[np.ndarray | None],
    iterations: int,
    smoothness: float,
    bucket: Callable[[int], int] | int,
) -> np.ndarray:
    """Channel values (T, C) of the Levenberg–Marquardt fit, from the analytic solve's values
    ``init`` (T, C), of consecutive windows of ``lengths`` frames (their sum is T), each fitted
    on its own (its first and last frame taken as ends) in one compiled call, the frames padded
    to ``bucket(T)`` (or a multiple of ``bucket``). Each window is centred on its origin (its
    first frame's root where None) so float32 keeps sub-micrometre steps far from the origin.
    Rotation channels come out continuous within each window, the first frame in (−180°, 180°],
    as a whole-clip fit gives them.
    """
    t = len(init)
    starts = skeleton.channel_starts
    values = init.copy()
    local = np.broadcast_to(np.eye(3), (t, len(skeleton.joints), 3, 3)).copy()
    for j, joint in enumerate(skeleton.joints):
        cols = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        axes = "".join(joint.channels[k][0] for k in cols)
        local[:, j] = kinematics.euler_matrices(axes, values[:, starts[j] + np.array(cols, int)])
        if j > 0:  # position channels below the root: held at the OFFSET (fixed bone lengths)
            for k, c in enumerate(joint.channels):
                if c.endswith("position"):
                    values[:, starts[j] + k] = joint.offset["XYZ".index(c[0])]
    root = _root_values(skeleton, values)
    bounds = np.cumsum([0, *lengths])
    origin = np.concatenate(
        [
            np.broadcast_to(root[a] if o is None else o, (b - a, 3))
            for a, b, o in zip(bounds[:-1], bounds[1:], origins)
        ]
    )
    padded = bucket(t) if callable(bucket) else -(-t // bucket) * bucket
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], padded - t, axis=0)]).astype(np.float32)
    weights = np.zeros((padded, 2), np.float32)
    weights[1:t, 0] = weights[: t - 1, 1] = 1.0
    weights[bounds[1:-1], 0] = weights[bounds[1:-1] - 1, 1] = 0.0  # windows are independent
    new_local, new_root = _solve(
        structure,
        jnp.asarray(skeleton.offsets, jnp.float32),
        jnp.asarray(pad(local)),
        jnp.asarray(pad(root - origin)),
        jnp.asarray(pad(positions - origin[:, None])),
        jnp.asarray(weights),
        jnp.full((len(structure.free),), smoothness, jnp.float32),
        iterations=int(iterations),
    )
    new_local = np.asarray(new_local, np.float64)[:t]
    new_root = np.asarray(new_root, np.float64)[:t] + origin
    root_joint = skeleton.joints[0]
    for k, c in enumerate(root_joint.channels):
        if c.endswith("position"):
            values[:, k] = new_root[:, "XYZ".index(c[0])]
    for j in structure.free:
        joint = skeleton.joints[j]
        cols = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        axes = "".join(joint.channels[k][0] for k in cols)
        values[:, starts[j] + np.array(cols)] = kinematics.matrices_to_channels(
            new_local[:, j], axes
        )
    return values


F32_UNIT_ROUNDOFF = 2.0**-24  # u: float32 rounds a real x to x (1 + e), |e| ≤ u


def sensitivity(
    skeleton: Clip,
    positions: np.ndarray,
    onto: Callable[[Clip], Clip] | None = None,
    *,
    probes: int = 4,
    step: float = 1e-3,
    seed: int = 0,
) -> float:
    """The fit's gain G (cm per cm): how far the forward kinematics of ``onto(fit(positions))``
    moves, at most, per cm that every input coordinate moves, measured on the fit itself: the
    largest ``max |ΔFK| / step`` over ``probes`` perturbations of all coordinates by ±``step``
    (random signs, ``seed``). Finite differences, since the analytic start is numpy; ``step``
    (1e-3 cm) is ~70 float32 spacings at 2 m, so the probes' own rounding is ~1 % of what they
    measure. The fit is continuous (fixed damping, no accept/reject), so G is finite."""
    onto = onto or (lambda clip: clip)
    p = np.asarray(positions, dtype=np.float64)
    fk = lambda q: kinematics.positions(onto(fit(skeleton, q)))
    base = fk(p)
    rng = np.random.default_rng(seed)
    return max(
        float(np.abs(fk(p + step * rng.choice([-1.0, 1.0], p.shape)) - base).max()) / step
        for _ in range(probes)
    )


def difference_bound(
    skeleton: Clip,
    gain: float,
    input_difference: float,
    scale: float,
    iterations: int = ITERATIONS,
) -> float:
    """Bound (cm) on ``max |FK(fit(a)) − FK(fit(b))|`` for two float32 fits (any padding, any
    batch) of inputs a, b with ``max |a − b| ≤ input_difference`` (cm) and coordinates within
    ``scale`` cm of the window's origin: ``G · (input_difference + iterations · c · u · scale)``,
    with ``c`` = the skeleton's levels + 1.

    First order in the perturbations. An input change δ moves the continuous fit's output by at
    most G δ (``gain``, :func:`sensitivity`). Each Levenberg–Marquardt iteration computes the
    nodes' positions through a chain of one rotation product per level of the skeleton (each
    rounded, relative error ≤ u) and subtracts the target (one more rounding): its residuals are
    those of exact arithmetic for targets moved by at most ``c · u · scale``, and the step it
    takes is that of those targets; ``iterations`` such steps add up to an input change of
    ``iterations · c · u · scale``, which moves the output by at most G times it.
    """
    c = len(_structure(skeleton).levels) + 1
    return gain * (input_difference + iterations * c * F32_UNIT_ROUNDOFF * scale)


STREAM_BUCKET = 16  # frames: the fewest a batched streaming solve is padded to
MAX_BATCH_FRAMES = 1024  # frames per batched streaming solve (more: several solves)


def stream_bucket(frames: int) -> int:
    """Padded length of a batched streaming solve: a power of two from ``STREAM_BUCKET`` to
    ``MAX_BATCH_FRAMES``, beyond that a multiple of it (few compiled programs)."""
    if frames > MAX_BATCH_FRAMES:
        return -(-frames // MAX_BATCH_FRAMES) * MAX_BATCH_FRAMES
    return max(STREAM_BUCKET, 1 << (max(1, frames) - 1).bit_length())


@dataclasses.dataclass
class Window:
    """Frames one :class:`StreamingFit` has ready to solve: clip frames ``start … until − 1``
    (``positions``) of which ``first … until − 1`` are final once solved; ``end``: the clip ends
    here. Made by :meth:`StreamingFit.prepare`, solved (with other streams' windows) by
    :func:`solve_windows`, given back with :meth:`StreamingFit.finish`."""

    fit: StreamingFit
    start: int
    first: int
    until: int
    positions: np.ndarray
    end: bool


class StreamingFit:
    """:func:`fit` of a growing clip: ``push(positions)`` → channel values of the frames now final.

    Each iteration of the solve couples a frame only to its two neighbours (their current
    iterate), so after ``iterations`` iterations frame t depends on the positions of frames
    t − iterations … t + iterations alone: frame t is final once frame t + iterations exists,
    and solving a window that starts ``iterations`` frames before the first frame still to give
    reproduces the whole-clip fit there. Concatenated ``push`` and ``flush`` outputs equal
    ``onto(fit(skeleton, positions)).values`` for the whole clip, up to float32 rounding of the
    differently padded solves (the fit is continuous in its input: :func:`sensitivity`).
    ``onto`` maps a fitted clip onto the output skeleton
    (:func:`gesture_jax.retarget.retarget` bound to a target, or nothing); Euler angles are made
    continuous with the frames already given, as the whole-clip ``np.unwrap`` does.

    ``group`` holds final frames back until that many are ready (fewer, larger solves, up to
    ``group − 1`` frames more latency). ``prepare`` / ``finish`` split a push in two so that a
    server solves the windows of all its streams in one call (:func:`solve_windows`).
    """

    def __init__(
        self,
        skeleton: Clip,
        onto: Callable[[Clip], Clip] | None = None,
        *,
        iterations: int = ITERATIONS,
        smoothness: float = SMOOTHNESS,
        group: int = 1,
    ):
        self.group = int(group)
        self.skeleton, self.onto = skeleton, onto or (lambda clip: clip)
        self.structure = _structure(skeleton)
        self.iterations, self.smoothness = int(iterations), float(smoothness)
        out = self.onto(skeleton.with_values(np.zeros((1, skeleton.num_channels))))
        self.output_skeleton = out.with_values(out.values[:0])
        self._rotation = np.array(
            [c.endswith("rotation") for j in out.joints for c in j.channels], dtype=bool
        )
        self.reset()

    @property
    def lookahead(self) -> int:
        """Frames after a frame that must exist before it is final."""
        return self.iterations if self.structure.free else 0

    def reset(self) -> None:
        """Start a new clip."""
        self._positions = np.zeros((0, len(self.skeleton.joints), 3))
        self._base = 0  # clip frame index of self._positions[0]
        self._origin = None
        self._last = None  # the last values row given (continuity of the Euler angles)
        self.num_frames = 0  # frames given so far

    def prepare(self, positions: np.ndarray, end: bool = False) -> Window | None:
        """Append (k, N, 3) positions; the window to solve now (None: no group is ready yet).
        ``end``: the clip ends after them (the window holds every remaining frame)."""
        positions = np.asarray(positions, dtype=np.float64)
        self._positions = np.concatenate([self._positions, positions])
        total = self._base + len(self._positions)
        until = total if end else total - self.lookahead
        if not end and until - self.num_frames < self.group:
            return None
        start = max(0, self.num_frames - self.lookahead)
        window = self._positions[start - self._base :]
        return Window(self, start, self.num_frames, max(until, self.num_frames), window, end)

    def finish(self, window: Window, values: np.ndarray) -> np.ndarray:
        """The (m, C) output channel values of the window's final frames, from its solved
        values (the window's frames × the fit skeleton's channels); after an ``end`` window,
        reset."""
        keep = slice(window.first - window.start, window.until - window.start)
        if window.until > window.first:
            values = self.onto(self.skeleton.with_values(values[keep])).values
            if self._last is not None:
                rot = self._rotation
                values[:, rot] = np.unwrap(
                    np.concatenate([self._last[None, rot], values[:, rot]]), period=360.0, axis=0
                )[1:]
            self._last = values[-1].copy()
        else:
            values = np.zeros((0, self.output_skeleton.num_channels))
        self.num_frames = window.until
        if window.end:
            self.reset()
        else:
            drop = max(0, window.until - self.lookahead) - self._base
            self._positions, self._base = self._positions[drop:], self._base + drop
        return values

    def push(self, positions: np.ndarray) -> np.ndarray:
        """Append (k, N, 3) positions → (m, C) channel values of the frames now final."""
        window = self.prepare(positions)
        if window is None:
            return np.zeros((0, self.output_skeleton.num_channels))
        return self.finish(window, solve_windows([window])[0])

    def flush(self) -> np.ndarray:
        """The clip ends here: the remaining frames' values; then reset."""
        window = self.prepare(np.zeros((0, len(self.skeleton.joints), 3)), end=True)
        return self.finish(window, solve_windows([window])[0])


def solve_windows(windows: list[Window]) -> list[np.ndarray]:
    """Solved channel values (frames × the fit skeleton's channels) of every window, windows of
    streams on one skeleton solved together: one analytic start and one compiled
    Levenberg–Marquardt call per ``MAX_BATCH_FRAMES`` frames (a window never shares a frame with
    another: each is fitted as its own clip)."""
    out: list[np.ndarray | None] = [None] * len(windows)
    groups: dict[tuple, list[int]] = {}
    for i, w in enumerate(windows):
        f = w.fit
        key = (id(f.skeleton), f.structure, f.iterations, f.smoothness)
        groups.setdefault(key, []).append(i)
    for members in groups.values():
        batch: list[int] = []
        for i in [*members, None]:
            frames = sum(len(windows[b].positions) for b in batch)
            if batch and (i is None or frames + len(windows[i].positions) > MAX_BATCH_FRAMES):
                for b, values in zip(batch, _solve_batch([windows[b] for b in batch])):
                    out[b] = values
                batch = []
            if i is not None:
                batch.append(i)
    return out


def _solve_batch(windows: list[Window]) -> list[np.ndarray]:
    fit = windows[0].fit
    if not all(len(w.positions) for w in windows):  # nothing to solve in an empty one
        full = [w for w in windows if len(w.positions)]
        solved = iter(_solve_batch(full) if full else [])
        empty = np.zeros((0, fit.skeleton.num_channels))
        return [next(solved) if len(w.positions) else empty for w in windows]
    lengths = [len(w.positions) for w in windows]
    bounds = np.cumsum([0, *lengths])
    positions = np.concatenate([w.positions for w in windows])
    values = kinematics.solve_rotations(fit.skeleton, positions).values
    if fit.structure.free and len(positions):
        for w, a in zip(windows, bounds):  # a stream keeps its first frame's root as the origin
            if w.fit._origin is None and len(w.positions):
                w.fit._origin = _root_values(fit.skeleton, values[a : a + 1])[0]
        origins = [w.fit._origin for w in windows]
        values = _refine(
            fit.skeleton,
            fit.structure,
            values,
            positions,
            lengths,
            origins,
            fit.iterations,
            fit.smoothness,
            stream_bucket,
        )
    # angles were unwrapped across the windows: undo whole turns, so that each window starts in
    # (−180°, 180°] as a clip of its own does (finish makes later windows continuous again)
    rotation = np.array([c.endswith("rotation") for j in fit.skeleton.joints for c in j.channels])
    for a, b in zip(bounds[:-1], bounds[1:]):
        if b > a:
            values[a:b, rotation] -= 360.0 * np.round(values[a, rotation] / 360.0)
    return np.split(values, bounds[1:-1])
