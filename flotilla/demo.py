"""``flotilla demo``: the paper's flooding case study (section 4) on four real daemons.

It starts orgd and the robots USV1, UAV1 and UAV2 on loopback, then plays the paper's
script through the REST API: createBlockchain(bcTaskAlloc1), shareBlockchain with the
three robots, insertTransaction of the roles and the tasks. The robots bid on their own;
the demo prints every percept as the organisation perceives it, then the final allocation
as each of the four peers computes it, and stops the daemons.
"""

from __future__ import annotations

import json
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from alloc.case_study import PAPER_ALLOCATION
from flotilla.cluster import (
    CASE_STUDY_ROBOTS,
    EXAMPLES,
    Cluster,
    eventually,
    flooding_cluster,
    json_of,
    read_terms,
)


def iter_sse(
    response: httpx.Response, stop: threading.Event | None = None, *, pings: bool = False
) -> Any:
    """(event, data) pairs from a text/event-stream response, until ``stop`` is set; with
    ``pings`` the server's keep-alive comments come through as ("ping", "")."""
    event, data = "message", list[str]()
    for line in response.iter_lines():
        if stop is not None and stop.is_set():
            return
        if not line:
            if data:
                yield event, "\n".join(data)
            event, data = "message", []
        elif line.startswith(":"):
            if pings:
                yield "ping", ""
        elif line.startswith("event:"):
            event = line[6:].strip()
        elif line.startswith("data:"):
            data.append(line[5:].strip())


class PerceptPrinter(threading.Thread):
    """Prints the organisation's percepts (SSE) as the paper writes them."""

    def __init__(self, url: str, out: Callable[[str], None]) -> None:
        super().__init__(daemon=True)
        self.url, self.out = url, out
        self.ready = threading.Event()
        self.done = threading.Event()
        self.client = httpx.Client(timeout=httpx.Timeout(5, read=None))

    def run(self) -> None:
        try:
            with self.client.stream("GET", self.url) as response:
                for event, data in iter_sse(response, self.done):
                    if event == "hello":
                        self.ready.set()
                    elif event == "transaction":
                        self._print(json.loads(data))
        except (httpx.HTTPError, RuntimeError):
            return  # the stream was closed under us: the demo is over

    def close(self) -> None:
        self.done.set()
        self.join(5)  # the server pings every second, so the reader notices within one
        self.client.close()

    def _print(self, tx: dict[str, Any]) -> None:
        kind = tx["payload"]["kind"]
        if kind == "declare":
            utilities = ", ".join(
                f"{k}: {v / 1000:g}" for k, v in tx["payload"]["utilities"].items()
            )
            self.out(
                f"  block {tx['height']:>2}  {tx['sender']:<5} declares capacity "
                f"{tx['payload']['max_tasks']}, utilities {{{utilities}}}"
            )
        elif kind == "propose":
            pairs = ", ".join(f"{k}→{v}" for k, v in tx["payload"]["assignments"].items())
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} proposes {{{pairs}}}")
        elif kind == "bundle":
            bids = "; ".join(
                f"{'+'.join(b['units'])}: {b['value_milli'] / 1000:g}"
                for b in tx["payload"]["bundles"]
            )
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} bids bundles {{{bids}}}")
        elif kind == "offer":
            pairs = ", ".join(f"{r}: {'+'.join(u)}" for r, u in tx["payload"]["bids"].items())
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} offers {{{pairs}}}")
        elif kind == "quote":
            prices = ", ".join(f"{u}: {v / 1000:g}" for u, v in tx["payload"]["units"].items())
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} quotes prices {{{prices}}}")
        elif kind == "agree":
            self.out(
                f"  block {tx['height']:>2}  {tx['sender']} agrees (basis {tx['payload']['basis']})"
            )
        elif tx["term"]:
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} {tx['term']}")
        else:
            self.out(f"  block {tx['height']:>2}  {tx['sender']:<5} {kind}")


def wait_final(cluster: Cluster, chain_id: str, timeout: float) -> dict[str, dict[str, Any]]:
    """Poll every peer until all report the same final allocation at the same head."""
    clients = {
        name: httpx.Client(base_url=d.url, timeout=10) for name, d in cluster.daemons.items()
    }

    def probe() -> dict[str, dict[str, Any]] | None:
        views = {}
        for name, client in clients.items():
            response = client.get(f"/chains/{chain_id}/allocation")
            if response.status_code != 200:
                return None
            views[name] = response.json()
        heads = {(v["status"], v["height"], v["head_hash"]) for v in views.values()}
        if len(heads) == 1 and next(iter(heads))[0] == "final":
            return views
        return None

    try:
        return eventually(
            probe, timeout=timeout, interval=0.01, what="a final allocation on all peers"
        )
    finally:
        for client in clients.values():
            client.close()


