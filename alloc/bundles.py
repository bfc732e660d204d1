"""Price-guided bundle bids: robots reveal bundles and what each is worth to them, never
their utility tables or capacities, and still come within a fraction of a percent of the
optimum (issue 11): the strategy ``bundles``. ``Trader`` is a robot's allocator on such a
chain; ``auction`` plays the same in synchronous rounds, without a chain.

A *bid* is a bundle of units (``chain.structure.get_units``) that one robot can take
together, within its capacity and never under two children of one CN task, with the
robot's value for the whole bundle (the sum of its utilities for its leaves; a unit worth
nothing or less to it may be in one, when its root is worth more whole). Each robot has
at most one of its bids accepted (they are alternatives, XOR).

Prices: from the bids alone anyone can solve the *master*, the linear relaxation of "at
most one bid a robot, every unit of a chosen root covered once, nothing of an unchosen
root" (all or nothing), by the interior point method (central duals: fewer rounds than a
simplex vertex's). Its dual values are a price for each unit (π, negative when a
unit needs help to complete its root) and a standing surplus for each robot (σ). A robot
bids a new bundle when its value less the bundle's price and its surplus exceeds ε, the
best such bundle it can find (its private knapsack), a few near it, and what else it
could do (the best of the units none of those holds, and so on). This is
Dantzig–Wolfe decomposition read as a market (the centre quotes prices, the divisions
answer with plans): once no robot has a bundle with a margin above ε, the master's value
is within ε per robot of the best fractional allocation of the whole problem, with every
robot's options convexified (the Dantzig–Wolfe bound, at least the MILP optimum).

Winners: an *offer* is a whole allocation made of bids, worth the sum of their values.
Each robot, knowing its own utilities and everybody's bids, finds its best offer (its
private MILP: any bundle of its own plus at most one bid of each other robot), bids the
bundle that offer gives it and makes the offer; the best offer stands, and a new one must
beat it by ε. Rounds of offers end when no robot can do better: at most value/ε of them.
An offer's MILP leaves out the bids that LP duality shows cannot be in a better offer.

Search: the bids' best fractional allocation may be worth more than any whole allocation
of them (with few robots, one mission in thirty at 82 % of the optimum before): then no
price makes the bundles of the optimum worth bidding. While the master is worth more
than the standing offer by more than ``SEARCH_GAP``, the proposers branch, in the manner
of branch and price (``Search``, ``advance``): a node is the master with some decisions
made (a root done whole or not at all, a robot taking a unit or not), robots bid at its
prices within its decisions and offer from the bids it allows, and pass when they have
nothing to add; then the next node, depth first, until none left may beat the standing
offer by more than the gap (at most ``SEARCH_NODES``). The offer that ends it is within
1 % (and ε a robot: what a node's bids may leave unbid) of the Dantzig–Wolfe bound, so
of the optimum.

On a chain (``Trader``): a robot plans on each new state (``Think``, answered by
``Thought``: the shell runs ``plan`` off the event loop). The proposer of a block that
moves the market quotes the master's prices for the market it leaves in that block
(``block_quote``: a ``quote`` transaction, advice that no rule reads; else the first
robot of ``propose.get_rank`` quotes them), and every robot plans at the quote instead
of solving the same master itself. While the market moves, only the first ``SOLVERS`` robots
of the rank look for offers; once an offer stands on the market as it is
(``ChainState.market_height``: the last change to the bundles), or those robots have
agreed, every robot looks for a better one, and agrees when it finds none. The chain's
rules check every bundle and offer (``chain.rules``). A quote names its search node;
a robot's pass is an ``agree`` naming the quote (``ChainState.passed``), and the block
with the last pass carries the next node's quote.

What is revealed: the bundles a robot bids and their values. Units never in a bid of a
robot stay private to it, and its capacity only shows as a lower bound (its largest
bundle); a peer could solve for the per-unit values of units that appear in many of its
bundles. Pure: no clock, randomness or IO; HiGHS answers the same to the same question.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from functools import cached_property, partial
from itertools import repeat
from typing import Any

from alloc.market import Committed, ProfileChanged, SubmitTxs
from alloc.optimum import _lp, _milp, _Rows
from alloc.problem import Problem, declaration_of, fixed_of
from alloc.propose import SOLVERS, Prepare, Tick, get_rank
from alloc.utility import RobotProfile
from chain.model import BUNDLE_EPSILON_MILLI, ByIdentity, ChainState, Declaration, Quote, Unit
from chain.payloads import MAX_BUNDLES_PER_TX, MAX_SEARCH_DEPTH
from chain.rules import search_passed

EPSILON_MILLI = BUNDLE_EPSILON_MILLI  # a tenth of a utility: the least margin worth a bid
# or an offer (the chain's rules refuse an offer that beats the standing one by less)
VARIANTS = 6  # bundles a robot bids a round: its best, and its best without each of
# the five dearest units of it
DISJOINT = 10  # and then its best of the units none of those holds, and so on, up to this
# many in that sequence (the best one first): so the master finds at once what else the
# robot could do when its best is priced out. At 35 robots (six missions of each
# generator, in the simulator) 6.8 blocks instead of 8.7 on ``reference`` missions, and
# 10.0 instead of 13.7 on ``spatial`` ones, with fewer transactions and bundles
FLEET_VARIANTS, FLEET_DISJOINT = 60, 100  # a small fleet's robots bid more of each, so
# that a round brings the master about as many bundles as a fleet of ten's: with few
# robots, few bundles combine into whole allocations (``columns``)

PRICE_ROUNDS = 40
OFFER_ROUNDS = 4
TIME_LIMIT_S = 10.0
ADVICE_TIME_LIMIT_S = 0.5  # the proposer solves the master as it builds its block (12 ms
# at 35 robots); one that takes longer goes without its quote (the first robot quotes)
OFFER_GAP = 0.001  # an offer on a moving market takes the bids within 0.1 % of the bound
# (its MILP's size: at 1 % the first offer of a 35-robot market took HiGHS half a second
# at its root node; `python -m bench.quality --instances 4 --robots 5 15 25 35` found the
# same allocations at 0.1 %, in a quarter of the time, and a few more rounds at 0)
PRUNE_TOLERANCE = 1.0  # thousandths: HiGHS's duals are exact to far less
SEARCH_GAP = 0.01  # the search for a whole allocation leaves a node whose value is within
# 1 % (and ε) of the standing offer: the offer that ends it is within 1 % (and ε a
# robot) of the best allocation of the robots' bundles convexified (the Dantzig–Wolfe bound)
SEARCH_NODES = 64  # and it visits at most this many nodes
PASS_PATIENCE = 5  # ticks a robot that passed on a search node waits for the next node
# before it agrees instead (the proposers do not quote it: the search ends with it)


def columns(robots: int) -> tuple[int, int]:
    """How many variants and bundles of what else it could do a robot of a fleet of
    ``robots`` bids a round: at 5 robots 12 and 20 (30 missions of each generator in the
    simulator: the worst 98.6 % of the optimum instead of 94.0 on ``spatial``, 82.2
    instead of 73.8 on ``reference``), from 10 robots on ``VARIANTS`` and ``DISJOINT``."""
    fleet = max(robots, 1)
    return max(VARIANTS, FLEET_VARIANTS // fleet), max(DISJOINT, FLEET_DISJOINT // fleet)


@dataclass(frozen=True, slots=True)
class Bid:
    robot: str
    units: tuple[str, ...]  # sorted unit ids
    value_milli: int


@dataclass(frozen=True, slots=True)
class Prices:
    units: Mapping[str, float]
    robots: Mapping[str, float]
    bound: float = math.inf  # what the master is worth: no offer of these bids is worth more

    def margin(self, bid: Bid) -> float:
        """What ``bid`` is worth beyond its units' prices and its robot's surplus (its
        reduced cost: at most 0 for every bid, once the master is solved)."""
        return (
            bid.value_milli
            - sum(map(self.units.get, bid.units, repeat(0.0)))
            - self.robots.get(bid.robot, 0.0)
        )

    @classmethod
    def of_quote(cls, quote: Quote) -> Prices:
        return cls(
            {u: float(v) for u, v in quote.units.items()},
            {r: float(v) for r, v in quote.robots.items()},
        )

    def quote_payload(self, basis: int) -> dict[str, Any]:
        """These prices for the market at height ``basis`` as a ``quote`` transaction:
        whole thousandths (a rounding of at most half a thousandth a unit, against the ε
        of a hundred), zero left out."""
        return {
            "kind": "quote",
            "basis": basis,
            "units": {u: v for u, p in sorted(self.units.items()) if (v := round(p))},
            "robots": {r: v for r, p in sorted(self.robots.items()) if (v := round(p))},
        }


@dataclass(frozen=True, slots=True)
class Offer:
    robot: str
    value_milli: int
    bids: tuple[Bid, ...]  # at most one a robot; the offering robot's own among them


@dataclass(frozen=True, slots=True)
class Branch:
    """One decision of the search: ``on`` (the root ``target`` done whole) or ``off`` (not
    at all), ``has`` (``robot`` takes unit ``target``) or ``not`` (it does not); with
    whether the other side is still to visit (``sibling``) and the value of the node it
    branched from (``parent``: the other side is not worth visiting once no better)."""

    op: str
    target: str
    robot: str | None = None
    sibling: bool = False
    parent: int = 0

    def other(self) -> Branch:
        return Branch(_OTHER_SIDE[self.op], self.target, self.robot, False, self.parent)

    def to_json(self) -> dict[str, Any]:
        subject = {"root": self.target} if self.robot is None else {
            "robot": self.robot, "unit": self.target}  # fmt: skip
        return {"op": self.op, **subject, "sibling": self.sibling, "parent": self.parent}

    @classmethod
    def of_json(cls, step: Mapping[str, Any]) -> Branch:
        if step["op"] in ("on", "off"):
            return cls(step["op"], step["root"], None, step["sibling"], step["parent"])
        return cls(step["op"], step["unit"], step["robot"], step["sibling"], step["parent"])


_OTHER_SIDE = {"on": "off", "off": "on", "has": "not", "not": "has"}


def worth_visiting(value: float, best: int) -> bool:
    """Whether a node worth ``value`` may hold an allocation better than ``best`` by more
    than the search's gap (``SEARCH_GAP``) and ε."""
    return value > best + EPSILON_MILLI + SEARCH_GAP * value


