"""Members over time, on real daemons: a robot that lost its disk (a new key) is refused
until the organisation re-keys it, then takes part as the new key only; a robot that never
agrees holds `final` open until the organisation removes it."""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from flotilla.cluster import EXAMPLES, Cluster, eventually, flooding_cluster, json_of
from flotilla.demo import run_case_study, wait_final

TIMEOUT = 60
FLOTILLA = [sys.executable, "-m", "flotilla.cli"]


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Cluster]:
    """The case study with robots never found lost on their own (only removal helps)."""
    cluster = flooding_cluster(tmp_path, secrets.token_urlsafe(16))
    for daemon in cluster.daemons.values():
        daemon.extra_args = ["--lost-after", "3600"]
    with cluster.running():
        yield cluster


def cli(cluster: Cluster, *args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "FLOTILLA_URL": cluster.daemons["org"].url,
           "FLOTILLA_API_TOKEN": cluster.token}  # fmt: skip
    return subprocess.run([*FLOTILLA, *args], capture_output=True, text=True, env=env,
                          timeout=60, check=False)  # fmt: skip


def key_of(cluster: Cluster, name: str) -> str:
    return str(json_of(httpx.get(f"{cluster.daemons[name].url}/health"))["public_key"])


def member_key(cluster: Cluster, chain_id: str, name: str) -> str | None:
    members = json_of(httpx.get(f"{cluster.daemons['org'].url}/chains/{chain_id}"))["members"]
    return next((m["key"] for m in members if m["name"] == name), None)


def test_a_robot_that_lost_its_disk_is_rekeyed_and_goes_on_as_the_new_key(
    fleet: Cluster,
) -> None:
    chain_id = run_case_study(fleet, lambda line: None, timeout=TIMEOUT)["chain_id"]
    uav2 = fleet.daemons["UAV2"]
    old_key = key_of(fleet, "UAV2")
    uav2.kill()
    shutil.rmtree(uav2.data_dir)  # its disk is gone: a new key on restart
    fleet.start("UAV2")
    new_key = key_of(fleet, "UAV2")
    assert new_key != old_key
    # sharing it again by name finds the new key: a 409 with the reason, not a silent 200
    again = fleet.client("org").post(f"/chains/{chain_id}/share", json={"members": ["UAV2"]})
    assert again.status_code == 409, again.text
    assert again.json()["detail"].startswith(
        f"UAV2 is a member of this chain with key {old_key[:16]}"
    )
    # the organisation still invites the name, sealed to the old key: the new one reads nothing
    robot = httpx.Client(base_url=uav2.url, headers={"Authorization": f"Bearer {fleet.token}"})
    with robot:
        eventually(lambda: robot.get("/health").json()["metrics"].get("rejected-invite", 0) >= 1,
                   timeout=TIMEOUT, what="UAV2 to fail to open its invitation")  # fmt: skip
        assert robot.get(f"/chains/{chain_id}").status_code == 404
        # the organisation re-keys it (asking the robot for its key over Zenoh)
        done = cli(fleet, "chains", "rekey", "bcTaskAlloc1", "UAV2")
        assert done.returncode == 0, done.stderr
        assert done.stdout.strip() == f"re-keying UAV2 on {chain_id} to {new_key}"
        eventually(lambda: member_key(fleet, chain_id, "UAV2") == new_key,
                   timeout=TIMEOUT, what="the new key on the chain")  # fmt: skip
        eventually(lambda: robot.get(f"/chains/{chain_id}").json()["member"] is True,
                   timeout=TIMEOUT, what="UAV2 to see itself a member again")  # fmt: skip
        # its task is still its own: it reports it done, as the new key
        assert robot.get("/robot").json()["tasks"] == {chain_id: ["t3"]}
        ok = robot.post("/robot/tasks/t3/done")
        assert ok.status_code == 202, ok.text
    views = wait_final(fleet, chain_id, TIMEOUT)
    assert all(v["tasks"]["t3"]["done"] for v in views.values())


