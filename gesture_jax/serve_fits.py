"""The rigid fits of every connection of ``gesture-jax serve`` solved together: a BVH stream's
windows (:class:`gesture_jax.rigid_stream.Window`) wait for the solve in progress, then go in
one batch with those of the other connections, so under load a solve covers every waiting stream
rather than one stream per call.
"""

from __future__ import annotations

import asyncio
import concurrent.futures

import numpy as np

from gesture_jax import rigid_stream


class FitBatcher:
    """The rigid fits of all connections together: windows submitted while a solve runs are
    solved together in the next, one :func:`gesture_jax.rigid_stream.solve_windows` call
    (compiled fits run one at a time, ``rigid.SOLVING``: splitting a batch would only queue)."""

    def __init__(self, pool: concurrent.futures.Executor):
        self.pool = pool
        self._waiting: list[tuple[rigid_stream.Window, asyncio.Future]] = []
        self._running = False
        self.batch_sizes: list[int] = []  # windows per solve (the load benchmark reads it)

    async def solve(self, window: rigid_stream.Window) -> np.ndarray:
        """The solved window (as ``solve_windows`` gives it, for ``StreamingFit.finish``)."""
        future = asyncio.get_running_loop().create_future()
        self._waiting.append((window, future))
        if not self._running:
            self._running = True
            self._task = asyncio.create_task(self._drain())  # held: the loop keeps weak refs
        return await future

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            while self._waiting:
                batch, self._waiting = self._waiting, []
                self.batch_sizes.append(len(batch))
                windows = [w for w, _ in batch]
                try:
                    solved = await loop.run_in_executor(
                        self.pool, rigid_stream.solve_windows, windows
                    )
                except Exception as exc:  # every waiting stream gets the failure
                    solved = [exc] * len(batch)
                for (_, future), values in zip(batch, solved):
                    if future.done():
                        continue
                    if isinstance(values, Exception):
                        future.set_exception(values)
                    else:
                        future.set_result(values)
        finally:
            self._running = False
