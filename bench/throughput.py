"""Chain throughput: committed transactions per second, against the limit of verifying
their signatures.

1. Baseline: raw Ed25519 verifications per second on this machine (libsodium, as
   ``chain.crypto``, no cache): no chain can commit signed transactions faster on one core.
2. The library: ``apply_block`` of blocks of notes from four senders (signatures, rules,
   state root), as every peer verifies each block.
3. Through the API: notes posted in batches to orgd and to a robot of the case study's
   four daemons (orgd the one validator), from the first 202 to the last one committed
   on orgd (``GET /chains/{id}`` ``transactions``).

    python -m bench.throughput [--txs 3000]
"""

from __future__ import annotations

import argparse
import secrets
import statistics
import tempfile
import time
from pathlib import Path

import httpx
from nacl.signing import VerifyKey

from alloc.case_study import case_study_log
from chain.crypto import _verifies
from chain.memory import actor
from chain.rules import apply_block, build_block, sign_tx
from flotilla.cluster import eventually, flooding_cluster, json_of


def verifications_per_s(n: int = 3000) -> float:
    signer = actor("USV1")
    txs = [sign_tx(signer, "c-1", i + 1, {"kind": "note", "data": i}) for i in range(n)]
    public = VerifyKey(bytes.fromhex(signer.public_key))
    items = [(bytes.fromhex(tx.signature), tx.sign_input()) for tx in txs]
    started = time.perf_counter()
    for signature, message in items:
        public.verify(message, signature)
    return n / (time.perf_counter() - started)


def library_tx_per_s(per_block: int, repeat: int = 3) -> float:
    sc = case_study_log()
    robots = [actor(name) for name in ("USV1", "UAV1", "UAV2")]
    senders = [sc.org, *robots]
    txs = [
        sign_tx(senders[i % 4], sc.state.chain_id, i // 4 + 1, {"kind": "note", "data": i})
        for i in range(per_block)
    ]
    block = build_block(sc.state, txs, sc.org, timestamp_ms=sc.clock + 10).block
    samples = []
    for _ in range(repeat):
        _verifies.cache_clear()  # as a peer that sees these transactions for the first time
        started = time.perf_counter()
        apply_block(sc.state, block)
        samples.append(time.perf_counter() - started)
    return per_block / statistics.median(samples)


def api_tx_per_s(total: int, batch: int = 100) -> tuple[float, int]:
    with tempfile.TemporaryDirectory() as tmp:
        cluster = flooding_cluster(Path(tmp), secrets.token_urlsafe(12))
        with cluster.running():
            org = cluster.client("org")
            chain_id = json_of(org.post("/chains", json={"name": "throughput"}))["chain_id"]
            eventually(
                lambda: org.post(f"/chains/{chain_id}/share", json={"members": ["USV1"]})
                .status_code == 200, timeout=60, interval=0.2, what="share",
            )  # fmt: skip
            usv1 = cluster.client("USV1")
            eventually(lambda: usv1.get(f"/chains/{chain_id}").status_code == 200
                       and usv1.get(f"/chains/{chain_id}").json()["member"],
                       timeout=60, what="USV1 to join")  # fmt: skip
            before = json_of(org.get(f"/chains/{chain_id}"))
            started = time.monotonic()
            for start in range(0, total, batch):
                client = org if (start // batch) % 2 == 0 else usv1
                notes = [
                    {"payload": {"kind": "note", "data": n}} for n in range(start, start + batch)
                ]
                json_of(client.post(f"/chains/{chain_id}/transactions", json=notes))
            target = before["transactions"] + total

            def committed() -> dict[str, object] | None:
                view = dict(
                    httpx.get(f"{cluster.daemons['org'].url}/chains/{chain_id}", timeout=30).json()
                )
                return view if view["transactions"] >= target else None

            after = eventually(committed, timeout=300, interval=0.02, what="every note committed")
            elapsed = time.monotonic() - started
            return total / elapsed, int(after["height"]) - int(before["height"])  # type: ignore[call-overload]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--txs", type=int, default=3000)
    args = parser.parse_args(argv)
    print("5. chain throughput (committed transactions per second)")
    print(f"{'path':<58} {'tx/s':>9} {'of the limit':>13}")
    limit = verifications_per_s()
    print(f"{'Ed25519 verifications on one core (the limit)':<58} {limit:>9.0f} {'1.00':>13}")
    for per_block in (100, 1000):
        rate = library_tx_per_s(per_block)
        print(
            f"{f'library: apply_block, {per_block} notes a block':<58} {rate:>9.0f} {rate / limit:>13.2f}"
        )
    rate, blocks = api_tx_per_s(args.txs)
    name = f"API: {args.txs} notes to orgd and USV1, 1 validator ({blocks} blocks)"
    print(f"{name:<58} {rate:>9.0f} {rate / limit:>13.2f}")


if __name__ == "__main__":
    main()