@dataclass(frozen=True)
class Search:
    """A node of the search for a whole allocation, in the manner of branch and price:
    when the bids' best fractional allocation is worth more than the standing offer by
    more than ``SEARCH_GAP``, the proposers quote, one node at a time (depth first), the
    prices of the master with the decisions of ``path`` made, and robots bid and offer
    within them (``allows``, ``restrictions``) until none has anything to add (each
    passes); then the next node. ``bound``: what the node's master is worth (None while
    its ``on`` roots are not yet whole in it), ``since``: the problem height it began
    at (a new problem begins a new search)."""

    since: int
    path: tuple[Branch, ...] = ()
    nodes: int = 1
    bound: int | None = None
    closed: bool = False

    def to_json(self) -> dict[str, Any]:
        return {
            "since": self.since,
            "nodes": self.nodes,
            "bound": self.bound,
            "closed": self.closed,
            "path": [b.to_json() for b in self.path],
        }

    @classmethod
    def of_json(cls, data: Mapping[str, Any]) -> Search:
        path = tuple(Branch.of_json(step) for step in data["path"])
        return cls(data["since"], path, data["nodes"], data["bound"], data["closed"])

    def open(self, best: int) -> bool:
        """Whether the search goes on past this node, ``best`` standing: robots pass on
        it rather than agree."""
        if self.closed or self.nodes >= SEARCH_NODES:
            return False
        if self.bound is None or worth_visiting(self.bound, best):
            return True
        return any(b.sibling and worth_visiting(b.parent, best) for b in self.path)

    @cached_property
    def _off(self) -> frozenset[str]:
        return frozenset(b.target for b in self.path if b.op == "off")

    @cached_property
    def _on(self) -> frozenset[str]:
        return frozenset(b.target for b in self.path if b.op == "on")

    @cached_property
    def _has(self) -> dict[str, str]:
        return {b.target: b.robot for b in self.path if b.op == "has" and b.robot is not None}

    @cached_property
    def _not(self) -> frozenset[tuple[str | None, str]]:
        return frozenset((b.robot, b.target) for b in self.path if b.op == "not")

    def allows(self, bid: Bid, market: Market) -> bool:
        """Whether ``bid`` may be in an allocation of this node."""
        by_id = market.by_id
        for unit_id in bid.units:
            unit = by_id.get(unit_id)
            if unit is not None and unit.root in self._off:
                return False
            holder = self._has.get(unit_id)
            if holder is not None and holder != bid.robot:
                return False
            if (bid.robot, unit_id) in self._not:
                return False
        return all(u in bid.units for u, r in self._has.items() if r == bid.robot)

    def restrictions(self, robot: str, market: Market) -> tuple[frozenset[str], frozenset[str]]:
        """The units ``robot`` may not bid at this node, and those it must."""
        banned = {u.id for u in market.units if u.root in self._off}
        banned.update(u for u, r in self._has.items() if r != robot)
        banned.update(u for r, u in self._not if r == robot)
        return frozenset(banned), frozenset(u for u, r in self._has.items() if r == robot)

    def market(self, market: Market) -> Market:
        """``market`` with the bids this node allows only."""
        if not self.path:
            return market
        return Market(market.public, tuple(b for b in market.bids if self.allows(b, market)))


