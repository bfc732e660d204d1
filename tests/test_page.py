"""The live mission page in headless Chromium (Debian's chromium, driven by Playwright):
it shows the case study's allocation as it happens, with no reload."""

from __future__ import annotations

import json
import os
import re
import shutil
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import pytest

from chain.memory import actor
from flotilla.cluster import CASE_STUDY_ROBOTS, EXAMPLES, Cluster, eventually, json_of, read_terms

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]  # fmt: skip

if not Path(CHROMIUM).exists():
    if os.environ.get("CI"):
        raise RuntimeError("CI needs Debian's chromium for the page tests (.ci/run installs it)")
    pytest.skip("chromium is not installed (apt-get install chromium)", allow_module_level=True)

from playwright.sync_api import Page, expect, sync_playwright  # noqa: E402

TIMEOUT_MS = 30_000


@pytest.fixture
def browser() -> Iterator[Any]:
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


def shared_chain(cluster: Cluster) -> str:
    org = cluster.client("org")
    chain_id: str = json_of(
        org.post("/chains", json={"name": "bcTaskAlloc1", "strategy": "market"})
    )["chain_id"]
    eventually(
        lambda: org.post(f"/chains/{chain_id}/share", json={"members": list(CASE_STUDY_ROBOTS)}).status_code == 200,
        timeout=30, interval=0.2, what="share",
    )  # fmt: skip
    return chain_id


def test_the_page_follows_the_case_study_live(
    flooding: Cluster, browser: Any, tmp_path: Path
) -> None:
    chain_id = shared_chain(flooding)
    page: Page = browser.new_page(viewport={"width": 1400, "height": 1100})
    errors: list[str] = []
    requested: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.on("request", lambda request: requested.append(request.url))
    origin = flooding.daemons["org"].url
    page.goto(f"{origin}/")
    expect(page.locator("#live")).to_have_text("● live", timeout=TIMEOUT_MS)
    expect(page.locator("#status")).to_have_text("idle", timeout=TIMEOUT_MS)
    for robot in CASE_STUDY_ROBOTS:
        expect(page.locator(f"#fleet tr[data-robot='{robot}'] .dot.on")).to_be_visible(
            timeout=TIMEOUT_MS
        )

    # The organisation posts the mission while the page is open: no reload from here on.
    org = flooding.client("org")
    terms = read_terms(EXAMPLES / "mission.terms")
    json_of(org.post(f"/chains/{chain_id}/transactions", json=[{"term": t} for t in terms]))
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    expect(page.locator("#fleet tr[data-robot='USV1']")).to_contain_text("collector")
    expect(page.locator("#fleet tr[data-robot='USV1'] .holds")).to_have_text("t1")
    for leaf, robot in {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}.items():
        expect(page.locator(f"#tasks li[data-task='{leaf}'] > .holder")).to_have_text(f"→ {robot}")
        expect(page.locator(f"#tasks li[data-task='{leaf}'] > .badge")).to_have_text("allocated")
    feed = page.locator("#feed")
    for term in ("bid(t2, 5, UAV1)", "bid(t2, 4, UAV2)", "withdraw(t2, UAV2)", "bid(t3, 3, UAV2)"):
        expect(feed).to_contain_text(term)
    expect(page.locator("#history tbody tr").first).to_contain_text("final")
    expect(page.locator("#map circle[data-robot='UAV2']")).to_be_attached()

    # The block explorer: the block with UAV2's withdrawal, and who signed it.
    height = page.locator("#feed li[data-kind='withdraw']").inner_text().split()[0].lstrip("#")
    page.locator(f"#blocks tr[data-height='{height}']").click()
    detail = page.locator("#block-detail")
    expect(detail).to_contain_text("signed by: org")
    expect(detail).to_contain_text('"kind":"withdraw"')
    page.screenshot(path=str(tmp_path / "mission-page.png"), full_page=True)
    assert errors == []
    outside = [
        url for url in requested if not url.startswith(origin) and not url.startswith("data:")
    ]
    assert outside == []  # every asset comes from the daemon: the page works offline


