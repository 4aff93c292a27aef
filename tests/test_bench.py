"""Benchmarks run end to end (quick sizes) and report every figure; the PyTorch peers are the
networks they claim to be; seeds shard over devices.

Speed targets are measured by ``python -m benchmarks``, never asserted here.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import suite, training
from gesture_jax import models, stages

REPO = Path(__file__).resolve().parents[1]
D, H, OUT, B = 5, 6, 3, 4
X = (np.random.default_rng(0).normal(size=(B, training.WINDOW, D)) * 2.0 + 0.5).astype(np.float32)


def test_quick_bench_reports_every_figure(tmp_path):
    pytest.importorskip("torch")
    out = tmp_path / "bench.json"
    result = suite.main(quick=True, out=str(out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(result, default=float))
    positive = [k for k in suite.REQUIRED if k != "sharing_max_abs_diff"]
    positive += [f"feature_speed_{kind}" for kind in ("mfcc", "pros", "spectro", "mfcc_pros")]
    positive += [
        "corpus_prepare_s",
        "corpus_peak_rss_gb",
        "matmul_peak_flop_per_s",
        "seeds_sequential_samples_per_s",
        "flops_fraction_matmul_bound",
        "matmul_bound_step_s",
        "stock_torch_1thread_train_samples_per_s",
        "train_ratio_vs_best_stock_torch",
        "train_ratio_runs_vs_best_stock_torch",
    ]
    for key in positive:
        value = result[key]
        assert isinstance(value, (int, float)) and math.isfinite(value) and value > 0, (key, value)
    assert 0.0 <= result["sharing_max_abs_diff"] <= 1e-5
    assert result["corpus_frames"] > 0 and result["corpus_workers"] >= 1
    assert result["streaming_latency_s"] == pytest.approx(
        1.5 + 0.01
    )  # 30 context frames + MFCC look-ahead
    assert result["streaming_median_push_ms"] > 0 and result["streaming_max_abs_diff_cm"] <= 1e-4
    assert result["streaming"]["pros_100ms"]["pushes"] == math.ceil(
        result["streaming_audio_s"] / 0.1
    )
    quality = result["batching_quality"]
    assert quality["seeds"] == suite.QUICK["quality_seeds"]
    for model in ("proposed", "baseline"):
        windows, runs = (quality["models"][model][k] for k in ("windows", "runs_k4"))
        for metric in ("ape", "jerk"):
            assert len(runs["per_seed"][metric]) == quality["seeds"]
            assert math.isfinite(windows["mean"][metric]) and windows["mean"][metric] > 0
            diff = runs["mean"][metric] - windows["mean"][metric]
            assert runs["runs_minus_windows"][metric] == pytest.approx(diff)
            spread = max(runs["std"][metric], windows["std"][metric])
            assert runs["within_seed_spread"][metric] == (abs(diff) <= spread)
    m = result["machine"]
    for key in ("cpu", "cores", "memory_gb", "jax", "torch", "device", "backend", "load_avg_start"):
        assert m[key], key
    assert set(result["targets_met"]) == set(suite.TARGETS)


def test_a_failing_session_side_names_itself():
    """A worker that cannot set up its side ends with an error naming the side, not a hang."""
    from benchmarks.common import Session

    with pytest.raises(RuntimeError, match="epochs no_such_side ended"):
        Session({"kind": "epochs", "size": dict(suite.QUICK), "side": "no_such_side"})


def test_listed_matmuls_are_the_counted_flops():
    for b, h, d, o in ((2048, 256, 26, 325), (3, 5, 7, 2)):
        listed = sum(
            count * 2 * m * k * n for _, count, (m, k, n), _ in training.speech_matmuls(b, h, d, o)
        )
        assert listed == b * training.speech_flops(h, d, o)[1]


def test_speech_flops_count_matches_xla_for_a_forward_pass():
    """The analytic FLOP count (flops_fraction's numerator) agrees with XLA's for the forward."""
    h, d, out, b = 8, 5, 3, 4
    model = models.SpeechEncoder(out, hidden=h)
    x = jnp.zeros((b, training.WINDOW, d))
    variables = model.init(jax.random.key(0), x, train=False)
    # the recurrence's matmuls sit in a scan body, counted once by XLA: add the other 60 steps
    compiled = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(variables, x).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    if not cost or "flops" not in cost:
        pytest.skip("no XLA cost analysis on this backend")
    forward, train = training.speech_flops(h, d, out)
    matmul_xla = cost["flops"] + (training.WINDOW - 1) * 2 * b * (h * 2 * h + h * h)
    assert train > 2.9 * forward
    # XLA also counts elementwise flops (BatchNorm, gates); matmuls dominate
    assert 0.9 * b * forward <= matmul_xla <= 1.6 * b * forward, (matmul_xla, b * forward)


@pytest.fixture(scope="module")
def flax_variables():
    """A tiny SpeechEncoder with random BatchNorm affine parameters and running statistics."""
    rng = np.random.default_rng(3)
    variables = models.SpeechEncoder(OUT, hidden=H).init(jax.random.key(0), X, train=False)
    random = lambda low, high: lambda a: rng.uniform(low, high, a.shape).astype(np.float32)
    params = dict(variables["params"])
    for name in variables["batch_stats"]:
        params[name] = jax.tree_util.tree_map(random(0.5, 1.5), params[name])
    stats = jax.tree_util.tree_map(random(0.5, 2.0), variables["batch_stats"])
    return {"params": params, "batch_stats": stats}


@pytest.mark.parametrize("gate", models.GATES)
def test_keras_maths_peer_matches_flax(flax_variables, gate):
    torch = pytest.importorskip("torch")
    from benchmarks import torch_peers

    model = models.SpeechEncoder(OUT, hidden=H, gate=gate, dropout=0.0)
    peer = torch_peers.load_from_flax(
        torch_peers.KerasMathsSpeechEncoder(D, OUT, hidden=H, dropout=0.0, gate=gate),
        flax_variables,
    )
    with torch.no_grad():
        peer.eval()
        np.testing.assert_allclose(
            peer(torch.from_numpy(X)).numpy(),
            model.apply(flax_variables, X, train=False),
            atol=1e-4,
        )
        peer.train()  # batch statistics over batch × time in both
        want, _ = model.apply(flax_variables, X, train=True, mutable=["batch_stats"])
        np.testing.assert_allclose(peer(torch.from_numpy(X)).numpy(), want, atol=1e-4)


def test_keras_maths_peer_init_scheme():
    torch = pytest.importorskip("torch")
    from benchmarks import torch_peers

    torch.manual_seed(0)
    peer = torch_peers.KerasMathsSpeechEncoder(D, OUT, hidden=H)
    u = peer.recurrent_kernel.detach().numpy()
    np.testing.assert_allclose(u @ u.T, np.eye(H), atol=1e-5)
    w = peer.gru_input.weight.detach().numpy()
    assert np.abs(w).max() <= np.sqrt(6.0 / (H + 3 * H))
    assert all(m.bias is None for m in peer.frame_dense)  # no bias before BatchNorm
    assert float(peer.out.bias.detach().abs().max()) == 0.0


@pytest.mark.parametrize("name", ["stock_torch", "keras_maths_torch"])
def test_torch_peers_have_the_flax_matmul_shapes(flax_variables, name):
    """Every peer multiplies by the same weight matrices as SpeechEncoder: the same FLOPs."""
    pytest.importorskip("torch")
    from benchmarks import torch_peers

    peer = torch_peers.PEERS[name](D, OUT, hidden=H)
    # as sorted dims: torch keeps (out, in), nn.GRU stacks its gates' blocks as (3·H, H)
    matrices = lambda arrays: sorted(tuple(sorted(a.shape)) for a in arrays if a.ndim == 2)
    assert matrices(peer.parameters()) == matrices(jax.tree_util.tree_leaves(flax_variables))


def test_stock_peer_uses_torch_gru_and_trains():
    """The stock network: nn.GRU's last state, (B, out) outputs, and Adam steps lower the loss."""
    torch = pytest.importorskip("torch")
    from benchmarks import torch_peers

    size = dict(suite.QUICK, batch=16, steps=1, hidden=H, out_dim=OUT, feature_dim=D)
    data = training.random_speech_data(16, 1, D, OUT)
    trainer = training.TorchSpeechTrainer(size, data, "stock_torch")
    assert isinstance(trainer.model.gru, torch.nn.GRU) and trainer.model.gru.batch_first
    with torch.no_grad():
        trainer.model.eval()
        assert trainer.model(torch.from_numpy(X)).shape == (B, OUT)
    trainer.model.train()
    idx = torch.arange(16)
    losses = [trainer.step(idx) for _ in range(30)]
    assert losses[-1] < 0.8 * losses[0], losses
    assert set(torch_peers.PEERS) == {"stock_torch", "keras_maths_torch"}


def test_seed_groups_give_the_same_training():
    """make_runner's seed strategies (all vmapped, one at a time, groups of 2) agree."""
    size = dict(suite.QUICK, batch=8, hidden=8, out_dim=4)
    n, seeds = 24, 3
    config = training.speech_config(size, seeds)
    keys = stages.seed_keys(config)
    data = training.random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
    stage = stages.speech_stage(config, size["out_dim"], n, 1, per_seed_targets=True)
    results = {}
    for group in ("all", 1, 2):
        init, run = stages.make_runner(stage, seed_group=group)
        results[group] = run(init(keys, data), data, jnp.asarray(2, jnp.int32))
    for group in (1, 2):
        for a, b in zip(
            jax.tree_util.tree_leaves(results["all"]), jax.tree_util.tree_leaves(results[group])
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError):
        stages.make_runner(stage, seed_group=0)


_MULTI_DEVICE = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from benchmarks import suite, training
    from gesture_jax import sharding, stages, train
    assert len(jax.devices()) == 4, jax.devices()
    size = dict(suite.QUICK, batch=8, hidden=8, out_dim=4)
    n = 24
    report = {}

    def max_diff(one, many):
        diff, same_nans = 0.0, True
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many)):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            same_nans &= bool(np.array_equal(np.isnan(a), np.isnan(b)))
            d = np.abs(a - b)[np.isfinite(a)]
            diff = max(diff, float(d.max()) if d.size else 0.0)
        return diff, same_nans

    for seeds, group in ((4, "all"), (6, "auto")):
        cfg = training.speech_config(size, seeds)
        keys = stages.seed_keys(cfg)
        data = training.random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
        stage = stages.speech_stage(cfg, size["out_dim"], n, 1, per_seed_targets=True)
        init, run = stages.make_runner(stage, seed_group=group)
        one = run(init(keys, data), data, jnp.asarray(2, jnp.int32))
        if group == "auto":  # one device, one seed after another: the reference for 5 seeds too
            six = (one, data)
        mesh = sharding.seed_mesh(seeds)
        _, run_m = stages.make_runner(stage, seed_group=group, mesh=mesh)
        # (the init of make_runner does not depend on the mesh: the one compiled above)
        states, sharded_data = sharding.shard_seeds(init(keys, data), data, stage.data_axes, mesh)
        many = run_m(states, sharded_data, jnp.asarray(1, jnp.int32))
        many = run_m(many, sharded_data, jnp.asarray(1, jnp.int32))
        diff, same_nans = max_diff(one, many)
        kernel = many.params["out"]["kernel"]
        report[f"{seeds}-{group}"] = {
            "diff": diff, "same_nans": same_nans, "mesh": int(mesh.devices.size),
            "devices": len(kernel.sharding.device_set),
            "shard_rows": int(kernel.addressable_shards[0].data.shape[0]),
        }
    # seeds that do not split evenly (5 on 4 devices; 1 takes the same branch): train_stage
    # splits each batch instead. Their one-device results: the first 5 of the 6 seeds above (the
    # same keys and data; each seed trains on its own, one after another)
    for seeds in (5,):
        cfg = training.speech_config(size, seeds)
        keys = stages.seed_keys(cfg)
        data = training.random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
        stage = stages.speech_stage(cfg, size["out_dim"], n, 1, per_seed_targets=True)
        first = lambda tree: jax.tree_util.tree_map(lambda a: a[:seeds], tree)
        assert np.array_equal(keys, stages.seed_keys(training.speech_config(size, 6))[:seeds])
        for k, axis in stage.data_axes.items():
            assert np.array_equal(data[k], six[1][k][:seeds] if axis == 0 else six[1][k]), k
        one = first(six[0])
        many = train.train_stage(
            stage, data, keys, checkpoint_every=1, stop_after_epochs=2, progress=False
        )
        mesh = sharding.batch_mesh(stage.batch_size)
        init_b, run_b = stages.make_runner(stage, batch_mesh=mesh)
        # the programs train_stage compiled: loaded from the compilation cache
        states, placed = sharding.replicate((init_b(keys, data), data), mesh)
        hlo = run_b.lower(states, placed, jnp.asarray(1, jnp.int32)).compile().as_text()
        diff = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
                   for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many)))
        report[f"batch-{seeds}"] = {"diff": diff, "same_nans": True, "mesh": int(mesh.devices.size),
                                    "all_reduce": "all-reduce" in hlo,
                                    "seed_mesh": sharding.seed_mesh(seeds) is not None}
    print("RESULT " + json.dumps(report))
