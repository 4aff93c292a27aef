"""Streaming generation: incremental features equal offline ones, pushed poses equal offline
poses."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
from helpers import assert_within

from gesture_jax import audio, generate, incremental_features, streaming, synthetic
from gesture_jax.errors import AudioError

SR = 16000


@pytest.fixture(scope="module")
def speech() -> np.ndarray:
    signal, _ = synthetic.utterance(np.random.default_rng(5), 6.0, sr=SR)
    return signal[: int(3.5 * SR)]


def _stream(obj, signal: np.ndarray, chunk: int) -> list[np.ndarray]:
    return [obj.push(signal[i : i + chunk]) for i in range(0, len(signal), chunk)] + [obj.flush()]


@pytest.mark.parametrize(
    "sr, chunk_s", [(16000, 0.01), (16000, 1.0), (16000, 10.0), (44100, 0.3), (22050, 0.7)]
)
def test_incremental_mfcc_and_spectrogram_are_exact(speech, sr, chunk_s):
    signal = speech[: int(2.1 * SR)]
    if sr != SR:  # 44.1 kHz and 22.05 kHz have frame grids that only realign every 2.2 s / 22.1 s
        signal = np.clip(scipy.signal.resample_poly(signal, sr // 50, SR // 50), -1, 1).astype(
            np.float32
        )
    inc = incremental_features.IncrementalFeatures("mfcc_spectro", sr)
    parts = _stream(inc, signal, max(1, int(chunk_s * sr)))
    np.testing.assert_array_equal(np.concatenate(parts), audio.features(signal, sr, "mfcc_spectro"))
    assert inc.num_samples == 0 and inc.num_frames == 0  # flush reset the stream


def test_incremental_features_keep_the_runs_mfcc_coefficients(speech):
    signal = speech[: int(2.1 * SR)]
    inc = incremental_features.IncrementalFeatures("mfcc_spectro", SR, mfcc_coefficients=8)
    got = np.concatenate(_stream(inc, signal, SR // 10))
    assert got.shape[1] == inc.dim == 8 + 64
    np.testing.assert_array_equal(
        got, audio.features(signal, SR, "mfcc_spectro", mfcc_coefficients=8)
    )


def test_features_become_final_only_with_their_samples(speech):
    assert incremental_features.IncrementalFeatures("mfcc_spectro", SR).exact
    assert not incremental_features.IncrementalFeatures("mfcc_pros", SR).exact
    inc = incremental_features.IncrementalFeatures("mfcc", SR)
    assert len(inc.push(speech[:799])) == 0  # not even one 50 ms block yet
    got = len(inc.push(speech[799:SR]))
    assert got == 19  # frame 19 waits for the 20 ms window of its last 10 ms frame
    assert inc.lookahead_s == pytest.approx(0.01)
    assert len(inc.flush()) == 1


def _prosody_difference(signal: np.ndarray, chunk: int) -> np.ndarray:
    inc = incremental_features.IncrementalFeatures("pros", SR)
    return np.abs(np.concatenate(_stream(inc, signal, chunk)) - audio.features(signal, SR, "pros"))


def test_incremental_prosody_is_close_on_synthetic_speech(speech):
    d = _prosody_difference(speech, 1600)
    assert d[:, 0].max() < 0.01 and d[:, 1].max() < 1e-3  # intensity: measured 1.5e-3, 1e-4
    assert d[:, 2].mean() < 0.02 and d[:, 3].mean() < 1e-3  # pitch: measured 0.005, 1e-4 (6 s)


def test_incremental_prosody_bound_on_real_speech(real_data):
    signal, sr = audio.read_audio(real_data / "067_Speech_2_x_1_0.wav")
    assert sr == SR
    d = _prosody_difference(signal[: 10 * SR], 1600)
    assert d[:, 0].max() < 0.01  # intensity: measured 7e-4 (Praat frame phase only)
    assert d[:, 2].mean() < 0.08  # pitch voicing / path decisions differ: measured 0.036


@pytest.fixture(scope="module")
def offline(trained_proposed, speech):
    """The generator, its offline positions and the bound on any streamed run's difference from
    them (float32 rounding of differently batched network calls, on any CPU)."""
    gen = generate.Generator(trained_proposed[1], seed_index=1)
    return gen, gen(speech, SR), streaming.offline_difference_bound(gen, speech, SR)


@pytest.mark.parametrize("chunk", [160, SR, 10**7])  # 10 ms, 1 s, everything at once
def test_streamed_poses_equal_offline(offline, speech, chunk, monkeypatch):
    gen, expected, bound = offline
    if chunk > SR:  # one push of 70 frames: run the network on several bounded batches
        monkeypatch.setattr(streaming, "MAX_BATCH", streaming.MIN_BATCH)
    stream = streaming.StreamingGenerator(gen, SR)
    stream.warmup(max_frames=min(chunk, len(speech)) // 800)  # frames per push
    compiled = (
        streaming.project_frames._cache_size(),
        streaming.outputs_from_projections._cache_size(),
    )
    parts = [stream.push(speech[i : i + chunk]) for i in range(0, len(speech), chunk)]
    # every push runs on the programs warmup compiled (the one big push in 8-frame batches)
    assert (
        streaming.project_frames._cache_size(),
        streaming.outputs_from_projections._cache_size(),
    ) == compiled
    parts.append(stream.flush())
    got = np.concatenate(parts)
    assert got.dtype == np.float32
    assert_within(got, expected, bound)
    # the last context + 1 frames wait for flush (the MFCC frame of the last block looks 10 ms
    # ahead)
    assert sum(len(p) for p in parts[:-1]) == len(expected) - stream.context - 1
    stats = stream.stats()
    assert stats["pushes"] == len(parts) - 1 and stats["max_ms"] > 0
    assert stats["latency_s"] == pytest.approx(stream.context / 20 + 0.01)


def test_streams_pushed_together_equal_offline(offline, speech):
    """push_streams: three streams of one generator, 100 ms pushes, ending at different ticks
    (each flushed by a None chunk, the others going on), their networks run together: each
    stream gives its own offline poses, on the programs warmup compiled."""
    gen = offline[0]
    signals = [speech, speech[: int(2.0 * SR)][::-1].copy(), speech[SR : int(2.2 * SR)]]
    streams = [streaming.StreamingGenerator(gen, SR) for _ in signals]
    streams[0].warmup(max_frames=streams[0].future + 2, streams=len(streams))  # flush: future + 1
    compiled = streaming.outputs_from_projections._cache_size()
    got = [[] for _ in signals]
    ends = [len(s) // 1600 + 1 for s in signals]  # the tick of each flush
    for tick in range(max(ends) + 1):
        live = [k for k, end in enumerate(ends) if tick <= end]
        chunks = [
            None if tick == ends[k] else signals[k][tick * 1600 : (tick + 1) * 1600] for k in live
        ]
        for k, out in zip(live, streaming.push_streams([streams[k] for k in live], chunks)):
            got[k].append(out)
    assert streaming.outputs_from_projections._cache_size() == compiled
    for signal, parts, stream in zip(signals, got, streams):
        expected = gen(signal, SR)
        assert_within(
            np.concatenate(parts), expected, streaming.offline_difference_bound(gen, signal, SR)
        )
        assert stream.num_frames == 0  # flushed: a new utterance
    other = streaming.StreamingGenerator(generate.Generator(offline[0].run, 0), SR)
    with pytest.raises(ValueError, match="one generator"):
        streaming.push_streams([streams[0], other], [signals[0][:1600]] * 2)
    with pytest.raises(ValueError, match="twice"):
        streaming.push_streams([streams[0]] * 2, [signals[0][:1600]] * 2)
    clipping = np.full(1600, 2.0, np.float32)
    with pytest.raises(AudioError, match="audio chunk"):
        streaming.push_streams(streams[:2], [signals[0][:1600], clipping])
    assert streams[0].features.num_samples == 0  # refused as a whole: nothing was pushed


def test_pose_frames_wait_for_their_future_context(offline, speech):
    gen, _, bound = offline
    stream = streaming.StreamingGenerator(gen, SR)
    c = stream.context
    assert len(stream.push(speech[: c * 800])) == 0  # c frames of audio: the first pose needs c + 1
    early = stream.push(speech[c * 800 : 2 * SR])
    assert len(early) == 39 - c  # 39 final feature frames after 2 s, minus the future context
    first = np.concatenate([stream.push(speech[2 * SR :]), stream.flush()])
    again = np.concatenate(_stream(stream, speech, 4000))  # flush started a fresh utterance
    assert_within(again, np.concatenate([early, first]), bound)  # both streamed: both within it


def test_short_utterance_and_bad_chunks(offline, trained_proposed):
    gen = offline[0]
    stream = streaming.StreamingGenerator(gen, SR)
    short = (0.2 * np.sin(np.arange(int(0.1 * SR)) / 7.0)).astype(np.float32)
    got = np.concatenate(_stream(stream, short, 100))
    assert got.shape == (2, 64, 3)
    assert_within(got, gen(short, SR), streaming.offline_difference_bound(gen, short, SR))
    assert stream.flush().shape == (0, 64, 3)  # nothing pushed
    with pytest.raises(AudioError, match="audio chunk"):
        stream.push(np.zeros(160, np.int16))
    with pytest.raises(AudioError, match="sample rate"):
        streaming.StreamingGenerator(gen, 2000)
    with pytest.raises(ValueError, match="seed index 9"):
        streaming.StreamingGenerator(trained_proposed[1], SR, seed_index=9)


# ----------------------------------------------------------------------------- level-relative

GAINS_DB = (-30.0, -20.0, -10.0, 0.0)


@pytest.mark.parametrize("chunk_s", [0.01, 0.37, 10.0])
def test_incremental_level_relative_mfccs_are_exact(speech, chunk_s):
    inc = incremental_features.IncrementalFeatures(
        "mfcc", SR, mfcc_coefficients=4, level_relative=True
    )
    parts = _stream(inc, speech, max(1, int(chunk_s * SR)))
    expected = audio.features(speech, SR, "mfcc", mfcc_coefficients=4, level_relative=True)
    np.testing.assert_array_equal(np.concatenate(parts), expected)  # the level carried over
    again = np.concatenate(_stream(inc, speech, SR // 2))  # flush reset the level too
    np.testing.assert_array_equal(again, expected)
    with pytest.raises(ValueError, match="MFCCs only"):
        incremental_features.IncrementalFeatures("mfcc_spectro", SR, level_relative=True)


@pytest.fixture(scope="module")
def level_relative_generator(trained_proposed):
    """The tiny trained run read with level-relative features (its network is a function of any
    26 features; what is checked is that the gain never reaches it)."""
    import copy
    import dataclasses

    run = trained_proposed[1]
    config = copy.deepcopy(run.config)
    with config.unlocked():
        config.data.level_relative = True
    return generate.Generator(dataclasses.replace(run, config=config), seed_index=1)


def test_gestures_are_the_same_at_every_gain_offline_and_streamed(
    level_relative_generator, trained_proposed, speech
):
    gen = level_relative_generator
    x = (speech / np.abs(speech).max()).astype(np.float32)
    expected = gen(x, SR)
    absolute = generate.Generator(trained_proposed[1], seed_index=1)  # the same network, paper c0
    quiet = (x * 10 ** (GAINS_DB[0] / 20)).astype(np.float32)
    assert np.abs(absolute(quiet, SR) - absolute(x, SR)).max() > 0.01  # the gain reaches it there
    for db in GAINS_DB:
        y = (x * 10 ** (db / 20)).astype(np.float32)
        offline = gen(y, SR)
        stream = streaming.StreamingGenerator(gen, SR)
        streamed = np.concatenate(_stream(stream, y, 1600))
        # every gain = full scale: the features differ by a few float32 ulps (test_audio), which
        # the network carries to the positions (their first-order effect, in the bound); streamed
        # = offline at this gain: the features are bit for bit the same, only the network's
        # rounding differs (a bound at least as tight)
        moved = np.abs(gen.features(y, SR)[0] - gen.features(x, SR)[0])
        bound = streaming.offline_difference_bound(gen, y, SR, input_bound=moved)
        assert_within(streamed, offline, bound)
        assert_within(offline, expected, bound)


# ----------------------------------------------------------------------------- sampled runs


@pytest.fixture(scope="module")
def sampled_offline(sampled_run, speech):
    """Offline samples of the tiny sampled run (seed index 1): sample seeds 0 and 3, and seed 3
    with one Euler step."""
    run = sampled_run[1]
    return {
        (s, steps): generate.Generator(run, 1, sample_seed=s, steps=steps)(speech, SR)
        for s, steps in ((0, None), (3, None), (3, 1))
    }


@pytest.mark.parametrize(
    "seed, steps, chunk, source",
    [
        (0, None, 160, "generator"),  # 10 ms pushes
        (0, None, 5557, "run"),  # odd-sized pushes, the seed given to the stream
        (3, None, 800, "override"),  # a seed-0 generator, the stream's own seed
        (3, None, 10**7, "run"),  # everything at once
        (3, 1, 1234, "override"),
    ],
)
def test_streamed_samples_are_offline_samples_bit_for_bit(
    sampled_run, sampled_offline, speech, seed, steps, chunk, source
):
    """Every push returns whole chunks, as soon as their last frame's window is complete; all
    of them and flush are the offline sample exactly (the same calls at the same shapes), on
    programs that warmup compiled."""
    run = sampled_run[1]
    if source == "generator":
        gen = generate.Generator(run, 1, sample_seed=seed, steps=steps)
        stream = streaming.StreamingGenerator(gen, SR)
    elif source == "run":
        stream = streaming.StreamingGenerator(run, SR, 1, sample_seed=seed, steps=steps)
    else:
        gen = generate.Generator(run, 1)
        stream = streaming.StreamingGenerator(gen, SR, sample_seed=seed, steps=steps)
    programs = (streaming.chunk_encodings, streaming.sample_chunk, streaming.decode_codes)
    stream.warmup(max_frames=8)
    compiled = [f._cache_size() for f in programs]
    parts = _stream(stream, speech, chunk)
    np.testing.assert_array_equal(np.concatenate(parts), sampled_offline[seed, steps])
    if chunk <= 5557:  # pushes of at most 8 frames ran on the programs warmup compiled
        assert [f._cache_size() for f in programs] == compiled
    chunk_frames, future = run.config.sampling.chunk, stream.future
    pushed = np.minimum(np.arange(1, len(parts)) * chunk, len(speech))
    final = np.maximum(pushed - 160, 0) // 800  # feature frames (the MFCCs' 10 ms look-ahead)
    done = np.cumsum([len(p) for p in parts[:-1]])
    np.testing.assert_array_equal(
        done, np.maximum(final - future, 0) // chunk_frames * chunk_frames
    )
    assert stream.latency_s == pytest.approx((future + chunk_frames - 1) / 20 + 0.01)


def test_sample_seeds_give_different_streams(sampled_offline):
    a, b = sampled_offline[0, None], sampled_offline[3, None]
    moved = np.abs(a - b).max(axis=(1, 2))  # cm per frame; the same seed: the same (above)
    assert np.mean(moved > 0) > 0.9 and np.abs(a - b).mean() > 0.1


def test_deterministic_runs_refuse_sample_seeds(offline, trained_proposed):
    """(Not in one test with the sampled run's: each trained fixture has its own xdist group.)"""
    for kwargs in ({"sample_seed": 0}, {"steps": 2}):
        with pytest.raises(ValueError, match="deterministic"):
            streaming.StreamingGenerator(offline[0], SR, **kwargs)
        with pytest.raises(ValueError, match="deterministic"):
            streaming.StreamingGenerator(trained_proposed[1], SR, **kwargs)
