"""Several processes (machines): joining a ``jax.distributed`` run, and the host-side helpers the
trainer uses in one (gathering global arrays, a barrier, checking that processes agree).

:func:`initialize` must run before any JAX computation. Explicitly (``--coordinator HOST:PORT
--num-processes N --process-id I``, the same coordinator and N on every process), or from a
batch environment JAX detects itself (SLURM's ``srun``, Open MPI's ``mpirun``) when it has more
than one process; otherwise nothing happens and training runs in one process as before. (JAX
also detects Kubernetes and Cloud TPU, but its probes there need extra packages or network
calls on every run, single-process ones included: use the flags there.) On CPU the processes
exchange data through gloo collectives.

Everything here is the identity (or a no-op) in one process.
"""

from __future__ import annotations

import functools
import hashlib
import os
import secrets
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from gesture_jax.errors import UsageError, WorkdirError
from gesture_jax.fileio import write_text


def parse_coordinator(address: str) -> tuple[str, int]:
    """``"HOST:PORT"`` → ``(host, port)``; a :class:`UsageError` naming ``--coordinator`` if not."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise UsageError("--coordinator", f"expected HOST:PORT (e.g. node0:1234), got {address!r}")
    return host, int(port)


# The batch environments joined without flags: JAX's name for each (its
# ``cluster_detection_method``), the variables whose presence JAX's own detection checks, and the
# one holding the process count (as SLURM and Open MPI document them).
_CLUSTERS = (
    (
        "slurm",
        ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID"),
        "SLURM_NTASKS",
    ),
    ("ompi", ("OMPI_MCA_orte_hnp_uri",), "OMPI_COMM_WORLD_SIZE"),
)


def detected_cluster(environ: dict | None = None) -> tuple[str, int] | None:
    """``(name, process count)`` of the SLURM or Open MPI job this process runs in (from
    ``environ``, default ``os.environ``), as ``jax.distributed.initialize()`` detects it, or None
    outside one. Read here, not by JAX, so a one-process run probes nothing."""
    environ = os.environ if environ is None else environ
    for name, present, count in _CLUSTERS:
        if all(var in environ for var in present) and environ.get(count, "").isdigit():
            return name, int(environ[count])
    return None


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    timeout_s: int = 300,
) -> int:
    """Join the multi-process run described by the arguments or the environment; returns the
    number of processes (1: nothing was started).

    ``coordinator``, ``num_processes`` and ``process_id`` go together; without any of them a
    cluster environment with more than one process (see :func:`detected_cluster`) is joined with
    ``jax.distributed.initialize()``. If not every process has joined within ``timeout_s``
    seconds, this prints one ``error:`` line and ends the process with status 2 (JAX's own
    deadline would abort it with a native stack trace). Processes that joined with different
    ``num_processes`` are refused with a :class:`UsageError` on every process.
    """
    explicit = (coordinator, num_processes, process_id)
    if any(v is not None for v in explicit):
        if any(v is None for v in explicit):
            raise UsageError(
                "train", "--coordinator, --num-processes and --process-id go together: all or none"
            )
        parse_coordinator(coordinator)
        if num_processes < 1:
            raise UsageError("--num-processes", f"must be at least 1, got {num_processes}")
        if not 0 <= process_id < num_processes:
            raise UsageError(
                "--process-id",
                f"must be in 0..{num_processes - 1} for --num-processes {num_processes}, "
                f"got {process_id}",
            )
        if num_processes == 1:
            return 1
        where = f"--coordinator {coordinator}"
        kwargs = dict(
            coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
        )
    else:
        cluster = detected_cluster()
        if cluster is None or cluster[1] < 2:
            return 1
        where = f"{cluster[0]} ({cluster[1]} processes)"
        kwargs = dict(cluster_detection_method=cluster[0])
        num_processes = cluster[1]
    if timeout_s < 1:
        raise UsageError("--coordinator-timeout", f"must be at least 1 second, got {timeout_s}")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    watchdog = threading.Timer(timeout_s, _give_up, (where, num_processes, timeout_s))
    watchdog.daemon = True
    watchdog.start()
    try:  # JAX's deadline is later, so the watchdog's one line comes first
        jax.distributed.initialize(**kwargs, initialization_timeout=timeout_s + 60)
    except Exception as exc:  # e.g. the coordinator's port is taken, or an unknown host
        raise UsageError(where, f"cannot start or join the run ({_first_line(exc)})") from None
    finally:
        watchdog.cancel()
    if not agree(str(num_processes)):
        raise UsageError(
            "--num-processes",
            f"the {jax.process_count()} processes that joined were not all started with the "
            f"same process count (this one: {num_processes})",
        )
    return jax.process_count()


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0][:200]}" if text else type(exc).__name__


def _give_up(where: str, num_processes: int, timeout_s: int) -> None:
    print(
        f"error: {where}: not all {num_processes} processes joined within {timeout_s} s (is "
        "every process started, with the same coordinator and process count, and can it reach "
        "the coordinator?)",
        file=sys.stderr,
        flush=True,
    )
    os._exit(2)


def is_primary() -> bool:
    """Whether this is process 0, the one that writes a run's files (always, in one process)."""
    return jax.process_index() == 0


