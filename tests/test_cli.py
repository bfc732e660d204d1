"""The ``flotilla`` command line against real daemons: commands, errors and exit codes."""

from __future__ import annotations

import os
import secrets
import subprocess
import sys
from pathlib import Path
from typing import Any

from cryptography import x509

from flotilla.cluster import (
    CASE_STUDY_ROBOTS,
    EXAMPLES,
    Cluster,
    _script,
    eventually,
    free_port,
    json_of,
)
from flotilla.demo import PAPER_ALLOCATION

FLOTILLA = [str(Path(sys.executable).parent / "flotilla")]


def cli(
    *args: str, url: str | None = None, token: str | None = None, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k not in ("FLOTILLA_URL", "FLOTILLA_API_TOKEN")}
    if url:
        env["FLOTILLA_URL"] = url
    if token:
        env["FLOTILLA_API_TOKEN"] = token
    return subprocess.run(
        [*FLOTILLA, *args], capture_output=True, text=True, env=env, timeout=timeout, check=False
    )


def test_the_case_study_from_the_command_line(flooding: Cluster) -> None:
    url, token = flooding.daemons["org"].url, flooding.token
    created = cli("chains", "create", "bcTaskAlloc1", "--strategy", "market", url=url, token=token)
    assert created.returncode == 0, created.stderr
    chain_id = created.stdout.strip()
    shared = cli(
        "chains", "share", "bcTaskAlloc1", *CASE_STUDY_ROBOTS, "--wait", "30", url=url, token=token
    )
    assert shared.returncode == 0, shared.stderr
    posted = cli(
        "mission", "post", "bcTaskAlloc1", str(EXAMPLES / "mission.terms"), url=url, token=token
    )
    assert posted.returncode == 0, posted.stderr
    assert "posted 7 transactions" in posted.stdout
    watched = cli(
        "watch", chain_id, "--until-final", "--timeout", "60", url=flooding.daemons["UAV1"].url
    )
    assert watched.returncode == 0, watched.stderr
    last = watched.stdout.strip().split("\n\n")[-1]
    assert "final at height" in last
    for leaf, robot in PAPER_ALLOCATION.items():
        assert any(
            line.split()[0] == leaf and line.split()[-1] == robot for line in last.splitlines()[3:]
        )
    head = last.splitlines()[1].split()  # the lifecycle: stage (since when) and wait
    assert head[head.index("status") + 1 : head.index("holder")] == ["stage", "waited"], last
    assert all(" assigned since " in line for line in last.splitlines()[3:]), last
    listed = cli("chains", url=url)
    assert chain_id in listed.stdout
    assert "bcTaskAlloc1" in listed.stdout
    note = cli(
        "tx", "bcTaskAlloc1", "--payload", '{"kind": "note", "data": "hi"}', url=url, token=token
    )
    assert note.returncode == 0
    assert len(note.stdout.strip()) == 64

    # The organisation cancels t3: UAV2 lets go of it on every peer, and the chain is
    # final again without it; twice, or a part of a task, is refused with the reason.
    cancelled = cli("mission", "cancel", "bcTaskAlloc1", "t3", url=url, token=token)
    assert cancelled.returncode == 0, cancelled.stderr
    assert cancelled.stdout.startswith(f"cancelling t3 on {chain_id}: ")
    for name in ("org", *CASE_STUDY_ROBOTS):
        client = flooding.client(name)

        def without_t3(client: Any = client) -> bool:
            allocation = json_of(client.get(f"/chains/{chain_id}/allocation"))
            return allocation["status"] == "final" and "t3" not in allocation["assignments"]

        eventually(without_t3, timeout=30, interval=0.2, what=f"t3 let go on {name}")
    again = cli("mission", "cancel", "bcTaskAlloc1", "t3", url=url, token=token)
    assert again.returncode == 1 and "task t3 is cancelled already" in again.stderr
    robot = cli("mission", "cancel", "bcTaskAlloc1", "t2", url=flooding.daemons["UAV1"].url,
                token=token)  # fmt: skip
    assert robot.returncode == 1 and "404" in robot.stderr  # a robot's daemon posts no tasks

    # Pause UAV1: it lets go of t2 on every peer (UAV2, free since t3 went, takes it);
    # resumed, it bids again.
    paused = cli("chains", "pause", "bcTaskAlloc1", "UAV1", url=url, token=token)
    assert paused.returncode == 0 and paused.stdout.startswith("pausing UAV1 on "), paused.stderr

    def holder_of_t2(client: Any) -> str | None:
        allocation = json_of(client.get(f"/chains/{chain_id}/allocation"))
        if allocation["status"] != "final":
            return "?"
        return allocation["assignments"].get("t2")

    for name in ("org", *CASE_STUDY_ROBOTS):
        client = flooding.client(name)
        eventually(lambda c=client: holder_of_t2(c) == "UAV2", timeout=30, interval=0.2,
                   what=f"t2 let go on {name}")  # fmt: skip
    twice = cli("chains", "pause", "bcTaskAlloc1", "UAV1", url=url, token=token)
    assert twice.returncode == 1 and "UAV1 is paused already" in twice.stderr
    resumed = cli("chains", "resume", "bcTaskAlloc1", "UAV1", url=url, token=token)
    assert resumed.returncode == 0, resumed.stderr

    def resumed_on_every_peer() -> bool:
        return all(
            json_of(flooding.client(n).get(f"/chains/{chain_id}"))["paused"] == []
            for n in ("org", *CASE_STUDY_ROBOTS)
        )

    eventually(resumed_on_every_peer, timeout=30, interval=0.2, what="UAV1 resumed")


