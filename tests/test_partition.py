"""A partition between real daemons, each in a network namespace of its own: the side
without a quorum of validators commits nothing and forks nothing; the majority goes on,
finds the cut-off robot lost, and everyone agrees again once the partition heals."""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from alloc.case_study import CASE_STUDY_MISSION
from chain.keys import load_or_create_signer
from flotilla.cluster import EXAMPLES, eventually
from tests.netns import Hosts, needs_root

BIN = Path(sys.executable).parent
NAMES = ["org", "USV1", "UAV1", "UAV2"]
TIMEOUT = 60


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    h = Hosts()
    try:
        h.create(NAMES)
        yield h
    finally:
        h.destroy()


class Fleet:
    def __init__(self, hosts: Hosts, base: Path) -> None:
        self.hosts, self.base = hosts, base
        self.token = secrets.token_urlsafe(16)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.logs: dict[str, Any] = {}

    def url(self, name: str) -> str:
        return f"http://{self.hosts.control[name]}:8000"

    def start(self) -> None:
        (self.base / "org").mkdir(parents=True, exist_ok=True)
        org_key = load_or_create_signer("org", self.base / "org").public_key
        env = {**os.environ, "FLOTILLA_API_TOKEN": self.token, "FLOTILLA_ORGANISATIONS": org_key}
        org_data = self.hosts.data["org"]
        for name in NAMES:
            kind = "orgd" if name == "org" else "robotd"
            config = EXAMPLES / ("org.toml" if name == "org" else f"{name}.toml")
            argv = [
                str(BIN / kind), "--config", str(config), "--data-dir", str(self.base / name),
                "--api", f"{self.hosts.control[name]}:8000",
                "--zenoh-listen", f"tcp/{self.hosts.data[name]}:7447",
            ]  # fmt: skip
            if name != "org":
                argv += ["--zenoh-connect", f"tcp/{org_data}:7447"]
            self.logs[name] = open(self.base / f"{name}.log", "wb")  # noqa: SIM115 (closed in stop)
            self.procs[name] = subprocess.Popen(
                self.hosts.command(name, argv), env=env, stdout=self.logs[name], stderr=subprocess.STDOUT
            )  # fmt: skip
        for name in NAMES:
            eventually(
                lambda n=name: httpx.get(f"{self.url(n)}/health", timeout=2).status_code == 200,
                timeout=TIMEOUT,
                what=f"{name}'s API",
            )
        for name in NAMES[1:]:  # enrolled by their keys (flotilla enrol pin)
            key = self.get(name, "/health")["public_key"]
            pinned = self.call("org", "POST", "/enrolments", {"robot": name, "key": key})
            assert pinned.status_code == 201, pinned.text

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        for log in self.logs.values():
            log.close()

    def call(self, name: str, method: str, path: str, body: Any = None) -> httpx.Response:
        return httpx.request(
            method, f"{self.url(name)}{path}", json=body, timeout=10,
            headers={"Authorization": f"Bearer {self.token}"},
        )  # fmt: skip

    def committed(self, name: str, chain_id: str, tx_id: str) -> bool:
        """Whether ``name`` has ``tx_id`` in a block (a peer not yet told of it answers
        404: not yet)."""
        r = self.call(name, "GET", f"/chains/{chain_id}/transactions/{tx_id}")
        return r.status_code == 200 and r.json()["status"] == "committed"

    def get(self, name: str, path: str) -> Any:
        r = self.call(name, "GET", path)
        assert r.status_code == 200, r.text
        return r.json()

    def headers(self, name: str, chain_id: str) -> list[dict[str, Any]]:
        return [
            b["block"]["header"] for b in self.get(name, f"/chains/{chain_id}/blocks?limit=500")
        ]

    def new_chain(self, body: dict[str, Any]) -> str:
        """A chain created by org (retried while a robot validator is not reachable yet)
        and joined by every robot."""

        def create() -> str | None:
            r = self.call("org", "POST", "/chains", body)
            return None if r.status_code == 404 else str(r.json()["chain_id"])

        chain_id: str = eventually(create, timeout=TIMEOUT, interval=0.3, what="the chain")
        eventually(
            lambda: all(
                self.call(n, "GET", f"/chains/{chain_id}").status_code == 200 for n in NAMES
            ),
            timeout=TIMEOUT,
            what="every robot to join",
        )
        return chain_id

    def one_chain(self, chain_id: str) -> None:
        """Every peer holds the same header at every height it has (no fork; a peer may be
        a block or two behind while read), and they come to the same head."""
        chains = [self.headers(n, chain_id) for n in NAMES]
        for chain in chains:
            shorter = min(len(chain), len(chains[0]))
            assert chain[:shorter] == chains[0][:shorter]
        eventually(
            lambda: len({self.get(n, f"/chains/{chain_id}")["head_hash"] for n in NAMES}) == 1,
            timeout=TIMEOUT,
            what="one head everywhere",
        )


@pytest.fixture
def fleet(hosts: Hosts, tmp_path: Path) -> Iterator[Fleet]:
    f = Fleet(hosts, tmp_path)
    try:
        f.start()
        yield f
    finally:
        f.stop()


