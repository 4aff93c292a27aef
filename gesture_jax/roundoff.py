"""First-order bounds on the float32 rounding error of a JAX function, for any evaluation order.

Streamed and offline generation run the same network on the same features, but in differently
batched programs: XLA blocks the dot products and splits the reductions differently, so the
outputs differ in their last bits, and by how much depends on the CPU. A tolerance measured on
one machine fails on the next. :func:`rounding_bound` instead bounds, per output element,
``|fl(f)(x) − f(x)|`` for *every* float32 evaluation of ``f``'s operations, by running error
analysis (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., §2.2 and §3.1):

* each add, subtract or multiply returns ``v (1 + δ)`` with ``|δ| ≤ u = 2⁻²⁴`` (a divide ≤ 2u,
  which allows a reciprocal then a multiply; a fused multiply-add rounds less, never more);
* a dot product or sum of n terms, in any order and blocking, is within ``γₙ Σ|aᵢ bᵢ|`` of the
  exact one, ``γₙ = n u / (1 − n u)`` (Higham, Lemma 3.1 and (3.5));
* a transcendental (tanh, logistic, exp, log, rsqrt, …) is within ``TRANSCENDENTAL_ULPS`` units
  in the last place of its result: an assumption about XLA's approximations, checked on a dense
  grid of inputs by the tests on whatever machine runs them;
* moving, selecting, comparing, max / min and gathers are exact.

Every rounding is an input ``εᵢ`` added to the operation's output, ``|εᵢ| ≤ bᵢ``, and the bound on
output k is ``Σᵢ |∂f_k/∂εᵢ| bᵢ``: the derivatives come from one reverse pass per output element
through the function with its roundings as inputs. It is first order: terms in u² (a relative
1e-7 of the bound for these networks) are left out. It assumes no overflow, no subnormal
results, and that XLA evaluates each operation as written (no algebraic rewriting across
roundings; fast-math is off on CPU by default). Two float32 evaluations of ``f`` on the same
input therefore differ by at most twice the bound.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core

UNIT_ROUNDOFF = 2.0**-24  # u: float32 rounds a real x to x (1 + δ), |δ| ≤ u
TRANSCENDENTAL_ULPS = 4  # assumed accuracy of XLA's float32 tanh, logistic, exp, log, rsqrt …

# primitives whose float result is an exact function of their inputs' values
_EXACT = frozenset(
    "abs broadcast_in_dim clamp concatenate copy copy_p dynamic_slice dynamic_update_slice "
    "expand_dims gather iota max min neg pad reduce_max reduce_min reshape rev select_n "
    "slice squeeze stop_gradient transpose sign".split()
)
_ONE_ROUNDING = frozenset("add add_any sub mul square".split())
_TRANSCENDENTAL = frozenset(
    "tanh logistic exp exp2 expm1 log log1p rsqrt sqrt cbrt erf erfc sin cos pow".split()
)
_CALLS = ("jaxpr", "call_jaxpr", "fun_jaxpr")  # params holding the body of a call-like primitive


def gamma(n: int) -> float:
    """γₙ = n u / (1 − n u): the relative error of an n-term float32 sum in any order."""
    nu = n * UNIT_ROUNDOFF
    if nu >= 1:
        raise ValueError(f"{n} terms: n·u ≥ 1, no float32 rounding bound exists")
    return nu / (1 - nu)


def _site_bound(eqn, invals, out) -> jax.Array | None:
    """Bound on the rounding error of ``eqn``'s float output ``out`` (None: exact)."""
    name = eqn.primitive.name
    if name in _EXACT:
        return None
    if name in _ONE_ROUNDING:
        return UNIT_ROUNDOFF * jnp.abs(out)
    if name == "div":
        return 2 * UNIT_ROUNDOFF * jnp.abs(out)
    if name == "integer_pow":
        return abs(eqn.params["y"]) * UNIT_ROUNDOFF * jnp.abs(out)
    if name in _TRANSCENDENTAL:
        return TRANSCENDENTAL_ULPS * 2 * UNIT_ROUNDOFF * jnp.abs(out)
    if name == "dot_general":
        (contract, _), _ = eqn.params["dimension_numbers"]
        terms = math.prod(invals[0].shape[d] for d in contract)
        magnitude = eqn.primitive.bind(*(jnp.abs(v) for v in invals), **eqn.params)
        return gamma(terms) * magnitude
    if name == "reduce_sum":
        terms = math.prod(invals[0].shape[a] for a in eqn.params["axes"])
        return gamma(terms) * eqn.primitive.bind(jnp.abs(invals[0]), **eqn.params)
    if name == "convert_element_type":
        narrowing = jnp.finfo(out.dtype).bits < jnp.finfo(invals[0].dtype).bits
        return UNIT_ROUNDOFF * jnp.abs(out) if narrowing else None
    raise NotImplementedError(f"roundoff: no float32 rounding rule for the primitive {name!r}")


