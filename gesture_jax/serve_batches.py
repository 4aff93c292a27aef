"""The work of every connection of ``gesture-jax serve`` done together: a connection's item (its
audio push for the network, its BVH window for the rigid fit) waits while the calls in progress
fill the cores, then goes in one batch with those of the other connections, so under load one
call covers every waiting stream rather than one stream per call, while a lone stream's item
starts at once.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from collections.abc import Callable
from typing import Any


class Batcher:
    """Items are done in calls of ``run`` (in ``pool``), ``run`` mapping a list of items to a
    list of their results; up to ``parts`` calls run at once. An item submitted while a call is
    free starts one at once; one submitted while every call runs waits, and the next call to
    end takes every waiting item in one call. A call's failure goes to each of its items."""

    def __init__(
        self,
        pool: concurrent.futures.Executor,
        run: Callable[[list], list],
        parts: int = 1,
    ):
        self.pool, self.run, self.parts = pool, run, max(1, parts)
        self._waiting: list[tuple[Any, asyncio.Future]] = []
        self._calls: set[asyncio.Task] = set()  # held: the loop keeps weak refs

    async def submit(self, item):
        """The item's result, once a call with it is done."""
        future = asyncio.get_running_loop().create_future()
        self._waiting.append((item, future))
        self._start()
        return await future

    def _start(self) -> None:
        """A call on every waiting item, if a call is free."""
        if self._waiting and len(self._calls) < self.parts:
            batch, self._waiting = self._waiting, []
            task = asyncio.create_task(self._call(batch))
            self._calls.add(task)
            task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task) -> None:
        self._calls.discard(task)
        self._start()

    async def _call(self, batch: list) -> None:
        loop = asyncio.get_running_loop()
        try:
            results = await loop.run_in_executor(self.pool, self.run, [i for i, _ in batch])
        except Exception as exc:  # every item of the call gets it
            results = [exc] * len(batch)
        for (_, future), result in zip(batch, results):
            if future.done():
                continue
            if isinstance(result, Exception):
                future.set_exception(result)
            else:
                future.set_result(result)
