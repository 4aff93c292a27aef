"""A self-contained HTML viewer: clips side by side as 3D skeletons, with the speech in sync.

``write(out, clips, audio=...)`` reads BVH files (any frame rate; forward kinematics with the
root's translation) and ``.npy`` positions (float (T, J, 3) at 20 fps) and writes one HTML file
that needs no network: the drawing is plain canvas 2D with its own perspective projection, the
data and the speech are embedded in the page. In the page: drag to orbit, wheel to zoom, space to
play / pause, arrow keys to step, the slider to scrub; ``#t=SECONDS`` in the address starts there.
With audio the animation clock is the audio element's ``currentTime``, so picture and speech stay
together; each clip shows frame ``floor(t · fps)`` of its own frame rate.

A ``.npy`` holds no bones: its skeleton comes from ``skeleton`` (a BVH file or a work directory,
whose ``skeleton.bvh`` is the training skeleton) or else from a BVH beside it with the same name
(``PREFIX.bvh`` next to ``PREFIX.npy``, as ``gesture-jax generate`` writes them; ``a.raw.npy``
also looks for ``a.bvh``). The skeleton must have one node per joint of the array.

Positions are stored quantised to 16 bits per coordinate over each clip's range (an error below
1/131070 of that range); the speech as 16-bit mono WAV at no more than 16 kHz. A clip whose
duration differs from the speech's by more than :data:`MAX_MISMATCH_S` is refused: it would
drift out of sync (generated clips are one frame per complete 50 ms of their speech, so they are
within one frame).
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import json
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.signal
import soundfile

from gesture_jax import audio, bvh, kinematics
from gesture_jax.errors import BvhError, DatasetError, UsageError
from gesture_jax.fileio import read_npy, write_text

MAX_MISMATCH_S = 0.5  # seconds a clip and the speech may differ in duration
AUDIO_RATE = 16000  # the page's speech is resampled down to this rate (never up)
_TEMPLATE = Path(__file__).with_name("viewer.html")
_DRAWING = Path(__file__).with_name("skeleton.js")  # shared with the live page (serve.py)
_DRAWING_MARK = "/*__SKELETON_JS__*/"
_DATA_MARK = "__VIEWER_DATA__"
_TITLE_MARK = "__VIEWER_TITLE__"
_LEFT = re.compile(r"left|(^|[^a-z])l([^a-z]|$)")  # LeftArm, L_UpperArm, upperarm_l, mixamorig:


def left_side(names: Sequence[str]) -> list[bool]:
    """Which nodes are on the skeleton's left (drawn lighter), from their names."""
    return [bool(_LEFT.search(n.lower())) for n in names]


def with_drawing(template: str) -> str:
    """A page template (``viewer.html``, ``live.html``) with the shared skeleton drawing
    (``skeleton.js``) inlined where it marks it, so the page stays one self-contained file."""
    if _DRAWING_MARK not in template:
        raise ValueError(f"the page template has no {_DRAWING_MARK} mark")
    return template.replace(_DRAWING_MARK, _DRAWING.read_text(encoding="utf-8"), 1)


@dataclasses.dataclass(frozen=True)
class Track:
    """One clip to show: global positions of every node, their parents, and the frame rate."""

    name: str  # shown above the clip and in error messages
    positions: np.ndarray  # (T, J, 3) global positions
    parents: np.ndarray  # (J,) parent index of each node, -1 for a root
    fps: float
    joint_names: tuple[str, ...] = ()  # optional; left-side bones are drawn lighter

    def __post_init__(self):
        pos = np.asarray(self.positions, dtype=np.float64)
        parents = np.asarray(self.parents, dtype=np.int64)
        if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] < 1 or pos.shape[1] != len(parents):
            raise ValueError(
                f"positions must have shape (T >= 1, {len(parents)}, 3), got {pos.shape}"
            )
        if not np.all(parents < np.arange(len(parents))):
            raise ValueError("every node's parent must come before it")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive and finite, got {self.fps}")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "parents", parents)
        object.__setattr__(self, "joint_names", tuple(self.joint_names))

    @property
    def num_frames(self) -> int:
        return int(self.positions.shape[0])

    @property
    def duration(self) -> float:
        """Seconds the clip covers (frame k is shown during [k / fps, (k + 1) / fps))."""
        return self.num_frames / self.fps


