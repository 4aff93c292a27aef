"""Audio loading and speech features, checked against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile
from scipy.signal import resample_poly

from gesture_jax import audio, numba_cache
from gesture_jax.errors import AudioError

EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def speech16(real_data) -> np.ndarray:
    """10 s of the real recording (from 5 s on) as the int16 samples scipy.io.wavfile would give."""
    ints, sr = soundfile.read(
        real_data / "067_Speech_2_x_1_0.wav", dtype="int16", start=5 * 16000, frames=10 * 16000
    )
    assert sr == 16000
    return ints


def as_44k(ints16: np.ndarray) -> np.ndarray:
    """Resample to 44.1 kHz and quantise to int16, as a real 44.1 kHz WAV would store it."""
    y = resample_poly(ints16 / 32768.0, 441, 160)
    return np.clip(np.round(y * 32768), -32768, 32767).astype(np.int16)


def harmonic_tone(f0: float, sr: int, seconds: float, amplitude: float = 0.3) -> np.ndarray:
    t = np.arange(int(sr * seconds)) / sr
    tone = sum(amplitude / k * np.sin(2 * np.pi * k * f0 * t) for k in range(1, 6))
    return tone.astype(np.float32)


# ---------------------------------------------------------------- MFCC


def psf_mfcc_20fps(ints: np.ndarray, sr: int, **kwargs) -> np.ndarray:
    """The authors' call of python_speech_features 0.6 itself, then means of 5."""
    psf = pytest.importorskip("python_speech_features")
    raw = psf.mfcc(ints, samplerate=sr, winlen=0.02, winstep=0.01, numcep=26, **kwargs)
    n = len(raw) // 5
    return raw[: 5 * n].reshape(n, 5, 26).mean(axis=1)


@pytest.mark.parametrize("sr", [16000, 44100])
def test_faithful_mfcc_matches_python_speech_features(speech16, sr):
    ints = speech16 if sr == 16000 else as_44k(speech16)
    ours = audio.mfcc(ints / 32768.0, sr)
    ref = psf_mfcc_20fps(ints, sr)
    assert ours.dtype == np.float32 and ours.shape == (audio.n_frames(len(ints), sr), 26)
    # psf stops one frame short when n is a multiple of 50 ms; ours pads that one frame
    assert len(ref) in (len(ours), len(ours) - 1)
    np.testing.assert_allclose(ours[: len(ref)], ref, rtol=0, atol=1e-3)


def test_corrected_mfcc_uses_whole_frame_at_44k(speech16):
    ints = as_44k(speech16[: 3 * 16000])
    corrected = audio.mfcc(ints / 32768.0, 44100, faithful=False)
    faithful = audio.mfcc(ints / 32768.0, 44100, faithful=True)
    from scipy.signal import get_window

    # psf itself with an FFT covering the 882-sample frame and a Hann window
    ref = psf_mfcc_20fps(ints, 44100, nfft=1024, winfunc=lambda n: get_window("hann", n))
    np.testing.assert_allclose(corrected[: len(ref)], ref, rtol=0, atol=1e-3)
    assert np.abs(corrected - faithful).mean() > 1.0


def test_mfcc_c0_is_int16_scale_log_energy():
    """c0 = ln(sum |rfft(frame)|^2 / 512) of int16-scale samples: independent for a DC-free tone."""
    sr = 16000
    x = harmonic_tone(200, sr, 0.5)
    y = x.astype(np.float64) * 32768
    y = np.append(y[0], y[1:] - 0.97 * y[:-1])
    frames = [y[160 * j : 160 * j + 320] for j in range(10, 15)]  # 10 ms frames of 20 fps block 2
    c0 = np.mean([np.log(np.sum(np.abs(np.fft.rfft(f, 512)) ** 2) / 512) for f in frames])
    assert c0 > 15  # [-1, 1] samples would give about 20.8 less
    assert audio.mfcc(x, sr)[2, 0] == pytest.approx(c0, abs=1e-4)


