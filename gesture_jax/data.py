"""Datasets: the layouts (Takeuchi, Trinity/GENEA, generic pairs), their splits, and the whole
dataset of a config, extracted and windowed.

The per-file features and their cache are in :mod:`gesture_jax.data_features`, the context
windows and padding in :mod:`gesture_jax.data_windows`; their public names are importable from
here too.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from gesture_jax import bvh
from gesture_jax.data_features import CACHE_VERSION as CACHE_VERSION
from gesture_jax.data_features import cache_key as cache_key
from gesture_jax.data_features import extract as extract
from gesture_jax.data_features import extract_all
from gesture_jax.data_windows import WindowedSet, build_windowed_set, future_frames
from gesture_jax.data_windows import gather_runs as gather_runs
from gesture_jax.data_windows import gather_windows as gather_windows
from gesture_jax.data_windows import pad_rows as pad_rows
from gesture_jax.data_windows import pad_sequence as pad_sequence
from gesture_jax.data_windows import window_width as window_width
from gesture_jax.errors import DatasetError
from gesture_jax.framerate import FPS

SPLITS = ("train", "dev", "test")


@dataclasses.dataclass(frozen=True)
class Pair:
    """One recording (or a time segment of one): its speech audio and its motion capture."""

    name: str
    audio: Path
    motion: Path
    segment: tuple[float, float] | None = None  # (start, end) seconds; None = the whole recording

    @property
    def label(self) -> str:
        """Unique name within a split: the recording name, plus its segment if any."""
        return (
            self.name
            if self.segment is None
            else f"{self.name}[{self.segment[0]:g}s:{self.segment[1]:g}s]"
        )


def _resolve_inside(root: Path, relative: str, split_file: Path) -> Path:
    """A path from a split file, refused if it escapes the dataset root."""
    candidate = (root / relative).resolve()
    if root.resolve() not in candidate.parents and candidate != root.resolve():
        raise DatasetError(split_file, f"entry {relative!r} points outside the dataset root")
    return candidate


def _pairs_by_stem(audio_dir: Path, motion_dir: Path, pattern: str = r".+") -> list[Pair]:
    """Match ``NAME.wav`` (or .flac/.mp3) with ``NAME.bvh``; a file without its partner is an
    error."""
    audio_files = {
        p.stem: p
        for ext in ("wav", "flac", "mp3")
        for p in audio_dir.glob(f"*.{ext}")
        if re.fullmatch(pattern, p.stem)
    }
    motion_files = {p.stem: p for p in motion_dir.glob("*.bvh") if re.fullmatch(pattern, p.stem)}
    for stem in sorted(set(audio_files) - set(motion_files)):
        raise DatasetError(audio_files[stem], f"has no motion file {stem}.bvh in {motion_dir}")
    for stem in sorted(set(motion_files) - set(audio_files)):
        raise DatasetError(motion_files[stem], f"has no audio file {stem}.wav in {audio_dir}")
    return [Pair(stem, audio_files[stem], motion_files[stem]) for stem in sorted(audio_files)]


def _takeuchi_pairs(root: Path) -> list[Pair]:
    """``speech/audio{ID}.wav`` + ``motion/gesture{ID}.bvh`` (Takeuchi et al. 2017)."""
    audio_files = {
        int(m.group(1)): p
        for p in (root / "speech").glob("audio*.wav")
        if (m := re.fullmatch(r"audio(\d+)", p.stem))
    }
    motion_files = {
        int(m.group(1)): p
        for p in (root / "motion").glob("gesture*.bvh")
        if (m := re.fullmatch(r"gesture(\d+)", p.stem))
    }
    for i in sorted(set(audio_files) ^ set(motion_files)):
        have = audio_files.get(i) or motion_files.get(i)
        raise DatasetError(
            have, f"recording {i} has no {'motion' if i in audio_files else 'audio'} partner"
        )
    return [Pair(str(i), audio_files[i], motion_files[i]) for i in sorted(audio_files)]


def _takeuchi_split(pairs: list[Pair]) -> dict[str, list[Pair]]:
    """The authors' ID split: train 20..1091; dev 1093..1181 odd; test 1094..1182 even."""
    out = {s: [] for s in SPLITS}
    for p in pairs:
        i = int(p.name)
        if 20 <= i <= 1091:
            out["train"].append(p)
        elif 1093 <= i <= 1181 and i % 2 == 1:
            out["dev"].append(p)
        elif 1094 <= i <= 1182 and i % 2 == 0:
            out["test"].append(p)
    return out


