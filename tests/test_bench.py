"""Benchmarks run end to end (quick sizes) and report every figure; seeds shard over devices.

Speed targets are measured by ``gesture-jax bench``, never asserted here.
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

REPO = Path(__file__).resolve().parents[1]


def test_quick_bench_reports_every_figure(tmp_path):
    pytest.importorskip("torch")
    from gesture_jax import bench

    out = tmp_path / "bench.json"
    result = bench.main(quick=True, out=str(out))
    assert json.loads(out.read_text()) == json.loads(json.dumps(result, default=float))
    positive = [k for k in bench.REQUIRED if k != "sharing_max_abs_diff"]
    positive += [f"feature_speed_{kind}" for kind in ("mfcc", "pros", "spectro", "mfcc_pros")]
    positive += [
        "corpus_prepare_s",
        "corpus_peak_rss_gb",
        "matmul_peak_flop_per_s",
        "seeds_sequential_samples_per_s",
        "flops_fraction_matmul_bound",
        "matmul_bound_step_s",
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
    m = result["machine"]
    for key in ("cpu", "cores", "memory_gb", "jax", "torch", "device", "backend", "load_avg_start"):
        assert m[key], key
    assert set(result["targets_met"]) == set(bench.TARGETS)


def test_listed_matmuls_are_the_counted_flops():
    from gesture_jax import bench

    for b, h, d, o in ((2048, 256, 26, 325), (3, 5, 7, 2)):
        listed = sum(
            count * 2 * m * k * n for _, count, (m, k, n), _ in bench.speech_matmuls(b, h, d, o)
        )
        assert listed == b * bench.speech_flops(h, d, o)[1]


def test_speech_flops_count_matches_xla_for_a_forward_pass():
    """The analytic FLOP count (flops_fraction's numerator) agrees with XLA's for the forward."""
    from gesture_jax import bench, models

    h, d, out, b = 8, 5, 3, 4
    model = models.SpeechEncoder(out, hidden=h)
    x = jnp.zeros((b, bench.WINDOW, d))
    variables = model.init(jax.random.key(0), x, train=False)
    # the recurrence's matmuls sit in a scan body, counted once by XLA: add the other 60 steps
    compiled = jax.jit(lambda v, x: model.apply(v, x, train=False)).lower(variables, x).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    if not cost or "flops" not in cost:
        pytest.skip("no XLA cost analysis on this backend")
    forward, train = bench.speech_flops(h, d, out)
    matmul_xla = cost["flops"] + (bench.WINDOW - 1) * 2 * b * (h * 2 * h + h * h)
    assert train > 2.9 * forward
    # XLA also counts elementwise flops (BatchNorm, gates); matmuls dominate
    assert 0.9 * b * forward <= matmul_xla <= 1.6 * b * forward, (matmul_xla, b * forward)


def test_unrolled_threefry_gives_the_same_bits():
    """The CPU lowering swap (models.UNROLLED_THREEFRY) changes speed only, never random bits."""
    import functools

    from gesture_jax import models

    if not models.UNROLLED_THREEFRY:
        pytest.skip("this JAX keeps its own threefry lowering")
    from jax._src.interpreters import mlir

    try:
        from jax._src.random import threefry2x32 as impl
    except ImportError:
        from jax._src import prng as impl

    def draw():
        key = jax.random.key(7)
        bits = jax.jit(lambda k: jax.random.bits(k, (3, 61, 17)))(key)
        mask = jax.jit(lambda k: jax.random.bernoulli(jax.random.fold_in(k, 3), 0.9, (5, 61, 8)))(
            key
        )
        return np.asarray(bits), np.asarray(mask)

    fast = draw()
    rolled = mlir.lower_fun(
        functools.partial(impl._threefry2x32_lowering, use_rolled_loops=True), multiple_results=True
    )
    mlir.register_lowering(impl.threefry2x32_p, rolled, platform="cpu")
    try:
        slow = draw()
    finally:
        assert models._unrolled_threefry_on_cpu()
    for a, b in zip(fast, slow):
        np.testing.assert_array_equal(a, b)


def test_seed_groups_give_the_same_training():
    """make_runner's seed strategies (all vmapped, one at a time, groups of 2) agree."""
    from gesture_jax import bench, train

    size = dict(bench.QUICK, batch=8, hidden=8, out_dim=4)
    n, seeds = 24, 3
    keys = train.seed_keys(bench._speech_config(size, seeds))
    data = bench._random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
    stage = train.speech_stage(
        bench._speech_config(size, seeds), size["out_dim"], n, 1, bench.WINDOW, True
    )
    results = {}
    for group in ("all", 1, 2):
        init, run = train.make_runner(stage, seed_group=group)
        results[group] = run(init(keys, data), data, jnp.asarray(2, jnp.int32))
    for group in (1, 2):
        for a, b in zip(
            jax.tree_util.tree_leaves(results["all"]), jax.tree_util.tree_leaves(results[group])
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError):
        train.make_runner(stage, seed_group=0)


_MULTI_DEVICE = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    from gesture_jax import bench, sharding, train
    assert len(jax.devices()) == 4, jax.devices()
    size = dict(bench.QUICK, batch=8, hidden=8, out_dim=4)
    n = 24
    report = {}
    for seeds, group in ((4, "all"), (6, "auto")):
        cfg = bench._speech_config(size, seeds)
        keys = train.seed_keys(cfg)
        data = bench._random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
        stage = train.speech_stage(cfg, size["out_dim"], n, 1, bench.WINDOW, True)
        init, run = train.make_runner(stage, seed_group=group)
        one = run(init(keys, data), data, jnp.asarray(2, jnp.int32))
        mesh = sharding.seed_mesh(seeds)
        init_m, run_m = train.make_runner(stage, seed_group=group, mesh=mesh)
        states, sharded_data = sharding.shard_seeds(init_m(keys, data), data, stage.data_axes, mesh)
        many = run_m(states, sharded_data, jnp.asarray(1, jnp.int32))
        many = run_m(many, sharded_data, jnp.asarray(1, jnp.int32))
        diff, same_nans = 0.0, True
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(many)):
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            same_nans &= bool(np.array_equal(np.isnan(a), np.isnan(b)))
            d = np.abs(a - b)[np.isfinite(a)]
            diff = max(diff, float(d.max()) if d.size else 0.0)
        kernel = many.params["out"]["kernel"]
        report[f"{seeds}-{group}"] = {"diff": diff, "same_nans": same_nans, "mesh": int(mesh.devices.size),
                                      "devices": len(kernel.sharding.device_set),
                                      "shard_rows": int(kernel.addressable_shards[0].data.shape[0])}
    # seeds that do not split evenly (1; 5 on 4 devices): train_stage splits each batch instead
    for seeds in (1, 5):
        cfg = bench._speech_config(size, seeds)
        keys = train.seed_keys(cfg)
        data = bench._random_speech_data(n, seeds, size["feature_dim"], size["out_dim"])
        stage = train.speech_stage(cfg, size["out_dim"], n, 1, bench.WINDOW, True)
        init, run = train.make_runner(stage)
        one = run(init(keys, data), data, jnp.asarray(2, jnp.int32))
        many = train.train_stage(stage, data, keys, checkpoint_every=1, stop_after_epochs=2, progress=False)
        mesh = sharding.batch_mesh(stage.batch_size)
        init_b, run_b = train.make_runner(stage, batch_mesh=mesh)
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
    proc = subprocess.run(
        [sys.executable, "-c", _MULTI_DEVICE],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads([l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1][7:])
    assert report["4-all"]["mesh"] == 4 and report["4-all"]["devices"] == 4
    assert report["4-all"]["shard_rows"] == 1
    assert report["6-auto"]["mesh"] == 3 and report["6-auto"]["devices"] == 3
    assert report["6-auto"]["shard_rows"] == 2
    for seeds in (1, 5):  # the batch of 8 split over the 4 devices, statistics reduced across them
        r = report[f"batch-{seeds}"]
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
