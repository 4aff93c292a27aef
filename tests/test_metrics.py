"""Metrics against hand computations on tiny arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from gesture_jax import metrics
from gesture_jax.errors import DatasetError


def _track(values, joints=1, joint=0, axis=0):
    """(T, joints, 3) positions where ``joint`` moves along ``axis`` through ``values``."""
    pos = np.zeros((len(values), joints, 3))
    pos[:, joint, axis] = values
    return pos


def test_ape_mae_by_hand():
    gt = np.zeros((2, 2, 3))
    pred = np.zeros((3, 2, 3))
    pred[0, 0] = (3, 4, 0)  # error 5 at frame 0, 0 at frame 1
    pred[0, 1] = (1, 0, 0)
    pred[1, 1] = (0, 2, 0)
    pred[2] = 100.0  # extra frame: cut away
    np.testing.assert_allclose(metrics.ape_per_joint(gt, pred), [2.5, 1.5])
    assert metrics.ape(gt, pred) == pytest.approx(2.0)
    # joint 0: x (3+0)/2, y (4+0)/2, z 0 -> 3.5/3 ; joint 1: x 0.5, y 1, z 0 -> 0.5
    np.testing.assert_allclose(metrics.mae_per_joint(gt, pred), [3.5 / 3, 0.5])
    assert metrics.mae(gt, pred) == pytest.approx((3.5 / 3 + 0.5) / 2)
    g, p = metrics.align(gt, pred)
    assert g.shape == p.shape == (2, 2, 3)


def test_align_refuses_other_skeleton():
    with pytest.raises(ValueError, match="joints"):
        metrics.align(np.zeros((3, 2, 3)), np.zeros((3, 4, 3)))
    with pytest.raises(ValueError, match=r"\(T, J, 3\)"):
        metrics.ape(np.zeros((3, 6)), np.zeros((3, 6)))


def test_acceleration_and_jerk_units():
    t = np.arange(5.0)
    pos = np.zeros((5, 2, 3))  # joint 1 static
    pos[:, 0, 0] = 0.6 * t**2  # ‖Δ²x‖ = 2 along direction (0.6, 0.8, 0)
    pos[:, 0, 1] = 0.8 * t**2
    assert metrics.acceleration(pos) == pytest.approx(1.0)  # (2 + 0) / 2 joints
    assert metrics.acceleration(pos, fps=20) == pytest.approx(400.0)
    cubic = _track(t**3, joints=2)  # Δ³ = 6
    assert metrics.jerk(cubic) == pytest.approx(3.0)
    assert metrics.jerk(cubic, fps=10) == pytest.approx(3000.0)
    with pytest.raises(ValueError, match="at least 4 frames"):
        metrics.jerk(cubic[:3])


def test_speed_histogram_authors_and_genea_bins():
    pos = np.zeros((4, 2, 3))
    pos[:, 0, 0] = [0, 0.12, 0.24, 0.57]  # speeds .12 .12 .33
    pos[:, 1, 2] = [0, 2, 2.01, 2.03]  # speeds 2 (above 1: dropped) .01 .02
    hist = metrics.speed_histogram(pos)
    assert hist.shape == (20, 2)
    expected = np.zeros((20, 2), dtype=int)
    expected[2, 0] = 2  # [0.10, 0.15)
    expected[6, 0] = 1  # [0.30, 0.35)
    expected[0, 1] = 2
    np.testing.assert_array_equal(hist, expected)
    edges = metrics.histogram_edges()
    assert len(edges) == 21 and edges[0] == 0 and edges[-1] == pytest.approx(1.0)

    genea = metrics.speed_histogram(pos, fps=20)  # 2.4 2.4 6.6 | 40 .2 .4 cm/s, bins of 1 up to 59
    assert genea.shape == (59, 2)
    expected = np.zeros((59, 2), dtype=int)
    expected[2, 0], expected[6, 0], expected[0, 1], expected[40, 1] = 2, 1, 2, 1
    np.testing.assert_array_equal(genea, expected)
    assert len(metrics.histogram_edges(width=0.5, fps=30, max_value=49)) == 99


def test_acceleration_histogram():
    pos = _track([0, 0, 0.12, 0.36])  # Δ = 0 .12 .24 ; Δ² = .12 .12
    hist = metrics.acceleration_histogram(pos)
    assert hist[:, 0].sum() == 2 and hist[2, 0] == 2
    fps_hist = metrics.acceleration_histogram(pos, fps=10)  # 12 cm/s²
    assert fps_hist[12, 0] == 2


def test_hellinger_by_hand():
    assert metrics.hellinger([1, 0], [0, 1]) == pytest.approx(1.0)
    assert metrics.hellinger([2, 2], [1, 1]) == pytest.approx(0.0, abs=1e-12)
    assert metrics.hellinger([1, 1], [1, 0]) == pytest.approx(math.sqrt(1 - math.sqrt(0.5)))
    thirds = np.full(3, 1 / 3)
    assert metrics.hellinger(thirds, thirds) == 0.0  # rounding below zero is clipped, never NaN
    with pytest.raises(ValueError):
        metrics.hellinger([0, 0], [1, 0])


ZEGGS = [
    "Hips",
    "Spine",
    "Neck",
    "Head",
    "RightShoulder",
    "RightArm",
    "RightForeArm",
    "RightHand",
    "RightHandThumb1",
    "RightForeArmEnd",
    "LeftShoulder",
    "LeftArm",
    "LeftForeArm",
    "LeftHand",
    "LeftHandIndex1",
    "LeftHand_End",
    "RightUpLeg",
]


def test_joint_groups_named_skeleton():
    g = metrics.joint_groups(ZEGGS)
    np.testing.assert_array_equal(g["all"], np.arange(len(ZEGGS)))
    np.testing.assert_array_equal(g["hands"], [7, 13])
    np.testing.assert_array_equal(g["shoulders"], [4, 10])
    np.testing.assert_array_equal(g["arms"], [4, 5, 6, 7, 10, 11, 12, 13])


def test_joint_groups_fallbacks_and_overrides():
    names = [
        "pelvis",
        "l_shoulder",
        "l_elbow",
        "l_wrist",
        "r_shoulder",
        "r_elbow",
        "r_wrist",
        "l_index1",
    ]
    g = metrics.joint_groups(names)
    np.testing.assert_array_equal(g["hands"], [3, 6])
    np.testing.assert_array_equal(g["shoulders"], [1, 4])
    np.testing.assert_array_equal(g["arms"], [1, 2, 3, 4, 5, 6])
    g = metrics.joint_groups(names, patterns={"hands": r"index", "head": [r"^head$", r"pelvis"]})
    np.testing.assert_array_equal(g["hands"], [7])
    np.testing.assert_array_equal(g["head"], [0])
    assert metrics.joint_groups(["a", "b"])["hands"].size == 0


def test_evaluate_files_weights_files_equally():
    gt = [np.zeros((4, 1, 3)), np.zeros((4, 1, 3))]
    a = np.zeros((4, 1, 3))
    a[..., 0] = 1.0  # constant offset: ape 1, mae 1/3, no motion
    b = _track([0, 1, 4, 9, 100.0])  # t²; last frame cut: ape (0+1+4+9)/4, Δ² = 2, Δ³ = 0
    res = metrics.evaluate_files(gt, [a, b], fps=10)
    assert res["ape"] == pytest.approx((1 + 3.5) / 2)
    assert res["mae"] == pytest.approx((1 / 3 + 3.5 / 3) / 2)
    assert res["acceleration"] == pytest.approx(1.0)
    assert res["acceleration_fps"] == pytest.approx(100.0)
    assert res["jerk"] == pytest.approx(0.0) and res["jerk_fps"] == pytest.approx(0.0)
    assert set(res) <= set(metrics.UNITS)
    motion = metrics.evaluate_motion([b[:4], a], fps=10)
    assert motion["acceleration"] == pytest.approx(1.0)
    assert motion["acceleration_fps"] == pytest.approx(100.0)


def test_evaluate_files_errors_name_the_file():
    with pytest.raises(DatasetError, match="b.npy: file 1: .*joints"):
        metrics.evaluate_files(
            [np.zeros((5, 2, 3))] * 2,
            [np.zeros((5, 2, 3)), np.zeros((5, 3, 3))],
            names=["a.npy", "b.npy"],
        )
    with pytest.raises(DatasetError, match="2 ground-truth files but 1"):
        metrics.evaluate_files([np.zeros((5, 2, 3))] * 2, [np.zeros((5, 2, 3))])
    with pytest.raises(DatasetError):
        metrics.evaluate_files([], [])


def test_static_mean_pose_is_frame_weighted():
    train = [np.zeros((1, 1, 3)), np.full((3, 1, 3), 4.0)]
    np.testing.assert_allclose(metrics.static_mean_pose(train), [[3.0, 3.0, 3.0]])
    gt = [np.zeros((2, 1, 3)), np.zeros((5, 1, 3))]
    res = metrics.evaluate_static(gt, np.array([[3.0, 4.0, 0.0]]))
    assert res == {"ape": pytest.approx(5.0), "mae": pytest.approx(7 / 3)}


def _envelope_motion():
    """Joint 0 moves with per-frame speed 0.5 + distance to the nearest of frames 10, 30, 50."""
    speed = [0.5 + min(abs(t - k) for k in (10, 30, 50)) for t in range(70)]
    return _track(np.cumsum(speed), joints=2)


def test_aist_beats_and_score():
    pos = _envelope_motion()
    np.testing.assert_array_equal(metrics.kinematic_beats(pos, 20, order=3), [10, 30, 50])
    # motion beats 0.5, 1.5, 2.5 s; nearest audio beats at distance 0.05, 0, 0.5 s
    audio = [0.55, 1.5, 1.6, 3.0]
    score = metrics.beat_alignment(pos, audio, 20, preset="aist", sigma=0.1, order=3)
    assert score == pytest.approx((math.exp(-0.125) + 1 + math.exp(-12.5)) / 3)
    # direction "audio": over the four audio beats, distances 0.05, 0, 0.1, 0.5
    score = metrics.beat_alignment(
        pos, audio, 20, preset="aist", sigma=0.1, order=3, direction="audio"
    )
    assert score == pytest.approx((math.exp(-0.125) + 1 + math.exp(-0.5) + math.exp(-12.5)) / 4)
    frames = metrics.beat_alignment(
        pos, np.array(audio) * 20, 20, preset="aist", sigma=0.1, order=3, beats_in="frames"
    )
    assert frames == pytest.approx((math.exp(-0.125) + 1 + math.exp(-12.5)) / 3)
    # the default σ is 3 frames at 60 fps = 0.05 s: d = 0.05 s -> exp(-0.5)
    default = metrics.beat_alignment(pos, audio, 20, order=3)
    assert default == pytest.approx((math.exp(-0.5) + 1 + math.exp(-50)) / 3)
    assert metrics.beat_alignment(np.zeros((40, 2, 3)), audio, 20) == 0.0  # no motion beats


def _beat_motion():
    """Two joints whose central-difference speed is 20 − c·20·cos(2πt/20) cm/s (fps 20): minima
    at every 20th frame, 10 cm/s for joint 0 (c = .5) and 2 cm/s for joint 1 (c = .9)."""
    t = np.arange(200.0)
    w = 2 * np.pi / 20
    pos = np.zeros((200, 2, 3))
    for j, c in enumerate((0.5, 0.9)):
        pos[:, j, 0] = t - c / np.sin(w) * np.sin(w * t)
    return pos


def test_beat_preset_threshold_trim_and_mask():
    pos = _beat_motion()
    beats = metrics.kinematic_beats(
        pos, 20, 5, per_joint=True, mean_speed=20.0, threshold=0.3, trim=2.0
    )
    np.testing.assert_array_equal(beats[0], [60, 80, 100, 120, 140])  # 40 and 160 are trimmed edges
    assert beats[1].size == 0  # minima at 0.1 × mean speed: below the threshold
    # onsets at 1.0 and 9.0 s fall in the trimmed 2 s; 3.05, 5.0, 6.9 s vs motion beats 3..7 s
    onsets = [1.0, 3.05, 5.0, 6.9, 9.0]
    joint0 = (math.exp(-(0.05**2) / 0.18) + 1 + math.exp(-(0.1**2) / 0.18)) / 3
    score = metrics.beat_alignment(pos, onsets, 20, preset="beat", order=5, mean_speed=20.0)
    assert score == pytest.approx(joint0 / 2)  # joint 1 has no beats: scores 0
    masked = metrics.beat_alignment(
        pos, onsets, 20, preset="beat", order=5, mean_speed=20.0, mask=[0]
    )
    assert masked == pytest.approx(joint0)
    no_threshold = metrics.beat_alignment(
        pos, onsets, 20, preset="beat", order=5, mean_speed=20.0, threshold=-np.inf
    )
    assert no_threshold == pytest.approx(joint0)


def test_mean_joint_speed():
    pos = _track(3.0 * np.arange(6.0), joints=2)  # 3 cm/frame
    np.testing.assert_allclose(metrics.mean_joint_speed([pos, pos[:3]], fps=20), [60.0, 0.0])


def _clicks(times, sr, seconds, seed=0):
    rng = np.random.default_rng(seed)
    y = np.zeros(int(sr * seconds), dtype=np.float32)
    for t in times:
        i = int(t * sr)
        y[i : i + 160] = rng.normal(0, 0.5, 160) * np.exp(-np.arange(160) / 40)
    return y


def _near(a, b, tol):
    return np.abs(np.asarray(a)[:, None] - np.asarray(b)[None, :]).min(axis=1) <= tol


def test_audio_beats_find_clicks():
    clicks = [0.5, 1.3, 2.0, 2.9]
    onsets = metrics.audio_beats(_clicks(clicks, 16000, 3.5), 16000, preset="beat")
    assert _near(clicks, onsets, 0.05).all() and _near(onsets, clicks, 0.06).all()
    train = np.arange(0.25, 4.0, 0.5)  # 120 BPM click train at 22.05 kHz
    beats = metrics.audio_beats(_clicks(train, 22050, 4.0), 22050, preset="aist")
    assert len(beats) >= 4 and _near(beats, train, 0.05).all()


# ----------------------------------------------------------------------------- following the speech


def test_derangement_never_gives_a_file_its_own_speech():
    for n in (2, 3, 7):
        order = metrics.derangement(n)
        assert sorted(order) == list(range(n)) and not np.any(order == np.arange(n))
    with pytest.raises(DatasetError):
        metrics.derangement(1)


def test_fit_length_tiles_or_cuts():
    rows = np.arange(5)[:, None] * np.ones((1, 2))
    np.testing.assert_array_equal(metrics.fit_length(rows, 3), rows[:3])
    np.testing.assert_array_equal(metrics.fit_length(rows, 12)[:, 0], [0, 1, 2, 3, 4] * 2 + [0, 1])


def test_band_filter_separates_slow_posture_from_beats():
    fps, t = 20.0, np.arange(400) / 20.0
    slow, beat = np.sin(2 * np.pi * 0.3 * t), np.sin(2 * np.pi * 2.5 * t)
    x = (5.0 + slow + beat)[:, None]
    inner = slice(60, 340)  # away from the filter's edges
    low = metrics.band_filter(x, fps, metrics.SPEECH_BANDS["slow"])[inner, 0]
    band = metrics.band_filter(x, fps, metrics.SPEECH_BANDS["beat"])[inner, 0]
    assert (
        np.corrcoef(low, slow[inner])[0, 1] > 0.99 and np.corrcoef(band, beat[inner])[0, 1] > 0.99
    )
    assert np.std(band) == pytest.approx(np.std(beat[inner]), rel=0.1)


def _hand_motion(frames=200, seed=0):
    """(T, 2, 3) two 'hands': slow drift plus 2 Hz strokes."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames) / 20.0
    slow = np.sin(2 * np.pi * 0.2 * t + rng.uniform(0, 6, (2, 3))[..., None]).transpose(2, 0, 1)
    beats = np.sin(2 * np.pi * 2.0 * t + rng.uniform(0, 6, (2, 3))[..., None]).transpose(2, 0, 1)
    return 10.0 * slow + 2.0 * beats, beats