def gather(tree: Any) -> Any:
    """``tree`` readable on this host: itself in one process; with several, every global array
    gathered whole to NumPy on every process (one collective for the whole tree: all processes
    must call it), other leaves (host arrays, this process's own device arrays) left as they are.
    """
    if jax.process_count() == 1:
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    spread = [i for i, x in enumerate(leaves) if isinstance(x, jax.Array)]
    spread = [i for i in spread if not leaves[i].is_fully_addressable]
    if spread:
        layout = tuple(NamedSharding(leaves[i].sharding.mesh, PartitionSpec()) for i in spread)
        whole = _replicator(layout)(*(leaves[i] for i in spread))
        for i, x in zip(spread, whole):
            leaves[i] = np.asarray(x.addressable_data(0))
    return jax.tree_util.tree_unflatten(treedef, leaves)


@functools.cache
def _replicator(layout: tuple[NamedSharding, ...]):
    """A jitted identity copying its arguments to every device of their meshes (compiled once per
    layout and shapes)."""
    return jax.jit(lambda *xs: xs, out_shardings=layout)


def barrier(name: str) -> None:
    """Wait until every process has reached the barrier ``name`` (nothing in one process)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def agree(text: str) -> bool:
    """Whether every process passed the same ``text`` (True in one process; a collective)."""
    if jax.process_count() == 1:
        return True
    from jax.experimental import multihost_utils

    digest = np.frombuffer(hashlib.sha256(text.encode()).digest(), np.uint8)
    gathered = multihost_utils.process_allgather(digest)
    return bool((gathered == gathered[0]).all())


SHARED_PROBE_S = 10.0  # how long a process looks for process 0's probe file (NFS may lag)


def check_shared(directory: Path) -> None:
    """A :class:`WorkdirError` naming ``directory`` on every process unless every process sees
    the same directory in it: process 0 writes a file with a fresh random name and content
    there, each process looks for it (for up to :data:`SHARED_PROBE_S` seconds), then they
    compare (nothing in one process). Otherwise orbax would wait 600 s for files that never
    appear at the first checkpoint."""
    if jax.process_count() == 1:
        return
    from jax.experimental import multihost_utils

    nonce = np.frombuffer(secrets.token_bytes(16), np.uint8)
    nonce = bytes(np.asarray(multihost_utils.broadcast_one_to_all(nonce))).hex()
    probe = directory / f".gesture_jax_shared_{nonce}"
    if is_primary():
        write_text(probe, nonce)
    barrier("gesture_jax.check_shared: probe written")
    deadline = time.monotonic() + SHARED_PROBE_S
    while not (seen := probe.is_file() and probe.read_text() == nonce):
        if time.monotonic() > deadline:
            break
        time.sleep(0.2)
    seen_by = np.asarray(multihost_utils.process_allgather(np.array([seen]))).ravel()
    if is_primary():
        probe.unlink(missing_ok=True)
    if not seen_by.all():
        blind = ", ".join(str(i) for i in np.flatnonzero(~seen_by))
        raise WorkdirError(
            directory,
            f"this work directory is not shared by the {jax.process_count()} processes of the "
            f"run (process {blind} does not see the file process 0 wrote in its own): give "
            "every process the same directory, on a file system they share",
        )
