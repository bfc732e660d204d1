"""Enrolment instead of trust on first use, on real daemons: a robot takes invitations
only from an organisation it enrolled with (a one-time code) or was configured to trust;
the organisation shares an enrolled robot under its pinned key whoever else claims the
name; a code works once and not after it expired; an answer not made with the code is
not believed."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from flotilla.cluster import EXAMPLES, Cluster, eventually, json_of

TIMEOUT = 30
FLOTILLA = [sys.executable, "-m", "flotilla.cli"]


@pytest.fixture
def orgs(tmp_path: Path) -> Iterator[Cluster]:
    """Two organisations (the real one and a rogue) and USV1, which trusts neither yet."""
    cluster = Cluster(tmp_path, secrets.token_urlsafe(16))
    cluster.add("org", "orgd", EXAMPLES / "org.toml")
    cluster.add("USV1", "robotd", EXAMPLES / "USV1.toml", connect_to="org")
    rogue = cluster.add("rogue", "orgd", EXAMPLES / "org.toml", connect_to="org")
    rogue.connect.append(cluster.daemons["USV1"].endpoint)
    rogue.extra_args = ["--name", "rogue"]
    untrusting = {k: v for k, v in cluster.env().items() if k != "FLOTILLA_ORGANISATIONS"}
    try:
        for daemon in cluster.daemons.values():
            daemon.start(untrusting)
        for name in cluster.daemons:
            cluster.wait_healthy(name)
        yield cluster
    finally:
        cluster.stop()


def cli(cluster: Cluster, url: str, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "FLOTILLA_URL": url, "FLOTILLA_API_TOKEN": cluster.token}
    return subprocess.run([*FLOTILLA, *args], capture_output=True, text=True, env=env,
                          timeout=60, check=False)  # fmt: skip


def key_of(cluster: Cluster, name: str) -> str:
    return str(json_of(httpx.get(f"{cluster.daemons[name].url}/health"))["public_key"])


def new_chain(cluster: Cluster, org: str, member: str | dict[str, str] = "USV1") -> str:
    client = cluster.client(org)
    chain_id: str = json_of(client.post("/chains", json={"name": f"{org}-chain"}))["chain_id"]
    json_of(client.post(f"/chains/{chain_id}/share", json={"members": [member]}))
    return chain_id


def robot_chains(cluster: Cluster) -> list[str]:
    chains = json_of(httpx.get(f"{cluster.daemons['USV1'].url}/chains"))
    return sorted(c["chain_id"] for c in chains)


def rejected_invites(cluster: Cluster) -> int:
    return refused_invites(cluster.daemons["USV1"].url)


def refused_invites(url: str) -> int:
    health = json_of(httpx.get(f"{url}/health"))
    return int(health["metrics"].get("rejected-invite", 0))


def test_without_enrolment_a_robot_takes_no_invitation(orgs: Cluster) -> None:
    # the rogue knows the robot's key (it is no secret) and invites it first: in vain
    rogue_chain = new_chain(orgs, "rogue", {"name": "USV1", "key": key_of(orgs, "USV1")})
    # and by name alone it cannot even share: it enrolled nobody
    by_name = orgs.client("rogue").post(f"/chains/{rogue_chain}/share", json={"members": ["UAV1"]})
    assert by_name.status_code == 409
    assert by_name.json()["detail"].startswith("robot UAV1 is not enrolled with rogue: enrol it")
    eventually(lambda: rejected_invites(orgs) >= 1, timeout=TIMEOUT, what="the refusal")
    assert robot_chains(orgs) == []
    assert "organisation rogue" in orgs.daemons["USV1"].logs()
    assert "is not trusted: enrol this robot with it" in orgs.daemons["USV1"].logs()
    # enrolled with the real organisation, it joins the real chain and still not the rogue's
    made = cli(orgs, orgs.daemons["org"].url, "enrol", "code", "USV1")
    assert made.returncode == 0, made.stderr
    code = made.stdout.strip()
    assert f"enrol join org {code}" in made.stderr and key_of(orgs, "org") in made.stderr
    refused_before = rejected_invites(orgs)
    joined = cli(orgs, orgs.daemons["USV1"].url, "enrol", "join", "org", code)
    assert joined.returncode == 0, joined.stderr
    assert joined.stdout.strip() == f"enrolled with org ({key_of(orgs, 'org')})"
    pinned = json_of(orgs.client("org").get("/enrolments/USV1"))
    assert pinned == {"robot": "USV1", "key": key_of(orgs, "USV1"), "code_pending": False}
    real_chain = new_chain(orgs, "org")
    eventually(lambda: robot_chains(orgs) == [real_chain], timeout=TIMEOUT, what="the join")
    # enrolled, it asked every organisation for its invitations again: the rogue's refused
    eventually(lambda: rejected_invites(orgs) > refused_before, timeout=TIMEOUT,
               what="the rogue's invitation refused again")  # fmt: skip
    assert rogue_chain not in robot_chains(orgs)


def test_a_code_works_once_before_it_expires_and_wrong_proofs_are_refused(
    orgs: Cluster,
) -> None:
    org, robot = orgs.client("org"), orgs.client("USV1")

    def enrol(code: str) -> httpx.Response:
        return robot.post("/enrol", json={"organisation": "org", "code": code})

    code = json_of(org.post("/enrolments", json={"robot": "USV1"}))["code"]
    assert enrol(code).status_code == 200
    again = enrol(code)
    assert again.status_code == 409
    assert again.json()["detail"] == (
        "enrolment with org refused: no enrolment code was issued for this robot (or it was used)"
    )
    short = json_of(org.post("/enrolments", json={"robot": "USV1", "ttl_s": 0.2}))["code"]
    time.sleep(0.5)  # past its wall-clock deadline (any try before it would spend it)
    assert (
        enrol(short).json()["detail"]
        == "enrolment with org refused: the enrolment code has expired"
    )
    code = json_of(org.post("/enrolments", json={"robot": "USV1"}))["code"]
    wrong = [enrol("WRONG-CODE-0000").json()["detail"] for _ in range(5)]
    assert wrong == ["enrolment with org refused: the proof does not match the code"] * 5
    # wrong proofs do not void the code (anyone on the mesh could send them); and the code
    # is typed by people: case, spaces and dashes do not matter
    assert enrol(code.lower().replace("-", " ")).status_code == 200
    # the rogue never issued a code: nothing to enrol with, and it says so
    refused = robot.post("/enrol", json={"organisation": "rogue", "code": code})
    assert refused.status_code == 409 and "no enrolment code" in refused.json()["detail"]
    nobody = robot.post("/enrol", json={"organisation": "ghost", "code": code})
    assert nobody.status_code == 404
    assert nobody.json()["detail"] == "organisation ghost is not reachable"
    health = json_of(org.get("/health"))
    assert health["metrics"]["rejected-enrolment"] >= 7


def test_an_enrolled_robot_is_shared_under_its_pinned_key_whoever_claims_its_name(
    orgs: Cluster, tmp_path: Path
) -> None:
    org = orgs.client("org")
    code = json_of(org.post("/enrolments", json={"robot": "USV1"}))["code"]
    json_of(orgs.client("USV1").post("/enrol", json={"organisation": "org", "code": code}))
    real_key = key_of(orgs, "USV1")
    # an impostor with the same name and its own key, while the real one is down
    orgs.daemons["USV1"].stop()
    impostor = Cluster(tmp_path / "impostor", orgs.token)
    fake = impostor.add("USV1", "robotd", EXAMPLES / "USV1.toml")
    fake.connect = [orgs.daemons["org"].endpoint]
    fake.start({**orgs.env(), "FLOTILLA_ORGANISATIONS": key_of(orgs, "org")})
    try:
        impostor.wait_healthy("USV1")
        assert key_of(impostor, "USV1") != real_key
        chain_id = json_of(org.post("/chains", json={"name": "c"}))["chain_id"]
        shared = json_of(org.post(f"/chains/{chain_id}/share", json={"members": ["USV1"]}))
        assert shared["members"] == ["USV1"]
        eventually(lambda: member_key(org, chain_id) is not None, timeout=TIMEOUT, what="share")
        assert member_key(org, chain_id) == real_key
        # the invitation is sealed to the pinned key: the impostor cannot open it
        eventually(lambda: refused_invites(fake.url) >= 1, timeout=TIMEOUT,
                   what="the impostor to be unable to open the invitation")  # fmt: skip
        assert httpx.get(f"{fake.url}/chains/{chain_id}").status_code == 404
        assert "sealed box does not open with this daemon's key" in fake.logs()
    finally:
        impostor.stop()


def member_key(org: httpx.Client, chain_id: str) -> Any:
    members = json_of(org.get(f"/chains/{chain_id}"))["members"]
    return next((m["key"] for m in members if m["name"] == "USV1"), None)


def test_an_answer_not_made_with_the_code_is_not_believed() -> None:
    """The robot's check of the organisation's answer (``chain.enrol._answer``): a card
    signed by anyone can be sent; only one MAC'd under the code's secret is taken."""
    from chain.encoding import decode, encode
    from chain.enrol import _answer, mac, secret_of
    from chain.exceptions import ChainError, EncodingError
    from chain.invites import card_bytes
    from chain.memory import actor

    secret = secret_of("ABCD-EFGH")
    org, rogue = actor("org"), actor("rogue-org")

    def answer(signer: Any, *, role: str = "org", kind: str = "organisation",
               key: str = secret, name: str | None = None) -> bytes:  # fmt: skip
        if name is not None:
            signer = type(signer)(name, signer.private_key)
        card = card_bytes(signer, kind)
        return encode({"card": decode(card, max_size=65536), "mac": mac(key, card, role)})

    assert _answer("org", secret, answer(org)).key == org.public_key
    refusals = [
        (
            answer(rogue, name="org", key=secret_of("OTHER")),
            "the answer was not made with the code",
        ),
        (answer(org, role="robot"), "the answer was not made with the code"),  # a robot's proof
        (answer(org, kind="robot"), "the answer is from robot org, not organisation org"),
        (answer(rogue), "the answer is from organisation rogue-org, not organisation org"),
        (encode({"refused": "no code"}), "no code"),
    ]
    for data, reason in refusals:
        with pytest.raises(ChainError) as refused:
            _answer("org", secret, data)
        assert str(refused.value).startswith(reason), str(refused.value)
    with pytest.raises(EncodingError):
        _answer("org", secret, encode({"card": {}, "mac": "é"}))
    forged = decode(answer(org), max_size=65536)
    forged["mac"] = "é" * 64  # not even hex: refused, never an error
    with pytest.raises(ChainError, match="not made with the code"):
        _answer("org", secret, encode(forged))