def test_band_correlation_and_amplitude_against_independent_cases():
    gt, beats = _hand_motion()
    corr, amp = metrics.band_correlation(gt, gt, 20.0, (1.0, 4.0))
    assert corr == pytest.approx(1.0) and amp == pytest.approx(1.0)
    # the slow part right, the beats half as large and in antiphase
    pred = gt - 3.0 * beats
    corr, amp = metrics.band_correlation(gt, pred, 20.0, (1.0, 4.0))
    assert corr == pytest.approx(-1.0, abs=0.005) and amp == pytest.approx(0.5, rel=0.02)
    corr, _ = metrics.band_correlation(gt, pred, 20.0, (None, 0.7))
    assert corr > 0.99
    still = np.broadcast_to(gt.mean(axis=0), gt.shape)
    corr, amp = metrics.band_correlation(gt, still, 20.0, (1.0, 4.0))
    assert corr == 0.0 and amp < 1e-9


def test_within_file_r2_ignores_the_mean_pose_and_scores_constants_zero():
    gt, _ = _hand_motion()
    assert metrics.within_file_r2(gt, gt + 7.0) == pytest.approx(1.0)  # an offset is not motion
    assert metrics.within_file_r2(gt, np.zeros_like(gt)) == pytest.approx(0.0)
    half = gt.mean(axis=0) + 0.5 * (gt - gt.mean(axis=0))
    assert metrics.within_file_r2(gt, half) == pytest.approx(0.75)  # 1 - 0.5²