@dataclass(frozen=True)
class Market:
    """What every robot sees: the tasks, the work that may not change (``Fixed`` inside
    a ``Problem`` without declarations), and the bids so far."""

    public: Problem
    bids: tuple[Bid, ...] = ()

    @property
    def sizes(self) -> Mapping[str, int]:
        """Each open unit's open work (its leaves not done): the problem's, which every
        market on it shares (``with_bids``)."""
        return self.public.open_sizes

    @cached_property
    def units(self) -> list[Unit]:
        sizes = self.sizes
        return [u for u in self.public.units if u.id in sizes]

    def cover_rows(self, own: list[Unit], bids: list[Bid]) -> tuple[_Rows, list[str], int]:
        """The rows both the master and an offer share, over columns ``own`` units first,
        then ``bids``, then one a root: every unit of a chosen root covered once, nothing
        of the others (one row a unit), and at most one bid a robot (one row a robot).
        A unit whose open work is all assigned stays with its robot whatever the offer
        (the chain keeps it), so it is covered at most once and chooses no root.
        Returns the rows, the robots in row order and the first column after them."""
        units = self.units
        index = {u.id: i for i, u in enumerate(units)}
        kept = self.kept
        roots = self.roots
        first_bid = len(own)
        first_root = first_bid + len(bids)
        root_col = {root: first_root + i for i, root in enumerate(roots)}
        covering: list[list[int]] = [[] for _ in units]
        for i, unit in enumerate(own):
            covering[index[unit.id]].append(i)
        per_robot: dict[str, list[int]] = {}
        for j, bid in enumerate(bids):
            per_robot.setdefault(bid.robot, []).append(first_bid + j)
            for unit_id in bid.units:
                covering[index[unit_id]].append(first_bid + j)
        rows = _Rows()
        for i, unit in enumerate(units):
            if unit.id in kept:
                rows.add_ones(covering[i], -math.inf, 1.0)
            else:
                rows.add_ones(covering[i], 0.0, 0.0, (root_col[unit.root], -1.0))
        robots = sorted(per_robot)
        for robot in robots:
            rows.add_ones(per_robot[robot], -math.inf, 1.0)
        return rows, robots, first_root + len(roots)

    @cached_property
    def by_id(self) -> dict[str, Unit]:
        return {u.id: u for u in self.public.units}

    @cached_property
    def kept(self) -> frozenset[str]:
        """The units whose open work is all assigned (to the one robot that may bid them)."""
        pinned, done = self.public.fixed.pinned, self.public.done
        return frozenset(
            u.id for u in self.units if all(leaf in pinned for leaf in u.leaves if leaf not in done)
        )

    @cached_property
    def played(self) -> dict[str, dict[str, str]]:
        """For each robot, the child of each CN task it plays already (work of its done
        or assigned there): it may take nothing under another child of that task."""
        fixed = self.public.fixed
        owners = {**fixed.pinned, **fixed.done}
        out: dict[str, dict[str, str]] = {}
        for unit in self.public.units:
            for leaf in unit.leaves:
                robot = owners.get(leaf)
                if robot is not None:
                    out.setdefault(robot, {}).update(unit.groups)
        return out

    def clashes(self, robot: str, unit: Unit) -> bool:
        """Whether ``unit`` lies under another child of a CN task ``robot`` plays."""
        played = self.played.get(robot)
        if not played:
            return False
        return any(played.get(cn, child) != child for cn, child in unit.groups)

    def with_bids(self, new: list[Bid]) -> Market:
        return Market(self.public, (*self.bids, *new))

    def prices(self, search: Search | None = None) -> Prices:
        """The master's dual values; all zero before the first bid (or if HiGHS fails)."""
        return self.master(TIME_LIMIT_S, search) or Prices({}, {})

    def master(self, time_limit: float, search: Search | None = None) -> Prices | None:
        """The master's dual values (all zero before the first bid), or None when HiGHS
        does not solve it within ``time_limit`` seconds; at a node of a ``search``, with
        its decisions made (its bound -inf while its ``on`` roots are not whole in it)."""
        solved = self.node(time_limit, search, interior=True)
        return None if solved is None else solved[0]

    def node(
        self, time_limit: float, search: Search | None, *, interior: bool
    ) -> tuple[Prices, list[Bid], list[float], dict[str, float]] | None:
        """The master at ``search``'s node (None: the whole market): its prices, the bids
        it allows, their values in its solution and its roots'. A root the node has done
        whole (``on``) is so in the master (its column at 1); while the bids cannot yet
        do it whole, the prices are those of the master that weighs it above any
        allocation instead, so that they ask the robots for its units, and the bound is
        -inf (the node is not yet whole)."""
        if not self.bids:
            return Prices({}, {}), [], [], {}
        bids = list(self.bids) if search is None else list(search.market(self).bids)
        units = self.units
        rows, robots, n = self.cover_rows([], bids)
        cost = [float(b.value_milli) for b in bids] + [0.0] * (n - len(bids))
        lower, upper = [0.0] * n, [1.0] * n
        roots = self.roots
        first_root = len(bids)
        whole: list[int] = []
        if search is not None and search.path:
            for i, root in enumerate(roots):
                if root in search._on:
                    lower[first_root + i] = 1.0
                    whole.append(first_root + i)
                elif root in search._off:
                    upper[first_root + i] = 0.0
        solved = _lp(cost, lower, upper, rows, time_limit, interior=interior)
        value = solved[1] if solved is not None else -math.inf
        if solved is None and whole:  # (not yet whole: the master that asks for it)
            premium = 1000.0 + sum(abs(b.value_milli) for b in bids)
            for j in whole:
                lower[j], cost[j] = 0.0, premium
            solved = _lp(cost, lower, upper, rows, time_limit, interior=interior)
        if solved is None:
            return None
        duals, _, x = solved
        prices = Prices(
            {u.id: duals[i] for i, u in enumerate(units)},
            {r: duals[len(units) + i] for i, r in enumerate(robots)},
            value,
        )
        return prices, bids, x[: len(bids)], {r: x[first_root + i] for i, r in enumerate(roots)}

    @cached_property
    def roots(self) -> list[str]:
        """The roots whose columns ``cover_rows`` adds, in its order."""
        kept = self.kept
        return sorted({u.root for u in self.units if u.id not in kept})

    def bounds(self, prices: Prices) -> bool:
        """Whether ``bound_at`` holds at these prices: every robot surplus, and every
        price of a unit kept, at least 0."""
        if any(v < 0 for v in prices.robots.values()):
            return False
        return not any(prices.units.get(u, 0.0) < 0 for u in self.kept)

    def bound_at(self, prices: Prices, without: str | None = None) -> float | None:
        """What no allocation of these bids is worth more than, at any prices whose robot
        surpluses, and prices of units kept, are at least 0 (weak duality: the master's
        dual objective, each bid's positive margin and each root's positive price counted
        in); None for other prices. At the master's duals, its optimum. ``without``: the
        bids of that robot left out (what the others' add; its own is counted apart)."""
        if not self.bounds(prices):
            return None
        kept = self.kept
        total = sum(prices.robots.values()) + sum(prices.units.get(u, 0.0) for u in kept)
        roots: dict[str, float] = {}
        for unit in self.units:
            if unit.id not in kept:
                roots[unit.root] = roots.get(unit.root, 0.0) + prices.units.get(unit.id, 0.0)
        total += sum(max(0.0, v) for v in roots.values())
        # ``prices.margin`` of every bid, written out (a robot's plan weighs all of them):
        # the same terms, summed in the same order; a margin of 0 or less adds nothing
        # (at the master's duals, nearly every bid's).
        units, robots = prices.units.get, prices.robots.get
        positive = 0.0
        for b in self.bids:
            if b.robot == without:
                continue
            margin = b.value_milli - sum(map(units, b.units, repeat(0.0))) - robots(b.robot, 0.0)
            if margin > 0.0:
                positive += margin
        return total + positive

    def assignments(self, offer: Offer | None) -> dict[str, str]:
        """An offer as leaf -> robot, done work kept with whoever did it."""
        out = dict(self.public.done)
        if offer is None:
            return out
        for bid in offer.bids:
            for unit_id in bid.units:
                for leaf in self.by_id[unit_id].leaves:
                    out[leaf] = bid.robot
        return dict(sorted(out.items()))


