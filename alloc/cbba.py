"""The Consensus-Based Bundle Algorithm (Choi, Brunet and How, "Consensus-Based
Decentralized Auctions for Robust Task Allocation", IEEE T-RO 2009): a baseline the
quality benchmark runs beside Flotilla's strategies.

Each robot builds a bundle: it adds, best first, the units it values above their winning
bid (ties to the lower name) while it has room and no two of its units lie under
different children of one CN task; then the robots agree on each unit's winner (here
every robot hears every other, so consensus is the highest bid). A robot outbid on a unit
of its bundle drops it and every unit it added after it (their bids assumed it), and
builds again. It stops when no bundle changes. Utilities add up, so a unit's marginal
score is its value: CBBA then ends where a sequential greedy would (the paper's result
for diminishing marginal gains). As in the market, a root counts only when every one of
its units has a winner; the others' units are left out at the end.

Pure: the rounds are synchronous and deterministic (ties by robot name, then unit id).
"""

from __future__ import annotations

from alloc.problem import Problem
from chain.model import Unit
from chain.structure import complete_roots


def _conflicts(unit: Unit, groups: dict[str, str]) -> bool:
    return any(cn in groups and groups[cn] != child for cn, child in unit.groups)


def solve_cbba(problem: Problem, max_rounds: int = 10_000) -> dict[str, str]:
    """CBBA's allocation (leaf -> robot), complete roots only, done work kept."""
    robots = sorted(problem.declarations)
    units = [u for u in problem.units if problem.open_size(u) > 0]
    values = {
        (r, u.id): v
        for r in robots
        for u in units
        if problem.may_take(r, u) and (v := problem.unit_value(r, u)) is not None and v > 0
    }
    by_id = {u.id: u for u in units}
    ranked = {r: sorted((-v, uid) for (who, uid), v in values.items() if who == r) for r in robots}
    bundles: dict[str, list[str]] = {r: [] for r in robots}
    winner: dict[str, tuple[int, str]] = {}  # unit -> (bid, robot): the consensus
    for _ in range(max_rounds):
        # Bundle construction, every robot on the same consensus (one round of messages).
        claims: dict[str, list[tuple[int, str]]] = {}
        for r in robots:
            bundle = bundles[r]
            load = sum(problem.open_size(by_id[u]) for u in bundle)
            groups = {cn: child for u in bundle for cn, child in by_id[u].groups}
            room = problem.declarations[r].max_tasks - load
            for neg_v, uid in ranked[r]:
                if uid in bundle:
                    continue
                unit = by_id[uid]
                size = problem.open_size(unit)
                held = winner.get(uid)
                if size > room or _conflicts(unit, groups):
                    continue
                if held is not None and (held[0] > -neg_v or (held[0] == -neg_v and held[1] < r)):
                    continue
                bundle.append(uid)
                room -= size
                groups.update(dict(unit.groups))
            for uid in bundle:
                claims.setdefault(uid, []).append((values[(r, uid)], r))
        # Consensus: the highest bid wins each unit (the lower name on a tie).
        agreed = {uid: min(bids, key=lambda b: (-b[0], b[1])) for uid, bids in claims.items()}
        changed = agreed != winner
        winner = agreed
        for r in robots:  # outbid: drop that unit and every one added after it
            bundle = bundles[r]
            lost = next((i for i, u in enumerate(bundle) if winner.get(u, (0, ""))[1] != r), None)
            if lost is not None:
                for uid in bundle[lost + 1 :]:
                    if winner.get(uid, (0, ""))[1] == r:
                        del winner[uid]  # its bid is withdrawn with it
                del bundle[lost:]
                changed = True
        if not changed:
            break
    holders = {leaf: robot for uid, (_, robot) in winner.items() for leaf in by_id[uid].leaves}
    whole = complete_roots(problem.tasks, {**holders, **problem.done})
    return dict(sorted({**whole, **problem.done}.items()))
