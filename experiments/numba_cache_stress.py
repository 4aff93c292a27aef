"""Stress check of librosa's numba cache: N processes make their first librosa calls at the same
moment on a fresh cache, then one more process makes the same calls on the cache they left.

Each child runs every librosa path gesture-jax has (the spectrogram feature and both audio-beat
presets). A trial fails when any process exits non-zero (a corrupted cache segfaults, exit -11).
``--pythonpath`` runs another checkout's gesture-jax (e.g. a worktree of the old code) in the
children. Results are merged into the JSON under ``--label``.

    python experiments/numba_cache_stress.py --label new --trials 20 --workers 4
    git worktree add /tmp/old efcfbec
    python experiments/numba_cache_stress.py --label old --pythonpath /tmp/old --trials 8
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RESULTS = Path(__file__).parent / "results" / "numba_cache_stress.json"

CHILD = """
import os, sys, time
import numpy as np
import gesture_jax
from gesture_jax import audio, metrics
rng = np.random.default_rng(0)
t = np.arange(3 * 16000) / 16000
signal = 0.5 * (np.sin(2 * np.pi * 150 * t) * (np.sin(2 * np.pi * 2 * t) > 0)).astype(np.float32)
signal += 0.01 * rng.standard_normal(len(t)).astype(np.float32)
time.sleep(max(0.0, float(os.environ["STRESS_START_AT"]) - time.time()))
audio.spectrogram(signal, 16000)
metrics.audio_beats(signal, 16000)
metrics.audio_beats(signal, 16000, preset="aist")
print(gesture_jax.__file__)
"""


def _start(env: dict, cwd: str) -> subprocess.Popen:
    """A child in ``cwd`` (not the repository: ``-c`` puts the working directory first on the path,
    which would shadow ``--pythonpath``)."""
    return subprocess.Popen(
        [sys.executable, "-c", CHILD],
        env=env,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )


def trial(workers: int, pythonpath: str | None) -> dict:
    """One trial on a fresh cache: exit codes of the concurrent first calls and of the one after."""
    with tempfile.TemporaryDirectory(prefix="numba-stress-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, STRESS_START_AT=str(time.time() + 3.0))
        if pythonpath:
            env["PYTHONPATH"] = pythonpath
        children = [_start(env, cache) for _ in range(workers)]
        outputs = [child.communicate() for child in children]
        first = [child.returncode for child in children]
        env["STRESS_START_AT"] = "0"
        after = _start(env, cache)
        outputs.append(after.communicate())
    errors = [e.decode().strip().splitlines()[-1] for _, e in outputs if e.strip()]
    return {
        "concurrent_exit_codes": first,
        "after_exit_code": after.returncode,
        "failed": any(first) or after.returncode != 0,
        "gesture_jax": sorted({o.decode().strip() for o, _ in outputs if o.strip()}),
        "last_error_lines": errors,
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", required=True, help="e.g. 'old' or 'new'")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--workers", type=int, default=4, help="concurrent first calls")
    parser.add_argument("--pythonpath", help="a checkout whose gesture_jax the children import")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    started = time.time()
    trials = []
    for i in range(args.trials):
        trials.append(trial(args.workers, args.pythonpath))
        print(f"[{args.label}] trial {i + 1}/{args.trials}: {trials[-1]}", flush=True)
        record = {
            "command": " ".join(["python", "experiments/numba_cache_stress.py", *sys.argv[1:]]),
            "workers": args.workers,
            "trials": len(trials),
            "failed_trials": sum(t["failed"] for t in trials),
            "wall_s": round(time.time() - started, 1),
            "per_trial": trials,
        }
        _merge(args.out, args.label, record)  # after every trial: a long run keeps what it has
    print(json.dumps({k: v for k, v in record.items() if k != "per_trial"}))


def _merge(path: Path, label: str, record: dict) -> None:
    results = json.loads(path.read_text()) if path.is_file() else {}
    results[label] = record
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(results, indent=1) + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    main()
