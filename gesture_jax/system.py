"""The stages a config's system trains, in order, each built by the one function that training
(:func:`gesture_jax.train.fit`) and restoring (:func:`gesture_jax.run.load_trained`) share, so
the two cannot disagree on a stage's shape.

Proposed: the DAE, then the speech network on its codes (or, sampled, the flow in its code
space); baseline: the speech network on positions and velocities.
"""

from __future__ import annotations

import ml_collections

from gesture_jax import flow_training, sampling, stages


def stage_names(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """The stages of ``config``'s system in training order."""
    if config.model != "proposed":
        return ("speech",)
    return ("dae", "flow") if sampling.is_sampled(config) else ("dae", "speech")


def per_seed_targets(config: ml_collections.ConfigDict) -> bool:
    """Whether the speech stage's targets are per seed: each seed's own DAE codes (the proposed
    model's code-space loss); shared otherwise (motion, decoded or the baseline's)."""
    return config.model == "proposed" and not stages.decodes_outputs(config)


def build_stage(
    config: ml_collections.ConfigDict,
    name: str,
    motion_dim: int,
    num_train: int = 1,
    num_dev: int = 1,
) -> stages.Stage:
    """Stage ``name`` (one of :func:`stage_names`) of ``config``'s system, for ``num_train`` /
    ``num_dev`` training and dev examples (frames, or the flow's chunk starts; a restore target
    does not depend on them)."""
    if name == "dae":
        return stages.dae_stage(config, num_train, num_dev)
    if name == "flow":
        return flow_training.flow_stage(config, num_train, num_dev)
    out_dim = config.dae.code_size if config.model == "proposed" else motion_dim
    return stages.speech_stage(config, out_dim, num_train, num_dev, per_seed_targets(config))
