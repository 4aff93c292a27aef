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
joint's subtree, non-zero only between a joint and its ancestors: it is formed, factored
without fill and solved in that tree layout (:mod:`gesture_jax.rigid_tree`), every frame of a
batch at once, in O(joints · depth²) per frame rather than O(joints³) for a dense solve. The
smoothness term ``λ Σ ‖L_t − L_{t±1}‖²_F`` on each joint's local rotation matrix is linearised
with the neighbouring frames held at the current iterate (block Jacobi), which keeps the frames
independent within an iteration. Each joint turns by at most ``_MAX_TURN`` per step (a trust
region: short finger bones far from their targets ask for turns the linear model mispredicts),
and every step is taken, with a damping that follows a fixed schedule (``_damping``): without a
per-frame accept/reject test the fit is a continuous function of its input, so positions that
differ by float32 rounding (streamed and offline network outputs) give fits within
:func:`gesture_jax.rigid_bound.difference_bound` of each other, in any padding or batch of
windows, or iterated frame by frame as a stream's frames arrive (each iteration is one function
of a frame's and its neighbours' iterates, :func:`_iterate`). Joints with one or two rotation
channels, and joints below which every node coincides with the joint, keep the analytic solve's
angles; position channels below the root are held at the joint's OFFSET, so bone lengths never
change. The fit of a growing clip is :mod:`gesture_jax.rigid_stream`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import kinematics, rigid_tree
from gesture_jax.bvh import Clip

