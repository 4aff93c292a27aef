"""A finished training run: its config, per-seed parameters, normalization and skeleton.

What inference (``generate``, ``evaluate``, ``streaming``) needs from a work directory, without
the trainer: :func:`load_trained` restores the latest checkpoints of every stage.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import ml_collections

from gesture_jax import bvh, motion, stages, system
from gesture_jax.checkpoint import StageCheckpoints
from gesture_jax.errors import WorkdirError
from gesture_jax.workdir import Workdir


@dataclasses.dataclass
class TrainedRun:
    """A trained system: config, stacked per-seed states per stage, normalization, skeleton."""

    config: ml_collections.ConfigDict
    states: dict[str, stages.StageState]
    norm: motion.NormStats | None  # motion normalization (proposed; baseline normalize_targets)
    skeleton: bvh.Clip
    feature_dim: int
    motion_dim: int

    def variables(self, stage: str, use_best: bool = True) -> dict:
        """Stacked (seed-leading) flax variables of a stage, best-by-validation or final."""
        s = self.states[stage]
        params = s.best_params if use_best else s.params
        stats = s.best_batch_stats if use_best else s.batch_stats
        return {"params": params, "batch_stats": stats} if stats else {"params": params}


def load_trained(workdir: str | Path) -> TrainedRun:
    """Rebuild a trained run from its work directory (config, artifacts, latest checkpoints).

    Each stage's restore target is the abstract state of the stage training built
    (:func:`gesture_jax.system.build_stage`), from the dimensions in ``dataset.json``."""
    work = Workdir(workdir)
    config = work.load_config()
    meta = work.read_json(work.dataset)
    skeleton = bvh.read(work.skeleton)
    uses_norm = config.model == "proposed" or config.speech.normalize_targets
    norm = motion.NormStats.from_dict(work.read_json(work.normalization)) if uses_norm else None
    keys = stages.seed_keys(config)
    feature_dim, motion_dim = meta["feature_dim"], meta["motion_dim"]
    states = {}
    for name in system.stage_names(config):
        stage = system.build_stage(config, name, motion_dim)
        like = stages.restore_target(stage, keys, feature_dim, motion_dim)
        restored = StageCheckpoints(work.checkpoints(name)).restore_latest(like)
        if restored is None or (
            stages.stop_reason(stage, restored[1].epoch, restored[1].best_epoch) is None
        ):
            raise WorkdirError(
                work.root, f"has no finished {name} stage; run gesture-jax train to finish it"
            )
        states[name] = restored[1]
    return TrainedRun(config, states, norm, skeleton, feature_dim, motion_dim)
