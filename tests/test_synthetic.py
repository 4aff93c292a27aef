"""The synthetic corpus: real formats, deterministic, speech-like audio, motion that follows it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile

from gesture_jax import bvh, kinematics, motion, synthetic
from gesture_jax.errors import ConfigError

CORPUS = dict(utterances=6, seed=0, min_seconds=6.0, max_seconds=8.0)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return synthetic.write_corpus(tmp_path_factory.mktemp("synthetic"), **CORPUS)


def _names(n):
    return [f"utt{i:03d}" for i in range(n)]


def _rms20(audio, sr):
    """RMS of non-overlapping 50 ms blocks (20 fps)."""
    hop = sr // 20
    n = len(audio) // hop
    return np.sqrt((audio[: n * hop].reshape(n, hop).astype(np.float64) ** 2).mean(axis=1))


def _hand_speed20(clip):
    """Summed speed (cm per 20 fps frame) of both hands, via FK and uniform resampling to 20 fps."""
    pos = kinematics.positions(clip)[
        :, [clip.joint_index("LeftHand"), clip.joint_index("RightHand")]
    ]
    pos = motion.resample(pos, clip.fps, 20.0)
    return np.linalg.norm(motion.velocities(pos), axis=-1).sum(axis=-1)


def _envelopes(folder, names):
    """(loudness envelope, hand speed) per utterance at 20 fps, cut to a common length."""
    pairs = []
    for name in names:
        audio, sr = soundfile.read(folder / f"{name}.wav")
        loud = np.convolve(_rms20(audio, sr), np.ones(5) / 5, mode="same")  # 0.25 s smoothing
        speed = _hand_speed20(bvh.read(folder / f"{name}.bvh"))
        n = min(len(loud), len(speed))
        pairs.append((loud[:n], speed[:n]))
    return pairs


def _pooled_r(loud, speed, lag):
    """Pearson r of per-utterance z-scored speed[t] against loudness[t + lag], pooled."""
    z = lambda x: (x - x.mean()) / x.std()
    xs, ys = [], []
    for a, v in zip(loud, speed):
        n = min(len(a), len(v))
        xs.append(z(a[lag:n]))
        ys.append(z(v[: n - lag]))
    return float(np.corrcoef(np.concatenate(xs), np.concatenate(ys))[0, 1])


def test_skeleton_is_a_paper_sized_humanoid_in_t_pose():
    clip = synthetic.skeleton()
    names = clip.joint_names
    assert len(clip.joints) == 64 and sum(j.is_end_site for j in clip.joints) == 13
    assert len(set(names)) == 64
    assert clip.joints[0].name == "Hips" and clip.joints[0].channels == synthetic.ROOT_CHANNELS
    assert all(j.channels == synthetic.JOINT_CHANNELS for j in clip.joints[1:] if not j.is_end_site)
    for name in (
        "Spine",
        "Spine1",
        "Spine2",
        "Neck",
        "Head",
        "LeftShoulder",
        "LeftArm",
        "LeftForeArm",
        "LeftHand",
        "RightHand",
        "LeftHandIndex1",
        "RightHandThumb3",
        "LeftUpLeg",
        "RightFoot",
    ):
        assert name in names
    pos = kinematics.positions(clip)[0]
    at = lambda name: pos[clip.joint_index(name)]
    assert at("Hips")[1] == pytest.approx(synthetic.HIP_HEIGHT)
    assert 160.0 < at("Head_End")[1] < 180.0
    assert 0.0 <= at("LeftFoot_End")[1] < 5.0 and 0.0 <= at("RightFoot_End")[1] < 5.0
    for side, sign in (("Left", 1.0), ("Right", -1.0)):  # T-pose: arms horizontal along ±X
        shoulder, hand = at(f"{side}Arm"), at(f"{side}Hand")
        assert hand[1] == pytest.approx(shoulder[1]) and sign * (hand[0] - shoulder[0]) > 45.0
    span = at("LeftHandMiddle3_End")[0] - at("RightHandMiddle3_End")[0]
    assert 160.0 < span < 190.0  # arm span about the body height


def test_utterance_audio_and_motion_last_the_same_time():
    for duration, fps in ((3.3, 24), (4.05, 60)):
        audio, clip = synthetic.utterance(np.random.default_rng(1), duration, fps=fps)
        assert clip.num_frames == round(duration * fps) and clip.fps == pytest.approx(fps)
        assert abs(len(audio) / 16000 - clip.num_frames / fps) <= 0.5 / 16000
        assert audio.dtype == np.float32 and np.max(np.abs(audio)) == pytest.approx(0.5)
        assert np.all(np.isfinite(clip.values))


def test_24_and_60_fps_clips_are_the_same_motion():
    audio24, clip24 = synthetic.utterance(np.random.default_rng(5), 4.0, fps=24)
    audio60, clip60 = synthetic.utterance(np.random.default_rng(5), 4.0, fps=60)
    np.testing.assert_array_equal(audio24, audio60)
    p24 = motion.resample(kinematics.positions(clip24), 24, 20)
    p60 = motion.resample(kinematics.positions(clip60), 60, 20)
    assert p24.shape == p60.shape
    assert np.abs(p24 - p60).max() < 1.0  # cm: linear-interpolation error only


def test_corpus_files_formats_durations_and_split(corpus):
    names = _names(CORPUS["utterances"])
    split = json.loads((corpus / "split.json").read_text())
    assert set(split) == {"train", "dev", "test"} and split["dev"] and split["test"]
    listed = split["train"] + split["dev"] + split["test"]
    assert sorted(listed) == names  # every name exactly once
    for i, name in enumerate(names):
        info = soundfile.info(corpus / f"{name}.wav")
        assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
        clip = bvh.read(corpus / f"{name}.bvh")
        assert len(clip.joints) == 64 and clip.num_channels == 156
        assert clip.fps == pytest.approx(24.0 if i % 2 == 0 else 60.0)
        assert info.frames / info.samplerate == pytest.approx(clip.num_frames / clip.fps, abs=1e-9)
        assert (
            CORPUS["min_seconds"] - 0.1 <= clip.num_frames / clip.fps <= CORPUS["max_seconds"] + 0.1
        )


def test_corpus_is_deterministic(corpus, tmp_path):
    kwargs = dict(CORPUS, utterances=3)
    first = synthetic.write_corpus(tmp_path / "a", **kwargs)
    again = synthetic.write_corpus(tmp_path / "b", **kwargs)
    other = synthetic.write_corpus(tmp_path / "c", **dict(kwargs, seed=1))
    files = sorted(str(p.relative_to(first)) for p in first.rglob("*") if p.is_file())
    assert files == sorted(str(p.relative_to(again)) for p in again.rglob("*") if p.is_file())
    assert len(files) == 10 and not any(name.startswith(".") for name in files)  # no temporaries
    assert sum(name.startswith("oracle/") for name in files) == 3
    for name in files:
        assert (first / name).read_bytes() == (again / name).read_bytes(), name
    for name in _names(3):  # the first pairs do not depend on how many are written
        for ext in (".wav", ".bvh"):
            assert (first / (name + ext)).read_bytes() == (corpus / (name + ext)).read_bytes()
            assert (first / (name + ext)).read_bytes() != (other / (name + ext)).read_bytes()


def test_audio_has_pauses_and_voice_within_the_f0_range(corpus):
    internal_pauses, estimates = 0, []
    for name in _names(CORPUS["utterances"]):
        audio, sr = soundfile.read(corpus / f"{name}.wav")
        rms = _rms20(audio, sr)
        quiet = rms < 0.02 * rms.max()
        assert 0.1 < quiet.mean() < 0.6  # speech most of the time, silence in between
        edges = np.flatnonzero(np.diff(quiet.astype(int)))  # run boundaries
        runs = np.split(quiet, edges + 1)
        starts = np.concatenate([[0], edges + 1])
        internal_pauses += sum(
            run.all() and len(run) >= 6 and s > 0 and s + len(run) < len(quiet)
            for run, s in zip(runs, starts)
        )
        # independent F0 estimate: autocorrelation peak in 50-500 Hz on loud 40 ms frames
        win = int(0.04 * sr)
        frames = np.lib.stride_tricks.sliding_window_view(audio, win)[:: win // 2]
        energy = np.sqrt((frames**2).mean(axis=1))
        lo, hi = sr // 500, sr // 50
        for frame in frames[energy > 0.3 * energy.max()]:
            frame = frame - frame.mean()
            ac = np.correlate(frame, frame, "full")[win - 1 :]
            lag = lo + int(np.argmax(ac[lo:hi]))
            if ac[lag] > 0.5 * ac[0]:
                estimates.append(sr / lag)
    assert internal_pauses >= CORPUS["utterances"] // 2  # pauses (>= 0.3 s) between phrases
    estimates = np.array(estimates)
    assert len(estimates) > 200
    assert np.mean((estimates >= 90.0) & (estimates <= 250.0)) > 0.95
    assert 100.0 < np.median(estimates) < 200.0


def test_motion_is_smooth_and_the_body_mostly_still(corpus):
    for name in _names(2):
        clip = bvh.read(corpus / f"{name}.bvh")
        pos = kinematics.positions(clip)
        speed = np.linalg.norm(np.diff(pos, axis=0), axis=-1) * clip.fps  # cm/s
        assert speed.max() < 500.0  # no jumps (fingertips of a fast beat reach about 3-4 m/s)
        assert (
            np.abs(np.diff(clip.values[:, 3:], axis=0)).max() * clip.fps < 720.0
        )  # deg/s, no wraps
        hands = [clip.joint_index("LeftHand"), clip.joint_index("RightHand")]
        assert np.percentile(speed[:, hands], 90) > 20.0  # but the hands do move
        for still in ("Hips", "LeftFoot_End", "RightFoot_End"):
            travel = np.ptp(pos[:, clip.joint_index(still)], axis=0)
            assert travel.max() < 5.0, still
        head = pos[:, clip.joint_index("Head_End")]
        assert 160.0 < head[:, 1].min() and head[:, 1].max() < 180.0


def test_hand_speed_follows_loudness_with_motion_leading(corpus):
    pairs = _envelopes(corpus, _names(CORPUS["utterances"]))
    loud, speed = [p[0] for p in pairs], [p[1] for p in pairs]
    lags = range(0, 13)  # motion leads by 0-0.6 s
    r = {lag: _pooled_r(loud, speed, lag) for lag in lags}
    best = max(r, key=r.get)
    n = len(pairs)
    shuffled = np.mean([_pooled_r(loud, speed[k:] + speed[:k], best) for k in range(1, n)])
    assert r[best] > 0.45, r
    assert best > 0 and r[best] > r[0]  # the motion leads the sound
    assert shuffled < 0.5 * r[best], (shuffled, r[best])


def test_write_corpus_rejects_bad_arguments_without_writing(tmp_path):
    for kwargs in (
        dict(utterances=0),
        dict(min_seconds=9.0, max_seconds=8.0),
        dict(min_seconds=1.0),
        dict(dev_fraction=0.6, test_fraction=0.5),
        dict(utterances=3, dev_fraction=0.5, test_fraction=0.4),
    ):
        with pytest.raises(ConfigError):
            synthetic.write_corpus(tmp_path / "out", **kwargs)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ConfigError):
        synthetic.utterance(np.random.default_rng(0), 1.5)


def test_plan_oracle_is_the_audible_part_of_the_same_draws():
    rng = lambda: np.random.default_rng(7)
    audio, clip = synthetic.utterance(rng(), 6.0)
    audio2, clip2, oracle = synthetic.utterance_with_oracle(rng(), 6.0)
    np.testing.assert_array_equal(audio, audio2)  # the oracle changes nothing of the utterance
    np.testing.assert_array_equal(clip.values, clip2.values)
    assert oracle.joint_names == clip.joint_names and oracle.values.shape == clip.values.shape
    legs = [clip.joint_index(n) for n in ("LeftLeg", "RightFoot")]
    oracle_pos, pos = kinematics.positions(oracle), kinematics.positions(clip)
    # the noise and the root drift are gone: legs (driven by nothing audible) are still
    assert np.ptp(oracle_pos[:, legs], axis=0).max() < 1e-9 < np.ptp(pos[:, legs], axis=0).min()
    # the gesture (arm lift, beats) is kept: the hands move, close to the full motion
    hands = [clip.joint_index(n) for n in ("LeftHand", "RightHand")]
    assert np.ptp(oracle_pos[:, hands], axis=0).max() > 10.0
    speed = lambda p: np.linalg.norm(np.diff(p[:, hands], axis=0), axis=-1).sum(axis=1)
    assert np.corrcoef(speed(oracle_pos), speed(pos))[0, 1] > 0.6


def test_corpus_writes_each_oracle_beside_its_pair(corpus):
    for i, name in enumerate(_names(CORPUS["utterances"])):
        path = synthetic.oracle_path(corpus / f"{name}.bvh")
        assert path == corpus / "oracle" / f"{name}.bvh"
        oracle, clip = bvh.read(path), bvh.read(corpus / f"{name}.bvh")
        assert oracle.num_frames == clip.num_frames and oracle.fps == clip.fps
        rng = np.random.default_rng(np.random.SeedSequence(CORPUS["seed"], spawn_key=(0, i)))
        rng.uniform(CORPUS["min_seconds"], CORPUS["max_seconds"])  # write_corpus's duration draw
        expected = synthetic.utterance_with_oracle(rng, clip.num_frames / clip.fps, fps=clip.fps)[2]
        np.testing.assert_allclose(oracle.values, expected.values, atol=1e-4)  # BVH text precision
