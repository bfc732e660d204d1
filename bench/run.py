"""``make bench``: Flotilla's benchmarks, each printed beside a baseline measured in the same run.

1. Block verification: blocks of N bids as a validator checks a proposal
   (``validate_block``: signatures, rules, state root) and as a follower checks a
   committed block (``apply_block``: the certificate, rules, state root; the certificate
   vouches for the signatures), against the baseline of verifying the N Ed25519
   signatures alone; then a follower's replay of a 35-robot ``bundles`` mission's blocks
   (decoded and applied), against the same replay checking every signature.
2. The case study end to end: tasks posted to ``final`` on all four real daemons (Zenoh,
   SQLite, HTTP), against the baseline of the same mechanism and chain rules run in memory
   with no network or disk.
3. Sealing (``chain.privacy``): what keeping chains private costs per message (seal and
   open a transaction, a large block; a sealed box, as catch-up replies and chain keys
   use), against the baseline of one Ed25519 signature check, which every message costs
   anyway.
"""

from __future__ import annotations

import argparse
import secrets
import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

from nacl.signing import VerifyKey

from alloc.case_study import CASE_STUDY_MISSION, CASE_STUDY_PROFILES, case_study_log
from alloc.simulation import Simulation
from bench.generators import reference
from chain.crypto import forget_verified, verify
from chain.encoding import encode
from chain.memory import actor
from chain.model import Block, ChainState, Tx, _bid_bytes
from chain.payloads import _units_verdict
from chain.privacy import Boxes, open_sealed, seal
from chain.rules import apply_block, build_block, sign_tx, validate_block, with_commit
from chain.structure import _WHOLE
from chain.wire import Kind, decode_message
from flotilla.cluster import flooding_cluster
from flotilla.demo import run_case_study
from flotilla.instances import parse_instance


def timed(fn: Callable[[], object], repeat: int) -> float:
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def verify_all(keys: dict[str, str], txs: list[Tx]) -> None:
    forget_verified()  # as a peer seeing them first (signing remembers its own)
    for tx in txs:
        verify(keys[tx.sender], tx.signature, tx.sign_input())


def validate_fresh(state: ChainState, block: Block) -> None:
    forget_verified()
    validate_block(state, block)


def bench_blocks(sizes: list[int], repeat: int) -> None:
    print("1. verify and apply one block of N bids (median of", repeat, "runs)")
    print(
        f"{'N':>6} {'validator ms':>13} {'follower ms':>12} {'sigs only ms':>13}"
        f" {'follower µs/tx':>15} {'validator/sigs':>15}"
    )
    for n in sizes:
        sc = case_study_log()
        robots = [actor(f"R{i}") for i in range(n)]
        sc.share(*robots)
        txs = [
            sign_tx(
                r,
                sc.state.chain_id,
                1,
                {"kind": "bid", "task": "t2", "value_milli": 1000 + i, "robot": r.name},
            )
            for i, r in enumerate(robots)
        ]
        block = build_block(sc.state, txs, sc.org, timestamp_ms=sc.clock + 10).block
        validate_s = timed(partial(validate_fresh, sc.state, block.block), repeat)
        apply_s = timed(partial(apply_block, sc.state, block), repeat)
        keys = {r.name: r.public_key for r in robots}
        sigs_s = timed(partial(verify_all, keys, txs), repeat)
        print(
            f"{n:>6} {validate_s * 1e3:>13.2f} {apply_s * 1e3:>12.2f} {sigs_s * 1e3:>13.2f}"
            f" {apply_s / n * 1e6:>15.1f} {validate_s / sigs_s:>14.2f}x"
        )
    bench_replay(repeat)


