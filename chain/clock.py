"""Time, as the node sees it: one ``Clock`` passed in, never read from the system inside.

``now_ms`` is wall-clock time in milliseconds (block timestamps, and the bound on how far
in the future a block may claim to be); ``call_later`` runs a function on the node's
thread after a delay and returns a handle whose ``cancel`` withdraws it. ``LoopClock``
serves the daemons from the asyncio loop; the simulator has its own virtual clock.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from typing import Protocol


class Timer(Protocol):
    def cancel(self) -> None: ...


class Clock(Protocol):
    def now_ms(self) -> int: ...

    def call_later(self, delay_ms: int, fn: Callable[[], None]) -> Timer: ...


class LoopClock:
    """The system's wall clock and the running asyncio loop's timers."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop

    def now_ms(self) -> int:
        return int(time.time() * 1000)

    def call_later(self, delay_ms: int, fn: Callable[[], None]) -> Timer:
        loop = self._loop or asyncio.get_running_loop()
        return loop.call_later(max(delay_ms, 0) / 1000, fn)
