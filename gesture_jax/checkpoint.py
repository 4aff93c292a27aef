"""The one place that talks to orbax: per-stage checkpoints of stacked per-seed training states.

Checkpoints live under ``W/checkpoints/<stage>/<epoch>``; the step number is the count of epochs
completed. Restores use an abstract target (``jax.eval_shape`` of the state) so optax states come
back with their types, and a damaged latest checkpoint falls back to the previous good one.
"""
from __future__ import annotations

import logging
import warnings
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

log = logging.getLogger(__name__)


class StageCheckpoints:
    """Save/restore one training stage's stacked states, keeping the last few epochs."""

    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        """Epoch counts with a saved checkpoint, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, epoch: int, state: Any) -> None:
        """Save ``state`` as the checkpoint after ``epoch`` epochs (synchronously, atomically)."""
        self._manager.save(epoch, args=ocp.args.StandardSave(state), force=True)
        self._manager.wait_until_finished()

    def restore_latest(self, like: Any) -> tuple[int, Any] | None:
        """Restore the newest readable checkpoint shaped like ``like``; ``None`` if there is none.

        A checkpoint that cannot be read (e.g. a truncated file) is skipped with a warning and the
        previous one is tried.
        """
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like)
        for step in reversed(self.steps()):
            try:
                state = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
            except Exception as exc:  # orbax raises many types for damaged files
                warnings.warn(f"{self.directory / str(step)}: checkpoint unreadable ({type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:200] if str(exc) else ''}); trying an older one",
                              RuntimeWarning, stacklevel=2)
                continue
            return step, state
        return None

    def close(self) -> None:
        self._manager.close()
