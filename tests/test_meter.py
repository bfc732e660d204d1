"""Where a daemon's CPU goes, by stage (``chain.meter``): each stage's time exclusive of
the stages inside it, work from other threads added, and ``/health``'s ``cpu_ms`` from a
real mission's daemons."""

from __future__ import annotations

import threading
import time

import pytest

from bench.scale import cpu_split, healths
from chain.meter import Meter, metered, timed
from flotilla.cluster import Cluster
from flotilla.demo import run_case_study


class Script:
    """A clock that reads out the times it is given, in turn."""

    def __init__(self, *times: float) -> None:
        self.times = list(times)

    def __call__(self) -> float:
        return self.times.pop(0)


def test_a_stage_counts_its_own_time_only_not_that_of_the_stages_inside_it() -> None:
    meter = Meter(clock=Script(0.0, 0.002, 0.005, 0.006, 0.010, 0.011), process=lambda: 1.5)
    with meter.stage("outer"), meter.stage("inner"):  # 0 ms, 2 ms
        pass  # 5 ms, 6 ms
    # 6 ms: nothing between 6 and 10 ms is in a stage
    with meter.stage("inner"):  # 10 ms
        pass  # 11 ms
    assert meter.snapshot() == {"inner": 4.0, "outer": 3.0, "process": 1500.0}


def test_a_stage_left_by_an_exception_is_closed_and_counted() -> None:
    meter = Meter(clock=Script(0.0, 0.004, 0.007, 0.009), process=lambda: 0.0)
    with pytest.raises(ValueError, match="boom"), meter.stage("failing"):
        raise ValueError("boom")
    with meter.stage("next"):
        pass
    assert meter.snapshot() == {"failing": 4.0, "next": 2.0, "process": 0.0}


def test_a_stage_entered_on_another_thread_than_the_first_times_nothing() -> None:
    meter = Meter(clock=Script(0.0, 0.002), process=lambda: 0.0)
    with meter.stage("loop"):  # (this thread's: the first to enter one)
        pass
    errors: list[BaseException] = []

    def elsewhere() -> None:
        try:
            with meter.stage("other"), meter.stage("inner"):
                pass
        except BaseException as exc:  # (a clock read here would find the script empty)
            errors.append(exc)

    worker = threading.Thread(target=elsewhere)
    worker.start()
    worker.join(timeout=30)
    assert errors == []
    assert meter.snapshot() == {"loop": 2.0, "process": 0.0}


def test_work_of_other_threads_is_added_with_the_cpu_they_spent() -> None:
    meter = Meter()

    def busy() -> int:
        deadline = time.thread_time() + 0.02
        n = 0
        while time.thread_time() < deadline:
            n += 1
        return n

    worker = threading.Thread(target=timed(meter, "plan", busy))
    worker.start()
    worker.join(timeout=30)
    meter.add("solve", 0.25)
    took = meter.snapshot()
    assert 20.0 <= took["plan"] < 1000.0  # its own thread's CPU, not the caller's
    assert took["solve"] == 250.0
    assert took["process"] >= took["plan"]


def test_a_metered_method_is_a_stage_of_its_objects_meter_and_keeps_its_name() -> None:
    class Handler:
        def __init__(self) -> None:
            self.meter = Meter(clock=Script(1.0, 1.003), process=lambda: 2.0)

        @metered("handle")
        def handle(self, x: int, *, y: int = 0) -> int:
            """Adds."""
            return x + y

    h = Handler()
    assert h.handle(2, y=3) == 5
    assert Handler.handle.__name__ == "handle" and Handler.handle.__doc__ == "Adds."
    assert h.meter.snapshot() == {"handle": 3.0, "process": 2000.0}


def test_the_bench_splits_a_daemons_cpu_between_two_readings_by_stage() -> None:
    before = {"org": {"cpu_ms": {"tx-in": 10.0, "process": 100.0}}}
    after = {"org": {"cpu_ms": {"tx-in": 25.0, "quote": 5.0, "process": 160.0}}}
    assert cpu_split(before, after) == {
        "org": {"tx-in": 15.0, "quote": 5.0, "other": 40.0, "process": 60.0}
    }


def test_every_daemon_of_a_mission_reports_where_its_cpu_went(flooding: Cluster) -> None:
    run_case_study(flooding, lambda line: None, timeout=120)
    split = {name: health["cpu_ms"] for name, health in healths(flooding).items()}
    for name, cpu in split.items():
        stages = {k: v for k, v in cpu.items() if k != "process"}
        assert all(v >= 0 for v in stages.values()), name
        assert sum(stages.values()) <= cpu["process"] + 1.0, name  # a part of the whole
        assert cpu["block-commit"] > 0 and cpu["block-store"] > 0, name
        if name == "org":  # it validates: it heard the bids, voted and built the blocks
            assert cpu["tx-in"] > 0 and cpu["consensus"] > 0 and cpu["block-build"] > 0
            assert cpu["submit"] > 0
        else:  # each robot applied blocks, decided on them and sent its bids
            assert cpu["block-in"] > 0 and cpu["block-apply"] > 0, name
            assert cpu["allocator"] > 0 and cpu["submit"] > 0 and cpu["ready"] > 0, name
