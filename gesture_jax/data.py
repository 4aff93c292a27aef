"""Datasets: layouts and splits, cached per-file features, and lazy 61-frame context windows.

A training example is one motion frame and the speech features of the 61 frames centred on it
(±``context``). Windows are never materialised: each file's features are stored once, padded with
``context`` copies of the feature vector of silence on both sides, all files concatenated into one
array, and :func:`gather_windows` slices windows by start index inside jit. Memory therefore stays
O(frames × dims) however large the corpus.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import multiprocessing
import re
import warnings
import zipfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from gesture_jax import audio, bvh, motion
from gesture_jax.errors import DatasetError
from gesture_jax.fileio import atomic_path

CACHE_VERSION = 1
SPLITS = ("train", "dev", "test")
_ITEM_KEYS = frozenset({"speech", "motion", "silence", "mismatch_s", "joint_names", "parents"})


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


# ----------------------------------------------------------------------------- layouts and splits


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


# ----------------------------------------------------------------------------- per-file features


def _feature_settings(data_config) -> dict:
    settings = {
        "features": data_config.features,
        "faithful_mfcc": bool(data_config.faithful_mfcc),
        "fps": float(audio.FPS),
        "resample": data_config.resample,
        "root_translation": bool(data_config.root_translation),
        "version": CACHE_VERSION,
    }
    # left out at the default, so that caches made before the field existed stay valid
    if (coefficients := int(data_config.mfcc_coefficients)) != audio.MFCC_COEFFICIENTS:
        settings["mfcc_coefficients"] = coefficients
    if data_config.level_relative:
        settings["level_relative"] = True
    return settings


def cache_key(pair: Pair, settings: dict, noise_seed: int | None) -> str:
    """Hash of both files' bytes and every setting that changes the features: a stale cache can't
    match."""
    h = hashlib.sha256()
    for path in (pair.audio, pair.motion):
        h.update(path.read_bytes())
    h.update(json.dumps({**settings, "noise_seed": noise_seed}, sort_keys=True).encode())
    return h.hexdigest()[:32]


def extract(pair: Pair, settings: dict, noise_seed: int | None = None) -> dict[str, np.ndarray]:
    """Speech features, motion features (pos+vel) and the silence vector of one recording.

    Both streams are cut to the shorter length; a difference above ``max_length_mismatch_s`` warns
    and one where the shorter stream is under half of the longer is refused.
    """
    signal, sr = audio.read_audio(pair.audio)
    if noise_seed is not None:
        signal = audio.add_white_noise(signal, np.random.default_rng(noise_seed))
    kind = settings["features"]
    mfcc = (
        settings["faithful_mfcc"],
        settings.get("mfcc_coefficients", audio.MFCC_COEFFICIENTS),
        settings.get("level_relative", False),
    )
    speech = audio.features(signal, sr, kind, *mfcc)
    silence = audio.silence(kind, sr, *mfcc)
    clip = bvh.read(pair.motion)
    moves = motion.clip_features(
        clip,
        fps=settings["fps"],
        root_translation=settings["root_translation"],
        method=settings["resample"],
    )
    n_speech, n_motion = len(speech), len(moves)
    shorter, longer = min(n_speech, n_motion), max(n_speech, n_motion)
    if shorter < 1:
        raise DatasetError(
            pair.audio if n_speech < 1 else pair.motion, "too short: no complete 50 ms frame"
        )
    if shorter < 0.5 * longer:
        raise DatasetError(
            pair.motion,
            f"audio ({n_speech / settings['fps']:.2f} s) and motion "
            f"({n_motion / settings['fps']:.2f} s) lengths differ too much",
        )
    return {
        "speech": speech[:shorter].astype(np.float32),
        "motion": moves[:shorter].astype(np.float32),
        "silence": silence.astype(np.float32),
        "mismatch_s": np.float64(abs(n_speech - n_motion) / settings["fps"]),
        "joint_names": np.array(clip.joint_names),
        "parents": clip.parents,
    }


def _extract_cached(args) -> dict[str, np.ndarray]:
    pair, settings, noise_seed, cache_dir = args
    if cache_dir is None:
        return extract(pair, settings, noise_seed)
    path = Path(cache_dir) / f"{cache_key(pair, settings, noise_seed)}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as f:
                item = {k: f[k] for k in f.files}
            if set(item) == _ITEM_KEYS:
                return item
        except (
            OSError,
            ValueError,
            EOFError,
            KeyError,
            zipfile.BadZipFile,
        ):  # truncated, bad CRC, ...
            pass
        path.unlink(missing_ok=True)  # a damaged cache entry is recomputed, never trusted
    item = extract(pair, settings, noise_seed)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **item)
    return item


def extract_all(
    jobs: list[tuple[Pair, int | None]], data_config, cache_dir: Path | None, desc: str = "features"
) -> list[dict[str, np.ndarray]]:
    """Extract (or load cached) features for many recordings, in worker processes if configured."""
    settings = _feature_settings(data_config)
    args = [
        (pair, settings, seed, None if cache_dir is None else str(cache_dir)) for pair, seed in jobs
    ]
    if data_config.workers > 0 and len(args) > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(data_config.workers, mp_context=ctx) as pool:
            items = list(
                tqdm(
                    pool.map(_extract_cached, args),
                    total=len(args),
                    desc=desc,
                    leave=False,
                    disable=None,
                )
            )
    # disable=None: no progress bar when stderr is not a terminal (logs, the CLI's error line)
    else:
        items = [_extract_cached(a) for a in tqdm(args, desc=desc, leave=False, disable=None)]
    for (pair, _), item in zip(jobs, items):
        if float(item["mismatch_s"]) > data_config.max_length_mismatch_s:
            warnings.warn(
                f"{pair.motion}: audio and motion lengths differ by "
                f"{float(item['mismatch_s']):.2f} s; "
                "cut to the shorter",
                RuntimeWarning,
                stacklevel=2,
            )
    return items


# ----------------------------------------------------------------------------- windows


@dataclasses.dataclass(frozen=True)
class WindowedSet:
    """Recordings of one split, ready for windowed training and per-file evaluation.

    ``padded`` holds every file's features with ``context`` silence frames before and ``future``
    after, concatenated; the window of motion frame i is
    ``padded[starts[i] : starts[i] + context + 1 + future]``.
    """

    names: tuple[str, ...]
    padded: np.ndarray  # (sum(T_f + 2*context), D) float32
    starts: np.ndarray  # (N,) int32
    motion: np.ndarray  # (N, J*6) float32, interleaved [x, y, z, vx, vy, vz] per joint
    lengths: np.ndarray  # (F,) frames per file
    context: int
    future: int | None = None  # future frames per window; None: ``context`` (symmetric)

    @property
    def future_frames(self) -> int:
        return self.context if self.future is None else self.future

    @property
    def num_frames(self) -> int:
        return int(self.starts.shape[0])

    @property
    def width(self) -> int:
        return window_width(self.context, self.future)

    def file_slices(self) -> list[slice]:
        """Row ranges of each file in ``motion`` / ``starts``."""
        ends = np.cumsum(self.lengths)
        return [slice(int(e - n), int(e)) for e, n in zip(ends, self.lengths)]

    def file_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(N,) int32 indices of the first and of the last frame of each frame's file."""
        ends = np.cumsum(self.lengths)
        first = np.repeat(ends - self.lengths, self.lengths)
        return first.astype(np.int32), np.repeat(ends - 1, self.lengths).astype(np.int32)

    def file_features(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """(speech features, silence vector) of every file, read back out of ``padded``."""
        out, offset = [], 0
        for n in self.lengths:
            n = int(n)
            first = offset + self.context
            out.append((self.padded[first : first + n], self.padded[offset]))
            offset += n + self.context + self.future_frames
        return out


def build_windowed_set(
    names: list[str], items: list[dict[str, np.ndarray]], context: int, future: int | None = None
) -> WindowedSet:
    """Pad each file with its silence vector, concatenate, and record one window start per frame
    (``context`` past and ``future`` future frames per window; ``future=None``: ``context``)."""
    padded_parts, starts, offset = [], [], 0
    after = context if future is None else future
    for item in items:
        speech = item["speech"]
        padded_parts.append(pad_sequence(speech, item["silence"], context, future=future))
        starts.append(offset + np.arange(len(speech), dtype=np.int64))
        offset += len(speech) + context + after
    dim = items[0]["speech"].shape[1]
    motion_dim = items[0]["motion"].shape[1]
    return WindowedSet(
        names=tuple(names),
        padded=np.concatenate(padded_parts) if padded_parts else np.zeros((0, dim), np.float32),
        starts=np.concatenate(starts).astype(np.int32) if starts else np.zeros((0,), np.int32),
        motion=np.concatenate([i["motion"] for i in items])
        if items
        else np.zeros((0, motion_dim), np.float32),
        lengths=np.array([len(i["speech"]) for i in items], dtype=np.int64),
        context=context,
        future=future,
    )


def future_frames(data_config) -> int:
    """Future frames per window of a data config: ``data.future_context``, or ``data.context``
    where that is −1 (the paper's symmetric window, and every run recorded before the field)."""
    future = int(data_config.get("future_context", -1))
    return int(data_config.context) if future < 0 else future


def window_width(context: int, future: int | None = None) -> int:
    """Frames in one context window: ``context`` past + the current frame + ``future`` future
    frames (``None``: ``context``, the paper's 30 + 1 + 30)."""
    return context + 1 + (context if future is None else future)


def pad_rows(rows: np.ndarray, fill: np.ndarray, before: int, after: int) -> np.ndarray:
    """``rows`` (T, ...) with ``before`` / ``after`` copies of the row ``fill`` around them.

    The one padding primitive: files are padded with their silence features (training,
    evaluation, generation) and streams with the silence projections (streaming).
    """
    rows = np.asarray(rows)
    fill = np.asarray(fill, rows.dtype)[None, ...]
    return np.concatenate([np.repeat(fill, before, axis=0), rows, np.repeat(fill, after, axis=0)])


def pad_sequence(
    speech: np.ndarray,
    silence: np.ndarray,
    context: int,
    tail: int = 0,
    future: int | None = None,
) -> np.ndarray:
    """One file's features padded with ``context`` silence frames before and ``future + tail``
    after (``future=None``: ``context``; ``tail`` extra frames round a sequence up to a fixed
    compiled length)."""
    after = context if future is None else future
    return pad_rows(np.asarray(speech, np.float32), silence, context, after + tail)


def gather_windows(padded: jax.Array, starts: jax.Array, width: int) -> jax.Array:
    """``(B,)`` window starts → ``(B, width, D)`` windows, sliced inside jit (no materialised
    copy)."""
    offsets = jnp.arange(width, dtype=starts.dtype)
    return padded[starts[:, None] + offsets[None, :]]


def gather_runs(
    padded: jax.Array,
    starts: jax.Array,
    file_first: jax.Array,
    file_last: jax.Array,
    centres: jax.Array,
    run_length: int,
    width: int,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Runs of ``run_length`` consecutive windows, one around each of the ``(R,)`` training frames
    ``centres``, moved inside its file (``WindowedSet.file_bounds``), sliced inside jit.

    Returns ``frames`` (R, L, D), each run's L = run_length + width − 1 distinct padded frames;
    ``windows`` (R, run_length), the training frame of each window; and the masks of real frames
    (R, L) and real windows (R, run_length). Only a file shorter than ``run_length`` has unreal
    ones: its run's extra windows repeat its last frame and its extra frames its last padding
    row. No row outside the run's file is read.
    """
    lo, hi = file_first[centres], file_last[centres]
    first = jnp.clip(centres - (run_length - 1) // 2, lo, jnp.maximum(hi - run_length + 1, lo))
    real = jnp.minimum(hi - first + 1, run_length)[:, None]  # windows of the run in its file
    j = jnp.arange(run_length, dtype=centres.dtype)[None, :]
    rows = jnp.arange(run_length + width - 1, dtype=centres.dtype)[None, :]
    frame_rows = jnp.minimum(starts[first][:, None] + rows, (starts[hi] + width - 1)[:, None])
    windows = jnp.minimum(first[:, None] + j, hi[:, None])
    return padded[frame_rows], windows, rows < real + width - 1, j < real


# ----------------------------------------------------------------------------- the whole dataset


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
            _cut_segment(item, pair, audio.FPS)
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
