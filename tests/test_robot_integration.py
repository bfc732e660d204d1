"""The robot's control software hears of its tasks without polling: SSE on
``GET /robot/events`` and the ``[hook]`` command or webhook, on real daemons."""

from __future__ import annotations

import json
import secrets
import sys
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, HTTPServer
from pathlib import Path
from typing import Any, ClassVar

import httpx
import pytest

from flotilla.cluster import CASE_STUDY_ROBOTS, EXAMPLES, Cluster, eventually, free_port, json_of
from flotilla.demo import iter_sse, run_case_study

ROOT = Path(__file__).resolve().parent.parent


class Receiver(BaseHTTPRequestHandler):
    events: ClassVar[list[dict[str, Any]]] = []

    def do_POST(self) -> None:
        Receiver.events.append(json.loads(self.rfile.read(int(self.headers["content-length"]))))
        self.send_response(204)
        self.end_headers()

    def log_message(self, *args: Any) -> None:
        return


@pytest.fixture
def webhook() -> Iterator[str]:
    Receiver.events = []
    server = HTTPServer(("127.0.0.1", free_port()), Receiver)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/tasks"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


@pytest.fixture
def hooked(tmp_path: Path, webhook: str) -> Iterator[tuple[Cluster, Path]]:
    """The case study with UAV2 running the example hook command and a webhook."""
    log = tmp_path / "uav2-tasks.jsonl"
    config = tmp_path / "UAV2.toml"
    hook = f'command = "{sys.executable} {ROOT / "examples/hooks/log_tasks.py"} {log}"\nurl = "{webhook}"\n'
    config.write_text(
        (EXAMPLES / "UAV2.toml").read_text().replace("[zenoh]", f"[hook]\n{hook}\n[zenoh]")
    )
    cluster = Cluster(tmp_path / "cluster", secrets.token_urlsafe(16))
    cluster.add("org", "orgd", EXAMPLES / "org.toml")
    for robot in CASE_STUDY_ROBOTS:
        path = config if robot == "UAV2" else EXAMPLES / f"{robot}.toml"
        cluster.add(robot, "robotd", path, connect_to="org")
    with cluster.running():
        yield cluster, log


def test_robot_events_and_hooks_follow_the_robots_tasks(hooked: tuple[Cluster, Path]) -> None:
    cluster, log = hooked
    seen: list[dict[str, Any]] = []
    ready = threading.Event()

    def listen() -> None:
        url = f"{cluster.daemons['UAV2'].url}/robot/events"
        with httpx.stream("GET", url, timeout=httpx.Timeout(10, read=60)) as response:
            for kind, data in iter_sse(response):
                if kind == "hello":
                    ready.set()
                    continue
                seen.append(json.loads(data))
                if seen[-1]["status"] == "final":
                    return

    listener = threading.Thread(target=listen, daemon=True)
    listener.start()
    assert ready.wait(10)
    run_case_study(cluster, lambda line: None, timeout=60)
    listener.join(30)
    assert not listener.is_alive()
    assert seen[0]["status"] == "bidding"
    assert [e["height"] for e in seen] == sorted(e["height"] for e in seen)
    # Whether UAV2 held t2 for a block before UAV1's higher bid depends on timing; each
    # event's added and removed lists must tell the same story as its task lists.
    before: set[str] = set()
    for event in seen:
        now = {t["id"] for t in event["tasks"]}
        assert set(event["added"]) == now - before
        assert set(event["removed"]) == before - now
        before = now
    assert [t["id"] for t in seen[-1]["tasks"]] == ["t3"]
    assert seen[-1]["tasks"][0]["region"] == "regionB"
    assert seen[-1]["tasks"][0]["position"] == [40, 10]

    def hook_saw_final() -> bool:
        lines = log.read_text().splitlines() if log.exists() else []
        return bool(lines) and json.loads(lines[-1])["status"] == "final"

    eventually(hook_saw_final, timeout=30, what="the hook command to see the final allocation")
    eventually(
        lambda: Receiver.events and Receiver.events[-1]["status"] == "final",
        timeout=30,
        what="the webhook",
    )
    assert [t["id"] for t in Receiver.events[-1]["tasks"]] == ["t3"]
    assert (
        json_of(httpx.get(f"{cluster.daemons['UAV2'].url}/health"))["metrics"].get(
            "rejected-status", 0
        )
        == 0
    )
