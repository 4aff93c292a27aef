"""The synthetic corpus: real formats, deterministic, speech-like audio, motion that follows it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile

from gesture_jax import bvh, kinematics, motion, synthetic, synthetic_speech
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
    # 3 pairs, 3 oracles, split.json and the recipe, and no temporaries
    assert len(files) == 11 and not any(name.startswith(".") for name in files)
    assert synthetic.RECIPE in files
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
        estimates += _f0_estimates(audio, sr, fmin=50, voicing=0.5)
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


# ----------------------------------------------------------------------------- the wide corpus

WIDE = dict(utterances=8, seed=4, min_seconds=4.0, max_seconds=6.0, voices="wide")


@pytest.fixture(scope="module")
def wide_corpus(tmp_path_factory):
    return synthetic.write_corpus(tmp_path_factory.mktemp("wide"), **WIDE)


def _f0_estimates(audio, sr, fmin, voicing):
    """Autocorrelation F0s (fmin-500 Hz) of the loud 40 ms frames whose peak reaches ``voicing``
    of the zero-lag value (independent of the code)."""
    win = int(0.04 * sr)
    frames = np.lib.stride_tricks.sliding_window_view(audio, win)[:: win // 2]
    energy = np.sqrt((frames**2).mean(axis=1))
    lo, hi = sr // 500, int(sr // fmin)
    out = []
    for frame in frames[energy > 0.3 * energy.max()]:
        frame = frame - frame.mean()
        ac = np.correlate(frame, frame, "full")[win - 1 :]
        lag = lo + int(np.argmax(ac[lo:hi]))
        if ac[lag] > voicing * ac[0]:
            out.append(sr / lag)
    return out


def _median_f0(audio, sr):
    """Median F0 (60-500 Hz) of the loud, voiced frames."""
    return float(np.median(_f0_estimates(audio, sr, fmin=60, voicing=0.3)))


def test_wide_corpus_has_many_voices_and_levels_in_the_same_formats(wide_corpus, tmp_path):
    peaks, f0s = [], []
    for i, name in enumerate(_names(WIDE["utterances"])):
        info = soundfile.info(wide_corpus / f"{name}.wav")
        assert (info.samplerate, info.channels, info.subtype) == (16000, 1, "PCM_16")
        clip = bvh.read(wide_corpus / f"{name}.bvh")
        assert len(clip.joints) == 64
        assert info.frames / 16000 == pytest.approx(clip.num_frames / clip.fps)
        assert synthetic.oracle_path(wide_corpus / f"{name}.bvh").is_file()
        audio, sr = soundfile.read(wide_corpus / f"{name}.wav")
        peaks.append(20 * np.log10(np.abs(audio).max()))
        f0s.append(_median_f0(audio, sr))
        # the voice is the utterance's first draws
        rng = np.random.default_rng(np.random.SeedSequence(WIDE["seed"], spawn_key=(0, i)))
        rng.uniform(WIDE["min_seconds"], WIDE["max_seconds"])  # write_corpus's duration draw
        assert peaks[-1] == pytest.approx(synthetic_speech.draw_voice(rng).peak_db, abs=0.05)
    lo, hi = synthetic.WIDE_PEAK_DB
    assert all(lo - 0.05 <= p <= hi + 0.01 for p in peaks) and np.ptp(peaks) > 8.0
    assert max(f0s) > 1.5 * min(f0s)  # speakers from low to high voices
    again = synthetic.write_corpus(tmp_path / "again", **dict(WIDE, utterances=2))
    for name in _names(2):  # deterministic from the seed, and its first pairs as ever
        for ext in (".wav", ".bvh"):
            assert (again / (name + ext)).read_bytes() == (wide_corpus / (name + ext)).read_bytes()
    with pytest.raises(ConfigError, match="voices"):
        synthetic.write_corpus(tmp_path / "bad", utterances=2, voices="many")
    assert not (tmp_path / "bad").exists()


def test_wide_hand_speed_still_follows_loudness(wide_corpus):
    pairs = _envelopes(wide_corpus, _names(WIDE["utterances"]))
    loud, speed = [p[0] for p in pairs], [p[1] for p in pairs]
    r = max(_pooled_r(loud, speed, lag) for lag in range(0, 13))
    n = len(pairs)
    shuffled = np.mean([_pooled_r(loud, speed[k:] + speed[:k], 6) for k in range(1, n)])
    assert r > 0.35 and shuffled < 0.5 * r, (r, shuffled)


def _voice(**changes):
    base = dict(
        f0_base=120.0,
        formant_scale=1.0,
        breathiness=0.0,
        jitter=0.0,
        shimmer=0.0,
        rate_scale=1.0,
        filler_rate=0.0,
        pause_median=0.45,
        snr_db=np.inf,
        noise_colour="white",
        rt60=0.0,
        band="full",
        peak_db=-6.0,
    )
    return synthetic.Voice(**{**base, **changes})


def test_fillers_pauses_and_rate_in_the_plan():
    plain = synthetic_speech.draw_plan(np.random.default_rng(1), 20.0, _voice())
    hesitant = synthetic_speech.draw_plan(np.random.default_rng(1), 20.0, _voice(filler_rate=1.0))
    fast = synthetic_speech.draw_plan(np.random.default_rng(1), 20.0, _voice(rate_scale=1.3))
    schwa = np.all(np.isclose(hesitant.formants, [500.0, 1500.0, 2500.0]), axis=1)
    assert not np.all(np.isclose(plain.formants, [500.0, 1500.0, 2500.0]), axis=1).any()
    # a filler opens every phrase longer than 1 s: weak, unstressed, unaccented, voiced
    long_phrases = np.sum(np.diff(hesitant.phrases, axis=1) > 1.0)
    assert schwa.sum() == long_phrases > 0
    assert not hesitant.stressed[schwa].any() and not hesitant.accent[schwa].any()
    assert np.all(hesitant.voice_on[schwa] == hesitant.syllables[schwa, 0])
    syllable_rate = lambda p: len(p.syllables) / np.sum(np.diff(p.phrases, axis=1))
    assert syllable_rate(fast) > 1.1 * syllable_rate(plain)
    pauses = plain.phrases[1:, 0] - plain.phrases[:-1, 1]
    assert np.all((pauses >= 0.15) & (pauses <= 2.5))


def test_channel_noise_band_and_level():
    rng = np.random.default_rng(2)
    plan = synthetic_speech.draw_plan(rng, 6.0, _voice())
    clean = synthetic_speech.render_audio(
        np.random.default_rng(3), plan, 6 * 16000, 16000, _voice()
    )
    assert 20 * np.log10(np.abs(clean).max()) == pytest.approx(-6.0, abs=1e-3)
    noisy = synthetic_speech.render_audio(
        np.random.default_rng(3), plan, 6 * 16000, 16000, _voice(snr_db=10.0)
    )
    # the same draws up to the noise: fit the clean speech's scale, what is left is the noise
    k = float(np.dot(noisy, clean) / np.dot(clean, clean))
    inside = np.zeros(len(clean), bool)
    for s, e in np.round(plan.phrases * 16000).astype(int):
        inside[s:e] = True
    snr = 10 * np.log10(np.mean((k * clean[inside]) ** 2) / np.mean((noisy - k * clean) ** 2))
    assert snr == pytest.approx(10.0, abs=0.5)
    phone = synthetic_speech.render_audio(
        np.random.default_rng(3), plan, 6 * 16000, 16000, _voice(band="telephone")
    )
    power = lambda x, f: np.abs(np.fft.rfft(x)) ** 2
    f = np.fft.rfftfreq(len(clean), 1 / 16000)
    outside = (f < 200) | (f > 4500)
    share = lambda x: power(x, f)[outside].sum() / power(x, f).sum()
    assert share(phone) < 0.02 < share(clean)
