"""Inputs and states damaged in named ways (audio files, corpus BVH text, checkpoints, a NaN in
the DAE codes), for the library-level tests (test_reliability.py) and the command-line ones
(test_cli.py) of the same cases."""

from __future__ import annotations

import json
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
import soundfile

from gesture_jax import stages

SR = 16000


def voiced_tone(seconds: float, sr: int = SR) -> np.ndarray:
    """A voiced, amplitude-modulated harmonic tone (float32, peak 0.5)."""
    t = np.arange(int(round(seconds * sr))) / sr
    f0 = 120 + 20 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    x = sum(np.sin(k * phase) / k for k in range(1, 6)) * (0.6 + 0.4 * np.sin(2 * np.pi * 3 * t))
    return (0.5 * x / np.abs(x).max()).astype(np.float32)


def write_audio(kind: str, directory: Path) -> Path:
    """One audio file of a named kind (good, odd or broken) in ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    voice = voiced_tone(1.0)
    path = directory / f"{kind}.wav"
    if kind == "empty_file":
        path.write_bytes(b"")
    elif kind == "zero_length_wav":
        soundfile.write(path, np.zeros(0, np.float32), SR, subtype="PCM_16")
    elif kind in ("nan_samples", "inf_samples"):
        x = voice.copy()
        x[[100, 5000]] = np.nan if kind == "nan_samples" else np.inf
        soundfile.write(path, x, SR, subtype="FLOAT")
    elif kind == "text_named_wav":
        path.write_text("this is a text file, not a recording\n" * 20)
    elif kind == "truncated_header":
        soundfile.write(path, voice, SR, subtype="PCM_16")
        path.write_bytes(path.read_bytes()[:30])
    elif kind == "truncated_data_chunk":
        soundfile.write(path, voice, SR, subtype="PCM_16")
        raw = path.read_bytes()
        path.write_bytes(
            raw[: len(raw) // 2 + 1]
        )  # header says 1 s; half of it (and half a sample) is there
    elif kind == "clip_30ms":
        soundfile.write(path, voice[: int(0.03 * SR)], SR, subtype="PCM_16")
    elif kind == "clip_0_1s":
        soundfile.write(path, voice[: int(0.1 * SR)], SR, subtype="PCM_16")
    elif kind == "silence":
        soundfile.write(path, np.zeros(SR, np.float32), SR, subtype="PCM_16")
    elif kind == "stereo":
        soundfile.write(path, np.stack([voice, 0.5 * voice[::-1]], axis=1), SR, subtype="PCM_16")
    elif kind == "six_channel":
        soundfile.write(
            path, np.stack([voice * (k + 1) / 6 for k in range(6)], axis=1), SR, subtype="PCM_16"
        )
    elif kind == "rate_8k":
        soundfile.write(path, voiced_tone(1.0, 8000), 8000, subtype="PCM_16")
    elif kind == "rate_96k":
        soundfile.write(path, voiced_tone(1.0, 96000), 96000, subtype="PCM_24")
    elif kind == "mp3":
        if "MP3" not in soundfile.available_formats():
            pytest.skip(f"libsndfile {soundfile.__libsndfile_version__} cannot write MP3")
        path = directory / "mp3.mp3"
        soundfile.write(path, voice, SR, format="MP3")
    else:
        raise ValueError(kind)
    return path


BAD_AUDIO = {  # kind -> what the error must say
    "empty_file": "not a readable audio file",
    "zero_length_wav": "contains no audio samples",
    "nan_samples": "2 non-finite samples",
    "inf_samples": "2 non-finite samples",
    "text_named_wav": "not a readable audio file",
    "truncated_header": "not a readable audio file",
}


def break_bvh(kind: str, text: str) -> str:
    """A corpus BVH damaged in one named way."""
    lines = text.splitlines()
    motion = lines.index("MOTION")
    frames = int(lines[motion + 1].split()[1])
    first = motion + 3  # first frame line
    if kind == "truncated_mid_line":
        return text[: len(text) - len(lines[-1]) // 2 - len(lines[-2]) - 2]
    if kind == "truncated_at_line_end":
        return "\n".join(lines[:-10]) + "\n"
    if kind in ("too_few_values", "too_many_values", "non_numeric", "non_finite"):
        values = lines[first + 4].split()
        if kind == "too_few_values":
            values = values[:-1]
        elif kind == "too_many_values":
            values.append("0.0")
        else:
            values[7] = "abc" if kind == "non_numeric" else "inf"
        lines[first + 4] = " ".join(values)
    elif kind == "frames_more_than_data":
        lines[motion + 1] = f"Frames: {frames + 3}"
    elif kind == "frames_fewer_than_data":
        lines[motion + 1] = f"Frames: {frames - 3}"
    elif kind == "unknown_channel":
        return text.replace(
            "CHANNELS 3 Zrotation Xrotation Yrotation",
            "CHANNELS 3 Zrotation Xrotation Wrotation",
            1,
        )
    elif kind == "missing_brace":
        del lines[next(i for i, s in enumerate(lines) if s.strip() == "}")]
    elif kind == "extra_brace":
        i = next(i for i, s in enumerate(lines) if s.strip() == "}")
        lines.insert(i, lines[i])
    else:
        raise ValueError(kind)
    return "\n".join(lines) + "\n"


# kind -> (line of the problem, relative to the first frame line (None: any), what it says)
BAD_BVH = {
    "truncated_mid_line": ("last", r"expected 156 values per frame .*found \d+"),
    "truncated_at_line_end": (
        "last",
        r"truncated motion section: 'Frames:' says \d+, found \d+ frame lines",
    ),
    "too_few_values": (
        4,
        r"expected 156 values per frame \(the hierarchy's channel count\), found 155",
    ),
    "too_many_values": (
        4,
        r"expected 156 values per frame \(the hierarchy's channel count\), found 157",
    ),
    "non_numeric": (4, r"frame value is not a number: 'abc'"),
    "non_finite": (4, r"frame value is not finite: 'inf'"),
    "frames_more_than_data": ("last", r"truncated motion section: 'Frames:' says \d+, found \d+"),
    "frames_fewer_than_data": ("last", r"too many frames: 'Frames:' says \d+, found \d+"),
    "unknown_channel": (None, r"unknown channel name 'Wrotation'"),
    "missing_brace": (None, r"unbalanced braces"),
    "extra_brace": (None, r"unbalanced braces\?|without a matching"),
}


def renamed_skeleton(text: str) -> str:
    """The same motion on a skeleton whose joint LeftHand is called LeftPalm."""
    return re.sub(r"\bLeftHand\b", "LeftPalm", text)


def damage_newest(work: Path, stage: str, how: str) -> Path:
    """Damage the largest data file inside the newest checkpoint of ``stage``; return that
    folder."""
    newest = max(
        (p for p in (work / "checkpoints" / stage).iterdir() if p.name.isdigit()),
        key=lambda p: int(p.name),
    )
    target = max((p for p in newest.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)
    raw = target.read_bytes()
    if how.startswith("truncate"):
        target.write_bytes(raw[: len(raw) // 2])
    elif how == "flip_bytes":  # flipped bytes inside a compressed chunk may decode to wrong numbers
        target.write_bytes(bytes(b ^ 0xFF if i % 97 == 50 else b for i, b in enumerate(raw)))
    elif how == "array_checksum_mismatch":  # arrays that read fine but are not what was saved
        meta = newest / "_CHECKPOINT_METADATA"
        info = json.loads(meta.read_text())
        info["custom_metadata"]["gesture_jax_sha256"] = "0" * 64
        meta.write_text(json.dumps(info))
    if how in (
        "truncate_without_manifest",
        "array_checksum_mismatch",
    ):  # as if saved by an older version
        (newest / "gesture_jax_files.json").unlink()
    return newest


def nan_codes(monkeypatch) -> None:
    """Make one DAE code (a speech-stage target frame) NaN: the speech stage's loss turns
    non-finite.

    (A huge learning rate does not do it: the networks' tanh layers saturate and the loss stays
    finite.)
    """
    original = stages.dae_codes

    def dae_codes(*args, **kwargs):
        return original(*args, **kwargs).at[:, 3].set(jnp.nan)

    monkeypatch.setattr(stages, "dae_codes", dae_codes)
