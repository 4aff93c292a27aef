"""Several devices: the stacked seed axis of a training stage split over a 1-D device mesh, or,
when the seeds do not divide evenly (one seed, 5 seeds on 4 GPUs), every training batch.

With one device nothing here changes anything (:func:`seed_mesh` returns None). With several
(GPUs, or CPU "devices" from ``XLA_FLAGS=--xla_force_host_platform_device_count=N``) the seeds
are divided over the largest number of devices that divides the seed count; each device trains
its own seeds with the same per-seed program as on one device (``runner.make_runner(stage,
mesh=mesh)`` wraps the runner in ``shard_map``), so results equal the one-device results::

    mesh = sharding.seed_mesh(len(keys))
    init, train_epochs = runner.make_runner(stage, mesh=mesh)
    states, data = sharding.shard_seeds(init(keys, data), data, stage.data_axes, mesh)
    states = train_epochs(states, data, num_epochs)

Batch splitting (:func:`batch_mesh`, ``runner.make_runner(stage, batch_mesh=...)``) replicates
states and data and constrains each gathered batch to be split along its examples
(:func:`batch_constraint`); XLA partitions the step and all-reduces BatchNorm statistics and
gradients, so results equal one device's up to the order of float sums.

Several processes (``jax.distributed``, see :mod:`gesture_jax.distributed`): ``jax.devices()``
is then every process's devices, so the meshes are global; a mesh is only used if it has devices
of every process. :func:`shard_seeds` and :func:`replicate` turn each process's host copy (the
same value everywhere) into one global array, every process copying only its own devices' slices
to them (of per-seed data: its own seeds' rows); already global arrays (e.g. DAE codes that each
process computed for its own seeds) are re-laid out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

SEED_AXIS = "seeds"


def seed_mesh(num_seeds: int, devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A 1-D ``Mesh`` named ``"seeds"`` over the most devices that divide ``num_seeds`` evenly.

    None when there is one device, one seed, or no such divisor above 1: 6 seeds on 4 devices use
    3 devices (2 seeds each), 4 seeds on 4 devices one each, 5 seeds need 5 devices (on 2–4
    devices they stay on one; ``shard_map`` needs an even split).
    """
    return _dividing_mesh(int(num_seeds), SEED_AXIS, devices)


def shard_seeds(
    states: Any, data: dict, data_axes: dict | None = None, mesh: Mesh | None = None
) -> tuple[Any, dict]:
    """Place stacked per-seed ``states`` (seed axis first on every leaf) and ``data`` on ``mesh``.

    States are split along the seed axis. A ``data`` entry whose ``data_axes`` value is 0 (per
    seed, e.g. each seed's own DAE codes) is split the same way; everything else (the shared
    speech features, window starts) is replicated on every device of the mesh. ``mesh``
    defaults to :func:`seed_mesh` for the seed count; with no mesh (one device) both come back
    unchanged.
    """
    leaves = jax.tree_util.tree_leaves(states)
    if not leaves:
        return states, data
    mesh = seed_mesh(int(leaves[0].shape[0])) if mesh is None else mesh
    if mesh is None:
        return states, data
    seeded = NamedSharding(mesh, PartitionSpec(SEED_AXIS))
    replicated = NamedSharding(mesh, PartitionSpec())
    axes = data_axes or {}
    states = _put(states, seeded)
    data = {k: _put(v, seeded if axes.get(k) == 0 else replicated) for k, v in data.items()}
    return states, data


BATCH_AXIS = "batch"


def batch_mesh(batch_size: int, devices: Sequence[jax.Device] | None = None) -> Mesh | None:
    """A 1-D ``Mesh`` named ``"batch"`` over the most devices that divide ``batch_size`` evenly
    (None on one device, or when no divisor above 1 exists)."""
    return _dividing_mesh(int(batch_size), BATCH_AXIS, devices)


def _dividing_mesh(n: int, axis: str, devices: Sequence[jax.Device] | None) -> Mesh | None:
    """A 1-D mesh named ``axis`` over the largest number (> 1) of ``devices`` that divides ``n``
    (with several processes: the largest whose devices include some of every process)."""
    devices = list(jax.devices() if devices is None else devices)
    usable = [k for k in range(2, min(len(devices), n) + 1) if n % k == 0]
    if jax.process_count() > 1:
        every = set(range(jax.process_count()))
        usable = [k for k in usable if {d.process_index for d in devices[:k]} == every]
    return Mesh(np.array(devices[: max(usable)]), (axis,)) if usable else None


def batch_constraint(mesh: Mesh | None):
    """``x → x`` split along its leading (examples) axis over ``mesh``; the identity without one."""
    if mesh is None:
        return lambda x: x
    split = NamedSharding(mesh, PartitionSpec(BATCH_AXIS))
    return lambda x: jax.lax.with_sharding_constraint(x, split)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every array of ``tree`` copied to all devices of ``mesh``."""
    return _put(tree, NamedSharding(mesh, PartitionSpec()))


def _put(tree: Any, sharding: NamedSharding) -> Any:
    """``jax.device_put(tree, sharding)``; with several processes, each host-local array (the same
    value on every process) becomes a global array built from this process's slices only."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:  # already global: re-lay out
            return jax.device_put(x, sharding)
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(put, tree)
