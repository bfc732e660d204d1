"""What a changing call must pass before the API works for it, on a real orgd process:
the token before the body, a body limit while it streams, a rate limit per client, a
token never in the process list, and the data directory private to its owner."""

from __future__ import annotations

import contextlib
import os
import secrets
import socket
import stat
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from flotilla.cluster import EXAMPLES, Cluster, Daemon, eventually
from flotilla.guard import RateLimiter

LIMIT = 64 * 1024


@pytest.fixture(scope="module")
def org(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Cluster, Daemon]]:
    cluster = Cluster(tmp_path_factory.mktemp("guard"), secrets.token_urlsafe(16))
    daemon = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    daemon.extra_args = ["--api-body-limit", str(LIMIT), "--api-rate", "0"]
    with cluster.running():
        yield cluster, daemon


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"no VmRSS for {pid}")


def raw_request(daemon: Daemon, head: bytes, body: bytes = b"", timeout: float = 10) -> bytes:
    """Send ``head`` (and ``body``), then read what the daemon answers until it closes. A
    daemon that answers and hangs up before the body is all sent resets the connection:
    the answer may then be lost (``b""``)."""
    out = b""
    with socket.create_connection(("127.0.0.1", daemon.api_port), timeout=timeout) as sock:
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            sock.sendall(head + body)
        deadline = time.monotonic() + timeout
        while b"\r\n\r\n" not in out or not out.rstrip().endswith(b"}"):
            if time.monotonic() > deadline:
                break
            try:
                chunk = sock.recv(65536)
            except ConnectionResetError:
                break
            if not chunk:
                break
            out += chunk
    return out


def head(path: str, length: int | None, auth: bytes | None = None) -> bytes:
    lines = [f"POST {path} HTTP/1.1".encode(), b"Host: org", b"Content-Type: application/json"]
    if length is None:
        lines.append(b"Transfer-Encoding: chunked")
    else:
        lines.append(f"Content-Length: {length}".encode())
    if auth is not None:
        lines.append(b"Authorization: " + auth)
    return b"\r\n".join(lines) + b"\r\n\r\n"


def status_of(response: bytes) -> int:
    return int(response.split(b" ", 2)[1])


def test_the_token_is_checked_before_a_byte_of_the_body_is_read(
    org: tuple[Cluster, Daemon],
) -> None:
    """53 MB declared, none sent: the answer is a 401 at once (it waited for nothing), and the
    daemon's memory stays where it was."""
    cluster, daemon = org
    assert daemon.proc is not None
    before = rss_mb(daemon.proc.pid)
    response = raw_request(daemon, head("/chains", 53_000_000))
    assert status_of(response) == 401, response
    assert b"missing or wrong bearer token" in response
    # with the body sent as well, still refused, and nothing was held
    blob = b'{"name": "' + b"x" * 20_000_000 + b'"}'
    response = raw_request(daemon, head("/chains", len(blob)), blob)
    assert response == b"" or status_of(response) == 401, response[:200]
    assert rss_mb(daemon.proc.pid) - before < 30
    health = cluster.client("org").get("/health").json()
    assert health["metrics"]["api-unauthorized"] >= 2


@pytest.mark.parametrize(
    "auth",
    [b"Bearer \xc3\xa9t\xc3\xa9", b"Bearer \xff\xfe", b"Basic abc", b"Bearer", b"bearer  "],
    ids=["utf-8", "not text", "basic", "no token", "blank"],
)
def test_a_malformed_token_is_a_401(org: tuple[Cluster, Daemon], auth: bytes) -> None:
    _, daemon = org
    response = raw_request(daemon, head("/chains", 2, auth), b"{}")
    assert status_of(response) == 401, response
    assert b"missing or wrong bearer token" in response