@dataclass
class Bidder:
    """One robot's side: its own utilities and capacity, which it never sends."""

    name: str
    declaration: Declaration
    # The last best bundle without bans: (market, prices, answer), held so that the
    # identities compared stay those objects (a plan asks it for bids, then for offers).
    _best: tuple[Market, Prices, tuple[float, Bid] | None, bool] | None = field(
        default=None, repr=False, compare=False
    )
    _opts: tuple[Market, list[tuple[Unit, int]]] | None = field(
        default=None, repr=False, compare=False
    )

    def _options(
        self, market: Market, banned: frozenset[str] = frozenset()
    ) -> list[tuple[Unit, int]]:
        """The units this robot may take on ``market`` but ``banned``, with its value for
        each (kept for the last market asked: a plan asks for each bundle it weighs)."""
        last = self._opts
        if last is None or last[0] is not market:
            last = self._opts = (market, self._options_of(market))
        if not banned:
            return last[1]
        return [(unit, value) for unit, value in last[1] if unit.id not in banned]

    def _options_of(self, market: Market) -> list[tuple[Unit, int]]:
        public = market.public
        utilities = self.declaration.utilities
        pinned = public.fixed.pinned
        out = []
        for unit in market.units:
            if not public.may_take(self.name, unit) or market.clashes(self.name, unit):
                continue
            if all(leaf in utilities for leaf in unit.leaves):
                # A unit worth nothing, or less, to the robot may still be worth taking:
                # its root is worth more, whole (its price is negative then). But work
                # assigned to it that is worth nothing to it now, it gives up (as a
                # proposing robot's declaration does): no bundle of its holds it then.
                value = sum(utilities[leaf] for leaf in unit.leaves)
                if value > 0 or not any(pinned.get(leaf) == self.name for leaf in unit.leaves):
                    out.append((unit, value))
        return out

    def _own_rows(
        self, market: Market, options: list[tuple[Unit, int]], rows: _Rows, first_group: int
    ) -> tuple[int, list[float]]:
        """Capacity and CN rows over the first ``len(options)`` columns; the group
        columns start at ``first_group``. Returns how many group columns, and the lower
        bounds of the option columns (1 for work assigned to this robot)."""
        public = market.public
        rows.add(
            [(i, float(market.sizes[u.id])) for i, (u, _) in enumerate(options)],
            0.0,
            float(self.declaration.max_tasks),
        )
        groups = sorted({g for u, _ in options for g in u.groups})
        group_col = {g: first_group + i for i, g in enumerate(groups)}
        for i, (unit, _) in enumerate(options):
            for g in unit.groups:
                rows.add([(i, 1.0), (group_col[g], -1.0)], -math.inf, 0.0)
        per_cn: dict[str, list[int]] = {}
        for (cn, _child), col in group_col.items():
            per_cn.setdefault(cn, []).append(col)
        for cols in per_cn.values():
            rows.add([(c, 1.0) for c in cols], -math.inf, 1.0)
        pinned = public.fixed.pinned
        lower = [
            1.0 if any(pinned.get(leaf) == self.name for leaf in u.leaves) else 0.0
            for u, _ in options
        ]
        return len(groups), lower

    def _best_bundle(
        self,
        market: Market,
        prices: Prices,
        banned: frozenset[str],
        forced: frozenset[str] = frozenset(),
    ) -> tuple[float, Bid] | None:
        """The bundle of the greatest margin at these prices (its private knapsack), with
        none of the units ``banned`` and all those ``forced``: by branch and bound
        (``_pick``), by HiGHS where that takes too long."""
        if forced:
            return self._best_bundle_of(market, prices, banned, forced)[0]
        return self._best_bundle_proven(market, prices, banned)[0]

    def _best_bundle_proven(
        self, market: Market, prices: Prices, banned: frozenset[str]
    ) -> tuple[tuple[float, Bid] | None, bool]:
        """``_best_bundle``, and whether it is proven the best (HiGHS may stop short)."""
        if not banned:
            last = self._best
            if (
                last is not None
                and last[0] is market
                and last[1].units is prices.units
                and last[1].robots is prices.robots
            ):  # (the same prices, with or without their bound)
                return last[2], last[3]
            found, proven = self._best_bundle_of(market, prices, banned)
            self._best = (market, prices, found, proven)
            return found, proven
        return self._best_bundle_of(market, prices, banned)

    def _best_bundle_of(
        self,
        market: Market,
        prices: Prices,
        banned: frozenset[str],
        must: frozenset[str] = frozenset(),
    ) -> tuple[tuple[float, Bid] | None, bool]:
        options = self._options(market, banned)
        if not options or not must <= {u.id for u, _ in options}:
            return None, True
        public = market.public
        pinned = public.fixed.pinned
        profits = [float(v) - prices.units.get(u.id, 0.0) for u, v in options]
        sizes = [market.sizes[u.id] for u, _ in options]
        forced = [
            i for i, (u, _) in enumerate(options)
            if u.id in must or any(pinned.get(leaf) == self.name for leaf in u.leaves)
        ]  # fmt: skip
        proven = True
        try:
            picked = _pick(
                profits, sizes, [u.groups for u, _ in options], self.declaration.max_tasks, forced
            )
        except _TooLong:
            picked, proven = self._best_bundle_milp(market, options, profits, forced)
        if not picked:
            return None, proven
        margin = sum(profits[i] for i in picked) - prices.robots.get(self.name, 0.0)
        units = tuple(sorted(options[i][0].id for i in picked))
        return (margin, Bid(self.name, units, sum(options[i][1] for i in picked))), proven

    def _best_bundle_milp(
        self,
        market: Market,
        options: list[tuple[Unit, int]],
        profits: list[float],
        forced: list[int],
    ) -> tuple[list[int] | None, bool]:
        rows = _Rows()
        n_groups, lower = self._own_rows(market, options, rows, len(options))
        for i in forced:
            lower[i] = 1.0
        n = len(options) + n_groups
        cost = profits + [0.0] * n_groups
        x, optimal = _milp(cost, lower + [0.0] * n_groups, [1.0] * n, n, rows, TIME_LIMIT_S)
        if x is None:
            return None, optimal
        return [i for i in range(len(options)) if x[i] > 0.5], optimal

    def revalued(self, market: Market) -> list[Bid | tuple[str, ...]]:
        """This robot's bundles on the market whose value to it is not what it bid (its
        position or capacity changed): at their value now, or just the units of one it
        can no longer take (a unit it cannot play, more than its capacity, two children
        of a CN), to withdraw."""
        mine = [b for b in market.bids if b.robot == self.name]
        if not mine:
            return []
        options = dict((u.id, v) for u, v in self._options(market))
        sizes = market.sizes
        groups = {u.id: u.groups for u in market.units}
        done = market.public.done
        out: list[Bid | tuple[str, ...]] = []
        for bid in mine:
            if any(leaf in done for u in bid.units for leaf in self._leaves(market, u)):
                continue  # work done is worth what it was
            under: dict[str, str] = {}
            takes = sum(sizes.get(u, 0) for u in bid.units) <= self.declaration.max_tasks
            for unit_id in bid.units:
                cn_clash = any(under.setdefault(cn, c) != c for cn, c in groups.get(unit_id, ()))
                if unit_id not in options or cn_clash:
                    takes = False
            if not takes:
                out.append(bid.units)
                continue
            value = sum(options[u] for u in bid.units)
            if value != bid.value_milli:
                out.append(Bid(self.name, bid.units, value))
        return out

    @staticmethod
    def _leaves(market: Market, unit_id: str) -> tuple[str, ...]:
        unit = market.by_id.get(unit_id)
        return unit.leaves if unit is not None else ()

    def bids_at(
        self,
        market: Market,
        prices: Prices,
        epsilon: int = EPSILON_MILLI,
        variants: int = VARIANTS,
        disjoint: int = DISJOINT,
        search: Search | None = None,
    ) -> list[Bid]:
        """New bundles whose margin at these prices exceeds ``epsilon``: the best one,
        the best without each of its dearest units in turn, and the best of the units
        that none of the bundles before it in a sequence holds (``disjoint`` of them,
        the best one first, while one is worth bidding); at a ``search`` node, within
        its decisions."""
        banned, forced = (
            search.restrictions(self.name, market) if search is not None else (frozenset(),) * 2
        )
        best = self._best_bundle(market, prices, banned, forced)
        if best is None or best[0] <= epsilon:
            return []
        found = [best]
        pinned = market.public.fixed.pinned

        def free(bid: Bid) -> list[str]:  # (work assigned to the robot, or that the search
            # gives it, is in all its bundles)
            return [
                u for u in bid.units
                if u not in forced and not any(x in pinned for x in market.by_id[u].leaves)
            ]  # fmt: skip

        taken = free(best[1])
        dearest = sorted(taken, key=lambda u: (-prices.units.get(u, 0.0), u))
        for unit_id in dearest[: variants - 1]:
            other = self._best_bundle(market, prices, banned | {unit_id}, forced)
            if other is not None:
                found.append(other)
        for _ in range(disjoint - 1):
            other = self._best_bundle(market, prices, banned | frozenset(taken), forced)
            if other is None or other[0] <= epsilon:
                break
            found.append(other)
            taken += free(other[1])
        mine = {b.units for b in market.bids if b.robot == self.name}
        out: list[Bid] = []
        for margin, bid in found:
            if margin > epsilon and bid.units not in mine:
                mine.add(bid.units)
                out.append(bid)
        return out

    def own_margin(self, market: Market, prices: Prices) -> float | None:
        """The greatest margin of any bundle of this robot's at these prices, or 0; None
        when that is not proven (its knapsack went to HiGHS, which stopped short)."""
        best, proven = self._best_bundle_proven(market, prices, frozenset())
        if not proven:
            return None
        return max(best[0], 0.0) if best is not None else 0.0

    def cannot_beat(self, market: Market, prices: Prices, standing: int) -> bool:
        """Whether LP duality proves that no offer of this robot's beats the standing one
        by ε, so that it may agree without its MILP. An offer holds one bundle of this
        robot's (on the market or not: its margin at most the robot's best) and bids of
        the others: it is worth at most ``bound_at`` without this robot's bids plus its
        best margin, at any prices with a bound."""
        if standing <= 0:
            return False
        others = market.bound_at(prices, without=self.name)
        own = self.own_margin(market, prices)
        if others is None or own is None:
            return False
        ceiling = others + own + PRUNE_TOLERANCE
        return ceiling < standing + EPSILON_MILLI

    def offer(
        self,
        market: Market,
        prices: Prices | None = None,
        standing: int = 0,
        gap: float | None = None,
    ) -> Offer | None:
        """The best allocation of any bundle of this robot's and at most one bid of each
        other robot's (its private MILP).

        With the master's ``prices`` for this market, an offer is worth at most a
        ceiling: the master's ``bound`` (or the others' part of it, ``cannot_beat``),
        plus this robot's best margin (if positive), plus the margins of the others'
        bids it takes that are below 0. So a bid whose margin is below ``standing + ε -
        ceiling`` cannot be in an offer that beats the standing one by ε, and is left
        out of the MILP: most bids are, once the master is near its integer optimum.
        With a ``gap``, so are the bids whose margin
        is below ``-gap`` times the bound (an offer on a market still moving: quicker,
        and not always the best)."""
        options = self._options(market)
        others = [b for b in market.bids if b.robot != self.name]
        if prices is not None and math.isfinite(prices.bound):
            floor = -math.inf
            own_margin = self.own_margin(market, prices) if standing > 0 else None
            if own_margin is not None:  # (none standing, or unproven: no floor)
                ceiling = market.bound_at(prices, without=self.name)
                ceiling = prices.bound if ceiling is None else min(ceiling, prices.bound)
                floor = standing + EPSILON_MILLI - ceiling - own_margin - PRUNE_TOLERANCE
            if gap is not None:
                floor = max(floor, -gap * prices.bound)
            others = [b for b in others if prices.margin(b) >= floor]
        if not options and not others:
            return None
        n_own = len(options)
        rows, _robots, first_group = market.cover_rows([u for u, _ in options], others)
        n_groups, lower = self._own_rows(market, options, rows, first_group)
        n = first_group + n_groups
        cost = (
            [float(v) for _, v in options]
            + [float(b.value_milli) for b in others]
            + [0.0] * (n - n_own - len(others))
        )
        x, _optimal = _milp(cost, lower + [0.0] * (n - n_own), [1.0] * n, n, rows, TIME_LIMIT_S)
        if x is None:
            return None
        mine = [i for i in range(n_own) if x[i] > 0.5]
        chosen = [others[j] for j in range(len(others)) if x[n_own + j] > 0.5]
        if mine:
            own = Bid(self.name, tuple(sorted(options[i][0].id for i in mine)),
                      sum(options[i][1] for i in mine))  # fmt: skip
            chosen.append(own)
        chosen.sort(key=lambda b: b.robot)
        return Offer(self.name, sum(b.value_milli for b in chosen), tuple(chosen))