def test_a_robot_serves_the_same_page_read_only(flooding: Cluster, browser: Any) -> None:
    chain_id = shared_chain(flooding)
    json_of(flooding.client("org").post(f"/chains/{chain_id}/transactions",
                                        json=[{"term": t} for t in read_terms(EXAMPLES / "mission.terms")]))  # fmt: skip
    page: Page = browser.new_page()
    page.goto(f"{flooding.daemons['UAV2'].url}/?chain={chain_id}")
    expect(page.locator("#peer")).to_contain_text("UAV2 · robot", timeout=TIMEOUT_MS)
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    expect(page.locator("#tasks li[data-task='t3'] > .holder")).to_have_text("→ UAV2")
    # Without its token nothing on the page writes (it asks for one; see the test below).
    assert page.locator("button.act:visible").count() == 0
    expect(page.locator("#readonly")).to_contain_text(
        "without its API token nothing on this page writes"
    )

    # /docs renders with nothing from outside (Swagger UI is served by the daemon).
    origin = flooding.daemons["UAV2"].url
    outside: list[str] = []
    docs: Page = browser.new_page()

    def local_only(route: Any) -> None:
        if route.request.url.startswith(origin):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    docs.route("**/*", local_only)
    docs.goto(f"{origin}/docs")
    expect(docs.locator(".opblock").first).to_be_visible(timeout=TIMEOUT_MS)
    assert docs.locator(".opblock").count() > 10
    assert outside == []


