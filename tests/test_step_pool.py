"""StepPool: steps log to their own files; a worker that dies becomes one WorkerDied line."""

import ctypes
import time

import pytest

from gesture_jax import cli
from gesture_jax.errors import WorkerDied
from gesture_jax.step_pool import StepPool


def test_steps_return_their_results_and_log_their_output(tmp_path):
    with StepPool(2, tmp_path / "logs", "rerun it") as pool:
        printed = pool.submit("say hello", print, "hello from a worker")
        slept = pool.submit("sleep", time.sleep, 0.01)
        assert printed.result() is None and slept.result() is None
    log = (tmp_path / "logs" / "say-hello.log").read_text()
    assert log.splitlines() == ["[step] started", "hello from a worker", "[step] finished"]


def test_a_crashed_worker_names_its_step_its_log_and_how_to_resume(tmp_path):
    with pytest.raises(WorkerDied) as caught:
        with StepPool(2, tmp_path / "logs", "rerun the command to resume") as pool:
            pool.submit("sleep", time.sleep, 0.01).result()
            pool.submit("read address zero", ctypes.string_at, 0).result()
    message = str(caught.value)
    assert message.startswith(str(tmp_path / "logs" / "read-address-zero.log") + ": ")
    assert "'read address zero' died (Segmentation fault)" in message
    assert message.endswith("rerun the command to resume") and "\n" not in message


def test_the_cli_prints_a_dead_worker_as_one_line_and_exits_1(capsys):
    def command():
        raise WorkerDied("logs/evaluate-baseline.log", "the worker died; rerun to resume")

    assert cli.run_reporting_errors(command) == 1
    err = capsys.readouterr().err
    assert err == "error: logs/evaluate-baseline.log: the worker died; rerun to resume\n"