ITERATIONS = 6  # Levenberg–Marquardt iterations
SMOOTHNESS = 2.0  # λ, cm² per unit of squared Frobenius distance between neighbouring rotations
_BUCKET = 256  # frames: clip lengths are padded to a multiple of this to reuse compiled programs
_MU_START, _MU_DECAY, _MU_MIN = 0.1, 3.0, 1e-2  # damping schedule (relative to JᵀJ's diagonal)
_MAX_TURN = 0.3  # radians: the most one joint turns in one step
_CHUNK = 32  # frames whose systems are solved together (their tree layout stays in cache)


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
    float32 keeps its precision for skeletons far from the origin. Each level's nodes are
    computed from the level above (gathered from its own arrays) and the levels are put in node
    order once at the end: no copy of the whole skeleton per level (a scatter per level was most
    of the cost of differentiating the fit with many tangents, :mod:`gesture_jax.rigid_bound`).
    """
    parents = np.asarray(structure.parents)
    above = np.asarray(structure.levels[0])
    glob, rel = [local[:, above]], [jnp.zeros_like(trans[:, above])]
    for level in structure.levels[1:]:
        idx = np.asarray(level)
        par = np.searchsorted(above, parents[idx])  # each parent's place in the level above
        pg = glob[-1][:, par]
        glob.append(pg @ local[:, idx])
        rel.append(rel[-1][:, par] + jnp.einsum("tkij,tkj->tki", pg, trans[:, idx]))
        above = idx
    order = np.argsort(np.concatenate(structure.levels))  # node i's place in the levels' order
    glob = jnp.concatenate(glob, axis=1)[:, order]
    rel = jnp.concatenate(rel, axis=1)[:, order]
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


def _members(structure: _Structure) -> np.ndarray:
    """Subtree membership (A, N) of the fitted joints: ``[a, m]`` = node m is joint a or lies
    below it."""
    n = len(structure.parents)
    below = np.eye(n, dtype=bool)  # below[a, m]: m is a or a descendant of a
    for m in range(n):
        p = structure.parents[m]
        while p >= 0:
            below[p, m] = True
            p = structure.parents[p]
    return below[np.asarray(structure.free)].astype(np.float32)


def _tree_system(structure, pos, smooth_h, mu):
    """One frame's damped Gauss–Newton matrix ``H + diag(mu · diag(H) + 1e-3)`` in the tree
    layout of :mod:`gesture_jax.rigid_tree` (A + 2, K, 3, 3), P = 3 · fitted joints + 3
    unknowns (its right-hand side: :func:`_gradient`).

    With q_n = p_n − p_b for the nodes n below joint b, the block of b with its ancestor (or b
    itself) a is Σ_n ((q_n + α)·q_n) I − q_n (q_n + α)ᵀ, α = p_b − p_a: b's subtree moments Σ
    q_n and Σ q_n q_nᵀ, from the nodes' moments by one product with the membership matrix
    (positions centred on the root keep float32's cancellation error at ~1e-4 of a finger's
    block). Unrelated joints move no node together (no block); the translation's blocks are the
    node count and [Σ_{n below b} (p_n − p_b)]×.
    """
    layout = rigid_tree.tree(structure.parents, structure.free)
    member = _members(structure)
    free = np.asarray(structure.free)
    a = len(free)
    axes = jnp.asarray(structure.root_axes, pos.dtype)
    pos = pos - pos[0]
    pa = pos[free]
    s0 = jnp.asarray(member.sum(1), pos.dtype)
    m1 = member @ pos
    m2 = (member @ (pos[:, :, None] * pos[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
    s1 = m1 - s0[:, None] * pa  # Σ_{n below b} (p_n − p_b)
    outer = lambda x, y: x[..., :, None] * y[..., None, :]
    s2 = m2 - outer(pa, m1) - outer(m1, pa) + s0[:, None, None] * outer(pa, pa)
    anc = layout.ancestors[:a]  # (A, K): each joint's ancestor rows, the translation last
    alpha = pa[:, None] - jnp.concatenate([pa, jnp.zeros((2, 3), pos.dtype)])[anc]  # p_b − p_a
    scal = jnp.trace(s2, axis1=1, axis2=2)[:, None] + jnp.einsum("bi,bki->bk", s1, alpha)
    scal = scal.at[:, 0].add(smooth_h)
    eye = jnp.eye(3, dtype=pos.dtype)
    rot = scal[..., None, None] * eye - s2[:, None] - outer(s1[:, None], alpha)
    trans = jnp.swapaxes(_skew(s1) * axes, -1, -2)[:, None]  # H[translation, b]
    joints = jnp.where((anc == a)[..., None, None], trans, rot) * layout.valid[:a, :, None, None]
    rest = jnp.zeros((2,) + joints.shape[1:], pos.dtype)
    rest = rest.at[0, 0].set(jnp.diag(axes * pos.shape[0])).at[1, 0].set(eye)
    blocks = jnp.concatenate([joints, rest])
    diag = blocks[:, 0] * eye
    return blocks.at[:, 0].add(mu * diag + 1e-3 * eye)


def _factored(structure, pos, glob, tgt, s_vee, n, mu, lam):
    """Every frame's damped system factored (:func:`gesture_jax.rigid_tree.factor`) and its
    right-hand side (F, A + 2, 3) (:func:`_steps`'s arguments)."""
    layout = rigid_tree.tree(structure.parents, structure.free)
    system = jax.vmap(lambda p, s, m: _tree_system(structure, p, s, m))
    blocks = system(pos, 2.0 * lam * n[:, None], mu)
    g = jax.vmap(lambda p, t, gl, sv, la: _gradient(structure, p, t, gl, sv, la))
    return layout, rigid_tree.factor(layout, blocks), _rows(g(pos, tgt, glob, s_vee, lam))


def _rows(x: jax.Array) -> jax.Array:
    """Unknowns (F, P) as the tree layout's rows (F, A + 2, 3) (the spare row zero)."""
    return jnp.pad(x.reshape(len(x), -1, 3), ((0, 0), (0, 1), (0, 0)))


def _unrows(x: jax.Array) -> jax.Array:
    """The inverse of :func:`_rows`."""
    return x[:, :-1].reshape(len(x), -1)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _steps(structure, pos, glob, tgt, s_vee, n, mu, lam):
    """Every frame's damped Gauss–Newton step (F, P) from its nodes' positions ``pos`` (F, N,
    3), global rotations ``glob``, targets ``tgt``, smoothness pull ``s_vee`` (F, A, 3),
    neighbour count ``n`` (F,), damping ``mu`` (F,) and smoothness weights ``lam`` (F, A)."""
    layout, fac, g = _factored(structure, pos, glob, tgt, s_vee, n, mu, lam)
    return -_unrows(rigid_tree.solve(layout, fac, g))


@_steps.defjvp
def _steps_jvp(structure, primals, tangents):
    # With the damped system D x = g and step −x: dx = D⁻¹ (dg − dD · x), by the primal's
    # factor (under vmap over tangents, every tangent one more right-hand side) and the
    # matrix-free product D x (O(N · A) per tangent, where forming dD would cost O(A · depth)
    # and differentiating the factorisation more): rigid_bound differentiates with many tangents
    pos, glob, tgt, s_vee, n, mu, lam = primals
    d_pos, d_glob, d_tgt, d_s_vee = tangents[:4]
    layout, fac, g = _factored(structure, pos, glob, tgt, s_vee, n, mu, lam)
    x = _unrows(rigid_tree.solve(layout, fac, g))
    gradient = jax.vmap(lambda p, t, gl, sv, la: _gradient(structure, p, t, gl, sv, la))
    dg = jax.jvp(
        lambda p, t, gl, sv: gradient(p, t, gl, sv, lam),
        (pos, tgt, glob, s_vee),
        (d_pos, d_tgt, d_glob, d_s_vee),
    )[1]
    product = jax.vmap(lambda p, v, s, m: _damped_product(structure, p, v, s, m))
    d_dx = jax.jvp(lambda p: product(p, x, 2.0 * lam * n[:, None], mu), (pos,), (d_pos,))[1]
    return -x, -_unrows(rigid_tree.solve(layout, fac, _rows(dg - d_dx)))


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
    amount, see :mod:`gesture_jax.rigid_bound`).
    """

    def body(k, state):
        local, root = state
        prev, nxt = _neighbours(local)
        return _iterate(structure, offsets, local, root, prev, nxt, target, weights, lam, k)

    return jax.lax.fori_loop(0, iterations, body, (local, root))


def _iterate(structure, offsets, local, root, prev, nxt, target, weights, lam, k):
    """Iteration k of frames (F, …) whose neighbours' iterates are ``prev`` and ``nxt``
    (F, N, 3, 3), weighted by ``weights`` (F, 2): the next (local, root). Each frame's step
    depends on its own iterate, its neighbours' and k alone (block Jacobi), so frames may be
    iterated in any batches: :func:`_solve` takes a clip's frames at once, the streaming fit
    (:mod:`gesture_jax.rigid_stream`) a staircase of frames at different iterations.

    The frames' systems are solved together in the tree layout (:mod:`gesture_jax.rigid_tree`),
    without LAPACK, so fits run concurrently, on every core (the analytic start's batched 3 × 3
    SVDs are not split over XLA's pool either: test_rigid runs fits in several threads at
    once)."""
    free = np.asarray(structure.free)
    axes = jnp.asarray(structure.root_axes, root.dtype)
    count = weights.sum(1)
    mu = jnp.full(count.shape, _damping(k), root.dtype)
    trans = jnp.broadcast_to(offsets, target.shape).at[:, 0].set(root)
    pos, glob = _chain(structure, local, trans)
    lt = jnp.swapaxes(local[:, free], -1, -2)
    s_vee = weights[:, 0, None, None] * _vee_skew(lt @ prev[:, free]) + weights[
        :, 1, None, None
    ] * _vee_skew(lt @ nxt[:, free])
    lam = jnp.broadcast_to(lam, (len(count), len(free)))
    args = (pos, glob, target, s_vee, count, mu, lam)
    frames = len(count)
    chunks = -(-frames // _CHUNK)
    if chunks > 1:
        pad = chunks * _CHUNK - frames
        padded = [jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]) for x in args]
        split = [x.reshape((chunks, _CHUNK) + x.shape[1:]) for x in padded]
        delta = jax.lax.map(lambda c: _steps(structure, *c), split)
        delta = delta.reshape((chunks * _CHUNK,) + delta.shape[2:])[:frames]
    else:
        delta = _steps(structure, *args)
    omega = delta[:, :-3].reshape(-1, len(free), 3)
    size = jnp.linalg.norm(omega, axis=-1, keepdims=True)
    omega = omega * jnp.minimum(1.0, _MAX_TURN / jnp.maximum(size, 1e-12))
    v = jnp.einsum("taji,taj->tai", glob[:, free], omega)  # Gᵀω: the increment in local axes
    return local.at[:, free].set(local[:, free] @ _exp(v)), root + delta[:, -3:] * axes


def _gradient(structure, pos, tgt, glob, s_vee, lam):
    """The right-hand side g of the Gauss–Newton system (:func:`_tree_system` its matrix):
    Jᵀ (pos − tgt) plus the smoothness pull (the halved gradient of λ Σ_s ‖L exp([v]×) − L_s‖² at
    v = 0, with ω = G v)."""
    member = _members(structure)
    free = np.asarray(structure.free)
    axes = jnp.asarray(structure.root_axes, pos.dtype)
    residual, pos = pos - tgt, pos - pos[0]
    sm_g = -2.0 * lam[:, None] * jnp.einsum("aij,aj->ai", glob[free], s_vee)
    g_rot = member @ jnp.cross(pos, residual) - jnp.cross(pos[free], member @ residual) + sm_g
    return jnp.concatenate([g_rot.reshape(-1), axes * residual.sum(0)])


def _damped_product(structure, pos, x, smooth_h, mu):
    """``(H + diag(mu · diag(H) + 1e-3)) x`` for the Gauss–Newton matrix H of
    :func:`_tree_system`, without forming H: the nodes' displacements u = J x, then Jᵀ u."""
    member = _members(structure)
    free = np.asarray(structure.free)
    axes = jnp.asarray(structure.root_axes, pos.dtype)
    pos = pos - pos[0]
    pa, s0 = pos[free], jnp.asarray(member.sum(1), pos.dtype)
    omega, shift = x[:-3].reshape(-1, 3), x[-3:] * axes
    u = jnp.cross(member.T @ omega, pos) - member.T @ jnp.cross(omega, pa) + shift
    h_rot = member @ jnp.cross(pos, u) - jnp.cross(pa, member @ u) + smooth_h[:, None] * omega
    h_x = jnp.concatenate([h_rot.reshape(-1), axes * u.sum(0)])
    # diagonal of H: Σ_{n below a} (|q|² − q_i²) with q = p_n − p_a, and the node count
    sq = member @ pos**2 - 2.0 * pa * (member @ pos) + s0[:, None] * pa**2
    diag_rot = sq.sum(1, keepdims=True) - sq + smooth_h[:, None]
    diag = jnp.concatenate([diag_rot.reshape(-1), axes * pos.shape[0]])
    return h_x + (mu * diag + 1e-3) * x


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
    values = _refine(skeleton, structure, init.values, positions, iterations, smoothness)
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


