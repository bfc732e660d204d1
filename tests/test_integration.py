"""End to end: four real daemons started by their CLI, driven only through REST."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from typing import Any

import httpx

from alloc.optimum import solve_optimum
from alloc.problem import Problem
from alloc.simulation import setup_chain
from alloc.utility import RobotProfile
from chain.model import Tx
from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of
from flotilla.config import RobotConfig, load_config
from flotilla.demo import PAPER_ALLOCATION, iter_sse, run_case_study, wait_final
from tests.scenario import CASE_STUDY_MISSION

TIMEOUT = 60


def blocks_of(cluster: Cluster, name: str, chain_id: str) -> list[dict[str, Any]]:
    return json_of(httpx.get(f"{cluster.daemons[name].url}/chains/{chain_id}/blocks?limit=500"))


def terms_in(blocks: list[dict[str, Any]]) -> list[tuple[int, str, dict[str, Any]]]:
    out = []
    for b in blocks:
        for tx in b["block"]["txs"]:
            out.append(
                (b["block"]["header"]["height"], tx["body"]["sender"], tx["body"]["payload"])
            )
    return out


def test_case_study_is_final_and_identical_on_all_four_peers(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id, views = result["chain_id"], result["views"]
    assert set(views) == {"org", "USV1", "UAV1", "UAV2"}
    for view in views.values():
        assert view["status"] == "final"
        assert view["assignments"] == PAPER_ALLOCATION
    assert len({(v["height"], v["head_hash"]) for v in views.values()}) == 1

    chains = {name: blocks_of(flooding, name, chain_id) for name in views}
    hashes = {name: [b["block"]["header"] for b in bl] for name, bl in chains.items()}
    assert all(h == hashes["org"] for h in hashes.values()), "peers hold different blocks"

    txs = terms_in(chains["org"])
    role_heights = [h for h, _, p in txs if p["kind"] == "role"]
    task_heights = [h for h, _, p in txs if p["kind"] == "task"]
    bid_heights = [h for h, _, p in txs if p["kind"] == "bid"]
    assert max(role_heights) < min(task_heights) < min(bid_heights)
    bids = [(s, p["task"], p["value_milli"]) for _, s, p in txs if p["kind"] == "bid"]
    assert sorted(bids) == sorted(
        [("USV1", "t1", 5000), ("UAV1", "t2", 5000), ("UAV2", "t2", 4000), ("UAV2", "t3", 3000)]
    )
    uav2 = [(p["kind"], p.get("task")) for _, s, p in txs if s == "UAV2" and p["kind"] != "agree"]
    assert uav2 == [("bid", "t2"), ("withdraw", "t2"), ("bid", "t3")]
    for _, sender, payload in txs:
        if payload["kind"] in ("bid", "withdraw"):
            assert payload["robot"] == sender
    height = views["org"]["height"]
    for name, daemon in flooding.daemons.items():  # each says when it saw the change
        assert f"allocation final at height {height}, value" in daemon.logs(), name


def test_restart_after_kill_9_reloads_and_catches_up(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    uav2 = flooding.daemons["UAV2"]
    uav2.kill()
    org = flooding.client("org")
    # While UAV2 is down the organisation posts another task: the chain moves on.
    json_of(
        org.post(
            f"/chains/{chain_id}/transactions",
            json={"term": "task(t4, takeImage, regionB, mapper)"},
        )
    )
    eventually(
        lambda: (
            json_of(org.get(f"/chains/{chain_id}"))["height"] > result["views"]["org"]["height"]
        ),
        timeout=TIMEOUT,
        what="the chain to move on",
    )
    # UAV2 is found lost: the allocation is final without it (nobody else can take t3).
    without = Cluster(flooding.base, flooding.token)
    without.daemons = {k: v for k, v in flooding.daemons.items() if k != "UAV2"}
    views = wait_final(without, chain_id, TIMEOUT)
    assert views["org"]["lost"] == ["UAV2"]
    assert views["org"]["assignments"] == {"t1": "USV1", "t2": "UAV1"}
    flooding.start("UAV2")
    assert "loaded " + chain_id in uav2.logs()
    eventually(
        lambda: json_of(org.get(f"/chains/{chain_id}/allocation"))["lost"] == [],
        timeout=TIMEOUT,
        what="UAV2 back",
    )
    views = wait_final(flooding, chain_id, TIMEOUT)
    assert len({(v["height"], v["head_hash"]) for v in views.values()}) == 1
    assert views["UAV2"]["assignments"] == PAPER_ALLOCATION
    assert views["UAV2"]["tasks"]["t4"]["status"] == "unallocated"


def test_a_robot_shared_after_the_auction_began_catches_up_and_takes_part(
    flooding: Cluster,
) -> None:
    org = flooding.client("org")
    chain_id = json_of(org.post("/chains", json={"name": "bcTaskAlloc1"}))["chain_id"]
    eventually(
        lambda: (
            org.post(f"/chains/{chain_id}/share", json={"members": ["UAV1", "UAV2"]}).status_code
            == 200
        ),
        timeout=TIMEOUT,
        interval=0.2,
        what="share",
    )
    mission = CASE_STUDY_MISSION
    json_of(org.post(f"/chains/{chain_id}/mission", json=mission))
    without_usv1 = Cluster(flooding.base, flooding.token)
    without_usv1.daemons = {k: v for k, v in flooding.daemons.items() if k != "USV1"}
    views = wait_final(without_usv1, chain_id, TIMEOUT)
    assert views["org"]["tasks"]["t1"]["status"] == "unallocated"
    assert httpx.get(f"{flooding.daemons['USV1'].url}/chains/{chain_id}").status_code == 404

    json_of(org.post(f"/chains/{chain_id}/share", json={"members": ["USV1"]}))
    views = wait_final(flooding, chain_id, TIMEOUT)
    assert views["USV1"]["assignments"] == PAPER_ALLOCATION
    usv1_blocks = blocks_of(flooding, "USV1", chain_id)
    assert usv1_blocks[0]["block"]["header"]["height"] == 0  # the whole history, from genesis
    assert len(usv1_blocks) == views["USV1"]["height"] + 1


def test_stop_perceiving_duplicate_and_delete(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    org, uav1 = flooding.client("org"), flooding.client("UAV1")
    height = json_of(uav1.get(f"/chains/{chain_id}"))["height"]
    json_of(uav1.post(f"/chains/{chain_id}/perceiving", json={"perceiving": False}))
    json_of(
        org.post(
            f"/chains/{chain_id}/transactions",
            json={"payload": {"kind": "note", "data": {"msg": "levee breach"}}},
        )
    )
    eventually(
        lambda: json_of(org.get(f"/chains/{chain_id}"))["height"] > height,
        timeout=TIMEOUT,
        what="org height",
    )
    eventually(
        lambda: json_of(flooding.client("USV1").get(f"/chains/{chain_id}"))["height"] > height,
        timeout=TIMEOUT,
        what="USV1 to perceive the note",
    )
    assert json_of(uav1.get(f"/chains/{chain_id}"))["height"] == height  # not perceiving
    json_of(uav1.post(f"/chains/{chain_id}/perceiving", json={"perceiving": True}))
    eventually(
        lambda: (
            json_of(uav1.get(f"/chains/{chain_id}"))["head_hash"]
            == json_of(org.get(f"/chains/{chain_id}"))["head_hash"]
        ),
        timeout=TIMEOUT,
        what="UAV1 to catch up after resuming",
    )

    copy = uav1.post(f"/chains/{chain_id}/duplicate", json={"name": "myCopy"})
    assert copy.status_code == 201 and copy.json()["private"] is True
    assert json_of(uav1.get("/chains/myCopy/allocation"))["assignments"] == PAPER_ALLOCATION
    refused = uav1.post("/chains/myCopy/transactions", json={"term": "bid(t3, 9, UAV1)"})
    assert refused.status_code == 409 and "read-only" in refused.json()["detail"]
    assert uav1.post(f"/chains/{chain_id}/duplicate", json={"name": "myCopy"}).status_code == 409

    assert uav1.delete("/chains/myCopy").status_code == 200
    assert uav1.get("/chains/myCopy").status_code == 404
    assert json_of(uav1.get(f"/chains/{chain_id}"))["height"] >= height  # the original is kept


def test_robot_api_reports_its_tasks_and_done(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    usv1 = flooding.client("USV1")
    robot = json_of(usv1.get("/robot"))
    assert robot["capabilities"] == ["sail", "waterCollector"]
    assert robot["roles"][chain_id] == ["collector"]
    assert robot["tasks"] == {chain_id: ["t1"]}
    assert usv1.post("/robot/tasks/t2/done").status_code == 404  # UAV1's task
    json_of(usv1.post("/robot/tasks/t1/done"))
    views = wait_final(flooding, chain_id, TIMEOUT)
    assert views["org"]["tasks"]["t1"]["done"] is True
    assert json_of(usv1.get("/robot"))["done"] == {chain_id: ["t1"]}


def test_bids_by_hand_follow_the_rules(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    uav1 = flooding.client("UAV1")
    as_other = uav1.post(f"/chains/{chain_id}/transactions", json={"term": "bid(t1, 9, USV1)"})
    assert as_other.status_code == 422 and "only as itself" in as_other.json()["detail"]
    org = flooding.client("org")
    org_bid = org.post(f"/chains/{chain_id}/transactions", json={"term": "bid(t1, 9, org)"})
    assert org_bid.status_code == 422 and "only robots" in org_bid.json()["detail"]
    robot_task = uav1.post(
        f"/chains/{chain_id}/transactions", json={"term": "task(t9, x, regionA, mapper)"}
    )
    assert robot_task.status_code == 422 and "only the organisation" in robot_task.json()["detail"]
    share = Tx.from_json(blocks_of(flooding, "org", chain_id)[1]["block"]["txs"][0])
    assert share.payload["kind"] == "share"
    assert [m["name"] for m in share.payload["members"]] == ["USV1", "UAV1", "UAV2"]


def test_a_deleted_chain_stays_deleted_until_joined_again(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    uav1 = flooding.client("UAV1")
    assert uav1.delete(f"/chains/{chain_id}").status_code == 200
    assert uav1.get(f"/chains/{chain_id}").status_code == 404
    listed = {c["chain_id"]: c for c in json_of(uav1.get("/chains"))}
    assert listed[chain_id]["joined"] is False
    # The organisation restarts: UAV1 sees it come back and asks for invitations again,
    # but does not re-join on its own.
    flooding.daemons["org"].stop()
    flooding.start("org")
    eventually(
        lambda: "org" in json_of(uav1.get("/health"))["peers"],
        timeout=TIMEOUT,
        what="UAV1 to see org again",
    )
    assert uav1.get(f"/chains/{chain_id}").status_code == 404
    joined = json_of(uav1.post(f"/chains/{chain_id}/join"))
    assert joined["head_hash"] == result["views"]["org"]["head_hash"]


@contextlib.contextmanager
def percept_stream(url: str) -> Iterator[Iterator[tuple[str, str]]]:
    """An SSE stream of percepts, past its hello: (event, data) pairs."""
    with httpx.stream("GET", url, timeout=httpx.Timeout(10, read=30)) as response:
        assert response.status_code == 200
        stream = iter_sse(response)
        assert next(stream)[0] == "hello"
        yield stream


def read_percepts(url: str, until_height: int) -> list[dict[str, Any]]:
    """Percepts from an SSE stream up to the block at ``until_height``."""
    events = []
    with httpx.stream("GET", url, timeout=httpx.Timeout(10, read=30)) as response:
        assert response.status_code == 200
        assert response.headers["content-type"].startswith("text/event-stream")
        for kind, data in iter_sse(response):
            if kind == "hello":
                continue
            event = json.loads(data)
            events.append(event)
            if event["type"] == "block" and event["height"] >= until_height:
                return events
    raise AssertionError("stream ended early")


def test_percepts_replay_the_whole_auction_over_sse(flooding: Cluster) -> None:
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id, height = result["chain_id"], result["views"]["org"]["height"]
    events = read_percepts(
        f"{flooding.daemons['UAV2'].url}/chains/{chain_id}/events?from=0", height
    )
    blocks = [e["height"] for e in events if e["type"] == "block"]
    assert blocks == list(range(height + 1))
    terms = [e["term"] for e in events if e["type"] == "transaction" and e["term"]]
    assert terms.index("role(mapper, [fly, camera])") < terms.index(
        "task(t2, takeImage, regionA, mapper)"
    )
    uav2 = [t for t in terms if t.endswith("UAV2)")]
    assert uav2 == ["bid(t2, 4, UAV2)", "withdraw(t2, UAV2)", "bid(t3, 3, UAV2)"]
    assert {"bid(t1, 5, USV1)", "bid(t2, 5, UAV1)"} <= set(terms)
    # a client that reconnects from a height h > 0 gets everything from h on, replayed
    # then live, with no gap and no repeat
    h = height // 2
    assert h > 0
    with percept_stream(
        f"{flooding.daemons['UAV1'].url}/chains/{chain_id}/events?from={h}"
    ) as stream:
        resumed = []
        for _ in range(len(events) + 10):
            event = json.loads(next(stream)[1])
            resumed.append(event)
            if event["type"] == "block" and event["height"] == height:
                break
        assert resumed == [e for e in events if e["height"] >= h]
        json_of(
            flooding.client("org").post(
                f"/chains/{chain_id}/transactions",
                json={"payload": {"kind": "note", "data": "live"}},
            )
        )
        live: list[dict] = []
        note_height = None
        for _ in range(1000):
            live.append(json.loads(next(stream)[1]))
            if live[-1]["type"] == "transaction" and live[-1]["payload"].get("data") == "live":
                note_height = live[-1]["height"]
            if live[-1]["type"] == "block" and live[-1]["height"] == note_height:
                break
    assert note_height is not None
    blocks = [e["height"] for e in live if e["type"] == "block"]
    assert blocks == list(range(height + 1, note_height + 1))  # no gap, no repeat
    tx_ids = [e["tx_id"] for e in resumed + live if e["type"] == "transaction"]
    assert len(tx_ids) == len(set(tx_ids))
    # and live: a new transaction reaches a listening robot as a percept
    org = flooding.client("org")
    with percept_stream(f"{flooding.daemons['USV1'].url}/chains/{chain_id}/events") as stream:
        json_of(
            org.post(
                f"/chains/{chain_id}/transactions",
                json={"payload": {"kind": "note", "data": {"level": 3}}},
            )
        )
        kind, data = next(stream)
        assert kind == "transaction"
        assert json.loads(data)["payload"] == {"kind": "note", "data": {"level": 3}}


def optimum_for(mission: dict, capacities: dict[str, int]) -> dict[str, str]:
    """The optimum for the example robots' configs (with these capacities)."""
    robots = []
    for name in ("USV1", "UAV1", "UAV2"):
        c = load_config(RobotConfig, EXAMPLES / f"{name}.toml", env={})
        robots.append(
            RobotProfile(
                name,
                frozenset(c.capabilities),
                capacities[name],
                c.position,
                c.cost_per_unit,
                c.utilities,
            )
        )
    state = setup_chain(mission, robots, "propose").state
    return solve_optimum(Problem.from_profiles(state, {r.name: r for r in robots})).assignments


