"""A process pool of named steps, each writing its output to its own log, where a worker that
dies becomes one line (:class:`gesture_jax.errors.WorkerDied`) instead of a traceback.

A crash in a worker (a segfault in a compiled library, the out-of-memory killer) breaks a
``ProcessPoolExecutor``: every pending future raises ``BrokenProcessPool``, which says neither
which step died nor where to look. Here each step runs with file descriptors 1 and 2 and the
fault handler pointed at ``<logs>/<step>.log`` between two marker lines, so the parent can name
the step that had started and not finished, and the fatal error its fault handler wrote.
"""

from __future__ import annotations

import contextlib
import faulthandler
import multiprocessing
import os
import re
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from gesture_jax.errors import WorkerDied

_STARTED, _FINISHED = "[step] started", "[step] finished"
_FATAL = re.compile(r"Fatal Python error: ([^\n]+)")


@contextlib.contextmanager
def _output_to(log: Path):
    """File descriptors 1 and 2 and the fault handler of this process go to ``log`` (appended)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(log, "a") as out:
        os.dup2(out.fileno(), 1)
        os.dup2(out.fileno(), 2)
        faulthandler.enable(file=out)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            faulthandler.disable()
            for fd, copy in zip((1, 2), saved):
                os.dup2(copy, fd)
                os.close(copy)


def _step(log: Path, function, *args):
    """Run one step in a worker, its output in ``log`` between the two markers."""
    with _output_to(log):
        print(_STARTED, flush=True)
        result = function(*args)
        print(_FINISHED, flush=True)
    return result


def _read(path: Path) -> str:
    return path.read_text(errors="replace") if path.is_file() else ""


class StepPool:
    """``with StepPool(workers, logs, rerun) as pool: pool.submit(name, function, *args)``.

    Workers are spawned (never forked: JAX and numba threads do not survive a fork). On a dead
    worker the ``with`` block raises :class:`WorkerDied` naming the step, its log and ``rerun``
    (what the user does next).
    """

    def __init__(self, workers: int, logs: Path, rerun: str):
        self.logs, self.rerun = Path(logs), rerun
        self.logs.mkdir(parents=True, exist_ok=True)
        self.steps: dict[str, Path] = {}
        self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, name: str, function, *args) -> Future:
        log = self.logs / f"{re.sub(r'[^A-Za-z0-9_.-]+', '-', name)}.log"
        log.write_text("")
        self.steps[name] = log
        return self._pool.submit(_step, log, function, *args)

    def __enter__(self) -> StepPool:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        self._pool.shutdown(wait=True, cancel_futures=kind is not None)
        if kind is not None and issubclass(kind, BrokenProcessPool):
            raise self.died() from None

    def died(self) -> WorkerDied:
        """The step that crashed (its fault handler wrote a fatal error), else every step that
        had not finished (a worker killed outright writes nothing)."""
        logs = {name: _read(log) for name, log in self.steps.items()}
        unfinished = {name: text for name, text in logs.items() if _FINISHED not in text}
        crashed = {n: m for n, text in unfinished.items() if (m := _FATAL.search(text))}
        if crashed:
            name, match = next(iter(crashed.items()))
            what = f"the worker process running '{name}' died ({match.group(1).strip()})"
        else:
            name = next(iter(unfinished), next(iter(self.steps)))
            running = " or ".join(f"'{n}'" for n in unfinished) or f"'{name}'"
            what = f"a worker process died while running {running}"
        return WorkerDied(self.steps[name], f"{what}; {self.rerun}")
