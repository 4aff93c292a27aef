"""``evaluate`` on a trained run: the DESIGN schema, values against an independent computation."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from gesture_jax import bvh, evaluate, generate, kinematics, metrics, motion, rigid
from gesture_jax import data as data_lib


def test_metrics_json_schema_and_values(trained_proposed, tmp_path):
    workdir, run = trained_proposed
    report = evaluate.evaluate(workdir, beats=True)
    on_disk = json.loads((workdir / "eval" / "metrics.json").read_text())
    assert on_disk["mean"] == report["mean"]
    for key in (
        "model",
        "features",
        "seeds",
        "units",
        "per_seed",
        "mean",
        "std",
        "static_mean_pose",
        "ground_truth",
    ):
        assert key in on_disk
    assert on_disk["seeds"] == list(range(run.config.seeds))
    assert on_disk["units"]["ape"] == "cm" and on_disk["units"]["jerk"] == "cm/frame^3"
    assert len(on_disk["per_seed"]) == run.config.seeds

    # independent APE of seed 0: plain numpy over the test files, files weighted equally
    dataset = data_lib.load_dataset(run.config.data, None)
    test = dataset.splits["test"]
    predictor = generate.Predictor(run, [0])
    apes, jerks, rigid_apes = [], [], []
    for (speech, silence), sl in zip(test.file_features(), test.file_slices()):
        gt = motion.positions_from_features(test.motion[sl])
        pred = predictor.positions(speech, silence)[0]
        assert pred.shape == gt.shape
        apes.append(np.linalg.norm(pred - gt, axis=-1).mean())
        jerks.append(np.linalg.norm(np.diff(pred, n=3, axis=0), axis=-1).mean())
        fitted = kinematics.positions(bvh.read(_written(rigid.fit(run.skeleton, pred), tmp_path)))
        rigid_apes.append(np.linalg.norm(fitted - gt, axis=-1).mean())
        # triangle inequality per frame and joint: rigidity changes the APE by at most its distance
        assert abs(rigid_apes[-1] - apes[-1]) <= np.linalg.norm(fitted - pred, axis=-1).mean()
    np.testing.assert_allclose(on_disk["per_seed"][0]["ape"], np.mean(apes), rtol=1e-5)
    np.testing.assert_allclose(on_disk["per_seed"][0]["jerk"], np.mean(jerks), rtol=1e-5)
    per_seed_ape = [r["ape"] for r in on_disk["per_seed"]]
    np.testing.assert_allclose(on_disk["mean"]["ape"], np.mean(per_seed_ape), rtol=1e-9)
    np.testing.assert_allclose(on_disk["std"]["ape"], np.std(per_seed_ape, ddof=1), rtol=1e-9)
    assert on_disk["ground_truth"]["jerk"] > 0 and on_disk["static_mean_pose"]["ape"] > 0
    for group in ("all", "hands", "shoulders"):
        truth = np.asarray(on_disk["histograms"]["speed"]["ground_truth"][group])
        assert truth.sum() > 0
    assert 0 <= on_disk["hellinger"]["speed_all"]["mean"] <= 1
    assert on_disk["fgd"]["feature_space"]["mean"] >= 0
    assert 0 <= on_disk["beat_alignment"]["mean"] <= 1
    rigid_report = on_disk["rigid"]  # the rigid (.bvh) output, scored from its written file
    assert len(rigid_report["per_seed"]) == run.config.seeds
    np.testing.assert_allclose(rigid_report["per_seed"][0]["ape"], np.mean(rigid_apes), rtol=1e-4)
    assert rigid_report["distance_to_raw"]["mean"] > 0
    table = (workdir / "eval" / "metrics.md").read_text()
    assert "static mean pose" in table and "ground truth" in table and "rigid (.bvh)" in table
    assert (workdir / "eval" / "histograms.png").stat().st_size > 1000


def _written(clip, folder):
    """``clip`` written as a BVH file (as ``generate`` writes it) in ``folder``."""
    path = folder / "rigid.bvh"
    bvh.write(clip, path)
    return path


def test_warns_when_worse_than_the_static_mean_pose(trained_proposed, monkeypatch):
    workdir, _ = trained_proposed
    static = {"ape": 0.0, "mae": 0.0}
    monkeypatch.setattr(evaluate.metrics, "evaluate_static", lambda gts, pose: dict(static))
    with pytest.warns(UserWarning, match="worse than the static mean pose.*learning curve"):
        evaluate.evaluate(workdir, fgd=False, beats=False, rigid_output=False)
    static["ape"] = 1e9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate.evaluate(workdir, fgd=False, beats=False, rigid_output=False)


def test_follows_speech_report_own_swapped_and_references(trained_proposed):
    workdir, run = trained_proposed
    report = evaluate.evaluate(workdir, fgd=False, rigid_output=False)
    follows = json.loads((workdir / "eval" / "metrics.json").read_text())["follows_speech"]
    assert follows == json.loads(json.dumps(report["follows_speech"]))
    n = len(report["test_files"])
    order = follows["swapped_with"]
    assert sorted(order) == list(range(n)) and all(j != i for i, j in enumerate(order))
    for which in ("own", "swapped"):
        assert len(follows[which]["per_seed"]) == run.config.seeds
        assert set(follows[which]["mean"]) == set(metrics.FOLLOW_KEYS)
    # own speech: the same APE as the paper's table
    assert follows["own"]["mean"]["ape"] == pytest.approx(report["mean"]["ape"], rel=1e-9)
    # the swapped row, recomputed: file i is driven by file order[i]'s features, tiled or cut
    dataset = data_lib.load_dataset(run.config.data, None)
    test = dataset.splits["test"]
    feats = test.file_features()
    gts = [motion.positions_from_features(test.motion[s]) for s in test.file_slices()]
    predictor = generate.Predictor(run, [0])
    swapped = [
        predictor.positions(metrics.fit_length(feats[j][0], len(gts[i])), feats[i][1])[0]
        for i, j in enumerate(order)
    ]
    apes = [np.linalg.norm(p - g, axis=-1).mean() for p, g in zip(swapped, gts)]
    assert follows["swapped"]["per_seed"][0]["ape"] == pytest.approx(np.mean(apes), rel=1e-5)
    # a speech-ignoring reference scores the same on both; the oracle (synthetic) beats the model
    assert follows["static_mean_pose"]["own"] == follows["static_mean_pose"]["swapped"]
    oracle, model = follows["plan_oracle"]["own"], follows["own"]["mean"]
    assert oracle["ape"] < model["ape"]
    for key in ("r2_upper_body", "corr_slow", "corr_beat", "hand_speed_corr", "beat_alignment"):
        assert oracle[key] > model[key], key
        assert oracle[key] > follows["static_mean_pose"]["own"][key], key
    assert (
        follows["plan_oracle"]["own"]["corr_beat"] > follows["plan_oracle"]["swapped"]["corr_beat"]
    )
    assert -1 <= follows["loudness"]["own"]["hand_speed_corr"] <= 1
    table = (workdir / "eval" / "metrics.md").read_text()
    assert "plan oracle" in table and "loudness envelope" in table and "| swapped |" in table


def test_a_model_that_ignores_speech_scores_the_same_on_swapped_speech():
    rng = np.random.default_rng(0)
    lengths = [60, 75, 90]
    gts = [rng.normal(size=(n, 4, 3)).cumsum(axis=0) for n in lengths]
    speech = [rng.normal(size=(n, 5)) for n in lengths]
    poses = rng.normal(size=(len(lengths), 4, 3))
    # one constant pose per file, whatever speech it is given (two "seeds")
    predict = lambda features, i: np.broadcast_to(poses[i], (2, len(features), 4, 3))
    own = [predict(s, i) for i, s in enumerate(speech)]
    signals = [(rng.normal(size=n * 800), 16000) for n in lengths]
    groups = {"all": np.arange(4), "hands": np.array([2, 3]), "upper_body": np.arange(4)}
    report = evaluate.follows_speech_report(
        predict,
        speech,
        gts,
        own,
        signals,
        [metrics.audio_beats(sig, sr) for sig, sr in signals],
        poses.mean(axis=0),
        groups,
        20.0,
    )
    assert report["own"] == report["swapped"]
    assert (
        report["own"]["mean"]["corr_beat"] == 0.0
        and report["own"]["mean"]["hand_speed_corr"] == 0.0
    )
    assert "plan_oracle" not in report  # no oracles given


def test_the_follow_variant_follows_the_speech(tiny_corpus, tmp_path, no_loss_plots):
    """The demo's ``follow`` baseline (one seed, the 30-file test corpus) moves its hands with
    its own speech, not with another file's: the beat band and the hand speed both correlate
    with the truth clearly better on the file's own speech."""
    from gesture_jax import config as config_lib
    from gesture_jax import train

    config = config_lib.get_config("baseline", "follow")
    config.data.root, config.seeds = str(tiny_corpus), 1
    train.fit(config, tmp_path, progress=False)
    report = evaluate.evaluate(tmp_path, fgd=False, beats=False, rigid_output=False)
    own, swapped = (report["follows_speech"][k]["mean"] for k in ("own", "swapped"))
    # measured: beat band 0.38 vs 0.01, hand speed 0.43 vs 0.13 (all 26 MFCCs: 0.22 / 0.32)
    assert own["ape"] < report["static_mean_pose"]["ape"]
    assert own["corr_beat"] > swapped["corr_beat"] + 0.1
    assert own["hand_speed_corr"] > swapped["hand_speed_corr"] + 0.1
