"""Chain throughput and latency: committed transactions per second, against the limit of
verifying their signatures, and how long a transaction takes to be perceived everywhere.

1. Baseline: raw Ed25519 verifications per second on this machine (libsodium, as
   ``chain.crypto``, no cache): no peer can commit signed transactions faster on one core.
2. The library, one block: ``apply_block`` of blocks of notes from four senders
   (signatures, rules, state root), as every peer verifies each block.
3. The library, four peers: the real nodes of orgd and three robots in one process over
   the in-memory network on a virtual clock (``flotilla.chaos``, no faults), with 1 and 4
   validators; notes submitted in batches to all four, until every peer committed them.
   The four share one core here (each with its own record of verified signatures, as in
   its own process), so this is what a transaction costs the whole fleet.
4. Through the API: the case study's four daemons (orgd, USV1, UAV1, UAV2) as processes,
   with 1 and 4 validators; one client thread per daemon posting batches of notes, from
   the first request until every daemon has committed every note.
5. Latency: notes posted one by one at a steady rate (200 a second, spread over the four
   daemons), each timed from just before its request until the last of the four daemons'
   event streams (``GET /chains/{id}/events``) delivered its percept: p50, p99, worst.

    python -m bench.throughput [--txs 6000] [--rate 200] [--seconds 10] [--plot F]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import secrets
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
from httpx_sse import connect_sse
from nacl.signing import VerifyKey

from alloc.case_study import case_study_log
from bench.plots import save
from chain.crypto import VerifiedSignatures, forget_verified, use_verified
from chain.memory import actor
from chain.model import KIND_ROBOT, Member
from chain.rules import apply_block, build_block, sign_tx
from flotilla.chaos import World, make_config
from flotilla.cluster import CASE_STUDY_ROBOTS, Cluster, eventually, flooding_cluster, json_of

PEERS = ("org", *CASE_STUDY_ROBOTS)
BATCH = 100


def verifications_per_s(n: int = 3000) -> float:
    signer = actor("USV1")
    txs = [sign_tx(signer, "c-1", i + 1, {"kind": "note", "data": i}) for i in range(n)]
    public = VerifyKey(bytes.fromhex(signer.public_key))
    items = [(bytes.fromhex(tx.signature), tx.sign_input()) for tx in txs]
    started = time.perf_counter()
    for signature, message in items:
        public.verify(message, signature)
    return n / (time.perf_counter() - started)


def library_block_tx_per_s(per_block: int, repeat: int = 3) -> float:
    sc = case_study_log()
    robots = [actor(name) for name in CASE_STUDY_ROBOTS]
    senders = [sc.org, *robots]
    txs = [
        sign_tx(senders[i % 4], sc.state.chain_id, i // 4 + 1, {"kind": "note", "data": i})
        for i in range(per_block)
    ]
    block = build_block(sc.state, txs, sc.org, timestamp_ms=sc.clock + 10).block
    samples = []
    for _ in range(repeat):
        forget_verified()  # as a peer that sees these transactions for the first time
        started = time.perf_counter()
        apply_block(sc.state, block)
        samples.append(time.perf_counter() - started)
    return per_block / statistics.median(samples)


def _seed_with_case_study_robots() -> int:
    return next(s for s in range(100) if make_config(s, faults=False).robots == CASE_STUDY_ROBOTS)


def library_peers_tx_per_s(validators: tuple[str, ...], total: int) -> tuple[float, int]:
    """Four real nodes in one process (virtual clock: no waiting is counted, only work)."""
    world = World(make_config(_seed_with_case_study_robots(), faults=False, validators=validators))
    world.net.taps.clear()  # the simulator's own checks of every vote: not the nodes' work
    caches = {name: VerifiedSignatures(65_536) for name in PEERS}
    shared = use_verified(caches["org"])
    world.scheduler.before_event = lambda owner: use_verified(caches.get(owner or "", shared))
    for peer in world.peers.values():
        world.start(peer)
    world.scheduler.run_until(200)
    nodes = {name: world.peers[name].node for name in PEERS}
    org = nodes["org"]
    assert org is not None
    robots = [Member(n, world.peers[n].signer.public_key, KIND_ROBOT) for n in CASE_STUDY_ROBOTS]
    rep = org.create_chain(
        "throughput", list(validators), "propose", [m for m in robots if m.name in validators]
    )
    org.share(rep.local_id, [m for m in robots if m.name not in validators])
    world.scheduler.run_until(world.scheduler.now + 5000)
    chain_id = rep.chain_id
    replicas = []
    for name, node in nodes.items():
        assert node is not None, name
        assert chain_id in node.replicas, f"{name} did not join"
        replicas.append(node.replicas[chain_id])
    target = rep.state.tx_count + total
    height = rep.state.height
    started = time.perf_counter()
    for i, start in enumerate(range(0, total, BATCH)):
        name = PEERS[i % len(PEERS)]
        node = nodes[name]
        assert node is not None
        use_verified(caches[name])
        node.submit(chain_id, [{"kind": "note", "data": n} for n in range(start, start + BATCH)])
    scheduler = world.scheduler
    try:
        while scheduler.step():
            if all(r.state.tx_count >= target for r in replicas):
                break
    finally:
        use_verified(shared)
    elapsed = time.perf_counter() - started
    assert all(r.state.tx_count >= target for r in replicas), "not every note committed"
    return total / elapsed, rep.state.height - height


@contextlib.contextmanager
def four_daemons(validators: int) -> Iterator[tuple[Cluster, str]]:
    """The case study's daemons with a fresh chain of all four (the first ``validators``
    of them validate it)."""
    with tempfile.TemporaryDirectory() as tmp:
        cluster = flooding_cluster(Path(tmp), secrets.token_urlsafe(12))
        with cluster.running():
            org = cluster.client("org")
            chosen = list(PEERS[:validators])
            chain_id = json_of(
                org.post("/chains", json={"name": "throughput", "validators": chosen})
            )["chain_id"]
            rest = [p for p in CASE_STUDY_ROBOTS if p not in chosen]
            if rest:
                eventually(
                    lambda: org.post(f"/chains/{chain_id}/share", json={"members": rest})
                    .status_code == 200, timeout=60, interval=0.2, what="share",
                )  # fmt: skip
            for name in PEERS:
                client = cluster.client(name)
                eventually(
                    lambda c=client: (r := c.get(f"/chains/{chain_id}")).status_code == 200
                    and r.json()["member"], timeout=60, what=f"{name} to join",
                )  # fmt: skip
            yield cluster, chain_id


def committed_everywhere(cluster: Cluster, chain_id: str, target: int) -> bool:
    for name in PEERS:
        view = httpx.get(f"{cluster.daemons[name].url}/chains/{chain_id}", timeout=30).json()
        if view["transactions"] < target:
            return False
    return True


def api_tx_per_s(validators: int, total: int) -> tuple[float, int]:
    with four_daemons(validators) as (cluster, chain_id):
        before = json_of(cluster.client("org").get(f"/chains/{chain_id}"))
        share = total // len(PEERS)
        errors: list[str] = []

        def post_all(name: str, first: int) -> None:
            client = cluster.client(name)
            for start in range(first, first + share, BATCH):
                notes = [
                    {"payload": {"kind": "note", "data": n}} for n in range(start, start + BATCH)
                ]
                r = client.post(f"/chains/{chain_id}/transactions", json=notes)
                if r.status_code != 202:
                    errors.append(f"{name}: {r.status_code} {r.text[:200]}")
                    return

        threads = [
            threading.Thread(target=post_all, args=(name, i * share))
            for i, name in enumerate(PEERS)
        ]
        started = time.monotonic()
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=300)
        if errors:
            raise RuntimeError("; ".join(errors))
        target = before["transactions"] + share * len(PEERS)
        eventually(
            lambda: committed_everywhere(cluster, chain_id, target),
            timeout=300, interval=0.01, what="every note committed everywhere",
        )  # fmt: skip
        elapsed = time.monotonic() - started
        after = json_of(cluster.client("org").get(f"/chains/{chain_id}"))
        return share * len(PEERS) / elapsed, after["height"] - before["height"]


@dataclass
class Latency:
    samples: list[float]  # seconds, insert -> perceived at the last peer
    posted: int

    def percentile(self, p: float) -> float:
        ordered = sorted(self.samples)
        return ordered[min(len(ordered) - 1, int(p / 100 * len(ordered)))]


def latency(validators: int, rate: float, seconds: float, warmup: float = 1.0) -> Latency:
    """Notes at ``rate`` a second for ``seconds`` (the first ``warmup`` seconds not
    counted), each timed until every daemon's event stream delivered it."""
    with four_daemons(validators) as (cluster, chain_id):
        sent: dict[str, float] = {}
        seen: dict[str, dict[str, float]] = {name: {} for name in PEERS}
        stop = threading.Event()
        ready = threading.Barrier(len(PEERS) + 1)

        def listen(name: str) -> None:
            daemon = cluster.daemons[name]
            timeout = httpx.Timeout(10, read=30)
            with (
                httpx.Client(base_url=daemon.url, timeout=timeout) as client,
                connect_sse(client, "GET", f"/chains/{chain_id}/events") as source,
            ):
                ready.wait(timeout=30)
                for event in source.iter_sse():
                    now = time.monotonic()
                    if stop.is_set():
                        return
                    if not event.data:
                        continue
                    percept = json.loads(event.data)
                    if percept.get("type") == "transaction":
                        data = percept["payload"].get("data")
                        if isinstance(data, str) and data.startswith("lat-"):
                            seen[name][data] = now

        listeners = [threading.Thread(target=listen, args=(n,), daemon=True) for n in PEERS]
        for t in listeners:
            t.start()
        ready.wait(timeout=30)
        count = int(rate * seconds)
        t0 = time.monotonic() + 0.2

        def post(k: int, name: str) -> None:
            client = cluster.client(name)
            for i in range(k, count, len(PEERS)):
                due = t0 + i / rate
                if (wait := due - time.monotonic()) > 0:
                    time.sleep(wait)
                marker = f"lat-{i}"
                sent[marker] = time.monotonic()
                json_of(client.post(
                    f"/chains/{chain_id}/transactions",
                    json={"payload": {"kind": "note", "data": marker}},
                ))  # fmt: skip

        posters = [threading.Thread(target=post, args=(k, n)) for k, n in enumerate(PEERS)]
        for t in posters:
            t.start()
        for t in posters:
            t.join(timeout=seconds + 120)
        eventually(
            lambda: all(len(seen[n]) >= count for n in PEERS),
            timeout=120, interval=0.05, what="every percept at every peer",
        )  # fmt: skip
        stop.set()
        counted = [m for m, at in sent.items() if at >= t0 + warmup]
        samples = [max(seen[n][m] for n in PEERS) - sent[m] for m in counted]
        return Latency(samples, count)


