"""Where a daemon's CPU goes, by stage: ``/health`` reports it as ``cpu_ms``, and
``python -m bench.scale --breakdown`` reads it before and after a mission.

A stage is timed by the CPU clock of the thread that runs it (the event loop's, for
everything the node does), *exclusive* of the stages nested in it: a robot's allocator
answering a block (``allocator``) submits a transaction (``submit``) inside the
observers the block's commit tells (``observers``), and each millisecond counts once,
under the innermost stage. Work done in another thread (a plan, a MILP) is added with
the CPU time that thread spent (``add``). ``process`` is the whole process's CPU (every
thread: Zenoh's own, the HTTP server), so what no stage names is ``process`` less the
sum of the stages. A garbage collection counts under the stage it interrupts.

Timing a stage costs two readings of the thread's CPU clock (a microsecond or so): a
few dozen a block, against the milliseconds a block costs.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from functools import wraps
from types import TracebackType
from typing import Concatenate, ParamSpec, Protocol, TypeVar, cast

P = ParamSpec("P")
R = TypeVar("R")


class Meter:
    def __init__(
        self,
        clock: Callable[[], float] = time.thread_time,
        process: Callable[[], float] = time.process_time,
    ) -> None:
        self._clock = clock
        self._process = process
        self._seconds: dict[str, float] = {}  # (the stages: their thread's only)
        self._added: dict[str, float] = {}  # (``add``: from any thread, under the lock)
        self._stack: list[str] = []
        self._mark = 0.0
        self._stages: dict[str, _Stage] = {}
        self._lock = threading.Lock()  # (``add`` comes from other threads)
        self._owner: int | None = None  # the thread the stages are timed on

    def stage(self, name: str) -> _Stage:
        """A context manager timing ``name`` on this thread, exclusive of the stages
        entered inside it. Stages are timed on one thread, the first to enter one (the
        node's event loop); on any other they time nothing."""
        made = self._stages.get(name)
        if made is None:
            made = self._stages[name] = _Stage(self, name)
        return made

    def add(self, name: str, seconds: float) -> None:
        """``seconds`` of CPU spent on ``name`` by another thread."""
        with self._lock:
            self._added[name] = self._added.get(name, 0.0) + seconds

    def _switch(self, push: str | None) -> None:
        me = threading.get_ident()
        if self._owner != me:
            if self._owner is not None:
                return
            self._owner = me
        now = self._clock()
        stack = self._stack
        if stack:
            top = stack[-1]
            self._seconds[top] = self._seconds.get(top, 0.0) + (now - self._mark)
        if push is None:
            stack.pop()
        else:
            stack.append(push)
        self._mark = now

    def snapshot(self) -> dict[str, float]:
        """Milliseconds by stage (a stage still open counts up to its last change), and
        ``process``: the process's CPU so far. From the stages' thread (the API runs on
        the event loop's)."""
        seconds = dict(self._seconds)
        with self._lock:
            for name, more in self._added.items():
                seconds[name] = seconds.get(name, 0.0) + more
        out = {name: round(s * 1000, 3) for name, s in sorted(seconds.items())}
        out["process"] = round(self._process() * 1000, 3)
        return out


class _Stage:
    __slots__ = ("meter", "name")

    def __init__(self, meter: Meter, name: str) -> None:
        self.meter = meter
        self.name = name

    def __enter__(self) -> None:
        self.meter._switch(self.name)

    def __exit__(
        self,
        kind: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.meter._switch(None)


def timed(meter: Meter, name: str, fn: Callable[P, R]) -> Callable[P, R]:
    """``fn``, its CPU time on whichever thread calls it added to ``name`` (for work
    handed to a worker thread)."""

    def run(*args: P.args, **kwargs: P.kwargs) -> R:
        start = time.thread_time()
        try:
            return fn(*args, **kwargs)
        finally:
            meter.add(name, time.thread_time() - start)

    return run


class HasMeter(Protocol):
    meter: Meter


S = TypeVar("S", bound=HasMeter)


def metered(
    name: str,
) -> Callable[[Callable[Concatenate[S, P], R]], Callable[Concatenate[S, P], R]]:
    """A method timed as the stage ``name`` of its object's ``meter``."""

    def wrap(method: Callable[Concatenate[S, P], R]) -> Callable[Concatenate[S, P], R]:
        def run(self: S, *args: P.args, **kwargs: P.kwargs) -> R:
            with self.meter.stage(name):
                return method(self, *args, **kwargs)

        return cast(Callable[Concatenate[S, P], R], wraps(method)(run))

    return wrap
