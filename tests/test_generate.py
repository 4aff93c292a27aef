"""generate_files on a trained run: frame counts, file formats, BVH fidelity, smoothing, errors."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile

from gesture_jax import bvh, cli, generate, kinematics, synthetic
from gesture_jax.errors import AudioError, BvhError, ConfigError

SR = 16000


def _speech(seconds: float, seed: int = 0) -> np.ndarray:
    """Synthetic speech of exactly ``seconds`` (utterances concatenated, then cut)."""
    rng = np.random.default_rng(seed)
    parts, total = [], 0
    while total < seconds * SR:
        part, _ = synthetic.utterance(rng, 8.0, sr=SR)
        parts.append(part)
        total += len(part)
    return np.concatenate(parts)[: int(round(seconds * SR))]


def _wav(path, seconds: float, seed: int = 0):
    soundfile.write(path, _speech(seconds, seed), SR)
    return path


@pytest.fixture(scope="module")
def workdir(trained_proposed):
    return trained_proposed[0]


@pytest.fixture(scope="module")
def six_seconds(workdir, tmp_path_factory):
    """One 6 s generation, raw and smoothed: (wav, prefix raw, prefix smoothed)."""
    out = tmp_path_factory.mktemp("gen")
    wav = _wav(out / "speech.wav", 6.0, seed=1)
    generate.generate_files(workdir, wav, out / "raw", video=False)
    generate.generate_files(workdir, wav, out / "smooth", smooth=True, video=False)
    return wav, out / "raw", out / "smooth"


@pytest.mark.parametrize("seconds, expected", [(0.1, 2), (2.5799, 51), (61.0, 1220)])  # floor(20 s)
def test_one_frame_per_complete_50ms(workdir, tmp_path, seconds, expected):
    wav = _wav(tmp_path / "in.wav", seconds)
    paths = generate.generate_files(workdir, wav, tmp_path / "out", video=False)
    assert [p.name for p in paths] == ["out.npy", "out.bvh"]
    pos = np.load(paths[0], allow_pickle=False)
    assert pos.shape == (expected, 64, 3) and pos.dtype == np.float32
    assert np.isfinite(pos).all()
    clip = bvh.read(paths[1])
    assert clip.num_frames == expected and clip.frame_time == pytest.approx(0.05)


def test_bvh_reproduces_positions_up_to_bone_lengths(workdir, six_seconds):
    _, raw, _ = six_seconds
    pos = np.load(raw.with_suffix(".npy"))
    clip = bvh.read(raw.with_suffix(".bvh"))
    skeleton = bvh.read(workdir / "skeleton.bvh")
    assert clip.same_skeleton(skeleton) == []
    err = np.linalg.norm(kinematics.positions(clip) - pos, axis=-1)  # (T, J)
    parents = skeleton.parents
    lengths = np.linalg.norm(skeleton.offsets, axis=-1)
    mismatch = np.abs(np.linalg.norm(pos[:, 1:] - pos[:, parents[1:]], axis=-1) - lengths[1:])
    # measured on smoke models: mean error 1.0-1.6x the mean bone-length mismatch, 3-5 cm, max 23 cm
    assert err.mean() <= 2.5 * mismatch.mean() and err.mean() < 10.0
    assert err.max() < 40.0
    assert err[:, 0].max() < 1e-3  # the root is placed exactly
    # errors do not pile up: below a single-child joint, at most parent error + own mismatch
    kids = np.bincount(parents[1:], minlength=len(parents))
    chain = np.array([j for j in range(1, len(parents)) if kids[parents[j]] == 1])
    excess = err[:, chain] - err[:, parents[chain]] - mismatch[:, chain - 1]
    assert len(chain) > 20 and excess.max() < 1e-3


def test_smoothing_reduces_jerk_and_keeps_the_motion(six_seconds):
    _, raw, smooth = six_seconds
    a, b = np.load(raw.with_suffix(".npy")), np.load(smooth.with_suffix(".npy"))
    jerk = lambda p: np.linalg.norm(np.diff(p, n=3, axis=0), axis=-1).mean()
    assert jerk(b) < 0.5 * jerk(a)  # measured: 0.20x
    assert np.abs(a - b).mean() < 0.5 * np.abs(a - a.mean(axis=0)).mean()


def test_smooth_positions_keeps_cubics_and_handles_short_clips():
    t = np.arange(30, dtype=np.float64)
    cubic = np.stack([t**3 - 4 * t, 2 * t**2, t], axis=-1)[:, None, :].repeat(2, axis=1)
    np.testing.assert_allclose(generate.smooth_positions(cubic), cubic, atol=1e-6)
    noisy = cubic + np.random.default_rng(0).normal(size=cubic.shape)
    assert (
        np.abs(generate.smooth_positions(noisy) - cubic).mean() < 0.7 * np.abs(noisy - cubic).mean()
    )
    for n in (1, 2, 3, 4, 8):
        x = np.random.default_rng(n).normal(size=(n, 3, 3)).astype(np.float32)
        y = generate.smooth_positions(x)
        assert y.shape == x.shape and y.dtype == np.float32
    assert np.array_equal(generate.smooth_positions(x[:2]), x[:2])


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name != "in.wav")


def test_unreadable_or_too_short_audio_is_refused_cleanly(workdir, tmp_path):
    with pytest.raises(AudioError, match="no such file"):
        generate.generate_files(workdir, tmp_path / "missing.wav", tmp_path / "out")
    bad = tmp_path / "in.wav"
    bad.write_bytes(b"RIFF not really a wave file" * 10)
    with pytest.raises(AudioError) as err:
        generate.generate_files(workdir, bad, tmp_path / "out")
    assert str(bad) in str(err.value)
    _wav(bad, 0.049)
    with pytest.raises(AudioError, match="shorter than one 50 ms frame") as err:
        generate.generate_files(workdir, bad, tmp_path / "out")
    assert str(bad) in str(err.value)
    assert _leftovers(tmp_path) == []


def test_seed_index_out_of_range(trained_proposed, tmp_path, capsys):
    workdir, run = trained_proposed
    n = run.config.seeds
    wav = _wav(tmp_path / "in.wav", 0.5)
    with pytest.raises(ConfigError, match=f"--seed-index: {n} is out of range.* {n} seeds"):
        generate.generate_files(workdir, wav, tmp_path / "out", seed_index=n)
    code = cli.main(
        [
            "generate",
            "--workdir",
            str(workdir),
            "--audio",
            str(wav),
            "--out",
            str(tmp_path / "out"),
            "--seed-index",
            "-1",
            "--no-video",
        ]
    )
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: --seed-index: -1")
    assert _leftovers(tmp_path) == []


def test_failure_leaves_no_partial_output(workdir, tmp_path, monkeypatch):
    wav = _wav(tmp_path / "in.wav", 0.5)
    (tmp_path / "out.npy").write_bytes(b"previous")
    from gesture_jax import render

    def broken(*args, **kwargs):
        raise RuntimeError("ffmpeg exploded")

    monkeypatch.setattr(render, "render_video", broken)
    with pytest.raises(RuntimeError, match="exploded"):
        generate.generate_files(workdir, wav, tmp_path / "out", video=True)
    assert _leftovers(tmp_path) == ["out.npy"]  # nothing new, the old file untouched
    assert (tmp_path / "out.npy").read_bytes() == b"previous"


def test_video_output(trained_proposed, tmp_path):
    workdir, run = trained_proposed
    wav = _wav(tmp_path / "in.wav", 1.0)
    paths = generate.generate_files(
        workdir, wav, tmp_path / "sub" / "out", seed_index=run.config.seeds - 1
    )
    assert [p.name for p in paths] == ["out.npy", "out.bvh", "out.mp4"]
    assert paths[2].stat().st_size > 1000 and _leftovers(tmp_path / "sub") == [
        "out.bvh",
        "out.mp4",
        "out.npy",
    ]


def test_reference_skeleton_must_match(trained_proposed, tmp_path):
    workdir, run = trained_proposed
    generate.check_skeleton(run, bvh.read(workdir / "skeleton.bvh"))
    joints = list(run.skeleton.joints)
    joints[5] = type(joints[5])(
        joints[5].name, joints[5].parent, joints[5].offset * 1.5, joints[5].channels
    )
    other = tmp_path / "other.bvh"
    bvh.write(bvh.Clip(tuple(joints), run.skeleton.frame_time, run.skeleton.values), other)
    with pytest.raises(BvhError, match="differs from the training skeleton") as err:
        generate.check_skeleton(run, bvh.read(other), other)
    assert str(other) in str(err.value) and joints[5].name in str(err.value)
    wav = _wav(tmp_path / "in.wav", 0.5)
    with pytest.raises(BvhError):
        generate.generate_files(workdir, wav, tmp_path / "out", skeleton=other)
    assert _leftovers(tmp_path) == ["other.bvh"]
