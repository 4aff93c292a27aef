"""experiments/feature_probe.py: the ridge probe of each speech feature set."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import load_experiment, smoke_config

from gesture_jax import data as data_lib
from gesture_jax import metrics, motion
from gesture_jax.workdir import Workdir


@pytest.fixture(scope="module")
def probe():
    return load_experiment("feature_probe")


def test_file_windows_are_the_training_windows_flattened(probe):
    speech = np.arange(7 * 3, dtype=np.float32).reshape(7, 3)
    silence = np.full(3, -1.0, np.float32)
    ws = data_lib.build_windowed_set(
        ["a"], [{"speech": speech, "silence": silence, "motion": np.zeros((7, 6))}], 2, 1
    )
    windows = probe.file_windows(speech, silence, 2, 1)
    assert windows.shape == (7, 4 * 3)
    for i, start in enumerate(ws.starts):
        np.testing.assert_array_equal(windows[i], ws.padded[start : start + ws.width].ravel())


def test_ridge_recovers_a_linear_map_and_shrinks_with_the_penalty(probe):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6)) * [1, 2, 3, 4, 5, 6] + 10
    w = rng.normal(size=(6, 2))
    y = x @ w + 0.01 * rng.normal(size=(400, 2))
    ridge = probe.Ridge(x, y)
    x_new = rng.normal(size=(50, 6)) * 3 + 10
    np.testing.assert_allclose(ridge.predict(x_new, ridge.weights(1e-8)), x_new @ w, atol=0.05)
    flat = ridge.predict(x_new, ridge.weights(1e6))  # infinite penalty: the training mean
    np.testing.assert_allclose(flat, np.broadcast_to(y.mean(axis=0), flat.shape), atol=0.05)


def _windowed(rng, files: int, signal: bool) -> data_lib.WindowedSet:
    """Files whose motion (one joint's x) is the speech's first column one frame earlier, or
    independent noise."""
    items = []
    for _ in range(files):
        speech = rng.normal(size=(40, 2)).astype(np.float32)
        x = np.roll(speech[:, 0], 1) if signal else rng.normal(size=40)
        pose = np.zeros((40, 6), np.float32)
        pose[:, 0] = x
        items.append({"speech": speech, "silence": np.zeros(2, np.float32), "motion": pose})
    return data_lib.build_windowed_set([str(i) for i in range(files)], items, 2, 2)


@pytest.mark.parametrize("signal", [True, False])
def test_the_dev_files_choose_the_penalty(probe, signal):
    rng = np.random.default_rng(1)
    train, dev = _windowed(rng, 8, signal), _windowed(rng, 3, signal)
    _, _, penalty = probe.fit_probe(train, dev)
    if signal:  # exact: the least penalty fits best
        assert penalty == probe.PENALTIES.min()
    else:  # nothing to fit: shrink to the mean
        assert penalty >= 1.0


def test_probe_of_a_synthetic_corpus_follows_its_speech(probe, tiny_corpus, tmp_path):
    work = Workdir(tmp_path / "run")
    work.save_config(smoke_config(tiny_corpus, **{"data.features": "pros"}))
    results = tmp_path / "results"
    assert probe.main(["--runs", str(work.root), "--results", str(results)]) == 0
    rows = json.loads((results / "feature_probe.json").read_text())["rows"]
    assert [r["label"] for r in rows] == ["Prosodic", *probe.PROSODY_PARTS]
    dataset = data_lib.load_dataset(work.load_config().data, work.cache)
    train, test = dataset.splits["train"], dataset.splits["test"]
    mean_pose = motion.positions_from_features(train.motion).mean(axis=0)
    gts = [motion.positions_from_features(test.motion[s]) for s in test.file_slices()]
    static = metrics.evaluate_static(gts, mean_pose)["ape"]
    full = rows[0]["probe"]
    assert (full["window_frames"], full["window_dims"]) == (test.width, 4 * test.width)
    assert full["own"]["ape"] < static
    assert full["own"]["r2_upper_body"] > full["swapped"]["r2_upper_body"] + 0.1
    assert rows[0]["network"] is None  # the run was never evaluated
    lines = (results / "feature_probe.md").read_text().splitlines()
    table = [line for line in lines if "|" in line]
    assert table[0].count("|") == table[1].count("|") == table[2].count("|")  # head, rule, row
    assert table[2].startswith(f"| Prosodic | {test.width} × 4 | ")


def test_feature_labels_name_the_mfccs_kept(probe):
    config = smoke_config(Path("unused"), **{"data.features": "mfcc_pros"})
    assert probe.feature_label(config.data) == "MFCC + Pros."
    config.data.mfcc_coefficients = 4
    assert probe.feature_label(config.data) == "MFCC + Pros. (MFCC c0–c3)"
    config.data.features = "mfcc"
    assert probe.feature_label(config.data) == "MFCC c0–c3"


def test_network_columns_come_from_the_runs_evaluation(probe, tmp_path):
    work = Workdir(tmp_path / "run")
    follows = {w: {"mean": {"ape": i + 1.0}} for i, w in enumerate(("own", "swapped"))}
    work.eval.mkdir(parents=True)
    (work.eval / "metrics.json").write_text(json.dumps({"follows_speech": follows}))
    assert probe.network_row(work) == {"own": {"ape": 1.0}, "swapped": {"ape": 2.0}}


def test_an_index_names_its_proposed_runs(probe, tmp_path):
    index = tmp_path / "table1_runs.json"
    runs = [{"workdir": "a", "model": "proposed"}, {"workdir": "b", "model": "baseline"}]
    index.write_text(json.dumps(runs))
    assert probe.indexed_runs(index) == ["a"]
    index.write_text("{}")
    with pytest.raises(probe.UsageError, match="not an experiment's runs index"):
        probe.indexed_runs(index)


def test_a_folder_without_a_run_is_a_one_line_error(probe, tmp_path, capsys):
    missing = tmp_path / "none"
    argv = ["--runs", str(missing), "--results", str(tmp_path / "out")]
    assert probe.common.main_wrapper(probe.main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {missing}: does not exist") and "\n" not in err
    assert not (tmp_path / "out").exists()
