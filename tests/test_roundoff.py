"""The first-order float32 rounding bound: it holds against exact (float64) arithmetic and
against other evaluation orders, its assumption about XLA's transcendentals holds on this CPU,
and what it cannot bound it refuses."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import roundoff


def _gru_net(params, xs):
    """A GRU-like recurrence with a tanh head: dot products, scan, sigmoid, tanh, divide, sum."""
    w, u, head = params["w"], params["u"], params["head"]

    def step(h, x):
        z = jax.nn.sigmoid(x @ w[:, :8] + h @ u[:, :8])
        cand = jnp.tanh(x @ w[:, 8:] + (z * h) @ u[:, 8:])
        return z * h + (1.0 - z) * cand, None

    h, _ = jax.lax.scan(step, jnp.zeros(8, xs.dtype), xs)
    return jnp.tanh(h @ head) / 3.0 + jnp.sum(h) * 0.1


@pytest.fixture(scope="module")
def problem():
    rng = np.random.default_rng(0)
    params = {
        "w": rng.normal(size=(12, 16)) * 0.5,
        "u": rng.normal(size=(8, 16)) * 0.5,
        "head": rng.normal(size=(8, 5)),
    }
    xs = rng.normal(size=(30, 12)) * 3.0
    f32 = lambda tree: jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), tree)
    return params, xs, f32(params), f32(xs)


def _numpy_net(params, xs, dtype):
    """``_gru_net`` in numpy at ``dtype``: float64 is exact enough to measure float32 errors
    (2⁻⁵³ against 2⁻²⁴); float32 is another evaluation order (numpy's own summation)."""
    p = {k: np.asarray(v, dtype) for k, v in params.items()}
    one = dtype(1)
    sig = lambda v: one / (one + np.exp(-v))
    h = np.zeros(8, dtype)
    for x in np.asarray(xs, dtype):
        z = sig(x @ p["w"][:, :8] + h @ p["u"][:, :8])
        h = z * h + (one - z) * np.tanh(x @ p["w"][:, 8:] + (z * h) @ p["u"][:, 8:])
    return np.tanh(h @ p["head"]) / dtype(3) + h[::-1].sum() * dtype(0.1)


def test_bound_holds_against_exact_arithmetic(problem):
    _, _, params32, xs32 = problem
    out, bound = roundoff.rounding_bound(_gru_net, params32, xs32)
    error = np.abs(np.asarray(out, np.float64) - _numpy_net(params32, xs32, np.float64))
    assert (error <= np.asarray(bound)).all()
    assert np.asarray(bound).max() < 1e-4  # and it is a bound worth having


def test_bound_holds_for_another_evaluation_order(problem):
    _, _, params32, xs32 = problem
    other = _numpy_net(params32, xs32, np.float32)
    out, bound = roundoff.rounding_bound(_gru_net, params32, xs32)
    assert other.dtype == np.float32
    difference = np.abs(other.astype(np.float64) - np.asarray(out, np.float64))
    assert (difference <= roundoff.compare_bound(bound)).all()


def test_input_bounds_cover_a_moved_input(problem):
    _, _, params32, xs32 = problem
    delta = np.full(xs32.shape, 1e-3, np.float32)
    out, bound = roundoff.rounding_bound(_gru_net, params32, xs32, input_bounds=[None, delta])
    _, rounding_only = roundoff.rounding_bound(_gru_net, params32, xs32)
    rng = np.random.default_rng(1)
    for _ in range(5):  # first order: δ = 1e-3 moves the output by ~1e-3, its square is ~1e-6
        moved = _gru_net(params32, xs32 + delta * rng.choice([-1, 1], xs32.shape))
        assert (np.abs(np.asarray(moved) - np.asarray(out)) <= np.asarray(bound) + 1e-5).all()
    assert (np.asarray(bound) > np.asarray(rounding_only)).all()


def test_mapped_bound_equals_the_bound_of_each_slice(problem):
    _, _, params32, xs32 = problem
    batch = jnp.stack([xs32, xs32 * 0.5, -xs32])
    out, bound = roundoff.rounding_bound(_gru_net, params32, batch, in_axes=[None, 0])
    for i in range(3):
        one_out, one_bound = roundoff.rounding_bound(_gru_net, params32, batch[i])
        # a batch and a single slice compile to different programs, which may round differently
        # (the reason this module exists): within the bound, not necessarily bit for bit
        difference = np.abs(np.asarray(out[i], np.float64) - np.asarray(one_out))
        assert (difference <= roundoff.compare_bound(one_bound)).all()
        np.testing.assert_allclose(bound[i], one_bound, rtol=1e-4)


@pytest.mark.parametrize("name", ["tanh", "logistic", "exp", "log", "rsqrt", "sqrt"])
def test_transcendentals_are_as_accurate_as_assumed(name):
    """The one assumption about XLA: its float32 transcendentals are within
    TRANSCENDENTAL_ULPS units in the last place (relative 2u each) of the exact result, here on
    a dense grid of inputs on this CPU."""
    fn = {
        "tanh": (jnp.tanh, np.tanh, (-20, 20)),
        "logistic": (jax.nn.sigmoid, lambda v: 1 / (1 + np.exp(-v)), (-30, 30)),
        "exp": (jnp.exp, np.exp, (-80, 80)),
        "log": (jnp.log, np.log, (1e-30, 1e30)),
        "rsqrt": (jax.lax.rsqrt, lambda v: 1 / np.sqrt(v), (1e-30, 1e30)),
        "sqrt": (jnp.sqrt, np.sqrt, (1e-30, 1e30)),
    }[name]
    f32, f64, (lo, hi) = fn
    grid = (np.geomspace(lo, hi, 400_001) if lo > 0 else np.linspace(lo, hi, 400_001)).astype(
        np.float32
    )
    grid = np.concatenate([grid, np.float32(np.linspace(-1e-3, 1e-3, 20_001) if lo < 0 else [])])
    got = np.asarray(jax.jit(f32)(grid), np.float64)
    exact = f64(grid.astype(np.float64))
    relative = np.abs(got - exact) / np.maximum(np.abs(exact), np.finfo(np.float32).tiny)
    assert relative.max() <= roundoff.TRANSCENDENTAL_ULPS * 2 * roundoff.UNIT_ROUNDOFF


def test_gamma_and_what_is_not_bounded():
    assert roundoff.gamma(1) == pytest.approx(2.0**-24, rel=1e-7)
    with pytest.raises(ValueError, match="no float32 rounding bound"):
        roundoff.gamma(2**24)
    loop = lambda x: jax.lax.while_loop(lambda c: c[0] < 3, lambda c: (c[0] + 1, c[1] * 2), (0, x))[
        1
    ]
    with pytest.raises(NotImplementedError, match="while"):
        roundoff.rounding_bound(loop, jnp.ones(3))
    with pytest.raises(NotImplementedError, match="cumsum"):
        roundoff.rounding_bound(jnp.cumsum, jnp.ones(3))


@dataclasses.dataclass(frozen=True)
class _Scaled:
    factor: float

    def __call__(self, x):
        return x * self.factor


def test_compiled_programs_are_reused():
    roundoff.rounding_bound(_Scaled(2.0), jnp.ones(4))
    before = roundoff._program.cache_info().hits
    _, bound = roundoff.rounding_bound(_Scaled(2.0), jnp.full(4, 3.0))
    assert roundoff._program.cache_info().hits == before + 1
    np.testing.assert_allclose(bound, 6.0 * 2.0**-24)