# ---------------------------------------------------------------- spectrogram


def reference_spectrogram(x: np.ndarray, sr: int) -> np.ndarray:
    """Numpy STFT (reflect-centred, periodic Hann, power 2) + librosa's mel filters, means of 10."""
    librosa = numba_cache.librosa()  # never librosa's own cache, which xdist workers would race on
    hop, n_fft = sr // 200, 2048
    y = np.pad(x.astype(np.float64), n_fft // 2, mode="reflect")
    n_stft = 1 + (len(y) - n_fft) // hop
    idx = hop * np.arange(n_stft)[:, None] + np.arange(n_fft)[None, :]
    window = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(n_fft) / n_fft)
    power = np.abs(np.fft.rfft(y[idx] * window, axis=1)) ** 2
    mel = (
        power
        @ librosa.filters.mel(sr=sr, n_fft=n_fft, n_mels=64, fmin=20, fmax=min(8000, sr / 2)).T
    )
    t = len(x) * 20 // sr
    return np.log(mel[: 10 * t].reshape(t, 10, 64).mean(axis=1) + 1e-10)


@pytest.mark.parametrize("sr", [16000, 8000])
def test_spectrogram_matches_numpy_reference(speech16, sr):
    x = speech16[: 3 * 16000] / 32768.0
    if sr != 16000:
        x = np.clip(resample_poly(x, sr, 16000), -1, 1)
    ours = audio.spectrogram(x, sr)
    ref = reference_spectrogram(x, sr)
    assert ours.dtype == np.float32 and ours.shape == ref.shape == (audio.n_frames(len(x), sr), 64)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-4)


# ---------------------------------------------------------------- prosody


@pytest.mark.parametrize("f0", [150.0, 200.0])
def test_prosody_of_harmonic_tone(f0):
    sr = 16000
    x = harmonic_tone(f0, sr, 1.0)
    contour = audio.prosody_contour(x, sr)
    assert contour.shape == (200, 2)
    voiced = contour[:, 1] > 0
    assert voiced[10:-10].all()
    np.testing.assert_allclose(contour[voiced, 1], np.log(f0 + 1) - 4, atol=2e-3)
    # intensity: Praat dB re (2e-5 Pa)^2 of a steady tone = its RMS level
    level_db = 10 * np.log10(np.mean(x.astype(np.float64) ** 2) / 4e-10)
    np.testing.assert_allclose(contour[10:-10, 0], np.log(level_db) - 3, atol=1e-3)
    feats = audio.prosody(x, sr)
    assert feats.shape == (20, 4)
    np.testing.assert_allclose(feats[2:-2, 2], np.log(f0 + 1) - 4, atol=2e-3)
    np.testing.assert_allclose(feats[2:-2, [1, 3]], 0, atol=1e-4)  # steady tone: flat contours


def test_prosody_of_silence_is_zero():
    feats = audio.prosody(np.zeros(16000, np.float32), 16000)
    assert feats.shape == (20, 4) and np.isfinite(feats).all()
    assert not feats.any()


