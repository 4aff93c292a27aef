"""The one place that talks to orbax: per-stage checkpoints of stacked per-seed training states.

Checkpoints live under ``W/checkpoints/<stage>/<epoch>``; the step number is the count of epochs
completed. Restores use an abstract target (``jax.eval_shape`` of the state) so optax states come
back with their types, and a damaged latest checkpoint falls back to the previous good one.

orbax notices a truncated or missing file, but not flipped bytes inside a compressed chunk (they
can decode to wrong numbers), so every checkpoint also records a SHA-256 of its arrays in its
orbax metadata and a restore whose arrays do not hash to it counts as damaged.
"""
from __future__ import annotations

import hashlib
import logging
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gesture_jax.errors import WorkdirError

log = logging.getLogger(__name__)

_DIGEST_KEY = "gesture_jax_sha256"


def state_digest(state: Any) -> str:
    """SHA-256 of every array of a pytree (tree structure, dtypes, shapes and bytes)."""
    h = hashlib.sha256()
    leaves, treedef = jax.tree_util.tree_flatten(state)
    h.update(str(treedef).encode())
    for leaf in leaves:
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class StageCheckpoints:
    """Save/restore one training stage's stacked states, keeping the last few epochs."""

    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        # cleanup_tmp_directories: a save killed half-way leaves an uncommitted temporary folder
        # (never listed as a step); remove it when the next run opens the stage.
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False,
                                               cleanup_tmp_directories=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        """Epoch counts with a saved checkpoint, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, epoch: int, state: Any) -> None:
        """Save ``state`` as the checkpoint after ``epoch`` epochs (synchronously, atomically).

        An existing checkpoint of the same epoch (one :meth:`restore_latest` skipped as unreadable)
        is replaced: orbax refuses to save over a step, which would stop a resumed run.
        """
        if epoch in self._manager.all_steps():
            self._manager.delete(epoch)
        self._manager.save(epoch, args=ocp.args.StandardSave(state), force=True,
                           custom_metadata={_DIGEST_KEY: state_digest(state)})
        self._manager.wait_until_finished()

    def _expected_digest(self, step: int) -> str | None:
        try:
            custom = self._manager.metadata(step).custom_metadata or {}
        except Exception:  # unreadable metadata: the arrays themselves may still be fine
            return None
        return custom.get(_DIGEST_KEY)

    def restore_latest(self, like: Any) -> tuple[int, Any] | None:
        """Restore the newest readable checkpoint shaped like ``like``; ``None`` if there is none.

        A checkpoint that cannot be read (e.g. a truncated file) or whose arrays do not match the
        SHA-256 recorded when it was saved is skipped with a warning and the previous one is tried.
        If there are checkpoints but none can be restored (all damaged, or written for a different
        model, e.g. by another config or gesture-jax version) this is a :class:`WorkdirError`:
        silently starting over would overwrite them.
        """
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, like)
        steps, reasons = self.steps(), []
        for step in reversed(steps):
            try:
                state = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
                expected = self._expected_digest(step)
                if expected is not None and state_digest(state) != expected:
                    raise ValueError("array contents do not match the checksum recorded at save time")
            except Exception as exc:  # orbax raises many types for damaged files
                reason = f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
                reasons.append(reason)
                if step != steps[0]:
                    warnings.warn(f"{self.directory / str(step)}: checkpoint unreadable ({reason}); trying an "
                                  "older one (this one will be replaced when training passes it again)",
                                  RuntimeWarning, stacklevel=2)
                continue
            return step, state
        if steps:
            raise WorkdirError(self.directory, f"none of its {len(steps)} checkpoints (epochs "
                               f"{', '.join(map(str, steps))}) can be restored: they are damaged or were "
                               f"written for a different model (newest: {reasons[0]}); use a new --workdir")
        return None

    def close(self) -> None:
        self._manager.close()
