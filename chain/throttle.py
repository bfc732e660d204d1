"""Log lines for refused messages, rate-limited: a flood of forged or garbage messages must
not become a flood of log (every refusal is still counted in the node's metrics).

Per kind of refusal and source (the sender a reason starts with, ``USV1#7: ...``, or its
first word, ``undecodable: ...``), the first ``burst`` lines of each ``window_ms`` are
written as they come; the rest are counted and summarised in one line when the window
ends (``flush``, called from the node's tick, or the next such refusal). So one peer's
flood does not hide another's refusals.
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


MAX_SOURCES = 1000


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
        source = reason.split(":", 1)[0].split("#", 1)[0][:64].strip()
        key = f"{what} ({source})"
        window = self._windows.get(key)
        if window is None or now_ms - window.start_ms >= self.window_ms:
            if window is not None:
                self._summarise(key, window)
            window = self._windows[key] = _Window(now_ms)
            while len(self._windows) > MAX_SOURCES:  # the oldest windows go first
                old = next(iter(self._windows))
                self._summarise(old, self._windows.pop(old))
        if window.logged < self.burst:
            window.logged += 1
            self.log.warning("rejected %s: %s", what, reason)
        else:
            window.suppressed += 1
            window.last = reason

    def flush(self, now_ms: int) -> None:
        """Summarise and close every window that has ended."""
        for key, window in list(self._windows.items()):
            if now_ms - window.start_ms >= self.window_ms:
                self._summarise(key, window)
                del self._windows[key]

    def _summarise(self, what: str, window: _Window) -> None:
        if window.suppressed:
            self.log.warning(
                "rejected %s: %d more in %d s, not logged one by one (the last: %s)",
                what,
                window.suppressed,
                self.window_ms // 1000,
                window.last,
            )
