"""The sampled model (gesture_jax.sampling): its flow learns a conditional distribution, trains as
a stage (seeds together, resume, restore), samples reproducibly and causally, and reaches the
generator and the CLI."""

from __future__ import annotations

import dataclasses
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from gesture_jax import (
    cli,
    flow_training,
    generate,
    models,
    rigid_start,
    run,
    sampling,
    stages,
    train,
)
from gesture_jax import config as config_lib
from gesture_jax import data as data_lib
from gesture_jax.errors import ConfigError


def test_flow_learns_a_two_mode_conditional_distribution():
    """Two speech conditions → chunks about +1.5 or −1.5 (std 0.3): 8-step samples land on their
    own condition's mean with about its spread; one step gives the conditional mean."""
    model = sampling.FlowModel(2, 2, 1, 32, 1, models.SpeechEncoder(out_dim=4, hidden=4))
    b, mu, sd = 128, 1.5, 0.3
    prev, valid = jnp.zeros((b, 1, 2)), jnp.zeros((b, 1))
    params = model.init(
        jax.random.PRNGKey(0),
        jnp.zeros((b, 2, 2)),
        jnp.zeros((b,)),
        jnp.zeros((b, 2, 4)),
        prev,
        valid,
        method="velocity",
    )
    tx = optax.adam(3e-3)

    @jax.jit
    def step(params, opt, key):
        kc, kx, k0, kt = jax.random.split(key, 4)
        sign = jnp.where(jax.random.bernoulli(kc, 0.5, (b,)), 1.0, -1.0)[:, None, None]
        cond, x1 = sign * jnp.ones((b, 2, 4)), sign * mu + sd * jax.random.normal(kx, (b, 2, 2))
        x0, tau = jax.random.normal(k0, x1.shape), jax.random.uniform(kt, (b,))

        def loss(p):
            xt = (1 - tau[:, None, None]) * x0 + tau[:, None, None] * x1
            v = model.apply(p, xt, tau, cond, prev, valid, method="velocity")
            return jnp.mean(flow_training.flow_loss(x1, v, x0))

        grads = jax.grad(loss)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt

    opt = tx.init(params)
    for i in range(500):
        params, opt = step(params, opt, jax.random.PRNGKey(i + 1))
    n = 1000
    spread = {}
    for sign in (1.0, -1.0):
        cond = sign * jnp.ones((n, 2, 4))
        v = lambda x, tau, cond=cond: model.apply(
            params, x, tau, cond, jnp.zeros((n, 1, 2)), jnp.zeros((n, 1)), method="velocity"
        )
        x0 = jax.random.normal(jax.random.PRNGKey(99), (n, 2, 2))
        for steps in (1, 8):
            x = np.asarray(sampling.euler(v, x0, steps))
            # the modes are 3 apart (10 stds): a sixth of that is far from the other mode
            assert abs(x.mean() - sign * mu) < 0.5, (sign, steps, x.mean())
            spread[sign, steps] = x.std()
        assert sd / 2 < spread[sign, 8] < 2 * sd  # the data's spread, to a factor of 2
        assert spread[sign, 1] < spread[sign, 8] / 2  # one step: the mean, not a sample


def test_pca_offsets_whiten_the_training_chunks_and_invert_exactly():
    """``offset_statistics(…, "pca")``: the training chunks' offsets in the flow's space have the
    identity as second moment (whitened as a whole chunk, not per frame: their frames are
    correlated), ``from_offsets`` undoes ``to_offsets``, and a direction the data never uses
    keeps a bounded inverse (the eigenvalue floor)."""
    rng = np.random.default_rng(3)
    s, n, chunk, c = 2, 4000, 3, 2
    ramp = rng.standard_normal((s, n, 1, c)) * np.arange(1, chunk + 1)[:, None]  # correlated
    deltas = (ramp + 0.05 * rng.standard_normal((s, n, chunk, c))).astype(np.float32)
    model = sampling.FlowModel(c, chunk, 1, 8, 1, models.SpeechEncoder(4, 4), offsets="pca")
    with rigid_start.float64():  # the algebra, not float32's rounding (cond ≈ 10⁴ here)
        stats = flow_training.offset_statistics(jnp.asarray(deltas, jnp.float64), "pca")
        for seed in range(s):
            unused = {"code_mean": jnp.zeros(c), "code_std": jnp.ones(c)}  # read elsewhere
            variables = {"batch_stats": unused | {k: v[seed] for k, v in stats.items()}}
            anchor = jnp.asarray(rng.standard_normal((n, c)))
            chunks = jnp.asarray(deltas[seed], jnp.float64) + anchor[:, None]
            x = model.apply(variables, chunks, anchor, method="to_offsets")
            flat = np.asarray(x).reshape(n, -1)
            np.testing.assert_allclose(flat.T @ flat / n, np.eye(chunk * c), atol=1e-9)
            back = model.apply(variables, x, anchor, method="from_offsets")
            np.testing.assert_allclose(back, chunks, rtol=1e-9, atol=1e-9)
    # the per-frame std would leave them correlated: frames 1 and 3 of a ramp, r near 1
    per_frame = deltas[0] / deltas[0].std(axis=0)
    assert np.corrcoef(per_frame[:, 0, 0], per_frame[:, 2, 0])[0, 1] > 0.9
    # a chunk dimension the data never moves: its inverse is floored at 1e-6 of the top variance
    flat_deltas = deltas.copy()
    flat_deltas[..., 1] = 0.0
    inverse = flow_training.offset_statistics(jnp.asarray(flat_deltas), "pca")["offset_inverse"]
    for seed in range(s):
        flat = flat_deltas[seed].reshape(n, -1)
        top = np.linalg.eigvalsh(flat.T @ flat / n)[-1]
        assert np.abs(np.asarray(inverse[seed])).max() <= (1 + 1e-3) / np.sqrt(1e-6 * top)
    # fewer than 10 chunks per whitened dimension: refused, naming the field and the fix
    with pytest.raises(ConfigError, match=r"sampling.offsets.*at least 10 .*60.*has 59"):
        flow_training.offset_statistics(jnp.asarray(deltas[:, :59]), "pca")
    flow_training.offset_statistics(jnp.asarray(deltas[:, :60]), "pca")


