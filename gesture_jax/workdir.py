"""Layout of a work directory and the small artifacts a trained run needs besides checkpoints.

```
W/config.json          resolved config (a run refuses to resume under a different one)
W/dataset.json         feature kind and width, joint names, fps, context, split file names
W/normalization.json   motion normalization statistics (mean, max-abs) from the training split
W/skeleton.bvh         the training skeleton (one frame) for BVH export
W/mean_pose.npy        static mean pose of the training split, (J, 3)
W/checkpoints/<stage>/ orbax checkpoints of stacked per-seed states (dae, speech)
W/metrics.jsonl        one JSON line per stage and epoch with per-seed losses
W/training.json        per stage: epochs and steps done, best epochs, why it stopped, wall time
W/loss.png             loss curves
W/eval/                metrics.json, metrics.md, histograms
W/cache/               extracted features, one .npz per recording (or $GESTURE_JAX_FEATURE_CACHE)
```
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

import ml_collections

from gesture_jax.config import comparable, with_added_fields
from gesture_jax.errors import WorkdirError
from gesture_jax.fileio import write_json

# A folder of extracted features that work directories share instead of each keeping its own
# W/cache (runs on one corpus extract it once). Sharing is safe: an entry's name hashes both
# files' bytes and every setting that changes it, and entries are written atomically.
FEATURE_CACHE_VARIABLE = "GESTURE_JAX_FEATURE_CACHE"


class Workdir:
    """Paths inside one work directory (created on demand)."""

    def __init__(self, path: str | Path):
        self.root = Path(path).absolute()

    config = property(lambda self: self.root / "config.json")
    dataset = property(lambda self: self.root / "dataset.json")
    normalization = property(lambda self: self.root / "normalization.json")
    skeleton = property(lambda self: self.root / "skeleton.bvh")
    mean_pose = property(lambda self: self.root / "mean_pose.npy")
    metrics_log = property(lambda self: self.root / "metrics.jsonl")
    training = property(lambda self: self.root / "training.json")
    loss_plot = property(lambda self: self.root / "loss.png")
    cache = property(
        lambda self: Path(os.environ.get(FEATURE_CACHE_VARIABLE) or self.root / "cache").absolute()
    )
    eval = property(lambda self: self.root / "eval")

    def checkpoints(self, stage: str) -> Path:
        return self.root / "checkpoints" / stage

    @contextlib.contextmanager
    def held_for_training(self) -> Iterator[None]:
        """Hold the work directory for one trainer: an exclusive ``flock`` on the directory itself
        (no lock file, so a refused run leaves nothing behind; the kernel drops it when the process
        dies). A second trainer is refused with one line: two on one directory would delete each
        other's temporaries and overwrite each other's checkpoints (measured: both died in orbax
        tracebacks)."""
        fd = os.open(self.root, os.O_RDONLY)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise WorkdirError(
                    self.root,
                    "another process is training in this work directory; wait for it to "
                    "finish, or use another --workdir",
                ) from None
            yield
        finally:
            os.close(fd)

    def has_checkpoints(self) -> bool:
        """Whether any stage has a committed checkpoint (``checkpoints/<stage>/<epoch>``)."""
        root = self.root / "checkpoints"
        return root.is_dir() and any(
            step.is_dir() and step.name.isdigit()
            for stage in root.iterdir()
            if stage.is_dir()
            for step in stage.iterdir()
        )

    def check_config(self, config: ml_collections.ConfigDict) -> bool:
        """Refuse (``WorkdirError``) a work directory whose checkpoints a different config made.

        Returns whether ``config.json`` already records exactly this config. A ``config.json``
        without any checkpoint (a run that stopped before its first one, e.g. on a bad dataset
        file) protects nothing: it does not lock the directory and is replaced by
        :meth:`save_config`.
        """
        if not self.config.is_file():
            return False
        resolved = comparable(json.loads(config.to_json(sort_keys=True)))
        try:
            previous = comparable(json.loads(self.config.read_text()))
        except (json.JSONDecodeError, UnicodeDecodeError):
            previous = None
        if previous == resolved:
            return True
        if self.has_checkpoints():
            if previous is None:
                raise WorkdirError(
                    self.config,
                    "is not valid JSON, so the checkpoints beside it cannot "
                    "be matched to a config; use a new --workdir",
                )
            changed = sorted(_diff_keys(previous, resolved))
            raise WorkdirError(
                self.root,
                "holds a run with a different config "
                f"(differs in {', '.join(changed[:6])}); use a new --workdir",
            )
        return False

    def save_config(self, config: ml_collections.ConfigDict) -> None:
        """Record the resolved config, refused like :meth:`check_config` when it would replace a
        different run's."""
        if not self.check_config(config):
            self.record_config(config)

    def record_config(self, config: ml_collections.ConfigDict) -> None:
        """Write ``config.json`` unchecked (for a caller that has just run :meth:`check_config`)."""
        write_json(self.config, json.loads(config.to_json(sort_keys=True)))

    def load_config(self) -> ml_collections.ConfigDict:
        if not self.root.is_dir():
            raise WorkdirError(
                self.root, "does not exist; run gesture-jax train --workdir there first"
            )
        if not self.config.is_file():
            raise WorkdirError(
                self.root, "has no trained run (config.json missing); run gesture-jax train first"
            )
        return with_added_fields(ml_collections.ConfigDict(self.read_json(self.config)))

    def read_json(self, path: Path) -> dict:
        if not path.is_file():
            raise WorkdirError(self.root, f"has no {path.name}; training did not finish setting up")
        try:
            return json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise WorkdirError(path, f"is not valid JSON ({exc})") from None


def _diff_keys(a, b, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two nested dicts."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [prefix.rstrip(".")] if a != b else []
    out = []
    for key in sorted(set(a) | set(b)):
        out += _diff_keys(a.get(key), b.get(key), f"{prefix}{key}.")
    return out
