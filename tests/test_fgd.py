"""Fréchet distance by hand, windows, raw FGD and the learned FGD extractor."""

from __future__ import annotations

import json
import math

import jax
import numpy as np
import pytest

from gesture_jax import fgd
from gesture_jax.errors import BvhError, DatasetError, WorkdirError


def test_frechet_1d_gaussians():
    # N(1, 2²) vs N(3, 3²): (1 − 3)² + (2 − 3)² = 5
    assert fgd.frechet_distance(1.0, 4.0, 3.0, 9.0) == pytest.approx(5.0)
    assert fgd.frechet_distance([0.5], [[1.0]], [0.5], [[1.0]]) == pytest.approx(0.0, abs=1e-12)


def test_frechet_diagonal_closed_form():
    mu1, sd1 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 2.0, 3.0])
    mu2, sd2 = np.array([1.0, 1.0, 0.0]), np.array([2.0, 2.0, 1.0])
    # Σ(σ1 − σ2)² = 1 + 0 + 4 ; ‖μ1 − μ2‖² = 1 + 0 + 4
    d = fgd.frechet_distance(mu1, np.diag(sd1**2), mu2, np.diag(sd2**2))
    assert d == pytest.approx(10.0)


def test_frechet_full_and_singular_covariances():
    # Σ1 = [[2, 1], [1, 2]] (eigenvalues 3, 1), Σ2 = I: Tr = 4 + 2 − 2(√3 + 1)
    s1 = np.array([[2.0, 1.0], [1.0, 2.0]])
    expected = 4 - 2 * math.sqrt(3)
    assert fgd.frechet_distance([0, 0], s1, [0, 0], np.eye(2)) == pytest.approx(expected)
    rank1 = np.ones((2, 2))  # singular: (Σ Σ)^½ = Σ, distance 0
    assert fgd.frechet_distance([0, 0], rank1, [0, 0], rank1) == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError):
        fgd.frechet_distance([0, 0], np.eye(2), [0], np.eye(1))


def test_windows_layout():
    t = np.arange(10.0)
    pos = np.stack([t, 10 * t, 100 * t], axis=-1)[:, None, :]  # (10, 1, 3)
    w = fgd.windows(pos, n=4)  # stride 2: starts 0, 2, 4, 6
    assert w.shape == (4, 4, 3)
    np.testing.assert_array_equal(w[1, 0], [2, 20, 200])
    np.testing.assert_array_equal(w[3, 3], [9, 90, 900])
    assert fgd.windows(np.zeros((10, 2, 3)), n=3, stride=4).shape == (2, 3, 6)  # starts 0, 4
    assert fgd.windows(pos, n=12).shape == (0, 12, 3)


def _motion(seed, frames=120, joints=4):
    """Smooth synthetic motion (cm): per-coordinate sinusoids of random phase and frequency."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / 20.0
    freq = rng.uniform(0.3, 2.0, (1, joints, 3))
    phase = rng.uniform(0, 2 * np.pi, (1, joints, 3))
    return 10 * np.sin(2 * np.pi * freq * t + phase)


def _noisy(seqs, std, seed=0):
    rng = np.random.default_rng(seed)
    return [x + rng.normal(0, std, x.shape) for x in seqs]


def test_raw_fgd_zero_for_same_and_grows_with_noise():
    gt = [_motion(s, frames=60, joints=2) for s in range(3)]
    # covariance traces are ~10³ cm²; sqrtm of the singular 36-D covariance leaves rounding
    assert fgd.raw_fgd(gt, gt, n=6) == pytest.approx(0.0, abs=1e-3)
    small, large = fgd.raw_fgd(gt, _noisy(gt, 0.2), n=6), fgd.raw_fgd(gt, _noisy(gt, 2.0), n=6)
    assert 0 < small < large
    with pytest.raises(DatasetError, match="at least 2 windows"):
        fgd.raw_fgd(gt, [gt[0][:7]], n=6)
    with pytest.raises(BvhError):
        fgd.raw_fgd(gt, [np.zeros((60, 3, 3))], n=6)


@pytest.fixture(scope="module")
def extractor():
    train = [_motion(s) for s in range(3)]
    return fgd.train_extractor(train, jax.random.key(0), steps=40, n=16, batch_size=32)


def test_extractor_training_loss_decreases(extractor):
    assert extractor.losses.shape == (40,)
    assert extractor.losses[-5:].mean() < extractor.losses[:5].mean()
    assert extractor.n == 16 and extractor.stride == 8


def test_extractor_fgd_zero_for_same_and_grows_with_noise(extractor):
    test = [_motion(s) for s in (10, 11)]
    feats = extractor.features(test)
    assert feats.shape == (2 * ((120 - 16) // 8 + 1), 32)
    assert extractor.fgd(test, test) == pytest.approx(0.0, abs=1e-4)
    small, large = extractor.fgd(test, _noisy(test, 0.5)), extractor.fgd(test, _noisy(test, 5.0))
    assert 0 < small < large
    with pytest.raises(BvhError, match="joints"):
        extractor.features([np.zeros((40, 5, 3))])


def test_extractor_save_load_round_trip(extractor, tmp_path):
    extractor.save(tmp_path)
    meta = json.loads((tmp_path / fgd.JSON_NAME).read_text())
    assert meta["window"] == 16 and meta["joints"] == 4 and meta["features"] == 32
    loaded = fgd.FGDExtractor.load(tmp_path)
    test = [_motion(12)]
    np.testing.assert_array_equal(loaded.features(test), extractor.features(test))
    np.testing.assert_array_equal(loaded.losses, extractor.losses)
    np.testing.assert_array_equal(loaded.std, extractor.std)

    with np.load(tmp_path / fgd.NPZ_NAME, allow_pickle=False) as data:  # no pickled objects
        assert all(data[k].dtype != object for k in data.files)
    (tmp_path / fgd.NPZ_NAME).write_bytes(b"not an npz")
    with pytest.raises(WorkdirError, match="checksum"):
        fgd.FGDExtractor.load(tmp_path)
    with pytest.raises(WorkdirError, match="no FGD extractor"):
        fgd.FGDExtractor.load(tmp_path / "missing")


def test_sample_space_frechet_distance_equals_covariance_route():
    """Fewer samples than dimensions: the exact sample-space formula matches sqrtm on Σ₁Σ₂."""
    from gesture_jax.fgd import frechet_distance, frechet_distance_of_samples

    rng = np.random.default_rng(0)
    a = rng.normal(size=(12, 20))
    b = 0.5 + 1.5 * rng.normal(size=(9, 20))
    want = frechet_distance(a.mean(0), np.cov(a, rowvar=False), b.mean(0), np.cov(b, rowvar=False))
    np.testing.assert_allclose(frechet_distance_of_samples(a, b), want, rtol=1e-6)
    # and with more samples than dimensions both routes are the covariance one
    a, b = rng.normal(size=(50, 4)), rng.normal(size=(60, 4)) + 1.0
    want = frechet_distance(a.mean(0), np.cov(a, rowvar=False), b.mean(0), np.cov(b, rowvar=False))
    np.testing.assert_allclose(frechet_distance_of_samples(a, b), want, rtol=1e-9)