def test_loudness_envelope_is_the_rms_of_each_frame():
    sr = 16000
    signal = np.concatenate([np.zeros(800), 0.5 * np.ones(800), np.sin(np.arange(1600))])
    env = metrics.loudness_envelope(signal, sr, 5)
    expected = [0.0, 0.5, np.sqrt(np.mean(np.sin(np.arange(800)) ** 2))]
    np.testing.assert_allclose(env[:3], expected, rtol=1e-9)
    assert env[4] == 0.0  # past the signal's end


def test_speech_following_of_the_truth_and_of_a_still_pose():
    groups = {"hands": np.array([0, 1]), "upper_body": np.array([0, 1])}
    gts = [_hand_motion(seed=s)[0] for s in range(3)]
    perfect = metrics.speech_following(gts, gts, 20.0, groups)
    for key in ("r2_upper_body", "corr_slow", "corr_beat", "amplitude_beat", "hand_speed_corr"):
        assert perfect[key] == pytest.approx(1.0), key
    assert perfect["ape"] == 0.0
    still = [np.broadcast_to(g.mean(axis=0), g.shape) for g in gts]
    zero = metrics.speech_following(gts, still, 20.0, groups)
    for key in ("r2_upper_body", "corr_slow", "corr_beat", "hand_speed_corr"):
        assert zero[key] == pytest.approx(0.0, abs=1e-12), key
    assert zero["ape"] > 0