def test_sampled_variants_are_their_parents_plus_a_sampling_group():
    for variant, parent in config_lib.SAMPLED_VARIANTS.items():
        c = config_lib.get_config("proposed", variant).to_dict()
        assert set(c.pop("sampling")) >= {"chunk", "previous", "steps", "epochs"}
        assert c == config_lib.get_config("proposed", parent).to_dict()
        config_lib.validate(config_lib.get_config("proposed", variant))
    with pytest.raises(ConfigError, match="proposed-model variant"):
        config_lib.get_config("baseline", "sampled")
    bad = config_lib.get_config("proposed", "sampled")
    bad.sampling.previous = 0
    with pytest.raises(ConfigError, match="sampling.previous"):
        config_lib.validate(bad)


def _flow_data(config, trained, seed: int):
    """The flow stage's data for one seed of a trained run (its DAE's codes)."""
    dataset = data_lib.load_dataset(config.data, None)
    tr, dev = dataset.splits["train"], dataset.splits["dev"]
    dae = {
        "params": jax.tree_util.tree_map(
            lambda a: a[seed : seed + 1], trained.states["dae"].best_params
        )
    }
    codes = [
        stages.dae_codes(config, dae, trained.norm.normalize(s.motion).astype(np.float32))
        for s in (tr, dev)
    ]
    return flow_training.flow_data(
        tr, codes[0], dev, codes[1], config.sampling.chunk, config.sampling.offsets
    )


def test_training_learns_beyond_a_speech_blind_flow(sampled_run, rel_corpus):
    """The trained dev loss is below that of the best flow that ignores speech and past on
    unit-Gaussian offsets: E_τ[2 − (2τ − 1)² / ((1 − τ)² + τ²)] (the residual variance of
    x₁ − x₀ given x_τ), relative to the untrained model's zero velocity (E|x₁ − x₀|²)."""
    _, trained = sampled_run
    config = trained.config
    d = _flow_data(config, trained, 0)
    key = jax.random.PRNGKey(5)
    first = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)
    init, _ = stages.make_runner(flow_training.flow_stage(config, 1, 1))
    untrained = first(init(stages.seed_keys(config, [0]), d))
    d1 = {
        k: (v[0] if flow_training.data_axes(config.sampling.offsets)[k] == 0 else v)
        for k, v in d.items()
    }
    zero = flow_training.dev_loss(
        config, {"params": untrained.params, "batch_stats": untrained.batch_stats}, d1, key
    )
    learned = flow_training.dev_loss(config, first(trained.variables("flow")), d1, key)
    tau = (np.arange(10000) + 0.5) / 10000
    blind = np.mean(2 - (2 * tau - 1) ** 2 / ((1 - tau) ** 2 + tau**2)) / 2  # ≈ 0.78
    assert float(learned) < blind * float(zero), (float(learned), float(zero))
    # the two seeds are two trainings, not one repeated
    p = trained.states["flow"].best_params["out"]["kernel"]
    assert not np.array_equal(np.asarray(p[0]), np.asarray(p[1]))