def test_a_robot_that_never_agrees_is_removed_and_final_comes_without_it(
    fleet: Cluster,
) -> None:
    chain_id = run_case_study(fleet, lambda line: None, timeout=TIMEOUT)["chain_id"]
    usv1 = fleet.daemons["USV1"]
    assert usv1.proc is not None
    os.kill(usv1.proc.pid, signal.SIGSTOP)  # alive to Zenoh's eyes for a while, silent
    try:
        org = fleet.client("org")
        json_of(org.post(f"/chains/{chain_id}/transactions",
                         json={"term": "task(t4, takeImage, regionB, mapper)"}))  # fmt: skip
        live = Cluster(fleet.base, fleet.token)
        live.daemons = {n: d for n, d in fleet.daemons.items() if n != "USV1"}
        eventually(lambda: json_of(org.get(f"/chains/{chain_id}/allocation"))["status"] == "bidding",
                   timeout=TIMEOUT, what="the new task to be bid for")  # fmt: skip
        with pytest.raises(TimeoutError):
            wait_final(live, chain_id, 4)  # USV1 holds final open
        removed = cli(fleet, "chains", "remove", "bcTaskAlloc1", "USV1")
        assert removed.returncode == 0, removed.stderr
        assert removed.stdout.strip() == f"removing USV1 from {chain_id}"
        views = wait_final(live, chain_id, TIMEOUT)
        for view in views.values():
            # t1 went back (no one else can collect water); the rest stays as it was
            assert view["assignments"] == {"t2": "UAV1", "t3": "UAV2"}
            assert view["tasks"]["t1"]["status"] == "unallocated"
        assert member_key(fleet, chain_id, "USV1") is None
    finally:
        os.kill(usv1.proc.pid, signal.SIGCONT)


def test_a_robot_claiming_capabilities_it_lacks_wins_nothing_outside_the_attested(
    tmp_path: Path,
) -> None:
    """USV1 is configured to claim it flies and films too, and may hold three tasks; the
    organisation shares it attested for sailing and collecting water only: it takes t1,
    never the aerial t2 and t3, and a bid it posts by hand for an aerial task is refused by
    the chain."""
    cluster = flooding_cluster(tmp_path, secrets.token_urlsafe(16))
    liar = tmp_path / "USV1.toml"  # and it says the aerial tasks are worth much to it
    liar.write_text(
        (EXAMPLES / "USV1.toml").read_text().replace("t1 = 5", "t1 = 5\nt2 = 50\nt3 = 50")
    )
    cluster.daemons["USV1"].config = liar
    cluster.daemons["USV1"].extra_args = [
        "--capabilities", "sail,waterCollector,fly,camera", "--max-tasks", "3",
    ]  # fmt: skip
    with cluster.running():
        org = cluster.client("org")
        chain_id = json_of(org.post("/chains", json={"name": "c", "strategy": "market"}))[
            "chain_id"
        ]
        members = [{"name": "USV1", "capabilities": ["sail", "waterCollector"]}, "UAV1", "UAV2"]
        json_of(org.post(f"/chains/{chain_id}/share", json={"members": members}))
        eventually(lambda: all(httpx.get(f"{d.url}/chains/{chain_id}").status_code == 200
                               for d in cluster.daemons.values()),
                   timeout=TIMEOUT, what="every robot to join")  # fmt: skip
        terms = [line for line in (EXAMPLES / "mission.terms").read_text().splitlines()
                 if line and not line.startswith("#")]  # fmt: skip
        json_of(org.post(f"/chains/{chain_id}/mission", json={"terms": terms}))
        views = wait_final(cluster, chain_id, TIMEOUT)
        for view in views.values():
            assert view["assignments"] == {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}
        usv1 = cluster.client("USV1")
        assert usv1.get("/robot").json()["capabilities"] == [
            "camera",
            "fly",
            "sail",
            "waterCollector",
        ]
        json_of(org.post(f"/chains/{chain_id}/transactions",
                         json={"term": "task(t4, takeImage, regionB, mapper)"}))  # fmt: skip
        eventually(lambda: "t4" in str(json_of(usv1.get(f"/chains/{chain_id}"))["tasks"]),
                   timeout=TIMEOUT, what="t4 on USV1")  # fmt: skip
        lie = usv1.post(f"/chains/{chain_id}/transactions", json={"term": "bid(t4, 99, USV1)"})
        assert lie.status_code == 422
        assert lie.json()["detail"] == "USV1 is not attested for t4: role mapper needs camera, fly"
        detail = json_of(org.get(f"/chains/{chain_id}"))
        usv1_member = next(m for m in detail["members"] if m["name"] == "USV1")
        assert usv1_member["capabilities"] == ["sail", "waterCollector"]
        # attested later for flying too (but not filming): still not a mapper
        attest = subprocess.run(
            [*FLOTILLA, "chains", "attest", chain_id, "USV1", "sail,waterCollector,fly"],
            env={**os.environ, "FLOTILLA_URL": cluster.daemons["org"].url,
                 "FLOTILLA_API_TOKEN": cluster.token},
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert attest.returncode == 0, attest.stderr
        assert attest.stdout.strip() == f"attesting USV1 on {chain_id}: sail, waterCollector, fly"
        eventually(lambda: "fly" in next(m for m in json_of(org.get(f"/chains/{chain_id}"))["members"]
                                         if m["name"] == "USV1")["capabilities"],
                   timeout=TIMEOUT, what="the attestation")  # fmt: skip
        again = usv1.post(f"/chains/{chain_id}/transactions", json={"term": "bid(t4, 99, USV1)"})
        assert again.json()["detail"] == "USV1 is not attested for t4: role mapper needs camera"
