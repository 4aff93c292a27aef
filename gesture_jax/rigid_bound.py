"""How far the rigid fit's output moves when its input does: its gain and the difference bound
that streamed-vs-offline comparisons use.

The gain G of :func:`gesture_jax.rigid.fit` at positions p is the ∞-norm of the Jacobian of ``p ↦
FK(onto(fit(p)))`` (FK: every node's global position, cm per cm): ``max_k Σ_j |∂FK_k/∂p_j|`` over
output coordinates k and input coordinates j. For any change δ of the input with ``max |δ| ≤ d`` the
output moves by at most ``G d + O(d²)`` in every coordinate: the first-order worst case, attained by
δ = d · sign(row k). :func:`row_sums` computes the row sums exactly, by forward-mode differentiation
of the fit as exact arithmetic would compute it (in float64): the analytic start
(:func:`gesture_jax.kinematics.solve_rotations`, in JAX as
:func:`gesture_jax.rigid_start.analytic_start`, tested equal to it) and the Levenberg–Marquardt
iterations of :func:`gesture_jax.rigid._solve`. Frame t of the fit depends on frames t ±
``iterations`` alone (the start is per frame, each iteration couples neighbours), so one tangent
perturbs coordinate j of every (2 · ``iterations`` + 1)-th frame at once and still gives each output
frame the column of one input frame: 3 N (2 · iterations + 1) tangents give the whole banded
Jacobian. Each costs about one fit of the clip (the step's derivative is matrix-free, its solve
reuses the primal's factor): seconds for the tests' 12-node skeleton on 16-57 frames, about two
CPU minutes for the 64-node skeleton on 60-80 frames (tests/test_serve.py computes it once for the
BVH outputs it checks).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gesture_jax import kinematics
from gesture_jax.bvh import Clip
from gesture_jax.rigid import (
    ITERATIONS,
    SMOOTHNESS,
    _chain,
    _root_values,
    _skew,
    _solve,
    _structure,
    _vee_skew,
)
from gesture_jax.rigid_start import _swap, analytic_start, channel_values, float64

F32_UNIT_ROUNDOFF = 2.0**-24  # u: float32 rounds a real x to x (1 + e), |e| ≤ u
FD_STEP = 1e-5  # radians and cm: central differences of ``onto`` (float64), see row_sums


def _fitted(
    skeleton: Clip, p: jax.Array, origin: np.ndarray, iterations: int, smoothness: float
) -> tuple[jax.Array, jax.Array]:
    """Local rotations (T, N, 3, 3) and root translation (T, 3) of :func:`gesture_jax.rigid.fit`
    of one clip p (T, N, 3), in p's precision, centred on ``origin`` (a constant: in exact
    arithmetic the fit does not depend on it)."""
    structure = _structure(skeleton)
    local, root = analytic_start(skeleton, p)
    if not structure.free:
        return local, root
    t = p.shape[0]
    weights = np.zeros((t, 2))
    weights[1:, 0] = weights[:-1, 1] = 1.0
    local, root = _solve(
        structure,
        jnp.asarray(skeleton.offsets, p.dtype),
        local,
        root - origin,
        p - origin,
        jnp.asarray(weights, p.dtype),
        jnp.full((len(structure.free),), smoothness, p.dtype),
        iterations=int(iterations),
    )
    return local, root + origin


def _forward(skeleton: Clip, local: jax.Array, root: jax.Array) -> jax.Array:
    """Every node's global position (T, N, 3) for local rotations and the root's translation."""
    trans = jnp.broadcast_to(jnp.asarray(skeleton.offsets, root.dtype), local.shape[:-1])
    return _chain(_structure(skeleton), local, trans.at[:, 0].set(root))[0]


def _output_jacobian(
    skeleton: Clip,
    local: np.ndarray,
    root: np.ndarray,
    onto: Callable[[Clip], Clip] | None,
    h: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the Jacobian (T, K, 3 N + 3) of the output's positions with respect to every
    node's local rotation increment η (``local · exp([η]×)``, radians) and the root's
    translation (cm), and the entrywise size of its error: without ``onto`` exact (forward
    mode, float64; no error), with it :func:`_onto_jacobian`."""
    if onto is not None:
        return _onto_jacobian(skeleton, local, root, onto, h)
    t, n = local.shape[:2]
    with float64():

        def frame(eta, r, lt):  # I + [η]× is exp([η]×) to first order: all a Jacobian at 0 needs
            turned = lt @ (jnp.eye(3, dtype=lt.dtype) + _skew(eta.reshape(n, 3)))
            return _forward(skeleton, turned[None], r[None]).reshape(-1)

        def one(lt, r):
            x = jnp.zeros(3 * n + 3, lt.dtype)
            return jax.jacfwd(lambda x: frame(x[:-3], r + x[-3:], lt))(x)

        jac = np.asarray(jax.jit(jax.vmap(one))(jnp.asarray(local), jnp.asarray(root)))
    return jac, np.zeros_like(jac)


