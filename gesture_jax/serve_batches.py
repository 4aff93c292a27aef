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
    list of their results; up to ``parts`` calls run at once. The items submitted in one turn
    of the event loop are taken together: by a free call, or while every call runs by the next
    to end. Free calls share them, cut at equal ``size`` but none smaller than ``least`` (a
    call's fixed cost is not worth a core for less). A call's failure goes to each of its
    items."""

    def __init__(
        self,
        pool: concurrent.futures.Executor,
        run: Callable[[list], list],
        parts: int = 1,
        least: int = 1,
        size: Callable[[Any], int] = lambda item: 1,
    ):
        self.pool, self.run, self.size = pool, run, size
        self.parts, self.least = max(1, parts), max(1, least)
        self._waiting: list[tuple[Any, asyncio.Future]] = []
        self._calls: set[asyncio.Task] = set()  # held: the loop keeps weak refs
        self._due = False  # a start is scheduled for this turn's end

    async def submit(self, item):
        """The item's result, once a call with it is done."""
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._waiting.append((item, future))
        if not self._due:
            self._due = True
            loop.call_soon(self._start)
        return await future

    def _start(self) -> None:
        """Calls on the waiting items while calls are free."""
        self._due = False
        while self._waiting and len(self._calls) < self.parts:
            batch = self._share(self.parts - len(self._calls))
            self._waiting = self._waiting[len(batch) :]
            task = asyncio.create_task(self._call(batch))
            self._calls.add(task)
            task.add_done_callback(self._done)

    def _share(self, free: int) -> list:
        """The first of up to ``free`` shares of the waiting items of about equal size, each at
        least ``least`` (all of them when they are too few to share)."""
        sizes = [self.size(item) for item, _ in self._waiting]
        shares = max(1, min(free, sum(sizes) // self.least))
        goal, total = sum(sizes) / shares, 0
        for n, s in enumerate(sizes, start=1):
            total += s
            if total >= goal:
                return self._waiting[:n]
        return self._waiting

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
