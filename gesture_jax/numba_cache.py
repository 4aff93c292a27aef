"""librosa with its numba kernels compiled once per cache, never by two processes at once.

librosa compiles its kernels with numba ``cache=True``; most are ``guvectorize``d with explicit
signatures, so they compile (or load from the on-disk cache) when their librosa module is first
imported, which ``melspectrogram`` and ``onset_strength`` already do. Two processes that compile
the same kernels for the first time at the same moment can leave index and object files that
disagree, and every later process that loads them jumps to address 0 (a segfault that persists
until the cache files are deleted). The demo's two workers, pytest-xdist workers, concurrent
``evaluate`` commands and ``serve`` all start that way on a fresh install.

:func:`librosa` is therefore the only way gesture-jax reaches librosa. On its first call in a
process it points numba's cache at a directory of gesture-jax's own (``NUMBA_CACHE_DIR`` when the
user set one, else ``$XDG_CACHE_HOME/gesture-jax/numba``), so a cache that another program
corrupted inside site-packages is never read, and, holding an exclusive ``flock`` on that
directory, imports librosa's numba modules and runs every kernel gesture-jax calls on a short
signal. The first process compiles and writes the cache; the others wait on the lock, then only
read complete files. After that the kernels live in the process and no further cache file is
written (``tests/test_numba_cache.py`` checks that the project's librosa paths write none).
"""

from __future__ import annotations

import fcntl
import functools
import os
import types
from pathlib import Path

import numpy as np

_LOCK_NAME = ".gesture-jax.lock"


def cache_dir() -> Path:
    """The numba cache directory gesture-jax uses (``NUMBA_CACHE_DIR`` wins when set)."""
    chosen = os.environ.get("NUMBA_CACHE_DIR")
    if chosen:
        return Path(chosen)
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "gesture-jax" / "numba"


def _exercise(librosa: types.ModuleType) -> None:
    """Every librosa path gesture-jax calls, in the dtypes it calls them with."""
    y = np.random.default_rng(0).standard_normal(4096).astype(np.float32)
    librosa.feature.melspectrogram(y=y.astype(np.float64), sr=16000, n_fft=2048, center=False)
    y = librosa.resample(y, orig_sr=16000, target_sr=30720)
    env = librosa.onset.onset_strength(y=y, sr=30720, hop_length=512)
    librosa.onset.onset_detect(onset_envelope=env, sr=30720, hop_length=512, units="time")
    librosa.feature.tempo(onset_envelope=env, sr=30720, hop_length=512)
    librosa.beat.beat_track(onset_envelope=env, sr=30720, hop_length=512, units="time")


@functools.cache
def librosa() -> types.ModuleType:
    """The librosa module, its numba kernels compiled or loaded under the cache lock."""
    import numba

    directory = cache_dir()
    directory.mkdir(parents=True, exist_ok=True)
    # read when each kernel is decorated (at import); the variable keeps it through numba's
    # config reloads and hands it to child processes
    os.environ.setdefault("NUMBA_CACHE_DIR", str(directory))
    numba.config.CACHE_DIR = str(directory)
    with open(directory / _LOCK_NAME, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            import librosa as module

            _exercise(module)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return module