def _start_state(skeleton: Clip, init: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where the fit starts from the analytic solve's channel values ``init`` (T, C): the
    values it writes its result into (position channels below the root held at the OFFSET:
    fixed bone lengths), every node's local rotation (T, N, 3, 3) and the root's translation
    (T, 3)."""
    starts = skeleton.channel_starts
    values = init.copy()
    local = np.broadcast_to(np.eye(3), (len(init), len(skeleton.joints), 3, 3)).copy()
    for j, joint in enumerate(skeleton.joints):
        cols = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        axes = "".join(joint.channels[k][0] for k in cols)
        local[:, j] = kinematics.euler_matrices(axes, values[:, starts[j] + np.array(cols, int)])
        if j > 0:
            for k, c in enumerate(joint.channels):
                if c.endswith("position"):
                    values[:, starts[j] + k] = joint.offset["XYZ".index(c[0])]
    return values, local, _root_values(skeleton, values)


def _write_fit(skeleton: Clip, structure: _Structure, values, local, root) -> None:
    """Write a fit's local rotations (T, N, 3, 3) of the fitted joints and root translation
    (T, 3) into its start's channel values (T, C) (:func:`_start_state`), in place."""
    for k, c in enumerate(skeleton.joints[0].channels):
        if c.endswith("position"):
            values[:, k] = root[:, "XYZ".index(c[0])]
    write_rotations(skeleton, values, local, structure.free)


def _refine(
    skeleton: Clip,
    structure: _Structure,
    init: np.ndarray,
    positions: np.ndarray,
    iterations: int,
    smoothness: float,
) -> np.ndarray:
    """Channel values (T, C) of the Levenberg–Marquardt fit of a clip, from the analytic
    solve's values ``init`` (T, C), in one compiled call (frames padded to a multiple of
    ``_BUCKET``), centred on the first frame's root so float32 keeps sub-micrometre steps far
    from the origin. Rotation channels come out continuous, the first frame in (−180°, 180°].
    """
    t = len(init)
    values, local, root = _start_state(skeleton, init)
    origin = root[0]
    padded = -(-t // _BUCKET) * _BUCKET
    pad = lambda x: np.concatenate([x, np.repeat(x[-1:], padded - t, axis=0)]).astype(np.float32)
    weights = np.zeros((padded, 2), np.float32)
    weights[1:t, 0] = weights[: t - 1, 1] = 1.0
    new_local, new_root = jax.device_get(
        _solve(
            structure,
            jnp.asarray(skeleton.offsets, jnp.float32),
            jnp.asarray(pad(local)),
            jnp.asarray(pad(root - origin)),
            jnp.asarray(pad(np.asarray(positions, np.float64) - origin)),
            jnp.asarray(weights),
            jnp.full((len(structure.free),), smoothness, jnp.float32),
            iterations=int(iterations),
        )
    )
    new_root = np.asarray(new_root, np.float64)[:t] + origin
    _write_fit(skeleton, structure, values, np.asarray(new_local, np.float64)[:t], new_root)
    return values


def write_rotations(skeleton: Clip, values: np.ndarray, local: np.ndarray, joints) -> None:
    """Write the local rotations (T, N, 3, 3) of ``joints`` into channel values (T, C), in place,
    as each joint's rotation channels express them (joints of one channel order converted to
    Euler angles together)."""
    columns: dict[str, tuple[list, list]] = {}  # channel order → (joints, their columns)
    starts = skeleton.channel_starts
    for j in joints:
        joint = skeleton.joints[j]
        cols = [k for k, c in enumerate(joint.channels) if c.endswith("rotation")]
        axes = "".join(joint.channels[k][0] for k in cols)
        group = columns.setdefault(axes, ([], []))
        group[0].append(j)
        group[1].extend(starts[j] + k for k in cols)
    for axes, (group, cols) in columns.items():
        angles = kinematics.matrices_to_channels(local[:, group], axes)  # (T, joints, axes)
        values[:, cols] = angles.reshape(len(values), -1)
