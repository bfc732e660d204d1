"""Start and stop real daemon processes on loopback (for ``flotilla demo`` and the tests).

Each daemon runs its own console script (``orgd``, ``robotd``) with its example config and
flags that move it to free ports and a fresh data directory. Robots connect to the
organisation's Zenoh endpoint and listen on their own, so gossip completes the mesh; or,
in Zenoh ``client`` mode, connect to routers and listen on none.
Processes are stopped by pid: SIGTERM, then SIGKILL after a deadline.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, TypeVar

import httpx

from chain.keys import load_or_create_signer
from chain.store import SqliteStore

T = TypeVar("T")


_HANDED_OUT: set[int] = set()


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_port() -> int:
    """A port free to listen on, below the kernel's ephemeral range: outgoing connections
    (Zenoh's among them) take ephemeral ports, and one could grab a port picked from there
    before its daemon binds it."""
    low = min(_ephemeral_low(), 65535)
    rng = random.Random()
    for _ in range(1000):
        port = rng.randrange(10_000, max(low, 10_001))
        if port in _HANDED_OUT:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _HANDED_OUT.add(port)
        return port
    raise RuntimeError("no free port below the ephemeral range")


def eventually(
    probe: Callable[[], T | None], *, timeout: float, interval: float = 0.05, what: str = ""
) -> T:
    """Call ``probe`` until it returns something truthy, or raise TimeoutError."""
    deadline = time.monotonic() + timeout
    last_error: Exception | None = None
    while time.monotonic() < deadline:
        try:
            value = probe()
        except (httpx.HTTPError, OSError) as exc:
            last_error = exc
            value = None
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout}s waiting for {what or probe}: {last_error}")


def _script(name: str) -> list[str]:
    candidate = Path(sys.executable).parent / name
    if candidate.exists():
        return [str(candidate)]
    module = {"orgd": "orgd.cli", "robotd": "robotd.cli"}[name]
    return [sys.executable, "-m", module]


@dataclass
class Daemon:
    name: str
    kind: str  # "orgd" or "robotd"
    config: Path
    data_dir: Path
    api_port: int = field(default_factory=free_port)
    zenoh_port: int = field(default_factory=free_port)
    connect: list[str] = field(default_factory=list)
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    extra_args: list[str] = field(default_factory=list)
    scheme: str = "tcp"  # "tls" for Zenoh over TLS (then the host is localhost)
    mode: str = "peer"  # zenoh.mode: "peer", "router" or "client" (which listens on none)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.api_port}"

    @property
    def endpoint(self) -> str:
        host = "localhost" if self.scheme == "tls" else "127.0.0.1"
        return f"{self.scheme}/{host}:{self.zenoh_port}"

    def command(self) -> list[str]:
        cmd = [
            *_script(self.kind),
            "--config", str(self.config),
            "--data-dir", str(self.data_dir),
            "--api", f"127.0.0.1:{self.api_port}",
        ]  # fmt: skip
        if self.mode != "client":
            cmd += ["--zenoh-listen", self.endpoint]
        if self.mode != "peer":
            cmd += ["--zenoh-mode", self.mode]
        for endpoint in self.connect:
            cmd += ["--zenoh-connect", endpoint]
        return cmd + self.extra_args

    def start(self, env: dict[str, str]) -> None:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.log = open(self.data_dir / "daemon.log", "ab")  # noqa: SIM115 (closed in stop)
        self.proc = subprocess.Popen(
            self.command(), stdout=self.log, stderr=subprocess.STDOUT, env=env
        )

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self.proc = None
        if self.log is not None:
            self.log.close()
            self.log = None

    def kill(self) -> None:
        """kill -9: a crash, with no chance to clean up."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(10)
        self.stop()

    def logs(self) -> str:
        path = self.data_dir / "daemon.log"
        return path.read_text(errors="replace") if path.exists() else ""


class Cluster:
    """A set of daemons sharing one API token."""

    def __init__(self, base: Path, token: str) -> None:
        self.base = base
        self.token = token
        self.daemons: dict[str, Daemon] = {}
        self._clients: list[httpx.Client] = []

    def add(
        self,
        name: str,
        kind: str,
        config: Path,
        connect_to: str | Sequence[str] | None = None,
        scheme: str = "tcp",
        mode: str = "peer",
    ) -> Daemon:
        """A daemon linked to the ones named in ``connect_to`` (a name or several)."""
        targets = [connect_to] if isinstance(connect_to, str) else list(connect_to or [])
        connect = [self.daemons[target].endpoint for target in targets]
        daemon = Daemon(
            name, kind, config, self.base / name, connect=connect, scheme=scheme, mode=mode
        )
        self.daemons[name] = daemon
        return daemon

    def env(self) -> dict[str, str]:
        """The daemons' environment: the shared token, and for the robots the keys of the
        cluster's organisations (enrolment by configuration: each organisation's key is
        made here, before its daemon first starts)."""
        env = dict(os.environ)
        env["FLOTILLA_API_TOKEN"] = self.token
        env["FLOTILLA_ORGANISATIONS"] = ",".join(self.org_keys())
        return env

    def org_keys(self) -> list[str]:
        keys = []
        for daemon in self.daemons.values():
            if daemon.kind == "orgd":
                daemon.data_dir.mkdir(parents=True, exist_ok=True)
                keys.append(load_or_create_signer(daemon.name, daemon.data_dir).public_key)
        return keys

    def start(self, *names: str, timeout: float = 30.0) -> None:
        for name in names or list(self.daemons):
            self.daemons[name].start(self.env())
        for name in names or list(self.daemons):
            self.wait_healthy(name, timeout)
        self.pin(*names)

    def pin(self, *names: str) -> None:
        """Enrol the cluster's robots (``names``, default all) with its running
        organisations by their keys (``flotilla enrol pin``, as an operator who read them
        with ``flotilla keys show`` would)."""
        keys = {
            name: json_of(httpx.get(f"{self.daemons[name].url}/health", timeout=5))["public_key"]
            for name in names or list(self.daemons)
            if self.daemons[name].kind == "robotd"
        }
        for org in self.daemons.values():
            if org.kind != "orgd" or not org.alive():
                continue
            for robot, key in keys.items():
                json_of(httpx.post(f"{org.url}/enrolments", timeout=5,
                                   json={"robot": robot, "key": key},
                                   headers={"Authorization": f"Bearer {self.token}"}))  # fmt: skip

    def wait_healthy(self, name: str, timeout: float = 30.0) -> None:
        daemon = self.daemons[name]

        def probe() -> bool:
            if not daemon.alive():
                raise RuntimeError(f"{name} exited:\n{daemon.logs()[-3000:]}")
            return httpx.get(f"{daemon.url}/health", timeout=2).status_code == 200

        eventually(probe, timeout=timeout, what=f"{name} to be healthy")

    def chain_keys(self, name: str, chain_id: str) -> dict[int, bytes]:
        """The chain keys on ``name``'s disk, as whoever captured it reads them (those
        drawn or received by invitation; the later ones are in the chain, sealed to it)."""
        store = SqliteStore(self.daemons[name].data_dir / "chains.sqlite3")
        try:
            raw = json.loads(store.get(f"chainkeys:{chain_id}") or "{}")
        finally:
            store.close()
        return {int(epoch): bytes.fromhex(key) for epoch, key in raw.items()}

    def client(self, name: str) -> httpx.Client:
        """An authenticated client for one daemon (closed by ``stop``)."""
        client = httpx.Client(
            base_url=self.daemons[name].url,
            headers={"Authorization": f"Bearer {self.token}"},
            timeout=10,
        )
        self._clients.append(client)
        return client

    def stop(self) -> None:
        for client in self._clients:
            client.close()
        self._clients.clear()
        for daemon in reversed(list(self.daemons.values())):
            daemon.stop()

    @contextlib.contextmanager
    def running(self, *names: str, timeout: float = 30.0) -> Iterator[Cluster]:
        try:
            self.start(*names, timeout=timeout)
            yield self
        finally:
            self.stop()


EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "flooding"
CASE_STUDY_ROBOTS = ("USV1", "UAV1", "UAV2")


def flooding_cluster(base: Path, token: str, examples: Path = EXAMPLES) -> Cluster:
    """The paper's case study: orgd and USV1, UAV1, UAV2, each robot connected to org."""
    cluster = Cluster(base, token)
    cluster.add("org", "orgd", examples / "org.toml")
    for robot in CASE_STUDY_ROBOTS:
        cluster.add(robot, "robotd", examples / f"{robot}.toml", connect_to="org")
    return cluster


def numbered_terms(path: Path) -> list[tuple[int, str]]:
    """The terms of a ``.terms`` file with their line numbers (blank lines and ``#``
    comments left out)."""
    lines = enumerate((line.strip() for line in path.read_text().splitlines()), start=1)
    return [(n, line) for n, line in lines if line and not line.startswith("#")]


def read_terms(path: Path) -> list[str]:
    return [term for _, term in numbered_terms(path)]


def json_of(response: httpx.Response) -> Any:
    if response.status_code >= 400:
        raise RuntimeError(
            f"{response.request.method} {response.request.url}: "
            f"{response.status_code} {response.text}"
        )
    return response.json()
