"""asyncio around the node: awaiting its callbacks, and background tasks that fail alone.

The node (``chain.node``) is driven by callbacks so that it runs unchanged in the
simulator; the REST API awaits. ``until_done`` turns a call that reports back through a
``done`` callback into an awaitable; ``query`` does the same for a transport query.
``TaskSet`` runs background coroutines whose failure is logged and counted, never fatal,
and cancels them all on ``close``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from chain.transport import Transport

T = TypeVar("T")


async def until_done(start: Callable[[Callable[[T], None]], Any], timeout: float = 30.0) -> T:
    """``start(done)`` begins the work; wait until it calls ``done(result)``."""
    loop = asyncio.get_running_loop()
    future: asyncio.Future[T] = loop.create_future()

    def done(result: T) -> None:
        if not future.done():
            future.set_result(result)

    start(done)
    return await asyncio.wait_for(future, timeout)


async def query(transport: Transport, selector: str, timeout_ms: int) -> list[tuple[str, bytes]]:
    def start(done: Callable[[list[tuple[str, bytes]]], None]) -> None:
        transport.query(selector, done, timeout_ms=timeout_ms)

    return await until_done(start, timeout=timeout_ms / 1000 + 5)


class TaskSet:
    def __init__(self, log: logging.Logger | logging.LoggerAdapter, metrics: Counter[str]) -> None:  # type: ignore[type-arg]
        self.log = log
        self.metrics = metrics
        self._tasks: set[asyncio.Task[Any]] = set()

    def spawn(self, coro: Coroutine[Any, Any, Any]) -> None:
        task = asyncio.get_running_loop().create_task(self._guarded(coro))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _guarded(self, coro: Coroutine[Any, Any, Any]) -> None:
        # One failed background job (a solve, a hook) must not take the daemon down.
        try:
            await coro
        except asyncio.CancelledError:
            raise
        except Exception:
            self.metrics["task-errors"] += 1
            self.log.exception("background task failed")

    async def close(self) -> None:
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
