"""Log lines for refused messages, rate-limited: a flood of forged or garbage messages must
not become a flood of log (every refusal is still counted in the node's metrics).

Per kind of refusal, the first ``burst`` lines of each ``window_ms`` are written as they
come; the rest are counted and summarised in one line when the window ends (``flush``,
called from the node's tick, or the next refusal of that kind).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any


@dataclass
class _Window:
    start_ms: int
    logged: int = 0
    suppressed: int = 0
    last: str = ""


class ThrottledLog:
    def __init__(
        self,
        log: logging.Logger | logging.LoggerAdapter[Any],
        *,
        burst: int = 10,
        window_ms: int = 10_000,
    ) -> None:
        self.log = log
        self.burst = burst
        self.window_ms = window_ms
        self._windows: dict[str, _Window] = {}

    def rejected(self, what: str, reason: str, now_ms: int) -> None:
        window = self._windows.get(what)
        if window is None or now_ms - window.start_ms >= self.window_ms:
            if window is not None:
                self._summarise(what, window)
            window = self._windows[what] = _Window(now_ms)
        if window.logged < self.burst:
            window.logged += 1
            self.log.warning("rejected %s: %s", what, reason)
        else:
            window.suppressed += 1
            window.last = reason

    def flush(self, now_ms: int) -> None:
        """Summarise and close every window that has ended."""
        for what, window in list(self._windows.items()):
            if now_ms - window.start_ms >= self.window_ms:
                self._summarise(what, window)
                del self._windows[what]

    def _summarise(self, what: str, window: _Window) -> None:
        if window.suppressed:
            self.log.warning(
                "rejected %s: %d more in %d s, not logged one by one (the last: %s)",
                what,
                window.suppressed,
                self.window_ms // 1000,
                window.last,
            )
