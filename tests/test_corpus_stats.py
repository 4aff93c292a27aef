"""experiments/corpus_stats.py against values computed by hand on tiny inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import load_experiment

from gesture_jax import synthetic


@pytest.fixture(scope="module")
def cs():
    return load_experiment("corpus_stats")


def test_hand_speed_is_cm_per_second(cs):
    pos = np.zeros((5, 3, 3))
    pos[:, 1, 0] = np.arange(5) * 1.0  # hand 1: 1 cm/frame along x
    pos[:, 2, 1] = np.arange(5) * 3.0  # hand 2: 3 cm/frame along y
    np.testing.assert_allclose(cs.hand_speed(pos, np.array([1, 2])), [40.0] * 4)  # (20 + 60) / 2


def test_pca_dims_from_known_variances(cs):
    # Four zero-mean, mutually orthogonal samples: variances 100, 10, 1 → shares 0.901, 0.991, 1.
    signs = np.array([[1, 1, 1], [-1, 1, -1], [1, -1, -1], [-1, -1, 1]], dtype=float)
    samples = signs * np.sqrt([100.0, 10.0, 1.0])
    assert cs.pca_dims(samples) == [1, 2, 2]
    assert cs.pca_dims(samples, (0.995,)) == [3]


def test_loudness_of_a_sine_is_its_rms_in_db(cs):
    sr = 16000
    t = np.arange(sr) / sr
    level = cs.loudness(0.5 * np.sin(2 * np.pi * 200 * t), sr, 20)
    np.testing.assert_allclose(level, 20 * np.log10(0.5 / np.sqrt(2)), atol=1e-3)
    assert cs.loudness(np.zeros(10), sr, 3).shape == (3,)  # padded with silence


def test_lagged_correlation_finds_the_shift(cs):
    x = np.random.default_rng(0).normal(size=200)
    y = np.concatenate([np.zeros(3), x[:-3]])  # y[t] = x[t - 3]: motion 3 frames after sound
    r = cs.lagged_correlation([x], [y], 5)
    assert r[3] == pytest.approx(1.0)
    assert max(r, key=lambda k: abs(r[k])) == 3
    assert abs(r[0]) < 0.3


def test_command_on_a_tiny_corpus(cs, tmp_path, capsys):
    root = synthetic.write_corpus(tmp_path / "c", utterances=2, min_seconds=2.0, max_seconds=2.0)
    assert cs.main([str(root), "--json", str(tmp_path / "s.json")]) == 0
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["files"] == 2 and s["minutes"] == pytest.approx(4 / 60, abs=0.01)
    assert sum(s["hand_speed_histogram"]["percent"]) == pytest.approx(100)
    assert s["hand_joints"] == ["LeftHand", "RightHand"]
    assert "mean hand speed" in capsys.readouterr().out
    assert cs.main([str(tmp_path / "missing")]) == 2
    assert capsys.readouterr().err.startswith("error: ")