@pytest.mark.slow
def test_checkpoints_restore_and_an_interrupted_run_resumes_bitwise(
    sampled_run, tmp_path, no_loss_plots
):
    workdir, trained = sampled_run
    same = lambda a, b: jax.tree_util.tree_all(
        jax.tree_util.tree_map(lambda x, y: np.array_equal(np.asarray(x), np.asarray(y)), a, b)
    )
    restored = run.load_trained(workdir)
    assert same(restored.states["flow"], trained.states["flow"])
    config = trained.config
    # the run as if killed after the flow stage's first checkpoint (epoch 4 of 12): its finished
    # DAE stage is not trained again; stopped once more after epoch 5, inside a checkpoint chunk
    work = shutil.copytree(workdir, tmp_path / "W")
    first = config.checkpoint_every
    for later in (work / "checkpoints" / "flow").iterdir():
        if int(later.name) > first:
            shutil.rmtree(later)
    train.fit(config, work, progress=False, stop_after_epochs={"flow": first + 1})
    with pytest.raises(Exception, match="no finished flow stage"):
        run.load_trained(work)
    resumed = train.fit(config, work, progress=False)
    assert same(resumed.states["flow"], trained.states["flow"])


def test_same_sample_seed_same_motion_other_seeds_differ(sampled_run):
    _, trained = sampled_run
    rng = np.random.default_rng(0)
    speech = rng.standard_normal((70, trained.feature_dim)).astype(np.float32)
    silence = np.zeros(trained.feature_dim, np.float32)
    p = generate.Predictor(trained)
    a = p.positions(speech, silence, samples=3)
    b = generate.Predictor(trained).positions(speech, silence, samples=3)
    assert a.shape == (2, 3, 70) + a.shape[3:]
    np.testing.assert_array_equal(a, b)  # bitwise
    np.testing.assert_array_equal(a[:, 0], p.positions(speech, silence))  # sample 0 of any K
    other = generate.Predictor(trained, sample_seed=1).positions(speech, silence, samples=3)
    for s in range(2):
        for k in range(3):
            assert not np.allclose(a[s, k], other[s, k])
            assert all(not np.allclose(a[s, k], a[s, j]) for j in range(k))
    assert not np.allclose(a[0], a[1])  # two trained seeds


def test_the_temperature_scales_the_starting_noise(sampled_run):
    """``sampling.temperature`` T: each chunk starts from T × the same normal draw, so T = 0
    would be the flow's deterministic path from 0 and a smaller T gives samples closer together;
    the variant's 0.8 is the default a run samples with."""
    _, trained = sampled_run
    rng = np.random.default_rng(0)
    speech = rng.standard_normal((70, trained.feature_dim)).astype(np.float32)
    silence = np.zeros(trained.feature_dim, np.float32)

    def samples(temperature):
        config = trained.config.copy_and_resolve_references()
        config.sampling.temperature = temperature
        run = dataclasses.replace(trained, config=config)
        return generate.Predictor(run).positions(speech, silence, samples=4)[0]

    spread = lambda x: np.mean([np.abs(x[i] - x[j]).mean() for i in range(4) for j in range(i)])
    default = generate.Predictor(trained).positions(speech, silence, samples=4)[0]
    assert trained.config.sampling.temperature == 0.8
    np.testing.assert_array_equal(samples(0.8), default)
    hot, cold = samples(1.0), samples(0.25)
    assert not np.allclose(hot, default)
    assert spread(cold) < 0.5 * spread(hot)
    bad = config_lib.get_config("proposed", "sampled")
    bad.sampling.temperature = 0.0
    with pytest.raises(ConfigError, match="sampling.temperature"):
        config_lib.validate(bad)


def test_a_frame_depends_only_on_speech_up_to_its_chunks_look_ahead(sampled_run):
    """Causal: truncating the speech leaves every chunk whose windows end before the cut as it
    was (what lets the sampler stream and pad to length buckets)."""
    _, trained = sampled_run
    config = trained.config
    rng = np.random.default_rng(1)
    speech = rng.standard_normal((90, trained.feature_dim)).astype(np.float32)
    silence = np.zeros(trained.feature_dim, np.float32)
    p = generate.Predictor(trained)
    full = p.network_outputs(speech, silence, decode=False)
    cut = 50
    part = p.network_outputs(speech[:cut], silence, decode=False)
    chunk, future = config.sampling.chunk, data_lib.future_frames(config.data)
    kept = (cut - future) // chunk * chunk  # chunks whose last window ends inside the cut
    np.testing.assert_array_equal(part[:, :kept], full[:, :kept])
    assert not np.allclose(part[:, kept + chunk : cut], full[:, kept + chunk : cut])


def test_deterministic_runs_refuse_sampling_arguments():
    fake = types.SimpleNamespace(config=config_lib.get_config("proposed", "smoke"))
    with pytest.raises(ValueError, match="deterministic"):
        generate.Predictor(fake, sample_seed=1)


