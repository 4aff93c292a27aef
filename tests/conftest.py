"""Shared fixtures: the real recorded samples beside the project (skipped when absent)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
REAL_DATA = REPO.parent / "shared" / "data" / "real"


_XLA_CACHE = pytest.StashKey[str]()


def pytest_configure(config):
    """Share compiled programs between tests that build identical training stages (in a
    temporary folder, removed when the session ends)."""
    import tempfile

    import jax

    config.stash[_XLA_CACHE] = tempfile.mkdtemp(prefix="gesture-jax-xla-")
    jax.config.update("jax_compilation_cache_dir", config.stash[_XLA_CACHE])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_unconfigure(config):
    import shutil

    shutil.rmtree(config.stash.get(_XLA_CACHE, ""), ignore_errors=True)


@pytest.fixture(scope="session")
def real_data() -> Path:
    """Folder with the licensed real samples (``../shared/data/real``); skip the test if missing."""
    if not (REAL_DATA / "067_Speech_2_x_1_0.wav").exists():
        pytest.skip("../shared/data/real is not present")
    return REAL_DATA


@pytest.fixture(scope="session")
def tiny_corpus(tmp_path_factory) -> Path:
    """A small synthetic corpus in the generic layout (shared by the training-level tests)."""
    from gesture_jax import synthetic

    return synthetic.write_corpus(
        tmp_path_factory.mktemp("corpus"),
        utterances=30,
        seed=3,
        min_seconds=3.0,
        max_seconds=5.0,
        test_fraction=0.2,
    )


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


@pytest.fixture(scope="session")
def trained_proposed(tiny_corpus, tmp_path_factory):
    """The proposed model trained with the smoke config (2 seeds) on the tiny corpus."""
    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("proposed")
    run = train.fit(smoke_config(tiny_corpus, seeds=2), workdir, progress=False)
    return workdir, run