def test_a_body_over_the_limit_is_a_413_declared_or_streamed(org: tuple[Cluster, Daemon]) -> None:
    cluster, daemon = org
    auth = f"Bearer {cluster.token}".encode()
    declared = raw_request(daemon, head("/chains", LIMIT + 1, auth))
    assert status_of(declared) == 413, declared
    assert f"request body over the limit of {LIMIT} bytes".encode() in declared
    # chunked, no length: refused once the limit is passed, before the rest arrives
    chunk = b"x" * 16_384
    chunks = b"".join(b"%x\r\n%s\r\n" % (len(chunk), chunk) for _ in range(LIMIT // 16_384 + 2))
    streamed = raw_request(daemon, head("/chains", None, auth), chunks)
    assert streamed == b"" or status_of(streamed) == 413, streamed[:200]
    streamed = raw_request(daemon, head("/chains", None, auth), chunks[: LIMIT + 100])
    assert status_of(streamed) == 413, streamed[:200]
    # within the limit, the same call goes through
    client = cluster.client("org")
    ok = client.post("/chains", json={"name": "n" * 10, "validators": None})
    assert ok.status_code == 201, ok.text
    assert client.get("/health").json()["metrics"]["api-too-large"] >= 2
    assert daemon.alive()


def test_reads_need_no_token_and_are_not_guarded(org: tuple[Cluster, Daemon]) -> None:
    _, daemon = org
    assert httpx.get(f"{daemon.url}/chains", timeout=5).status_code == 200


def test_changing_calls_are_rate_limited_per_client(tmp_path: Path) -> None:
    cluster = Cluster(tmp_path, secrets.token_urlsafe(16))
    daemon = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    daemon.extra_args = ["--api-rate", "0.5", "--api-burst", "3"]
    with cluster.running():
        client = cluster.client("org")
        codes = [client.post("/chains", json={"name": f"c{i}"}).status_code for i in range(5)]
        assert codes[:3] == [201, 201, 201] and codes[3:] == [429, 429], codes
        refused = client.post("/chains", json={"name": "c9"})
        assert refused.json()["detail"].startswith("too many requests from 127.0.0.1; retry in")
        assert 1 <= int(refused.headers["retry-after"]) <= 2
        # wrong tokens have a bucket of their own: no guessing at full speed, and a
        # stranger's flood from the same address takes nothing from the operator's
        guesses = [httpx.post(f"{daemon.url}/chains", json={"name": "x"}, timeout=5)
                   for _ in range(5)]  # fmt: skip
        assert [g.status_code for g in guesses] == [401, 401, 401, 429, 429]
        assert (
            guesses[3]
            .json()["detail"]
            .startswith("too many requests with a wrong token from 127.0.0.1; retry in")
        )
        # reads are never limited
        assert all(client.get("/chains").status_code == 200 for _ in range(10))
        assert client.get("/health").json()["metrics"]["api-rate-limited"] == 5


def test_the_rate_limiter_refills_at_its_rate() -> None:
    now = [0.0]
    limiter = RateLimiter(rate=2.0, burst=2, clock=lambda: now[0])
    assert [limiter.take("a"), limiter.take("a")] == [0, 0]
    assert limiter.take("a") == pytest.approx(0.5)
    assert limiter.take("b") == 0  # each client its own bucket
    now[0] = 0.5  # one token back (the refused call took none)
    assert limiter.take("a") == 0 and limiter.take("a") == pytest.approx(0.5)
    now[0] = 100.0  # never more than the burst
    assert [limiter.take("a") for _ in range(3)][2] == pytest.approx(0.5)


def test_the_token_file_keeps_the_token_out_of_the_process_list(tmp_path: Path) -> None:
    token = secrets.token_urlsafe(24)
    token_file = tmp_path / "token"
    token_file.write_text(token + "\n")
    cluster = Cluster(tmp_path / "run", "unused")
    daemon = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    daemon.extra_args = ["--api-token-file", str(token_file)]
    env = {k: v for k, v in os.environ.items() if k != "FLOTILLA_API_TOKEN"}
    daemon.start(env)
    try:
        cluster.wait_healthy("org")
        assert daemon.proc is not None
        cmdline = Path(f"/proc/{daemon.proc.pid}/cmdline").read_bytes()
        assert token.encode() not in cmdline
        auth = {"Authorization": f"Bearer {token}"}
        r = httpx.post(f"{daemon.url}/chains", json={"name": "c"}, headers=auth, timeout=5)
        assert r.status_code == 201, r.text
        # everything the daemon keeps is its owner's alone
        assert stat.S_IMODE(daemon.data_dir.stat().st_mode) == 0o700
        for name in ("node.key", "chains.sqlite3"):
            assert stat.S_IMODE((daemon.data_dir / name).stat().st_mode) == 0o600, name
    finally:
        daemon.stop()


def test_an_empty_or_missing_token_file_stops_the_daemon_with_the_reason(tmp_path: Path) -> None:
    cluster = Cluster(tmp_path, "unused")
    daemon = cluster.add("org", "orgd", EXAMPLES / "org.toml")
    (tmp_path / "empty").write_text("\n")
    env = {k: v for k, v in os.environ.items() if k != "FLOTILLA_API_TOKEN"}
    for path, reason in [
        (tmp_path / "empty", "is empty"),
        (tmp_path / "absent", "No such file or directory"),
    ]:
        daemon.extra_args = ["--api-token-file", str(path)]
        daemon.start(env)
        try:
            assert daemon.proc is not None
            assert daemon.proc.wait(30) == 2
        finally:
            daemon.stop()
        assert f"api_token_file {path}" in daemon.logs() and reason in daemon.logs()


def test_orgd_loads_the_solver_at_start_not_at_its_first_quote(
    org: tuple[Cluster, Daemon],
) -> None:
    """The organisation quotes every bundles market its blocks move (HiGHS); it imports
    the solver in the background at start, so the first quote of a mission does not."""
    _, daemon = org
    assert daemon.proc is not None
    pid = daemon.proc.pid

    def loaded() -> bool:
        return "highspy" in Path(f"/proc/{pid}/maps").read_text()

    eventually(loaded, timeout=30, interval=0.2, what="orgd to map HiGHS's library")