def discover(root: str | Path, layout: str) -> list[Pair]:
    """All recordings of a dataset folder in the given layout, sorted by name."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(root, "dataset folder does not exist")
    if layout == "takeuchi":
        pairs = _takeuchi_pairs(root)
    elif layout == "trinity":
        audio_dir = root / "Audio" if (root / "Audio").is_dir() else root
        motion_dir = root / "Motion" if (root / "Motion").is_dir() else root
        pairs = _pairs_by_stem(audio_dir, motion_dir, r"Recording_\d+")
    elif layout == "generic":
        pairs = _pairs_by_stem(root, root)
    else:
        raise DatasetError(root, f"unknown layout {layout!r} (valid: generic, takeuchi, trinity)")
    if not pairs:
        raise DatasetError(root, f"no audio/motion pairs found for layout {layout!r}")
    return pairs


def split(pairs: list[Pair], data_config, root: str | Path) -> dict[str, list[Pair]]:
    """Train/dev/test lists: a split file, the Takeuchi ID rule, or a seeded ratio split."""
    root = Path(root)
    split_file = Path(data_config.split_file) if data_config.split_file else root / "split.json"
    if data_config.split_file and not split_file.is_absolute():
        split_file = root / split_file
    if data_config.split_file or (data_config.layout != "takeuchi" and split_file.is_file()):
        out = _read_split_file(split_file, pairs, root)
    elif data_config.layout == "takeuchi":
        out = _takeuchi_split(pairs)
    else:
        order = np.random.default_rng(data_config.split_seed).permutation(len(pairs))
        n_test = int(round(len(pairs) * data_config.test_fraction))
        n_dev = int(round(len(pairs) * data_config.dev_fraction))
        if len(pairs) >= 3:
            n_test, n_dev = max(n_test, 1), max(n_dev, 1)
        shuffled = [pairs[i] for i in order]
        out = {
            "test": shuffled[:n_test],
            "dev": shuffled[n_test : n_test + n_dev],
            "train": shuffled[n_test + n_dev :],
        }
    if not out["train"]:
        raise DatasetError(split_file if split_file.is_file() else root, "the train split is empty")
    return out


def _read_split_file(split_file: Path, pairs: list[Pair], root: Path) -> dict[str, list[Pair]]:
    """``{"train": [...], "dev": [...], "test": [...]}`` of recording names (or relative stems)."""
    if not split_file.is_file():
        raise DatasetError(split_file, "split file does not exist")
    try:
        spec = json.loads(split_file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DatasetError(split_file, f"not valid JSON ({exc})") from None
    if not isinstance(spec, dict) or not set(spec) <= set(SPLITS) or "train" not in spec:
        raise DatasetError(split_file, 'must be an object with keys "train", "dev", "test"')
    by_name = {p.name: p for p in pairs}
    out: dict[str, list[Pair]] = {s: [] for s in SPLITS}
    for split_name, entries in spec.items():
        if not isinstance(entries, list):
            raise DatasetError(split_file, f"{split_name!r} must be a list of recording names")
        for entry in entries:
            n, segment = _split_entry(split_file, split_name, entry)
            _resolve_inside(root, n, split_file)
            if n not in by_name:
                raise DatasetError(split_file, f"{split_name} entry {n!r} has no audio/motion pair")
            out[split_name].append(dataclasses.replace(by_name[n], segment=segment))
    return out


def _split_entry(
    split_file: Path, split_name: str, entry
) -> tuple[str, tuple[float, float] | None]:
    """A split entry: ``"NAME"`` or ``{"name": "NAME", "start_s": a, "end_s": b}`` (a time
    segment)."""
    if isinstance(entry, str):
        return entry, None
    if (
        isinstance(entry, dict)
        and set(entry) == {"name", "start_s", "end_s"}
        and isinstance(entry["name"], str)
    ):
        start, end = entry["start_s"], entry["end_s"]
        if (
            all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (start, end))
            and 0 <= start < end
        ):
            return entry["name"], (float(start), float(end))
    raise DatasetError(
        split_file,
        f"{split_name} entry {entry!r} must be a name or "
        '{"name": ..., "start_s": a, "end_s": b} with 0 <= a < b',
    )


def _cut_segment(item: dict[str, np.ndarray], pair: Pair, fps: float) -> dict[str, np.ndarray]:
    """The frames of ``pair.segment`` of an extracted recording (all of it without a segment)."""
    if pair.segment is None:
        return item
    first, last = (int(round(t * fps)) for t in pair.segment)
    if last > len(item["speech"]) or last - first < 1:
        raise DatasetError(
            pair.motion,
            f"segment {pair.segment[0]:g}–{pair.segment[1]:g} s lies outside "
            f"the recording's {len(item['speech']) / fps:.2f} s",
        )
    return {**item, "speech": item["speech"][first:last], "motion": item["motion"][first:last]}


@dataclasses.dataclass(frozen=True)
class Dataset:
    """All splits of one dataset under one feature configuration."""

    splits: dict[str, WindowedSet]
    skeleton: bvh.Clip  # the training skeleton (first training file, first frame)
    feature_dim: int
    motion_dim: int


def load_dataset(data_config, cache_dir: Path | None) -> Dataset:
    """Discover, split, extract (cached) and window a dataset described by ``config.data``."""
    root = Path(data_config.root) if data_config.root else None
    if root is None:
        raise DatasetError("config.data.root", "no dataset folder given (--config.data.root=DIR)")
    pairs = discover(root, data_config.layout)
    parts = split(pairs, data_config, root)
    skeleton = bvh.read(parts["train"][0].motion)
    skeleton = dataclasses.replace(skeleton, values=skeleton.values[:1])
    sets = {}
    for name in SPLITS:
        jobs = [(p, None) for p in parts[name]]
        names = [p.label for p in parts[name]]
        if name == "train" and data_config.augment_noise:
            jobs += [(p, i) for i, p in enumerate(parts[name])]
            names += [f"{p.label}+noise" for p in parts[name]]
        if not jobs:
            sets[name] = None
            continue
        items = [
            _cut_segment(item, pair, FPS)
            for (pair, _), item in zip(
                jobs, extract_all(jobs, data_config, cache_dir, desc=f"{name} features")
            )
        ]
        for (pair, _), item in zip(jobs, items):
            _check_skeleton(skeleton, pair, item, parts["train"][0].motion)
        sets[name] = build_windowed_set(
            names, items, data_config.context, future_frames(data_config)
        )
    train = sets["train"]
    return Dataset(
        splits=sets,
        skeleton=skeleton,
        feature_dim=int(train.padded.shape[1]),
        motion_dim=int(train.motion.shape[1]),
    )


def _check_skeleton(
    skeleton: bvh.Clip, pair: Pair, item: dict[str, np.ndarray], source: Path
) -> None:
    """Every recording must share the training skeleton (joint names and hierarchy)."""
    names, parents = [str(n) for n in item["joint_names"]], [int(p) for p in item["parents"]]
    ref_names, ref_parents = skeleton.joint_names, [int(p) for p in skeleton.parents]
    if names == ref_names and parents == ref_parents:
        return
    if len(names) != len(ref_names):
        extra, missing = sorted(set(names) - set(ref_names)), sorted(set(ref_names) - set(names))
        what = (
            f"{len(names)} nodes instead of {len(ref_names)}"
            + (f"; not in the training skeleton: {', '.join(extra[:5])}" if extra else "")
            + (f"; missing: {', '.join(missing[:5])}" if missing else "")
        )
    else:
        i = next(
            k for k in range(len(names)) if names[k] != ref_names[k] or parents[k] != ref_parents[k]
        )
        parent = lambda ns, ps: "(root)" if ps[i] < 0 else ns[ps[i]]
        what = (
            f"node {i} is {names[i]!r} instead of {ref_names[i]!r}"
            if names[i] != ref_names[i]
            else f"node {i} {names[i]!r} has parent {parent(names, parents)!r} instead of "
            f"{parent(ref_names, ref_parents)!r}"
        )
    raise DatasetError(
        pair.motion, f"has a different skeleton from the first training file {source.name}: {what}"
    )