def _is_float(x) -> bool:
    return jnp.issubdtype(jnp.result_type(x), jnp.floating)


def _sub_jaxpr(eqn) -> core.ClosedJaxpr | core.Jaxpr | None:
    for key in _CALLS:
        if key in eqn.params:
            return eqn.params[key]
    return None


def _run(closed, args: Sequence, eps: list | None) -> tuple[list, list]:
    """Evaluate ``closed`` (a ClosedJaxpr) on ``args`` with every rounding site's output moved by
    its entry of ``eps`` (None: by nothing) → (outputs, per-equation bounds, shaped like eps)."""
    jaxpr, consts = (closed.jaxpr, closed.consts) if hasattr(closed, "jaxpr") else (closed, ())
    env = {}
    read = lambda v: v.val if isinstance(v, core.Literal) else env[v]
    for var, val in zip(jaxpr.constvars, consts):
        env[var] = val
    for var, val in zip(jaxpr.invars, args):
        env[var] = val
    bounds = []
    for i, eqn in enumerate(jaxpr.eqns):
        invals = [read(v) for v in eqn.invars]
        mine = None if eps is None else eps[i]
        if eqn.primitive.name == "scan":
            outs, bound = _scan(eqn, invals, mine)
        elif eqn.primitive.name in ("while", "cond"):
            raise NotImplementedError(f"roundoff: {eqn.primitive.name} is not supported")
        elif (body := _sub_jaxpr(eqn)) is not None:
            outs, bound = _run(body, invals, mine)
        else:
            out = eqn.primitive.bind(*invals, **eqn.params)
            outs = list(out) if eqn.primitive.multiple_results else [out]
            bound = None
            if not eqn.primitive.multiple_results and _is_float(out):
                bound = _site_bound(eqn, invals, out)
                if bound is not None and mine is not None:
                    outs = [out + mine]
            elif any(_is_float(o) for o in outs) and eqn.primitive.name not in _EXACT:
                raise NotImplementedError(
                    f"roundoff: no float32 rounding rule for the primitive {eqn.primitive.name!r}"
                )
        bounds.append(bound)
        for var, val in zip(eqn.outvars, outs):
            env[var] = val
    return [read(v) for v in jaxpr.outvars], bounds


def _scan(eqn, invals, eps):
    """A scan whose body's rounding sites get one ``eps`` slice per iteration; bounds stacked."""
    p = eqn.params
    consts, carry, xs = (
        invals[: p["num_consts"]],
        invals[p["num_consts"] : p["num_consts"] + p["num_carry"]],
        invals[p["num_consts"] + p["num_carry"] :],
    )

    def step(c, x_eps):
        x, e = x_eps
        outs, bound = _run(p["jaxpr"], [*consts, *c, *x], e)
        return outs[: p["num_carry"]], (outs[p["num_carry"] :], bound)

    if eps is None:  # the bounds' structure, with zero roundings
        shapes = jax.eval_shape(lambda c, x: step(c, (x, None))[1][1], carry, [a[0] for a in xs])
        eps = jax.tree_util.tree_map(lambda s: jnp.zeros((p["length"],) + s.shape, s.dtype), shapes)
    c, (ys, bound) = jax.lax.scan(step, carry, (xs, eps), length=p["length"], reverse=p["reverse"])
    return [*c, *ys], bound


