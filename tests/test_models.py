"""Models: Keras GRU maths, BatchNorm over batch × time, dropout, per-frame sharing, DAE, vmap."""

from __future__ import annotations

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gesture_jax import data as data_lib
from gesture_jax import models

D, H, OUT, B = 5, 6, 3, 4
WINDOW = data_lib.window_width(30)  # the paper's 61 frames
X = (np.random.default_rng(0).normal(size=(B, WINDOW, D)) * 2.0 + 0.5).astype(np.float32)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def _np_keras_gru(x, kernel, recurrent, bias, gate):
    """Keras GRUCell(reset_after=False), implementation 1, written from its equations in numpy."""
    act = _sigmoid if gate == "sigmoid" else (lambda v: np.clip(0.2 * v + 0.5, 0.0, 1.0))
    n = recurrent.shape[0]
    w_z, w_r, w_h = kernel[:, :n], kernel[:, n : 2 * n], kernel[:, 2 * n :]
    u_z, u_r, u_h = recurrent[:, :n], recurrent[:, n : 2 * n], recurrent[:, 2 * n :]
    b_z, b_r, b_h = bias[:n], bias[n : 2 * n], bias[2 * n :]
    h = np.zeros((x.shape[0], n))
    for t in range(x.shape[1]):
        xt = x[:, t]
        z = act(xt @ w_z + b_z + h @ u_z)
        r = act(xt @ w_r + b_r + h @ u_r)
        hh = np.tanh(xt @ w_h + b_h + (r * h) @ u_h)
        h = z * h + (1.0 - z) * hh
    return h


def _randomise_batch_norm(variables, seed):
    """Give every BatchNorm random scale, bias and running statistics (eval mode then matters)."""
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_map(np.asarray, variables["params"])
    stats = {}
    for name, s in variables["batch_stats"].items():
        n = s["mean"].shape[0]
        params[name] = {
            "scale": rng.uniform(0.5, 1.5, n).astype(np.float32),
            "bias": rng.normal(0, 0.3, n).astype(np.float32),
        }
        stats[name] = {
            "mean": rng.normal(0, 0.5, n).astype(np.float32),
            "var": rng.uniform(0.5, 2.0, n).astype(np.float32),
        }
    return {"params": params, "batch_stats": stats}


@pytest.fixture(scope="module")
def seeds():
    """Three seeds of the tiny SpeechEncoder from one jitted ``jax.vmap(model.init)``.

    (One compiled init is far cheaper on CPU than eager inits; params do not depend on the
    dropout rate or the gate.)
    """
    model = models.SpeechEncoder(OUT, hidden=H)
    keys = jax.random.split(jax.random.key(0), 3)
    return jax.jit(jax.vmap(lambda k: model.init(k, X, train=False)))(keys)


