"""The one place that talks to orbax: per-stage checkpoints of stacked per-seed training states.

Checkpoints live under ``W/checkpoints/<stage>/<epoch>``; the step number is the count of epochs
completed. Restores use an abstract target (``jax.eval_shape`` of the state) so optax states come
back with their types, and a damaged latest checkpoint falls back to the previous good one.

orbax notices a truncated or missing file, but not flipped bytes inside a compressed chunk (they
can decode to wrong numbers), and a read it abandons half-way prints tracebacks from TensorStore
threads later on. So every checkpoint also gets ``gesture_jax_files.json`` (size and SHA-256 of
each of its files), checked *before* orbax reads anything, and a SHA-256 of its arrays in its orbax
metadata, checked after; a checkpoint failing either counts as damaged.

With several processes (:mod:`gesture_jax.distributed`) every process saves and restores
together: orbax writes each process's shards of the global arrays once and process 0 the
metadata; process 0 writes the manifest. A checkpoint is independent of how it was split: one
saved by N processes restores in any number (the restore target's layout decides).
"""

from __future__ import annotations

import gc
import hashlib
import json
import logging
import sys
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from gesture_jax import distributed
from gesture_jax.errors import WorkdirError
from gesture_jax.fileio import remove_stale_temporaries, write_json

log = logging.getLogger(__name__)

_DIGEST_KEY = "gesture_jax_sha256"
_MANIFEST = "gesture_jax_files.json"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _file_manifest(step_dir: Path) -> dict[str, list]:
    """``{relative path: [size, sha256]}`` of every file of a checkpoint folder."""
    return {
        p.relative_to(step_dir).as_posix(): [p.stat().st_size, _sha256(p)]
        for p in sorted(step_dir.rglob("*"))
        if p.is_file() and p.name != _MANIFEST
    }


def _check_files(step_dir: Path) -> None:
    """Raise ``ValueError`` naming the first file that differs from the folder's manifest.

    A folder without a manifest (saved by an older version, or killed between orbax's commit and
    the manifest) is left to orbax and the array checksum.
    """
    manifest = step_dir / _MANIFEST
    if not manifest.is_file():
        return
    try:
        files = json.loads(manifest.read_text())["files"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{_MANIFEST} is unreadable ({exc})") from None
    for rel, (size, digest) in files.items():
        path = step_dir / rel
        if not path.is_file():
            raise ValueError(f"{rel} is missing")
        if path.stat().st_size != size:
            raise ValueError(f"{rel} has {path.stat().st_size} bytes instead of {size}")
        if _sha256(path) != digest:
            raise ValueError(f"{rel} does not match the checksum recorded at save time")


def state_digest(state: Any) -> str:
    """SHA-256 of every array of a pytree (tree structure, dtypes, shapes and bytes); global
    arrays of several processes are gathered whole first (so every process must call it)."""
    h = hashlib.sha256()
    leaves, treedef = jax.tree_util.tree_flatten(distributed.gather(state))
    h.update(str(treedef).encode())
    for leaf in leaves:
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _is_orbax_read_aftermath(unraisable) -> bool:
    """Whether an unraisable-exception report is the known debris of a failed orbax read.

    When one array of a restore fails, orbax abandons its other reads: their coroutines, once
    garbage-collected, raise from their ``except`` blocks ("Exception ignored in: <coroutine
    _read_array_index_and_device_put>"), and TensorStore reads that finish later call back into the
    closed event loop ("Event loop is closed" from ``call_soon_threadsafe``, on a TensorStore
    thread).
    Python prints each with its tracebacks on stderr at a random moment, often after the CLI's one
    error line or at exit.
    """
    code = getattr(unraisable.object, "cr_code", None)
    if code is not None and "orbax" in code.co_filename:
        return True
    if (
        isinstance(unraisable.exc_value, RuntimeError)
        and str(unraisable.exc_value) == "Event loop is closed"
    ):
        tb, names = unraisable.exc_traceback, set()
        while tb is not None:
            names.add(tb.tb_frame.f_code.co_name)
            tb = tb.tb_next
        return "call_soon_threadsafe" in names
    return False


def _quiet_failed_reads() -> None:
    """After a failed restore: drop its debris from then on (see above) and collect it now."""
    hook = sys.unraisablehook
    if not getattr(hook, "_drops_orbax_read_aftermath", False):

        def filtered(unraisable, previous=hook):
            if not _is_orbax_read_aftermath(unraisable):
                previous(unraisable)

        filtered._drops_orbax_read_aftermath = True
        sys.unraisablehook = filtered
    gc.collect()


def _restore_target(like: Any) -> jax.ShapeDtypeStruct:
    """The abstract restore target of one array: its shape, dtype and layout, the layout being
    this process's first device where ``like`` has none (e.g. from ``jax.eval_shape``): without
    one, orbax reuses the saved layout, which fails for a checkpoint saved on other devices."""
    target = ocp.utils.to_shape_dtype_struct(like)
    if getattr(target, "sharding", None) is None:
        device = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        target = jax.ShapeDtypeStruct(target.shape, target.dtype, sharding=device)
    return target


class StageCheckpoints:
    """Save/restore one training stage's stacked states, keeping the last few epochs."""

    def __init__(self, directory: str | Path, max_to_keep: int = 3):
        self.directory = Path(directory).absolute()
        # cleanup_tmp_directories: a save killed half-way leaves an uncommitted temporary folder
        # (never listed as a step); remove it when the next run opens the stage.
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)
        if distributed.is_primary():
            remove_stale_temporaries(self.directory)  # e.g. a manifest whose write was killed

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
        self._manager.save(
            epoch,
            args=ocp.args.StandardSave(state),
            force=True,
            custom_metadata={_DIGEST_KEY: state_digest(state)},
        )
        self._manager.wait_until_finished()
        if distributed.is_primary():
            step_dir = self.directory / str(epoch)
            write_json(step_dir / _MANIFEST, {"files": _file_manifest(step_dir)})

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
        abstract = jax.tree_util.tree_map(_restore_target, like)
        steps, reasons = self.steps(), []
        for step in reversed(steps):
            if reasons:
                _quiet_failed_reads()
            try:
                _check_files(self.directory / str(step))
                state = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
                expected = self._expected_digest(step)
                if expected is not None and state_digest(state) != expected:
                    raise ValueError(
                        "array contents do not match the checksum recorded at save time"
                    )
            except Exception as exc:  # orbax raises many types for damaged files
                reason = (
                    f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
                )
                reasons.append(reason)
                if step != steps[0]:
                    warnings.warn(
                        f"{self.directory / str(step)}: checkpoint unreadable ({reason}); trying "
                        "an "
                        "older one (this one will be replaced when training passes it again)",
                        RuntimeWarning,
                        stacklevel=2,
                    )
                continue
            return step, state
        if reasons:
            _quiet_failed_reads()
        if steps:
            raise WorkdirError(
                self.directory,
                f"none of its {len(steps)} checkpoints (epochs "
                f"{', '.join(map(str, steps))}) can be restored: they are damaged or were "
                f"written for a different model (newest: {reasons[0]}); use a new --workdir",
            )
        return None

    def close(self) -> None:
        self._manager.close()