def run_case_study(
    cluster: Cluster, out: Callable[[str], None], timeout: float = 60, strategy: str = "market"
) -> dict[str, Any]:
    """Play the paper's script on a running cluster; returns the allocation and timings.

    The paper's mechanism is the market (bids, outbid, withdraw); ``strategy="propose"``
    plays the same script under Flotilla's default strategy."""
    org = cluster.client("org")
    out(f"createBlockchain(bcTaskAlloc1)   [strategy: {strategy}]")
    chain = json_of(org.post("/chains", json={"name": "bcTaskAlloc1", "strategy": strategy}))
    chain_id = chain["chain_id"]
    out(f"  -> chain id {chain_id}")
    out(f"shareBlockchain({chain_id[:12]}…, [{', '.join(CASE_STUDY_ROBOTS)}])")

    def share() -> bool:
        r = org.post(f"/chains/{chain_id}/share", json={"members": list(CASE_STUDY_ROBOTS)})
        if r.status_code == 404:  # a robot's peer card is not reachable yet
            return False
        json_of(r)
        return True

    eventually(share, timeout=timeout, interval=0.2, what="the robots to be reachable")

    def joined() -> bool:
        for robot in CASE_STUDY_ROBOTS:
            r = httpx.get(f"{cluster.daemons[robot].url}/chains/{chain_id}")
            if r.status_code != 200 or not r.json()["member"]:
                return False
        return True

    eventually(joined, timeout=timeout, interval=0.05, what="the robots to join")
    out("  -> every robot has joined and holds a copy")
    printer = PerceptPrinter(f"{cluster.daemons['org'].url}/chains/{chain_id}/events", out)
    printer.start()
    try:
        printer.ready.wait(10)
        terms = read_terms(EXAMPLES / "mission.terms")
        setup = [t for t in terms if not t.startswith("task(")]
        tasks = [t for t in terms if t.startswith("task(")]
        out("insertTransaction: regions and roles; then the tasks. Percepts at the organisation:")
        roles = json_of(
            org.post(f"/chains/{chain_id}/transactions", json=[{"term": t} for t in setup])
        )

        def committed() -> bool:
            r = org.get(f"/chains/{chain_id}/transactions/{roles['tx_ids'][-1]}")
            return r.status_code == 200 and r.json()["status"] == "committed"

        eventually(committed, timeout=timeout, what="the roles to be committed")
        posted = time.monotonic()
        posted_tasks = json_of(
            org.post(f"/chains/{chain_id}/transactions", json=[{"term": t} for t in tasks])
        )
        views = wait_final(cluster, chain_id, timeout)
        elapsed = time.monotonic() - posted
        task_tx = json_of(org.get(f"/chains/{chain_id}/transactions/{posted_tasks['tx_ids'][0]}"))
        tasks_block = json_of(org.get(f"/chains/{chain_id}/blocks/{task_tx['height']}"))
        final_block = json_of(org.get(f"/chains/{chain_id}/blocks/{views['org']['height']}"))
        chain_ms = (
            final_block["block"]["header"]["timestamp_ms"]
            - tasks_block["block"]["header"]["timestamp_ms"]
        )
    finally:
        printer.close()
    first = views["org"]
    out("")
    out(
        f"final allocation at height {first['height']} (head {first['head_hash'][:16]}…), "
        f"the same on all {len(views)} peers:"
    )
    for leaf, robot in first["assignments"].items():
        out(f"  {leaf} -> {robot}   (value {first['values'][leaf]})")
    out(
        f"tasks block to final block: {chain_ms} ms ({views['org']['height'] - task_tx['height']}"
        f" blocks); tasks posted to final seen on every peer over REST: {elapsed:.2f} s"
    )
    return {
        "chain_id": chain_id,
        "views": views,
        "seconds_to_final": elapsed,
        "chain_ms_to_final": chain_ms,
    }


def main(keep: bool = False, strategy: str = "market") -> int:
    started = time.monotonic()
    base = Path(tempfile.mkdtemp(prefix="flotilla-demo-"))
    cluster = flooding_cluster(base, secrets.token_urlsafe(16))
    print("starting orgd and robotd USV1, UAV1, UAV2 on loopback …", flush=True)
    try:
        with cluster.running():
            print(f"  up in {time.monotonic() - started:.2f} s", flush=True)
            result = run_case_study(
                cluster, lambda line: print(line, flush=True), strategy=strategy
            )
    except (TimeoutError, RuntimeError) as exc:
        print(f"demo failed: {exc}")
        for daemon in cluster.daemons.values():
            print(f"--- {daemon.name} log (tail) ---\n{daemon.logs()[-2000:]}")
        return 1
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    ok = result["views"]["org"]["assignments"] == PAPER_ALLOCATION
    print(f"{'matches' if ok else 'DIFFERS FROM'} the paper: t1→USV1, t2→UAV1, t3→UAV2")
    print(f"daemons stopped; demo took {time.monotonic() - started:.2f} s")
    return 0 if ok else 1