def test_structured_mission_under_the_default_strategy_adapts_to_capacity(
    flooding: Cluster,
) -> None:
    org = flooding.client("org")
    chain = json_of(org.post("/chains", json={"name": "flood2"}))
    assert chain["strategy"] == "propose"
    chain_id = chain["chain_id"]
    eventually(
        lambda: org.post(f"/chains/{chain_id}/share", json={"members": ["USV1", "UAV1", "UAV2"]}).status_code == 200,
        timeout=TIMEOUT, interval=0.2, what="share",
    )  # fmt: skip
    instance = json.loads((EXAMPLES / "instance.json").read_text())
    mission = {k: instance[k] for k in ("regions", "roles", "tasks")}
    json_of(org.post(f"/chains/{chain_id}/mission", json=mission))
    views = wait_final(flooding, chain_id, TIMEOUT)
    expected = optimum_for(mission, {"USV1": 1, "UAV1": 1, "UAV2": 1})
    assert views["org"]["assignments"] == expected
    assert views["org"]["tasks"]["t5"]["status"] == "unallocated"  # a DS of two needs capacity 2

    usv1 = flooding.client("USV1")
    json_of(usv1.patch("/robot", json={"max_tasks": 3}))
    eventually(
        lambda: json_of(org.get(f"/chains/{chain_id}/allocation"))["assignments"].get("t5.1") == "USV1",
        timeout=TIMEOUT, what="the allocation to use USV1's new capacity",
    )  # fmt: skip
    views = wait_final(flooding, chain_id, TIMEOUT)
    expected = optimum_for(mission, {"USV1": 3, "UAV1": 1, "UAV2": 1})
    assert views["UAV2"]["assignments"] == expected
    assert expected["t5.1"] == expected["t5.2"] == "USV1"  # DS: one robot
    assert json_of(usv1.get("/robot"))["tasks"][chain_id] == sorted(
        leaf for leaf, r in expected.items() if r == "USV1"
    )

    json_of(usv1.patch("/robot", json={"max_tasks": 1}))
    eventually(
        lambda: "t5.1" not in json_of(org.get(f"/chains/{chain_id}/allocation"))["assignments"],
        timeout=TIMEOUT, what="the allocation to drop what USV1 can no longer hold",
    )  # fmt: skip
    views = wait_final(flooding, chain_id, TIMEOUT)
    assert views["USV1"]["assignments"] == optimum_for(mission, {"USV1": 1, "UAV1": 1, "UAV2": 1})
    bad = usv1.patch("/robot", json={"max_tasks": -1})
    assert bad.status_code == 422


