"""generate_files on a trained run: frame counts, file formats, BVH fidelity, smoothing, errors."""

from __future__ import annotations

import json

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
    assert [p.name for p in paths] == ["out.npy", "out.bvh", "out.raw.npy"]
    pos = np.load(paths[0], allow_pickle=False)
    assert pos.shape == (expected, 64, 3) and pos.dtype == np.float32
    assert np.isfinite(pos).all()
    clip = bvh.read(paths[1])
    assert clip.num_frames == expected and clip.frame_time == pytest.approx(0.05)


def test_bvh_is_the_rigid_motion_closest_to_the_network_output(workdir, six_seconds):
    _, raw, _ = six_seconds
    pos, net = np.load(raw.with_suffix(".npy")), np.load(raw.with_suffix(".raw.npy"))
    clip = bvh.read(raw.with_suffix(".bvh"))
    skeleton = bvh.read(workdir / "skeleton.bvh")
    assert clip.same_skeleton(skeleton) == [] and pos.shape == net.shape
    assert np.abs(kinematics.positions(clip) - pos).max() < 1e-3  # cm: the file is the .npy
    analytic = kinematics.positions(kinematics.solve_rotations(skeleton, net))
    distance = lambda p: np.linalg.norm(p - net, axis=-1)
    assert distance(pos).mean() * 1.2 < distance(analytic).mean()
    assert np.percentile(distance(pos), 95) < np.percentile(distance(analytic), 95)


def test_smoothing_reduces_jerk_and_keeps_the_motion(six_seconds):
    _, raw, smooth = six_seconds
    a, b = np.load(raw.with_suffix(".raw.npy")), np.load(smooth.with_suffix(".raw.npy"))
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
    assert [p.name for p in paths] == ["out.npy", "out.bvh", "out.mp4", "out.raw.npy"]
    assert paths[2].stat().st_size > 1000 and _leftovers(tmp_path / "sub") == [
        "out.bvh",
        "out.mp4",
        "out.npy",
        "out.raw.npy",
    ]


def _other_rig(run) -> bvh.Clip:
    """The training skeleton with engine-style names, a longer upper arm and one joint that the
    training skeleton lacks (renamed beyond recognition)."""
    rename = {"LeftArm": "upperarm_l", "RightForeArm": "lowerarm_r", "Spine1": "spine_01"}
    joints = []
    for j in run.skeleton.joints:
        offset = j.offset * (1.3 if j.name == "LeftForeArm" else 1.0)
        name = "Bone_007" if j.name == "Neck" else rename.get(j.name, j.name)
        joints.append(type(j)(name, j.parent, offset, j.channels, j.is_end_site))
    return bvh.Clip(tuple(joints), run.skeleton.frame_time, run.skeleton.values)


def test_retargeting_and_still_ends(trained_proposed, tmp_path):
    workdir, run = trained_proposed
    other = tmp_path / "other.bvh"
    bvh.write(_other_rig(run), other)
    wav = _wav(tmp_path / "in.wav", 2.0)
    paths = generate.generate_files(
        workdir, wav, tmp_path / "out", skeleton=other, video=False, start_pose="rest"
    )
    clip, rig = bvh.read(paths[1]), bvh.read(other)
    assert clip.same_skeleton(rig) == []
    pos = np.load(paths[0])
    assert np.abs(kinematics.positions(clip) - pos).max() < 1e-3
    lengths = np.linalg.norm(pos[:, 1:] - pos[:, rig.parents[1:]], axis=-1)
    np.testing.assert_allclose(lengths.std(axis=0), 0.0, atol=1e-3)  # rigid, with rig's bones
    np.testing.assert_allclose(lengths[0], np.linalg.norm(rig.offsets[1:], axis=-1), atol=1e-3)
    rest = kinematics.positions(rig.with_values(np.zeros_like(rig.values)))[0]
    np.testing.assert_allclose(pos[0] - pos[0, 0], rest - rest[0], atol=1e-3)  # starts at rest
    report = json.loads(paths[-1].read_text())  # the renamed neck found by structure
    assert report["joints"]["Bone_007"]["source"] == "Neck"
    assert report["joints"]["upperarm_l"]["source"] == "LeftArm"
    assert _leftovers(tmp_path) == [
        "other.bvh",
        "out.bvh",
        "out.npy",
        "out.raw.npy",
        "out.retarget.json",
    ]
    paths = generate.generate_files(workdir, wav, tmp_path / "mean", video=False, end_pose="mean")
    pos, mean = np.load(paths[0]), np.load(workdir / "mean_pose.npy")
    gap = np.linalg.norm(pos - mean, axis=-1).mean(axis=1)
    assert gap[-1] < 3.0 and gap[-1] < 0.5 * gap[: -generate.BLEND_FRAMES].mean()  # cm


def test_bad_skeletons_and_name_maps_write_nothing(workdir, tmp_path):
    wav = _wav(tmp_path / "in.wav", 0.5)
    alien = tmp_path / "alien.bvh"
    alien.write_text(
        "HIERARCHY\nROOT Bone_001\n{\n OFFSET 0 0 0\n CHANNELS 3 Zrotation Xrotation Yrotation\n"
        " End Site\n {\n  OFFSET 0 5 0\n }\n}\nMOTION\nFrames: 1\nFrame Time: 0.05\n0 0 0\n"
    )
    with pytest.raises(BvhError, match="a body needs two hands and two feet") as err:
        generate.generate_files(workdir, wav, tmp_path / "out", skeleton=alien)
    assert err.value.path == str(alien)
    name_map = tmp_path / "map.json"
    name_map.write_text('{"Bone_001": "Tail"}')
    with pytest.raises(ConfigError, match="source skeleton does not have: Tail") as err:
        generate.generate_files(workdir, wav, tmp_path / "out", skeleton=alien, name_map=name_map)
    assert err.value.path == str(name_map)
    name_map.write_text('{"Bone_001": ')
    with pytest.raises(ConfigError, match="not valid JSON"):
        generate.generate_files(workdir, wav, tmp_path / "out", skeleton=alien, name_map=name_map)
    with pytest.raises(ConfigError, match="--start-pose"):
        generate.generate_files(workdir, wav, tmp_path / "out", start_pose="sitting")
    assert _leftovers(tmp_path) == ["alien.bvh", "map.json"]
