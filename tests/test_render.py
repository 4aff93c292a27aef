"""Stick-figure MP4 with the speech as audio: streams, frame count and durations, atomic output."""

from __future__ import annotations

import subprocess

import imageio_ffmpeg
import numpy as np
import pytest
import soundfile

from gesture_jax import render

FFMPEG = imageio_ffmpeg.get_ffmpeg_exe()
PARENTS = np.array([-1, 0, 1, 2, 1, 4, 1, 6, 0, 8, 0, 10])  # a small stick figure


def _positions(frames: int, moving: bool = True) -> np.ndarray:
    rng = np.random.default_rng(0)
    rest = np.cumsum(rng.normal(scale=15.0, size=(len(PARENTS), 3)), axis=0)
    t = np.arange(frames)[:, None, None] / 20.0
    wave = np.sin(2 * np.pi * 0.7 * t) * rng.normal(scale=5.0, size=(1, len(PARENTS), 3))
    return rest[None] + (wave if moving else 0 * wave)


def _speech(seconds: float, sr: int) -> np.ndarray:
    t = np.arange(int(round(seconds * sr))) / sr
    return (0.3 * np.sin(2 * np.pi * 180 * t) * (1 + np.sin(2 * np.pi * 3 * t)) / 2).astype(
        np.float32
    )


def _decode(path, stream: str, args: list[str]) -> bytes:
    out = subprocess.run(
        [FFMPEG, "-v", "error", "-i", str(path), "-map", f"0:{stream}:0", *args, "-"],
        capture_output=True,
        check=True,
    )
    return out.stdout


def _probe(path) -> str:
    return subprocess.run(
        [FFMPEG, "-hide_banner", "-i", str(path)], capture_output=True, text=True
    ).stderr


@pytest.mark.parametrize("sr, seconds, speech_as_path", [(16000, 2.5, True), (44100, 2.03, False)])
def test_video_has_both_streams_and_matching_durations(tmp_path, sr, seconds, speech_as_path):
    signal = _speech(seconds, sr)
    frames = (20 * len(signal)) // sr  # what generation produces for this audio
    wav = tmp_path / "speech.wav"
    soundfile.write(wav, signal, sr)
    out = render.render_video(
        _positions(frames),
        PARENTS,
        20,
        wav if speech_as_path else (signal, sr),
        tmp_path / "clip.mp4",
        title="test",
    )
    assert out == tmp_path / "clip.mp4" and sorted(p.name for p in tmp_path.iterdir()) == [
        "clip.mp4",
        "speech.wav",
    ]
    info = _probe(out)
    assert "Video: h264" in info and "yuv420p" in info and "640x360" in info and "20 fps" in info
    assert "Audio: aac" in info
    video_frames = len(_decode(out, "v", ["-f", "rawvideo", "-pix_fmt", "gray"])) // (640 * 360)
    audio_s = len(_decode(out, "a", ["-f", "s16le", "-ac", "1", "-ar", str(sr)])) / 2 / sr
    assert video_frames == frames
    assert abs(audio_s - len(signal) / sr) < 0.1
    assert abs(video_frames / 20 - audio_s) < 0.1


def test_frames_show_the_motion(tmp_path):
    pos = _positions(20)
    pos[:10] = pos[0]  # still for 0.5 s, then moving
    raw = _decode(
        render.render_video(pos, PARENTS, 20, (_speech(1.0, 16000), 16000), tmp_path / "m.mp4"),
        "v",
        ["-f", "rawvideo", "-pix_fmt", "gray"],
    )
    frames = np.frombuffer(raw, np.uint8).reshape(-1, 360, 640).astype(int)
    body = (slice(40, 330), slice(40, 640))  # below the clock
    still = np.abs(frames[0] - frames[7])[body].mean()
    moving = np.abs(frames[10] - frames[17])[body].mean()
    assert moving > 5 * still
    assert (frames[0][body] < 128).mean() > 0.002  # bones are drawn (dark pixels on white)
    assert np.abs(frames[0] - frames[1])[:30, :120].mean() > 1.0  # the clock ticks: 0.0 s, 0.1 s


def test_bad_input_is_refused_and_nothing_is_written(tmp_path, monkeypatch):
    speech = (_speech(1.0, 16000), 16000)
    with pytest.raises(ValueError, match="shape"):
        render.render_video(np.zeros((20, 5, 3)), PARENTS, 20, speech, tmp_path / "a.mp4")
    with pytest.raises(ValueError, match="even"):
        render.render_video(
            _positions(20), PARENTS, 20, speech, tmp_path / "a.mp4", size=(641, 360)
        )
    bad = _positions(20)
    bad[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        render.render_video(bad, PARENTS, 20, speech, tmp_path / "a.mp4")
    monkeypatch.setattr(imageio_ffmpeg, "get_ffmpeg_exe", lambda: "false")  # an ffmpeg that fails
    with pytest.raises(RuntimeError, match="ffmpeg failed"):
        render.render_video(_positions(20), PARENTS, 20, speech, tmp_path / "a.mp4")
    assert list(tmp_path.iterdir()) == []


def test_plot_positions_png(tmp_path):
    import matplotlib.image

    a = render.plot_positions(_positions(20), PARENTS, 0, tmp_path / "a.png")
    b = render.plot_positions(_positions(20), PARENTS, 7, tmp_path / "b.png")
    ia, ib = matplotlib.image.imread(a), matplotlib.image.imread(b)
    assert ia.shape[:2] == (360, 640)
    assert np.abs(ia - ib).mean() > 1e-3
    with pytest.raises(ValueError, match="out of range"):
        render.plot_positions(_positions(20), PARENTS, 20, tmp_path / "c.png")
