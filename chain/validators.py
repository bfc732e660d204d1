"""The validator set of one height: who may vote, how many votes decide, who proposes.

A chain's validators are named in its genesis (default: its creator) and changed by a
``validators`` transaction, which takes effect two heights after the block that holds it
(``chain.rules``), so the height already under way keeps the set it started with.

Quorum (``../shared/notes/consensus.md``): with ``n`` validators, ``f = floor((n - 1) / 3)``
may be faulty and ``q = floor((n + f) / 2) + 1 = ceil(2n / 3)`` votes decide; n = 1, 3, 4,
7 give q = 1, 2, 3, 5. Any two quorums share an honest validator, which is what makes
two certified blocks at one height impossible while at most ``f`` misbehave. ``f + 1``
messages of a later round show that an honest validator is there already (round skip).

The proposer of (height, round) is ``validators[(height + round) % n]`` in the order the
set was given: every honest peer computes the same one.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from chain.encoding import hash_value
from chain.model import Member


def max_faulty(n: int) -> int:
    """How many of ``n`` validators may fail without breaking safety or liveness."""
    return (n - 1) // 3


def quorum(n: int) -> int:
    """Votes needed among ``n`` validators: floor((n + f) / 2) + 1."""
    return (n + max_faulty(n)) // 2 + 1


def get_proposer(validators: tuple[str, ...], height: int, round_: int) -> str:
    return validators[(height + round_) % len(validators)]


def compute_validators_hash(members: Mapping[str, Member], validators: Iterable[str]) -> str:
    return hash_value([[v, members[v].key] for v in sorted(validators)])


@dataclass(frozen=True, slots=True)
class ValidatorSet:
    names: tuple[str, ...]
    keys: Mapping[str, str]

    @classmethod
    def of(cls, members: Mapping[str, Member], names: tuple[str, ...]) -> ValidatorSet:
        return cls(names, {n: members[n].key for n in names})

    def __contains__(self, name: object) -> bool:
        return name in self.keys

    def __len__(self) -> int:
        return len(self.names)

    @property
    def quorum(self) -> int:
        return quorum(len(self.names))

    @property
    def skip(self) -> int:
        """Distinct validators seen in a later round that prove an honest one is there."""
        return max_faulty(len(self.names)) + 1

    def proposer(self, height: int, round_: int) -> str:
        return get_proposer(self.names, height, round_)
