"""Stopping training cleanly on SIGTERM, which SLURM's ``scancel`` and preemption send (then
SIGKILL after a grace period).

:class:`Watch` is asked once per host step (one epoch) by every process alike; it answers True at
the step where the run should save a checkpoint and stop. In one process that is the first step
after a SIGTERM (a handler it installs for its ``with`` block, the previous one restored after).
With several processes JAX's preemption service already owns SIGTERM (``jax.distributed`` installs
its notifier) and passes the notice to every process; the step is JAX's preemption sync point
(``multihost_utils.reached_preemption_sync_point``), the same on all of them, so they all save
the same epoch.
"""

from __future__ import annotations

import signal
import threading

import jax


class Watch:
    """Watches for SIGTERM during a ``with`` block; :meth:`reached` once per step."""

    def __init__(self) -> None:
        self._step = 0
        self._signalled = threading.Event()
        self._previous = None
        self._several = False

    def __enter__(self) -> Watch:
        self._several = jax.process_count() > 1
        if not self._several and threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGTERM, self._on_sigterm)
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGTERM, self._previous)
            self._previous = None

    def _on_sigterm(self, signum, frame) -> None:
        self._signalled.set()

    def reached(self) -> bool:
        """Whether to save and stop now (every process must call this at each step, in step)."""
        self._step += 1
        if self._several:
            from jax.experimental import multihost_utils

            return bool(multihost_utils.reached_preemption_sync_point(self._step))
        return self._signalled.is_set()
