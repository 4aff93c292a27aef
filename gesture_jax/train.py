"""Training: ``fit(config, workdir)`` — the chunked host loop, checkpoints, logging; only that.

A config's stages are built by :mod:`gesture_jax.system` (which restoring them in
:mod:`gesture_jax.run` shares); :mod:`gesture_jax.runner` trains all seeds of a stage in one
compiled call. Each call trains ``config.checkpoint_every`` epochs; the host saves a checkpoint
after it, rewrites the loss log and checks the losses are finite, so an interrupted run resumes
bitwise-identically.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from tqdm.auto import tqdm

from gesture_jax import (
    audio,
    bvh,
    distributed,
    flow_training,
    motion,
    preemption,
    sharding,
    stages,
    system,
)
from gesture_jax import data as data_lib
from gesture_jax.checkpoint import StageCheckpoints
from gesture_jax.config import validate
from gesture_jax.errors import ConfigError, Preempted, TrainingDivergedError
from gesture_jax.fileio import (
    atomic_path,
    remove_stale_temporaries,
    write_json,
    write_npy,
    write_text,
)
from gesture_jax.run import TrainedRun
from gesture_jax.stages import Stage, StageState
from gesture_jax.workdir import Workdir


def train_stage(
    stage: Stage,
    data: dict,
    keys: jax.Array,
    checkpoint_every: int,
    checkpoints: StageCheckpoints | None = None,
    on_chunk: Callable[[StageState, int, float], None] | None = None,
    stop_after_epochs: int | None = None,
    progress: bool = True,
    preempted: preemption.Watch | None = None,
) -> StageState:
    """Train all seeds of ``stage`` (resuming from ``checkpoints``), one call per epoch, a
    checkpoint (and ``on_chunk``) after each chunk of ``checkpoint_every`` epochs.

    Raises :class:`TrainingDivergedError` on a non-finite loss (all seeds stop; the last good
    checkpoint is kept). ``stop_after_epochs`` ends early (used to test resumption). A stage with
    a patience stops after the chunk at which :func:`gesture_jax.stages.stop_reason` says so (and
    a resumed one that had stopped trains no further). ``on_chunk(states, first, seconds)`` runs
    after each chunk: the states, the epoch count before the chunk, the chunk's wall time.

    ``preempted`` is asked after every epoch; when it says so the chunk ends there, is saved like
    any other, and :class:`Preempted` is raised (the next run goes on from it, bitwise; the chunk
    after it ends on the usual multiple of ``checkpoint_every``).

    With several processes (see :mod:`gesture_jax.distributed`) every process calls this with the
    same arguments; the returned states are global arrays over the processes' devices, and
    ``on_chunk`` gets them gathered whole on every process.
    """
    # one device: both None and nothing changes; several: split the seeds, else each batch
    mesh = sharding.seed_mesh(int(keys.shape[0]))
    batch_mesh = None if mesh is not None else sharding.batch_mesh(stage.batch_size)
    init, train_epochs = stages.make_runner(stage, mesh=mesh, batch_mesh=batch_mesh)

    def place(tree, d: dict):
        if batch_mesh is not None:
            return sharding.replicate((tree, d), batch_mesh)
        return sharding.shard_seeds(tree, d, stage.data_axes, mesh)

    several = jax.process_count() > 1
    if several:  # global arrays from the start: init and the restore run on the mesh as well
        if mesh is None and batch_mesh is None:
            raise ConfigError(
                "config.seeds",
                f"neither the {keys.shape[0]} seeds nor the {stage.name} batch of "
                f"{stage.batch_size} split evenly over the {jax.device_count()} devices of "
                f"{jax.process_count()} processes",
            )
        keys, data = place(keys, data)  # the keys' layout is the states': split or replicated
        states = jax.jit(init, out_shardings=keys.sharding)(keys, data)
    else:
        states = init(keys, data)
    if checkpoints is not None and (restored := checkpoints.restore_latest(states)) is not None:
        states = restored[1]
    if not several:
        states, data = place(states, data)
    epoch, best_epoch = distributed.gather((states.epoch, states.best_epoch))
    done = int(np.asarray(epoch)[0])
    stopped = stages.stop_reason(stage, epoch, best_epoch)
    goal = stage.epochs if stop_after_epochs is None else min(stage.epochs, stop_after_epochs)
    bar = tqdm(
        total=stage.epochs,
        initial=done,
        desc=stage.name,
        unit="epoch",
        disable=not progress or None,
        leave=False,
    )
    one, stop = jnp.asarray(1, jnp.int32), False
    while done < goal and stopped is None and not stop:
        first, started = done, time.monotonic()
        while done < min(goal, first - first % checkpoint_every + checkpoint_every) and not stop:
            # the epoch count is traced: compiled once for any count
            states = jax.block_until_ready(train_epochs(states, data, one))
            done += 1
            stop = preempted is not None and preempted.reached()
        n = done - first
        seen = distributed.gather(states)  # ``states`` itself in one process
        _check_finite(stage.name, seen, first, done, checkpoints)
        if checkpoints is not None:
            checkpoints.save(done, states)
        if on_chunk is not None:
            on_chunk(seen, first, time.monotonic() - started)
        stopped = stages.stop_reason(stage, seen.epoch, seen.best_epoch)
        losses = np.asarray(seen.train_loss)[:, done - 1]
        bar.update(n)
        bar.set_postfix(loss=f"{np.mean(losses):.4g}")
    bar.close()
    if stop:
        where = checkpoints.directory if checkpoints is not None else f"stage {stage.name}"
        raise Preempted(
            where,
            f"stopped by SIGTERM after epoch {done} of {stage.epochs} of stage {stage.name}, "
            "checkpoint saved; rerun the same command to resume",
        )
    return states


def _check_finite(
    stage_name: str, states: StageState, first: int, last: int, checkpoints: StageCheckpoints | None
) -> None:
    """``TrainingDivergedError`` naming the stage's checkpoint folder (or the stage) on a NaN/Inf
    loss."""
    train = np.asarray(states.train_loss)[:, first:last]
    dev = np.asarray(states.dev_loss)[:, first:last]
    bad = ~(np.isfinite(train) & np.isfinite(dev))
    if bad.any():
        seed, epoch = np.argwhere(bad)[0]
        where = str(checkpoints.directory) if checkpoints is not None else f"stage {stage_name}"
        raise TrainingDivergedError(
            where,
            f"non-finite loss in stage {stage_name} at epoch {first + epoch + 1} "
            f"for seed index {seed}; training stopped, the last good checkpoint is kept",
        )


def _write_log(work: Workdir, states: dict[str, StageState], plot: bool) -> None:
    """Rewrite ``metrics.jsonl`` (one line per stage and epoch), and ``loss.png`` if ``plot``."""
    lines = []
    for name, s in states.items():
        train, dev = np.asarray(s.train_loss), np.asarray(s.dev_loss)
        for e in range(int(np.asarray(s.epoch)[0])):
            lines.append(
                json.dumps(
                    {
                        "stage": name,
                        "epoch": e + 1,
                        "train_loss": train[:, e].tolist(),
                        "dev_loss": dev[:, e].tolist(),
                    }
                )
            )
    write_text(work.metrics_log, "\n".join(lines) + ("\n" if lines else ""))
    if plot:
        plot_losses(work.loss_plot, states)


def _record_chunk(work: Workdir, stage: Stage, s: StageState, first: int, seconds: float) -> None:
    """Update the stage's entry of ``W/training.json`` after a chunk of epochs ``first + 1 ..``.

    Per seed: optimiser steps, the best dev loss and its epoch; for the stage: epochs done, the
    cap (``stage.epochs``), the patience, why it stopped (``stages.stop_reason``; ``cap_hit``:
    the cap ended a run with a patience) and the wall time per epoch (a chunk's time split evenly
    over its epochs, compilation included), kept across resumptions: epochs of a chunk that was
    interrupted are timed again when re-run, and epochs trained before this record existed are
    ``null`` and left out of ``wall_s``.
    """
    try:
        record = json.loads(work.training.read_text()) if work.training.is_file() else {}
    except (json.JSONDecodeError, UnicodeDecodeError):
        record = {}
    done = int(np.asarray(s.epoch)[0])
    walls = list(record.get(stage.name, {}).get("epoch_wall_s", []))[:first]
    walls += [None] * (first - len(walls)) + [seconds / (done - first)] * (done - first)
    stopped = stages.stop_reason(stage, s.epoch, s.best_epoch)
    record[stage.name] = {
        "epochs": done,
        "epoch_cap": stage.epochs,
        "patience": stage.patience,
        "stopped": stopped,
        "cap_hit": stopped == "epochs" and stage.patience > 0,
        "steps": np.asarray(s.step).tolist(),
        "best_epoch": np.asarray(s.best_epoch).tolist(),
        "best_dev": np.asarray(s.best_dev).tolist(),
        "wall_s": float(sum(w for w in walls if w is not None)),
        "epoch_wall_s": walls,
    }
    write_json(work.training, record)


def plot_losses(path: Path, states: dict[str, StageState]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(states), figsize=(5 * len(states), 3.5), squeeze=False)
    for ax, (name, s) in zip(axes[0], states.items()):
        done = int(np.asarray(s.epoch)[0])
        epochs = np.arange(1, done + 1)
        for k, (tr, va) in enumerate(
            zip(np.asarray(s.train_loss)[:, :done], np.asarray(s.dev_loss)[:, :done])
        ):
            ax.plot(epochs, tr, color=f"C{k}", label=f"seed {k} train")
            ax.plot(epochs, va, color=f"C{k}", linestyle="--", label=f"seed {k} dev")
        ax.set(title=name, xlabel="epoch", ylabel="MSE", yscale="log")
        ax.legend(fontsize=6)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)


def fit(
    config: ml_collections.ConfigDict,
    workdir: str | Path,
    *,
    progress: bool = True,
    stop_after_epochs: dict[str, int] | None = None,
) -> TrainedRun:
    """Train (or resume) the system described by ``config`` in ``workdir``; returns the trained run.

    Proposed: DAE on normalized pos+vel, then SpeechE on each seed's own DAE codes. Baseline: the
    speech network on raw pos+vel (cm). All ``config.seeds`` seeds train together per stage.

    With several processes (:func:`gesture_jax.distributed.initialize` first, then this on every
    process with the same config and a work directory they share): each process loads the
    dataset (features through the shared cache) and computes the DAE codes of the seeds on its
    own devices only; process 0 alone writes the run's files (orbax writes each process's
    shards of a checkpoint); every process returns the same run, its states as NumPy arrays. A
    work directory the processes do not share is refused at the start (on every process).

    On SIGTERM (every process, with several) the epoch in progress ends, a checkpoint is saved
    and :class:`Preempted` is raised (see :mod:`gesture_jax.preemption`).
    """
    with preemption.Watch() as preempted, contextlib.ExitStack() as held:
        return _fit(config, workdir, progress, stop_after_epochs, preempted, held)


def _fit(config, workdir, progress, stop_after_epochs, preempted, held) -> TrainedRun:
    validate(config)
    if not distributed.agree(config.to_json(sort_keys=True)):
        raise ConfigError(
            "--config", "the processes of this run were given different configs or overrides"
        )
    primary = distributed.is_primary()  # the one process that writes (always, in one process)
    work = Workdir(workdir)
    work.root.mkdir(parents=True, exist_ok=True)
    distributed.check_shared(work.root)
    if primary:  # the processes of one run share the directory; another run may not
        held.enter_context(work.held_for_training())
    recorded = work.check_config(config)  # refuse a different run's workdir before any work ...
    if primary:
        remove_stale_temporaries(work.root, skip=("checkpoints",))  # a killed run's half-writes
    distributed.barrier("gesture_jax.fit: workdir cleaned")  # before anyone writes the cache
    dataset = data_lib.load_dataset(config.data, work.cache)
    if primary and not recorded:  # ... but record the config only once its data has loaded
        work.record_config(config)
    train, dev = dataset.splits["train"], dataset.splits["dev"]
    if primary:
        _save_artifacts(work, config, dataset)
    keys = stages.seed_keys(config)
    stop_after_epochs = stop_after_epochs or {}
    states: dict[str, StageState] = {}  # finished stages, readable on this host

    def fit_stage(stage: Stage, data: dict) -> StageState:
        """Train one stage in ``work``; the loss plot is drawn when its last epoch is done."""
        name = stage.name

        def on_chunk(s: StageState, first: int, seconds: float) -> None:
            finished = stages.stop_reason(stage, s.epoch, s.best_epoch) is not None
            _write_log(work, {**states, name: s}, plot=finished)
            _record_chunk(work, stage, s, first, seconds)

        trained = train_stage(
            stage,
            data,
            keys,
            config.checkpoint_every,
            StageCheckpoints(work.checkpoints(name)),
            on_chunk=on_chunk if primary else None,
            stop_after_epochs=stop_after_epochs.get(name),
            progress=progress and primary,
            preempted=preempted,
        )
        states[name] = distributed.gather(trained)  # ``trained`` itself in one process
        return trained

    names = system.stage_names(config)
    stage_of = lambda name, n, nd: system.build_stage(config, name, dataset.motion_dim, n, nd)
    trained_run = lambda: TrainedRun(
        config, states, norm, dataset.skeleton, dataset.feature_dim, dataset.motion_dim
    )
    n_dev = 0 if dev is None else dev.num_frames
    norm = None
    if "dae" in names:
        norm = motion.NormStats.fit(train.motion)
        if primary:
            write_json(work.normalization, norm.to_dict())
        train_norm = norm.normalize(train.motion).astype(np.float32)
        dev_norm = norm.normalize(dev.motion).astype(np.float32) if dev is not None else None
        dae_data = stages.dae_data(train_norm, dev_norm, norm, config.dae)
        dae = fit_stage(stage_of("dae", train.num_frames, n_dev), dae_data)
        if int(np.asarray(states["dae"].epoch)[0]) < config.dae.epochs:
            return trained_run()
        # several processes: ``dae`` is split over them, so each computes its own seeds' codes
        dae_vars = {"params": dae.best_params if config.speech.use_best_dae else dae.params}
        if "flow" in names:  # the flow stage replaces the speech stage
            codes = stages.dae_codes(config, dae_vars, train_norm)
            dev_codes = stages.dae_codes(config, dae_vars, dev_norm) if dev is not None else None
            flow = flow_training.flow_data(
                train, codes, dev, dev_codes, config.sampling.chunk, config.sampling.offsets
            )
            counts = (flow["chunk_starts"].shape[0], flow["dev_chunk_starts"].shape[0])
            fit_stage(stage_of("flow", *counts), flow)
            return trained_run()
        if stages.decodes_outputs(config):  # SpeechE trained through the frozen MotionD
            targets, dev_targets, decoder = train_norm, dev_norm, dae_vars["params"]
        else:
            targets = stages.dae_codes(config, dae_vars, train_norm)
            dev_targets = stages.dae_codes(config, dae_vars, dev_norm) if dev is not None else None
            decoder = None
    else:
        if config.speech.normalize_targets:
            norm = motion.NormStats.fit(train.motion)
            if primary:
                write_json(work.normalization, norm.to_dict())
        scale = (
            (lambda y: norm.normalize(y).astype(np.float32)) if norm is not None else (lambda y: y)
        )
        targets = scale(train.motion)
        dev_targets = scale(dev.motion) if dev is not None else None
        decoder = None
    speech_data = stages.speech_data(train, targets, dev, dev_targets, decoder)
    fit_stage(stage_of("speech", train.num_frames, n_dev), speech_data)
    return trained_run()


def _save_artifacts(work: Workdir, config, dataset: data_lib.Dataset) -> None:
    """Everything evaluation and generation need besides the checkpoints."""
    train = dataset.splits["train"]
    positions = motion.positions_from_features(train.motion)
    write_npy(work.mean_pose, positions.mean(axis=0).astype(np.float32))
    bvh.write(dataset.skeleton, work.skeleton)
    write_json(
        work.dataset,
        {
            "features": config.data.features,
            "feature_dim": dataset.feature_dim,
            "motion_dim": dataset.motion_dim,
            "joint_names": dataset.skeleton.joint_names,
            "fps": audio.FPS,
            "context": config.data.context,
            "splits": {
                name: (list(s.names) if s is not None else []) for name, s in dataset.splits.items()
            },
            "frames": {
                name: (s.num_frames if s is not None else 0) for name, s in dataset.splits.items()
            },
        },
    )
