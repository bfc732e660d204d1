"""Test hosts in network namespaces (no container engine here): one namespace per daemon,
each on two bridges in a hub namespace. ``data`` carries Zenoh between the daemons (cut
it to partition them); ``control`` carries the tests' REST calls, and this process
reaches it through a veth of its own, so a partitioned daemon can still be asked what it
sees (``cut`` one off; ``split`` them in two groups that still reach each other). Everything
is created by the test and removed by it."""

from __future__ import annotations

import os
import secrets
import shutil
import subprocess
from dataclasses import dataclass, field

import pytest

needs_root = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("ip") is None,
    reason="network namespaces need root and iproute2",
)


def run(*args: str) -> None:
    subprocess.run(args, check=True, capture_output=True, timeout=30)


@dataclass
class Hosts:
    tag: str = field(default_factory=lambda: secrets.token_hex(3))
    made: list[str] = field(default_factory=list)
    data: dict[str, str] = field(default_factory=dict)  # host -> its data address
    control: dict[str, str] = field(default_factory=dict)  # host -> its control address
    ports: dict[str, str] = field(default_factory=dict)  # host -> its data port in the hub

    def ns(self, host: str) -> str:
        return f"flp{self.tag}-{host}"

    def create(self, hosts: list[str]) -> None:
        n = int(self.tag, 16) % 200 + 20
        hub = self.ns("hub")
        run("ip", "netns", "add", hub)
        self.made.append(hub)
        run("ip", "-n", hub, "link", "set", "lo", "up")
        for bridge in ("br0", "br1", "br2"):
            run("ip", "-n", hub, "link", "add", bridge, "type", "bridge")
            run("ip", "-n", hub, "link", "set", bridge, "up")
        # This process's way in: a veth from here to the control bridge.
        me = f"c{self.tag}"
        run("ip", "link", "add", me, "type", "veth", "peer", "name", f"d{self.tag}", "netns", hub)
        run("ip", "addr", "add", f"10.214.{n}.254/24", "dev", me)
        run("ip", "link", "set", me, "up")
        run("ip", "-n", hub, "link", "set", f"d{self.tag}", "master", "br1", "up")
        for i, host in enumerate(hosts):
            ns = self.ns(host)
            run("ip", "netns", "add", ns)
            self.made.append(ns)
            run("ip", "-n", ns, "link", "set", "lo", "up")
            for dev, bridge, net, book in (("eth0", "br0", "10.213", self.data), ("eth1", "br1", "10.214", self.control)):  # fmt: skip
                inside, outside = f"{dev[-1]}i{self.tag}{i}", f"{dev[-1]}o{self.tag}{i}"
                run("ip", "link", "add", inside, "netns", ns, "type", "veth",
                    "peer", "name", outside, "netns", hub)  # fmt: skip
                run("ip", "-n", ns, "link", "set", inside, "name", dev)
                book[host] = f"{net}.{n}.{i + 10}"
                run("ip", "-n", ns, "addr", "add", f"{book[host]}/24", "dev", dev)
                run("ip", "-n", ns, "link", "set", dev, "up")
                run("ip", "-n", hub, "link", "set", outside, "master", bridge, "up")
                if dev == "eth0":
                    self.ports[host] = outside

    def cut(self, host: str) -> None:
        """Take ``host`` off the data network: no Zenoh traffic to or from it."""
        run("ip", "-n", self.ns("hub"), "link", "set", self.ports[host], "down")

    def mend(self, host: str) -> None:
        run("ip", "-n", self.ns("hub"), "link", "set", self.ports[host], "up")

    def split(self, side: list[str]) -> None:
        """Partition the data network in two: ``side`` on a bridge of its own (they still
        reach each other), the rest where they were."""
        for host in side:
            run("ip", "-n", self.ns("hub"), "link", "set", self.ports[host], "master", "br2")

    def heal(self, side: list[str]) -> None:
        for host in side:
            run("ip", "-n", self.ns("hub"), "link", "set", self.ports[host], "master", "br0")

    def destroy(self) -> None:
        for ns in reversed(self.made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=30, check=False)
        subprocess.run(
            ["ip", "link", "del", f"c{self.tag}"], capture_output=True, timeout=30, check=False
        )

    def command(self, host: str, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]
