"""Training: learning happens, seeds are vmapped in one compile, vmapped == alone, bitwise
resume."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest
from helpers import held_out_ape, smoke_config, tree_max_diff

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import generate, stages, train
from gesture_jax import run as run_lib


def test_proposed_learns_and_beats_static_mean_pose(trained_proposed, tiny_corpus):
    workdir, run = trained_proposed
    for stage in ("dae", "speech"):
        losses = np.asarray(run.states[stage].train_loss)  # (seeds, epochs)
        assert np.all(losses[:, -1] < 0.5 * losses[:, 0]), (stage, losses[:, [0, -1]])
    seed_apes, static = held_out_ape(run)
    # measured on this corpus (one seed, same sizes): 0.72 × the static mean pose's APE
    assert np.all(seed_apes < 0.85 * static), (seed_apes, static)
    lines = (workdir / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == run.config.dae.epochs + run.config.speech.epochs
    assert (workdir / "loss.png").stat().st_size > 1000


def test_baseline_learns(tiny_corpus, tmp_path, no_loss_plots):
    run = train.fit(smoke_config(tiny_corpus, "baseline", seeds=2), tmp_path, progress=False)
    losses = np.asarray(run.states["speech"].train_loss)
    assert np.all(losses[:, -1] < 0.5 * losses[:, 0])
    seed_apes, static = held_out_ape(run)
    # measured: 0.58 × the static mean pose's APE
    assert np.all(seed_apes < 0.8 * static), (seed_apes, static)


def _speech_setup(tiny_corpus, seeds):
    config = smoke_config(
        tiny_corpus, "baseline", seeds=seeds, **{"speech.epochs": 4, "speech.hidden": 16}
    )
    dataset = data_lib.load_dataset(config.data, None)
    tr, dev = dataset.splits["train"], dataset.splits["dev"]
    stage = stages.speech_stage(config, dataset.motion_dim, tr.num_frames, dev.num_frames, False)
    return config, stage, stages.speech_data(tr, tr.motion, dev, dev.motion)


def test_seeds_compile_once_and_vmapped_equals_alone(tiny_corpus):
    config, stage, d = _speech_setup(tiny_corpus, seeds=3)
    init, run = stages.make_runner(stage)
    states = init(stages.seed_keys(config), d)
    states = run(states, d, jnp.asarray(1, jnp.int32))
    states = run(states, d, jnp.asarray(2, jnp.int32))  # a different chunk length: no recompilation
    assert run._cache_size() == 1
    assert np.all(np.asarray(states.epoch) == 3)
    # seeds differ from one another ...
    p = states.params
    assert (
        tree_max_diff(
            jax.tree_util.tree_map(lambda a: a[0], p), jax.tree_util.tree_map(lambda a: a[1], p)
        )
        > 1e-3
    )
    # ... and seed 1 of the vmapped run equals seed 1 trained alone
    init1, run1 = stages.make_runner(stage)
    alone = run1(init1(stages.seed_keys(config, [1]), d), d, jnp.asarray(3, jnp.int32))
    vmapped_seed1 = jax.tree_util.tree_map(lambda a: a[1:2], states)
    assert tree_max_diff(vmapped_seed1.params, alone.params) <= 1e-5
    # running statistics of raw MFCC inputs reach magnitudes ~100: compare them relative to size
    for a, b in zip(
        jax.tree_util.tree_leaves(vmapped_seed1.batch_stats),
        jax.tree_util.tree_leaves(alone.batch_stats),
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_interrupted_training_resumes_bitwise(tiny_corpus, tmp_path, no_loss_plots):
    config = smoke_config(
        tiny_corpus,
        seeds=2,
        checkpoint_every=2,
        **{"dae.epochs": 4, "speech.epochs": 4, "speech.hidden": 16, "dae.code_size": 16},
    )
    full = train.fit(config, tmp_path / "full", progress=False)
    partial = train.fit(config, tmp_path / "resumed", progress=False, stop_after_epochs={"dae": 2})
    assert int(np.asarray(partial.states["dae"].epoch)[0]) == 2 and "speech" not in partial.states
    resumed = train.fit(config, tmp_path / "resumed", progress=False)
    for stage in ("dae", "speech"):
        for a, b in zip(
            jax.tree_util.tree_leaves(full.states[stage]),
            jax.tree_util.tree_leaves(resumed.states[stage]),
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    loaded = run_lib.load_trained(tmp_path / "resumed")
    np.testing.assert_array_equal(
        np.asarray(loaded.states["speech"].params["out"]["kernel"]),
        np.asarray(full.states["speech"].params["out"]["kernel"]),
    )


def test_stop_reason_needs_every_seed_patience_epochs_past_its_best():
    stage = stages.Stage("speech", 10, None, None, {}, 1, patience=3)
    assert stages.stop_reason(stage, np.array([6, 6]), np.array([3, 4])) is None  # seed 1: 2
    assert stages.stop_reason(stage, np.array([7, 7]), np.array([3, 4])) == "patience"
    assert stages.stop_reason(stage, np.array([10, 10]), np.array([9, 10])) == "epochs"
    off = dataclasses.replace(stage, patience=0)
    assert stages.stop_reason(off, np.array([9, 9]), np.array([1, 1])) is None


def _patience_config(tiny_corpus, patience, cap):
    return smoke_config(
        tiny_corpus,
        "baseline",
        seeds=2,
        checkpoint_every=1,
        **{
            "speech.epochs": cap,
            "speech.hidden": 16,
            "speech.patience": patience,
            "speech.learning_rate": 1e-2,  # over-fits the tiny corpus within a few epochs
        },
    )


def test_patience_stops_resumes_identically_and_zero_trains_to_the_cap(
    tiny_corpus, tmp_path, no_loss_plots
):
    config = _patience_config(tiny_corpus, patience=3, cap=40)
    full = train.fit(config, tmp_path / "full", progress=False)
    s = full.states["speech"]
    done, best = int(np.asarray(s.epoch)[0]), np.asarray(s.best_epoch)
    # stopped at the first epoch at which every seed's best dev loss was 3 epochs old
    assert done < 40 and np.all(done - best >= 3) and not np.all(done - 1 - best >= 3)
    dev = np.asarray(s.dev_loss)
    np.testing.assert_array_equal(best, np.argmin(dev[:, :done], axis=1) + 1)
    assert np.all(np.isnan(dev[:, done:]))  # nothing trained after the stop
    record = json.loads((tmp_path / "full" / "training.json").read_text())["speech"]
    assert record["stopped"] == "patience" and not record["cap_hit"]
    assert record["epochs"] == done and record["best_epoch"] == best.tolist()
    assert record["steps"] == np.asarray(s.step).tolist() and record["steps"][0] > done
    assert len(record["epoch_wall_s"]) == done and min(record["epoch_wall_s"]) > 0
    assert record["wall_s"] == pytest.approx(sum(record["epoch_wall_s"]))
    # a stopped run restarted trains no further, and loads as finished
    again = train.fit(config, tmp_path / "full", progress=False)
    assert int(np.asarray(again.states["speech"].epoch)[0]) == done
    assert (
        int(np.asarray(run_lib.load_trained(tmp_path / "full").states["speech"].epoch)[0]) == done
    )

    # interrupted two epochs before the stop, then restarted: the same states bit for bit
    train.fit(config, tmp_path / "resumed", progress=False, stop_after_epochs={"speech": done - 2})
    resumed = train.fit(config, tmp_path / "resumed", progress=False)
    for a, b in zip(
        jax.tree_util.tree_leaves(full.states["speech"]),
        jax.tree_util.tree_leaves(resumed.states["speech"]),
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    record = json.loads((tmp_path / "resumed" / "training.json").read_text())["speech"]
    assert record["epochs"] == done and len(record["epoch_wall_s"]) == done

    # patience 0 (the default): the same epochs, then on to the cap (the same cap: the programs
    # compiled above; one chunk, no checkpoint in between)
    off_config = _patience_config(tiny_corpus, 0, 40)
    off_config.checkpoint_every = 40
    off = train.fit(off_config, tmp_path / "off", progress=False)
    o = off.states["speech"]
    assert int(np.asarray(o.epoch)[0]) == 40
    np.testing.assert_array_equal(np.asarray(o.dev_loss)[:, :done], dev[:, :done])
    record = json.loads((tmp_path / "off" / "training.json").read_text())["speech"]
    assert record["stopped"] == "epochs" and not record["cap_hit"]


def test_patience_zero_leaves_recorded_configs_and_hashes_unchanged(tiny_corpus):
    config = _patience_config(tiny_corpus, patience=0, cap=5)
    resolved = json.loads(config.to_json(sort_keys=True))
    before = json.loads(json.dumps(resolved))
    del before["speech"]["patience"]  # a config recorded before the field existed
    assert config_lib.comparable(resolved) == config_lib.comparable(before)
    loaded = config_lib.with_added_fields(ml_collections.ConfigDict(before))
    assert loaded.speech.patience == 0


def test_motion_space_loss_trains_speech_through_the_frozen_decoder(
    tiny_corpus, tmp_path, no_loss_plots
):
    """speech.loss_space = "motion": the speech stage's dev loss is the MSE of MotionD(SpeechE(x))
    against the normalized motion (recomputed here), the DAE is left as it was, and the run
    restores and generates like any other."""
    from helpers import tiny_config

    from gesture_jax import models

    config = tiny_config(tiny_corpus, **{"speech.loss_space": "motion", "seeds": 2})
    run = train.fit(config, tmp_path, progress=False)
    restored = run_lib.load_trained(tmp_path)
    dataset = data_lib.load_dataset(config.data, None)
    dev = dataset.splits["dev"]
    width = data_lib.window_width(config.data.context, data_lib.future_frames(config.data))
    windows = data_lib.gather_windows(jnp.asarray(dev.padded), jnp.asarray(dev.starts), width)
    targets = restored.norm.normalize(dev.motion)
    speech = models.speech_model(config, config.dae.code_size)
    dae = models.dae_model(config)
    final = np.asarray(run.states["speech"].dev_loss)[:, -1]
    for s in range(2):
        pick = lambda tree, s=s: jax.tree_util.tree_map(lambda a: a[s], tree)
        codes = speech.apply(
            pick(restored.variables("speech", use_best=False)), windows, train=False
        )
        decoded = dae.apply(
            pick(restored.variables("dae", use_best=True)),
            codes,
            train=False,
            method=models.MotionAutoencoder.decode,
        )
        mse = float(np.mean(np.square(np.asarray(decoded) - targets)))
        np.testing.assert_allclose(final[s], mse, rtol=2e-4)
    pos = generate.Predictor(restored).positions(*dev.file_features()[0])
    assert pos.shape[0] == 2 and np.isfinite(pos).all()