""")


def test_seeds_or_batches_shard_over_four_host_devices_with_one_device_results():
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
    )
    if cache := jax.config.jax_compilation_cache_dir:  # the session's (tests/conftest.py)
        env.update(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    proc = subprocess.run(
        [sys.executable, "-c", _MULTI_DEVICE],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    report = json.loads(lines[-1][len("RESULT ") :])
    assert report["4-all"]["mesh"] == 4 and report["4-all"]["devices"] == 4
    assert report["4-all"]["shard_rows"] == 1
    assert report["6-auto"]["mesh"] == 3 and report["6-auto"]["devices"] == 3
    assert report["6-auto"]["shard_rows"] == 2
    r = report["batch-5"]  # the batch of 8 split over the 4 devices, statistics reduced across them
    assert r["mesh"] == 4 and r["all_reduce"] and not r["seed_mesh"], r
    for name, r in report.items():
        assert r["diff"] <= 1e-5 and r["same_nans"], (name, r)


def test_seed_mesh_and_shard_seeds_on_one_device_change_nothing():
    from gesture_jax import sharding

    if len(jax.devices()) > 1:
        pytest.skip("several devices present")
    assert sharding.seed_mesh(5) is None
    states, data = {"w": jnp.zeros((5, 3))}, {"x": jnp.ones((4,))}
    got_states, got_data = sharding.shard_seeds(states, data)
    assert got_states is states and got_data is data
    devices = [jax.devices()[0]] * 4  # the mesh arithmetic alone
    assert sharding.seed_mesh(4, devices).devices.size == 4
    assert sharding.seed_mesh(6, devices).devices.size == 3
    assert sharding.seed_mesh(5, devices) is None
    assert sharding.batch_mesh(2048, devices).devices.size == 4
    assert sharding.batch_mesh(6, devices).devices.size == 3
    assert sharding.batch_mesh(7, devices) is None and sharding.batch_mesh(2048) is None
    x = jnp.ones((4, 2))
    assert sharding.batch_constraint(None)(x) is x