def final_everywhere(fleet: Fleet, chain_id: str, names: list[str]) -> dict[str, Any]:
    def probe() -> dict[str, Any] | None:
        views = {n: fleet.get(n, f"/chains/{chain_id}/allocation") for n in names}
        heads = {(v["status"], v["height"], v["head_hash"]) for v in views.values()}
        return views if len(heads) == 1 and next(iter(heads))[0] == "final" else None

    return eventually(probe, timeout=TIMEOUT, interval=0.1, what=f"final on {names}")


@needs_root
def test_a_minority_behind_a_partition_neither_commits_nor_forks(
    fleet: Fleet, hosts: Hosts, capsys: pytest.CaptureFixture[str]
) -> None:
    chain_id = fleet.new_chain({"name": "flood", "validators": NAMES, "strategy": "market"})
    assert (
        fleet.call("org", "POST", f"/chains/{chain_id}/mission", CASE_STUDY_MISSION).status_code
        == 202
    )
    views = final_everywhere(fleet, chain_id, NAMES)
    assert views["org"]["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    before = views["UAV2"]["height"]

    cut = time.monotonic()
    hosts.cut("UAV2")  # one validator of four: the other three are a quorum
    note = fleet.call(
        "UAV2",
        "POST",
        f"/chains/{chain_id}/transactions",
        {"payload": {"kind": "note", "data": "alone"}},
    )
    assert note.status_code == 202  # acknowledged: kept, and sent until it commits
    majority = ["org", "USV1", "UAV1"]
    views = eventually(
        lambda: (v := final_everywhere(fleet, chain_id, majority))["org"]["lost"] == ["UAV2"] and v,
        timeout=TIMEOUT,
        what="the majority to go on without UAV2",
    )
    with capsys.disabled():
        print(
            f"\n  [measured] partition: the majority final without UAV2 after {time.monotonic() - cut:.2f} s"
        )
    assert views["org"]["assignments"] == {"t1": "USV1", "t2": "UAV1"}
    for _ in range(10):  # meanwhile the minority stays where it was
        assert fleet.get("UAV2", f"/chains/{chain_id}")["height"] == before
        time.sleep(0.3)
    assert (
        fleet.get("UAV2", f"/chains/{chain_id}/transactions/{note.json()['tx_ids'][0]}")["status"]
        == "pending"
    )
    ahead, behind = fleet.headers("org", chain_id), fleet.headers("UAV2", chain_id)
    assert len(ahead) > len(behind) and ahead[: len(behind)] == behind  # no fork: a prefix

    hosts.mend("UAV2")
    views = eventually(
        lambda: (v := final_everywhere(fleet, chain_id, NAMES))["org"]["lost"] == [] and v,
        timeout=TIMEOUT,
        what="UAV2 back and everyone final",
    )
    assert views["UAV2"]["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
    assert (
        fleet.get("UAV2", f"/chains/{chain_id}/transactions/{note.json()['tx_ids'][0]}")["status"]
        == "committed"
    )
    fleet.one_chain(chain_id)


@needs_root
def test_a_partition_into_two_halves_stops_both_and_forks_neither(
    fleet: Fleet, hosts: Hosts
) -> None:
    """Two validators on each side: neither side is a quorum of three. Nothing commits on
    either side (each still talks within itself), and once the halves meet again the chain
    goes on as one."""

    chain_id = fleet.new_chain({"name": "halves", "validators": NAMES})
    heights = {n: fleet.get(n, f"/chains/{chain_id}")["height"] for n in NAMES}
    side = ["UAV1", "UAV2"]
    hosts.split(side)
    try:
        eventually(  # the links across lapse (their lease is a second)
            lambda: not set(side) & set(fleet.get("org", "/health")["peers"]),
            timeout=TIMEOUT,
            what="org to lose sight of the other side",
        )
        notes = {
            n: fleet.call(n, "POST", f"/chains/{chain_id}/transactions", {"payload": {"kind": "note", "data": n}})
            for n in ("org", "UAV1")
        }  # fmt: skip
        assert all(r.status_code == 202 for r in notes.values())
        # several rounds' time: none may commit on either side. org has started the
        # height (it has transactions to order) and never sees more than its side's two
        # votes of a kind, short of the three a decision needs. (How many of them it has
        # seen at a given moment depends on Zenoh: a cut link stalls what it receives for
        # a few seconds, see the README.)
        samples = []
        for _ in range(40):
            samples.append(fleet.get("org", f"/chains/{chain_id}")["consensus"])
            time.sleep(0.1)
        assert all(c["step"] != "waiting" for c in samples), samples
        assert all(c["prevotes"] <= 2 and c["precommits"] <= 2 for c in samples), samples
        for n in NAMES:
            assert fleet.get(n, f"/chains/{chain_id}")["height"] == heights[n], f"{n} committed"
    finally:
        hosts.heal(side)
    for n, r in notes.items():
        tx = r.json()["tx_ids"][0]
        eventually(
            lambda n=n, tx=tx: all(fleet.committed(m, chain_id, tx) for m in NAMES),
            timeout=TIMEOUT,
            what=f"{n}'s note committed everywhere",
        )
    fleet.one_chain(chain_id)
