"""The work of every connection of ``gesture-jax serve`` done together: a connection's item (its
audio push for the network, its BVH window for the rigid fit) waits for the call in progress,
then goes in one batch with those of the other connections, so under load one call covers every
waiting stream rather than one stream per call. The batch can be split across the cores.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from typing import Any


class Batcher:
    """Items submitted while a call runs are done together in the next: ``parts`` calls of
    ``run`` at once (each on a share of the batch, in ``pool``), ``run`` mapping a list of items
    to a list of their results. A call's failure goes to each of its waiting items."""

    def __init__(
        self,
        pool: concurrent.futures.Executor,
        run: Callable[[list], list],
        parts: int = 1,
    ):
        self.pool, self.run, self.parts = pool, run, max(1, parts)
        self._waiting: list[tuple[Any, asyncio.Future]] = []
        self._running = False

    async def submit(self, item):
        """The item's result, once a batch with it is done."""
        future = asyncio.get_running_loop().create_future()
        self._waiting.append((item, future))
        if not self._running:
            self._running = True
            self._task = asyncio.create_task(self._drain())  # held: the loop keeps weak refs
        return await future

    async def _drain(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            while self._waiting:
                batch, self._waiting = self._waiting, []
                items = [item for item, _ in batch]
                k = min(self.parts, len(items))
                cuts = [len(items) * i // k for i in range(k + 1)]
                parts = [items[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
                results = await asyncio.gather(
                    *(loop.run_in_executor(self.pool, self.run, p) for p in parts),
                    return_exceptions=True,
                )
                done = [
                    r
                    for p, part in zip(parts, results)
                    for r in ([part] * len(p) if isinstance(part, Exception) else part)
                ]
                for (_, future), result in zip(batch, done):
                    if future.done():
                        continue
                    if isinstance(result, Exception):
                        future.set_exception(result)
                    else:
                        future.set_result(result)
        finally:
            self._running = False