def test_errors_are_clear_and_exit_codes_distinct(flooding: Cluster, tmp_path: Path) -> None:
    url = flooding.daemons["org"].url
    no_token = cli("chains", "create", "x", url=url)
    assert no_token.returncode == 1
    assert "401" in no_token.stderr
    assert "FLOTILLA_API_TOKEN" in no_token.stderr
    bad_term = cli("tx", "nope", "bid(t1 5)", url=url, token=flooding.token)
    assert bad_term.returncode == 1
    assert "no chain 'nope'" in bad_term.stderr
    unreachable = cli("chains", url=f"http://127.0.0.1:{free_port()}")
    assert unreachable.returncode == 3
    assert "cannot reach" in unreachable.stderr
    usage = cli("chains", "share", "onlyone", url=url)
    assert usage.returncode == 2
    assert "flotilla chains: chains share CHAIN ROBOT [ROBOT...]" in usage.stderr
    created = cli("chains", "create", "c0", url=url, token=flooding.token).stdout.strip()
    ghost = cli("chains", "share", created, "ghost", "--wait", "1", url=url, token=flooding.token)
    assert ghost.returncode == 1
    assert (
        "robot ghost is not enrolled with org: enrol it (flotilla enrol code ghost)" in ghost.stderr
    )
    missing = cli("mission", "post", "x", "/nonexistent.json", url=url, token=flooding.token)
    assert missing.returncode == 2
    assert "flotilla mission: /nonexistent.json not found" in missing.stderr
    again = cli("--url", url, f"--token={flooding.token}", "chains", "create", "c0")  # before it
    assert again.returncode == 1
    assert f"409: name taken: this organisation's chain {created} is named c0" in again.stderr
    terms = tmp_path / "bad.terms"
    terms.write_text("# a mission\nrole(m, [fly])\n\nregion(r, [0, 0])\ntask(t1, x, r m)\n")
    bad_file = cli("mission", "post", created, str(terms), url=url, token=flooding.token)
    assert bad_file.returncode == 2
    assert f"{terms}:5: " in bad_file.stderr and "position" in bad_file.stderr
    created = cli("chains", "create", "c1", url=url, token=flooding.token)
    syntax = cli("tx", created.stdout.strip(), "bid(t1 5)", url=url, token=flooding.token)
    assert syntax.returncode == 1
    assert "position" in syntax.stderr