@pytest.mark.slow
def test_generate_cli_writes_k_samples_and_repeats_a_seed(
    sampled_run, rel_corpus, tmp_path, capsys
):
    workdir, _ = sampled_run
    wav = sorted(rel_corpus.glob("*.wav"))[0]
    base = ["generate", "--workdir", str(workdir), "--audio", str(wav), "--no-video"]
    assert (
        cli.main([*base, "--out", str(tmp_path / "a"), "--samples", "2", "--sample-seed", "3"]) == 0
    )
    assert cli.main([*base, "--out", str(tmp_path / "b"), "--sample-seed", "3"]) == 0
    a0, a1 = (np.load(tmp_path / f"a.sample{k}.raw.npy") for k in range(2))
    np.testing.assert_array_equal(np.load(tmp_path / "b.raw.npy"), a0)
    assert not np.allclose(a0, a1)
    capsys.readouterr()
    assert cli.main([*base, "--out", str(tmp_path / "c"), "--samples", "0"]) == 2
    assert "--samples" in capsys.readouterr().err
    assert not list(tmp_path.glob("c*"))


def test_redraws_keep_speech_plan_and_oracle_and_redraw_the_rest(tmp_path):
    import soundfile

    from gesture_jax import bvh, synthetic

    kw = dict(min_seconds=2.5, max_seconds=3.0)
    corpus = synthetic.write_corpus(tmp_path, utterances=2, seed=4, **kw)
    for index in (0, 1):  # a 24 fps and a 60 fps utterance
        audio, clip, oracle, redrawn = synthetic.redraws(4, index, 3, **kw)
        name = f"utt{index:03d}"
        wav, _ = soundfile.read(corpus / f"{name}.wav", dtype="float32")
        np.testing.assert_allclose(audio, wav, atol=1 / 32767)  # 16-bit PCM: one step
        for got, path in (
            (clip, corpus / f"{name}.bvh"),
            (oracle, corpus / "oracle" / f"{name}.bvh"),
        ):
            np.testing.assert_allclose(got.values, bvh.read(path).values, atol=1e-6)  # %.6f
        unheard = np.sqrt(np.mean(np.square(clip.values - oracle.values)))
        assert unheard > 0
        for k, r in enumerate(redrawn):
            assert r.values.shape == clip.values.shape
            part = r.values - oracle.values  # what the re-draw drew anew
            assert unheard / 2 < np.sqrt(np.mean(np.square(part))) < 2 * unheard
            assert not np.allclose(r.values, clip.values)
            assert all(not np.allclose(r.values, q.values) for q in redrawn[:k])
    again = synthetic.redraws(4, 1, 3, **kw)[3]
    for a, b in zip(again, synthetic.redraws(4, 1, 3, **kw)[3]):
        np.testing.assert_array_equal(a.values, b.values)


def test_style_redraws_also_redraw_the_speakers_constants():
    """``redraws(style=True)``: the same speech, the same unheard draws as the plain re-draw k
    (the root's sway, drawn from them alone, is equal), and new style constants: the re-draws'
    postures (each channel's time mean) spread several times as much as the plain ones', whose
    means differ only by the unheard noise's."""
    from gesture_jax import synthetic

    kw = dict(min_seconds=2.5, max_seconds=3.0)
    audio, _, _, plain = synthetic.redraws(4, 0, 4, **kw)
    audio_style, _, _, styled = synthetic.redraws(4, 0, 4, style=True, **kw)
    np.testing.assert_array_equal(audio_style, audio)
    for p, q in zip(plain, styled):
        np.testing.assert_array_equal(q.values[:, :6], p.values[:, :6])
        assert not np.allclose(q.values, p.values)
    spread = lambda clips: np.std([c.values.mean(axis=0) for c in clips], axis=0).mean()
    assert spread(styled) > 3 * spread(plain)


def test_diversity_is_zero_for_a_deterministic_model_and_about_one_for_redraws():
    from gesture_jax import kinematics, metrics, synthetic

    for index in (0, 1):
        redrawn = synthetic.redraws(5, index, 8, min_seconds=4.0, max_seconds=5.0)[3]
        pos = np.stack([kinematics.positions(r) for r in redrawn])
        fps = 1.0 / redrawn[0].frame_time
        # two independent sets of 4 re-draws: the 0.7-1.3 band around 1
        assert 0.7 < metrics.diversity_ratio(pos[:4], pos[4:]) < 1.3
        assert 0.7 < metrics.diversity_ratio(pos[:4], pos[4:], fps=fps, band=(1.0, 4.0)) < 1.3
        same = np.repeat(pos[:1], 4, axis=0)
        assert metrics.diversity_ratio(same, pos[4:]) == 0.0
    a, b = pos[0], pos[1]
    direct = np.mean(np.sqrt(np.sum((a - b) ** 2, axis=-1)))
    assert metrics.mean_pairwise_distance(pos[:2]) == pytest.approx(direct, rel=1e-12)
    with pytest.raises(ValueError, match="K >= 2"):
        metrics.mean_pairwise_distance(pos[:1])