class _TooLong(Exception):
    """The branch and bound met its node limit."""


PICK_NODES = 20_000  # a robot's knapsack by branch and bound, within this many nodes


def _pick(
    profits: list[float],
    sizes: list[int],
    groups: list[tuple[tuple[str, str], ...]],
    capacity: int,
    forced: list[int],
) -> list[int] | None:
    """The subset of items of the greatest total profit that holds the ``forced`` ones,
    within ``capacity`` (the sum of sizes) and never two items under different children
    of one CN task (``groups``): by depth-first branch and bound on the fractional bound,
    items by profit per size. None if the forced items alone break a limit. Only items of
    positive profit join the forced ones (another adds nothing). Raises ``_TooLong`` past
    ``PICK_NODES`` nodes."""
    under: dict[str, str] = {}
    used = 0
    for i in forced:
        used += sizes[i]
        for cn, child in groups[i]:
            if under.setdefault(cn, child) != child:
                return None
    if used > capacity:
        return None
    chosen_forced = set(forced)
    items = sorted(
        (i for i, p in enumerate(profits) if p > 0 and i not in chosen_forced),
        key=lambda i: (-profits[i] / sizes[i], i),
    )
    base = sum(profits[i] for i in forced)
    best_value, best = base, list(forced)
    nodes = 0
    path: list[int] = []

    no_cn = [not g for g in groups]  # (most items lie under no CN task: nothing to check)

    def fits(i: int) -> bool:  # (an item under a CN task: under the children taken)
        return all(under.get(cn, child) == child for cn, child in groups[i])

    def search(k: int, room: int, value: float) -> None:
        nonlocal best_value, best, nodes
        nodes += 1
        if nodes > PICK_NODES:
            raise _TooLong
        if value > best_value:
            best_value, best = value, [*forced, *path]
        bound, left = value, room
        for j in range(k, len(items)):
            i = items[j]
            if sizes[i] <= room and (no_cn[i] or fits(i)):
                if sizes[i] <= left:
                    bound, left = bound + profits[i], left - sizes[i]
                else:
                    bound += profits[i] * left / sizes[i]
                    break
        if bound <= best_value:
            return
        for j in range(k, len(items)):
            i = items[j]
            if sizes[i] > room or not (no_cn[i] or fits(i)):
                continue
            added = [cn for cn, child in groups[i] if cn not in under]
            for cn, child in groups[i]:
                under.setdefault(cn, child)
            path.append(i)
            search(j + 1, room - sizes[i], value + profits[i])
            path.pop()
            for cn in added:
                del under[cn]

    search(0, capacity - used, base)
    return best


@dataclass
class Outcome:
    assignments: dict[str, str]
    value_milli: int
    price_rounds: int
    offer_rounds: int
    bids: list[Bid] = field(default_factory=list)
    messages: int = 0  # one a robot a round in which it bid or offered: its transactions

    @property
    def rounds(self) -> int:
        return self.price_rounds + self.offer_rounds