def test_the_page_measures_explains_and_says_when_it_is_stale(
    flooding: Cluster, browser: Any, tmp_path: Path
) -> None:
    """A task no robot can play says why it is unallocated; the map has one scale on
    both axes, a grid and a scale bar; block times are clock times; at phone width
    nothing overflows; a robot's page says it is read-only and marks its own tasks; once
    the daemon stops, a banner says so and nothing shows as live (screenshots in
    tmp_path)."""
    chain_id = shared_chain(flooding)
    org = flooding.client("org")
    json_of(org.post(f"/chains/{chain_id}/transactions",
                     json=[{"term": t} for t in read_terms(EXAMPLES / "mission.terms")]))  # fmt: skip
    posted = json_of(org.post(f"/chains/{chain_id}/mission", json={
        "roles": {"diver": ["swim", "camera"]},
        "tasks": [{"id": "t4", "name": "inspect", "region": "regionB", "role": "diver"}],
    }))  # fmt: skip
    assert posted["warnings"][0].startswith("task t4: no robot of this chain is known")
    origin = flooding.daemons["org"].url
    page: Page = browser.new_page(viewport={"width": 1280, "height": 900})
    page.goto(f"{origin}/?chain={chain_id}")
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    reason = page.locator("#tasks li[data-task='t4'] .reason")
    expect(reason).to_have_text("no robot can play diver (needs swim, camera)")
    expect(page.locator("#waiting")).to_have_text("")
    scale = float(page.locator("#map").get_attribute("data-scale") or "0")
    assert scale > 0
    assert page.locator("#map line.grid").count() >= 4
    bar = page.locator("#map line.scalebar")
    length = float(bar.get_attribute("data-length") or "0")
    drawn = float(bar.get_attribute("x2") or "0") - float(bar.get_attribute("x1") or "0")
    assert abs(drawn - length * scale) < 1e-6  # the bar is as long as it says
    # regionA (0, 0) and regionB (40, 10): one scale on both axes
    a, b = (page.locator("#map rect.region").nth(i) for i in (0, 1))
    dx = float(b.get_attribute("x") or "0") - float(a.get_attribute("x") or "0")
    dy = float(a.get_attribute("y") or "0") - float(b.get_attribute("y") or "0")
    assert abs(dx / 40 - dy / 10) < 1e-6
    expect(page.locator("#map")).to_contain_text("regionA")
    when = page.locator("#blocks tbody tr").first.locator("td").last.inner_text()
    assert ":" in when and not when.isdigit()
    # The robots table filters (for fleets of a hundred), a robot's detail opens on click.
    page.fill("#fleet-filter", "camera")
    expect(page.locator("#fleet tbody tr")).to_have_count(2)
    expect(page.locator("#fleet-count")).to_have_text("2 of 3")
    page.fill("#fleet-filter", "t1")
    expect(page.locator("#fleet tbody tr")).to_have_count(1)
    expect(page.locator("#fleet tbody tr")).to_have_attribute("data-robot", "USV1")
    page.fill("#fleet-filter", "")
    expect(page.locator("#fleet tbody tr")).to_have_count(3)
    page.locator("#fleet tr[data-robot='UAV1']").click()
    detail = page.locator("#robot-detail")
    expect(detail.locator("dd[data-fact='capacity used']")).to_have_text("1 of 1")
    expect(detail.locator("dd[data-fact='holds']")).to_have_text("t2")
    # (UAV2 withdrew its bid of 4 on t2 and bid t3, which UAV1, at its capacity, did not)
    expect(detail.locator("dd[data-fact='why it won']")).to_have_text("t2: its bid 5, the only bid")
    page.locator("#fleet tr[data-robot='UAV2']").click()
    expect(detail.locator("dd[data-fact='why it won']")).to_have_text("t3: its bid 3, the only bid")
    runner_up = page.evaluate(
        """() => { const kept = page.lifecycle;
                   page.lifecycle = { t9: { bids: { A: 5000, B: 7000, C: 6000 } } };
                   try { return whyItWon("B", ["t9"]); } finally { page.lifecycle = kept; } }"""
    )
    assert runner_up == "t9: its bid 7 against C's 6"
    page.locator("#fleet tr[data-robot='UAV1']").click()
    expect(detail.locator("dd[data-fact='roles']")).to_have_text("mapper")
    expect(detail.locator(".said")).to_contain_text("bid(t2, 5, UAV1)")
    page.screenshot(path=str(tmp_path / "desktop.png"), full_page=True)

    page.set_viewport_size({"width": 375, "height": 800})
    page.wait_for_timeout(200)
    overflow = page.evaluate("document.documentElement.scrollWidth - window.innerWidth")
    assert overflow <= 1, f"{overflow}px wider than a phone"
    page.screenshot(path=str(tmp_path / "phone.png"), full_page=True)

    robot: Page = browser.new_page()
    robot.goto(f"{flooding.daemons['UAV1'].url}/?chain={chain_id}")
    expect(robot.locator("#readonly")).to_contain_text("View from robot UAV1")
    expect(robot.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    expect(robot.locator("#tasks li[data-task='t2'].mine .mine-tag")).to_have_text("own")
    assert robot.locator("#tasks li.mine").count() == 1
    expect(robot.locator("#fleet tr.mine")).to_have_attribute("data-robot", "UAV1")

    flooding.daemons["org"].stop()
    expect(page.locator("#unreachable")).to_be_visible(timeout=TIMEOUT_MS)
    expect(page.locator("#unreachable")).to_contain_text("The daemon does not answer")
    assert "stale" in (page.locator("body").get_attribute("class") or "")
    assert page.locator("#fleet .dot.on").count() == 0
    expect(page.locator("#status")).to_have_text("final?")
    page.screenshot(path=str(tmp_path / "unreachable.png"), full_page=True)


def every_peer(cluster: Cluster, names: list[str], check: Any, what: str) -> None:
    """``check(client)`` holds on each of ``names`` (their copies of the chain), in time."""
    for name in names:
        eventually(partial(check, cluster.client(name)), timeout=30, interval=0.2,
                   what=f"{what} on {name}")  # fmt: skip


def task_ids(client: Any, chain_id: str) -> set[str]:
    found: set[str] = set()

    def walk(t: dict[str, Any]) -> None:
        found.add(t["id"])
        for sub in t.get("subtasks") or []:
            walk(sub)

    for t in json_of(client.get(f"/chains/{chain_id}"))["tasks"]:
        walk(t)
    return found


def give_token(page: Page, token: str) -> None:
    """Give the page a token in its Act panel, as an operator does."""
    page.fill("#token", token)
    page.click("#token-form button[type=submit]")


def confirmed(page: Page, button: str, said: str) -> None:
    """Click an action that asks first, accept, and see the page say ``said``."""
    page.once("dialog", lambda dialog: dialog.accept())
    page.click(button)
    expect(page.locator("#action-result")).to_contain_text(said)


def test_an_operator_acts_from_the_page_with_the_token(
    flooding: Cluster, browser: Any, tmp_path: Path
) -> None:
    """With the daemon's API token (asked once, kept in the tab) the organisation's page
    posts a task and a mission file and removes a robot; a robot's page reports its own
    task done. Each is a transaction: every peer's copy of the chain shows it. A wrong
    token, a bad file and a task id taken are refused with the reason, and change nothing."""
    chain_id = shared_chain(flooding)
    org = flooding.client("org")
    terms = read_terms(EXAMPLES / "mission.terms")
    json_of(org.post(f"/chains/{chain_id}/transactions", json=[{"term": t} for t in terms]))
    everyone = ["org", *CASE_STUDY_ROBOTS]
    page: Page = browser.new_page(viewport={"width": 1400, "height": 1100})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{flooding.daemons['org'].url}/?chain={chain_id}")
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    expect(page.locator("#org-actions")).to_be_hidden()
    assert page.locator("button.act:visible").count() == 0  # no token: nothing writes
    height = json_of(org.get(f"/chains/{chain_id}"))["height"]

    # A wrong token: the first action says so, forgets it, and nothing is sent.
    give_token(page, "not-the-token")
    expect(page.locator("#org-actions")).to_be_visible()
    page.fill("#task-form input[name=id]", "t4")
    page.click("#task-form button[type=submit]")
    expect(page.locator("#action-result")).to_contain_text("refused the token (401)")
    expect(page.locator("#org-actions")).to_be_hidden()
    assert json_of(org.get(f"/chains/{chain_id}"))["height"] == height

    # The token: one task, from the form (region and role picked from the chain's own).
    give_token(page, flooding.token)
    expect(page.locator("#token-state")).to_contain_text("kept in this tab")
    page.fill("#task-form input[name=id]", "t4")
    page.fill("#task-form input[name=name]", "takeImage")
    page.select_option("#task-form select[name=region]", "regionB")
    page.select_option("#task-form select[name=role]", "mapper")
    page.click("#task-form button[type=submit]")
    expect(page.locator("#action-result")).to_contain_text("post task t4: 1 transaction sent")
    every_peer(flooding, everyone, lambda c: "t4" in task_ids(c, chain_id), "task t4")
    expect(page.locator("#tasks li[data-task='t4']")).to_be_visible(timeout=TIMEOUT_MS)

    # The same id again: refused with the reason, as the API says it.
    page.fill("#task-form input[name=id]", "t4")
    page.click("#task-form button[type=submit]")
    expect(page.locator("#action-result")).to_contain_text("refused (4")
    expect(page.locator("#action-result")).to_contain_text("t4")

    # A mission file of terms, and one that is not JSON.
    mission = tmp_path / "more.terms"
    mission.write_text("# two more\ntask(t5, collectWater, regionB, collector)\n\n")
    page.set_input_files("#mission-file", str(mission))
    page.click("#mission-form button[type=submit]")
    expect(page.locator("#action-result")).to_contain_text("post mission more.terms: 1 transaction")
    every_peer(flooding, everyone, lambda c: "t5" in task_ids(c, chain_id), "task t5")
    broken = tmp_path / "broken.json"
    broken.write_text('{"tasks": [')
    page.set_input_files("#mission-file", str(broken))
    page.click("#mission-form button[type=submit]")
    expect(page.locator("#action-result")).to_contain_text("broken.json is not JSON")

    # The token stays with the tab: a reload keeps the actions.
    page.reload()
    expect(page.locator("#org-actions")).to_be_visible(timeout=TIMEOUT_MS)

    # Cancel t1 (USV1 holds it): every peer lets go of it, and USV1 holds no t1.
    confirmed(
        page,
        "#tasks li[data-task='t1'] > button[data-action=cancel]",
        "cancel t1: 1 transaction sent",
    )

    def t1_cancelled(client: Any) -> bool:
        detail = json_of(client.get(f"/chains/{chain_id}"))
        allocation = json_of(client.get(f"/chains/{chain_id}/allocation"))
        return (
            "t1" not in task_ids(client, chain_id)
            and [t["id"] for t in detail["cancelled"]] == ["t1"]
            and "t1" not in allocation["assignments"]
        )

    every_peer(flooding, everyone, t1_cancelled, "t1 cancelled")
    held = json_of(flooding.client("USV1").get("/robot"))
    assert "t1" not in json.dumps(held)
    expect(page.locator("#tasks li[data-task='t1'] .badge")).to_have_text(
        "cancelled", timeout=TIMEOUT_MS
    )

    # A robot's page, with its token: it reports its own task done.
    robot: Page = browser.new_page()
    robot.on("pageerror", lambda exc: errors.append(str(exc)))
    robot.goto(f"{flooding.daemons['UAV2'].url}/?chain={chain_id}")
    expect(robot.locator("#tasks li[data-task='t3'] > .holder")).to_have_text(
        "→ UAV2", timeout=TIMEOUT_MS
    )
    expect(robot.locator("#org-actions")).to_be_hidden()
    assert robot.locator("button.act:visible").count() == 0
    give_token(robot, flooding.token)
    assert robot.locator("#tasks li[data-task='t1'] button.act").count() == 0  # not its own
    uav2 = flooding.client("UAV2")
    for bad in (101, -1, "50", None):  # the robot's API refuses what is not 0 to 100
        assert uav2.post("/robot/tasks/t3/progress", json={"percent": bad}).status_code == 422
    assert uav2.post("/robot/tasks/t1/progress", json={"percent": 5}).status_code == 404
    robot.click("#tasks li[data-task='t3'] button[data-action=underway]")
    expect(robot.locator("#action-result")).to_contain_text("t3 progress: 1 transaction sent")

    def t3_underway(client: Any) -> bool:
        life = json_of(client.get(f"/chains/{chain_id}/lifecycle"))["t3"]
        return (life["stage"], life["robot"], life["progress"]) == ("underway", "UAV2", 0)

    every_peer(flooding, everyone, t3_underway, "t3 underway")
    expect(page.locator("#tasks li[data-task='t3'] > .stage")).to_contain_text(
        "underway 0% since", timeout=TIMEOUT_MS
    )
    robot.click("#tasks li[data-task='t3'] button[data-action=done]")
    expect(robot.locator("#action-result")).to_contain_text("t3 done: 1 transaction sent")

    def t3_done(client: Any) -> bool:
        return bool(
            json_of(client.get(f"/chains/{chain_id}/allocation"))["tasks"]["t3"].get("done")
        )

    every_peer(flooding, everyone, t3_done, "t3 done")

    # UAV1 reports t2 failed from its own page: every peer records it, and t2 is not
    # given to UAV1 again.
    flier: Page = browser.new_page()
    flier.on("pageerror", lambda exc: errors.append(str(exc)))
    flier.goto(f"{flooding.daemons['UAV1'].url}/?chain={chain_id}")
    give_token(flier, flooding.token)
    flier.click("#tasks li[data-task='t2'] button[data-action=failed]", timeout=TIMEOUT_MS)
    expect(flier.locator("#action-result")).to_contain_text("t2 failed: 1 transaction sent")

    def t2_failed(client: Any) -> bool:
        life = json_of(client.get(f"/chains/{chain_id}/lifecycle"))["t2"]
        allocation = json_of(client.get(f"/chains/{chain_id}/allocation"))
        return ("failed", "UAV1") in [(e["stage"], e.get("robot")) for e in life["events"]] and (
            allocation["assignments"].get("t2") != "UAV1"
        )

    every_peer(flooding, everyone, t2_failed, "t2 failed")
    life = json_of(org.get(f"/chains/{chain_id}/lifecycle"))["t3"]
    assert [e["stage"] for e in life["events"]][-3:] == ["assigned", "underway", "done"]
    assert life["waited_ms"] is not None and life["waited_ms"] >= 0
    expect(robot.locator("#tasks li[data-task='t3'] > .badge")).to_have_text(
        "done", timeout=TIMEOUT_MS
    )

    # The organisation pauses UAV1: every peer shows it paused; resumed, it is no longer
    # paused anywhere.
    page.click("#fleet tr[data-robot='UAV1']")
    confirmed(page, "#robot-detail button[data-action=pause]", "pause UAV1: 1 transaction sent")

    def uav1_paused(client: Any) -> bool:
        detail = json_of(client.get(f"/chains/{chain_id}"))
        allocation = json_of(client.get(f"/chains/{chain_id}/allocation"))
        return detail["paused"] == ["UAV1"] and allocation["assignments"].get("t2") != "UAV1"

    every_peer(flooding, everyone, uav1_paused, "UAV1 paused")
    expect(page.locator("#robot-detail dd[data-fact='status']")).to_contain_text(
        "paused", timeout=TIMEOUT_MS
    )
    expect(page.locator("#fleet tr[data-robot='UAV1'] .paused-tag")).to_be_visible()
    page.click("#robot-detail button[data-action=resume]")
    expect(page.locator("#action-result")).to_contain_text("resume UAV1: 1 transaction sent")
    every_peer(flooding, everyone,
               lambda c: json_of(c.get(f"/chains/{chain_id}"))["paused"] == [], "UAV1 resumed")  # fmt: skip

    # The organisation removes a robot from the chain.
    page.click("#fleet tr[data-robot='UAV1']")
    confirmed(page, "#robot-detail button[data-action=remove]", "remove UAV1: 1 transaction")

    def without_uav1(client: Any) -> bool:
        members = json_of(client.get(f"/chains/{chain_id}"))["members"]
        return "UAV1" not in {m["name"] for m in members}

    every_peer(flooding, ["org", "USV1", "UAV2"], without_uav1, "UAV1 removed")
    assert errors == []


def test_alerts_name_what_needs_attention(flooding: Cluster, browser: Any) -> None:
    """The alerts panel: a task no robot can play, with why; a robot that stops, offline
    since when it went and how long ago its last status came (also in its detail); and
    nothing to say while all is well. /fleet gives the times it is drawn from."""
    chain_id = shared_chain(flooding)
    org = flooding.client("org")
    terms = [*read_terms(EXAMPLES / "mission.terms"), "role(diver, [swim, camera])",
             "task(t4, dive, regionA, diver)"]  # fmt: skip
    page: Page = browser.new_page(viewport={"width": 1400, "height": 1100})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{flooding.daemons['org'].url}/?chain={chain_id}")
    expect(page.locator("#alerts")).to_have_text("nothing needs attention", timeout=TIMEOUT_MS)
    json_of(org.post(f"/chains/{chain_id}/transactions", json=[{"term": t} for t in terms]))
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    alert = page.locator("#alerts li[data-about='t4']")
    expect(alert).to_have_text(
        "t4 unallocated: no robot can play diver (needs swim, camera)", timeout=TIMEOUT_MS
    )
    assert page.locator("#alerts li").count() == 1

    fleet = {r["name"]: r for r in json_of(org.get("/fleet"))}
    assert isinstance(fleet["UAV2"]["status_ms"], int) and isinstance(
        fleet["UAV2"]["since_ms"], int
    )
    flooding.daemons["UAV2"].stop()
    offline = page.locator("#alerts li[data-about='UAV2']")
    # (offline at once, lost once the validators' leases run out: either says since when)
    expect(offline).to_have_text(re.compile(r"UAV2 is (offline|lost) since "), timeout=TIMEOUT_MS)
    expect(offline).to_contain_text("last status")
    expect(offline).to_contain_text("s ago")
    page.click("#fleet tr[data-robot='UAV2']")
    expect(page.locator("#robot-detail dd[data-fact='heard']")).to_contain_text("offline since")
    after = {r["name"]: r for r in json_of(org.get("/fleet"))}["UAV2"]
    assert after["online"] is False and after["since_ms"] > fleet["UAV2"]["since_ms"]
    assert errors == []


def test_the_page_at_a_hundred_robots_and_240_tasks(flooding: Cluster, browser: Any) -> None:
    """A chain of 100 robots (the paper's three, running, and 97 members known by their
    keys only, never online) and 240 tasks: the page shows every robot and task, filters
    them, sums up the offline ones in one alert and whom final waits for in a few names,
    follows a new block, and fits a phone's width; no script error."""
    org = flooding.client("org")
    chain_id = json_of(org.post("/chains", json={"name": "big", "strategy": "market"}))["chain_id"]
    others = [{"name": f"R{i:03d}", "key": actor(f"R{i:03d}").public_key} for i in range(97)]
    eventually(
        lambda: org.post(f"/chains/{chain_id}/share",
                         json={"members": [*CASE_STUDY_ROBOTS, *others]}).status_code == 200,
        timeout=60, interval=0.5, what="share",
    )  # fmt: skip
    roles = {"mapper": ["fly", "camera"], "collector": ["sail", "waterCollector"]}
    tasks = [
        {"id": f"k{i:03d}", "name": "survey", "type": "AT", "region": f"area{i % 12}",
         "role": "mapper" if i % 3 else "collector"}
        for i in range(240)
    ]  # fmt: skip
    regions = {f"area{i}": [i * 10, (i % 4) * 10] for i in range(12)}
    json_of(org.post(f"/chains/{chain_id}/mission",
                     json={"regions": regions, "roles": roles, "tasks": tasks}))  # fmt: skip
    page: Page = browser.new_page(viewport={"width": 1400, "height": 1100})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{flooding.daemons['org'].url}/?chain={chain_id}")
    expect(page.locator("#tasks > li[data-task]")).to_have_count(240, timeout=TIMEOUT_MS)
    expect(page.locator("#fleet-count")).to_have_text("100", timeout=TIMEOUT_MS)
    expect(page.locator("#fleet tbody tr")).to_have_count(100)
    page.fill("#fleet-filter", "R05")
    expect(page.locator("#fleet tbody tr")).to_have_count(10)
    expect(page.locator("#fleet-count")).to_have_text("10 of 100")
    page.fill("#fleet-filter", "")
    # The 97 never seen are offline, then lost: one line for them all, and one a reason
    # for the tasks left out.
    gone = page.locator("#alerts li[data-about='97 robots']")
    expect(gone).to_have_text(
        re.compile(r"^97 robots: R000, R001, R002, R003, R004 … \(92 more\) are (offline|lost)"),
        timeout=TIMEOUT_MS,
    )
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    expect(page.locator("#alerts li[data-about$=' tasks']").first).to_contain_text(" tasks: k")
    assert page.locator("#alerts li").count() <= 26
    # (whom final waits for is cut the same way; the chain is final here, so asked direct)
    waiting = page.evaluate("names(Array.from({ length: 97 }, (_, i) => `R${i}`))")
    assert waiting == "97 robots: R0, R1, R2, R3, R4 … (92 more)"

    # A new block shows up (the page keeps up with a chain this size).
    json_of(org.post(f"/chains/{chain_id}/tasks",
                     json={"tasks": [{"id": "k240", "type": "AT", "region": "area0",
                                      "role": "mapper"}]}))  # fmt: skip
    expect(page.locator("#tasks > li[data-task='k240']")).to_be_visible(timeout=TIMEOUT_MS)
    page.set_viewport_size({"width": 375, "height": 800})  # (reading the width lays it out)
    assert page.evaluate("document.documentElement.scrollWidth - window.innerWidth") <= 1
    assert errors == []


def test_the_map_draws_trails_and_zooms_and_pans_to_scale(flooding: Cluster, browser: Any) -> None:
    """A robot that moves (``PATCH /robot``) leaves a trail of the positions the page saw;
    zooming in scales everything by the same factor, grid and scale bar included (the bar
    stays as long as it says); dragging pans by as much as the pointer moved; "fit" puts
    it back."""
    chain_id = shared_chain(flooding)
    org = flooding.client("org")
    json_of(org.post(f"/chains/{chain_id}/transactions",
                     json=[{"term": t} for t in read_terms(EXAMPLES / "mission.terms")]))  # fmt: skip
    page: Page = browser.new_page(viewport={"width": 1280, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    page.goto(f"{flooding.daemons['org'].url}/?chain={chain_id}")
    expect(page.locator("#status")).to_have_text("final", timeout=TIMEOUT_MS)
    usv1 = flooding.client("USV1")
    for points, (x, y) in enumerate(((8.0, 2.0), (12.0, 6.0)), start=2):
        assert usv1.patch("/robot", json={"position": [x, y]}).status_code == 200
        eventually(
            lambda x=x, y=y: {r["name"]: r for r in json_of(org.get("/fleet"))}["USV1"]["position"]
            == [x, y], timeout=30, interval=0.2, what=f"USV1 at {x}, {y}",
        )  # fmt: skip
        page.wait_for_function(  # the page reads the fleet every 3 s: a point more
            "n => (document.querySelector(\"#map polyline.trail[data-robot='USV1']\")"
            "?.getAttribute('points') || '').split(' ').length >= n",
            arg=points,
            timeout=TIMEOUT_MS,
        )
    trail = page.locator("#map polyline.trail[data-robot='USV1']")
    expect(trail).to_be_visible(timeout=TIMEOUT_MS)
    assert len((trail.get_attribute("points") or "").split()) >= 3  # from (5, 0), then two

    def scale() -> float:
        return float(page.locator("#map").get_attribute("data-scale") or "0")

    def bar_is_true() -> None:
        bar = page.locator("#map line.scalebar")
        length = float(bar.get_attribute("data-length") or "0")
        drawn = float(bar.get_attribute("x2") or "0") - float(bar.get_attribute("x1") or "0")
        assert abs(drawn - length * scale()) < 1e-6

    fitted = scale()
    page.click("#zoom-in")
    assert abs(scale() - fitted * 1.5) < 1e-9
    bar_is_true()
    circle = page.locator("#map circle[data-robot='UAV2']")
    before = float(circle.get_attribute("cx") or "0")
    box = page.locator("#map").bounding_box()
    assert box is not None
    ctm = page.evaluate("document.querySelector('#map').getScreenCTM().a")
    page.mouse.move(box["x"] + 200, box["y"] + 150)
    page.mouse.down()
    page.mouse.move(box["x"] + 260, box["y"] + 150, steps=4)
    page.mouse.up()
    after = float(circle.get_attribute("cx") or "0")
    assert abs((after - before) * ctm - 60) < 1.5  # it moved with the pointer, 60 px
    page.click("#zoom-reset")
    assert abs(scale() - fitted) < 1e-9
    bar_is_true()
    assert errors == []
