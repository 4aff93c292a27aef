"""Runs batching (``speech.batching = "runs"``): the shared forward pass equals the per-window one,
one-window runs train exactly like i.i.d. windows, runs stay inside their files, training learns
and restores, bad run lengths are ConfigErrors, and older configs still resume."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import held_out_ape, smoke_config, tree_max_diff

from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax import generate, models, stages, train
from gesture_jax import run as run_lib
from gesture_jax.errors import ConfigError, WorkdirError
from gesture_jax.workdir import Workdir

D, H, OUT, WINDOW = 5, 6, 3, 9


@pytest.fixture(scope="module")
def net():
    model = models.SpeechEncoder(OUT, hidden=H, dropout=0.0)
    x = np.zeros((1, WINDOW, D), np.float32)
    variables = model.init(jax.random.key(0), x, train=False)
    rng = np.random.default_rng(1)  # non-trivial running statistics, so eval mode matters
    stats = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.uniform(0.5, 1.5, a.shape), jnp.float32),
        variables["batch_stats"],
    )
    return model, {"params": variables["params"], "batch_stats": stats}


def test_runs_forward_equals_naive_windows_in_eval_mode(net):
    model, variables = net
    r, k = 3, 5
    frames = np.random.default_rng(2).normal(size=(r, k + WINDOW - 1, D)).astype(np.float32)
    shared = jax.jit(lambda v, f: model.apply(v, f, k, train=False, method="runs"))(
        variables, frames
    )
    windows = np.stack([frames[i, j : j + WINDOW] for i in range(r) for j in range(k)])
    naive = model.apply(variables, windows, train=False).reshape(r, k, OUT)
    np.testing.assert_allclose(shared, naive, atol=1e-5)


def test_masked_short_run_equals_a_run_of_its_real_length(net):
    """A file shorter than the run length: its padded rows and windows change nothing in training
    (outputs of the real windows, BatchNorm statistics and gradients)."""
    model, variables = net
    k, real = 6, 2
    frames = np.random.default_rng(3).normal(size=(1, k + WINDOW - 1, D)).astype(np.float32)
    frame_mask = np.arange(k + WINDOW - 1)[None] < real + WINDOW - 1
    window_mask = np.arange(k)[None] < real
    targets = np.random.default_rng(4).normal(size=(1, k, OUT)).astype(np.float32)

    def loss(params, f, n, masks):
        out, upd = model.apply(
            {"params": params, "batch_stats": variables["batch_stats"]},
            f,
            n,
            train=True,
            mutable=["batch_stats"],
            method="runs",
            **masks,
        )
        return jnp.mean(jnp.square(out[:, :real] - targets[:, :real])), (out[:, :real], upd)

    grad = jax.grad(loss, has_aux=True)
    g_short, (out_short, stats_short) = grad(
        variables["params"], frames[:, : real + WINDOW - 1], real, {}
    )
    masks = {"frame_mask": frame_mask, "window_mask": window_mask}
    g_masked, (out_masked, stats_masked) = grad(variables["params"], frames, k, masks)
    np.testing.assert_allclose(out_masked, out_short, atol=1e-5)
    assert tree_max_diff(stats_masked, stats_short) <= 1e-5
    # float32 sums over differently padded arrays: equal to rounding, relative to the gradient
    scale = max(float(jnp.abs(g).max()) for g in jax.tree_util.tree_leaves(g_short))
    assert tree_max_diff(g_masked, g_short) <= 1e-5 * max(1.0, scale)


def _stage(tiny_corpus, **overrides):
    config = smoke_config(
        tiny_corpus,
        "baseline",
        seeds=2,
        **{"speech.epochs": 2, "speech.hidden": 16, "speech.dropout": 0.0, **overrides},
    )
    dataset = data_lib.load_dataset(config.data, None)
    tr, dev = dataset.splits["train"], dataset.splits["dev"]
    stage = stages.speech_stage(config, dataset.motion_dim, tr.num_frames, dev.num_frames, False)
    return config, stage, stages.speech_data(tr, tr.motion, dev, dev.motion), tr


def test_one_window_runs_train_like_iid_windows(tiny_corpus):
    """Runs of one window (K = 1, dropout 0) are i.i.d. windows: the same windows in the same
    order, the same losses, parameters and BatchNorm statistics after two epochs."""
    results = []
    for batching in ("windows", "runs"):
        config, stage, d, _ = _stage(
            tiny_corpus, **{"speech.batching": batching, "speech.run_length": 1}
        )
        init, run = stages.make_runner(stage)
        results.append(run(init(stages.seed_keys(config), d), d, jnp.asarray(2, jnp.int32)))
    windows, runs = results
    np.testing.assert_allclose(runs.train_loss, windows.train_loss, rtol=1e-5)
    np.testing.assert_allclose(runs.dev_loss, windows.dev_loss, rtol=1e-5)
    # two differently batched programs round differently; Adam turns that into up to ~1e-4 after
    # two epochs (7.7e-5 measured with jax 0.10.2 on the 2-core machine; a logic error in the
    # runs path moves parameters by whole learning-rate steps, 1e-3)
    assert tree_max_diff(runs.params, windows.params) <= 3e-4
    for a, b in zip(
        jax.tree_util.tree_leaves(runs.batch_stats), jax.tree_util.tree_leaves(windows.batch_stats)
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5)


def test_runs_stay_inside_their_files_and_reach_every_frame():
    rng = np.random.default_rng(5)
    context, k = 2, 6
    width = data_lib.window_width(context)
    lengths = [9, 3, 14, 6]  # one file shorter than a run, one exactly a run
    items = [
        {
            "speech": rng.normal(size=(n, 2)).astype(np.float32),
            "silence": rng.normal(size=2).astype(np.float32),
            "motion": np.zeros((n, 1), np.float32),
        }
        for n in lengths
    ]
    ws = data_lib.build_windowed_set([str(i) for i in range(4)], items, context)
    first, last = ws.file_bounds()
    n = ws.num_frames
    row_ids = np.arange(ws.padded.shape[0], dtype=np.float32)[:, None]  # "features" = row index
    gathered = jax.jit(data_lib.gather_runs, static_argnums=(5, 6))(
        row_ids, ws.starts, first, last, jnp.arange(n, dtype=jnp.int32), k, width
    )
    rows, windows, frame_mask, window_mask = (np.asarray(a) for a in gathered)
    rows = rows[..., 0].astype(int)
    assert rows.shape == (n, k + width - 1) and windows.shape == (n, k)
    for c in range(n):  # the run around training frame c
        lo, hi = first[c], last[c]
        real = window_mask[c]
        assert real.sum() == min(k, hi - lo + 1) and frame_mask[c].sum() == real.sum() + width - 1
        w = windows[c, real]
        assert c in w and np.all((w >= lo) & (w <= hi)) and np.all(np.diff(w) == 1)
        for j in np.flatnonzero(real):  # each real window reads its own frame's padded window
            np.testing.assert_array_equal(
                rows[c, j : j + width], ws.starts[windows[c, j]] + np.arange(width)
            )
        # no row outside the file's padded rows (its frames and its silence on both sides)
        assert rows[c].min() >= ws.starts[lo] and rows[c].max() <= ws.starts[hi] + width - 1
    # every frame is reachable; with every frame a centre once (an epoch in expectation), a
    # frame is in run_length windows, 0.5–1.5 × that near a file end, and a short file's in its
    # length (the README's figures)
    counts = np.bincount(windows[window_mask], minlength=n)
    length = last - first + 1
    long_file = length >= k
    assert counts.min() > 0 and np.all(counts[~long_file] == length[~long_file])
    assert 0.5 * k <= counts[long_file].min() and counts[long_file].max() <= 1.5 * k
    frame = np.arange(n)
    interior = (frame - first >= k) & (last - frame >= k)
    assert interior.any() and np.all(counts[interior] == k)


def test_runs_batch_is_runs_times_run_length(tiny_corpus):
    config, stage, d, tr = _stage(
        tiny_corpus, **{"speech.batching": "runs", "speech.run_length": 16}
    )
    assert stage.batch_size * 16 == config.speech.batch_size == 128
    init, run = stages.make_runner(stage)
    states = run(init(stages.seed_keys(config), d), d, jnp.asarray(1, jnp.int32))
    assert np.all(np.asarray(states.step) == tr.num_frames // 128)  # as many steps as windows


def test_runs_training_learns_and_restores(tiny_corpus, tmp_path, no_loss_plots):
    config = smoke_config(
        tiny_corpus, "baseline", seeds=2, **{"speech.batching": "runs", "speech.run_length": 16}
    )
    run = train.fit(config, tmp_path, progress=False)
    losses = np.asarray(run.states["speech"].train_loss)
    assert np.all(losses[:, -1] < 0.5 * losses[:, 0])
    seed_apes, static = held_out_ape(run)
    # the bound of test_baseline_learns (i.i.d. windows)
    assert np.all(seed_apes < 0.8 * static), (seed_apes, static)
    loaded = run_lib.load_trained(tmp_path)
    assert tree_max_diff(loaded.states["speech"].best_params, run.states["speech"].best_params) == 0
    speech = np.random.default_rng(6).normal(size=(40, run.feature_dim)).astype(np.float32)
    silence = np.zeros(run.feature_dim, np.float32)
    np.testing.assert_array_equal(
        generate.Predictor(loaded).positions(speech, silence),
        generate.Predictor(run).positions(speech, silence),
    )


@pytest.mark.parametrize(
    "batch, run_length, problem",
    [(128, 0, "at least 1"), (128, 256, "at most"), (128, 48, "divide"), (100, 64, "divide")],
)
def test_bad_run_lengths_are_config_errors(batch, run_length, problem):
    config = config_lib.get_config("proposed", "smoke")
    config.speech.batching = "runs"
    config.speech.batch_size, config.speech.run_length = batch, run_length
    with pytest.raises(ConfigError, match=problem) as info:
        config_lib.validate(config)
    assert "config.speech.run_length" in str(info.value)
    config.speech.batching = "minibatch"
    with pytest.raises(ConfigError, match="config.speech.batching"):
        config_lib.validate(config)


def test_configs_recorded_before_runs_batching_still_match(tmp_path):
    """A config.json without the added fields reads as i.i.d. windows: the work directory
    resumes and loads, and experiment hashes leave the fields out at those values."""
    config = config_lib.get_config("proposed", "smoke")
    old = json.loads(config.to_json(sort_keys=True))
    for key in config_lib.ADDED_FIELDS:
        group, leaf = key.split(".")
        if group in old:  # "sampling" is only in the sampled variants' configs
            del old[group][leaf]
    work = Workdir(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert work.check_config(config) is True
    loaded = work.load_config()
    assert loaded.speech.batching == "windows" and loaded.speech.run_length == 64
    assert config_lib.comparable(json.loads(config.to_json())) == old
    # a sampled run recorded before sampling.offsets existed loads with the per-frame std
    sampled = json.loads(config_lib.get_config("proposed", "sampled").to_json(sort_keys=True))
    del sampled["sampling"]["offsets"]
    (tmp_path / "sampled").mkdir()
    (tmp_path / "sampled" / "config.json").write_text(json.dumps(sampled))
    assert Workdir(tmp_path / "sampled").load_config().sampling.offsets == "std"
    (tmp_path / "checkpoints" / "speech" / "1").mkdir(parents=True)
    config.speech.batching = "runs"
    with pytest.raises(WorkdirError, match="speech.batching"):
        work.check_config(config)