def test_help_lists_every_command() -> None:
    out = cli("--help").stdout
    for command in (
        "demo",
        "chains",
        "tx",
        "mission",
        "watch",
        "simulate",
        "optimum",
        "bench",
        "keys",
        "certs",
    ):
        assert command in out
    chains = cli("chains", "--help").stdout
    assert "env FLOTILLA_URL; default http://127.0.0.1:8000" in " ".join(chains.split())
    assert "(default: 15.0)" in chains  # --wait
    for daemon in ("orgd", "robotd"):
        text = " ".join(
            subprocess.run(
                [str(Path(sys.executable).parent / daemon), "--help"],
                capture_output=True, text=True, timeout=60, check=True,
            ).stdout.split()
        )  # fmt: skip
        assert "[env FLOTILLA_API_RATE; default 100.0]" in text
        assert "[env FLOTILLA_ZENOH_MODE; default peer]" in text
    assert "[env FLOTILLA_MAX_TASKS; default 1]" in text  # robotd's own
    nonsense = cli("nonsense")
    assert nonsense.returncode == 2
    assert "invalid choice: 'nonsense'" in nonsense.stderr


def test_keys(tmp_path: Path) -> None:
    none = cli("keys", "show", str(tmp_path))
    assert none.returncode == 1
    assert f"flotilla keys: no key in {tmp_path} (flotilla keys generate {tmp_path})" in none.stderr
    made = cli("keys", "generate", str(tmp_path))
    assert made.returncode == 0
    assert cli("keys", "show", str(tmp_path)).stdout == made.stdout
    assert oct((tmp_path / "node.key").stat().st_mode & 0o777) == "0o600"


def test_certs_make_a_verifiable_chain(tmp_path: Path) -> None:
    out = tmp_path / "certs"
    assert cli("certs", "--out", str(out), "org", "USV1", "--host", "10.1.2.3").returncode == 0
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    cert = x509.load_pem_x509_certificate((out / "USV1.pem").read_bytes())
    cert.verify_directly_issued_by(ca)
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "USV1" in names.get_values_for_type(x509.DNSName)
    assert oct((out / "USV1.key").stat().st_mode & 0o777) == "0o600"


