"""Stick-figure videos with the speech as their audio track, and single-frame plots.

Frames are drawn by matplotlib (Agg) into one reused figure — front view (X right, Y up) and side
view (Z right, Y up) — with bones as line segments from each joint to its parent and axis limits
fixed over the whole clip. Only the moving artists are redrawn per frame (blitting onto cached
backgrounds; the clock only when its text changes), and the RGBA canvas is piped to the ffmpeg
binary of ``imageio_ffmpeg`` (libx264, yuv420p) together with the speech (AAC). The video has
exactly ``T`` frames at ``fps``; the audio track is the whole signal, so for generated motion
(one frame per complete 50 ms) the durations differ by less than one frame (``-shortest`` is
not used: nothing is cut). About 90–150 frames/s at 640×360 on two busy CPU cores.
"""

from __future__ import annotations

import os
import subprocess
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)
import numpy as np  # noqa: E402
import soundfile  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.transforms import Bbox  # noqa: E402

from gesture_jax import audio  # noqa: E402
from gesture_jax.fileio import atomic_path  # noqa: E402
from gesture_jax.framerate import FPS  # noqa: E402

_VIEWS = (("front", 0, "x (cm)"), ("side", 2, "z (cm)"))  # horizontal coordinate of each view
_MARGIN = 0.08  # fraction of the clip's extent added around it


def _check_positions(positions, parents) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positions, dtype=np.float64)
    parents = np.asarray(parents, dtype=np.int64)
    if pos.ndim != 3 or pos.shape[-1] != 3 or pos.shape[1] != len(parents):
        raise ValueError(f"positions must have shape (T, {len(parents)}, 3), got {pos.shape}")
    if not np.isfinite(pos).all():
        raise ValueError("positions contain non-finite values")
    return pos, parents


def _limits(pos: np.ndarray, axis: int) -> tuple[tuple[float, float], tuple[float, float]]:
    """Equal-scale (horizontal, vertical) limits covering the whole clip in one view."""
    lo_h, hi_h = pos[..., axis].min(), pos[..., axis].max()
    lo_v, hi_v = pos[..., 1].min(), pos[..., 1].max()
    half = 0.5 * max(hi_h - lo_h, hi_v - lo_v, 1e-6) * (1 + 2 * _MARGIN)
    ch, cv = 0.5 * (lo_h + hi_h), 0.5 * (lo_v + hi_v)
    return (ch - half, ch + half), (cv - half, cv + half)


class _Figure:
    """One reused figure with two views; ``frame(t)`` draws frame t and returns the (H, W, 4) RGBA
    canvas buffer (a view, valid until the next call)."""

    def __init__(
        self,
        pos: np.ndarray,
        parents: np.ndarray,
        fps: float,
        size: tuple[int, int],
        title: str | None,
    ):
        self.pos, self.fps = pos, fps
        self.bones = np.array([(j, p) for j, p in enumerate(parents) if p >= 0], dtype=np.int64)
        width, height = size
        dpi = 100
        self.fig, self.axes = plt.subplots(1, 2, figsize=(width / dpi, height / dpi), dpi=dpi)
        self.fig.subplots_adjust(left=0.08, right=0.98, bottom=0.12, top=0.88, wspace=0.25)
        if title:
            self.fig.suptitle(title, fontsize=9)
        self.lines = []
        for ax, (name, axis, label) in zip(self.axes, _VIEWS):
            (xlim, ylim) = _limits(pos, axis)
            ax.set(xlim=xlim, ylim=ylim, aspect="equal", xlabel=label, ylabel="y (cm)", title=name)
            ax.tick_params(labelsize=6)
            ax.xaxis.label.set_size(7)
            ax.yaxis.label.set_size(7)
            ax.title.set_size(8)
            lines = LineCollection([], colors="tab:blue", linewidths=1.5, animated=True)
            ax.add_collection(lines)
            self.lines.append((lines, axis))
        # animated artists are left out of draw(): cache the static backgrounds they go onto
        self.clock = self.fig.text(0.01, 0.98, "", fontsize=7, va="top", animated=True)
        self.fig.canvas.draw()
        canvas = self.fig.canvas
        self.backgrounds = [canvas.copy_from_bbox(ax.bbox) for ax in self.axes]
        clock_box = Bbox([[0.0, 0.9], [0.2, 1.0]]).transformed(self.fig.transFigure)
        self.clock_background = canvas.copy_from_bbox(clock_box)
        self.clock_text = None

    def frame(self, t: int) -> np.ndarray:
        canvas = self.fig.canvas
        p = self.pos[t]
        for (lines, axis), ax, background in zip(self.lines, self.axes, self.backgrounds):
            canvas.restore_region(background)
            lines.set_segments(p[self.bones][:, :, [axis, 1]])  # (bones, 2 ends, [horizontal, y])
            ax.draw_artist(lines)
        text = f"{t / self.fps:.1f} s"
        if text != self.clock_text:  # the rest of the canvas keeps the previous frame's pixels
            canvas.restore_region(self.clock_background)
            self.clock.set_text(text)
            self.fig.draw_artist(self.clock)
            self.clock_text = text
        return np.asarray(canvas.buffer_rgba())

    def close(self) -> None:
        plt.close(self.fig)


