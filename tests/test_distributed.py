"""Training over several processes (issue 12): two CPU processes on 127.0.0.1, joined by
``jax.distributed`` and exchanging data through gloo, train the tiny system with its 2 seeds
split over them (one seed per process).

One scenario, shared by the tests below: both processes run ``gesture-jax train --coordinator
...`` and are killed (SIGKILL) right after the first checkpoint; both are started again (through
``train.fit``, which must return the same run on each) and finish. Its checkpoints, written by two
processes, are then restored here in one, and a copy of the killed work directory is finished
here by one process.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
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

from gesture_jax import checkpoint, cli, run, train

pytestmark = [
    pytest.mark.usefixtures("no_loss_plots"),
    pytest.mark.xdist_group("processes"),  # conftest: one multi-process test at a time
    pytest.mark.skipif(
        not hasattr(jax.config, "jax_cpu_collectives_implementation"),
        reason="this jax has no gloo CPU collectives (jax_cpu_collectives_implementation)",
    ),
]

SEEDS = 2
TIMEOUT = 300  # seconds a 2-process run may take on a loaded 2-core machine

# ``train.fit`` in one of two processes; prints the digest of the run it returns, per stage
_FIT = """
import sys
from gesture_jax import checkpoint, config, distributed
argv, overrides = config.split_overrides(sys.argv[1:])
coordinator, process_id, workdir = argv
distributed.initialize(coordinator, 2, int(process_id), timeout_s=120)
from gesture_jax import train
trained = train.fit(config.resolve("configs/proposed.py:smoke", overrides), workdir, progress=False)
for name, states in trained.states.items():
    print("DIGEST", name, checkpoint.state_digest(states), flush=True)
