"""The deterministic simulator (``flotilla.chaos``): the real nodes and allocators under
seeded faults hold every invariant; a seed replays exactly; and the simulator bites: with
the consensus broken on purpose it finds the broken agreement or the double vote."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable

import pytest

import chain.consensus
import chain.engine
import chain.node
import chain.wal
import flotilla.chaos
from flotilla.chaos import FAULTS, Result, describe, run_seed, run_seeds

SEEDS = int(os.environ.get("FLOTILLA_CHAOS_SEEDS", "300"))
FOUR = ("org", "USV1", "UAV1", "UAV2")


def report(results: list[Result], replay: str = "") -> str:
    lines = []
    for r in results:
        lines.append(
            f"{describe(r)}\n  replay: python -m flotilla.chaos --seed {r.seed} --verbose{replay}"
        )
        lines.extend(f"  {v}" for v in r.violations)
    return "\n".join(lines)


def test_every_invariant_holds_under_faults() -> None:
    results = list(run_seeds(range(SEEDS), processes=2))
    failed = [r for r in results if not r.ok]
    assert not failed, report(failed)
    faults = sum((r.faults for r in results), start=type(results[0].faults)())
    for kind in FAULTS:
        assert faults[kind] > 0, f"no {kind} was injected: the simulator tests less than it says"
    outcomes = sum((r.outcomes for r in results), start=type(results[0].outcomes)())
    assert outcomes["robots lost"] > 0 and outcomes["robots back"] > 0
    assert outcomes["tasks done"] > 0 and outcomes["tasks failed"] > 0
    assert outcomes["key rotations"] > 0  # and every member held the newest key at the end
    assert sum(r.blocks for r in results) > 10 * SEEDS


def test_every_invariant_holds_under_faults_on_a_bundles_chain() -> None:
    """The same faults on chains of the ``bundles`` strategy, whose proposers quote the
    market in their blocks (a transaction the proposer signs while it builds), and whose
    first mission makes them search for a whole allocation node by node, robots passing
    on each (``flotilla.chaos.SEARCH_TASKS``)."""
    results = list(run_seeds(range(SEEDS // 5), processes=2, strategy="bundles"))
    failed = [r for r in results if not r.ok]
    assert not failed, report(failed, " --strategy bundles")
    assert sum(r.blocks for r in results) > 10 * len(results)
    outcomes = sum((r.outcomes for r in results), start=type(results[0].outcomes)())
    assert outcomes["search nodes quoted"] > 0 and outcomes["passes"] > 0


@pytest.mark.parametrize("seed", [75, 135, 147])
def test_a_bundle_under_another_child_of_a_cn_task_its_robot_did_work_in_is_in_no_offer(
    seed: int,
) -> None:
    """Seeds where a robot that had done a leaf of a CN task (c2) still had a bundle
    under its other child on the market: every robot's offer took it, the rules refused
    each, and the market stalled, robots offering again and again. Such a bundle is in
    no offer now, and a robot bids none."""
    result = run_seed(seed, strategy="bundles")
    assert result.ok, result.violations


def test_an_acknowledged_mission_after_a_refused_pause_is_kept() -> None:
    """Seed 276: the organisation's lifting of a robot's pause was refused (the robot had
    resumed itself meanwhile), and the outbox dropped the second mission signed after
    it, acknowledged as it was. The refused one's number goes to a note now."""
    result = run_seed(276, strategy="bundles")
    assert result.ok, result.violations


def test_a_seed_replays_exactly_even_in_another_interpreter() -> None:
    first, again = run_seed(11), run_seed(11)
    assert (first.digest, first.steps, first.blocks) == (again.digest, again.steps, again.blocks)
    assert run_seed(12).digest != first.digest
    out = subprocess.run(
        [sys.executable, "-m", "flotilla.chaos", "--seed", "11", "--verbose"],
        env={**os.environ, "PYTHONHASHSEED": "4242"},
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    assert f"digest {first.digest[:16]}" in out


def first_failure(
    seeds: range, predicate: Callable[[str], bool], **kwargs: object
) -> Result | None:
    for seed in seeds:
        result = run_seed(seed, **kwargs)  # type: ignore[arg-type]
        if any(predicate(v) for v in result.violations):
            return result
    return None


def test_it_finds_broken_agreement_when_more_than_f_validators_lie() -> None:
    # Two of four validators sign everything twice: beyond the one fault four can bear.
    found = first_failure(
        range(30), lambda v: "agreement" in v, validators=FOUR, liars=("UAV1", "UAV2")
    )
    assert found is not None, "two liars of four went unnoticed in 30 seeds"


def test_it_finds_broken_agreement_without_the_lock(monkeypatch: pytest.MonkeyPatch) -> None:
    start_round = chain.consensus._start_round

    def forget(w: chain.consensus.Height, round_: int, effects: list) -> None:  # type: ignore[type-arg]
        w.locked = w.valid = None  # neither the lock nor the valid value survive a round
        start_round(w, round_, effects)

    monkeypatch.setattr(chain.consensus, "_start_round", forget)
    monkeypatch.setattr(chain.consensus, "may_prevote", lambda locked, block, vr: True)
    # The lock invariant (an honest validator prevotes another block than the one it
    # precommitted, with no newer polka) sees it first; with that check off, the broken
    # agreement itself: two blocks at one height.
    found = first_failure(
        range(100), lambda v: "lock broken" in v, validators=FOUR, liars=("UAV2",)
    )
    assert found is not None, "consensus without its lock rule went unnoticed in 100 seeds"
    monkeypatch.setattr(flotilla.chaos.World, "_check_lock", lambda self, *args: None)
    # And the validators that decided tell no one (no announcement, no answer to a late
    # vote), so that those that did not decide go on to later rounds, where without the
    # lock they decide another block: the agreement check must see two at one height.
    commit = chain.node.Node._commit
    monkeypatch.setattr(
        chain.node.Node, "_commit", lambda self, *a, announce=False: commit(self, *a)
    )
    monkeypatch.setattr(chain.node.Node, "_backup_announce", lambda self, *args: None)
    monkeypatch.setattr(chain.engine.Engine, "_reannounce", lambda self, *args: None)
    # (It shows in about one seed in 75: 167, 206, 314 and 316 of the first 400, since the
    # robots' word cuts blocks sooner, ``chain.ready``; seeds 1 and 84 before.)
    seeds = range(150, 250)
    found = first_failure(seeds, lambda v: "agreement" in v, validators=FOUR, liars=("UAV2",))
    assert found is not None, "two blocks at one height went unnoticed in 100 seeds"


def test_it_finds_a_validator_that_forgets_what_it_signed(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(chain.wal.VoteLog, "load", lambda self, height: [])
    found = first_failure(
        range(200), lambda v: "(honest) signed two" in v, validators=FOUR, liars=()
    )
    assert found is not None, "a restarted validator that re-votes went unnoticed in 200 seeds"
