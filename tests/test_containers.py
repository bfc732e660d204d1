"""The container topology of ``compose.yaml``, without a container engine: every service
runs in a network namespace of its own (veth to a bridge), reached by its service name,
with the very command and config the compose file gives it; the operator drives the case
study with the ``flotilla`` CLI from another namespace. And ``compose.yaml`` is checked
against the Compose file schema.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shlex
import shutil
import signal
import subprocess
import sys
import tomllib
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import jsonschema
import pytest
import yaml

from flotilla.cluster import eventually
from tests.netns import needs_root, run

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
COMPOSE = yaml.safe_load((ROOT / "compose.yaml").read_text())


def compose_schema() -> dict:
    wheels = sorted((ROOT / ".venv" / "cache").glob("docker_compose-*.whl"))
    if not wheels:
        pytest.fail("the Compose schema is missing: `make test` downloads it into .venv/cache")
    return json.loads(zipfile.ZipFile(wheels[-1]).read("compose/config/compose_spec.json"))


def test_compose_file_matches_the_compose_schema() -> None:
    validator = jsonschema.Draft201909Validator(compose_schema())
    assert [e.message for e in validator.iter_errors(COMPOSE)] == []
    broken = {
        **COMPOSE,
        "services": {**COMPOSE["services"], "org": {**COMPOSE["services"]["org"], "portz": []}},
    }
    assert any("portz" in e.message for e in validator.iter_errors(broken))  # the check can fail
    assert set(COMPOSE["services"]) == {"org", "USV1", "UAV1", "UAV2"}
    for name, service in COMPOSE["services"].items():
        if name != "org":
            assert "--zenoh-connect tcp/org:7447" in service["command"]  # by service name


def dockerfile(text: str) -> list[tuple[str, list[str]]]:
    """(INSTRUCTION, arguments) for each instruction (comments and continuations handled)."""
    joined = re.sub(r"\\\n", " ", "\n".join(
        line for line in text.splitlines() if not line.lstrip().startswith("#")
    ))  # fmt: skip
    return [
        (parts[0].upper(), shlex.split(parts[1]) if len(parts) > 1 else [])
        for line in joined.splitlines()
        if (parts := line.strip().split(None, 1))
    ]


def test_dockerfile_installs_what_the_commands_need() -> None:
    """The image is built from Python 3.11, copies every package pyproject.toml installs
    (and the examples the compose file's configs come from) before `pip install .`, has
    the console scripts the compose services run, and exposes the ports they publish."""
    steps = dockerfile((ROOT / "Dockerfile").read_text())
    assert steps[0][0] == "FROM" and steps[0][1][0].startswith("python:3.11")
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = {p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]}
    install = next(
        i for i, (op, args) in enumerate(steps) if op == "RUN" and args[:2] == ["pip", "install"]
    )
    assert steps[install][1][-1] == "."
    copied = {src.rstrip("/") for op, args in steps[:install] if op == "COPY" for src in args[:-1]}
    assert packages | {"pyproject.toml", "README.md", "examples"} <= copied, copied
    for path in copied:
        assert (ROOT / path).exists(), (
            f"the Dockerfile copies {path}, which is not in the repository"
        )
    scripts = set(project["project"]["scripts"])
    exposed = {port for op, args in steps if op == "EXPOSE" for port in args}
    for name, service in COMPOSE["services"].items():
        assert shlex.split(service["command"])[0] in scripts, name
        for mapping in service.get("ports", []):
            assert str(mapping).split(":")[-1] in exposed, (name, mapping)
    assert dockerfile("# c\nFROM a\nRUN pip \\\n  install .\n") == [
        ("FROM", ["a"]), ("RUN", ["pip", "install", "."])
    ]  # fmt: skip


@dataclass
class Topology:
    """A bridge in a hub namespace, one namespace per compose service, /etc/hosts by name."""

    tag: str = field(default_factory=lambda: secrets.token_hex(3))
    subnet: str = "10.213.{n}"
    made: list[str] = field(default_factory=list)
    hosts: dict[str, str] = field(default_factory=dict)

    def ns(self, service: str) -> str:
        return f"flt{self.tag}-{service}"

    def create(self, services: list[str]) -> None:
        n = int(self.tag, 16) % 200 + 20
        prefix = self.subnet.format(n=n)
        hub = self.ns("hub")
        run("ip", "netns", "add", hub)
        self.made.append(hub)
        run("ip", "-n", hub, "link", "add", "br0", "type", "bridge")
        run("ip", "-n", hub, "addr", "add", f"{prefix}.254/24", "dev", "br0")
        run("ip", "-n", hub, "link", "set", "br0", "up")
        run("ip", "-n", hub, "link", "set", "lo", "up")
        self.hosts = {s: f"{prefix}.{i + 10}" for i, s in enumerate(services)}
        self.hosts["operator"] = f"{prefix}.254"
        for i, service in enumerate(services):
            ns = self.ns(service)
            run("ip", "netns", "add", ns)
            self.made.append(ns)
            run("ip", "link", "add", f"v{self.tag}{i}", "netns", ns, "type", "veth",
                "peer", "name", f"h{self.tag}{i}", "netns", hub)  # fmt: skip
            run("ip", "-n", ns, "link", "set", f"v{self.tag}{i}", "name", "eth0")
            run("ip", "-n", ns, "addr", "add", f"{self.hosts[service]}/24", "dev", "eth0")
            run("ip", "-n", ns, "link", "set", "eth0", "up")
            run("ip", "-n", ns, "link", "set", "lo", "up")
            run("ip", "-n", hub, "link", "set", f"h{self.tag}{i}", "master", "br0", "up")
        lines = "127.0.0.1 localhost\n" + "".join(
            f"{ip} {name}\n" for name, ip in self.hosts.items()
        )
        for ns in self.made:
            Path(f"/etc/netns/{ns}").mkdir(parents=True, exist_ok=True)
            Path(f"/etc/netns/{ns}/hosts").write_text(lines)

    def destroy(self) -> None:
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30, check=False)
            shutil.rmtree(f"/etc/netns/{ns}", ignore_errors=True)


@pytest.fixture
def topology() -> Iterator[Topology]:
    topo = Topology()
    try:
        topo.create(list(COMPOSE["services"]))
        yield topo
    finally:
        topo.destroy()


@needs_root
def test_the_compose_topology_runs_the_case_study_across_namespaces(
    topology: Topology, tmp_path: Path
) -> None:
    token = secrets.token_urlsafe(16)
    env = {**os.environ, "FLOTILLA_API_TOKEN": token, "PATH": f"{BIN}:{os.environ['PATH']}"}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    logs = {}
    try:
        for service, spec in COMPOSE["services"].items():
            data_dir = tmp_path / service
            command = shlex.split(
                spec["command"].replace("--data-dir /data", f"--data-dir {data_dir}")
            )
            assert command[0] in ("orgd", "robotd")
            logs[service] = open(tmp_path / f"{service}.log", "wb")  # noqa: SIM115 (closed below)
            procs[service] = subprocess.Popen(
                ["ip", "netns", "exec", topology.ns(service), str(BIN / command[0]), *command[1:]],
                cwd=ROOT, env=env, stdout=logs[service], stderr=subprocess.STDOUT,
            )  # fmt: skip

        def operator(*args: str, url: str = "http://org:8000") -> subprocess.CompletedProcess[str]:
            return subprocess.run(
                ["ip", "netns", "exec", topology.ns("hub"), str(BIN / "flotilla"), *args, "--url", url],
                env=env, capture_output=True, text=True, timeout=90, check=False,
            )  # fmt: skip

        # the daemons start; the operator polls the API by service name
        eventually(
            lambda: operator("chains").returncode == 0, timeout=60, interval=0.2, what="orgd's API"
        )
        # each robot is enrolled: a one-time code from orgd, handed to the robot
        for robot in ("USV1", "UAV1", "UAV2"):
            eventually(lambda r=robot: operator("chains", url=f"http://{r}:8000").returncode == 0,
                       timeout=60, interval=0.2, what=f"{robot}'s API")  # fmt: skip
            code = operator("enrol", "code", robot)
            assert code.returncode == 0, code.stderr
            joined = operator(
                "enrol", "join", "org", code.stdout.strip(), url=f"http://{robot}:8000"
            )
            assert joined.returncode == 0, joined.stderr
        created = operator("chains", "create", "bcTaskAlloc1", "--strategy", "market")
        assert created.returncode == 0, created.stderr + (tmp_path / "org.log").read_text()
        shared = operator("chains", "share", "bcTaskAlloc1", "USV1", "UAV1", "UAV2", "--wait", "60")
        assert shared.returncode == 0, shared.stderr
        assert (
            operator(
                "mission", "post", "bcTaskAlloc1", "examples/flooding/mission.terms"
            ).returncode
            == 0
        )
        for service in ("org", "USV1", "UAV1", "UAV2"):
            watched = operator("watch", "bcTaskAlloc1", "--until-final", "--timeout", "60",
                               url=f"http://{service}:8000")  # fmt: skip
            assert watched.returncode == 0, watched.stderr
            table = watched.stdout.strip().split("\n\n")[-1]
            for leaf, robot in {"t1": "USV1", "t2": "UAV1", "t3": "UAV2"}.items():
                assert any(
                    line.split()[0] == leaf and line.split()[-1] == robot
                    for line in table.splitlines()[3:]
                )
        for service in procs:
            assert procs[service].poll() is None, f"{service} died"
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs.values():
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        for log in logs.values():
            log.close()