def _speech(speech) -> tuple[np.ndarray, int]:
    """A path (read with :func:`gesture_jax.audio.read_audio`) or ``(signal, sr)`` → (signal,
    sr)."""
    if isinstance(speech, (str, os.PathLike)):
        return audio.read_audio(speech)
    signal, sr = speech
    return audio.check_signal(signal, sr, name="speech")


def render_video(
    positions,
    parents,
    fps: float,
    speech,
    out_path: str | os.PathLike,
    *,
    title: str | None = None,
    size: tuple[int, int] = (640, 360),
    crf: int = 23,
) -> Path:
    """Write a stick-figure MP4 of ``positions`` (T, J, 3) with ``speech`` as its audio; return the
    path.

    ``parents`` (J,) gives each joint's parent (−1 for the root); ``speech`` is an audio file path
    or ``(signal, sr)``. The video has T frames at ``fps`` (duration T / fps), the audio track is
    the whole signal in AAC; written atomically (nothing is left behind on failure).
    """
    pos, parents = _check_positions(positions, parents)
    if len(pos) == 0:
        raise ValueError("positions have no frames")
    width, height = size
    if width % 2 or height % 2:
        raise ValueError(f"size must be even for yuv420p, got {width}x{height}")
    signal, sr = _speech(speech)
    import imageio_ffmpeg

    figure = _Figure(pos, parents, fps, size, title)
    try:
        with tempfile.TemporaryDirectory() as tmpdir, atomic_path(out_path) as tmp:
            wav = Path(tmpdir) / "speech.wav"
            soundfile.write(wav, signal, sr, subtype="FLOAT")
            cmd = [
                imageio_ffmpeg.get_ffmpeg_exe(),
                "-y",
                "-loglevel",
                "error",
                "-f",
                "rawvideo",
                "-pix_fmt",
                "rgba",
                "-s",
                f"{width}x{height}",
                "-r",
                f"{fps:g}",
                "-i",
                "-",
                "-i",
                os.fspath(wav),
                "-map",
                "0:v:0",
                "-map",
                "1:a:0",
                "-c:v",
                "libx264",
                "-preset",
                "veryfast",
                "-crf",
                str(crf),
                "-pix_fmt",
                "yuv420p",
                "-c:a",
                "aac",
                "-b:a",
                "96k",
                "-movflags",
                "+faststart",
                "-f",
                "mp4",
                os.fspath(tmp),
            ]
            with subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
                try:
                    for t in range(len(pos)):
                        proc.stdin.write(figure.frame(t).data)
                    proc.stdin.close()
                except BrokenPipeError:
                    pass  # ffmpeg died: its exit status and message are reported below
                err = proc.stderr.read().decode(errors="replace")
            if proc.returncode != 0:
                detail = err.strip()[-500:]
                raise RuntimeError(
                    f"ffmpeg failed (exit status {proc.returncode})"
                    + (f": {detail}" if detail else "")
                )
    finally:
        figure.close()
    return Path(out_path)


def plot_positions(
    positions,
    parents,
    frame: int,
    out_path: str | os.PathLike,
    *,
    fps: float = float(FPS),
    title: str | None = None,
    size: tuple[int, int] = (640, 360),
) -> Path:
    """Write frame ``frame`` of ``positions`` (T, J, 3) as a PNG (front and side views)."""
    pos, parents = _check_positions(positions, parents)
    if not 0 <= frame < len(pos):
        raise ValueError(f"frame {frame} out of range for {len(pos)} frames")
    figure = _Figure(pos, parents, fps, size, title)
    try:
        image = figure.frame(frame)
        with atomic_path(out_path) as tmp:
            plt.imsave(tmp, image, format="png")
    finally:
        figure.close()
    return Path(out_path)