def test_daemons_talk_over_zenoh_tls_and_refuse_any_other_link(tmp_path: Path) -> None:
    certs = tmp_path / "certs"
    assert cli("certs", "--out", str(certs), "org", "USV1").returncode == 0
    configs = {}
    for name in ("org", "USV1"):
        text = (
            (EXAMPLES / f"{name}.toml")
            .read_text()
            .replace("[zenoh]", "[zenoh]\nrequire_tls = true")
        )
        tls = (
            f'[zenoh.tls]\nroot_ca_certificate = "{certs / "ca.pem"}"\n'
            f'listen_certificate = "{certs / f"{name}.pem"}"\nlisten_private_key = "{certs / f"{name}.key"}"\n'
        )
        configs[name] = tmp_path / f"{name}.toml"
        configs[name].write_text(text + "\n" + tls)
    cluster = Cluster(tmp_path / "run", secrets.token_urlsafe(8))
    cluster.add("org", "orgd", configs["org"], scheme="tls")
    cluster.add("USV1", "robotd", configs["USV1"], connect_to="org", scheme="tls")
    with cluster.running():
        url, token = cluster.daemons["org"].url, cluster.token
        chain_id = cli("chains", "create", "secure", url=url, token=token).stdout.strip()
        shared = cli("chains", "share", chain_id, "USV1", "--wait", "30", url=url, token=token)
        assert shared.returncode == 0, shared.stderr
        usv1 = cluster.daemons["USV1"].url
        eventually(
            lambda: '"member": true' in cli("chains", "show", chain_id, url=usv1).stdout,
            timeout=60, interval=0.2, what="USV1 to join over TLS",
        )  # fmt: skip
    assert "tls/localhost" in " ".join(cluster.daemons["USV1"].command())
    # with require_tls, a plain endpoint is a configuration error: nothing starts
    plain = subprocess.run(
        [*_script("orgd"), "--config", str(configs["org"]), "--data-dir", str(tmp_path / "p"),
         "--zenoh-listen", "tcp/127.0.0.1:7999"],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    assert plain.returncode == 2
    assert "require_tls: endpoint 'tcp/127.0.0.1:7999' is not tls/host:port" in plain.stderr


def test_chains_create_with_robots_among_the_validators(flooding: Cluster) -> None:
    import json

    url, token = flooding.daemons["org"].url, flooding.token
    created = cli(
        "chains", "create", "shared", "--validators", "org,UAV1,UAV2", "--wait", "30",
        url=url, token=token,
    )  # fmt: skip
    assert created.returncode == 0, created.stderr
    shown = cli("chains", "show", created.stdout.strip(), url=url)
    assert shown.returncode == 0, shown.stderr
    detail = json.loads(shown.stdout)
    assert detail["validators"] == ["org", "UAV1", "UAV2"]
    assert {m["name"] for m in detail["members"]} == {"org", "UAV1", "UAV2"}
    missing = cli(
        "chains", "create", "x", "--validators", "org,ghost", "--wait", "0", url=url, token=token
    )
    assert missing.returncode == 1
    assert "robot ghost is not enrolled with org" in missing.stderr


def test_a_daemon_on_a_port_taken_says_so_in_one_line_and_starts_nothing(tmp_path: Path) -> None:
    """The API's port taken: refused before anything starts (no "up" line, no Zenoh
    session, so no robot that never started shows in anyone's fleet); Zenoh's: its
    reason in one line, no traceback. Both exit 2."""
    import socket

    holder = socket.socket()
    holder.bind(("127.0.0.1", 0))
    holder.listen()
    taken = holder.getsockname()[1]
    try:
        for flag, value in (
            ("--api", f"127.0.0.1:{taken}"),
            ("--zenoh-listen", f"tcp/127.0.0.1:{taken}"),
        ):
            args = {"--api": f"127.0.0.1:{free_port()}",
                    "--zenoh-listen": f"tcp/127.0.0.1:{free_port()}", flag: value}  # fmt: skip
            run = subprocess.run(
                [*_script("robotd"), "--name", "USV9", "--data-dir", str(tmp_path / flag[2:]),
                 *(x for kv in args.items() for x in kv)],
                capture_output=True, text=True, timeout=60, check=False,
            )  # fmt: skip
            assert run.returncode == 2, run.stderr
            assert "Traceback" not in run.stderr
            assert " up, api " not in run.stderr
            last = run.stderr.strip().splitlines()[-1]
            if flag == "--api":
                assert last.startswith(f"robotd: the API address 127.0.0.1:{taken} cannot be used")
                assert "choose another --api" in last
            else:
                assert last.startswith("robotd: Zenoh could not open: ")
                assert "Address already in use" in last and "--zenoh-listen" in last
                assert ".rs:" not in last  # Zenoh's source locations left out
    finally:
        holder.close()


def test_the_example_mission_is_the_same_in_json_toml_and_terms() -> None:
    """The README's quick start posts any of the three files of examples/flooding: they
    are one mission (the TOML and JSON alike; the terms make the same payloads)."""
    from chain.mission import mission_payloads
    from chain.terms import parse_term
    from flotilla.client import load_mission

    as_json = load_mission(EXAMPLES / "mission.json")
    assert load_mission(EXAMPLES / "mission.toml") == as_json
    terms = [parse_term(t) for t in load_mission(EXAMPLES / "mission.terms")["terms"]]
    posted = mission_payloads(as_json)
    strip = [{k: v for k, v in p.items() if k != "task"} for p in posted]
    assert [p["kind"] for p in terms] == [p["kind"] for p in posted]
    assert [{k: v for k, v in p.items() if k != "task"} for p in terms] == strip
    ids = [p["task"]["id"] for p in posted if p["kind"] == "task"]
    assert ids == [p["task"]["id"] for p in terms if p["kind"] == "task"] == ["t1", "t2", "t3"]