def auction(
    problem: Problem,
    *,
    epsilon: int = EPSILON_MILLI,
    variants: int | None = None,
    price_rounds: int = PRICE_ROUNDS,
    offer_rounds: int = OFFER_ROUNDS,
) -> Outcome:
    """Run the auction in synchronous rounds, every robot answering the same market (one
    block a round on a chain). Each ``Bidder`` gets only its own declaration."""
    public = Problem(problem.tasks, {}, problem.fixed)
    bidders = [Bidder(name, problem.declarations[name]) for name in sorted(problem.declarations)]
    market = Market(public)
    many, disjoint = columns(len(bidders))
    many = many if variants is None else variants
    messages = 0
    rounds = 0
    prices = market.prices()
    while rounds < price_rounds:
        rounds += 1
        new: list[Bid] = []
        for bidder in bidders:
            bids = bidder.bids_at(market, prices, epsilon, many, disjoint)
            messages += bool(bids)
            new.extend(bids)
        if not new:
            break
        market = market.with_bids(new)
        prices = market.prices()
    best: Offer | None = None
    offers_made = 0
    while offers_made < offer_rounds:
        offers_made += 1
        prices = market.prices()
        standing = 0 if best is None else best.value_milli
        offers = [o for b in bidders if (o := b.offer(market, prices, standing)) is not None]
        floor = -1 if best is None else best.value_milli + epsilon - 1
        better = [o for o in offers if o.value_milli > floor]
        if not better:
            break
        messages += len(better)
        best = min(better, key=lambda o: (-o.value_milli, o.robot))
        known = set(market.bids)
        market = market.with_bids(
            [b for o in better for b in o.bids if b.robot == o.robot and b not in known]
        )
    assignments = market.assignments(best)
    return Outcome(
        assignments,
        problem.value(assignments),
        rounds,
        offers_made,
        list(market.bids),
        messages,
    )


# --- on a chain: the robot's side, sans-IO ---------------------------------------------


def market_of(state: ChainState) -> Market:
    """The market as a ``bundles`` chain has it: its tasks, the work that may not change,
    and every robot's standing bundles that an offer may still name."""
    public = Problem(dict(state.tasks), {}, fixed_of(state))
    whole = Market(public)
    open_units = {u.id for u in whole.units}
    every_unit_open = len(open_units) == len(state.units)
    kept: dict[str, set[str]] = {}
    for leaf, robot in public.fixed.pinned.items():
        kept.setdefault(robot, set()).add(leaf)
    bids: list[Bid] = []
    for robot, book in sorted(state.bundles.items()):
        standing = _book_bids(robot, book)
        must = kept.get(robot)
        if every_unit_open and not must and robot not in whole.played:
            bids.extend(standing)
            continue
        for bid in standing:
            # A bundle of work all done is history; one without the robot's assigned work
            # is no offer's (the rules refuse it).
            if not open_units.issuperset(bid.units):
                continue
            if must and not must <= {x for u in bid.units for x in state.units[u].leaves}:
                continue
            # Nor one under another child of a CN task its robot plays (done work too).
            if any(whole.clashes(robot, whole.by_id[u]) for u in bid.units):
                continue
            bids.append(bid)
    return Market(public, tuple(bids))


_BOOKS: ByIdentity[tuple[Bid, ...]] = ByIdentity(4096)
# Each robot's bids as last made, by their units: a robot's next book is mostly its last
# one, and every robot reads every book at every block (a Bid is slow to make).
_LAST_BIDS: dict[str, dict[tuple[str, ...], Bid]] = {}


def _book_bids(robot: str, book: Mapping[tuple[str, ...], int]) -> tuple[Bid, ...]:
    """A robot's book on the chain as its bids, in order of units; remembered while the
    book is the same object (the rules replace a book that changes, never change one in
    place; a book is one robot's), and each bid while it stands at the same value. A pure
    cache: equal bids either way."""
    return _BOOKS.get(book, partial(_made_bids, robot))


def _made_bids(robot: str, book: Mapping[tuple[str, ...], int]) -> tuple[Bid, ...]:
    """A bid is taken again only for the very units it was made of (the rules copy a
    book's unchanged keys into the next) at an integer value equal to its own."""
    last = _LAST_BIDS.get(robot, {})
    made: list[Bid] = []
    for units, value in sorted(book.items()):
        bid = last.get(units)
        if (
            bid is None
            or bid.units is not units
            or type(value) is not int
            or type(bid.value_milli) is not int
            or bid.value_milli != value
        ):
            bid = Bid(robot, units, value)
        made.append(bid)
    if len(_LAST_BIDS) >= 4096:
        _LAST_BIDS.clear()
    _LAST_BIDS[robot] = {bid.units: bid for bid in made}
    return tuple(made)


def block_quote(state: ChainState) -> dict[str, Any] | None:
    """The quote a validator adds to the block it proposes, ``state`` being the state
    after the block's other transactions: the master's prices for the market as the block
    leaves it, when the block changed it (its bundles), else None. So a round of the
    market is one block (bundles in, their prices out) instead of two (the bundles, then
    a robot's quote of them); robots read it as they read the quoting robot's. None too
    once the block made the allocation final (it pruned the bundles: no market left).

    The quote names the node of the search it prices (``Search``), the root at first;
    once every robot has passed on a node (``ChainState.passed``), the block quotes the
    next (``advance``), or the search closed."""
    if state.strategy != "bundles" or not state.bundles:
        return None
    active = state.active_robots()
    if state.agreed >= set(active):
        return None
    last = last_search_quote(state)
    search = _search_of(last, state)
    if state.market_height == state.height:
        search = search or Search(state.problem_height)
        market = market_of(state)
    elif (
        search is not None
        and not search.closed
        and search_passed(state.validators, state.quotes, state.passed, active)
    ):
        market = market_of(state)
        standing = state.best.value_milli if state.best is not None else 0
        search = advance(market, search, standing)
    else:  # (most blocks: the market as it was, its node still open)
        return None
    prices = market.master(ADVICE_TIME_LIMIT_S, None if search.closed else search)
    if prices is None:
        return None
    if not search.closed:
        bound = round(prices.bound) if math.isfinite(prices.bound) else None
        search = replace(search, bound=bound)
    return {**prices.quote_payload(state.market_height), "search": search.to_json()}


def last_search_quote(state: ChainState) -> Quote | None:
    """The latest quote of a validator's that names a search node (a proposer's: the
    search goes on from it; a validator's signed quote names none)."""
    quotes = [
        q for v in state.validators if (q := state.quotes.get(v)) is not None and q.search
    ]  # fmt: skip
    return max(quotes, key=lambda q: q.height, default=None)


def advance(market: Market, search: Search, standing: int) -> Search:
    """The search's next node once every robot has passed on ``search``, ``standing``
    the standing offer's value: depth first, a child of this node if it is worth
    visiting (on the most fractional root of its master's solution, else the most
    fractional share of a unit a robot takes), else the other side of the deepest
    decision still worth it; closed when none is, or past ``SEARCH_NODES``."""
    if search.nodes >= SEARCH_NODES:
        return replace(search, path=(), bound=None, closed=True)
    bound = search.bound
    if (
        bound is not None
        and worth_visiting(bound, standing)
        and len(search.path) < MAX_SEARCH_DEPTH
    ):
        step = _branching(market, search)
        if step is not None:
            child = replace(step, sibling=True, parent=bound)
            return replace(search, path=(*search.path, child), nodes=search.nodes + 1, bound=None)
    path = list(search.path)
    while path:
        step = path.pop()
        if step.sibling and worth_visiting(step.parent, standing):
            return replace(search, path=(*path, step.other()), nodes=search.nodes + 1, bound=None)
    return replace(search, path=(), bound=None, closed=True)


FRACTIONAL = 1e-4