def test_prosody_derivatives_and_block_means(speech16):
    x = speech16[: 3 * 16000] / 32768.0
    contour = audio.prosody_contour(x, 16000)
    assert contour.shape == (len(x) * 200 // 16000, 2)
    assert 0.2 < np.mean(contour[:, 1] > 0) < 0.9  # speech: partly voiced
    d = np.vstack([[0, 0], np.diff(contour, axis=0) / 5])
    five_ms = np.column_stack([contour[:, 0], d[:, 0], contour[:, 1], d[:, 1]])
    expected = five_ms.reshape(-1, 10, 4).mean(axis=1)
    np.testing.assert_allclose(audio.prosody(x, 16000), expected, rtol=0, atol=1e-6)


# ---------------------------------------------------------------- frame contract


@pytest.mark.parametrize("sr", [16000, 22050, 44100])
@pytest.mark.parametrize("extra", [0, 1, 399, -1])
def test_every_kind_gives_floor_20n_over_sr_frames(sr, extra):
    n = int(0.3 * sr) + extra  # 0.3 s is a whole number of 50 ms blocks at these rates
    x = np.random.default_rng(0).uniform(-0.1, 0.1, n).astype(np.float32)
    t = 20 * n // sr
    assert audio.n_frames(n, sr) == t
    for kind, dim in audio.FEATURE_DIMS.items():
        assert audio.features(x, sr, kind).shape == (t, dim), kind


def test_short_signal_gives_no_frames():
    x = np.full(700, 0.1, np.float32)  # < 50 ms at 16 kHz
    assert audio.features(x, 16000, "mfcc_spectro_pros").shape == (0, 94)


def test_no_drift_at_rates_with_fractional_steps():
    """At 22.05 kHz psf's 10 ms step rounds to 221 samples and the 5 ms hop to 110 (both 0.23 %
    off); features still stay on the 50 ms grid: a burst at 29.0-29.5 s lands in frames 580-589."""
    sr = 22050
    x = np.zeros(30 * sr, np.float32)
    burst = slice(29 * sr, int(29.5 * sr))
    x[burst] = np.random.default_rng(1).uniform(-0.1, 0.1, burst.stop - burst.start)
    loudness = {
        "mfcc": audio.mfcc(x, sr)[:, 0],
        "spectro": audio.spectrogram(x, sr).mean(axis=1),
        "pros": audio.prosody(x, sr)[:, 0],
    }
    for name, v in loudness.items():
        w = np.clip(v - v[:500].mean(), 0, None)
        centre = np.sum(w * np.arange(len(w))) / np.sum(w)
        assert abs(centre - 584.5) < 0.4, (name, centre)  # drift would put it ~1.3 frames off


def test_to_frame_rate_block_means_and_drops_tail():
    frames = np.arange(23 * 3, dtype=np.float64).reshape(23, 3)
    out = audio.to_frame_rate(frames, 5)
    assert out.shape == (4, 3)
    np.testing.assert_array_equal(out[1], frames[5:10].mean(axis=0))
    np.testing.assert_array_equal(out[3], frames[15:20].mean(axis=0))


# ---------------------------------------------------------------- combinations and silence


def test_features_concatenate_components_in_name_order(speech16):
    x = speech16[: 2 * 16000] / 32768.0
    parts = {
        "mfcc": audio.mfcc(x, 16000),
        "spectro": audio.spectrogram(x, 16000),
        "pros": audio.prosody(x, 16000),
    }
    for kind, dim in audio.FEATURE_DIMS.items():
        got = audio.features(x, 16000, kind)
        assert got.dtype == np.float32 and got.shape == (40, dim)
        np.testing.assert_array_equal(got, np.hstack([parts[p] for p in kind.split("_")]))


@pytest.mark.parametrize("kind", ["mfcc", "mfcc_pros", "mfcc_spectro_pros"])
def test_fewer_mfcc_coefficients_drop_the_last_ones(speech16, kind):
    x = speech16[: 2 * 16000] / 32768.0
    full, silence = audio.features(x, 16000, kind), audio.silence(kind, 16000)
    keep = np.r_[0:8, 26 : full.shape[1]]  # c0 … c7, then the other components unchanged
    got = audio.features(x, 16000, kind, mfcc_coefficients=8)
    assert got.shape == (40, audio.feature_dim(kind, 8)) == (40, full.shape[1] - 18)
    np.testing.assert_array_equal(got, full[:, keep])
    np.testing.assert_array_equal(audio.silence(kind, 16000, mfcc_coefficients=8), silence[keep])
    assert audio.feature_dim("spectro_pros", 8) == audio.FEATURE_DIMS["spectro_pros"]


@pytest.mark.parametrize("count", [0, 27])
def test_mfcc_coefficients_outside_1_to_26_are_refused(count):
    with pytest.raises(ValueError, match=f"MFCC coefficients must be 1 … 26, got {count}"):
        audio.mfcc(np.zeros(16000, np.float32), 16000, coefficients=count)


def test_unknown_kind_lists_valid_kinds():
    with pytest.raises(ValueError, match="mfcc_spectro_pros"):
        audio.features(np.zeros(16000, np.float32), 16000, "mel")


@pytest.mark.parametrize("faithful", [True, False])
def test_silence_vector(faithful):
    v = audio.silence("mfcc_spectro_pros", 16000, faithful_mfcc=faithful)
    assert v.shape == (94,) and v.dtype == np.float32
    expected = np.concatenate(
        [[np.log(EPS)], np.zeros(25), np.full(64, np.log(1e-10)), np.zeros(4)]
    )
    np.testing.assert_allclose(v, expected, atol=1e-5)
    np.testing.assert_allclose(audio.silence("spectro_pros", 8000), expected[26:], atol=1e-5)


# ---------------------------------------------------------------- augmentation


def test_white_noise_is_sox_style_mix():
    rng = np.random.default_rng(0)
    x = np.linspace(-0.5, 0.5, 200_000, dtype=np.float32)
    noisy = audio.add_white_noise(x, rng)
    noise = noisy - 0.5 * x  # sox -m halves both inputs
    assert noisy.dtype == np.float32 and noisy.shape == x.shape
    assert np.abs(noise).max() <= 0.005 + 1e-7
    assert np.std(noise) == pytest.approx(0.005 / np.sqrt(3), rel=0.02)  # uniform on [-v, v]
    plain = audio.add_white_noise(x, np.random.default_rng(0), mix_gain=1.0)
    np.testing.assert_allclose(plain, x + 2 * noise, atol=1e-6)  # same draws, unscaled
    assert audio.add_white_noise(np.ones(100, np.float32), rng, volume=0.5, mix_gain=1.0).max() <= 1


# ---------------------------------------------------------------- loading


@pytest.mark.parametrize(
    "fmt,subtype,tol",
    [
        ("WAV", "PCM_16", 2**-15),
        ("WAV", "PCM_24", 2**-23),
        ("WAV", "PCM_32", 2**-30),
        ("WAV", "FLOAT", 0),
        ("FLAC", "PCM_16", 2**-15),
    ],
)
def test_load_formats(tmp_path, fmt, subtype, tol):
    x = harmonic_tone(180, 16000, 0.5)
    path = tmp_path / f"a.{fmt.lower()}"
    soundfile.write(path, x, 16000, format=fmt, subtype=subtype)
    y, sr = audio.read_audio(path)
    assert sr == 16000 and y.dtype == np.float32 and y.shape == x.shape
    np.testing.assert_allclose(y, x, rtol=0, atol=tol + 1e-7)


def test_load_mp3(tmp_path):
    x = harmonic_tone(180, 16000, 1.0)
    path = tmp_path / "a.mp3"
    soundfile.write(path, x, 16000, format="MP3")
    y, sr = audio.read_audio(path)
    assert sr == 16000 and y.ndim == 1 and abs(len(y) - len(x)) < 2000
    rms = lambda v: np.sqrt(np.mean(np.square(v, dtype=np.float64)))  # noqa: E731
    assert rms(y) == pytest.approx(rms(x), rel=0.1)


@pytest.mark.parametrize("channels", [2, 6])
def test_load_mixes_channels_to_mono(tmp_path, channels):
    rng = np.random.default_rng(0)
    x = (np.round(rng.uniform(-0.5, 0.5, (4000, channels)) * 32768) / 32768).astype(np.float32)
    path = tmp_path / "multi.wav"
    soundfile.write(path, x, 16000, subtype="PCM_16")
    y, _ = audio.read_audio(path)
    np.testing.assert_allclose(y, x.astype(np.float64).mean(axis=1), rtol=0, atol=1e-7)


def test_load_clips_float_overs(tmp_path):
    path = tmp_path / "loud.wav"
    soundfile.write(path, np.array([0.5, 1.5, -2.0, 0.25], np.float32), 16000, subtype="FLOAT")
    np.testing.assert_array_equal(audio.read_audio(path)[0], [0.5, 1.0, -1.0, 0.25])


@pytest.mark.parametrize("sr", [8000, 96000])
def test_unusual_rates(tmp_path, sr):
    path = tmp_path / "rate.wav"
    soundfile.write(path, harmonic_tone(150, sr, 0.6), sr, subtype="PCM_16")
    y, got = audio.read_audio(path)
    assert got == sr
    for kind in ("mfcc", "spectro", "pros"):
        f = audio.features(y, sr, kind, faithful_mfcc=False)
        assert f.shape == (12, audio.FEATURE_DIMS[kind]) and np.isfinite(f).all()
    assert np.median(audio.prosody(y, sr)[2:-2, 2]) == pytest.approx(np.log(151) - 4, abs=0.01)


def test_truncated_wav_reads_what_is_there(tmp_path):
    path = tmp_path / "cut.wav"
    soundfile.write(path, np.full(16000, 0.25, np.float32), 16000, subtype="PCM_16")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    y, _ = audio.read_audio(path)
    assert 7000 < len(y) < 8000 and np.all(y == 0.25)


def _wav_bytes(tmp_path, samples, subtype="PCM_16") -> bytes:
    tmp = tmp_path / "src.wav"
    soundfile.write(tmp, samples, 16000, subtype=subtype)
    return tmp.read_bytes()


@pytest.mark.parametrize(
    "case,message",
    [
        ("missing", "no such file"),
        ("directory", "directory"),
        ("text", "not a readable audio file"),
        ("header_only", "no audio samples"),
        ("no_data_chunk", "not a readable audio file"),
        ("empty", "no audio samples"),
        ("nan", "non-finite"),
        ("inf", "non-finite"),
    ],
)
def test_bad_files_raise_audio_error_naming_the_file(tmp_path, case, message):
    path = tmp_path / f"bad_{case}.wav"
    if case == "directory":
        path.mkdir()
    elif case == "text":
        path.write_text("this is not audio\n" * 20)
    elif case == "header_only":
        path.write_bytes(_wav_bytes(tmp_path, np.zeros(100, np.float32))[:44])
    elif case == "no_data_chunk":
        path.write_bytes(_wav_bytes(tmp_path, np.zeros(100, np.float32))[:30])
    elif case == "empty":
        soundfile.write(path, np.zeros(0, np.float32), 16000)
    elif case in ("nan", "inf"):
        bad = np.full(100, 0.1, np.float32)
        bad[50] = np.nan if case == "nan" else np.inf
        path.write_bytes(_wav_bytes(tmp_path, bad, subtype="FLOAT"))
    with pytest.raises(AudioError, match=message) as info:
        audio.read_audio(path)
    assert str(path) in str(info.value) and info.value.path == str(path)


@pytest.mark.parametrize(
    "signal,sr,message",
    [
        (np.zeros((100, 2), np.float32), 16000, "1-D"),
        (np.zeros(100, np.int16), 16000, "int16"),
        (np.zeros(0, np.float32), 16000, "no audio samples"),
        (np.array([0.0, np.nan], np.float32), 16000, "non-finite"),
        (np.array([0.0, 3000.0], np.float32), 16000, "above 1"),
        (np.zeros(100, np.float32), 16000.5, "sample rate"),
        (np.zeros(100, np.float32), 2000, "sample rate"),
    ],
)
def test_check_signal_refuses_bad_arrays(signal, sr, message):
    with pytest.raises(AudioError, match=message) as info:
        audio.check_signal(signal, sr, name="speech.npy")
    assert str(info.value).startswith("speech.npy: ")
    with pytest.raises(AudioError, match=message):
        audio.features(signal, sr, "mfcc")


# ---------------------------------------------------------------- level-relative MFCCs

GAINS_DB = (-30.0, -20.0, -10.0, 0.0)


@pytest.fixture(scope="module")
def utterance_at_full_scale() -> np.ndarray:
    from gesture_jax import synthetic

    x, _ = synthetic.utterance(np.random.default_rng(5), 4.0, sr=16000)
    return (x / np.abs(x).max()).astype(np.float32)


def test_level_relative_mfccs_are_the_same_at_every_gain(utterance_at_full_scale):
    x = utterance_at_full_scale
    ref = audio.features(x, 16000, "mfcc", mfcc_coefficients=4, level_relative=True)
    absolute = audio.features(x, 16000, "mfcc", mfcc_coefficients=4)
    # The only difference between the gains is float32's rounding of x·g: at most 2^-24 of each
    # sample, so at most 2^-23 of each frame energy, far under one float32 ulp of log energies of
    # magnitude > 1. The rest is rounding to float32 after float64 arithmetic: c1… once (½ ulp
    # each side), c0 - level twice (c0 itself, then the difference). 4 ulps of each column's
    # largest value bound all of it.
    tol = 4 * np.spacing(np.abs(ref).max(axis=0))
    for db in GAINS_DB:
        g = 10 ** (db / 20)
        y = (x * g).astype(np.float32)
        got = audio.features(y, 16000, "mfcc", mfcc_coefficients=4, level_relative=True)
        assert np.all(np.abs(got - ref) <= tol), db
        # while the absolute c0 moves by the energy's 2 ln g (the gain the feature removes)
        shifted = audio.features(y, 16000, "mfcc", mfcc_coefficients=4)[:, 0] - absolute[:, 0]
        np.testing.assert_allclose(shifted, 2 * np.log(g), atol=1e-4)
    c0 = ref[:, 0]  # the loudest frames at the level, the pauses far under it
    assert c0.max() == 0 and c0.min() >= -audio.LEVEL_FLOOR and np.mean(c0 < -6) >= 0.1


def test_running_level_is_a_causal_decaying_peak_of_log_energies():
    rng = np.random.default_rng(0)
    e = rng.normal(15.0, 4.0, 300)
    level, state = audio.running_level(e)
    step = audio.LEVEL_DECAY / audio.FPS
    for t in (0, 1, 57, 299):  # the closed form: the loudest frame so far, less its decay since
        assert level[t] == pytest.approx(np.max(e[: t + 1] - step * (t - np.arange(t + 1))))
    shifted, _ = audio.running_level(e + 3.5)  # a gain is a shift of the log energies
    np.testing.assert_allclose(shifted, level + 3.5, rtol=0, atol=1e-12)
    changed, _ = audio.running_level(np.concatenate([e[:100], e[100:] + 9.0]))
    np.testing.assert_array_equal(changed[:100], level[:100])  # causal
    first, mid = audio.running_level(e[:123])
    rest, end = audio.running_level(e[123:], mid)  # continued: bit for bit the whole sequence
    np.testing.assert_array_equal(np.concatenate([first, rest]), level)
    assert end == state


def test_level_relative_silence_and_refusals():
    for sr in (16000, 44100):
        vector = audio.silence("mfcc", sr, mfcc_coefficients=4, level_relative=True)
        np.testing.assert_array_equal(vector, [-audio.LEVEL_FLOOR, 0, 0, 0])
    # digital silence inside speech reads as the silence vector's c0
    tone = harmonic_tone(150.0, 16000, 1.0)
    x = np.concatenate([tone, np.zeros(16000, np.float32), tone])
    c0 = audio.features(x, 16000, "mfcc", level_relative=True)[:, 0]
    assert np.all(c0[22:38] == -audio.LEVEL_FLOOR) and c0[:18].max() > -1
    with pytest.raises(ValueError, match="MFCCs only, not feature kind 'mfcc_pros'"):
        audio.features(x, 16000, "mfcc_pros", level_relative=True)