def plot(results: dict[str, Latency], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for label, lat in results.items():
        ordered = sorted(s * 1000 for s in lat.samples)
        ax.plot(ordered, [i / len(ordered) for i in range(len(ordered))], label=label)
    ax.axvline(20, color="grey", linestyle=":", label="bar p50 (20 ms)")
    ax.axvline(100, color="grey", linestyle="--", label="bar p99 (100 ms)")
    ax.set_xscale("log")
    ax.set_xlabel("insertTransaction -> perceived at every peer (ms)")
    ax.set_ylabel("fraction of transactions")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    save(fig, path)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--txs", type=int, default=6000, help="notes per throughput run")
    parser.add_argument("--rate", type=float, default=200, help="notes a second, latency run")
    parser.add_argument("--seconds", type=float, default=10, help="length of the latency run")
    parser.add_argument("--plot", type=Path, default=None, help="latency CDF (PNG) here")
    args = parser.parse_args(argv)
    print("5. chain throughput (committed transactions per second)")
    print(f"{'path':<66} {'tx/s':>8} {'of the limit':>13}")
    limit = verifications_per_s()

    def row(name: str, rate: float) -> None:
        print(f"{name:<66} {rate:>8.0f} {rate / limit:>13.2f}", flush=True)

    row("Ed25519 verifications on one core (the limit)", limit)
    for per_block in (100, 1000):
        row(f"library: apply_block, {per_block} notes a block", library_block_tx_per_s(per_block))
    for v in (1, 4):
        rate, blocks = library_peers_tx_per_s(PEERS[:v], args.txs)
        row(f"library: 4 peers in one process, {v} validator(s) ({blocks} blocks)", rate)
    for v in (1, 4):
        rate, blocks = api_tx_per_s(v, args.txs)
        row(f"API: 4 daemons, {v} validator(s), {args.txs} notes ({blocks} blocks)", rate)
    print()
    print(f"6. latency: insertTransaction -> percept at all 4 daemons, {args.rate:.0f} tx/s")
    print(f"{'validators':<14} {'notes':>6} {'p50 ms':>8} {'p99 ms':>8} {'worst ms':>9}")
    results = {}
    for v in (1, 4):
        lat = latency(v, args.rate, args.seconds)
        results[f"{v} validator(s)"] = lat
        print(
            f"{v:<14} {lat.posted:>6} {lat.percentile(50) * 1000:>8.1f} "
            f"{lat.percentile(99) * 1000:>8.1f} {max(lat.samples) * 1000:>9.1f}",
            flush=True,
        )
    if args.plot:
        plot(results, args.plot)


if __name__ == "__main__":
    main()