@pytest.fixture(scope="module")
def fresh(seeds):
    """The first seed's freshly initialised variables."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[0], seeds)


@pytest.fixture(scope="module")
def variables(fresh):
    """The same network with random BatchNorm affine parameters and running statistics."""
    return _randomise_batch_norm(fresh, seed=3)


def test_hard_sigmoid_values():
    x = jnp.array([-10.0, -2.5, -1.0, 0.0, 1.0, 2.5, 10.0])
    np.testing.assert_allclose(
        models.hard_sigmoid(x), [0.0, 0.0, 0.3, 0.5, 0.7, 1.0, 1.0], atol=1e-7
    )
    with pytest.raises(ValueError):
        models.recurrent_activation("relu")


@pytest.mark.parametrize("gate", models.GATES)
def test_gru_matches_numpy_keras_equations(gate):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(B, 7, D)).astype(np.float32)
    kernel = rng.normal(size=(D, 3 * H)).astype(np.float32)
    recurrent = rng.normal(size=(H, 3 * H)).astype(np.float32)
    bias = rng.normal(size=(3 * H,)).astype(np.float32)
    params = {"params": {"input": {"kernel": kernel, "bias": bias}, "recurrent_kernel": recurrent}}
    got = models.KerasGRU(H, gate).apply(params, x)
    want = _np_keras_gru(x.astype(np.float64), kernel, recurrent, bias, gate)
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_speech_encoder_shapes_and_keras_init(fresh):
    p = fresh["params"]
    assert p["frame_dense_0"]["kernel"].shape == (D, H)
    assert p["frame_dense_2"]["kernel"].shape == (H, H)
    assert all("bias" not in p[f"frame_dense_{i}"] for i in range(3))  # BatchNorm cancels a bias
    assert p["out"]["kernel"].shape == (H, OUT)
    assert set(fresh["batch_stats"]) == {"frame_bn_0", "frame_bn_1", "frame_bn_2", "head_bn"}
    kernel, u = p["gru"]["input"]["kernel"], p["gru"]["recurrent_kernel"]
    assert kernel.shape == (H, 3 * H) and u.shape == (H, 3 * H)
    assert float(jnp.max(jnp.abs(kernel))) <= np.sqrt(6.0 / (H + 3 * H))  # glorot over (in, 3H)
    assert float(jnp.max(jnp.abs(p["frame_dense_0"]["kernel"]))) <= np.sqrt(6.0 / (D + H))
    np.testing.assert_allclose(u @ u.T, np.eye(H), atol=1e-5)  # orthogonal over (H, 3H)
    for path, leaf in jax.tree_util.tree_flatten_with_path(p)[0]:
        if path[-1].key == "bias":
            np.testing.assert_array_equal(leaf, 0.0)
    model = models.SpeechEncoder(OUT, hidden=H)
    assert model.apply(fresh, X, train=False).shape == (B, OUT)
    assert model.apply(fresh, X[0], method="frame_projections").shape == (WINDOW, 3 * H)


def test_batch_norm_statistics_over_batch_and_time(variables):
    model = models.SpeechEncoder(OUT, hidden=H, dropout=0.0)
    _, state = model.apply(
        variables,
        X,
        train=True,
        mutable=["batch_stats", "intermediates"],
        capture_intermediates=lambda mdl, name: True,
    )
    inter = state["intermediates"]
    for name, pre_name, method, axes in [
        ("frame_bn_0", "frame_dense_0", "__call__", (0, 1)),
        ("frame_bn_2", "frame_dense_2", "__call__", (0, 1)),
        ("head_bn", "gru", "recur", (0,)),
    ]:
        a = np.asarray(inter[pre_name][method][0], np.float64)
        mean, var = a.mean(axis=axes), a.var(axis=axes)
        p, old = variables["params"][name], variables["batch_stats"][name]
        want = (a - mean) / np.sqrt(var + 1e-3) * p["scale"] + p["bias"]
        np.testing.assert_allclose(inter[name]["__call__"][0], want, atol=1e-4)
        new = state["batch_stats"][name]
        np.testing.assert_allclose(new["mean"], 0.99 * old["mean"] + 0.01 * mean, atol=1e-5)
        np.testing.assert_allclose(new["var"], 0.99 * old["var"] + 0.01 * var, atol=1e-5)


def test_dropout_only_in_train_mode(variables):
    model = models.SpeechEncoder(OUT, hidden=H, dropout=0.5)

    def train(key):
        return model.apply(
            variables, X, train=True, rngs={"dropout": key}, mutable=["batch_stats"]
        )[0]

    np.testing.assert_array_equal(
        model.apply(variables, X, train=False), model.apply(variables, X, train=False)
    )
    np.testing.assert_array_equal(train(jax.random.key(2)), train(jax.random.key(2)))
    assert not np.allclose(train(jax.random.key(2)), train(jax.random.key(3)))
    no_dropout = models.SpeechEncoder(OUT, hidden=H, dropout=0.0)
    assert not np.allclose(
        train(jax.random.key(2)),
        no_dropout.apply(variables, X, train=True, mutable=["batch_stats"])[0],
    )
    with pytest.raises(flax.errors.InvalidRngError):  # train mode demands a dropout key
        model.apply(variables, X, train=True, mutable=["batch_stats"])


@pytest.mark.parametrize("batch_size", [None, 5])
def test_shared_frame_projections_equal_naive_windows(variables, batch_size):
    model = models.SpeechEncoder(OUT, hidden=H, gate="hard_sigmoid")
    t, window = 13, WINDOW
    padded = np.random.default_rng(4).normal(size=(t + window - 1, D)).astype(np.float32)
    windows = np.stack([padded[i : i + window] for i in range(t)])
    naive = model.apply(variables, windows, train=False)
    shared = jax.jit(
        lambda v, f: models.encode_sequence(model, v, f, window=window, batch_size=batch_size)
    )(variables, padded)
    assert shared.shape == (t, OUT)
    np.testing.assert_allclose(shared, naive, atol=1e-5)


def test_dae_shapes_range_and_untied_weights():
    dim, code = D, 4
    dae = models.MotionAutoencoder(code)
    x = X[:, 0] * 50.0
    dae_vars = dae.init(jax.random.key(0), x, train=False)
    p = dae_vars["params"]
    assert p["motion_e"]["kernel"].shape == (dim, code)
    assert p["motion_d"]["kernel"].shape == (code, dim)
    z = dae.apply(dae_vars, x, train=False, method="encode")
    y = dae.apply(dae_vars, z, train=False, method="decode")
    assert z.shape == (B, code) and y.shape == (B, dim)
    assert float(jnp.max(jnp.abs(z))) <= 1.0 and float(jnp.max(jnp.abs(y))) <= 1.0
    e, d = p["motion_e"], p["motion_d"]
    np.testing.assert_allclose(z, np.tanh(np.asarray(x) @ e["kernel"] + e["bias"]), atol=1e-5)
    np.testing.assert_allclose(
        dae.apply(dae_vars, x, train=False),
        np.tanh(np.asarray(z) @ d["kernel"] + d["bias"]),
        atol=1e-5,
    )
    # untied: the decoder's gradient does not reach the encoder kernel
    grads = jax.grad(lambda q: jnp.sum(dae.apply({"params": q}, z, train=False, method="decode")))(
        p
    )
    np.testing.assert_array_equal(grads["motion_e"]["kernel"], 0.0)
    assert float(jnp.sum(jnp.abs(grads["motion_d"]["kernel"]))) > 0.0
    narrow = models.MotionAutoencoder(code, out_dim=7)
    assert narrow.apply(narrow.init(jax.random.key(0), x, train=False), x, train=False).shape == (
        B,
        7,
    )
    with pytest.raises(ValueError):
        dae.init(jax.random.key(0), z, train=False, method="decode")


def test_dae_input_dropout_only_in_train_mode():
    dae = models.MotionAutoencoder(4, input_dropout=0.5)
    x = jnp.ones((64, D))
    dae_vars = dae.init(jax.random.key(0), x, train=False)
    np.testing.assert_array_equal(
        dae.apply(dae_vars, x, train=False),
        models.MotionAutoencoder(4).apply(dae_vars, x, train=False),
    )
    _, state = dae.apply(
        dae_vars,
        x,
        train=True,
        rngs={"dropout": jax.random.key(1)},
        mutable=["intermediates"],
        capture_intermediates=True,
    )
    for layer in ("motion_e", "motion_d"):
        dropped = np.asarray(state["intermediates"][layer]["Dropout_0"]["__call__"][0])
        assert 0.35 < (dropped != 0.0).mean() < 0.65
    dropped_e = np.asarray(state["intermediates"]["motion_e"]["Dropout_0"]["__call__"][0])
    assert set(np.unique(dropped_e)) == {0.0, 2.0}  # inverted dropout: x / keep


@pytest.mark.parametrize("scheme,factor", [("glorot", 1.0), ("iva19_code", 2.0)])
def test_dae_init_bounds(scheme, factor):
    dim, code = 60, 40
    dae = models.MotionAutoencoder(code, init_scheme=scheme)
    layer = dae.init(jax.random.key(0), jnp.zeros((1, dim)), train=False)["params"]["motion_e"]
    w = np.asarray(layer["kernel"])
    limit = factor * np.sqrt(6.0 / (dim + code))
    assert np.abs(w).max() <= limit and np.abs(w).max() > 0.95 * limit
    assert abs(w.var() / (limit**2 / 3) - 1.0) < 0.1  # uniform on (−limit, limit)
    np.testing.assert_array_equal(layer["bias"], 0.0)
    with pytest.raises(ValueError):
        models.MotionAutoencoder(code, init_scheme="he").init(
            jax.random.key(0), jnp.zeros((1, dim)), train=False
        )


def test_kernel_l2_sums_kernels_only():
    rng = np.random.default_rng(0)
    params = {
        "motion_e": {"kernel": rng.normal(size=(5, 3)), "bias": rng.normal(size=3)},
        "motion_d": {"kernel": rng.normal(size=(3, 5)), "bias": rng.normal(size=5)},
    }
    want = (
        np.sum(params["motion_e"]["kernel"] ** 2) + np.sum(params["motion_d"]["kernel"] ** 2)
    ) / 2
    np.testing.assert_allclose(models.kernel_l2(params), want, rtol=1e-6)


def test_vmapped_seeds_are_independent_and_match_per_seed_apply(seeds):
    model = models.SpeechEncoder(OUT, hidden=H, dropout=0.5)
    kernels = np.asarray(seeds["params"]["frame_dense_0"]["kernel"])
    assert kernels.shape == (3, D, H)
    assert not np.allclose(kernels[0], kernels[1]) and not np.allclose(kernels[1], kernels[2])
    drop_keys = jax.random.split(jax.random.key(1), 3)

    def step(v, k):
        return model.apply(v, X, train=True, rngs={"dropout": k}, mutable=["batch_stats"])

    out, stats = jax.jit(jax.vmap(step))(seeds, drop_keys)
    seeds = jax.tree_util.tree_map(np.asarray, seeds)
    for i in range(3):
        out_i, stats_i = step(jax.tree_util.tree_map(lambda a, i=i: a[i], seeds), drop_keys[i])
        np.testing.assert_allclose(out[i], out_i, atol=1e-5)
        jax.tree_util.tree_map(
            lambda a, b, i=i: np.testing.assert_allclose(a[i], b, atol=1e-6), stats, stats_i
        )
    dae = models.MotionAutoencoder(4)
    dae_seeds = jax.vmap(lambda k: dae.init(k, X[:, 0], train=False))(drop_keys)
    codes = jax.vmap(lambda v: dae.apply(v, X[:, 0], train=False, method="encode"))(dae_seeds)
    assert not np.allclose(codes[0], codes[1])
    np.testing.assert_allclose(
        codes[2],
        dae.apply(
            jax.tree_util.tree_map(lambda a: a[2], dae_seeds), X[:, 0], train=False, method="encode"
        ),
        atol=1e-6,
    )


def test_centre_taps_and_input_norm_agree_across_every_path():
    """Windows, per-frame sharing (generate, streaming) and runs batching give the same outputs
    with the head reading the centre frames; the taps are those frames' projections."""
    window, centre, taps = 11, 5, 3
    model = models.SpeechEncoder(
        OUT, hidden=H, dropout=0.0, input_norm=True, centre_taps=taps, centre=centre
    )
    rng = np.random.default_rng(5)
    padded = (rng.normal(size=(20 + window - 1, D)) * [1, 10, 100, 0.1, 1] + 3).astype(np.float32)
    windows = np.stack([padded[i : i + window] for i in range(20)])
    fresh = model.init(jax.random.key(1), windows, train=False)
    assert fresh["batch_stats"]["input_bn"]["mean"].shape == (D,)
    assert "input_bn" not in fresh["params"]  # no scale or shift
    head_in = fresh["params"]["head_bn"]["scale"].shape[0]
    assert head_in == H + taps * 3 * H
    stats = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.uniform(0.5, 1.5, a.shape), jnp.float32), fresh["batch_stats"]
    )
    variables = {"params": fresh["params"], "batch_stats": stats}
    naive = model.apply(variables, windows, train=False)
    shared = models.encode_sequence(model, variables, padded, window=window)
    np.testing.assert_allclose(shared, naive, atol=1e-5)
    runs = model.apply(variables, padded[None], 20, train=False, method="runs")[0]
    np.testing.assert_allclose(runs, naive, atol=1e-5)
