"""Resampling, velocities, the interleaved feature layout and normalization statistics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gesture_jax import bvh, kinematics, motion


def _smooth(t):
    """A known smooth signal, (T, 2, 3)."""
    base = np.stack([np.sin(2.1 * t), np.cos(0.7 * t) * 3, t**2 / 10], axis=-1)
    return np.stack([base, -2 * base + 1], axis=1)


@pytest.mark.parametrize("fps_in", [24.0, 30.0, 60.0, 100.0, 120.0])
def test_uniform_resampling_matches_np_interp(fps_in):
    n_in = int(fps_in * 3.3) + 1
    t_in = np.arange(n_in) / fps_in
    x = _smooth(t_in)
    out = motion.resample(x, fps_in, 20.0)
    last = (n_in - 1) / fps_in
    n_out = int(np.floor(last * 20.0 + 1e-9)) + 1
    assert out.shape == (n_out, 2, 3) and out.dtype == np.float64
    t_out = np.arange(n_out) / 20.0
    assert t_out[-1] <= last + 1e-12 and t_out[-1] + 0.05 > last
    expected = np.stack(
        [np.interp(t_out, t_in, x[:, j, k]) for j in range(2) for k in range(3)], axis=-1
    )
    np.testing.assert_allclose(out.reshape(n_out, 6), expected, atol=1e-12)
    # and close to the function itself: linear interpolation error <= h²/8 · max|f''| (= 2 · 2.1²)
    np.testing.assert_allclose(out, _smooth(t_out), atol=(1 / fps_in) ** 2 / 8 * 9.0 + 1e-12)


def test_uniform_resampling_2d_and_edge_cases():
    x = np.arange(31, dtype=np.float32)[:, None] * np.array([[1.0, -1.0]], dtype=np.float32)
    out = motion.resample(x, 30.0, 20.0)  # 1 s of 30 fps -> 21 frames at 20 fps
    assert out.shape == (21, 2) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, 0], np.arange(21) * 1.5, atol=1e-5)
    np.testing.assert_array_equal(motion.resample(x, 20.0, 20.0), x)
    assert motion.resample(x[:1], 30.0).shape == (1, 2)
    assert motion.resample(x[:0], 30.0).shape == (0, 2)
    with pytest.raises(ValueError, match="fps_in must be positive"):
        motion.resample(x, 0.0)
    with pytest.raises(ValueError, match="unknown resampling method"):
        motion.resample(x, 30.0, method="cubic")


def test_legacy_frame_deletion():
    x = np.arange(48)
    kept = motion.resample(x, 24.0, method="delete")
    assert len(kept) == 40 and 5 not in kept and 11 not in kept and 47 not in kept
    np.testing.assert_array_equal(kept[:6], [0, 1, 2, 3, 4, 6])
    assert len(motion.resample(np.arange(50), 24.0, method="delete")) == 50 - 50 // 6
    hundred = motion.resample(np.arange(101), 100.0, method="delete")
    np.testing.assert_array_equal(hundred, np.arange(0, 101, 5))
    np.testing.assert_array_equal(motion.resample(x, 20.0, method="delete"), x)
    assert (
        len(motion.resample(np.arange(48), 1 / 0.041667, method="delete")) == 40
    )  # rounded frame time
    with pytest.raises(ValueError, match="deletion supports only 20, 24 or 100 fps"):
        motion.resample(x, 30.0, method="delete")
    with pytest.raises(ValueError, match="deletion supports only"):
        motion.resample(x, 24.0, 10.0, method="delete")


def test_velocity_and_feature_layout():
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(5, 4, 3))
    vel = motion.velocities(pos)
    np.testing.assert_array_equal(vel[0], 0.0)
    np.testing.assert_allclose(vel[3], pos[3] - pos[2])
    feat = motion.to_features(pos)
    assert feat.shape == (5, 24)
    for j in range(4):
        np.testing.assert_array_equal(feat[:, 6 * j : 6 * j + 3], pos[:, j])
        np.testing.assert_array_equal(feat[:, 6 * j + 3 : 6 * j + 6], vel[:, j])
    np.testing.assert_array_equal(motion.positions_from_features(feat), pos)
    batched = np.stack([feat, feat * 2])
    np.testing.assert_array_equal(motion.positions_from_features(batched)[1], pos * 2)
    with pytest.raises(ValueError, match="multiple of 6"):
        motion.positions_from_features(np.zeros((3, 10)))
    with pytest.raises(ValueError, match=r"\(T, J, 3\)"):
        motion.to_features(np.zeros((3, 12)))


def test_norm_stats():
    y = np.array([[1.0, -4.0, 0.0], [3.0, 2.0, 0.0]])
    stats = motion.NormStats.fit(y)
    np.testing.assert_array_equal(stats.mean, [2.0, -1.0, 0.0])
    np.testing.assert_array_equal(stats.max_abs, [3.0, 4.0, 0.0])  # before centring (not [1, 3, 0])
    norm = stats.normalize(y)
    np.testing.assert_allclose(norm, [[-1 / 3, -3 / 4, 0.0], [1 / 3, 3 / 4, 0.0]], rtol=1e-7)
    np.testing.assert_allclose(stats.denormalize(norm), y, atol=1e-12)
    y32 = y.astype(np.float32)
    assert stats.normalize(y32).dtype == np.float32 and stats.denormalize(y32).dtype == np.float32
    restored = motion.NormStats.from_dict(json.loads(json.dumps(stats.to_dict())))
    np.testing.assert_array_equal(restored.mean, stats.mean)
    np.testing.assert_array_equal(restored.max_abs, stats.max_abs)
    with pytest.raises(ValueError):
        motion.NormStats.fit(np.zeros((0, 3)))


def test_clip_features_real_file(real_data):
    clip = bvh.read(real_data / "cmu_example.bvh")  # 75 frames at 120 fps -> 13 frames at 20 fps
    feat = motion.clip_features(clip)
    nodes = len(clip.joints)
    assert feat.shape == (13, nodes * 6) and feat.dtype == np.float32
    pos = kinematics.positions(clip, root_translation=False)
    t_out = np.arange(13) / 20.0
    t_in = np.arange(clip.num_frames) / clip.fps
    wrist = clip.joint_index("LeftHand")
    expected = np.stack([np.interp(t_out, t_in, pos[:, wrist, k]) for k in range(3)], axis=-1)
    np.testing.assert_allclose(feat[:, 6 * wrist : 6 * wrist + 3], expected, rtol=1e-6, atol=1e-4)
    np.testing.assert_allclose(
        feat[:, 6 * wrist + 3 : 6 * wrist + 6],
        np.diff(expected, axis=0, prepend=expected[:1]),
        atol=1e-4,
    )
    np.testing.assert_array_equal(feat[:, :3], 0.0)  # root fixed at its OFFSET (0, 0, 0)