def _onto_jacobian(
    skeleton: Clip, local: np.ndarray, root: np.ndarray, onto: Callable[[Clip], Clip], h: float
) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the Jacobian (T, K, 3 N + 3) of ``FK(onto(values(local · exp([η]×), root)))``
    with respect to every node's local rotation increment η (radians) and the root (cm), by
    central differences of step ``h`` in float64 (one call of ``onto`` on every perturbed copy
    of the clip: ``onto`` maps each frame on its own), and the entrywise size of its error,
    estimated by Richardson's rule as ``|D(h) − D(2h)|`` (three times the h² truncation term
    of D(h) where the differences are in their asymptotic regime, plus float64's rounding)."""
    t, n = local.shape[:2]
    shifts = [np.zeros((n + 1, 3))]
    for i in range(3 * n + 3):
        for sign in (1.0, -1.0):
            for size in (h, 2.0 * h):
                shifts.append(np.zeros((n + 1, 3)))
                shifts[-1].flat[i] = sign * size
    shifts = np.stack(shifts)  # (S, N + 1, 3): η of every node, then the root's shift
    turned = local[None] @ _exp64(shifts[:, None, :n])
    moved = root[None] + shifts[:, None, n]
    clip = skeleton.with_values(
        channel_values(skeleton, turned.reshape(-1, n, 3, 3), moved.reshape(-1, 3))
    )
    fk = kinematics.positions(onto(clip)).reshape(len(shifts), t, -1)
    fk = fk[1:].reshape(3 * n + 3, 2, 2, t, -1)  # (coordinate, sign, size, T, K)
    d_h = (fk[:, 0, 0] - fk[:, 1, 0]) / (2.0 * h)
    d_2h = (fk[:, 0, 1] - fk[:, 1, 1]) / (4.0 * h)
    return np.moveaxis(d_h, 0, -1), np.moveaxis(np.abs(d_h - d_2h), 0, -1)


