"""numba_cache: librosa's kernels compiled under a lock in gesture-jax's own cache directory."""

import json
import os
import subprocess
import sys
import time

import pytest

from gesture_jax import numba_cache

# every librosa path of the project (the spectrogram feature, both audio-beat presets; the MFCCs
# and prosody use none), at two sample rates and both sample dtypes: run under the cache lock
# after numba_cache.librosa(), so only these calls could write cache files
PATHS = """
import fcntl, json, os, sys, time
from pathlib import Path
import numpy as np
from gesture_jax import audio, metrics, numba_cache
numba_cache.librosa()
time.sleep(max(0.0, float(os.environ.get("START_AT", "0")) - time.time()))
directory = numba_cache.cache_dir()
with open(directory / numba_cache._LOCK_NAME, "a") as lock:
    fcntl.flock(lock, fcntl.LOCK_EX)
    before = sorted(str(p) for p in directory.rglob("*") if p.is_file())
    for sr in (16000, 44100):
        t = np.arange(sr) / sr
        for dtype in (np.float32, np.float64):
            x = (0.5 * np.sin(2 * np.pi * 150 * t) * (np.sin(2 * np.pi * 2 * t) > 0)).astype(dtype)
            audio.features(x, sr, "spectro")
            metrics.audio_beats(x, sr)
            metrics.audio_beats(x, sr, preset="aist")
    after = sorted(str(p) for p in directory.rglob("*") if p.is_file())
print(json.dumps({"cache": str(directory), "new_files": sorted(set(after) - set(before)),
                  "numba_cache_dir": __import__("numba").config.CACHE_DIR}))
"""


# a first use of librosa at a given moment: what the demo's workers and xdist workers do
FIRST_USE = """
import os, time
from gesture_jax import numba_cache
time.sleep(max(0.0, float(os.environ["START_AT"]) - time.time()))
numba_cache.librosa()
"""


def _first_use(env: dict) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", FIRST_USE], env=env, stderr=subprocess.PIPE)


def test_cache_dir_honours_numba_cache_dir_then_xdg(monkeypatch, tmp_path):
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "numba"))
    assert numba_cache.cache_dir() == tmp_path / "numba"
    monkeypatch.delenv("NUMBA_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert numba_cache.cache_dir() == tmp_path / "xdg" / "gesture-jax" / "numba"


@pytest.mark.slow
def test_concurrent_first_calls_on_a_fresh_cache_leave_a_cache_that_loads(tmp_path):
    """Issue 30's failure: concurrent first compilations corrupted the cache for every later
    process. Here three processes start at once on an empty cache, then one more loads it and
    runs every librosa path of the project: compiled inside the lock, they write no cache file."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path), START_AT=str(time.time() + 2))
    first = [_first_use(env) for _ in range(3)]
    outcomes = [(p.wait(), p.stderr.read().decode()[-2000:]) for p in first]
    env["START_AT"] = "0"
    later = subprocess.run([sys.executable, "-c", PATHS], env=env, capture_output=True, text=True)
    assert [code for code, _ in outcomes] == [0, 0, 0], outcomes
    assert later.returncode == 0, later.stderr[-2000:]
    report = json.loads(later.stdout.splitlines()[-1])
    assert report["new_files"] == [] and report["numba_cache_dir"] == report["cache"]
    assert any(tmp_path.rglob("*.nbi")), "the kernels were cached in NUMBA_CACHE_DIR"