def test_what_orgd_acknowledged_survives_kill_9_at_once(flooding: Cluster) -> None:
    """orgd killed -9 the moment it answered 202 to a mission, five times: every
    acknowledged transaction is committed after it restarts (its outbox is on disk before
    the answer)."""
    result = run_case_study(flooding, lambda line: None, timeout=TIMEOUT)
    chain_id = result["chain_id"]
    org = flooding.daemons["org"]
    acknowledged: list[str] = []
    for i in range(5):
        tasks = {"tasks": [{"id": f"k{i}.{j}", "name": "takeImage", "region": "regionB",
                            "role": "mapper"} for j in range(3)]}  # fmt: skip
        with httpx.Client(base_url=org.url, timeout=10,
                          headers={"Authorization": f"Bearer {flooding.token}"}) as client:  # fmt: skip
            r = client.post(f"/chains/{chain_id}/tasks", json=tasks)
        org.kill()  # no time to do anything after the 202
        assert r.status_code == 202, r.text
        acknowledged += r.json()["tx_ids"]
        flooding.start("org")
    client = flooding.client("org")

    def committed() -> bool:
        return all(
            client.get(f"/chains/{chain_id}/transactions/{t}").json().get("status") == "committed"
            for t in acknowledged
        )

    eventually(committed, timeout=TIMEOUT, what="every acknowledged transaction to commit")
    tasks = {t["id"] for t in json_of(client.get(f"/chains/{chain_id}"))["tasks"]}
    assert {f"k{i}.{j}" for i in range(5) for j in range(3)} <= tasks
