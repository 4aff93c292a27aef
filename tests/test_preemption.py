"""SIGTERM and unshared work directories (issue 20): a training run, of one process or of two on
127.0.0.1, saves a checkpoint at the epoch after a SIGTERM, stops with one line and status 143,
and resumes bitwise; two processes given different work directories both stop within seconds
with one line naming theirs."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest
from helpers import (
    GESTURE_JAX,
    REPO,
    assert_states_equal,
    free_port,
    subprocess_env,
    tiny_config,
    tiny_flags,
)

from gesture_jax import run, train

pytestmark = [
    pytest.mark.usefixtures("no_loss_plots"),
    pytest.mark.xdist_group("processes"),  # conftest: one multi-process test at a time
]

# the SIGTERM is sent once the DAE stage is done, seconds before the speech stage's first epoch
# ends (it stops after epoch 1); a chunk of all its epochs: the stop comes at the next epoch, not
# the next regular checkpoint. Otherwise the tiny system (helpers.TINY) of test_reliability and
# test_distributed, whose compiled programs these runs reuse
EPOCHS = EVERY = 3
LONG = {"dae.epochs": 2, "speech.epochs": EPOCHS, "checkpoint_every": EVERY}
STOPPED = re.compile(
    r"error: (?P<dir>\S+): stopped by SIGTERM after epoch (?P<epoch>\d+) of (?P<of>\d+) "
    r"of stage (?P<stage>\w+), checkpoint saved; rerun the same command to resume"
)
TIMEOUT = 300
JAX_NOTICE = re.compile(r"W\d{4} [\d:.]+ +\d+ preemption_notifier\.cc:\d+\] SIGTERM caught")


def _train_command(work: Path, corpus: Path, seeds: int, *extra: str) -> list[str]:
    return [
        *GESTURE_JAX,
        "train",
        "--config",
        "configs/proposed.py:smoke",
        "--workdir",
        str(work),
        *tiny_flags(seeds=seeds, **LONG),
        f"--config.data.root={corpus}",
        *extra,
    ]


def _popen(command: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=subprocess_env(),
        cwd=REPO,
    )


def _sigterm_once_training(procs: list[subprocess.Popen], work: Path) -> None:
    """SIGTERM to every process (as ``scancel`` does) once the DAE stage is done."""
    done = work / "checkpoints" / "dae" / "2" / "gesture_jax_files.json"
    deadline = time.monotonic() + TIMEOUT
    while not done.exists():
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.05)
    for p in procs:
        os.kill(p.pid, signal.SIGTERM)


def _stopped_line(proc: subprocess.Popen, sent: float) -> re.Match:
    """The one line a SIGTERM-stopped run printed (status 143). The stop comes after the epoch in
    progress (:func:`_check_stopped`); the time bound leaves room for a compilation in progress
    on a loaded 2-core machine."""
    _, err = proc.communicate(timeout=TIMEOUT)
    assert time.monotonic() - sent < 150
    assert proc.returncode == 143, err[-3000:]
    # besides JAX's own log line from its preemption notifier (several processes)
    lines = [line for line in err.splitlines() if line.strip() and not JAX_NOTICE.match(line)]
    assert len(lines) == 1, err[-3000:]
    match = STOPPED.fullmatch(lines[0])
    assert match, lines[0]
    return match


def _check_stopped(match: re.Match, work: Path) -> tuple[str, int]:
    stage, epoch = match["stage"], int(match["epoch"])
    assert Path(match["dir"]) == (work / "checkpoints" / stage).absolute()
    assert stage == "speech" and 0 < epoch < EPOCHS and int(match["of"]) == EPOCHS
    saved = sorted(int(p.name) for p in (work / "checkpoints" / stage).iterdir() if p.is_dir())
    assert saved[-1] == epoch and saved == list(range(EVERY, epoch, EVERY)) + [epoch]
    return stage, epoch


@pytest.mark.slow
def test_sigterm_saves_stops_with_one_line_and_resumes_bitwise(rel_corpus, rel_trained, tmp_path):
    work = tmp_path / "W"
    proc = _popen(_train_command(work, rel_corpus, 1))
    _sigterm_once_training([proc], work)
    _check_stopped(_stopped_line(proc, time.monotonic()), work)
    resumed = train.fit(tiny_config(rel_corpus, **LONG), work, progress=False)
    # the reference: the same system trained uninterrupted (conftest; its checkpoints come every
    # epoch, which changes no state: the trainer makes one call per epoch whatever the chunk)
    assert_states_equal(resumed.states, rel_trained[1].states)


@pytest.mark.slow
def test_sigterm_stops_two_processes_at_the_same_epoch_and_resumes_bitwise(
    rel_corpus, rel_trained_two_seeds, tmp_path
):
    work = tmp_path / "W"

    def start(workdir: Path) -> list[subprocess.Popen]:
        coordinator = f"127.0.0.1:{free_port()}"
        return [
            _popen(
                _train_command(workdir, rel_corpus, 2, "--coordinator", coordinator)
                + ["--num-processes", "2", "--process-id", str(i)]
            )
            for i in range(2)
        ]

    procs = start(work)
    _sigterm_once_training(procs, work)
    sent = time.monotonic()
    matches = [_stopped_line(p, sent) for p in procs]
    assert matches[0].groups() == matches[1].groups()  # the same sync point on both
    _check_stopped(matches[0], work)
    # the same command again goes on from there (two processes: a speech-stage checkpoint of two
    # processes resumed in one is not bitwise the two-process run)
    for proc in start(work):
        _, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 0, err[-3000:]
    # the reference: the same system trained uninterrupted in one process (conftest): two processes
    # train it bit for bit as one (tests/test_distributed.py), and its checkpoint every epoch
    # changes no state (the trainer makes one call per epoch whatever the chunk)
    assert_states_equal(run.load_trained(work).states, rel_trained_two_seeds[1].states)


def test_two_processes_with_unshared_work_directories_both_stop_within_seconds(
    rel_corpus, tmp_path
):
    coordinator = f"127.0.0.1:{free_port()}"
    works = [tmp_path / f"W{i}" for i in range(2)]
    start = time.monotonic()
    procs = [
        _popen(
            _train_command(works[i], rel_corpus, 2, "--coordinator", coordinator)
            + ["--num-processes", "2", "--process-id", str(i)]
        )
        for i in range(2)
    ]
    for i, proc in enumerate(procs):
        _, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode == 2, err[-3000:]
        assert len(err.splitlines()) == 1, err[-3000:]
        assert err.startswith(f"error: {works[i]}: this work directory is not shared by the 2 ")
        assert list(works[i].iterdir()) == []  # nothing written there
    assert time.monotonic() - start < 90  # process start-up and the 10 s probe, not orbax's 600 s