def skeleton_of(path: str | os.PathLike) -> bvh.Clip:
    """The skeleton in a BVH file, or the training skeleton of a work directory."""
    path = Path(path)
    if path.is_dir():
        path = path / "skeleton.bvh"
        if not path.is_file():
            raise BvhError(
                path.parent, "is a directory without skeleton.bvh (not a work directory)"
            )
    return bvh.read(path)


def _sibling_skeleton(path: Path) -> Path | None:
    """``a.raw.npy`` → the first of ``a.raw.bvh``, ``a.bvh`` that exists."""
    stem = path.name[: -len(path.suffix)]
    while True:
        candidate = path.with_name(stem + ".bvh")
        if candidate.is_file():
            return candidate
        if "." not in stem:
            return None
        stem = stem.rsplit(".", 1)[0]


def _read_positions(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetError(path, "no such file" if not path.exists() else "is not a file")
    try:
        pos = read_npy(path)
    except ValueError as exc:
        raise DatasetError(path, f"is not a readable .npy array ({exc})") from None
    if not (np.issubdtype(pos.dtype, np.integer) or np.issubdtype(pos.dtype, np.floating)):
        raise DatasetError(path, f"holds {pos.dtype} values; expected float positions")
    if pos.ndim != 3 or pos.shape[2] != 3 or pos.shape[0] == 0:
        raise DatasetError(
            path, f"has shape {pos.shape}; expected positions (frames >= 1, joints, 3)"
        )
    if not np.isfinite(pos).all():
        raise DatasetError(path, "contains non-finite positions (NaN or Inf)")
    return pos


def load_clip(path: str | os.PathLike, skeleton: str | os.PathLike | None = None) -> Track:
    """A ``.bvh`` (at its own frame rate) or ``.npy`` (20 fps) file as a :class:`Track`.

    ``skeleton`` (a BVH file or a work directory) gives a ``.npy`` its bones; without it the BVH
    beside the array with the same name does. Errors name the file: ``BvhError`` for a BVH or
    skeleton, ``DatasetError`` for an array.
    """
    path = Path(path)
    name = os.fspath(path)
    if path.suffix.lower() == ".bvh":
        clip = bvh.read(path)
        if clip.num_frames == 0:
            raise BvhError(path, "has no motion frames")
        return Track(name, kinematics.positions(clip), clip.parents, clip.fps, clip.joint_names)
    if path.suffix.lower() != ".npy":
        raise DatasetError(path, "is neither a .bvh nor a .npy clip")
    pos = _read_positions(path)
    source = Path(skeleton) if skeleton is not None else _sibling_skeleton(path)
    if source is None:
        raise DatasetError(
            path,
            "has no skeleton for its bones: pass --skeleton FILE.bvh or a work directory "
            f"(no {path.with_suffix('.bvh').name} beside it)",
        )
    clip = skeleton_of(source)
    if len(clip.joints) != pos.shape[1]:
        raise BvhError(
            source, f"has {len(clip.joints)} nodes but {path} has {pos.shape[1]} joints per frame"
        )
    return Track(name, pos, clip.parents, float(audio.FPS), clip.joint_names)


def check_lengths(
    tracks: Sequence[Track], speech: tuple[np.ndarray, int], speech_name: str | os.PathLike
) -> None:
    """Refuse (``DatasetError`` naming the clip) a clip more than ``MAX_MISMATCH_S`` longer or
    shorter than the speech."""
    signal, sr = speech
    seconds = len(signal) / sr
    for track in tracks:
        if abs(track.duration - seconds) > MAX_MISMATCH_S:
            raise DatasetError(
                track.name,
                f"lasts {track.duration:.2f} s ({track.num_frames} frames at {track.fps:g} fps) "
                f"but {os.fspath(speech_name)} lasts {seconds:.2f} s: more than "
                f"{MAX_MISMATCH_S} s apart, so they cannot play in sync",
            )


def _wav_base64(signal: np.ndarray, sr: int) -> str:
    """Mono 16-bit WAV at ``min(sr, AUDIO_RATE)``, base64-encoded."""
    if sr > AUDIO_RATE:
        g = math.gcd(AUDIO_RATE, sr)
        signal = scipy.signal.resample_poly(signal, AUDIO_RATE // g, sr // g)
        sr = AUDIO_RATE
    buffer = io.BytesIO()
    soundfile.write(buffer, np.clip(signal, -1.0, 1.0), sr, format="WAV", subtype="PCM_16")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _track_json(track: Track) -> dict:
    """Quantised positions (uint16 little-endian, base64) and the framing the page needs."""
    pos = track.positions
    lo, hi = pos.min(axis=(0, 1)), pos.max(axis=(0, 1))
    extent = float((hi - lo).max())
    step = extent / 65535 if extent > 0 else 1.0
    q = np.clip(np.rint((pos - lo) / step), 0, 65535).astype("<u2")
    names = track.joint_names if len(track.joint_names) == len(track.parents) else ()
    return {
        "name": track.name,
        "fps": track.fps,
        "frames": track.num_frames,
        "parents": track.parents.tolist(),
        "left": left_side(names) or [False] * len(track.parents),
        "center": ((lo + hi) / 2).tolist(),
        "radius": extent / 2 if extent > 0 else 1.0,
        "floor": float(lo[1]),
        "origin": lo.tolist(),
        "step": step,
        "data": base64.b64encode(q.tobytes()).decode("ascii"),
    }


def page(tracks: Sequence[Track], speech: tuple[np.ndarray, int] | None = None) -> str:
    """The HTML text of a viewer for ``tracks`` (and the mono ``(signal, sr)`` speech)."""
    if not tracks:
        raise ValueError("the viewer needs at least one clip")
    data = {
        "tracks": [_track_json(t) for t in tracks],
        "audio": None if speech is None else _wav_base64(*speech),
        "audio_duration": None if speech is None else len(speech[0]) / speech[1],
    }
    text = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    title = html.escape("gesture-jax viewer: " + ", ".join(Path(t.name).name for t in tracks))
    template = with_drawing(_TEMPLATE.read_text(encoding="utf-8"))
    return template.replace(_TITLE_MARK, title).replace(_DATA_MARK, text)


def write_page(
    out: str | os.PathLike,
    tracks: Sequence[Track],
    speech: tuple[np.ndarray, int] | None = None,
    speech_name: str | os.PathLike = "speech",
) -> Path:
    """Check the clips against the speech, then write the viewer atomically; returns ``out``."""
    if speech is not None:
        check_lengths(tracks, speech, speech_name)
    write_text(out, page(tracks, speech))
    return Path(out)


def write(
    out: str | os.PathLike,
    clips: Sequence[str | os.PathLike],
    *,
    audio_path: str | os.PathLike | None = None,
    skeleton: str | os.PathLike | None = None,
) -> Path:
    """Clip files (and a speech file) → one viewer page at ``out``; nothing is written on error.

    ``out`` must end in ``.html`` or ``.htm``, so that a slip of the command line
    (``view a.bvh b.bvh``) cannot overwrite a clip.
    """
    if Path(out).suffix.lower() not in (".html", ".htm"):
        raise UsageError(out, "must end in .html or .htm: the viewer is written as one HTML page")
    tracks = [load_clip(c, skeleton) for c in clips]
    speech = None if audio_path is None else audio.read_audio(audio_path)
    return write_page(out, tracks, speech, audio_path)