"""


def _start(command, logs: Path) -> list[subprocess.Popen]:
    """Processes 0 and 1 running ``command(coordinator, process id)``, output to ``logs``.{0,1}.

    They share this session's compilation cache (the second run compiles nothing).
    """
    coordinator = f"127.0.0.1:{free_port()}"
    procs = []
    for i in range(2):
        with open(f"{logs}.{i}", "w") as out:
            procs.append(
                subprocess.Popen(
                    command(coordinator, i),
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    env=subprocess_env(),
                    cwd=REPO,
                )
            )
    return procs


def _finish(procs: list[subprocess.Popen], logs: Path) -> list[str]:
    """Wait for both processes; their outputs (each must have exited 0)."""
    for p in procs:
        p.wait(timeout=TIMEOUT)
    outputs = [Path(f"{logs}.{i}").read_text() for i in range(2)]
    for p, out in zip(procs, outputs):
        assert p.returncode == 0, out[-3000:]
    return outputs


@pytest.fixture(scope="module")
def one_process(rel_trained_two_seeds):
    """The reference: the tiny system with 2 seeds trained in this one process (conftest)."""
    assert rel_trained_two_seeds[1].config.seeds == SEEDS
    return rel_trained_two_seeds[1]


@pytest.fixture(scope="module")
def two_processes(rel_corpus, tmp_path_factory):
    """Two processes killed after their first checkpoint, then rerun to the end.

    Returns (work directory, copy of it as the kill left it, the resumed processes' outputs).
    """
    tmp = tmp_path_factory.mktemp("two_processes")
    work, flags = tmp / "W", [*tiny_flags(seeds=SEEDS), f"--config.data.root={rel_corpus}"]
    train_cli = lambda coordinator, i: [
        *GESTURE_JAX,
        "train",
        "--config",
        "configs/proposed.py:smoke",
        "--workdir",
        str(work),
        *flags,
        *("--coordinator", coordinator, "--num-processes", "2", "--process-id", str(i)),
    ]
    procs = _start(train_cli, tmp / "killed")
    first = work / "checkpoints" / "dae" / "1" / "gesture_jax_files.json"
    deadline = time.monotonic() + TIMEOUT
    while not first.exists() and time.monotonic() < deadline:
        assert all(p.poll() is None for p in procs), Path(f"{tmp}/killed.0").read_text()[-3000:]
        time.sleep(0.05)
    for p in procs:
        os.kill(p.pid, signal.SIGKILL)
    for p in procs:
        p.wait(timeout=60)
    assert first.exists() and [p.returncode for p in procs] == [-signal.SIGKILL] * 2
    assert not (work / "checkpoints" / "speech" / "3").exists()  # killed before the end
    killed = shutil.copytree(work, tmp / "killed_copy")

    fit = lambda coordinator, i: [
        sys.executable,
        "-c",
        _FIT,
        coordinator,
        str(i),
        str(work),
        *flags,
    ]
    outputs = _finish(_start(fit, tmp / "resumed"), tmp / "resumed")
    return work, killed, outputs


def test_two_processes_resumed_after_a_kill_train_like_one(one_process, two_processes):
    work, _, outputs = two_processes
    restored = run.load_trained(work)  # checkpoints written by two processes, read by one
    # bit for bit: each process steps through its seed as one process steps through both
    assert_states_equal(restored.states, one_process.states)
    # fit returned the same run on both processes: the one the checkpoints hold
    digests = [
        sorted(line for line in out.splitlines() if line.startswith("DIGEST")) for out in outputs
    ]
    expected = sorted(
        f"DIGEST {stage} {checkpoint.state_digest(restored.states[stage])}"
        for stage in ("dae", "speech")
    )
    assert digests == [expected, expected]
    # process 0 alone wrote the run's files
    assert (work / "metrics.jsonl").read_text().count("\n") == 2 + 3
    assert sorted(p.name for p in (work / "checkpoints" / "speech").iterdir()) == ["1", "2", "3"]


def test_a_checkpoint_of_two_processes_resumes_in_one(one_process, two_processes, rel_corpus):
    _, killed, _ = two_processes
    finished = train.fit(tiny_config(rel_corpus, seeds=SEEDS), killed, progress=False)
    assert_states_equal(finished.states, one_process.states)


# ----------------------------------------------------------------------------- bad flags


def _train(tmp_path: Path, *flags: str) -> subprocess.Popen:
    return subprocess.Popen(
        [*GESTURE_JAX, "train", "--config", "configs/proposed.py:smoke"]
        + ["--workdir", str(tmp_path / "W"), *flags],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=subprocess_env(),
        cwd=REPO,
    )


def _error(proc: subprocess.Popen) -> str:
    """The one ``error:`` line a failed command printed (status 2, nothing else on stderr)."""
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err[-3000:]
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err[-3000:]
    return err.strip()


@pytest.mark.parametrize(
    "flags, message",
    [
        (("--num-processes", "2", "--process-id", "1"), "train: --coordinator, --num-processes"),
        (
            ("--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"),
            "--process-id: must be in 0..1 for --num-processes 2, got 2",
        ),
        (
            ("--coordinator", "localhost", "--num-processes", "2", "--process-id", "0"),
            "--coordinator: expected HOST:PORT",
        ),
        (
            ("--coordinator", "h:1", "--num-processes", "2", "--process-id", "0")
            + ("--coordinator-timeout", "0"),
            "--coordinator-timeout: must be at least 1 second",
        ),
    ],
)
def test_bad_process_flags_are_one_error_line(capfd, tmp_path, flags, message):
    """Refused before JAX is touched (so in this process, which stays a one-process JAX)."""
    config = f"{REPO / 'configs' / 'proposed.py'}:smoke"
    argv = ["train", "--config", config, "--workdir", str(tmp_path / "W")]
    capfd.readouterr()
    assert cli.main([*argv, *flags]) == 2
    err = capfd.readouterr().err
    assert err.startswith(f"error: {message}") and len(err.splitlines()) == 1, err
    assert not (tmp_path / "W").exists() and jax.process_count() == 1


def test_an_unreachable_coordinator_is_one_error_line_after_the_timeout(tmp_path):
    port = free_port()  # nobody listens there
    flags = ("--num-processes", "2", "--process-id", "1", "--coordinator-timeout", "2")
    start = time.monotonic()
    line = _error(_train(tmp_path, "--coordinator", f"127.0.0.1:{port}", *flags))
    assert line.startswith(f"error: --coordinator 127.0.0.1:{port}: not all 2 processes joined")
    assert time.monotonic() - start < 60 and not (tmp_path / "W").exists()


def test_processes_started_with_different_process_counts_both_stop(tmp_path):
    coordinator = f"127.0.0.1:{free_port()}"
    procs = [
        _train(tmp_path, "--coordinator", coordinator, "--num-processes", n, "--process-id", i)
        for n, i in (("2", "0"), ("3", "1"))
    ]
    for proc in procs:
        assert "error: --num-processes: the 2 processes that joined" in _error(proc)
