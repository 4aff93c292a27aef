"""Per-file features of a dataset: speech features, motion features and the silence vector of each
recording, extracted in worker processes and cached on disk under a key that hashes both files'
bytes and every setting, so a stale entry cannot match and a damaged one is recomputed.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import warnings
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm.auto import tqdm

from gesture_jax import audio, bvh, motion
from gesture_jax.errors import DatasetError
from gesture_jax.fileio import atomic_path
from gesture_jax.framerate import FPS

if TYPE_CHECKING:
    from gesture_jax.data import Pair

CACHE_VERSION = 1
_ITEM_KEYS = frozenset({"speech", "motion", "silence", "mismatch_s", "joint_names", "parents"})


def feature_settings(data_config) -> dict:
    settings = {
        "features": data_config.features,
        "faithful_mfcc": bool(data_config.faithful_mfcc),
        "fps": float(FPS),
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
    settings = feature_settings(data_config)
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
