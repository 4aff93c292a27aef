"""Helpers the test files share: the tiny configs, the ``gesture-jax`` command and its
environment, state comparisons, the held-out APE, and the command-line assertions. Fixtures live
in conftest.py; inputs damaged in named ways in faults.py; the headless browser in browser.py."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import os
import shutil
import socket
import sys
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"
EXPERIMENTS = REPO / "experiments"
_SCRIPT = Path(sys.executable).with_name("gesture-jax")  # the console script of this environment
GESTURE_JAX = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "gesture_jax.cli"]


# ----------------------------------------------------------------------------- configs


def smoke_config(root: Path, model: str = "proposed", **overrides):
    """The smoke config pointed at ``root`` with dotted-key overrides (values already typed)."""
    from gesture_jax import config as config_lib

    config = config_lib.get_config(model, "smoke")
    config.data.root = str(root)
    for key, value in overrides.items():
        node = config
        *parents, leaf = key.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return config


# The tiny system the reliability and CLI tests train: 1 seed, 2 + 3 epochs, a checkpoint each
# epoch.
TINY = {
    "seeds": 1,
    "checkpoint_every": 1,
    "dae.epochs": 2,
    "speech.epochs": 3,
    "speech.hidden": 16,
    "dae.code_size": 8,
}


def tiny_config(root, **extra):
    return smoke_config(root, **{**TINY, **extra})


def tiny_sampled_config(root, **overrides):
    """The sampled variant at test sizes: 2 seeds, 8-wide encoder, 8-dim codes."""
    from gesture_jax import config as config_lib

    c = config_lib.get_config("proposed", "sampled")
    c.data.root = str(root)
    c.seeds = 2
    c.checkpoint_every = 4
    c.dae.code_size, c.dae.epochs, c.dae.batch_size = 8, 3, 32
    c.speech.hidden = 8
    c.sampling.cond, c.sampling.hidden, c.sampling.blocks = 8, 32, 1
    c.sampling.epochs, c.sampling.batch_size = 12, 8
    c.sampling.offsets = "std"  # two training files are too few chunks to whiten (refused)
    for key, value in overrides.items():
        group, leaf = key.split(".")
        c[group][leaf] = value
    return c


def tiny_flags(**extra) -> list[str]:
    """The tiny config as ``gesture-jax train`` flags (after ``--config proposed:smoke``)."""
    return [f"--config.{k}={v}" for k, v in {**TINY, **extra}.items()]


def load_experiment(name: str):
    """The module of ``experiments/<name>.py``, imported as its script would be (the experiments
    folder on ``sys.path`` for the helpers the scripts import, such as ``common``)."""
    if str(EXPERIMENTS) not in sys.path:
        sys.path.insert(0, str(EXPERIMENTS))
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", EXPERIMENTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ----------------------------------------------------------------------------- processes


def subprocess_env() -> dict:
    """Environment for ``gesture-jax`` subprocesses: share this session's compilation cache."""
    env = dict(os.environ)
    cache = jax.config.jax_compilation_cache_dir
    if cache:
        env["JAX_COMPILATION_CACHE_DIR"] = cache
        env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    return env


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ----------------------------------------------------------------------------- corpora and files


def first_train_name(corpus: Path) -> str:
    return json.loads((corpus / "split.json").read_text())["train"][0]


def copy_corpus(corpus: Path, dest: Path) -> Path:
    shutil.copytree(corpus, dest)
    return dest


def temp_files(root: Path) -> list[Path]:
    """Files left under a temporary name (fileio's ``.NAME.XXXX.tmp.EXT`` or orbax's ``*tmp*``)."""
    return [
        p for p in Path(root).rglob("*") if ".tmp" in p.name or "orbax-checkpoint-tmp" in p.name
    ]


# ----------------------------------------------------------------------------- comparisons


def assert_states_equal(a: dict, b: dict) -> None:
    """Bitwise equality of every array of every stage's stacked states."""
    assert a.keys() == b.keys()
    for stage in a:
        la, lb = jax.tree_util.tree_leaves(a[stage]), jax.tree_util.tree_leaves(b[stage])
        assert len(la) == len(lb)
        for x, y in zip(la, lb):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=stage)


def tree_max_diff(a, b) -> float:
    return max(
        float(jnp.max(jnp.abs(x - y)))
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))
    )


def held_out_ape(run):
    """Held-out APE of every seed and of the static mean pose (training mean)."""
    from gesture_jax import data as data_lib
    from gesture_jax import generate, metrics, motion

    dataset = data_lib.load_dataset(run.config.data, None)
    test, train_set = dataset.splits["test"], dataset.splits["train"]
    predictor = generate.Predictor(run)
    mean_pose = motion.positions_from_features(train_set.motion).mean(axis=0)
    gts, preds = [], []
    for sl, (start, n) in zip(test.file_slices(), _padded_ranges(test)):
        speech = test.padded[start + test.context : start + test.context + n]
        silence = test.padded[start]
        preds.append(predictor.positions(speech, silence))
        gts.append(motion.positions_from_features(test.motion[sl]))
    seed_apes = [
        np.mean([metrics.ape(g, p[s]) for g, p in zip(gts, preds)])
        for s in range(predictor.num_seeds)
    ]
    static = np.mean([metrics.ape(g, np.broadcast_to(mean_pose, g.shape)) for g in gts])
    return np.array(seed_apes), static


def _padded_ranges(ws):
    offset = 0
    for n in ws.lengths:
        yield offset, int(n)
        offset += int(n) + 2 * ws.context


# ----------------------------------------------------------------------------- the command line


def run_cli(capfd, *argv) -> tuple[int, str, str]:
    """``gesture-jax ARGV`` in this process: (exit status, stdout, stderr) at the descriptor
    level."""
    from gesture_jax import cli

    capfd.readouterr()
    rc = cli.main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return rc, out, err


def assert_error_line(rc: int, err: str, *fragments: str) -> str:
    """Exit 2 and one ``error: `` line on stderr containing every fragment (the file, the
    problem)."""
    assert "Traceback" not in err, err
    assert rc == 2, (rc, err)
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])
    return lines[0]


def assert_within(got: np.ndarray, expected: np.ndarray, bound: np.ndarray) -> None:
    """Elementwise ``|got − expected| ≤ bound`` (a derived bound, e.g. float32 rounding), with
    the worst excess and where it is when it fails."""
    assert got.shape == expected.shape == np.shape(bound)
    excess = np.abs(np.asarray(got, np.float64) - expected) - bound
    worst = np.unravel_index(np.argmax(excess), excess.shape)
    assert excess[worst] <= 0, f"|difference| exceeds its bound by {excess[worst]:.3g} at {worst}"


@contextlib.contextmanager
def running(server):
    """A ``serve.GestureServer`` listening on a free loopback port in a thread; yields its
    ws:// URL."""
    started, holder = threading.Event(), {}

    def main():
        loop = asyncio.new_event_loop()
        holder["loop"] = loop

        async def go():
            holder["ws"] = await server.serve("127.0.0.1", 0)
            started.set()
            await holder["ws"].wait_closed()

        loop.run_until_complete(go())
        loop.close()

    thread = threading.Thread(target=main, daemon=True)
    thread.start()
    assert started.wait(120)
    try:
        yield f"ws://127.0.0.1:{server.port}"
    finally:
        holder["loop"].call_soon_threadsafe(holder["ws"].close)
        thread.join(30)