def _exp64(v: np.ndarray) -> np.ndarray:
    """Rotation matrices exp([v]×) (..., 3, 3) of rotation vectors v (..., 3), float64."""
    theta = np.linalg.norm(v, axis=-1)[..., None, None]
    safe = np.where(theta > 0, theta, 1.0)
    k = np.zeros(v.shape + (3,))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    k[..., 1, 0], k[..., 2, 0], k[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    a = np.where(theta > 0, np.sin(safe) / safe, 1.0)
    b = np.where(theta > 0, (1.0 - np.cos(safe)) / safe**2, 0.5)
    return np.eye(3) + a * k + b * (k @ k)


def row_sums(
    skeleton: Clip,
    positions: np.ndarray,
    ontos: Sequence[Callable[[Clip], Clip] | None] = (None,),
    *,
    iterations: int = ITERATIONS,
    smoothness: float = SMOOTHNESS,
    step: float = FD_STEP,
) -> list[np.ndarray]:
    """For each output map ``onto`` of ``ontos``, ``Σ_j |∂FK_k/∂p_j|`` (T, M, 3) for every output
    coordinate k of ``FK(onto(fit(p)))`` at p = ``positions`` (T, N, 3): how far, to first order,
    each output node moves at most (cm) per cm that every input coordinate moves (see the
    module's description). The fit's tangents, most of the cost, are computed once for all maps.

    The fit's derivatives (with respect to every node's local rotation increment and the root)
    are exact, forward mode in float64, and so is the output's for ``onto`` None (no map). For
    a map of each frame of a fitted clip onto another skeleton (numpy) each frame's Jacobian
    of ``FK(onto(·))`` is taken by central differences (``step``, float64) and the row sums are
    those of the product plus ``|D(h) − D(2h)| · |∂fit/∂p|``, the differences' estimated error
    (Richardson: an estimate, not a bound, of their truncation and rounding).
    Neglected: terms of second order in the perturbation, and that the fit is only piecewise
    smooth (its trust region clamps a step whose turn exceeds ``rigid._MAX_TURN``; a
    perturbation that moves a step across that threshold meets the other piece's Jacobian).
    """
    p = np.asarray(positions, dtype=np.float64)
    t, n = p.shape[:2]
    structure = _structure(skeleton)
    span = min(t, 2 * int(iterations) + 1 if structure.free else 1)
    origin = _root_values(skeleton, kinematics.solve_rotations(skeleton, p[:1]).values)[0]
    with float64():

        def state(q):
            local, root = _fitted(skeleton, q, origin, iterations, smoothness)
            return jnp.concatenate([local.reshape(t, -1), root], axis=-1)

        def tangents(q, dq):  # dq (3 N, T, N, 3): one tangent per input coordinate
            out, d_out = jax.vmap(lambda d: jax.jvp(state, (q,), (d,)), out_axes=(None, 0))(dq)
            local = out[:, : 9 * n].reshape(t, n, 3, 3)
            d_local = d_out[..., : 9 * n].reshape(-1, t, n, 3, 3)
            eta = _vee_skew(_swap(local) @ d_local).reshape(len(dq), t, -1)  # Lᵀ dL = [η]×
            return out, jnp.concatenate([eta, d_out[..., 9 * n :]], axis=-1)

        tangents = jax.jit(tangents)
        q = jnp.asarray(p)
        totals = [0.0] * len(ontos)
        for r in range(span):  # the input frames r, r + span, …: no output frame sees two
            dq = np.zeros((3 * n, t, 3 * n))
            dq[np.arange(3 * n), r::span, np.arange(3 * n)] = 1.0
            out, d = jax.device_get(tangents(q, jnp.asarray(dq.reshape(3 * n, t, n, 3))))
            if r == 0:
                local, root = out[:, : 9 * n].reshape(t, n, 3, 3), out[:, 9 * n :]
                jacobians = [_output_jacobian(skeleton, local, root, o, step) for o in ontos]
            for k, (jac, err) in enumerate(jacobians):
                moved = np.abs(np.einsum("tkj,btj->btk", jac, d)).sum(0)
                totals[k] = totals[k] + moved + np.einsum("tkj,btj->tk", err, np.abs(d))
    return [total.reshape(t, -1, 3) for total in totals]


def sensitivity(
    skeleton: Clip, positions: np.ndarray, onto: Callable[[Clip], Clip] | None = None, **options
) -> float:
    """The fit's gain G (cm per cm): the ∞-norm of the Jacobian of ``p ↦ FK(onto(fit(p)))`` at
    ``positions`` (``onto`` None: the fitted clip itself), the largest of :func:`row_sums`
    (``options``: its keywords). An input change with ``max |δ| ≤ d`` moves every output
    coordinate by at most ``G d`` to first order; G ≥ 1 where the root has all three position
    channels (a shift of every input shifts the output by as much)."""
    return float(row_sums(skeleton, positions, (onto,), **options)[0].max())


def rounding_shift(skeleton: Clip, scale: float, iterations: int = ITERATIONS) -> float:
    """The input change (cm) that one float32 fit's rounding is modelled as, for coordinates
    within ``scale`` cm of the window's origin: ``(iterations + 2) · c · u · scale`` with ``c``
    = the skeleton's levels + 1 (see :func:`difference_bound`)."""
    c = len(_structure(skeleton).levels) + 1
    return (int(iterations) + 2) * c * F32_UNIT_ROUNDOFF * scale


def difference_bound(
    skeleton: Clip,
    gain: float,
    input_difference: float,
    scale: float,
    iterations: int = ITERATIONS,
) -> float:
    """Bound (cm) on ``max |FK(fit(a)) − FK(fit(b))|`` for two float32 fits (any padding, any
    batch, whole-clip or streamed, any CPU) of inputs a, b with ``max |a − b| ≤
    input_difference`` (cm) and coordinates within ``scale`` cm of the window's origin:
    ``G · (input_difference + 2 ρ)``, ρ = :func:`rounding_shift`, G = ``gain``
    (:func:`sensitivity` at a or b).

    First order in the perturbations (O(δ²) and O(u²) terms left out). An input change δ moves
    the exact fit's output by at most G δ. Each fit's float32 rounding is modelled as a change
    of its input by at most ρ: the targets' rounding on entry (u · scale); in each
    Levenberg–Marquardt iteration the nodes' positions, computed through a chain of one
    rotation product per level of the skeleton (each rounded, relative error ≤ u) less the
    target (one more rounding), so that its residuals are those of exact arithmetic for
    targets moved by at most ``c · u · scale``; and the output's own rounding, one more
    ``c · u · scale`` (it needs no G, and G ≥ 1). Two fits each carry their own ρ. A streamed
    fit (:mod:`gesture_jax.rigid_stream`'s staircase) takes the same per-frame steps from the
    same float32 iterates, only batched differently, so the same model covers it. Not
    modelled: the rounding of the normal equations, of their Cholesky solve and of the
    rotation update, which perturb each step by a relative O(κ u) (κ: the damped system's
    condition number) rather than by an absolute amount: it shrinks with the step, and the
    tests check the model against the float64 fit.
    """
    return gain * (input_difference + 2.0 * rounding_shift(skeleton, scale, iterations))