def _branching(market: Market, search: Search) -> Branch | None:
    """The decision to branch on at this node: the root whose master column is nearest
    a half (done whole first if at least half), else the robot and unit whose share (the
    sum of the robot's bids holding it) is; None if the master's solution is whole. The
    simplex's vertex, not the interior point's centre: a whole solution shows whole."""
    solved = market.node(ADVICE_TIME_LIMIT_S, search, interior=False)
    if solved is None:
        return None
    _, bids, x, roots = solved
    decided = {(b.robot, b.target) for b in search.path}
    near = [
        (abs(v - 0.5), r) for r, v in roots.items()
        if FRACTIONAL < v < 1 - FRACTIONAL and (None, r) not in decided
    ]  # fmt: skip
    if near:
        root = min(near)[1]
        return Branch("on" if roots[root] >= 0.5 else "off", root)
    share: dict[tuple[str, str], float] = {}
    kept = market.kept  # (assigned work stays with its robot: nothing to decide)
    for bid, value in zip(bids, x, strict=True):
        if value > FRACTIONAL:
            for unit_id in bid.units:
                if unit_id not in kept:
                    key = (bid.robot, unit_id)
                    share[key] = share.get(key, 0.0) + value
    near_shares = [
        (abs(v - 0.5), k) for k, v in share.items()
        if FRACTIONAL < v < 1 - FRACTIONAL and k not in decided
    ]  # fmt: skip
    if not near_shares:
        return None
    robot, unit_id = min(near_shares)[1]
    return Branch("has" if share[(robot, unit_id)] >= 0.5 else "not", unit_id, robot)


def _search_of(quote: Quote | None, state: ChainState) -> Search | None:
    """The search node a quote names (only a block's proposer's may: the rules), if it is
    of this problem (a new problem begins a new search)."""
    if quote is None or quote.search is None:
        return None
    search = _SEARCHES.get(quote, lambda q: Search.of_json(q.search))
    return search if search.since == state.problem_height else None


def node_of(quote: Quote | None, state: ChainState) -> Search | None:
    """The search node robots plan in: the quote's, if not closed and within
    ``SEARCH_NODES`` (at the last, robots plan on the whole market)."""
    search = _search_of(quote, state)
    if search is None or search.closed or search.nodes >= SEARCH_NODES:
        return None
    return search


_SEARCHES: ByIdentity[Search] = ByIdentity(256)


def fresh_quote(state: ChainState, quoter: str | None) -> Quote | None:
    """The quote for the market as ``state`` has it (its basis the last change to the
    bundles): a validator's (the latest, in the block that changed it or named the next
    node of the search), else the quoting robot's; None while neither has quoted it."""
    quotes = [
        q for v in state.validators
        if (q := state.quotes.get(v)) is not None and q.basis == state.market_height
    ]  # fmt: skip
    if quotes:  # (a proposer's, naming its search node, before a signed one)
        return max(quotes, key=lambda q: (q.search is not None, q.height))
    quote = state.quotes.get(quoter) if quoter is not None else None
    return quote if quote is not None and quote.basis == state.market_height else None


@dataclass(frozen=True, slots=True)
class Think:
    """Plan this robot's next move on the market as the chain ``state`` has it. ``plan``
    reads the market off the state and solves LPs and MILPs, so the shell runs it off the
    event loop (robotd in a worker thread, the simulator inline) and answers ``Thought``."""

    state: ChainState
    profile: RobotProfile
    offering: bool = True  # whether to look for an offer once it has nothing to bid
    exact: bool = True  # whether that offer may take any bid (else: OFFER_GAP)
    prices: Prices | None = None  # the quote to plan at (else: solve the master)
    quote: bool = False  # whether to quote its prices (it is the quoting robot)
    search: Search | None = None  # the search node the quote prices (its decisions hold)
    read: int = -1  # the height of the quote it reads

    @property
    def basis(self) -> int:
        """The change it plans on (the state's ``last_change``)."""
        return self.state.last_change

    @property
    def standing(self) -> int:
        """What the standing offer is worth."""
        return self.state.best.value_milli if self.state.best is not None else 0

    @property
    def bidder(self) -> Bidder:
        return Bidder(self.profile.name, declaration_of(self.profile, self.state))


@dataclass(frozen=True, slots=True)
class Thought:
    basis: int
    payloads: tuple[dict[str, Any], ...]


def _bundle_payloads(
    robot: str, bids: list[Bid] | list[Bid | tuple[str, ...]]
) -> list[dict[str, Any]]:
    """``bids`` (a bare tuple of units: withdrawn) as ``bundle`` transactions of at most
    ``MAX_BUNDLES_PER_TX`` each."""
    entries = [
        {"units": list(b.units), "value_milli": b.value_milli}
        if isinstance(b, Bid)
        else {"units": list(b), "value_milli": None}
        for b in bids
    ]
    return [
        {"kind": "bundle", "robot": robot, "bundles": entries[i : i + MAX_BUNDLES_PER_TX]}
        for i in range(0, len(entries), MAX_BUNDLES_PER_TX)
    ]


def _prices(market: Market, think: Think) -> Prices:
    """The prices to plan at: the quote, if the robot can draw a bound from it
    (``Market.bounds``: an offer's pruning is exact at any prices with one; it draws the
    bound itself, ``_bounded``, once it looks beyond its bids), else the master's duals,
    solved (with their bound); at a search node, that node's."""
    quote = think.prices
    if quote is None or not market.bounds(quote):
        return market.prices(think.search)
    return quote


def _bounded(market: Market, prices: Prices) -> Prices:
    """``prices`` with the bound the robot draws from them, if they had none."""
    if math.isfinite(prices.bound):
        return prices
    bound = market.bound_at(prices)
    return prices if bound is None else Prices(prices.units, prices.robots, bound)


def plan(think: Think) -> Thought:
    """The robot's next move, in this order: correct the values of its bundles on the
    chain that changed (its position or capacity did: it withdraws one it can no longer
    take); quote the master's prices (the quoting robot, when the market moved since its
    last quote: the quote alone, its bundles it bids at the quote next); bid its bundles
    worth more than their price
    (quoted, or solved for itself) by more than ε; make its best offer (if it is to look
    for one: else it waits), if it beats the standing one by ε (with its own bundle of it,
    if new); else agree."""
    market, bidder = market_of(think.state), think.bidder
    changed = bidder.revalued(market)
    if changed:  # the new bids come on the market they make
        return Thought(think.basis, tuple(_bundle_payloads(bidder.name, changed)))
    if think.quote:  # alone: its own bundles, if any, it bids at its quote, as all do
        quote = market.prices().quote_payload(think.state.market_height)
        return Thought(think.basis, (quote,))
    search = think.search
    node = market if search is None else search.market(market)  # the bids it allows
    prices = _prices(node, think)
    many = columns(len(think.state.active_robots()))
    new = bidder.bids_at(market, prices, EPSILON_MILLI, *many, search)
    if new:
        return Thought(think.basis, tuple(_bundle_payloads(bidder.name, new)))
    # Nothing to bid: at a node of a search that goes on, a pass (else it agrees).
    agreement: dict[str, Any] = {"kind": "agree", "basis": think.basis}
    if search is not None and search.open(think.standing):
        agreement["search"] = think.read
    agree = (agreement,)
    if bidder.cannot_beat(node, prices, think.standing):  # offering or not
        return Thought(think.basis, agree)
    if not think.offering:  # nothing to bid, and the offers are not for it yet: it waits
        return Thought(think.basis, ())
    prices = _bounded(node, prices)
    offer = bidder.offer(node, prices, think.standing, None if think.exact else OFFER_GAP)
    if offer is not None and offer.value_milli >= think.standing + EPSILON_MILLI:
        known = set(market.bids)
        payload: dict[str, Any] = {
            "kind": "offer",
            "bids": {b.robot: list(b.units) for b in offer.bids},
        }
        for b in offer.bids:
            if b.robot == bidder.name and b not in known:
                payload["bundle"] = {"units": list(b.units), "value_milli": b.value_milli}
        return Thought(think.basis, (payload,))
    return Thought(think.basis, agree)