def bench_replay(repeat: int, robots: int = 35) -> None:
    """A follower's replay of a ``bundles`` mission: every block decoded and applied, as
    a robot daemon takes them, each run with the caches of what it checked and encoded
    of the bids, and of the roots it found whole, before emptied (a follower sees each
    block once; the encodings of the large fields it keeps while they are unchanged stay
    warm, as in a daemon); the baseline checks every signature and every rule of every
    transaction, as a validator does a proposal."""
    mission, profiles = parse_instance(reference(24, robots, 0))
    sim = Simulation(mission, profiles, "bundles")
    start, before = len(sim.log.blocks), sim.log.state
    sim.run()
    blocks = [b.encoded() for b in sim.log.blocks[start:]]
    txs = sum(len(b.block.txs) for b in sim.log.blocks[start:])

    def replay(certified: bool) -> None:
        forget_verified()
        _units_verdict.cache_clear()
        _bid_bytes.cache_clear()
        _WHOLE.clear()
        state = before
        for data in blocks:
            cblock = decode_message(Kind.BLOCK, data)
            if certified:
                state = apply_block(state, cblock)
            else:
                state = with_commit(validate_block(state, cblock.block), cblock.commit)

    every = timed(partial(replay, False), repeat)
    follower = timed(partial(replay, True), repeat)
    print(
        f"a follower's replay of a {robots}-robot bundles mission ({len(blocks)} blocks,"
        f" {txs} transactions): {follower * 1e3:.1f} ms; checking every signature and"
        f" rule (baseline) {every * 1e3:.1f} ms ({follower / every:.2f}x)"
    )


def bench_case_study(runs: int) -> None:
    print(f"\n2. the paper's case study, tasks posted -> final everywhere ({runs} runs)")
    memory = []
    for _ in range(runs):
        sim = Simulation(CASE_STUDY_MISSION, list(CASE_STUDY_PROFILES.values()), "market")
        start = time.perf_counter()
        sim.run()
        memory.append(time.perf_counter() - start)
    real, chain = [], []
    for _ in range(runs):
        with tempfile.TemporaryDirectory() as base:
            cluster = flooding_cluster(Path(base), secrets.token_urlsafe(8))
            with cluster.running():
                result = run_case_study(cluster, lambda line: None)
                real.append(result["seconds_to_final"])
                chain.append(result["chain_ms_to_final"] / 1000)
    print(f"{'setting':<36} {'median s':>9} {'min s':>7} {'max s':>7}")
    print(
        f"{'in memory (baseline: rules only)':<36} {statistics.median(memory):>9.4f} {min(memory):>7.4f} {max(memory):>7.4f}"
    )
    print(
        f"{'4 daemons, block timestamps':<36} {statistics.median(chain):>9.4f} {min(chain):>7.4f} {max(chain):>7.4f}"
    )
    print(
        f"{'4 daemons, seen over REST polling':<36} {statistics.median(real):>9.4f} {min(real):>7.4f} {max(real):>7.4f}"
    )


def bench_sealing(repeat: int) -> None:
    print(f"\n3. sealing on the wire, per message (median of {repeat} runs of 1,000)")
    print(f"{'operation':<44} {'µs':>9} {'vs verify':>10}")
    signer = actor("USV1")
    tx = sign_tx(signer, "c-1", 1, {"kind": "note", "data": "x" * 300})
    data = encode(tx.to_json())
    keys, aad = {0: bytes(32)}, "flotilla/v1/chain/c-1/tx"
    boxes = Boxes(signer, secrets.token_bytes)
    block = b"x" * 1_000_000
    sealed, sealed_block = seal(keys, aad, data, bytes(24)), seal(keys, aad, block, bytes(24))
    box = boxes.seal_to(signer.public_key, data)

    def per(fn: Callable[[], object]) -> float:
        return timed(lambda: [fn() for _ in range(1000)], repeat) / 1000 * 1e6

    public = VerifyKey(bytes.fromhex(signer.public_key))
    signature, message = bytes.fromhex(tx.signature), tx.sign_input()
    base = per(lambda: public.verify(message, signature))  # not chain.crypto's: it caches
    rows = [
        ("Ed25519 verify of a transaction (baseline)", base),
        (f"seal a transaction ({len(data)} B)", per(lambda: seal(keys, aad, data, bytes(24)))),
        ("open it", per(lambda: open_sealed(keys, aad, sealed))),
        ("seal a 1 MB block", per(lambda: seal(keys, aad, block, bytes(24)))),
        ("open it", per(lambda: open_sealed(keys, aad, sealed_block))),
        ("sealed box to a member's key (catch-up reply)", per(lambda: boxes.seal_to(signer.public_key, data))),
        ("open a sealed box", per(lambda: boxes.open(box, max_size=len(data)))),
    ]  # fmt: skip
    for name, us in rows:
        print(f"{name:<44} {us:>9.1f} {us / base:>9.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and runs")
    args = parser.parse_args()
    bench_blocks([10, 100] if args.quick else [10, 100, 1000], 3 if args.quick else 7)
    bench_case_study(2 if args.quick else 5)
    bench_sealing(3 if args.quick else 7)


if __name__ == "__main__":
    main()
