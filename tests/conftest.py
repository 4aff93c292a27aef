"""Shared fixtures: the real recorded samples beside the project (skipped when absent), the
trained tiny systems, and the headless browser. The plain helpers are in helpers.py, faults.py and
browser.py.

README's test command runs the tests in one pytest-xdist worker per core (``-n auto --dist
loadgroup``); the tests that start several training processes (``xdist_group("processes")``) run
one at a time in one worker, so their time bounds meet at most one other test's load. The tests
that use one of the expensive fixtures below (trained systems, exact gains) run in one worker too
(pytest_collection_modifyitems), so each is built once per session, not once per worker."""

from __future__ import annotations

from pathlib import Path

import pytest

# the helper modules' assertions report their operands as a test's own do
pytest.register_assert_rewrite("helpers", "faults", "browser")

from browser import DevTools  # noqa: E402
from helpers import REAL_DATA, smoke_config, tiny_config  # noqa: E402

# Caches the session shares (its pytest-xdist workers and subprocesses too): JAX's persistent
# compilation cache, and the extracted features of the work directories (gesture_jax.workdir:
# the runs of one corpus extract it once). Each is the folder its variable names, else a
# temporary folder made (and removed) by the session that finds the variable unset and sets it.
CACHE_VARIABLE = "GESTURE_JAX_TEST_XLA_CACHE"
_OWN_CACHES = pytest.StashKey[list]()


def _session_folder(config, variable: str, prefix: str) -> str:
    import os
    import tempfile

    if not os.environ.get(variable):
        os.environ[variable] = tempfile.mkdtemp(prefix=prefix)
        config.stash.setdefault(_OWN_CACHES, []).append(variable)
    return os.environ[variable]


def pytest_configure(config):
    """Share compiled programs between tests (and workers) that build identical programs, and
    extracted features between work directories on one corpus."""
    import jax

    from gesture_jax.workdir import FEATURE_CACHE_VARIABLE

    cache = _session_folder(config, CACHE_VARIABLE, "gesture-jax-xla-")
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    _session_folder(config, FEATURE_CACHE_VARIABLE, "gesture-jax-features-")


def pytest_unconfigure(config):
    import os
    import shutil

    for variable in config.stash.get(_OWN_CACHES, []):
        shutil.rmtree(os.environ.pop(variable), ignore_errors=True)


# Fixtures that train or differentiate whole fits (tens of CPU seconds each): every test using
# one, directly or through another fixture, joins the xdist group named after it, so one worker
# builds it. Without the group ``--dist loadgroup`` hands such tests out one by one, and both
# workers build it.
EXPENSIVE = (
    "trained_proposed",
    "rel_trained",
    "sampled_run",
    "table1_out",
    "short_mixed",  # tests/test_rigid.py: the gain and 2,305 float64 fits
    "stretched_mixed",  # tests/test_rigid.py: the gain
    "short_future",  # tests/test_future_context.py: a trained run
)


def pytest_collection_modifyitems(items):
    """Group the tests of each expensive fixture (a test in a group already keeps its group)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            shared = next((f for f in EXPENSIVE if f in item.fixturenames), None)
            if shared is not None:
                item.add_marker(pytest.mark.xdist_group(shared))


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


@pytest.fixture(scope="session")
def trained_proposed(tiny_corpus, tmp_path_factory):
    """The proposed model trained with the smoke config (2 seeds) on the tiny corpus."""
    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("proposed")
    run = train.fit(smoke_config(tiny_corpus, seeds=2), workdir, progress=False)
    return workdir, run


@pytest.fixture
def no_loss_plots(monkeypatch):
    """In-process training skips redrawing loss.png after every epoch: with checkpoint_every=1 it is
    most of a tiny run's CPU time, and the tests using this fixture never look at it."""
    from gesture_jax import train

    monkeypatch.setattr(train, "plot_losses", lambda *args, **kwargs: None)


@pytest.fixture(scope="session")
def rel_corpus(tmp_path_factory) -> Path:
    """Four 2.5-3.5 s utterances: train 2, dev 1, test 1."""
    from gesture_jax import synthetic

    return synthetic.write_corpus(
        tmp_path_factory.mktemp("rel_corpus"),
        utterances=4,
        seed=1,
        min_seconds=2.5,
        max_seconds=3.5,
        dev_fraction=0.25,
        test_fraction=0.25,
    )


@pytest.fixture(scope="session")
def rel_trained(rel_corpus, tmp_path_factory):
    """The tiny system trained without interruption: (workdir, TrainedRun)."""
    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("rel_reference")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        return workdir, train.fit(tiny_config(rel_corpus), workdir, progress=False)


@pytest.fixture(scope="session")
def rel_trained_two_seeds(rel_corpus, tmp_path_factory):
    """The tiny system with 2 seeds trained without interruption in this one process: (workdir,
    TrainedRun), the reference of the two-process runs (tests/test_distributed.py,
    tests/test_preemption.py)."""
    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("rel_reference_two_seeds")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        return workdir, train.fit(tiny_config(rel_corpus, seeds=2), workdir, progress=False)


@pytest.fixture(scope="session")
def sampled_run(rel_corpus, tmp_path_factory):
    """The sampled model (helpers.tiny_sampled_config) trained on the tiny corpus: (workdir,
    TrainedRun); tests/test_sampling.py, test_streaming.py and test_serve.py share it."""
    from helpers import tiny_sampled_config

    from gesture_jax import train

    workdir = tmp_path_factory.mktemp("sampled")
    with pytest.MonkeyPatch.context() as mp:  # no loss.png (no_loss_plots)
        mp.setattr(train, "plot_losses", lambda *args, **kwargs: None)
        return workdir, train.fit(tiny_sampled_config(rel_corpus), workdir, progress=False)


@pytest.fixture
def browser(tmp_path):
    """A headless Chromium (tests/browser.py), closed after the test."""
    devtools = DevTools(tmp_path / "profile")
    yield devtools
    devtools.close()