QUOTE_PATIENCE = 2  # ticks a robot waits for a quote on a market that moved, before it
# solves the master itself (the quoting robot is slow, or does not quote)
Basis = tuple[int, int]  # (the state's last change, the height of the quote it reads or -1)


@dataclass(slots=True)
class Trader:
    """One robot's ``bundles`` allocator on one chain: it bids bundles at the master's
    prices until none is worth its price, offers whole allocations while it finds a better
    one, and agrees when it has nothing more to say. It acts on one state at a time (none
    of its transactions in flight, no plan on its way); a plan that arrives after the
    chain moved on sends only its bundles (still bids worth making) and plans again.

    Every robot would solve the same master for its prices at every change of the
    market (on 35 robots, most of the cost), so the proposer of the block that moved it
    quotes them in that block (``block_quote``; or, if it does not, the first robot of
    the rank once it sees the block), and every robot plans at that quote, once for
    each: a round is a quote and the bundles, offers and agreements that answer it. A
    robot draws the bound for its offer's pruning from the quote itself
    (``Market.bound_at``), so a wrong quote can cost time and quality, never let an
    invalid offer through (the rules check every offer); it solves the master itself
    when no quote comes (``QUOTE_PATIENCE``)."""

    profile: RobotProfile
    state: ChainState | None = None
    in_flight: bool = False
    thinking: Basis | None = None  # what the plan on its way was made on
    planned: Basis | None = None  # what the last plan acted on was made on
    moved: bool = False  # its profile changed since its last plan: agreed or not, plan
    waiting: bool = False  # its last plan had nothing to bid and was not to offer yet
    awaiting: tuple[int, int] = (-1, 0)  # the market height it waits for a quote on, ticks
    prepared: bool = False  # it asked for its solver to be loaded
    stalled: tuple[Basis | None, int] = (None, 0)  # what it passed on, ticks since
    impatient: Basis | None = None  # it waited too long for the next node: it agrees

    def on_event(self, event: Committed | ProfileChanged | Thought | Tick | Any) -> list[Any]:
        if isinstance(event, Committed):
            self.state = event.state
            self.in_flight = event.in_flight
            self._refused()
        elif isinstance(event, ProfileChanged):
            self.profile = event.profile
            self.planned, self.moved = None, True
        elif isinstance(event, Thought):
            return self._act(event)
        elif isinstance(event, Tick):
            self._refused()
            state = self.state
            height, ticks = self.awaiting
            if state is not None and height == state.market_height:
                self.awaiting = (height, ticks + 1)
            self._stall()
        effects: list[Any] = []
        if not self.prepared and self.state is not None:
            self.prepared = True
            effects.append(Prepare())  # HiGHS, before the first plan needs it
        return effects + self._step()

    def _refused(self) -> None:
        """A move refused (an offer another's beat first in the same block; or the chain
        moved under it) leaves nothing in flight, the chain as it was when the robot
        planned and the robot not agreed: plan again, at once (a block that commits the
        move changes the chain, or agrees the robot). A robot waiting for offers plans
        again when a block shows it may offer."""
        state = self.state
        if (
            state is not None
            and self.planned is not None
            and self.planned[0] == state.last_change
            and not self.in_flight
            and not self.waiting
            and self.profile.name not in state.agreed
            and state.passed.get(self.profile.name) != self.planned[1]  # (passed on it)
        ):
            self.planned = None

    def _stall(self) -> None:
        """Once every robot has passed on the search node this one planned on, and
        ``PASS_PATIENCE`` ticks on no next node has come (its proposers do not quote
        it), it plans again on the whole market and agrees when it has nothing to add:
        the search ends, the allocation is final."""
        state = self.state
        planned = self.planned
        if (
            state is None
            or planned is None
            or not all(state.passed.get(r) == planned[1] for r in state.active_robots())
        ):
            self.stalled = (None, 0)
            return
        made_on, ticks = self.stalled
        ticks = ticks + 1 if made_on == self.planned else 1
        self.stalled = (self.planned, ticks)
        if ticks >= PASS_PATIENCE and not self.in_flight and self.thinking is None:
            self.impatient, self.planned = self.planned, None

    def _act(self, thought: Thought) -> list[Any]:
        made_on, self.thinking = self.thinking, None
        state = self.state
        payloads = list(thought.payloads)
        self.waiting = not payloads
        # Made on an older chain, or for the robot before its profile changed: only its
        # bundles go (still bids worth making) and its quote (prices a block or two old
        # guide as well: they are advice), and it plans again.
        if state is None or thought.basis != state.last_change or self.moved:
            payloads = [p for p in payloads if p["kind"] in ("bundle", "quote")]
            self.planned = None
        else:
            self.planned = made_on
        if payloads and not self.in_flight:
            self.in_flight = True
            return [SubmitTxs(tuple(payloads))]
        return self._step()

    def _step(self) -> list[Any]:
        state, me = self.state, self.profile.name
        if self.in_flight or self.thinking is not None or state is None:
            return []
        if me not in state.members or not state.tasks or (me in state.agreed and not self.moved):
            return []
        if me in state.paused:  # it bids again once resumed
            return []
        # Offers cost (a MILP over every bid). While the market moves only the first
        # SOLVERS robots of the rank look for one (on the bids near the bound, when the
        # last block brought bundles). Once an offer stands on the market as it is, or
        # those robots have all agreed, every robot looks for a better one with its own
        # bundles, over every bid; until then one with nothing to bid waits.
        best = state.best
        solvers = get_rank(state)[:SOLVERS]
        solver = me in solvers
        current = best is not None and best.height > state.market_height
        # Prices: the proposer of the block that moved the market quotes them in it, or
        # else the first solver, once it sees the block; every robot (that one too)
        # plans at the quote, once for each, or waits for it (a round is a quote and
        # what robots answer it). A robot that waits too long (QUOTE_PATIENCE) solves
        # the master itself.
        quote = fresh_quote(state, solvers[0] if solvers else None)
        node = quote.height if quote is not None else None  # (a pass on it: as agreed)
        offering = (
            solver
            or current
            or all(r in state.agreed or state.passed.get(r) == node for r in solvers)
        )
        priced = bool(state.bundles)  # (else every price is 0: nothing to solve)
        quoting = False
        quoted: Prices | None = None
        search: Search | None = None
        read = -1
        if priced:
            if quote is not None:
                quoted, read = Prices.of_quote(quote), quote.height
                search = node_of(quote, state)
            elif me == solvers[0]:
                quoting = True
            elif not self.moved:  # (moved: its bundles re-valued first, at no price)
                height, ticks = self.awaiting
                if height != state.market_height:
                    self.awaiting = (state.market_height, 0)
                    return []
                if ticks < QUOTE_PATIENCE:
                    return []
        basis = (state.last_change, read)
        if self.planned == basis and not (self.waiting and offering):
            return []  # its move on this state is made (or on its way to a block)
        self.thinking, self.moved = basis, False
        if self.impatient == basis:
            search = None
        # Every bid, once the round after the quote it reads brought no bundle.
        exact = current or (quoted is not None and read < state.height)
        return [Think(state, self.profile, offering, exact, quoted, quoting, search, read)]