def rounding_bound(
    fn: Callable,
    *args,
    input_bounds: Sequence | None = None,
    in_axes: Sequence[int | None] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """``(fn(*args), bound)``: ``fn`` returns one float array, ``bound`` (same shape) bounds
    ``|fl(fn)(args) − fn(args)|`` elementwise for any float32 evaluation of ``fn``'s operations
    (module docstring: first order, the assumptions made).

    ``input_bounds``, one entry per argument (an array like it, or None), adds the first-order
    effect of arguments known only within those bounds: ``Σⱼ |∂fn/∂xⱼ| |Δxⱼ|`` (a bound of an
    earlier stage: bounds compose). ``in_axes`` (0 or None per argument, as in ``jax.vmap``)
    maps ``fn`` over the leading axis of some arguments: one reverse pass per output element of
    one slice, not of the whole batch. ``fn`` must be hashable (its compiled program is kept).
    """
    count = len(args)
    input_bounds = [None] * count if input_bounds is None else list(input_bounds)
    in_axes = [None] * count if in_axes is None else list(in_axes)
    if len(input_bounds) != count or len(in_axes) != count:
        raise ValueError("rounding_bound: one input bound and one axis (or None) per argument")
    flat_args, leaf_bounds, leaf_axes = [], [], []
    for arg, given, axis in zip(args, input_bounds, in_axes):
        leaves = [jnp.asarray(leaf) for leaf in jax.tree_util.tree_leaves(arg)]
        if given is not None and len(leaves) != 1:
            raise ValueError("rounding_bound: an input bound needs an array argument")
        flat_args += leaves
        leaf_axes += [axis] * len(leaves)
        leaf_bounds += (
            [None] * len(leaves)
            if given is None
            else [jnp.broadcast_to(jnp.asarray(given, leaves[0].dtype), leaves[0].shape)]
        )
    tree = jax.tree_util.tree_structure(list(args))
    present = tuple(b is not None for b in leaf_bounds)
    program = _program(fn, tree, tuple(leaf_axes), present)
    return program(flat_args, [b for b in leaf_bounds if b is not None])


@functools.lru_cache(maxsize=32)
def _program(fn: Callable, tree, leaf_axes: tuple, present: tuple[bool, ...]) -> Callable:
    """The compiled :func:`rounding_bound` of ``fn`` (hashable: a module-level function or a
    frozen dataclass, so that repeated calls reuse the program) for arguments of this structure."""

    def one(leaves, given):
        closed = jax.make_jaxpr(lambda *x: fn(*jax.tree_util.tree_unflatten(tree, x)))(*leaves)
        if len(closed.out_avals) != 1:
            raise ValueError("rounding_bound: fn must return one array")
        given = iter(given)
        return _bound(closed, leaves, [next(given) if p else None for p in present])

    if all(axis is None for axis in leaf_axes):
        return jax.jit(one)
    bound_axes = [axis for axis, p in zip(leaf_axes, present) if p]
    return jax.jit(jax.vmap(one, in_axes=(list(leaf_axes), bound_axes)))


def _bound(closed, flat_args: list, leaf_bounds: list) -> tuple[jax.Array, jax.Array]:
    """:func:`rounding_bound` of a traced function: its output and the per-element bound."""
    (out,), site_bounds = _run(closed, flat_args, None)
    perturbed_inputs = [i for i, b in enumerate(leaf_bounds) if b is not None]

    def perturbed(eps, deltas):
        moved = list(flat_args)
        for i, d in zip(perturbed_inputs, deltas):
            moved[i] = moved[i] + d
        return _run(closed, moved, eps)[0][0]

    zeros = jax.tree_util.tree_map(jnp.zeros_like, site_bounds)
    deltas = [jnp.zeros_like(flat_args[i]) for i in perturbed_inputs]
    _, pullback = jax.vjp(perturbed, zeros, deltas)
    weights = (site_bounds, [leaf_bounds[i] for i in perturbed_inputs])

    def one_output(k):
        cotangent = jnp.zeros(out.size, out.dtype).at[k].set(1).reshape(out.shape)
        terms = jax.tree_util.tree_map(
            lambda g, b: jnp.sum(jnp.abs(g) * b), pullback(cotangent), weights
        )
        return sum(jax.tree_util.tree_leaves(terms), jnp.zeros((), out.dtype))

    bound = jax.lax.map(one_output, jnp.arange(out.size), batch_size=min(out.size, 64))
    return out, bound.reshape(out.shape)


def compare_bound(bound: np.ndarray) -> np.ndarray:
    """Bound on ``|a − b|`` for two float32 evaluations of the same function on the same input,
    each within ``bound`` of the exact value."""
    return 2 * np.asarray(bound, np.float64)
