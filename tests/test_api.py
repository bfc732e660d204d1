"""The REST API of an in-process orgd (real Zenoh on loopback, real SQLite): bad input gets
a clear 4xx and changes nothing."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest

from flotilla.cluster import free_port
from flotilla.config import OrgConfig
from orgd.app import create_org_app
from tests.aio import eventually

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture
async def org(tmp_path: Path) -> AsyncIterator[httpx.AsyncClient]:
    config = OrgConfig(
        name="org",
        data_dir=tmp_path / "org",
        api_token=TOKEN,
        zenoh={"listen": [f"tcp/127.0.0.1:{free_port()}"]},
    )
    app = create_org_app(config)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://org") as client:
            yield client


async def new_chain(org: httpx.AsyncClient) -> str:
    r = await org.post("/chains", json={"name": "bcTaskAlloc1"}, headers=AUTH)
    assert r.status_code == 201
    chain_id: str = r.json()["chain_id"]
    return chain_id


async def test_the_api_docs_need_no_internet(org: httpx.AsyncClient) -> None:
    """/docs and /redoc load every script, style sheet and icon from the daemon itself
    (without internet, Swagger UI from a CDN left the page blank)."""
    import re

    for page in ("/docs", "/redoc"):
        html = (await org.get(page)).text
        urls = re.findall(r"""(?:src|href|url)\s*[:=]\s*['"]([^'"]+)['"]""", html)
        assert len(urls) >= 2, html
        for url in urls:
            assert not url.startswith(("http:", "https:", "//")), f"{page} loads {url}"
            r = await org.get(url)
            assert r.status_code == 200, (page, url)
            assert r.content, url
    assert "SwaggerUIBundle" in (await org.get("/docs")).text


async def test_a_task_no_robot_can_play_is_posted_with_a_warning_and_final_says_whom_it_waits_for(
    org: httpx.AsyncClient,
) -> None:
    from chain.crypto import Signer

    chain_id = await new_chain(org)
    keys = {n: Signer.from_seed(n, bytes([i]) * 32).public_key for i, n in enumerate("ABC")}
    members = [
        {"name": "A", "key": keys["A"], "capabilities": ["fly", "camera"]},
        {"name": "B", "key": keys["B"], "capabilities": ["sail"]},
        {"name": "C", "key": keys["C"]},  # attests nothing, publishes nothing (no daemon)
    ]
    r = await org.post(f"/chains/{chain_id}/share", json={"members": members}, headers=AUTH)
    assert r.status_code == 200, r.text
    mission = {
        "regions": {"r": [0, 0]},
        "roles": {"mapper": ["fly", "camera"], "diver": ["swim", "camera"]},
        "tasks": [
            {"id": "t1", "name": "map", "region": "r", "role": "mapper"},
            {"id": "t2", "name": "dive", "region": "r", "role": "diver"},
        ],
    }
    r = await org.post(f"/chains/{chain_id}/mission", json=mission, headers=AUTH)
    assert r.status_code == 202, r.text
    assert r.json()["warnings"] == [
        "task t2: no robot of this chain is known to play role diver (needs camera, swim): "
        "A lacks swim; B lacks camera, swim; 1 robot(s) told no capabilities"
    ]
    allocation = await org.get(f"/chains/{chain_id}/allocation")
    for _ in range(100):
        if allocation.json()["status"] == "bidding":
            break
        await asyncio.sleep(0.05)
        allocation = await org.get(f"/chains/{chain_id}/allocation")
    assert allocation.json()["status"] == "bidding"
    assert allocation.json()["waiting_for"] == ["A", "B", "C"]  # no robot daemon answers


async def test_health_needs_no_token(org: httpx.AsyncClient) -> None:
    r = await org.get("/health")
    assert r.status_code == 200
    assert r.json()["name"] == "org"
    assert r.json()["kind"] == "organisation"


@pytest.mark.parametrize(
    ("method", "path", "body"),
    [
        ("POST", "/chains", {"name": "x"}),
        ("POST", "/chains/{id}/share", {"members": ["USV1"]}),
        ("POST", "/chains/{id}/join", None),
        ("POST", "/chains/{id}/perceiving", {"perceiving": False}),
        ("DELETE", "/chains/{id}", None),
        ("POST", "/chains/{id}/duplicate", {"name": "copy"}),
        ("POST", "/chains/{id}/transactions", {"term": "role(a, [b])"}),
        ("POST", "/chains/{id}/mission", {"roles": {"a": ["b"]}}),
        ("POST", "/chains/{id}/roles", {"roles": {"a": ["b"]}}),
        ("POST", "/chains/{id}/tasks", {"tasks": []}),
    ],
)
@pytest.mark.parametrize("header", [None, "Bearer wrong", "Basic dGVzdA==", "Bearer"])
async def test_mutating_calls_without_the_token_get_401(
    org: httpx.AsyncClient, method: str, path: str, body: object, header: str | None
) -> None:
    chain_id = await new_chain(org)
    headers = {"Authorization": header} if header else {}
    r = await org.request(method, path.format(id=chain_id), json=body, headers=headers)
    assert r.status_code == 401
    assert "bearer token" in r.json()["detail"]
    state = (await org.get(f"/chains/{chain_id}")).json()
    assert state["height"] == 0  # nothing happened


async def test_unknown_chains_are_404(org: httpx.AsyncClient) -> None:
    for method, path in [
        ("GET", "/chains/nope"),
        ("GET", "/chains/nope/allocation"),
        ("GET", "/chains/nope/blocks"),
        ("GET", "/chains/nope/events"),
        ("POST", "/chains/nope/transactions"),
        ("DELETE", "/chains/nope"),
        ("POST", "/chains/nope/join"),
    ]:
        body = {"term": "role(a, [b])"} if path.endswith("transactions") else None
        r = await org.request(method, path, json=body, headers=AUTH)
        assert r.status_code == 404, (method, path, r.text)
        assert "nope" in r.json()["detail"]


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"term": "bid(t1, 5 USV1)"}, "position 10"),
        ({"term": "role(mapper fly)"}, "position"),
        ({"payload": {"kind": "mint"}}, "unknown payload kind"),
        ({"payload": {"kind": "role", "name": "a", "capabilities": []}}, "non-empty"),
        ({"payload": {"kind": "role", "name": "a", "capabilities": ["x"], "z": 1}}, "unexpected"),
        ({"payload": {"kind": "note", "data": 1.5}}, "float"),
        ({"term": "task(t1, x, regionA, mapper)"}, "unknown role"),
        ({"term": "x", "payload": {}}, "exactly one"),
        ({}, "exactly one"),
        ([], "1 to 1000"),
        ([{"term": "role(a, [b])"}, {"term": "role(a, [c])"}], "role a already defined"),
        ("not an object", "Input should be a valid list"),
    ],
)
async def test_malformed_transactions_are_422_with_a_reason(
    org: httpx.AsyncClient, body: object, needle: str
) -> None:
    chain_id = await new_chain(org)
    r = await org.post(f"/chains/{chain_id}/transactions", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    assert needle in str(r.json()["detail"])
    assert (await org.get(f"/chains/{chain_id}")).json()["pending"] == 0


@pytest.mark.parametrize(
    ("mission", "needle"),
    [
        ({"tasks": [{"id": "t1", "name": "x", "region": "r", "role": "mapper"}]}, "unknown role"),
        (
            {
                "roles": {"m": ["fly"]},
                "tasks": [{"id": "t1", "name": "x", "region": "nowhere", "role": "m"}],
            },
            "unknown region",
        ),
        ({"tasks": [{"id": "t1", "name": "x"}]}, "needs a region and a role"),
        ({"tasks": [{"id": "bad id!", "name": "x", "region": "r", "role": "m"}]}, "not a valid id"),
        ({"tasks": [{"id": "t4", "name": "x", "type": "CN", "subtasks": []}]}, "needs subtasks"),
        (
            {
                "roles": {"m": ["fly"]},
                "regions": {"r": [0, 0]},
                "tasks": [
                    {"id": "t1", "name": "x", "region": "r", "role": "m"},
                    {"id": "t1", "name": "y", "region": "r", "role": "m"},
                ],
            },
            "task id t1 appears twice in what is posted",
        ),
        (
            {
                "roles": {"m": ["fly"]},
                "regions": {"r": [0, 0]},
                "tasks": [
                    {"id": "t1", "name": "x", "region": "r", "role": "m"},
                    {"id": "t2", "name": "y", "region": "r", "role": "gone"},
                ],
            },
            "task t2: unknown role gone",  # by its id, not "item 1"
        ),
        ({"regions": {"r": ["a", 0]}}, "['body', 'regions', 'r', 0]"),
        (
            {"tasks": [{"id": "t1", "name": "x", "region": "r", "role": "m", "reward": "lots"}]},
            "['body', 'tasks', 0, 'reward']",
        ),
        ({}, "empty"),
        ({"terms": ["bid(t1, 5"]}, "position"),
        (
            {
                "roles": {"m": ["fly"]},
                "regions": {"r": [0, 0]},
                "tasks": [
                    {
                        "id": "t5",
                        "type": "DS",
                        "subtasks": [
                            {
                                "id": "t5.1",
                                "type": "CN",
                                "subtasks": [{"id": "t5.1.1", "region": "r", "role": "m"}],
                            }
                        ],
                    }
                ],
            },
            "DS task's subtasks must be AT or DS",
        ),
        (
            {
                "roles": {"m": ["fly"]},
                "regions": {"r": [0, 0]},
                "tasks": [
                    {
                        "id": "t6",
                        "type": "CM",
                        "subtasks": [
                            {"id": "t6.1", "region": "r", "role": "m"},
                            {"id": "t6.1", "region": "r", "role": "m"},
                        ],
                    }
                ],
            },
            "appears twice",
        ),
        (
            {
                "tasks": [
                    {
                        "id": "t7",
                        "type": "CN",
                        "region": "r",
                        "subtasks": [{"id": "t7.1", "region": "r", "role": "m"}],
                    }
                ]
            },
            "belong on its AT subtasks",
        ),
        (
            {"tasks": [{"id": "t8", "type": "XX", "subtasks": []}]},
            "Input should be 'AT', 'DS', 'CN' or 'CM'",
        ),
    ],
)
async def test_bad_missions_are_rejected_whole(
    org: httpx.AsyncClient, mission: dict, needle: str
) -> None:
    chain_id = await new_chain(org)
    r = await org.post(f"/chains/{chain_id}/mission", json=mission, headers=AUTH)
    assert r.status_code == 422, r.text
    assert needle in str(r.json()["detail"])
    state = (await org.get(f"/chains/{chain_id}")).json()
    assert state["pending"] == 0
    assert state["roles"] == {}


async def test_a_mission_commits_and_reposting_it_is_harmless(org: httpx.AsyncClient) -> None:
    chain_id = await new_chain(org)
    mission = {
        "regions": {"regionA": [0, 0]},
        "roles": {"mapper": ["fly", "camera"]},
        "tasks": [
            {"id": "t2", "name": "takeImage", "region": "regionA", "role": "mapper", "reward": 7.5}
        ],
    }
    r = await org.post(f"/chains/{chain_id}/mission", json=mission, headers=AUTH)
    assert r.status_code == 202
    assert len(r.json()["tx_ids"]) == 3
    again = await org.post(
        f"/chains/{chain_id}/mission", json={**mission, "tasks": []}, headers=AUTH
    )
    assert again.status_code == 422
    assert "already on the chain" in again.json()["detail"]

    async def committed() -> bool:
        tx = await org.get(f"/chains/{chain_id}/transactions/{r.json()['tx_ids'][-1]}")
        return bool(tx.json()["status"] == "committed")

    await eventually(committed, timeout=10)
    state = (await org.get(f"/chains/{chain_id}")).json()
    assert state["tasks"][0]["reward_milli"] == 7500
    allocation = (await org.get(f"/chains/{chain_id}/allocation")).json()
    assert allocation["status"] == "bidding"
    assert allocation["tasks"] == {"t2": {"status": "bidding", "robots": [], "done": False}}


async def test_reads_of_missing_blocks_and_transactions_are_404(org: httpx.AsyncClient) -> None:
    chain_id = await new_chain(org)
    assert (await org.get(f"/chains/{chain_id}/blocks/0")).status_code == 200
    assert (await org.get(f"/chains/{chain_id}/blocks/5")).status_code == 404
    assert (await org.get(f"/chains/{chain_id}/blocks/-1")).status_code == 422
    assert (await org.get(f"/chains/{chain_id}/blocks?from=-3")).status_code == 422
    assert (await org.get(f"/chains/{chain_id}/transactions/abc")).status_code == 404
    # found by schemathesis: heights beyond SQLite's integers were a 500
    assert (await org.get(f"/chains/{chain_id}/blocks/{2**70}")).status_code == 422
    assert (await org.get(f"/chains/{chain_id}/blocks?from={2**70}")).status_code == 422
    assert (await org.get(f"/chains/{chain_id}/blocks?from={2**53 - 1}")).json() == []


async def test_create_chain_validation(org: httpx.AsyncClient) -> None:
    bad_name = await org.post("/chains", json={"name": "has space"}, headers=AUTH)
    assert bad_name.status_code == 422
    unenrolled = await org.post(
        "/chains", json={"name": "c", "validators": ["org", "UAV1"]}, headers=AUTH
    )
    assert unenrolled.status_code == 409
    assert "robot UAV1 is not enrolled with org" in unenrolled.json()["detail"]
    bad = await org.post(
        "/chains", json={"name": "c", "validators": ["org", "no way"]}, headers=AUTH
    )
    assert bad.status_code == 422
    assert "'no way' is not a valid name" in bad.json()["detail"]
    assert (await org.get("/chains")).json() == []  # nothing was created
    ok = await org.post("/chains", json={"name": "c", "validators": ["org"]}, headers=AUTH)
    assert ok.status_code == 201
    assert ok.json()["validators"] == ["org"]
    again = await org.post("/chains", json={"name": "c"}, headers=AUTH)  # the quick start again
    assert again.status_code == 409
    assert (
        again.json()["detail"]
        == f"name taken: this organisation's chain {ok.json()['chain_id']} is named c"
    )
    assert len((await org.get("/chains")).json()) == 1


async def test_sharing_a_robot_not_enrolled_by_name_is_a_409(org: httpx.AsyncClient) -> None:
    chain_id = await new_chain(org)
    r = await org.post(f"/chains/{chain_id}/share", json={"members": ["ghost"]}, headers=AUTH)
    assert r.status_code == 409
    assert r.json()["detail"] == (
        "robot ghost is not enrolled with org: enrol it (flotilla enrol code ghost) or name it "
        'with its key ({"name": "ghost", "key": ...})'
    )
    bad = await org.post(
        f"/chains/{chain_id}/share", json={"members": [{"name": "x", "key": "zz"}]}, headers=AUTH
    )
    assert bad.status_code == 422


async def test_a_member_shared_again_with_another_key_is_a_409(org: httpx.AsyncClient) -> None:
    from chain.crypto import Signer

    chain_id = await new_chain(org)
    first, second = (Signer.from_seed("USV1", bytes([n]) * 32) for n in (1, 2))
    url = f"/chains/{chain_id}/share"
    shared = await org.post(url, json={"members": [{"name": "USV1", "key": first.public_key}]},
                            headers=AUTH)  # fmt: skip
    assert shared.status_code == 200 and len(shared.json()["tx_ids"]) == 1
    await eventually(lambda: _is_member(org, chain_id, "USV1"), timeout=20)
    again = await org.post(url, json={"members": [{"name": "USV1", "key": first.public_key}]},
                           headers=AUTH)  # fmt: skip
    assert again.status_code == 200
    assert again.json()["tx_ids"] == [] and again.json()["already_members"] == ["USV1"]
    # by name alone: a member already (not enrolled here), nothing to do, and it says so
    by_name = await org.post(url, json={"members": ["USV1"]}, headers=AUTH)
    assert by_name.status_code == 200 and by_name.json()["already_members"] == ["USV1"]
    rekeyed = await org.post(url, json={"members": [{"name": "USV1", "key": second.public_key}]},
                             headers=AUTH)  # fmt: skip
    assert rekeyed.status_code == 409
    assert rekeyed.json()["detail"] == (
        f"USV1 is a member of this chain with key {first.public_key[:16]}..., "
        f"not {second.public_key[:16]}...: another key is another robot"
    )
    members = (await org.get(f"/chains/{chain_id}")).json()["members"]
    assert next(m for m in members if m["name"] == "USV1")["key"] == first.public_key


async def _is_member(org: httpx.AsyncClient, chain_id: str, name: str) -> bool:
    members = (await org.get(f"/chains/{chain_id}")).json()["members"]
    return any(m["name"] == name for m in members)


async def test_a_transaction_too_big_for_the_wire_is_refused(org: httpx.AsyncClient) -> None:
    chain_id = await new_chain(org)
    notes = [{"payload": {"kind": "note", "data": "x" * 16_000}}]
    assert (
        await org.post(f"/chains/{chain_id}/transactions", json=notes, headers=AUTH)
    ).status_code == 202
    leaves = [
        {
            "id": f"{'a' * 55}{i:05d}",
            "name": "b" * 64,
            "type": "AT",
            "region": "c" * 64,
            "role": "d" * 64,
            "reward_milli": 0,
        }
        for i in range(1500)
    ]  # a well-formed task tree of about 450 KB
    big = {"kind": "task", "task": {"id": "big", "name": "n", "type": "CM", "subtasks": leaves}}
    r = await org.post(f"/chains/{chain_id}/transactions", json={"payload": big}, headers=AUTH)
    assert r.status_code == 422
    assert "peers accept" in r.json()["detail"]
