"""The server's batches (serve_batches.Batcher): a lone item starts at once, items that arrive
while every call runs go together in the next, free calls share the items of one moment by size
(none below the least), no more calls run at once than asked, and a call's failure reaches its
own items only."""

import asyncio
import concurrent.futures
import threading

import pytest

from gesture_jax.serve_batches import Batcher


class Calls:
    """A ``run`` that records each call's items and the most calls running at once, and holds
    every call until ``release`` is set."""

    def __init__(self):
        self.batches, self.running, self.most = [], 0, 0
        self.release = threading.Event()
        self.lock = threading.Lock()

    def __call__(self, items):
        with self.lock:
            self.batches.append(list(items))
            self.running += 1
            self.most = max(self.most, self.running)
        self.release.wait(10)
        with self.lock:
            self.running -= 1
        if "bad" in items:
            raise ValueError("bad item")
        return [f"done {i}" for i in items]


async def _until(condition):
    for _ in range(1000):
        if condition():
            return
        await asyncio.sleep(0.005)
    raise AssertionError("timed out")


@pytest.mark.parametrize("parts", [1, 2])
def test_items_waiting_for_busy_calls_go_together(parts):
    calls = Calls()
    pool = concurrent.futures.ThreadPoolExecutor(4)

    async def main():
        batcher = Batcher(pool, calls, parts=parts)
        first = [asyncio.create_task(batcher.submit(f"a{k}")) for k in range(parts)]
        await _until(lambda: len(calls.batches) == parts)  # each lone item started a call
        rest = [asyncio.create_task(batcher.submit(f"b{k}")) for k in range(3)]
        await asyncio.sleep(0.05)
        assert len(calls.batches) == parts  # every call busy: the new items wait
        calls.release.set()
        return await asyncio.gather(*first, *rest)

    results = asyncio.run(main())
    assert results == [f"done a{k}" for k in range(parts)] + [f"done b{k}" for k in range(3)]
    assert calls.batches[:parts] == [[f"a{k}"] for k in range(parts)]
    assert calls.batches[parts:] == [["b0", "b1", "b2"]]  # the next call took all three
    assert calls.most == parts


@pytest.mark.parametrize(
    "sizes, shares",
    [
        ([1, 1, 1, 1], [["i0", "i1"], ["i2", "i3"]]),  # two cores, two equal shares
        ([3, 1, 1, 1], [["i0"], ["i1", "i2", "i3"]]),  # cut at equal size, not count
        ([1, 1, 1], [["i0", "i1", "i2"]]),  # 3 < 2 · least: not worth two calls
    ],
)
def test_free_calls_share_the_items_of_one_moment(sizes, shares):
    calls = Calls()
    calls.release.set()
    pool = concurrent.futures.ThreadPoolExecutor(4)
    size = {f"i{k}": s for k, s in enumerate(sizes)}

    async def main():
        batcher = Batcher(pool, calls, parts=2, least=2, size=size.get)
        return await asyncio.gather(*(batcher.submit(item) for item in size))

    assert asyncio.run(main()) == [f"done {item}" for item in size]
    assert calls.batches == shares


def test_a_failing_call_fails_its_own_items_only():
    calls = Calls()
    pool = concurrent.futures.ThreadPoolExecutor(2)

    async def main():
        batcher = Batcher(pool, calls, parts=1)
        blocker = asyncio.create_task(batcher.submit("first"))
        await _until(lambda: calls.batches)
        together = [asyncio.create_task(batcher.submit(i)) for i in ("bad", "other")]
        await asyncio.sleep(0.05)  # both wait for the busy call, then go in one
        calls.release.set()
        later_ok = await blocker
        outcome = await asyncio.gather(*together, return_exceptions=True)
        after = await batcher.submit("after")
        return later_ok, outcome, after

    first, outcome, after = asyncio.run(main())
    assert first == "done first"
    assert all(isinstance(r, ValueError) for r in outcome)  # the call with "bad" failed
    assert after == "done after"  # the batcher goes on
