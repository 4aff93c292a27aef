"""Typed errors a user can cause, each naming the file (or flag) and the problem.

``str(err)`` is ``"<file>: <what is wrong>"``; the CLI prints ``error: <str(err)>`` and exits 2.
"""

from __future__ import annotations

import os


class GestureError(Exception):
    """Base class: a problem with something the user handed us (not a bug in gesture-jax)."""

    def __init__(self, path: str | os.PathLike | None, problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}" if self.path is not None else problem)

    def __reduce__(self):
        """Pickle by (path, problem), so the error crosses a process pool unchanged."""
        return type(self), (self.path, self.problem)


class AudioError(GestureError):
    """Unreadable, empty, non-finite or too-short audio."""


class BvhError(GestureError):
    """Malformed BVH file or a skeleton that does not match."""


class DatasetError(GestureError):
    """Missing pairs, empty splits, missing folders, mismatched lengths."""


class ConfigError(GestureError):
    """Unknown key, wrong type or impossible value in a config."""


class WorkdirError(GestureError):
    """A work directory with no trained run, or one made by a different config."""


class UsageError(GestureError):
    """A malformed command line (unknown flag, missing argument); names the (sub)command."""


class TrainingDivergedError(GestureError):
    """A non-finite loss during training (names the stage, epoch and seed)."""


class Preempted(Exception):
    """Not a mistake: training stopped on SIGTERM after saving a checkpoint; ``str(err)`` is
    ``"<checkpoint folder>: <what was saved>"``. The CLI prints it as one line and exits 143."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path, self.problem = os.fspath(path), problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        return type(self), (self.path, self.problem)


class WorkerDied(Exception):
    """Not a mistake: a worker process of a multi-process command ended abruptly (a crash, the
    out-of-memory killer). ``str(err)`` is ``"<worker log>: <which step died; how to resume>"``.
    The CLI prints it as one line and exits 1."""

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path, self.problem = os.fspath(path), problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        return type(self), (self.path, self.problem)
